"""``tfodom predict --map / --bag-out / --rerun``: each output read back with its own tool (plyfile, rosbags,
``rerun rrd verify``)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from transfusionodom.config import load_config
from transfusionodom.geometry import velo_from_cam
from transfusionodom.inference import exports as E
from transfusionodom.io.formats import read_poses
from transfusionodom.uncertainty.covariance import read_traj_cov


def test_voxel_downsample_keeps_one_mean_point_a_voxel():
    pts = np.array([[0.01, 0.01, 0.01, 1.0], [0.09, 0.09, 0.09, 3.0], [0.51, 0.0, 0.0, 5.0]])
    out = E.voxel_downsample(pts, 0.1)
    assert len(out) == 2
    np.testing.assert_allclose(sorted(out[:, 3]), [2.0, 5.0])


def test_world_pose_cov_rotates_the_body_covariance_into_the_parent_frame():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]          # yaw 90 deg: body x is world y
    P = np.diag([4.0, 1.0, 1.0, 0.1, 0.2, 0.3])
    C = E.world_pose_cov(T, P)
    np.testing.assert_allclose(np.diag(C), [1.0, 4.0, 1.0, 0.2, 0.1, 0.3])


def test_the_map_is_sharp_along_the_true_trajectory(tiny_checkpoint, tmp_path):
    root, _ = tiny_checkpoint
    cfg = load_config("tiny.yaml", ["data.imu_source=mat"])
    seq = E.open_sequence("kitti", root, "00", **E.source_options(cfg))
    n = len(seq)
    true = E.PredictedRun("00", seq, np.arange(n), np.linalg.solve(seq.poses[0], seq.poses), seq.times)
    still = E.PredictedRun("00", seq, np.arange(n), np.tile(np.eye(4), (n, 1, 1)), seq.times)
    sharp, blurred = E.accumulate_map(true, 0.2), E.accumulate_map(still, 0.2)
    assert 0 < len(sharp) < 0.8 * len(blurred)           # the scans of a static scene fall on each other


@pytest.fixture
def predicted(tiny_checkpoint, tmp_path):
    from transfusionodom.cli import main

    root, ckpt = tiny_checkpoint
    out = tmp_path / "pred"
    argv = ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--out", str(out),
            "--map", str(tmp_path / "map.ply"), "--bag-out", str(tmp_path / "bag")]
    rerun_cli = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if rerun_cli:
        argv += ["--rerun", str(tmp_path / "run.rrd")]
    assert main(argv) == 0
    return root, out, tmp_path, rerun_cli


def test_predict_writes_a_ply_map_a_ros2_bag_and_a_rerun_recording(predicted):
    from plyfile import PlyData
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    root, out, tmp, rerun_cli = predicted
    v = PlyData.read(str(tmp / "map.ply"))["vertex"]
    xyz = np.c_[v["x"], v["y"], v["z"]]
    assert len(xyz) > 100 and np.all(np.isfinite(xyz))
    cell = np.floor(xyz / 0.2)
    assert len(np.unique(cell, axis=0)) >= 0.9 * len(cell)          # about one point a voxel

    Tr = E.open_sequence("kitti", root, "00", imu_source="none").Tr
    cam, _ = read_poses(out / "00.txt")
    lidar = velo_from_cam(cam, Tr)
    traj_cov = read_traj_cov(out / "00_traj_cov.txt")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(tmp / "bag") as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        assert counts == {"/tfodom/odometry": len(cam), "/tf": len(cam), "/tfodom/path": 1}
        odo = [ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in r.messages() if c.topic == "/tfodom/odometry"]
        path = [ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in r.messages() if c.topic == "/tfodom/path"][0]
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in odo])
    np.testing.assert_allclose(pos, lidar[:, :3, 3], atol=1e-9)
    assert len(path.poses) == len(cam) and odo[0].child_frame_id == "velodyne"
    C = np.asarray(odo[-1].pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(C, C.T)
    np.testing.assert_allclose(np.trace(C), np.trace(traj_cov[-1]), rtol=1e-9)   # a rotation keeps the trace
    assert np.all(np.linalg.eigvalsh(C) > -1e-12)
    if rerun_cli:
        ok = subprocess.run([rerun_cli, "rrd", "verify", str(tmp / "run.rrd")], capture_output=True, text=True)
        assert ok.returncode == 0, ok.stderr
        shown = subprocess.run([rerun_cli, "rrd", "print", str(tmp / "run.rrd")], capture_output=True, text=True)
        for entity in ("world/00/predicted", "world/00/lidar/scan", "world/00/sigma", "world/00/ground_truth"):
            assert entity in shown.stdout
    else:
        pytest.skip("rerun-sdk not installed: the .rrd was not checked (pip install -e '.[viewer]')")


def test_an_existing_bag_folder_or_a_wrong_suffix_is_refused_before_predicting(tiny_checkpoint, tmp_path):
    from transfusionodom.cli import main

    root, ckpt = tiny_checkpoint
    (tmp_path / "bag").mkdir()
    base = ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--out", str(tmp_path / "pred")]
    assert main(base + ["--bag-out", str(tmp_path / "bag")]) == 2
    assert main(base + ["--map", str(tmp_path / "map.pcd")]) == 2
    assert not (tmp_path / "pred").exists()


def test_predict_without_seqs_predicts_every_sequence(tiny_checkpoint, tmp_path):
    from transfusionodom.cli import main

    root, ckpt = tiny_checkpoint
    shutil.copytree(root / "sequences" / "00", root / "sequences" / "01")
    shutil.copy(root / "imu" / "00.mat", root / "imu" / "01.mat")
    shutil.copy(root / "poses" / "00.txt", root / "poses" / "01.txt")
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(root), "--out", str(out)]) == 0
    assert (out / "00.txt").is_file() and (out / "01.txt").is_file()
