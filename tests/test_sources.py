"""Sources: KITTI odometry + raw OXTS / aligned .mat, the Gazebo layout, frames and IMU alignment."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from fake_kitti import DRIVE, imu_signal, make_kitti, velo_poses, write_oxts
from transfusionodom.errors import UserError
from transfusionodom.io import formats
from transfusionodom.io.gazebo import read_pcd, write_pcd
from transfusionodom.io.kitti import NoImuError, fill_short_gaps, read_imu_mat
from transfusionodom.io.kitti_calib import kitti_tr
from transfusionodom.io.sources import SOURCES, DataWarning, Frame, list_sequences, open_sequence


@pytest.fixture
def kitti(tmp_path):
    return make_kitti(tmp_path / "kitti", seqs=("00", "01"), n=12, imu="both")


def test_registry_holds_kitti_and_gazebo(kitti):
    list_sequences("kitti", kitti)
    assert {"kitti", "gazebo"} <= set(SOURCES)
    with pytest.raises(UserError, match="unknown data source"):
        open_sequence("nope", kitti, "00")


def test_kitti_sequence_frames_scans_and_velodyne_poses(kitti):
    seq = open_sequence("kitti", kitti, "00")
    assert list_sequences("kitti", kitti) == ["00", "01"]
    assert len(seq) == 12 and seq.times.shape == (12,)
    np.testing.assert_allclose(seq.Tr, kitti_tr("00"), atol=1e-9)
    # the cam0 poses on disk come back as the LiDAR trajectory they were made from
    np.testing.assert_allclose(seq.poses, velo_poses(12, yaw_rate=0.05), atol=1e-7)
    f = seq.frame(4)
    assert isinstance(f, Frame) and f.index == 4 and f.time == seq.times[4]
    assert f.scan.dtype == np.float32 and f.scan.shape[1] == 4 and len(f.scan) > 1000
    np.testing.assert_array_equal(f.pose, seq.poses[4])
    # the pair's IMU: every sample in [t_4, t_5] plus one neighbour on each side
    t = f.imu[:, 0]
    assert t[0] < seq.times[4] <= t[1] and t[-2] <= seq.times[5] < t[-1]
    assert len(seq.frame(11).imu) == 0                       # the last frame has no pair


def test_oxts_on_sequence_clock_through_raw_velodyne_timestamps(kitti):
    """Odometry frame k is raw frame start_frame + k: with the wrong offset the signal would be 0.3 s off."""
    seq = open_sequence("kitti", kitti, "01")
    assert seq.imu.shape[1] == 7 and seq.imu_valid.all()
    np.testing.assert_allclose(seq.imu[:, 1:], imu_signal(seq.imu[:, 0]), atol=1e-6)
    assert seq.imu[0, 0] <= seq.times[0] and seq.imu[-1, 0] >= seq.times[-1]


def test_forward_drive_points_along_plus_x_in_velodyne_frame(kitti_dir):
    """Real sequence 00 GT (cam0: forward is +z) converted with Tr: each f2f step moves along +x."""
    from transfusionodom.geometry import velo_from_cam

    cam, _ = formats.read_poses(kitti_dir / "poses" / "00.txt")
    cam = cam[:400]
    velo = velo_from_cam(cam, kitti_tr("00"))
    step = np.linalg.inv(velo[:-1]) @ velo[1:]                # (N-1, 4, 4) f2f in the LiDAR frame
    t = step[:, :3, 3]
    moving = np.linalg.norm(t, axis=1) > 0.3
    assert moving.sum() > 300
    assert np.all(t[moving, 0] > 0.9 * np.linalg.norm(t[moving], axis=1))   # along +x
    assert np.median(np.abs(t[moving, 2])) < 0.05                          # not up/down
    cam_step = np.linalg.inv(cam[:-1]) @ cam[1:]
    assert np.median(cam_step[moving, 2, 3]) > 0.5                          # in cam0 it was +z


def test_short_oxts_gap_is_interpolated_and_long_hole_invalidates_pairs(tmp_path):
    root = make_kitti(tmp_path, seqs=("00",), n=12, drop=[(0.5, 0.58), (0.8, 1.1)])
    with pytest.warns(DataWarning, match="IMU holes"):
        seq = open_sequence("kitti", root, "00")
    assert seq.info["imu_filled"] >= 7 and len(seq.info["imu_holes"]) == 1
    # filled samples lie on the (linear) signal
    inside = (seq.imu[:, 0] > 0.5) & (seq.imu[:, 0] < 0.58)
    assert inside.sum() >= 7
    np.testing.assert_allclose(seq.imu[inside, 1:], imu_signal(seq.imu[inside, 0]), atol=1e-6)
    a, b = seq.info["imu_holes"][0]
    expected = ~((seq.times[:-1] < b) & (seq.times[1:] > a))
    np.testing.assert_array_equal(seq.imu_valid, expected)
    assert (~seq.imu_valid).sum() == 4 and seq.imu_valid[:7].all()


def test_fill_short_gaps_keeps_a_regular_stream_unchanged():
    t = np.arange(0, 1, 0.01)
    s = np.column_stack([t, imu_signal(t)])
    out = fill_short_gaps(s)
    np.testing.assert_array_equal(out.samples, s)
    assert out.holes == [] and out.filled == 0


def test_oxts_going_back_in_time_is_refused(tmp_path):
    root = make_kitti(tmp_path, seqs=("00",), n=8)
    seq_times = formats.read_times(root / "sequences" / "00" / "times.txt")
    write_oxts(root / "raw" / f"{DRIVE}", np.arange(-0.04, 0.8, 0.01), 3, seq_times, backwards_at=20)
    with pytest.raises(UserError, match=r"timestamps.txt: line 21: timestamps are not monotonic"):
        open_sequence("kitti", root, "00")


def test_oxts_that_stops_before_the_last_scan_is_refused(tmp_path):
    root = make_kitti(tmp_path, seqs=("00",), n=8)
    seq_times = formats.read_times(root / "sequences" / "00" / "times.txt")
    write_oxts(root / "raw" / f"{DRIVE}", np.arange(-0.04, 0.5, 0.01), 3, seq_times)
    with pytest.raises(UserError, match="IMU does not cover every scan interval"):
        open_sequence("kitti", root, "00")


def test_sequence_03_and_unknown_drives_have_no_imu(tmp_path):
    root = make_kitti(tmp_path, seqs=("00", "03"), n=6, imu="none")
    with pytest.raises(NoImuError, match="never published"):
        open_sequence("kitti", root, "03")                  # KITTI's table, no drives.json
    with pytest.raises(NoImuError, match="not found"):
        open_sequence("kitti", root, "00")                  # in KITTI's table, but not downloaded
    assert open_sequence("kitti", root, "03", imu_source="none").imu is None


def test_real_kitti_raw_folder_names_are_found(tmp_path):
    """KITTI raw unpacks as raw/<date>/<drive>_extract/...; the table maps sequences to drives."""
    root = make_kitti(tmp_path, seqs=("00",), n=6, imu="none")
    times = formats.read_times(root / "sequences" / "00" / "times.txt")
    write_oxts(root / "raw" / "2011_10_03" / "2011_10_03_drive_0027_extract", np.arange(-0.04, 0.6, 0.01), 0, times)
    seq = open_sequence("kitti", root, "00")
    np.testing.assert_allclose(seq.imu[:, 1:], imu_signal(seq.imu[:, 0]), atol=1e-6)


def test_mat_imu_fake_is_linear_in_sequence_time(kitti):
    seq = open_sequence("kitti", kitti, "00", imu_source="mat")
    assert seq.imu.shape == (111, 7) and seq.imu_valid.all()
    np.testing.assert_allclose(seq.imu[:, 1:], imu_signal(seq.imu[:, 0]), atol=1e-9)


def test_real_mat_04_has_11_rows_per_interval_on_the_scan_times(kitti_dir):
    times = 0.1 * np.arange(271) + 0.003 * np.sin(np.arange(271))
    samples, valid = read_imu_mat(kitti_dir / "imu" / "04.mat", times)
    assert samples.shape == (2701, 7) and valid.all()
    import scipy.io

    raw = scipy.io.loadmat(kitti_dir / "imu" / "04.mat")["imu_data_interp"]
    for i in (0, 57, 269):
        inside = (samples[:, 0] >= times[i]) & (samples[:, 0] <= times[i + 1])
        assert inside.sum() == 11
        np.testing.assert_array_equal(samples[inside, 1:], raw[10 * i: 10 * i + 11])
        np.testing.assert_allclose(samples[inside, 0], np.linspace(times[i], times[i + 1], 11))
    assert 9.5 < samples[:, 3].mean() < 10.1                  # az holds gravity


def test_real_mat_07_yaw_rate_follows_gt_yaw_within_one_interval(kitti_dir):
    """wz summed over the rows of pair i tracks the GT yaw step of pair i (Velodyne frame).

    Measured: the match is best with the rows shifted 6 later (0.06 s: the .mat is
    aligned to the scan starts, KITTI's GT to the camera trigger half a turn later);
    the shift stays within one interval, so the pairing of rows and pairs holds.
    """
    from scipy.spatial.transform import Rotation

    from transfusionodom.geometry import velo_from_cam

    cam, _ = formats.read_poses(kitti_dir / "poses" / "07.txt")
    n = len(cam)
    samples, _ = read_imu_mat(kitti_dir / "imu" / "07.mat", 0.1 * np.arange(n))
    wz = samples[:, 6]
    velo = velo_from_cam(cam, kitti_tr("07"))
    step = np.linalg.inv(velo[:-1]) @ velo[1:]
    yaw_gt = Rotation.from_matrix(step[:, :3, :3]).as_euler("xyz")[:, 2]
    shifts = range(-5, 16)                                   # rows
    corr = []
    for sh in shifts:                                        # pairs 1 .. n-4 <- rows 10 i + sh .. 10 i + sh + 9
        rows = wz[10 + sh: 10 + sh + 10 * (n - 4)].reshape(n - 4, 10).sum(axis=1)
        corr.append(np.corrcoef(rows, yaw_gt[1:n - 3])[0, 1])
    best = shifts[int(np.argmax(corr))]
    assert 0 <= best < 10 and max(corr) > 0.99
    assert corr[5] > 0.99                                    # unshifted rows already match closely


def test_mat_with_too_few_rows_is_refused(tmp_path):
    import scipy.io

    root = make_kitti(tmp_path, seqs=("00",), n=6, imu="mat")
    scipy.io.savemat(root / "imu" / "00.mat", {"imu_data_interp": np.zeros((40, 6))})
    with pytest.raises(UserError, match=r"00.mat: IMU does not cover every scan interval: 40 rows"):
        open_sequence("kitti", root, "00", imu_source="mat")


@pytest.mark.parametrize("problem", ["pose_count", "times_order", "times_count", "calib", "no_tr"])
def test_bad_kitti_inputs_are_refused_naming_the_file(tmp_path, problem):
    root = make_kitti(tmp_path, seqs=("00",), n=6, imu="none")
    sd = root / "sequences" / "00"
    if problem == "pose_count":
        poses, _ = formats.read_poses(root / "poses" / "00.txt")
        formats.write_poses(root / "poses" / "00.txt", poses[:5])
        msg = r"poses/00.txt: 5 poses but 6 scans"
    elif problem == "times_order":
        formats.write_times(sd / "times.txt", np.array([0, 0.1, 0.3, 0.2, 0.4, 0.5]))
        msg = r"times.txt: line 4: timestamps are not strictly increasing"
    elif problem == "times_count":
        formats.write_times(sd / "times.txt", 0.1 * np.arange(7))
        msg = r"times.txt: 7 times but 6 scans"
    elif problem == "calib":
        (sd / "calib.txt").unlink()
        msg = r"calib.txt: calibration file not found"
    else:
        (sd / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\n")
        msg = r"calib.txt: no 'Tr:' line"
    with pytest.raises(UserError, match=msg):
        open_sequence("kitti", root, "00", imu_source="none")


# --------------------------------------------------------------------------- Gazebo layout

def _gazebo(root, n=8, dt=0.1, t0=1650000000.0, imu_gap=None):
    d = root / "run1"
    (d / "velodyne").mkdir(parents=True)
    from fake_kitti import scan_at

    from scipy.spatial.transform import Rotation

    T = velo_poses(n, yaw_rate=0.2)
    times = t0 + dt * np.arange(n)
    for i in range(n):
        write_pcd(d / "velodyne" / f"{times[i]:.6f}.pcd", scan_at(T[i]))
    # ground truth at 2x the scan rate, offset by half a scan period: interpolation needed
    tg = t0 - 0.05 + 0.05 * np.arange(2 * n + 2)
    Tg = velo_poses(2 * n + 2, yaw_rate=0.2, dt=0.05, speed=8.0)
    q = Rotation.from_matrix(Tg[:, :3, :3]).as_quat()                     # x y z w
    rows = np.column_stack([tg, Tg[:, :3, 3], q])
    (d / "gt.txt").write_text("".join(" ".join(f"{v:.9f}" for v in r) + "\n" for r in rows))
    ti = np.arange(t0 - 0.03, times[-1] + 0.03, 0.01)
    if imu_gap is not None:
        ti = ti[~((ti > t0 + imu_gap[0]) & (ti < t0 + imu_gap[1]))]
    sig = imu_signal(ti - t0)
    rows = np.column_stack([ti, sig[:, 3:], sig[:, :3]])                  # t wx wy wz ax ay az
    (d / "imu.txt").write_text("".join(" ".join(f"{v:.9f}" for v in r) + "\n" for r in rows))
    from PIL import Image

    (d / "rgb").mkdir()
    (d / "depth").mkdir()
    for k, t in enumerate(t0 + 1 / 30 * np.arange(int(n * 3) + 1)):      # a 30 Hz camera
        Image.fromarray(np.full((6, 8, 3), k, np.uint8)).save(d / "rgb" / f"{t:.6f}.png")
        Image.fromarray(np.full((6, 8), 1000 + k, np.uint16)).save(d / "depth" / f"{t:.6f}.png")
    return root, times, Tg, tg


def test_pcd_binary_and_ascii_read_back(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    write_pcd(tmp_path / "a.pcd", pts)
    np.testing.assert_array_equal(read_pcd(tmp_path / "a.pcd"), pts)
    head = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
            "POINTS 2\nDATA ascii\n1 2 3\n4 5 6\n")
    (tmp_path / "b.pcd").write_text(head)
    np.testing.assert_array_equal(read_pcd(tmp_path / "b.pcd"), [[1, 2, 3, 0], [4, 5, 6, 0]])
    (tmp_path / "c.pcd").write_text(head.replace("ascii", "binary_compressed"))
    with pytest.raises(UserError, match="c.pcd: PCD DATA 'binary_compressed' not supported"):
        read_pcd(tmp_path / "c.pcd")


def test_gazebo_layout_poses_imu_and_images(tmp_path):
    root, times, Tg, tg = _gazebo(tmp_path)
    assert list_sequences("gazebo", root) == ["run1"]
    seq = open_sequence("gazebo", root, "run1")
    np.testing.assert_allclose(seq.times, times)
    # GT at t0 + 0.1 i is GT row 2 i + 1, relative to frame 0
    want = np.linalg.inv(Tg[1]) @ Tg[1::2][:len(times)]
    np.testing.assert_allclose(seq.poses, want, atol=1e-5)   # stamps are %.6f at 1.6e9 s
    # IMU columns reordered to [t, ax, ay, az, wx, wy, wz]
    np.testing.assert_allclose(seq.imu[:, 1:], imu_signal(seq.imu[:, 0] - times[0]), atol=1e-6)
    assert seq.imu_valid.all()
    # nearest 30 Hz image to each 10 Hz scan: image 3 i
    assert [int(seq.image(i, "rgb")[0, 0, 0]) for i in range(4)] == [0, 3, 6, 9]
    np.testing.assert_allclose(seq.image(2, "depth"), 1.006)             # (1000 + 6) mm
    assert len(seq.scan(0)) > 1000


def test_gazebo_imu_hole_marks_pairs_invalid(tmp_path):
    root, times, _, _ = _gazebo(tmp_path, imu_gap=(0.25, 0.45))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        seq = open_gazebo_seq(root)
    assert not seq.imu_valid[2:5].any() and seq.imu_valid[:2].all() and seq.imu_valid[5:].all()


def open_gazebo_seq(root):
    return open_sequence("gazebo", root, "run1")


def test_gazebo_gt_not_covering_the_scans_is_refused(tmp_path):
    root, *_ = _gazebo(tmp_path)
    gt = root / "run1" / "gt.txt"
    gt.write_text("".join(gt.read_text().splitlines(keepends=True)[:6]))
    with pytest.raises(UserError, match="gt.txt: ground truth spans .* it does not cover every scan"):
        open_gazebo_seq(root)


def test_drives_json_start_frame_beyond_the_raw_drive_is_refused(tmp_path):
    root = make_kitti(tmp_path, seqs=("00",), n=6)
    table = json.loads((root / "raw" / "drives.json").read_text())
    assert table["00"]["start_frame"] == 3
    table["00"]["start_frame"] = 10                         # the raw drive holds 3 + 6 scans
    (root / "raw" / "drives.json").write_text(json.dumps(table))
    with pytest.raises(UserError, match=r"velodyne_points/timestamps.txt: 9 scan timestamps, sequence 00 needs raw frames 10..15"):
        open_sequence("kitti", root, "00")
