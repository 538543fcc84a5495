"""Writers of the two dataset layouts (docs/simulator.md gives every file and field), used by the
simulator (:mod:`transfusionodom.sim.simulate`) and the importers (:mod:`transfusionodom.io.importers`).

* :class:`KittiSequenceWriter`: KITTI odometry (``sequences/NN/velodyne/*.bin``, ``times.txt``,
  ``calib.txt``, ``image_2``, ``depth``) plus KITTI raw's OXTS layout under ``raw/<drive>/``.
  ``poses/NN.txt`` and ``raw/drives.json`` are written by the caller once every sequence is done.
* :class:`GazeboSequenceWriter`: the paper's Gazebo layout, one folder per sequence with TUM
  ground truth, an IMU text file, PCD point clouds and PNG images named by timestamp.

Both write inside the temporary folder of :func:`transfusionodom.fsutil.atomic_dir`, so a
failed run leaves nothing behind.
"""

from __future__ import annotations

import datetime as _dt
import json
import struct
import zlib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from transfusionodom.io.clouds import write_pcd
from transfusionodom.io.formats import write_bin, write_calib, write_times
from transfusionodom.io.kitti_raw import EARTH_RADIUS, OXTS_FIELDS

# ----------------------------------------------------------------------------- PNG


def png_bytes(img: np.ndarray) -> bytes:
    """Encode an (H, W, 3) uint8 RGB or (H, W) uint16 grey image as PNG (zlib, no filter)."""
    img = np.asarray(img)
    if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3:
        depth, ctype, rows = 8, 2, img.reshape(img.shape[0], -1)
    elif img.dtype == np.uint16 and img.ndim == 2:
        depth, ctype, rows = 16, 0, img.astype(">u2").view(np.uint8).reshape(img.shape[0], -1)
    else:
        raise ValueError(f"png_bytes: need (H, W, 3) uint8 or (H, W) uint16, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def write_png(path: Path, img: np.ndarray) -> None:
    Path(path).write_bytes(png_bytes(img))


# ----------------------------------------------------------------------------- OXTS

OXTS_ORIGIN_LATLON = (49.011, 8.4229)        # the first OXTS sample (Karlsruhe, like KITTI)
OXTS_ORIGIN_ALT = 110.0                       # m, world z = 0
TIME_ORIGIN = _dt.datetime(2000, 1, 1, 12, 0, 0)  # the datetime of t = 0 s


def datetime_line(t: float) -> str:
    """``YYYY-MM-DD HH:MM:SS.fffffffff`` for t seconds after :data:`TIME_ORIGIN`."""
    ns = int(round(t * 1e9))
    sec, frac = divmod(ns, 10 ** 9)
    return f"{TIME_ORIGIN + _dt.timedelta(seconds=sec):%Y-%m-%d %H:%M:%S}.{frac:09d}"


def mercator_latlon(dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lat, lon (deg) of points dx east, dy north (m) of the OXTS origin (KITTI's Mercator, scale=cos(lat0))."""
    lat0, lon0 = OXTS_ORIGIN_LATLON
    scale = np.cos(np.deg2rad(lat0))
    mx0 = scale * lon0 * np.pi * EARTH_RADIUS / 180.0
    my0 = scale * EARTH_RADIUS * np.log(np.tan((90.0 + lat0) * np.pi / 360.0))
    lon = (mx0 + dx) * 180.0 / (np.pi * EARTH_RADIUS * scale)
    lat = 360.0 / np.pi * np.arctan(np.exp((my0 + dy) / (scale * EARTH_RADIUS))) - 90.0
    return lat, lon


def oxts_records(traj, imu: np.ndarray) -> np.ndarray:
    """(K, 30) OXTS fields at the IMU sample times; world x = east, y = north, z = up.

    Position, attitude and velocities come from the trajectory (the body frame is the
    LiDAR frame); ax..az and wx..wz are the IMU readings (body frame), af..au and wf..wu the
    same vectors in the heading frame (yaw only: forward, left, up).
    """
    t = imu[:, 0]
    p = traj.position(t)
    eul = traj.euler(t)
    v = traj.velocity(t)
    R = Rotation.from_euler("xyz", eul).as_matrix()
    Ryaw = Rotation.from_euler("z", eul[:, 2:3]).as_matrix()
    p0 = p[0]
    lat, lon = mercator_latlon(p[:, 0] - p0[0], p[:, 1] - p0[1])
    alt = OXTS_ORIGIN_ALT + p[:, 2]
    yaw = (eul[:, 2] + np.pi) % (2 * np.pi) - np.pi
    v_flu = np.einsum("nji,nj->ni", Ryaw, v)               # velocity in the heading frame
    M = np.einsum("nji,njk->nik", Ryaw, R)                 # heading <- body
    a_flu = np.einsum("nij,nj->ni", M, imu[:, 1:4])
    w_flu = np.einsum("nij,nj->ni", M, imu[:, 4:7])
    K = len(t)
    const = np.tile([0.05, 0.02, 4, 10, 4, 4, 4], (K, 1))
    return np.c_[lat, lon, alt, eul[:, 0], eul[:, 1], yaw, v[:, 1], v[:, 0], v_flu, imu[:, 1:4], a_flu,
                 imu[:, 4:7], w_flu, const]


def _oxts_line(row: np.ndarray) -> str:
    head = " ".join(f"{v:.15g}" for v in row[:2]) + " " + " ".join(f"{v:.10g}" for v in row[2:23])
    tail = f"{row[23]:.6g} {row[24]:.6g} " + " ".join(str(int(v)) for v in row[25:])
    return head + " " + tail + "\n"


# ----------------------------------------------------------------------------- KITTI layout


def drive_name(seq: str) -> str:
    return f"{TIME_ORIGIN:%Y_%m_%d}_drive_{seq:0>4}_sync"


class KittiSequenceWriter:
    """sequences/<seq>/..., raw/<drive>/oxts and velodyne_points under ``root``."""

    def __init__(self, root: Path, seq: str, camera: bool):
        self.seq_dir = Path(root) / "sequences" / seq
        self.raw_dir = Path(root) / "raw" / drive_name(seq)
        (self.seq_dir / "velodyne").mkdir(parents=True)
        if camera:
            (self.seq_dir / "image_2").mkdir()
            (self.seq_dir / "depth").mkdir()

    def frame(self, i: int, t: float, points: np.ndarray, rgb=None, depth=None) -> None:
        write_bin(self.seq_dir / "velodyne" / f"{i:06d}.bin", points)
        if rgb is not None:
            write_png(self.seq_dir / "image_2" / f"{i:06d}.png", rgb)
            write_png(self.seq_dir / "depth" / f"{i:06d}.png", depth)

    def finish(self, times: np.ndarray, Tr: np.ndarray, P: np.ndarray | None, traj, imu: np.ndarray,
               sweep: tuple[np.ndarray, np.ndarray] | None = None,
               imu_to_velo: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """``sweep``: (start, end) times of each scan's sweep (velodyne_points/timestamps_start.txt,
        _end.txt as KITTI raw); ``imu_to_velo``: (R, T) written as KITTI's calib_imu_to_velo.txt."""
        write_times(self.seq_dir / "times.txt", times)
        write_calib(self.seq_dir / "calib.txt", Tr, None if P is None else [P] * 4)
        oxts = self.raw_dir / "oxts"
        (oxts / "data").mkdir(parents=True)
        (oxts / "timestamps.txt").write_text("".join(datetime_line(t) + "\n" for t in imu[:, 0]))
        (oxts / "dataformat.txt").write_text("".join(f"{name}\n" for name in OXTS_FIELDS))
        for k, row in enumerate(oxts_records(traj, imu)):
            (oxts / "data" / f"{k:010d}.txt").write_text(_oxts_line(row))
        vel = self.raw_dir / "velodyne_points"
        vel.mkdir(parents=True)
        (vel / "timestamps.txt").write_text("".join(datetime_line(t) + "\n" for t in times))
        if sweep is not None:
            for name, ts in zip(("timestamps_start.txt", "timestamps_end.txt"), sweep):
                (vel / name).write_text("".join(datetime_line(t) + "\n" for t in ts))
        if imu_to_velo is not None:
            R, T = imu_to_velo
            (self.raw_dir / "calib_imu_to_velo.txt").write_text(
                "calib_time: simulated\nR: " + " ".join(f"{v:.6e}" for v in np.ravel(R))
                + "\nT: " + " ".join(f"{v:.6e}" for v in np.ravel(T)) + "\n")


# ----------------------------------------------------------------------------- Gazebo layout


def stamp(t: float) -> str:
    return f"{t:.6f}"


class GazeboSequenceWriter:
    """<root>/<seq>/{velodyne,rgb,depth}/<stamp>.*, groundtruth.txt, imu.txt, sensors.json."""

    def __init__(self, root: Path, seq: str, camera: bool):
        self.dir = Path(root) / seq
        (self.dir / "velodyne").mkdir(parents=True)
        self.camera = camera
        if camera:
            (self.dir / "rgb").mkdir()
            (self.dir / "depth").mkdir()

    def frame(self, i: int, t: float, points: np.ndarray, rgb=None, depth=None) -> None:
        write_pcd(self.dir / "velodyne" / f"{stamp(t)}.pcd", points)
        if rgb is not None:
            write_png(self.dir / "rgb" / f"{stamp(t)}.png", rgb)
            write_png(self.dir / "depth" / f"{stamp(t)}.png", depth)

    def finish(self, times: np.ndarray, T_world: np.ndarray, imu: np.ndarray, sensors: dict) -> None:
        q = Rotation.from_matrix(T_world[:, :3, :3]).as_quat()   # x y z w
        gt = "".join(f"{stamp(t)} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {a[0]:.9f} {a[1]:.9f} {a[2]:.9f} {a[3]:.9f}\n"
                     for t, p, a in zip(times, T_world[:, :3, 3], q))
        (self.dir / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + gt)
        rows = "".join(f"{r[0]:.6f} {r[4]:.9f} {r[5]:.9f} {r[6]:.9f} {r[1]:.9f} {r[2]:.9f} {r[3]:.9f}\n" for r in imu)
        (self.dir / "imu.txt").write_text("# timestamp wx wy wz ax ay az\n" + rows)
        for name, folder, ext in (("velodyne.txt", "velodyne", "pcd"), ("rgb.txt", "rgb", "png"),
                                  ("depth.txt", "depth", "png")):
            if folder == "velodyne" or self.camera:
                (self.dir / name).write_text(f"# timestamp filename\n" + "".join(
                    f"{stamp(t)} {folder}/{stamp(t)}.{ext}\n" for t in times))
        (self.dir / "sensors.json").write_text(json.dumps(sensors, indent=2, sort_keys=True) + "\n")
