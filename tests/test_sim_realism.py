"""The simulator's realism options (docs/simulator.md, "Realism options"): sweep, KITTI IMUs,
degenerate stretches, KITTI's beam table and lost returns. All are off by default."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from transfusionodom.cli import main
from transfusionodom.errors import UserError
from transfusionodom.io.formats import read_times
from transfusionodom.sim import Realism, ground_truth, simulate
from transfusionodom.sim.imu import simulate_imu
from transfusionodom.sim.lidar import Lidar, LidarModel, lidar_model
from transfusionodom.sim.raycast import KIND_GROUND, KIND_MISS, cast_rays
from transfusionodom.sim.realism import (HDL64_KITTI_EL, KITTI_R_VELO_IMU, OXTS_NOISE, column_times,
                                         simulate_imu_realistic)
from transfusionodom.sim.simulate import SCAN_PERIOD
from transfusionodom.sim.trajectory import Trajectory

REAL_RAW = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-raw" / "2011_09_26"


def _exact(model: LidarModel) -> LidarModel:
    """The model without noise or dropouts: points are exact hits."""
    return LidarModel(model.name, model.elevation_deg, model.columns, model.max_range, model.min_range,
                      range_noise=0.0, dropout=0.0, grazing_dropout=0.0, dark_dropout=0.0)


# ----------------------------------------------------------------------------- sweep


def test_column_times_follow_kittis_clockwise_sweep_from_behind():
    t = column_times(5.0, 512, SCAN_PERIOD)
    az = np.pi - 2 * np.pi * (np.arange(512) + 0.5) / 512
    assert np.all(np.diff(t) > 0) and np.all(np.diff(az) < 0)          # azimuth decreases with time
    assert abs(np.interp(0.0, az[::-1], t[::-1]) - 5.0) < 1e-9           # facing forward at the scan time
    assert t[0] - (5.0 - SCAN_PERIOD / 2) < SCAN_PERIOD / 500 and (5.0 + SCAN_PERIOD / 2) - t[-1] < SCAN_PERIOD / 500


def test_sweep_while_turning_shifts_points_by_the_yaw_of_their_column_time():
    """A sensor turning in place at 1 rad/s: each column's points lie on the world's surfaces when
    placed with the pose at that column's time (KITTI's convention), not with the scan-time pose."""
    sc = ground_truth("00", 5, seed=5151)
    p0 = sc.trajectory.position(0.0)[0]
    w = 1.0
    tk = np.linspace(-1.0, 1.0, 201)
    traj = Trajectory(tk, np.tile(p0, (len(tk), 1)), np.c_[np.zeros((len(tk), 2)), 0.3 + w * tk])
    lid = Lidar(_exact(lidar_model("hdl64", 256)))
    T_cols = traj.pose(column_times(0.0, 256, SCAN_PERIOD))
    pts = lid.scan(sc.world, T_cols, np.random.default_rng(0))[:, :3].astype(np.float64)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    t_pt = -SCAN_PERIOD * az / (2 * np.pi)             # t_start + (pi - az)/(2 pi) period, scan time 0

    def residual(times):
        T = traj.pose(times)
        world = np.einsum("nij,nj->ni", T[:, :3, :3], pts) + T[:, :3, 3]
        d = world - p0
        r = np.linalg.norm(d, axis=1)
        hit = cast_rays(sc.world, p0, d / r[:, None], 200.0)
        return np.abs(hit["t"] - r), hit["kind"]

    res_ok, kind = residual(t_pt)
    res_snap, _ = residual(np.zeros_like(t_pt))
    walls = (kind != KIND_GROUND) & (kind != KIND_MISS) & (np.linalg.norm(pts, axis=1) < 40)
    assert walls.sum() > 200
    assert np.median(res_ok[walls]) < 2e-3
    back = walls & (np.abs(az) > np.deg2rad(120))
    front = walls & (np.abs(az) < np.deg2rad(20))
    assert back.sum() > 20 and front.sum() > 20
    # the scan-time pose is right facing forward and wrong behind, by the yaw turned in between
    assert np.median(res_snap[front]) < 0.2 * np.median(res_snap[back])
    assert np.median(res_snap[back]) > 0.05


def test_sweep_writes_kitti_start_end_timestamps_that_bracket_the_scan(tmp_path):
    out = tmp_path / "ds"
    simulate(out, seqs=["00"], frames=4, seed=5151, columns=64, realism=Realism(sweep=True))
    vel = out / "raw" / "2000_01_01_drive_0000_sync" / "velodyne_points"

    def parse(name):
        lines = (vel / name).read_text().splitlines()
        t0 = dt.datetime(2000, 1, 1, 12)
        return np.array([(dt.datetime.strptime(s[:26], "%Y-%m-%d %H:%M:%S.%f") - t0).total_seconds() for s in lines])

    start, mid, end = parse("timestamps_start.txt"), parse("timestamps.txt"), parse("timestamps_end.txt")
    times = read_times(out / "sequences" / "00" / "times.txt")
    assert len(start) == len(end) == len(mid) == 4
    assert np.allclose(mid, times, atol=1e-6)
    assert np.all(start < mid) and np.all(mid < end)
    assert np.allclose(end - start, SCAN_PERIOD, atol=1e-6)
    assert np.all(np.abs(start[1:] - end[:-1]) < 2e-3)            # sweeps follow each other


def test_realism_defaults_are_off_and_bad_values_refused():
    assert Realism().is_default() and not Realism(sweep=True).is_default()
    with pytest.raises(UserError):
        Realism(imu_rate=50)
    with pytest.raises(UserError):
        Realism.from_dict({"sweeeep": True})


def test_cli_switches_reach_the_dataset(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["simulate", "--out", str(out), "--frames", "3", "--columns", "32", "--workers", "1",
               "--seed", "5151", "--sweep", "--imu-rate", "10", "--beams", "kitti"])
    assert rc == 0
    import json

    meta = json.loads((out / "dataset.json").read_text())
    assert meta["realism"]["sweep"] and meta["realism"]["imu_rate"] == 10 and meta["realism"]["beams"] == "kitti"
    assert meta["sequences"]["00"]["imu_samples"] == 3
    assert (out / "raw" / "2000_01_01_drive_0000_sync" / "velodyne_points" / "timestamps_start.txt").is_file()
    assert main(["simulate", "--out", str(tmp_path / "bad"), "--frames", "3", "--imu-rate", "7"]) == 2


# ----------------------------------------------------------------------------- IMU


def test_sync_imu_has_ten_samples_a_second_at_the_scans():
    sc = ground_truth("00", 60, seed=5151, realism=Realism(imu_rate=10))
    t = sc.imu_times
    assert len(t) == 60
    assert np.all(np.abs(t - sc.times) <= 2e-3 + 1e-12)
    for a in (1.0, 2.0, 3.0, 4.0):
        assert 9 <= np.sum((t >= a) & (t < a + 1.0)) <= 11
    assert t[0] <= sc.times[0] and t[-1] >= sc.times[-1]
    default = ground_truth("00", 60, seed=5151)
    assert 95 <= np.sum((default.imu_times >= 1.0) & (default.imu_times < 2.0)) <= 110


def test_imu_latency_and_extrinsic():
    sc = ground_truth("00", 40, seed=5151)
    t = sc.imu_times[10:-10]
    exact = simulate_imu(sc.trajectory, t, None, np.random.default_rng(0))
    late = simulate_imu_realistic(sc.trajectory, t, None, np.random.default_rng(0), latency=0.01)
    before = simulate_imu(sc.trajectory, t - 0.01, None, np.random.default_rng(0))
    assert np.allclose(late[:, 0], t) and np.allclose(late[:, 1:], before[:, 1:], atol=1e-9)
    assert np.abs(late[:, 6] - exact[:, 6]).max() > 1e-5              # the lag shows while turning
    ext = simulate_imu_realistic(sc.trajectory, t, None, np.random.default_rng(0), extrinsic=True)
    assert np.allclose(ext[:, 4:7], exact[:, 4:7] @ KITTI_R_VELO_IMU, atol=1e-12)
    # specific force of the IMU's own point: the lever arm and rotation change it, but only a little
    d = np.linalg.norm(ext[:, 1:4] - exact[:, 1:4] @ KITTI_R_VELO_IMU, axis=1)
    assert d.max() < 1.0 and d.max() > 1e-4


def test_oxts_profile_noise_level():
    sc = ground_truth("00", 100, seed=5151)
    rows = simulate_imu_realistic(sc.trajectory, sc.imu_times, OXTS_NOISE, np.random.default_rng(1))
    exact = simulate_imu(sc.trajectory, sc.imu_times, None, np.random.default_rng(1))
    err = rows[:, 4:7] - exact[:, 4:7]
    white = np.diff(err, axis=0).std() / np.sqrt(2)
    assert 0.8 < white / (OXTS_NOISE.gyro_noise_density * 10.0) < 1.2


# ----------------------------------------------------------------------------- degenerate stretches


def _eig_along_road(sc, i):
    """(smallest / largest eigenvalue of sum n n^T, |cos| of its eigenvector with the heading)."""
    T = sc.trajectory.pose(sc.times[i])[0]
    m = lidar_model("hdl64", 512)
    dirs = Lidar(m).dirs @ T[:3, :3].T
    hit = cast_rays(sc.world, T[:3, 3], dirs, m.max_range)
    n = hit["normal"][np.isfinite(hit["t"])]
    lam, vec = np.linalg.eigh(n.T @ n)
    v = sc.trajectory.velocity(sc.times[i])[0]
    return lam[0] / lam[-1], abs(vec[:, 0] @ v) / np.linalg.norm(v)


def test_tunnel_makes_point_to_plane_degenerate_along_the_road():
    deg = ground_truth("00", 250, seed=5151, realism=Realism(degenerate=True))
    tunnels = [(a, b) for k, a, b in deg.world.stretches if k == "tunnel"]
    assert tunnels, deg.world.stretches
    a, b = tunnels[0]
    tk = np.linspace(deg.trajectory.t_min, deg.times[-1], 4000)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(deg.trajectory.position(tk)[:, :2], axis=0), axis=1))]
    t_mid = np.interp(0.5 * (a + b), arc, tk)
    i = int(np.argmin(np.abs(deg.times - t_mid)))
    ratio, along = _eig_along_road(deg, i)
    plain = ground_truth("00", 250, seed=5151)
    ratio_plain, _ = _eig_along_road(plain, i)
    assert ratio < 1e-2 and along > 0.95           # measured 4e-3 (plain town there: 0.1-0.26)
    assert ratio_plain > 10 * ratio
    assert any(k == "tunnel-wall" for k in deg.world.labels)


# ----------------------------------------------------------------------------- beams and returns


def test_kitti_beam_table_and_points_on_its_cones():
    el = np.array(HDL64_KITTI_EL)
    assert len(el) == 64 and el[0] == 2.0 and abs(el[31] + 8.33) < 1e-9 and abs(el[-1] + 24.33) < 1e-9
    assert np.allclose(np.diff(el[:32]), -10.33 / 31, atol=2e-4) and np.allclose(np.diff(el[32:]), -0.5, atol=2e-4)
    sc = ground_truth("00", 2, seed=5151)
    m = _exact(lidar_model("hdl64", 256, HDL64_KITTI_EL))
    pts = Lidar(m).scan(sc.world, sc.trajectory.pose(0.0)[0], np.random.default_rng(0))
    e = np.degrees(np.arcsin(pts[:, 2] / np.linalg.norm(pts[:, :3], axis=1)))
    assert np.abs(e[:, None] - el[None, :]).min(axis=1).max() < 0.01


@pytest.mark.skipif(not REAL_RAW.is_dir(), reason="../shared/data/kitti-raw not present")
def test_kitti_table_matches_the_real_scans_rings():
    """KITTI stores a scan ring by ring (azimuth increasing, wrapping behind): per-ring median
    elevations give the real blocks' spacing (1/3 and 1/2 deg) and ends (per-laser calibration: ~0.6 deg slack)."""
    p = np.fromfile(REAL_RAW / "2011_09_26_drive_0048_sync" / "velodyne_points" / "data" / "0000000000.bin",
                    np.float32).reshape(-1, 4).astype(np.float64)
    p = p[np.linalg.norm(p[:, :3], axis=1) > 1.0]
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.degrees(np.arcsin(p[:, 2] / np.linalg.norm(p[:, :3], axis=1)))
    rings = np.split(el, np.where(np.diff(az) < -np.pi)[0] + 1)[1:]
    med = np.array([np.median(r) for r in rings])
    assert len(med) == 64
    table = np.array(HDL64_KITTI_EL)
    up, low = (med[0] - med[31]) / 31, (med[32] - med[63]) / 31
    assert abs(up - (table[0] - table[31]) / 31) < 0.015 and abs(low - (table[32] - table[63]) / 31) < 0.015
    assert abs(med[0] - table[0]) < 1.0 and abs(med[-1] - table[-1]) < 1.0


