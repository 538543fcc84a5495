"""The simulator: determinism, IMU-trajectory consistency, LiDAR geometry, camera, layouts, refusals."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from transfusionodom.cli import main
from transfusionodom.io.formats import read_bin, read_calib, read_poses, read_times
from transfusionodom.io.kitti_calib import kitti_tr
from transfusionodom.sim import bench_simulator, ground_truth, simulate
from transfusionodom.sim.lidar import Lidar, lidar_model
from transfusionodom.sim.raycast import KIND_BOX, KIND_CYLINDER, KIND_GROUND, KIND_SPHERE, cast_rays

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """One small KITTI-layout dataset with the camera: 3 frames, 512 columns, seed 0."""
    out = tmp_path_factory.mktemp("sim") / "ds"
    simulate(out, seqs=["00"], frames=3, seed=0, camera=True, columns=512)
    return out


def test_same_seed_gives_same_bytes_and_another_seed_differs(tiny, tmp_path):
    again = tmp_path / "again"
    simulate(again, seqs=["00"], frames=3, seed=0, camera=True, columns=512)
    a, b = _tree_bytes(tiny), _tree_bytes(again)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    other = tmp_path / "other"
    simulate(other, seqs=["00"], frames=3, seed=1, camera=True, columns=512)
    c = _tree_bytes(other)
    scan = "sequences/00/velodyne/000001.bin"
    assert c[scan] != a[scan] and c["poses/00.txt"] != a["poses/00.txt"]
    # different seeds build different worlds
    w0, w1 = ground_truth("00", 3, 0).world, ground_truth("00", 3, 1).world
    assert w0.prims.shape != w1.prims.shape or not np.allclose(w0.prims, w1.prims)


def _interval(imu: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """IMU rows in [t0, t1] with the ends linearly interpolated onto t0 and t1."""
    inside = imu[(imu[:, 0] > t0) & (imu[:, 0] < t1)]
    ends = np.stack([np.array([t] + [np.interp(t, imu[:, 0], imu[:, c]) for c in range(1, 7)]) for t in (t0, t1)])
    return np.vstack([ends[:1], inside, ends[1:]])


def _integrate(rows: np.ndarray, v0_body: np.ndarray, g_body0: np.ndarray):
    """Rotation and translation of the body at the last row in the frame of the first (midpoint rule)."""
    R = np.eye(3)
    p = np.zeros(3)
    v = v0_body.copy()
    for a, b in zip(rows[:-1], rows[1:]):
        dt = b[0] - a[0]
        Ra = R
        R = R @ Rotation.from_rotvec(0.5 * (a[4:7] + b[4:7]) * dt).as_matrix()
        acc_a = Ra @ a[1:4] + g_body0
        acc_b = R @ b[1:4] + g_body0
        p = p + v * dt + (2 * acc_a + acc_b) / 6 * dt * dt
        v = v + 0.5 * (acc_a + acc_b) * dt
    return R, p


def test_noiseless_imu_integrates_to_the_ground_truth_relative_pose():
    sc = ground_truth("07", 40, seed=3)
    imu = sc.imu(None, np.random.default_rng(0))
    T = sc.trajectory.pose(sc.times)
    v = sc.trajectory.velocity(sc.times)
    speeds = np.linalg.norm(v, axis=1)
    assert speeds.max() > 1.0  # the test needs motion
    rot_err, trans_err = [], []
    for i in range(len(sc.times) - 1):
        rows = _interval(imu, sc.times[i], sc.times[i + 1])
        Ri = T[i, :3, :3]
        R, p = _integrate(rows, Ri.T @ v[i], Ri.T @ np.array([0, 0, -9.81]))
        rel = np.linalg.inv(T[i]) @ T[i + 1]
        rot_err.append(np.linalg.norm(Rotation.from_matrix(R.T @ rel[:3, :3]).as_rotvec()))
        trans_err.append(np.linalg.norm(p - rel[:3, 3]))
    assert max(rot_err) < 1e-4     # the requirement is 1e-3 rad; measured ~5e-6
    assert max(trans_err) < 1e-3   # m; measured ~3e-6


def test_imu_clock_puts_10_to_13_samples_between_scans_and_noise_has_the_set_level():
    sc = ground_truth("00", 60, seed=5)
    t = sc.imu_times
    counts = [np.count_nonzero((t >= a) & (t <= b)) for a, b in zip(sc.times[:-1], sc.times[1:])]
    assert min(counts) >= 10 and max(counts) <= 13 and len(set(counts)) >= 2
    clean = sc.imu(None, np.random.default_rng(1))
    from transfusionodom.sim.imu import ImuNoise

    noisy = sc.imu(ImuNoise(), np.random.default_rng(1))
    d = noisy[:, 1:] - clean[:, 1:]
    assert 0.1 < d[:, :3].std() < 0.35      # 0.02 m/s^2/sqrt(Hz) at 100 Hz: ~0.2 m/s^2
    assert 5e-4 < d[:, 3:].std() < 3e-3     # 1e-4 rad/s/sqrt(Hz): ~1e-3 rad/s
    # at rest or not, the accelerometer feels gravity: |f| ~ 9.81
    assert abs(np.linalg.norm(clean[:, 1:4], axis=1).mean() - 9.81) < 0.5


def _signed_distance(world, pts: np.ndarray, kind: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Distance of world points to the surface they were reported on."""
    out = np.full(len(pts), np.nan)
    g = kind == KIND_GROUND
    out[g] = pts[g, 2] - world.grid.height_at(pts[g, 0], pts[g, 1])
    for k in np.nonzero(~g)[0]:
        p = world.prims[idx[k]]
        x, y, z = pts[k] - [p[1], p[2], 0.0]
        if kind[k] == KIND_BOX:
            lx, ly = p[7] * x + p[8] * y, -p[8] * x + p[7] * y
            out[k] = max(abs(lx) - p[5], abs(ly) - p[6], p[3] - z, z - p[4])
        elif kind[k] == KIND_CYLINDER:
            out[k] = max(np.hypot(x, y) - p[5], z - p[4])
        elif kind[k] == KIND_SPHERE:
            out[k] = np.linalg.norm([x, y, z - p[3]]) - p[5]
    return out


