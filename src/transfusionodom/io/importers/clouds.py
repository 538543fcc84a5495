"""``tfodom import clouds``: a folder of ``.pcd`` / ``.ply`` / ``.bin`` scans + a pose file + an IMU CSV -> a dataset.

- scans: every file of one of those extensions in ``--scans``, in name order. Their times
  come from ``--times FILE`` (one number a line, seconds) or else from the file names
  (``1650000000.123456.pcd``).
- ``--poses``: TUM (``t tx ty tz qx qy qz qw``, interpolated at the scan times) or KITTI
  (12 numbers a line, one a scan), the LiDAR pose in any fixed world frame.
- ``--imu``: CSV or whitespace table ``t, ax, ay, az, wx, wy, wz`` (m/s^2 incl. gravity, rad/s);
  a header line naming the columns (t|time|timestamp, ax.., wx..) may reorder them.

Written like a bag import: KITTI layout, ``Tr`` = identity, the IMU as OXTS records.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from transfusionodom.errors import UserError
from transfusionodom.io.clouds import SCAN_SUFFIXES, read_scan
from transfusionodom.io.formats import read_poses, read_times
from transfusionodom.io.gazebo import TUM_COLUMNS, interpolate_tum, read_table
from transfusionodom.io.importers.layout import oxts_lines_from_imu, stamp_line, staged

IMU_COLUMNS = ("t", "ax", "ay", "az", "wx", "wy", "wz")
_TIME_NAMES = ("t", "time", "timestamp", "stamp", "#t", "#time", "#timestamp")


def read_imu_table(path: Path) -> np.ndarray:
    """An IMU CSV -> (M, 7) ``[t, ax, ay, az, wx, wy, wz]``; refuses times that go backwards."""
    if not path.is_file():
        raise UserError("IMU file not found", path)
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        raise UserError("IMU file is empty", path)
    split = (lambda ln: [v.strip() for v in ln.split(",")]) if "," in lines[0] else str.split
    first = split(lines[0])
    order = list(range(7))
    try:
        float(first[0])
        body = lines
    except ValueError:
        names = [n.lower() for n in first]
        try:
            t_col = next(k for k, n in enumerate(names) if n in _TIME_NAMES)
            order = [t_col] + [names.index(c) for c in IMU_COLUMNS[1:]]
        except (StopIteration, ValueError):
            raise UserError(f"header {first} does not name the columns {', '.join(IMU_COLUMNS)}", path) from None
        body = lines[1:]
    try:
        a = np.array([[float(v) for v in split(ln)] for ln in body], dtype=np.float64)
    except ValueError:
        raise UserError("not a table of numbers", path) from None
    if a.ndim != 2 or a.shape[1] <= max(order) or len(a) < 2:
        raise UserError(f"need at least 2 rows of {max(order) + 1} numbers", path)
    a = a[:, order]
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        row, col = (int(v) for v in bad[0])
        raise UserError(f"line {row + 1 + (len(lines) - len(body))}, column {order[col] + 1} ({IMU_COLUMNS[col]}): "
                        f"{a[row, col]} is not a finite number (an IMU table needs finite times and values)", path)
    bad = np.nonzero(np.diff(a[:, 0]) <= 0)[0]
    if bad.size:
        raise UserError(f"line {bad[0] + 2 + (len(lines) - len(body))}: IMU timestamps go backwards or repeat", path)
    return a


def _scan_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise UserError("scan folder not found", folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and p.suffix != ".txt")
    if len(files) < 2:
        raise UserError(f"{len(files)} scans (.pcd, .ply, .bin), at least 2 needed", folder)
    return files


def _scan_times(files: list[Path], times_file: Path | None) -> np.ndarray:
    if times_file is not None:
        t = read_times(times_file)
        if len(t) != len(files):
            raise UserError(f"{len(t)} times but {len(files)} scans", times_file)
        return t
    try:
        t = np.array([float(p.stem) for p in files])
    except ValueError:
        raise UserError("scan names are not times in seconds (e.g. 1650000000.123456.pcd): give --times FILE",
                        files[0].parent) from None
    if not np.isfinite(t).all():
        raise UserError("scan name is not a finite time in seconds", files[int(np.argmin(np.isfinite(t)))])
    if np.any(np.diff(t) <= 0):
        raise UserError("scan name times are not increasing in name order", files[0].parent)
    return t


def _poses(path: Path, times: np.ndarray) -> np.ndarray:
    if not path.is_file():
        raise UserError("pose file not found", path)
    first = next((ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")), [])
    if len(first) == 8:
        return interpolate_tum(read_table(path, 8, TUM_COLUMNS), times, path)
    poses, _ = read_poses(path)
    if len(poses) != len(times):
        raise UserError(f"{len(poses)} KITTI poses but {len(times)} scans (one a scan; TUM poses are interpolated)", path)
    return poses


def import_clouds(scans: str | Path, poses: str | Path, imu: str | Path, out: str | Path,
                  times: str | Path | None = None, seq: str = "00", force: bool = False, progress: bool = True) -> dict:
    """Import the scans of folder ``scans`` with the pose file ``poses`` and the IMU table ``imu`` as
    sequence ``seq`` of the dataset ``out`` (module docstring); returns the provenance written beside it.
    ``times``: a file of scan times (default: the scan file names). An existing ``seq`` is refused unless
    ``force``."""
    scans, poses, imu_path = Path(scans), Path(poses), Path(imu)
    times = Path(times) if times is not None else None
    files = _scan_files(scans)
    t_abs = _scan_times(files, times)
    imu = read_imu_table(imu_path)
    T = _poses(poses, t_abs)
    if imu[0, 0] > t_abs[0] + 1e-6 or imu[-1, 0] < t_abs[-1] - 1e-6:
        raise UserError(f"IMU spans {imu[0, 0]:.3f}..{imu[-1, 0]:.3f} s, the scans {t_abs[0]:.3f}..{t_abs[-1]:.3f} s: "
                        "it does not cover every scan (same clock needed)", imu_path)
    to_ns = (lambda t: int(round(t * 1e9))) if t_abs[0] > 1e6 else (lambda t: int(round((t + 1e9) * 1e9)))
    with staged(out, seq, f"clouds_{seq}") as st:
        for i, f in enumerate(tqdm(files, desc="scans", unit="scan", disable=not progress, leave=False)):
            st.write_scan(i, read_scan(f))
        st.write_frames(t_abs, np.eye(4), np.linalg.inv(T[0]) @ T)
        st.write_oxts([stamp_line(to_ns(t)) for t in imu[:, 0]], oxts_lines_from_imu(imu),
                      [stamp_line(to_ns(t)) for t in t_abs])
        prov = {"importer": "clouds", "source": str(scans.resolve()), "frames": len(files),
                "poses": str(poses.resolve()), "imu": str(imu_path.resolve()),
                "times": str(times.resolve()) if times else "scan file names", "notes": []}
        st.install(out, prov, force=force)
    return prov