def test_losses_drop_far_dark_returns_and_glass_but_keep_near_ones():
    sc = ground_truth("00", 2, seed=5151)
    T = sc.trajectory.pose(0.0)[0]
    lid = Lidar(lidar_model("hdl64", 512))
    a = lid.scan(sc.world, T, np.random.default_rng(3))
    b = lid.scan(sc.world, T, np.random.default_rng(3), losses=True)
    ra, rb = np.linalg.norm(a[:, :3], axis=1), np.linalg.norm(b[:, :3], axis=1)
    assert np.sum(rb < 12) > 0.95 * np.sum(ra < 12)
    far_a, far_b = np.sum((ra > 45) & (a[:, 2] < -1.0)), np.sum((rb > 45) & (b[:, 2] < -1.0))
    assert far_a > 50 and far_b < 0.5 * far_a          # far ground (dark asphalt/grass) fades out


# ----------------------------------------------------------------------------- vibration


def test_body_vibration_has_its_rate_level_and_band_and_stops_at_a_standstill():
    from transfusionodom.sim.realism import VIBRATION_BAND, VIBRATION_RATE_RMS, body_vibration

    t = np.arange(0.0, 40.0, 0.005)
    speed = np.where(t < 20.0, 15.0, 0.0)
    ang = body_vibration(np.random.default_rng(3), t, speed)
    rate = np.gradient(ang, t, axis=0)
    moving, still = t < 20.0, t >= 20.0
    rms = np.sqrt((rate[moving][200:-200] ** 2).mean(0))
    assert np.allclose(rms, VIBRATION_RATE_RMS, rtol=0.1)
    assert np.abs(ang[still]).max() == 0.0
    assert np.abs(ang).max() < np.deg2rad(0.1)                      # small angles, large rates
    spec = np.abs(np.fft.rfft(ang[moving], axis=0)) ** 2
    f = np.fft.rfftfreq(moving.sum(), 0.005)
    inside = (f >= VIBRATION_BAND[0] - 0.5) & (f <= VIBRATION_BAND[1] + 0.5)
    assert spec[inside].sum() > 0.95 * spec.sum()


