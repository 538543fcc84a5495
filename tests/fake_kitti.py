"""A tiny fake KITTI data set (odometry layout + raw OXTS + optional .mat / images) for tests.

The scans are ray-cast against a ground plane and walls along a road, the trajectory
drives forward (+x of the Velodyne) while yawing slowly, and the IMU is a signal
*linear in time* so that Savitzky-Golay filtering and linear resampling reproduce it
exactly: ``imu_signal(t)`` is what every resampled IMU row at time t must equal.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from transfusionodom.io import formats
from transfusionodom.io.kitti_calib import kitti_tr

DRIVE = "2011_01_01_drive_0001"
DAY_OFFSET = 12 * 3600.0 + 0.123456     # raw clock: seconds since midnight of 2011-01-01


def imu_signal(t: np.ndarray) -> np.ndarray:
    """(K,) s -> (K, 6) [ax, ay, az, wx, wy, wz]; linear in t."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    a0 = np.array([0.3, -0.1, 9.81, 0.01, -0.02, 0.05])
    a1 = np.array([0.05, 0.02, -0.01, 0.001, 0.002, 0.01])
    return a0 + a1 * t


def velo_poses(n: int, speed: float = 8.0, yaw_rate: float = 0.05, dt: float = 0.1) -> np.ndarray:
    """(n, 4, 4) LiDAR poses in the LiDAR frame of frame 0: forward along x, slow yaw, slight climb."""
    T = np.tile(np.eye(4), (n, 1, 1))
    yaw, pos = 0.0, np.zeros(3)
    for i in range(1, n):
        yaw += yaw_rate * dt
        pos = pos + speed * dt * np.array([np.cos(yaw), np.sin(yaw), 0.01])
        c, s = np.cos(yaw), np.sin(yaw)
        T[i, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[i, :3, 3] = pos
    return T


def scan_at(T: np.ndarray, beams: int = 16, cols: int = 180, rng=None) -> np.ndarray:
    """Ray-cast a scan (K, 4) float32 in the sensor frame: ground z=-1.7, walls y=+-9, far wall x=200."""
    el = np.radians(np.linspace(2.0, -24.0, beams))
    az = np.linspace(-np.pi, np.pi, cols, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    dw = d @ T[:3, :3].T                                       # directions in the world
    o = T[:3, 3]
    ts = []
    for axis, value in ((2, -1.7), (1, 9.0), (1, -9.0), (0, 200.0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - o[axis]) / dw[:, axis]
        ts.append(np.where(t > 0.5, t, np.inf))
    t = np.min(ts, axis=0)
    keep = np.isfinite(t) & (t < 110)
    pts = d[keep] * t[keep, None]
    if rng is not None:
        pts = pts + rng.normal(0, 0.005, pts.shape)
    refl = np.full((len(pts), 1), 0.5)
    return np.hstack([pts, refl]).astype(np.float32)


def _stamp(sec: float) -> str:
    ns = int(round(sec * 1e9))
    s, frac = divmod(ns, 10**9)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"2011-01-01 {h:02d}:{m:02d}:{s:02d}.{frac:09d}"


def write_oxts(drive_dir: Path, t_seq: np.ndarray, start_frame: int, times: np.ndarray,
               drop: list[tuple[float, float]] = (), backwards_at: int | None = None) -> None:
    """Raw OXTS layout: oxts/timestamps.txt + data/*.txt (30 fields) and velodyne_points/timestamps.txt."""
    keep = np.ones(len(t_seq), bool)
    for a, b in drop:
        keep &= ~((t_seq > a) & (t_seq < b))
    t_seq = t_seq[keep]
    vals = imu_signal(t_seq)
    raw = t_seq + DAY_OFFSET
    if backwards_at is not None:
        raw[backwards_at] = raw[backwards_at - 2]
    import shutil

    shutil.rmtree(drive_dir / "oxts", ignore_errors=True)
    (drive_dir / "oxts" / "data").mkdir(parents=True)
    (drive_dir / "oxts" / "timestamps.txt").write_text("".join(_stamp(s) + "\n" for s in raw))
    for k, v in enumerate(vals):
        f = np.zeros(30)
        f[11:14], f[17:20] = v[:3], v[3:]
        (drive_dir / "oxts" / "data" / f"{k:010d}.txt").write_text(" ".join(f"{x:.9f}" for x in f) + "\n")
    pre = times[0] - 0.1 * np.arange(start_frame, 0, -1)
    velo = np.r_[pre, times] + DAY_OFFSET
    (drive_dir / "velodyne_points").mkdir(parents=True, exist_ok=True)
    (drive_dir / "velodyne_points" / "timestamps.txt").write_text("".join(_stamp(s) + "\n" for s in velo))


def make_kitti(root: Path, seqs=("00",), n: int = 12, start_frame: int = 3, imu: str = "oxts",
               drop: list[tuple[float, float]] = (), images: bool = False, seed: int = 0,
               empty_scan: int | None = None, Tr: np.ndarray | None = None) -> Path:
    """Write a fake data set under ``root``; returns root. ``imu``: oxts | mat | both | none."""
    import scipy.io

    rng = np.random.default_rng(seed)
    Tr = kitti_tr("00") if Tr is None else Tr
    table = {}
    for k, seq in enumerate(seqs):
        sd = root / "sequences" / seq
        (sd / "velodyne").mkdir(parents=True, exist_ok=True)
        times = 0.1 * np.arange(n) + 0.002 * np.sin(np.arange(n)) + 0.05 * k
        T = velo_poses(n, yaw_rate=0.05 * (k + 1))
        for i in range(n):
            pts = scan_at(T[i], rng=rng)
            if empty_scan is not None and i == empty_scan:
                pts = np.full((5, 4), np.nan, np.float32)
            formats.write_bin(sd / "velodyne" / f"{i:06d}.bin", pts)
        formats.write_times(sd / "times.txt", times)
        formats.write_calib(sd / "calib.txt", Tr)
        formats.write_poses(root / "poses" / f"{seq}.txt", Tr @ T @ np.linalg.inv(Tr))   # cam0 like KITTI
        if images:
            from PIL import Image

            (sd / "image_2").mkdir(exist_ok=True)
            (sd / "depth").mkdir(exist_ok=True)
            for i in range(n):
                rgb = rng.integers(0, 255, (24, 80, 3), dtype=np.uint8)
                Image.fromarray(rgb).save(sd / "image_2" / f"{i:06d}.png")
                depth = (1000 * (5 + np.arange(80)[None, :] * 0.1 + i) * np.ones((24, 1))).astype(np.uint16)
                Image.fromarray(depth).save(sd / "depth" / f"{i:06d}.png")
        if imu in ("oxts", "both"):
            drive = f"{DRIVE[:-1]}{k + 1}"
            t_imu = np.arange(times[0] - 0.04, times[-1] + 0.05, 0.01)
            write_oxts(root / "raw" / drive, t_imu, start_frame, times, drop)
            table[seq] = {"drive": drive, "start_frame": start_frame}
        if imu in ("mat", "both"):
            u = np.arange((n - 1) * 10 + 1) / 10
            t_rows = np.interp(u, np.arange(n), times)
            (root / "imu").mkdir(exist_ok=True)
            scipy.io.savemat(root / "imu" / f"{seq}.mat", {"imu_data_interp": imu_signal(t_rows)})
    if table:
        (root / "raw" / "drives.json").write_text(json.dumps(table))
    return root
