"""tfodom import bag: ROS 1 and ROS 2 bags written here with rosbags, read back against what was written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bag_writer import T0_NS, imu_msg, write_bag
from transfusionodom.cli import main
from transfusionodom.io.sources import open_sequence

TOPICS = ["--lidar-topic", "/velodyne_points", "--imu-topic", "/imu"]


def _import(bag, out, *extra):
    return main(["import", "bag", "--bag", str(bag), *TOPICS, "--out", str(out), "--no-progress", *extra])


@pytest.mark.parametrize("ros", [1, 2])
def test_bag_scans_times_gt_and_imu_match_what_was_written(tmp_path, ros):
    bag = tmp_path / ("b.bag" if ros == 1 else "b")
    scan_ns, poses, scans, imu = write_bag(bag, ros=ros, n=8)
    assert _import(bag, tmp_path / "ds", "--gt-topic", "/odom") == 0
    seq = open_sequence("kitti", tmp_path / "ds", "00")
    np.testing.assert_allclose(seq.times, (scan_ns - scan_ns[0]) / 1e9, atol=1e-9)
    np.testing.assert_allclose(seq.poses, poses, atol=1e-6)
    for k in (0, 7):   # x y z from float64 fields after an intensity byte, intensity uint8 / 255
        np.testing.assert_allclose(seq.scan(k)[:, :3], scans[k][:, :3], atol=1e-5)
        np.testing.assert_allclose(seq.scan(k)[:, 3], np.floor(scans[k][:, 3] * 255), atol=0)
    np.testing.assert_allclose(seq.imu[:, 1:], imu[:, 1:], atol=1e-8)
    np.testing.assert_allclose(seq.imu[:, 0], imu[:, 0], atol=1e-6)
    assert seq.imu_valid.all()
    meta = json.loads((tmp_path / "ds" / "dataset.json").read_text())["sequences"]["00"]
    assert meta["importer"] == "bag" and meta["topics"]["gt"] == "/odom"


def test_tf_ground_truth_and_float32_fields_in_another_order(tmp_path):
    bag = tmp_path / "tf"
    _, poses, scans, _ = write_bag(bag, ros=2, n=6, gt="tf", cloud={"order": ("y", "x", "intensity", "z"),
                                                                    "xyz": "f4", "pad": 0})
    assert _import(bag, tmp_path / "ds", "--gt-tf", "map", "velodyne") == 0
    seq = open_sequence("kitti", tmp_path / "ds", "00")
    np.testing.assert_allclose(seq.poses, poses, atol=1e-6)
    np.testing.assert_array_equal(seq.scan(3)[:, :3], scans[3][:, :3])


def test_gazebo_layout_reads_back_through_the_gazebo_source(tmp_path):
    bag = tmp_path / "g.bag"
    scan_ns, poses, _, imu = write_bag(bag, ros=1, n=6)
    assert _import(bag, tmp_path / "gz", "--gt-topic", "/odom", "--layout", "gazebo") == 0
    seq = open_sequence("gazebo", tmp_path / "gz", "00")
    assert len(seq) == 6 and abs(seq.times[0] - T0_NS / 1e9) < 1e-5
    np.testing.assert_allclose(seq.poses, poses, atol=1e-5)
    np.testing.assert_allclose(seq.imu[:, 1:], imu[:, 1:], atol=1e-8)


def test_missing_topic_lists_the_topics_and_writes_nothing(tmp_path, capsys):
    bag = tmp_path / "b.bag"
    write_bag(bag, ros=1, n=4)
    assert main(["import", "bag", "--bag", str(bag), "--lidar-topic", "/points", "--imu-topic", "/imu",
                 "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no topic /points (lidar); the bag has: /imu (Imu), /odom (Odometry), " \
                               "/velodyne_points (PointCloud2)" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.bag"]


def test_cloud_without_xyz_is_refused(tmp_path, capsys):
    bag2 = tmp_path / "noy.bag"
    _write_cloud_without_y(bag2)
    assert main(["import", "bag", "--bag", str(bag2), *TOPICS, "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip()
    assert "topic /velodyne_points: PointCloud2 has no y field (fields: x, z)" in err
    assert not (tmp_path / "ds").exists()


def _write_cloud_without_y(path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    F, T = ts.types["sensor_msgs/msg/PointField"], ts.types["builtin_interfaces/msg/Time"]
    H = ts.types["std_msgs/msg/Header"]
    msg = ts.types["sensor_msgs/msg/PointCloud2"](
        header=H(seq=0, stamp=T(sec=1, nanosec=0), frame_id="v"), height=1, width=2,
        fields=[F(name="x", offset=0, datatype=7, count=1), F(name="z", offset=4, datatype=7, count=1)],
        is_bigendian=False, point_step=8, row_step=16, data=np.zeros(16, np.uint8), is_dense=True)
    imu = imu_msg(ts, 10 ** 9, np.zeros(6), True)
    with Writer(path) as w:
        c = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        i = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        w.write(c, 10 ** 9, ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
        w.write(i, 10 ** 9, ts.serialize_ros1(imu, "sensor_msgs/msg/Imu"))


def test_imu_timestamps_going_backwards_are_refused(tmp_path, capsys):
    bag = tmp_path / "b.bag"
    order = np.arange(116)
    order[[40, 41]] = order[[41, 40]]
    write_bag(bag, ros=1, n=12, imu_order=order)
    assert _import(bag, tmp_path / "ds") == 2
    err = capsys.readouterr().err.strip()
    assert "topic /imu: IMU timestamps go backwards or repeat at message 42" in err
    assert not (tmp_path / "ds").exists() and len(list(tmp_path.iterdir())) == 1


def test_imported_ros1_and_ros2_bags_train_and_predict(tmp_path):
    """The demo pipeline's steps on imported bags: preprocess, a 2-step tiny training, predict, evaluate."""
    ds = tmp_path / "ds"
    write_bag(tmp_path / "a.bag", ros=1, n=8)
    write_bag(tmp_path / "b", ros=2, n=8)
    assert _import(tmp_path / "a.bag", ds, "--gt-topic", "/odom") == 0
    assert _import(tmp_path / "b", ds, "--gt-topic", "/odom", "--seq", "01") == 0
    over = [f"data.root={ds}", "data.train_seqs=[00]", "data.val_seqs=[01]", "trainer.max_steps=2",
            "trainer.precision=32-true"]
    assert main(["preprocess", "--data", str(ds), "--config", "tiny.yaml", "--no-progress", "--workers", "1",
                 *over[:3]]) == 0
    assert main(["train", "--config", "tiny.yaml", "--out", str(tmp_path / "run"), *over]) == 0
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(ds), "--seqs", "01",
                 "--out", str(tmp_path / "pred")]) == 0
    pred = np.loadtxt(tmp_path / "pred" / "01.txt")
    assert pred.shape == (8, 12) and np.isfinite(pred).all()
    assert main(["evaluate", "--gt", str(ds / "poses"), "--pred", f"m={tmp_path / 'pred'}", "--seqs", "01",
                 "--out", str(tmp_path / "eval"), "--no-plots"]) == 0
