"""tfodom import kitti-raw: a raw drive written here from a known trajectory, and the real drive in ../shared."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import SHARED
from transfusionodom.cli import main
from transfusionodom.io.importers.kitti_raw import import_kitti_raw
from transfusionodom.io.kitti_calib import _TR_BY_DATE
from transfusionodom.io.sources import open_sequence
from transfusionodom.io.writers import mercator_latlon

REAL = SHARED / "data" / "kitti-raw" / "2011_09_26" / "2011_09_26_drive_0048_sync"
DATE = "2011_09_26"
R_IV = Rotation.from_euler("xyz", [0.01, -0.02, 0.03]).as_matrix()
T_IV = np.array([-0.81, 0.32, -0.80])


def _T(R, t):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


def _trajectory(t):
    """IMU poses in the local east-north-up world: a curve with roll, pitch and yaw moving."""
    p = np.c_[8 * t, 0.5 * t ** 2, 0.1 * np.sin(t)]
    rpy = np.c_[0.02 * np.sin(3 * t), 0.01 + 0.01 * t, 0.4 + 0.2 * t]
    return p, rpy


def write_raw_drive(root, n=12, kind="sync", oxts_hz=10.0, drop_oxts=()):
    """A raw drive as KITTI ships it; returns (drive dir, scan times, acc/gyro written, world IMU poses at scans)."""
    date_dir = root / DATE
    drive = date_dir / f"{DATE}_drive_0001_{kind}"
    (drive / "velodyne_points" / "data").mkdir(parents=True)
    (drive / "oxts" / "data").mkdir(parents=True)
    (date_dir / "calib_imu_to_velo.txt").write_text(
        "calib_time: 25-May-2012 16:47:16\nR: " + " ".join(map(str, R_IV.ravel())) + "\nT: " + " ".join(map(str, T_IV)) + "\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        "calib_time: x\nR: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 "
        "9.998621e-01 7.523790e-03 1.480755e-02\nT: -4.069766e-03 -7.631618e-02 -2.717806e-01\n")
    (date_dir / "calib_cam_to_cam.txt").write_text(
        "calib_time: x\nR_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
        "7.402527e-03 4.351614e-03 9.999631e-01\nP_rect_00: 7.2e+02 0 6.1e+02 0 0 7.2e+02 1.7e+02 0 0 0 1 0\n")
    t_scan = 0.1 * np.arange(n) + (0.013 if kind == "extract" else 0.0)
    t_oxts = t_scan if kind == "sync" else np.arange(0, t_scan[-1] + 0.05, 1 / oxts_hz)
    rng = np.random.default_rng(0)
    for k, _ in enumerate(t_scan):
        pts = rng.normal(size=(50, 4)).astype(np.float32)
        if kind == "sync":
            pts.tofile(drive / "velodyne_points" / "data" / f"{k:010d}.bin")
        else:
            np.savetxt(drive / "velodyne_points" / "data" / f"{k:010d}.txt", pts)
    p, rpy = _trajectory(t_oxts)
    lat, lon = mercator_latlon(p[:, 0], p[:, 1])
    imu = rng.normal(size=(len(t_oxts), 6))
    for k in range(len(t_oxts)):
        if k in drop_oxts:
            continue
        rec = np.zeros(30)
        rec[:6] = [lat[k], lon[k], 110 + p[k, 2], *rpy[k]]
        rec[11:14], rec[17:20] = imu[k, :3], imu[k, 3:]
        (drive / "oxts" / "data" / f"{k:010d}.txt").write_text(" ".join(f"{v:.17g}" for v in rec) + "\n")

    def stamps(t):
        return "".join(f"2011-09-26 14:14:{10 + v:012.9f}\n" for v in t)

    (drive / "velodyne_points" / "timestamps.txt").write_text(stamps(t_scan))
    (drive / "oxts" / "timestamps.txt").write_text(stamps(t_oxts))
    ps, rs = _trajectory(t_scan)
    T_world = np.stack([_T(Rotation.from_euler("xyz", r).as_matrix(), q) for q, r in zip(ps, rs)])
    return drive, t_scan, np.c_[t_oxts, imu], T_world


def _velo_truth(T_world):
    T_vi = _T(R_IV, T_IV)
    rel = np.linalg.inv(T_world[0]) @ T_world
    return T_vi @ rel @ np.linalg.inv(T_vi)


def test_sync_drive_poses_times_and_imu_match_what_was_written(tmp_path):
    drive, t_scan, imu, T_world = write_raw_drive(tmp_path / "raw")
    prov = import_kitti_raw(drive, tmp_path / "ds", seq="05", progress=False)
    assert prov["frames"] == 12 and prov["scans"] == "linked"
    seq = open_sequence("kitti", tmp_path / "ds", "05")
    np.testing.assert_allclose(seq.times, t_scan - t_scan[0], atol=1e-9)
    np.testing.assert_allclose(seq.poses, _velo_truth(T_world), atol=2e-6)
    # the IMU reader finds the OXTS records: acc and gyro as written, on the scan clock
    np.testing.assert_allclose(seq.imu[:, 1:], imu[:, 1:], atol=1e-12)
    np.testing.assert_allclose(seq.imu[:, 0], imu[:, 0] - imu[0, 0], atol=1e-6)
    np.testing.assert_array_equal(seq.scan(3), np.fromfile(drive / "velodyne_points/data/0000000003.bin",
                                                           "<f4").reshape(-1, 4))
    meta = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert meta["sequences"]["05"]["importer"] == "kitti-raw"
    assert json.loads((tmp_path / "ds/raw/drives.json").read_text())["05"]["drive"] == f"{DATE}_drive_0001"


def test_dropped_oxts_record_drops_the_frame_and_says_so(tmp_path):
    drive, t_scan, _, T_world = write_raw_drive(tmp_path / "raw", drop_oxts=(4,))
    prov = import_kitti_raw(drive, tmp_path / "ds", progress=False)
    assert prov["frames"] == 11 and prov["dropped_frames"] == {"no OXTS record": [4]}
    assert any("1 frames dropped (no OXTS record" in n for n in prov["notes"])
    seq = open_sequence("kitti", tmp_path / "ds", "00")
    keep = [k for k in range(12) if k != 4]
    np.testing.assert_allclose(seq.times, t_scan[keep], atol=1e-9)
    np.testing.assert_allclose(seq.poses, _velo_truth(T_world[keep]), atol=2e-6)
    assert not seq.imu_valid[3] and seq.imu_valid[[0, 1, 2, 4]].all()    # the 0.2 s IMU hole


def test_extract_drive_interpolates_100hz_oxts_at_scan_times(tmp_path):
    drive, t_scan, imu, T_world = write_raw_drive(tmp_path / "raw", n=8, kind="extract", oxts_hz=100.0)
    prov = import_kitti_raw(drive, tmp_path / "ds", progress=False)
    assert prov["scans"] == "copied" and prov["frames"] == 8
    seq = open_sequence("kitti", tmp_path / "ds", "00")
    np.testing.assert_allclose(seq.poses, _velo_truth(T_world), atol=2e-3)   # linear/slerp between 10 ms records
    assert len(seq.imu) == len(imu) and seq.imu_valid.all()
    assert seq.scan(2).shape == (50, 4)


def test_missing_calibration_is_one_line_exit_2_and_nothing_written(tmp_path, capsys):
    drive, *_ = write_raw_drive(tmp_path / "raw")
    (tmp_path / "raw" / DATE / "calib_velo_to_cam.txt").unlink()
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "calib_velo_to_cam.txt: calibration file not found" in err[0]
    assert not (tmp_path / "ds").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["raw"]


def test_second_import_adds_a_sequence_and_refuses_a_clash(tmp_path, capsys):
    drive, *_ = write_raw_drive(tmp_path / "raw")
    out = str(tmp_path / "ds")
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", out, "--no-progress"]) == 0
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", out, "--no-progress"]) == 2
    assert "already holds sequences/00" in capsys.readouterr().err
    # the same drive under a second name clashes on raw/<drive>; --force replaces sequence 00 only
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", out, "--force", "--no-progress"]) == 0
    assert sorted(p.name for p in (tmp_path / "ds" / "sequences").iterdir()) == ["00"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# --------------------------------------------------------------------------- the real drive

@pytest.fixture(scope="module")
def real_drive():
    if not (REAL / "oxts" / "timestamps.txt").is_file():
        pytest.skip(f"the real KITTI raw drive is not at {REAL} (the repo's sibling shared/ folder)")
    return REAL


def _devkit_poses(drive):
    """The raw devkit's convertOxtsToPose, line by line from its MATLAB, on the drive's OXTS files."""
    er, scale, poses, T0inv = 6378137.0, None, [], None
    for f in sorted((drive / "oxts" / "data").glob("*.txt")):
        lat, lon, alt, rx, ry, rz = (float(v) for v in f.read_text().split()[:6])
        scale = math.cos(lat * math.pi / 180.0) if scale is None else scale
        t = [scale * lon * math.pi * er / 180, scale * er * math.log(math.tan((90 + lat) * math.pi / 360)), alt]
        Rx = np.array([[1, 0, 0], [0, math.cos(rx), -math.sin(rx)], [0, math.sin(rx), math.cos(rx)]])
        Ry = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
        Rz = np.array([[math.cos(rz), -math.sin(rz), 0], [math.sin(rz), math.cos(rz), 0], [0, 0, 1]])
        T = _T(Rz @ Ry @ Rx, t)
        T0inv = np.linalg.inv(T) if T0inv is None else T0inv
        poses.append(T0inv @ T)
    return np.stack(poses)


def test_real_drive_ground_truth_is_the_devkit_conversion(real_drive, tmp_path):
    import_kitti_raw(real_drive, tmp_path / "ds", progress=False)
    seq = open_sequence("kitti", tmp_path / "ds", "00")
    assert len(seq) == 22 and seq.imu_valid.all()
    Tr = np.eye(4)
    Tr[:3] = np.reshape(_TR_BY_DATE[DATE], (3, 4))
    np.testing.assert_allclose(seq.Tr, Tr, atol=5e-9)        # R_rect_00 [R T] is the odometry benchmark's Tr
    lines = [ln.split() for ln in (real_drive.parent / "calib_imu_to_velo.txt").read_text().splitlines()[1:]]
    T_vi = _T(np.array(lines[0][1:], float).reshape(3, 3), np.array(lines[1][1:], float))
    devkit_velo = T_vi @ _devkit_poses(real_drive) @ np.linalg.inv(T_vi)
    np.testing.assert_allclose(seq.poses, devkit_velo, atol=1e-6)
    length = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1).sum()
    assert abs(length - 17.0) < 0.05


def test_real_drive_runs_through_kiss_icp_preprocess_and_evaluate(real_drive, tmp_path, capsys):
    ds, kiss, ev = tmp_path / "ds", tmp_path / "kiss", tmp_path / "eval"
    assert main(["import", "kitti-raw", "--drive", str(real_drive), "--out", str(ds), "--no-progress"]) == 0
    assert main(["baseline", "kiss-icp", "--data", str(ds), "--out", str(kiss)]) == 0
    assert main(["preprocess", "--data", str(ds), "--config", "tiny.yaml", "--no-progress", "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--gt", str(ds / "poses"), "--pred", f"kiss={kiss}", "--out", str(ev), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "no 100 m segment exists (the longest ground-truth path is 17.0 m)" in out
    m = json.loads((ev / "metrics.json").read_text())["methods"]["kiss"]
    assert m["sequences"]["00"]["ate_rmse_aligned"] < 0.2 and m["all"]["rpe_trans_rmse"] < 0.1


def test_inspect_shows_frames_path_imu_and_provenance(tmp_path, capsys):
    drive, *_ = write_raw_drive(tmp_path / "raw", drop_oxts=(4,))
    import_kitti_raw(drive, tmp_path / "ds", progress=False)
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "ds")]) == 0
    out = capsys.readouterr().out
    assert "sequence 00: 11 frames, 1.1 s" in out
    P = open_sequence("kitti", tmp_path / "ds", "00").poses[:, :3, 3]
    assert f"ground truth: {np.linalg.norm(np.diff(P, axis=0), axis=1).sum():.1f} m path" in out
    assert "shorter than KITTI's 100 m segments" in out
    assert "IMU: 11 samples, 10.0 Hz" in out and "1 holes, 1/10 pairs not covered" in out
    assert "scans: 50..50 points" in out and "from: kitti-raw" in out and "no OXTS record" in out
    assert main(["inspect", str(tmp_path / "nothing")]) == 2


def test_the_icp_prior_follows_the_real_drive(real_drive, tmp_path):
    """The LiDAR prior's projective ICP (model.lidar_prior) on the real HDL-64 scans at the small
    config's 32 x 256 images, against the OXTS ground truth: 21 pairs, up to 0.96 m a pair. Measured:
    forward error RMS 0.051 m a pair (KISS-ICP on the full clouds: 0.059 m RMSE a frame; zero motion
    0.81 m), lateral 0.008 m, rotations 0.3-0.9 mrad (9 step-aware iterations down to 0.05 m; the
    earlier fixed halving over 8 iterations gave the same to 0.001 m and 0.01 mrad)."""
    from torch.utils.data import DataLoader

    from transfusionodom.uncertainty.bias import small_angle
    from transfusionodom.config import load_config
    from transfusionodom.data.windows import collate_windows
    from transfusionodom.model.priors.icp import projective_icp
    from transfusionodom.inference.predict import sequence_pairs
    from transfusionodom.training.module import flatten_inputs

    import_kitti_raw(real_drive, tmp_path / "ds", progress=False)
    cfg = load_config("small.yaml")
    pairs = sequence_pairs(cfg, {}, tmp_path / "ds", ["00"], None, 1, False, False)["00"]
    batch = next(iter(DataLoader(pairs, batch_size=len(pairs), collate_fn=collate_windows)))
    x = flatten_inputs(batch["inputs"])
    gt = batch["f2f"].flatten(0, 1).double().numpy()
    motion = projective_icp(x["vertex"], x["normal"], cfg.preprocess.fov_up, cfg.preprocess.fov_down).double().numpy()
    rms = lambda e: np.sqrt((e ** 2).mean(0))          # noqa: E731
    t_err, r_err = rms(motion[:, :3] - gt[:, :3, 3]), rms(motion[:, 3:] - small_angle(gt[:, :3, :3]))
    assert len(gt) == 21 and np.linalg.norm(gt[:, :3, 3], axis=1).mean() > 0.7
    assert t_err[0] < 0.08 and t_err[1] < 0.02 and t_err[2] < 0.03, t_err
    assert np.all(r_err < 2e-3), r_err