def test_lidar_returns_lie_on_the_worlds_surfaces_within_the_noise():
    sc = ground_truth("00", 30, seed=2)
    T = sc.trajectory.pose(sc.times[20:21])[0]
    model = lidar_model("hdl64", columns=512)
    lid = Lidar(model)
    hit = cast_rays(sc.world, T[:3, 3], lid.dirs @ T[:3, :3].T, model.max_range)
    ok = np.isfinite(hit["t"])
    pts_w = T[:3, 3] + (lid.dirs @ T[:3, :3].T)[ok] * hit["t"][ok, None]
    d = _signed_distance(sc.world, pts_w, hit["kind"][ok], hit["index"][ok])
    kinds = set(np.unique(hit["kind"][ok]).tolist())
    assert {KIND_GROUND, KIND_BOX} <= kinds
    assert np.nanmax(np.abs(d)) < 2e-3                     # exact hits are on the surfaces
    ground = hit["kind"][ok] == KIND_GROUND
    assert np.abs(d[ground]).max() < 1e-3                   # ground z equals the height field
    # the written (noisy) scan: range errors have the model's spread
    pts = lid.scan(sc.world, T, np.random.default_rng(0))
    r = np.linalg.norm(pts[:, :3], axis=1)
    dirs = pts[:, :3] / r[:, None]
    exact = cast_rays(sc.world, T[:3, 3], dirs @ T[:3, :3].T, model.max_range)["t"]
    err = r - exact
    err = err[np.isfinite(err)]
    assert 0.5 * model.range_noise < np.median(np.abs(err)) / 0.6745 < 1.5 * model.range_noise
    assert np.mean(np.abs(err) < 5 * model.range_noise) > 0.98


