"""Baselines: zero, constant velocity, IMU strapdown, KISS-ICP, and the `tfodom baseline` command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from transfusionodom.evaluation import baselines as B
from transfusionodom.io.formats import read_poses


G = np.array([0.0, 0.0, -B.GRAVITY])


def _pos(t):
    return np.stack([6 * t + 0.4 * t**2, 2.0 * np.sin(0.8 * t), 0.05 * t], -1)


def _acc(t):
    return np.stack([0.8 + 0 * t, -1.28 * np.sin(0.8 * t), 0 * t], -1)


def _eul(t):     # roll, pitch, yaw; level at t = 0
    return np.stack([0.02 * np.sin(t), 0.01 * t, 0.3 * t + 0.1 * np.sin(2 * t)], -1)


def _imu_at(ts, h=1e-5):
    """Exact specific force and body rate (K, 6) of the drive at times ``ts``."""
    R = Rotation.from_euler("xyz", _eul(ts))
    f = R.inv().apply(_acc(ts) - G)
    w = (Rotation.from_euler("xyz", _eul(ts - h)).inv() * Rotation.from_euler("xyz", _eul(ts + h))).as_rotvec() / (2 * h)
    return np.column_stack([f, w])


def _poses_at(times):
    """World poses of the drive at ``times`` re-expressed in the frame of the first one."""
    T = np.tile(np.eye(4), (len(times), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("xyz", _eul(times)).as_matrix()
    T[:, :3, 3] = _pos(times)
    return np.linalg.inv(T[0]) @ T, Rotation.from_euler("xyz", _eul(times[0]))


def _analytic_drive(duration: float = 3.0, rate: float = 100.0, scan_hz: float = 10.0, t0: float = 0.013):
    """A smooth 3-D drive with exact IMU: scan times, GT LiDAR poses, IMU (M, 7), gravity in frame 0."""
    ts = np.arange(0, duration + 1e-9, 1 / rate)
    imu = np.column_stack([ts, _imu_at(ts)])
    times = np.arange(0, duration - 0.05, 1 / scan_hz) + t0     # scans off the IMU grid
    T, R0 = _poses_at(times)
    return times, T, imu, R0.inv().apply(G)                      # gravity no longer along -z


def test_imu_strapdown_reproduces_an_analytic_drive_from_exact_imu():
    times, gt, imu, grav0 = _analytic_drive()
    est = B.imu_only(times, imu, gt[:2], gravity=grav0)
    err_t = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    dist = np.linalg.norm(gt[-1, :3, 3])
    assert dist > 15
    assert err_t.max() < 1e-3, err_t.max()         # 20 m in 3 s: exact to well under a mm
    rot_err = Rotation.from_matrix(np.linalg.inv(est[:, :3, :3]) @ gt[:, :3, :3]).magnitude()
    assert rot_err.max() < 1e-4
    # a wrong gravity direction must show: the test can fail
    bad = B.imu_only(times, imu, gt[:2], gravity=(0, 0, -B.GRAVITY))
    assert np.linalg.norm(bad[-1, :3, 3] - gt[-1, :3, 3]) > 10 * err_t.max()


def test_imu_strapdown_with_a_lever_arm_extrinsic():
    times, gt_imu, imu, grav0 = _analytic_drive()
    T_li = np.eye(4)
    T_li[:3, :3] = Rotation.from_euler("z", 0.05).as_matrix()
    T_li[:3, 3] = [-0.8, 0.3, -0.8]
    # the drive above is the IMU's; the LiDAR rides at inv(T_li) from it, expressed from LiDAR frame 0
    gt_lidar = gt_imu @ np.linalg.inv(T_li)
    gt_lidar = np.linalg.inv(gt_lidar[0]) @ gt_lidar
    grav_l0 = T_li[:3, :3] @ grav0
    est = B.imu_only(times, imu, gt_lidar[:2], gravity=grav_l0, T_lidar_imu=T_li)
    assert np.abs(est[:, :3, 3] - gt_lidar[:, :3, 3]).max() < 1e-3


def test_zero_and_constant_velocity_floors():
    z = B.zero_motion(4)
    assert z.shape == (4, 4, 4) and np.allclose(z, np.eye(4))
    d = np.eye(4)
    d[:3, :3] = Rotation.from_euler("z", 0.1).as_matrix()
    d[:3, 3] = [1, 0, 0]
    cv = B.constant_velocity(d, 5)
    np.testing.assert_allclose(np.linalg.inv(cv[2]) @ cv[3], d, atol=1e-12)
    assert np.allclose(Rotation.from_matrix(cv[4, :3, :3]).as_euler("xyz")[2], 0.4)


def test_lagged_motion_moves_each_pair_by_the_previous_estimate():
    rng = np.random.default_rng(0)
    f2f = [np.eye(4) for _ in range(6)]
    for d in f2f:
        d[:3, :3] = Rotation.from_euler("xyz", rng.normal(0, 0.05, 3)).as_matrix()
        d[:3, 3] = rng.normal(0, 1, 3)
    est = [np.eye(4)]
    for d in f2f:
        est.append(est[-1] @ d)
    cv = B.lagged_motion(np.stack(est))
    assert cv.shape == (7, 4, 4)
    np.testing.assert_allclose(np.linalg.inv(cv[0]) @ cv[1], np.eye(4), atol=1e-12)
    for i in range(1, 6):
        np.testing.assert_allclose(np.linalg.inv(cv[i]) @ cv[i + 1], f2f[i - 1], atol=1e-9)


def test_kiss_options_follow_the_sensor_and_kiss_voxel_rule():
    o = B.kiss_options("hdl64")
    assert (o.max_range, o.voxel_size, o.deskew) == (120.0, 1.2, False)
    o = B.kiss_options("vlp16", max_range=80.0)
    assert (o.max_range, o.voxel_size) == (80.0, 0.8)
    from transfusionodom.errors import UserError

    with pytest.raises(UserError):
        B.kiss_options("os1")


def _box_world_scan(pose: np.ndarray, rng) -> np.ndarray:
    """Points of a textured room-like scene (walls with bumps, ground, pillars) seen from ``pose``."""
    pts = []
    u = rng.uniform(-40, 40, 6000)
    v = rng.uniform(0, 6, 6000)
    for wall in ((0, 15.0), (0, -12.0), (1, 45.0), (1, -35.0)):
        ax, c = wall
        bump = 0.3 * np.sin(u * 0.7) * np.cos(v * 1.3)
        xyz = np.zeros((6000, 3))
        xyz[:, ax] = u
        xyz[:, 1 - ax] = c + bump
        xyz[:, 2] = v - 1.7
        pts.append(xyz)
    gx, gy = rng.uniform(-35, 45, 8000), rng.uniform(-12, 15, 8000)
    pts.append(np.column_stack([gx, gy, -1.7 + 0.1 * np.sin(gx) * np.sin(gy * 0.5)]))
    for cx, cy in ((8, 6), (20, -5), (-10, 4), (30, 9)):
        a = rng.uniform(0, 2 * np.pi, 800)
        h = rng.uniform(-1.7, 3, 800)
        pts.append(np.column_stack([cx + 0.5 * np.cos(a), cy + 0.5 * np.sin(a), h]))
    W = np.concatenate(pts)
    inv = np.linalg.inv(pose)
    L = W @ inv[:3, :3].T + inv[:3, 3]
    return np.column_stack([L, np.zeros(len(L))]).astype(np.float32)


def test_kiss_icp_tracks_a_synthetic_drive_and_beats_zero():
    rng = np.random.default_rng(0)
    n = 12
    gt = B.constant_velocity(np.array([[np.cos(0.02), -np.sin(0.02), 0, 0.8],
                                       [np.sin(0.02), np.cos(0.02), 0, 0.05],
                                       [0, 0, 1, 0], [0, 0, 0, 1]]), n)
    scans = [_box_world_scan(T, rng) for T in gt]
    poses, secs = B.kiss_icp(scans, B.kiss_options("vlp16", threads=1))
    assert poses.shape == (n, 4, 4) and secs.shape == (n,) and np.all(secs > 0)
    err = np.linalg.norm(poses[:, :3, 3] - gt[:, :3, 3], axis=1)
    err_zero = np.linalg.norm(gt[:, :3, 3], axis=1)
    assert err[-1] < 0.25 * err_zero[-1], (err[-1], err_zero[-1])


# ----------------------------------------------------------------------------- command, on a hand-made dataset
def _write_dataset(root, n: int = 14):
    """KITTI layout: scans of a textured scene along the analytic drive, GT (cam0), calib with
    KITTI's Tr, times, and the drive's exact IMU as a pre-aligned imu/00.mat (10 rows a pair)."""
    import scipy.io

    from transfusionodom.geometry import cam_from_velo
    from transfusionodom.io.formats import write_bin, write_calib, write_poses, write_times
    from transfusionodom.io.kitti_calib import kitti_tr

    rng = np.random.default_rng(5)
    times = np.arange(n) * 0.1
    gt, _ = _poses_at(times)
    Tr = kitti_tr("00")
    d = root / "sequences" / "00"
    for i, T in enumerate(gt):
        write_bin(d / "velodyne" / f"{i:06d}.bin", _box_world_scan(T, rng))
    write_times(d / "times.txt", times)
    write_calib(d / "calib.txt", Tr)
    write_poses(root / "poses" / "00.txt", cam_from_velo(gt, Tr))
    rows = np.linspace(0, times[-1], (n - 1) * 10 + 1)
    (root / "imu").mkdir()
    scipy.io.savemat(root / "imu" / "00.mat", {"imu_data_interp": _imu_at(rows)})
    return gt, Tr


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    gt, Tr = _write_dataset(root)
    return root, gt, Tr


@pytest.mark.parametrize("name", ["zero", "constant-velocity", "imu", "kiss-icp"])
def test_baseline_command_writes_kitti_poses_that_evaluate_reads(dataset, tmp_path, name):
    from transfusionodom.cli import main
    from transfusionodom.evaluation.evaluate import evaluate_dirs
    from transfusionodom.geometry import velo_from_cam
    from transfusionodom.io.formats import read_poses

    root, gt, Tr = dataset
    out = tmp_path / name
    argv = ["baseline", name, "--data", str(root), "--seqs", "00", "--out", str(out), "--threads", "1"]
    if name == "imu":
        argv += ["--imu-source", "mat"]
    assert main(argv) == 0
    cam, _ = read_poses(out / "00.txt")
    assert cam.shape == gt.shape
    est = velo_from_cam(cam, Tr)
    secs = np.loadtxt(out / "00_time.txt")
    assert secs.shape == (len(gt),) and np.all(secs >= 0)
    summary = json.loads((out / f"baseline_{name}.json").read_text())
    assert summary["sequences"]["00"]["frames"] == len(gt)
    err_end = np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3])
    travelled = np.linalg.norm(gt[-1, :3, 3])
    if name == "zero":
        assert np.allclose(est, np.eye(4), atol=1e-6)
    elif name == "constant-velocity":
        # online: pair 0 does not move (nothing is known yet), later pairs lag KISS-ICP by one
        np.testing.assert_allclose(np.linalg.inv(est[0]) @ est[1], np.eye(4), atol=1e-6)
        step = np.linalg.norm(gt[1, :3, 3] - gt[0, :3, 3])
        assert err_end < 0.03 * travelled + 1.5 * step, err_end
    elif name == "imu":
        # the .mat holds exact IMU at 100 Hz: strapdown is exact up to the resampling
        assert err_end < 1e-4 * travelled, err_end
    else:
        assert err_end < 0.03 * travelled, err_end          # zero motion is off by 100 %
    res = evaluate_dirs(root / "poses", {name: out}, seqs=["00"], out_dir=tmp_path / "eval", plots=False)
    assert (tmp_path / "eval" / "metrics.json").is_file() and res


def test_baseline_command_refuses_a_missing_dataset(tmp_path):
    from transfusionodom.cli import main

    assert main(["baseline", "zero", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- on the simulator's output
@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory):
    """20 frames of the town preset, noiseless IMU, 512 LiDAR columns (fast)."""
    from transfusionodom.sim.simulate import simulate

    root = tmp_path_factory.mktemp("sim") / "data"
    simulate(root, seqs=("00",), frames=20, seed=3, imu_noise=0.0, columns=512)
    return root


def _run_and_read(name, root, out, *extra):
    from transfusionodom.cli import main
    from transfusionodom.geometry import velo_from_cam
    from transfusionodom.io.formats import read_calib, read_poses

    assert main(["baseline", name, "--data", str(root), "--seqs", "00", "--out", str(out), *extra]) == 0
    Tr = read_calib(root / "sequences" / "00" / "calib.txt")["Tr"]
    est = velo_from_cam(read_poses(out / "00.txt")[0], Tr)
    gt = velo_from_cam(read_poses(root / "poses" / "00.txt")[0], Tr)
    return est, gt


def test_imu_baseline_is_exact_on_the_simulators_noiseless_imu(sim_dataset, tmp_path):
    est, gt = _run_and_read("imu", sim_dataset, tmp_path / "imu")
    travelled = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert travelled > 5.0
    assert err.max() < 1e-3 * max(travelled, 1.0) + 1e-3, (err.max(), travelled)
    rot = Rotation.from_matrix(np.linalg.inv(est[:, :3, :3]) @ gt[:, :3, :3]).magnitude()
    assert rot.max() < 1e-4
    summary = json.loads((tmp_path / "imu" / "baseline_imu.json").read_text())
    assert summary["options"]["gravity"]["00"]["from"].startswith("OXTS")


def test_kiss_icp_beats_zero_on_a_short_simulated_sequence(sim_dataset, tmp_path):
    est, gt = _run_and_read("kiss-icp", sim_dataset, tmp_path / "kiss", "--threads", "1")
    zero, _ = _run_and_read("zero", sim_dataset, tmp_path / "zero")
    err_kiss = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1).mean()
    err_zero = np.linalg.norm(zero[:, :3, 3] - gt[:, :3, 3], axis=1).mean()
    assert err_kiss < 0.5 * err_zero, (err_kiss, err_zero)


def test_constant_velocity_from_a_kiss_icp_folder_equals_running_it(tmp_path):
    """The demo lags KISS-ICP's written estimate instead of registering every scan again."""
    from transfusionodom.evaluation.baselines import write_baseline

    _write_dataset(tmp_path / "data")
    write_baseline("kiss-icp", tmp_path / "data", ["00"], tmp_path / "kiss", log=None)
    write_baseline("constant-velocity", tmp_path / "data", ["00"], tmp_path / "run", log=None)
    write_baseline("constant-velocity", tmp_path / "data", ["00"], tmp_path / "lag", log=None,
                   kiss_dir=tmp_path / "kiss")
    ran, lagged = read_poses(tmp_path / "run" / "00.txt")[0], read_poses(tmp_path / "lag" / "00.txt")[0]
    kiss = read_poses(tmp_path / "kiss" / "00.txt")[0]
    assert ran.shape == lagged.shape == kiss.shape and np.abs(ran - lagged).max() < 1e-9
    assert np.abs(lagged - kiss).max() > 1e-3          # lagged by a pair, not a copy of KISS-ICP