def test_vibration_is_aliased_by_a_10_hz_gyro_but_leaves_the_drive_unchanged():
    plain = ground_truth("00", 80, seed=5151, realism=Realism(imu_rate=10))
    vib = ground_truth("00", 80, seed=5151, realism=Realism(imu_rate=10, vibration=True))
    p0, p1 = plain.trajectory.position(plain.times), vib.trajectory.position(vib.times)
    assert np.abs(p0 - p1).max() < 1e-6                               # the same drive, own random stream
    assert np.array_equal(plain.imu_times, vib.imu_times)
    # ... through the same world: built along the same path whatever the trajectory's knot spacing
    assert np.array_equal(plain.world.prims, vib.world.prims) and plain.world.labels == vib.world.labels
    assert np.array_equal(plain.world.grid.height, vib.world.grid.height)

    def gyro_error(sc):   # trapezoid of the two scan-time samples against the true relative rotation
        w = simulate_imu(sc.trajectory, sc.times, None, np.random.default_rng(0))[:, 4:7]
        P = sc.poses()
        e = []
        for i in range(len(sc.times) - 1):
            R = P[i, :3, :3].T @ P[i + 1, :3, :3]
            true = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
            e.append(true - 0.5 * (w[i] + w[i + 1]) * (sc.times[i + 1] - sc.times[i]))
        return np.sqrt(np.mean(np.square(e), 0))

    e0, e1 = gyro_error(plain), gyro_error(vib)
    assert e1[0] > 2 * e0[0] and e1[1] > 2 * e0[1]                   # roll and pitch