@pytest.mark.parametrize("name, expect_min", [("hdl64", 60), ("vlp16", 14)])
def test_scan_fills_the_expected_beams(name, expect_min):
    sc = ground_truth("00", 30, seed=4)
    model = lidar_model(name)
    pts = Lidar(model).scan(sc.world, sc.trajectory.pose(sc.times[10:11])[0], np.random.default_rng(0))
    el = np.rad2deg(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    beams = np.asarray(model.elevation_deg)
    nearest = np.abs(el[:, None] - beams[None]).argmin(1)
    assert np.abs(el - beams[nearest]).max() < 0.01          # every point on a beam's cone
    rings = np.unique(nearest)
    assert len(rings) >= expect_min
    assert set(np.nonzero(beams < -3.0)[0]) <= set(rings)     # beams towards the ground always return
    if name == "hdl64":
        assert 80_000 < len(pts) < 64 * 2048                  # ~100k returns like KITTI
        # spherical projection (64 rows over +3..-25 deg, as in preprocessing): each returning
        # beam fills its own row (the lower block's 0.5 deg spacing skips some 0.44 deg rows)
        rows = np.floor((3.0 - el) / 28.0 * 64).astype(int)
        expected = np.floor((3.0 - beams[rings]) / 28.0 * 64).astype(int)
        assert set(np.unique(rows)) == set(expected) and len(expected) >= 52


def test_camera_depth_agrees_with_the_lidar_where_both_see_the_point(tiny):
    from PIL import Image

    seq = tiny / "sequences" / "00"
    calib = read_calib(seq / "calib.txt")
    K = calib["P2"][:, :3]
    depth = np.asarray(Image.open(seq / "depth" / "000001.png")).astype(np.float64) / 1000.0
    rgb = np.asarray(Image.open(seq / "image_2" / "000001.png"))
    assert rgb.shape == depth.shape + (3,) and rgb.dtype == np.uint8
    assert (depth > 0).mean() > 0.4 and rgb.std() > 10
    pts = read_bin(seq / "velodyne" / "000001.bin")
    pc = (calib["Tr"] @ np.c_[pts[:, :3], np.ones(len(pts))].T).T[:, :3]
    front = pc[:, 2] > 1.0
    uv = (K @ pc[front].T).T
    uv = uv[:, :2] / uv[:, 2:3]
    z = pc[front, 2]
    H, W = depth.shape
    centre = np.abs(uv - (np.floor(uv) + 0.5)).max(1) < 0.15
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) & centre
    u, v = np.floor(uv[inside]).astype(int).T
    zc, zl = depth[v, u], z[inside]
    seen = zc > 0
    assert seen.sum() >= 30
    agree = np.abs(zc[seen] - zl[seen]) < 0.05 + 0.02 * zl[seen]
    assert agree.mean() > 0.85


