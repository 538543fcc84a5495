"""Ground truth at the scans' own times: how far a KITTI raw drive's OXTS clock is from its LiDAR's.

A KITTI raw *sync* drive gives one OXTS record a scan, and the devkit takes record k as the pose of scan k.
The OXTS records are not evenly spaced: their intervals jump by the OXTS's own 10 ms sample period (a
drive's intervals run 90-120 ms around a 100 ms median), while an HDL-64 spins at a constant rate, so its
scans are. Between two scans the car moves ``v * dt_scan``; the devkit's ground truth says ``v * dt_oxts``.
At 8 m/s a 10 ms mismatch is 8 cm, more than a good odometry's own error a frame, so a frame-to-frame RPE
(and a per-pair coverage test) against the devkit poses measures the OXTS clock more than the method.

This module re-times the devkit's poses to the scan clock, as a second ground truth to report beside the
devkit's (never instead of it):

- the scan clock is the drive's ``velodyne_points/timestamps.txt`` when it differs from the OXTS stamps
  (a drive as KITTI ships it: the scans' own stamps);
- when the two files are the same (a copy whose Velodyne stamps were replaced by the OXTS ones), it is
  the straight line fitted to the stamps (:func:`regular_clock`: a spinning LiDAR's scans are evenly spaced);
- the poses are interpolated at the scan clock (linear translation, slerp rotation), extrapolated at
  the ends with the first and last interval's motion (:func:`poses_at`).

Contract: :func:`scan_clock` reads only the stamps written by ``tfodom import kitti-raw``
(``DATA/raw/<drive>/{oxts,velodyne_points}/timestamps.txt``, found through ``DATA/raw/drives.json``);
nothing here reads a prediction, so the re-timed poses are the same for every method.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from transfusionodom.io.kitti import read_datetimes
from transfusionodom.io.kitti_raw import interpolate_poses
from transfusionodom.io.formats import read_poses, write_poses

SAME_CLOCK_S = 1e-4
"""Velodyne and OXTS stamps closer than this everywhere are taken to be one clock (the OXTS one)."""
FITTED, VELODYNE = "regular clock fitted to the stamps", "velodyne stamps"
"""The two sources of the scan clock (:func:`scan_clock`'s ``"source"``)."""


def regular_clock(t: np.ndarray) -> np.ndarray:
    """The evenly spaced clock closest to ``t`` (least-squares line through ``(k, t_k)``)."""
    t = np.asarray(t, dtype=float)
    k = np.arange(len(t), dtype=float)
    slope, offset = np.polyfit(k, t, 1)
    return offset + slope * k


def poses_at(t_src: np.ndarray, T_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(K, 4, 4) poses at increasing ``t_src`` -> poses at ``t``: interpolated inside, and outside moved on
    with the first / last interval's relative motion scaled to the distance (first order)."""
    t_src, T_src, t = np.asarray(t_src, float), np.asarray(T_src, float), np.asarray(t, float)
    out = interpolate_poses(t_src, T_src, t)
    for end, (a, b) in (("lo", (0, 1)), ("hi", (-1, -2))):
        mask = t < t_src[0] if end == "lo" else t > t_src[-1]
        if not mask.any():
            continue
        step = np.linalg.inv(T_src[a]) @ T_src[b]               # the end interval's motion, from the end pose
        span = t_src[b] - t_src[a]
        for i in np.nonzero(mask)[0]:
            frac = (t[i] - t_src[a]) / span                      # < 0: beyond the end, against the interval
            out[i] = T_src[a] @ _scaled(step, frac)
    return out


def _scaled(T: np.ndarray, frac: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec(frac * Rotation.from_matrix(T[:3, :3]).as_rotvec()).as_matrix()
    S[:3, 3] = frac * T[:3, 3]
    return S


def scan_clock(data: Path, seq: str) -> dict | None:
    """The OXTS stamps and the scan clock of an imported raw drive's sequence ``seq``, or None when ``data``
    holds no raw stamps for it (a simulated or odometry dataset).

    Returns ``{"oxts": (N,) s, "scans": (N,) s, "source": VELODYNE | FITTED, "intervals_ms": [min, median,
    max] of the OXTS intervals, "offset_ms": RMS of scans - oxts}``.
    """
    table = Path(data) / "raw" / "drives.json"
    if not table.is_file():
        return None
    drive = (json.loads(table.read_text()).get(seq) or {}).get("drive")
    folders = sorted((Path(data) / "raw").glob(f"{drive}_*")) if drive else []
    if not folders:
        return None
    ots, vts = folders[0] / "oxts" / "timestamps.txt", folders[0] / "velodyne_points" / "timestamps.txt"
    if not (ots.is_file() and vts.is_file()):
        return None
    t_oxts, t_velo = read_datetimes(ots), read_datetimes(vts)
    if len(t_oxts) != len(t_velo) or len(t_oxts) < 3:
        return None                   # an extract drive: its poses are already interpolated at the scan stamps
    t0 = t_oxts[0]
    t_oxts, t_velo = t_oxts - t0, t_velo - t0
    same = bool(np.max(np.abs(t_velo - t_oxts)) < SAME_CLOCK_S)
    scans = regular_clock(t_oxts) if same else t_velo
    dt = np.diff(t_oxts) * 1e3
    return {"oxts": t_oxts, "scans": scans,
            "source": FITTED if same else VELODYNE,
            "intervals_ms": [float(dt.min()), float(np.median(dt)), float(dt.max())],
            "offset_ms": float(np.sqrt(np.mean((scans - t_oxts) ** 2)) * 1e3)}


def write_retimed(data: Path, seq: str, out_dir: Path) -> dict | None:
    """``out_dir/seq.txt``: the devkit ground truth ``data/poses/seq.txt`` re-timed to the scan clock
    (module docstring). Returns :func:`scan_clock`'s summary (stamps left out), None when there is no clock."""
    clock = scan_clock(data, seq)
    gt_path = Path(data) / "poses" / f"{seq}.txt"
    if clock is None or not gt_path.is_file():
        return None
    T, _ = read_poses(gt_path)
    if len(T) != len(clock["oxts"]):
        return None                   # frames were dropped on import: stamps and poses no longer pair up
    moved = poses_at(clock["oxts"], T, clock["scans"])
    moved = np.linalg.inv(moved[0]) @ moved                   # frame 0 = identity, as the devkit's file
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    write_poses(Path(out_dir) / f"{seq}.txt", moved)
    return {k: v for k, v in clock.items() if k not in ("oxts", "scans")}