def test_kitti_layout_with_oxts(tiny):
    seq = tiny / "sequences" / "00"
    times = read_times(seq / "times.txt")
    assert len(times) == 3 and times[0] == 0.0
    assert len(list((seq / "velodyne").glob("*.bin"))) == 3
    Tr = read_calib(seq / "calib.txt")["Tr"]
    assert np.allclose(Tr, kitti_tr("00"), atol=1e-9)
    poses, _ = read_poses(tiny / "poses" / "00.txt")
    gt = ground_truth("00", 3, 0).poses()
    assert np.allclose(poses, Tr @ gt @ np.linalg.inv(Tr), atol=1e-6)
    drives = json.loads((tiny / "raw" / "drives.json").read_text())
    drive = tiny / "raw" / drives["00"]["drive"]
    assert drives["00"]["start_frame"] == 0
    stamps = (drive / "oxts" / "timestamps.txt").read_text().splitlines()
    files = sorted((drive / "oxts" / "data").glob("*.txt"))
    assert len(stamps) == len(files) >= 20 and files[0].name == "0000000000.txt"
    assert all(re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{9}", s) for s in stamps)
    row = np.array(files[5].read_text().split(), dtype=float)
    assert row.size == 30 and abs(row[0] - 49.011) < 0.01 and abs(np.linalg.norm(row[11:14]) - 9.81) < 1.0
    vel = (drive / "velodyne_points" / "timestamps.txt").read_text().splitlines()
    assert vel[0] == "2000-01-01 12:00:00.000000000" and len(vel) == 3
    meta = json.loads((tiny / "dataset.json").read_text())
    assert meta["seed"] == 0 and meta["preset"] == "town" and meta["lidar"]["beams"] == 64
    assert "LiDAR" in meta["imu"]["frame"] and meta["seq_to_drive"]["00"]["drive"] == drives["00"]["drive"]


def test_gazebo_layout(tmp_path):
    out = tmp_path / "gz"
    simulate(out, seqs=["s1"], frames=3, seed=0, camera=True, layout="gazebo", columns=256,
             image_size=(24, 80))
    d = out / "s1"
    gt = np.loadtxt(d / "groundtruth.txt", comments="#")
    imu = np.loadtxt(d / "imu.txt", comments="#")
    assert gt.shape == (3, 8) and imu.shape[1] == 7
    assert np.allclose(np.linalg.norm(gt[:, 4:], axis=1), 1.0)
    names = sorted(p.stem for p in (d / "velodyne").glob("*.pcd"))
    assert names == [f"{t:.6f}" for t in gt[:, 0]]
    assert sorted(p.stem for p in (d / "rgb").glob("*.png")) == names == sorted(p.stem for p in (d / "depth").glob("*.png"))
    raw = (d / "velodyne" / f"{names[1]}.pcd").read_bytes()
    head, _, body = raw.partition(b"DATA binary\n")
    n = int(re.search(rb"POINTS (\d+)", head).group(1))
    assert len(body) == 16 * n and n > 1000
    assert json.loads((out / "dataset.json").read_text())["lidar"]["name"] == "vlp16"


def _cli(args, capsys):
    code = main(["simulate", *args])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def test_refusals_are_one_line_exit_2_and_write_nothing(tmp_path, capsys):
    out = tmp_path / "x"
    for args in (["--preset", "city"], ["--frames", "1"], ["--layout", "rosbag"],
                 ["--preset", "kitti-replay", "--seqs", "04", "--kitti-root", str(tmp_path / "nokitti")],
                 ["--real-imu"]):
        code, err = _cli(["--out", str(out), "--frames", "2", *args] if "--frames" not in args
                         else ["--out", str(out), *args], capsys)
        assert code == 2 and len(err) == 1 and "error" in err[0], (args, err)
        assert not out.exists()
    existing = tmp_path / "ds"
    existing.mkdir()
    (existing / "dataset.json").write_text("{}")
    code, err = _cli(["--out", str(existing), "--frames", "2", "--columns", "64"], capsys)
    assert code == 2 and "--overwrite" in err[0] and (existing / "dataset.json").read_text() == "{}"
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    code, err = _cli(["--out", str(other), "--frames", "2", "--overwrite"], capsys)
    assert code == 2 and (other / "notes.txt").read_text() == "keep"


def test_overwrite_replaces_a_dataset(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "dataset.json").write_text("{}")
    code = main(["simulate", "--out", str(out), "--frames", "2", "--columns", "64", "--overwrite", "--workers", "1"])
    assert code == 0 and json.loads((out / "dataset.json").read_text())["frames"] == 2


@pytest.mark.skipif(not (KITTI / "poses" / "04.txt").is_file(), reason=f"real KITTI samples not found at {KITTI}")
def test_kitti_replay_follows_the_real_trajectory_and_real_imu(tmp_path):
    out = tmp_path / "replay"
    simulate(out, seqs=["04"], frames=12, preset="kitti-replay", real_imu=True, columns=128, kitti_root=KITTI)
    est, _ = read_poses(out / "poses" / "04.txt")
    real, _ = read_poses(KITTI / "poses" / "04.txt")
    Tr = read_calib(out / "sequences" / "04" / "calib.txt")["Tr"]
    assert np.allclose(Tr, kitti_tr("04"))
    moved = np.linalg.norm(real[11, :3, 3])
    assert moved > 5.0
    assert np.abs(est[:, :3, 3] - real[:12, :3, 3]).max() < 0.05  # m: only the light smoothing differs
    from scipy.io import loadmat

    mat = loadmat(KITTI / "imu" / "04.mat")["imu_data_interp"]
    drive = json.loads((out / "raw" / "drives.json").read_text())["04"]["drive"]
    files = sorted((out / "raw" / drive / "oxts" / "data").glob("*.txt"))
    assert len(files) == 11 * 10 + 1
    row = np.array(files[37].read_text().split(), dtype=float)
    assert np.allclose(row[11:14], mat[37, :3], atol=1e-6) and np.allclose(row[17:20], mat[37, 3:], atol=1e-6)


def test_bench_simulator_reports_scans_per_second():
    r = bench_simulator(scans=2, lidar="vlp16")
    assert r["scans_per_s"] > 0 and r["points_per_scan"] > 1000


@pytest.mark.slow
def test_output_does_not_depend_on_the_number_of_workers(tmp_path):
    a, b = tmp_path / "w1", tmp_path / "w2"
    simulate(a, seqs=["00", "01"], frames=3, columns=256, workers=1)
    simulate(b, seqs=["00", "01"], frames=3, columns=256, workers=2)
    assert _tree_bytes(a) == _tree_bytes(b)
