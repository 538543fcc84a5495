"""KITTI odometry file formats: poses, calib.txt, times.txt, Velodyne .bin.

Every reader refuses bad input with a :class:`~transfusionodom.errors.UserError`
naming the file (and line) and the problem; every writer is atomic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path, write_text

RIGID_TOL = 1e-4


def _check_rigid(T: np.ndarray, path: Path, line: int) -> None:
    R = T[:3, :3]
    if not np.all(np.isfinite(T)):
        raise UserError(f"line {line}: pose is not finite (NaN or inf)", path)
    if abs(np.linalg.det(R) - 1.0) > RIGID_TOL or np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOL:
        raise UserError(f"line {line}: rotation is not rigid (|det R - 1| or |R^T R - I| > {RIGID_TOL:g})", path)


def read_poses(path: str | Path, check: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a KITTI pose file.

    Returns ``(poses, indices)``: poses (N, 4, 4) float64 and, for the 13-number
    form (a leading frame index on each line), the frame indices (N,) int64;
    ``indices`` is None for the plain 12-number form.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError("pose file not found", path)
    rows, idx = [], []
    width = None
    with open(path) as fh:
        for n, line in enumerate(fh, start=1):
            parts = line.split()
            if not parts:
                continue
            if width is None:
                width = len(parts)
                if width not in (12, 13):
                    raise UserError(f"line {n}: expected 12 or 13 numbers, got {width}", path)
            if len(parts) != width:
                raise UserError(f"line {n}: ragged line ({len(parts)} numbers, the file has {width})", path)
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                raise UserError(f"line {n}: not a number", path) from None
            if width == 13:
                if not float(vals[0]).is_integer() or vals[0] < 0:
                    raise UserError(f"line {n}: frame index {parts[0]!r} is not a non-negative integer", path)
                idx.append(int(vals[0]))
                vals = vals[1:]
            T = np.eye(4)
            T[:3, :4] = np.asarray(vals).reshape(3, 4)
            if check:
                _check_rigid(T, path, n)
            rows.append(T)
    if not rows:
        raise UserError("pose file is empty", path)
    indices = None
    if width == 13:
        indices = np.asarray(idx, dtype=np.int64)
        if np.any(np.diff(indices) <= 0):
            raise UserError("frame indices are not strictly increasing", path)
    return np.stack(rows), indices


def format_poses(poses: np.ndarray, indices: np.ndarray | None = None) -> str:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    flat = poses[:, :3, :4].reshape(len(poses), 12)
    lines = []
    for k, row in enumerate(flat):
        nums = " ".join(f"{v:.9e}" for v in row)
        lines.append(f"{int(indices[k])} {nums}" if indices is not None else nums)
    return "\n".join(lines) + "\n"


def write_poses(path: str | Path, poses: np.ndarray, indices: np.ndarray | None = None) -> Path:
    """Write poses (N, 4, 4) as KITTI lines (12 numbers; 13 with ``indices``)."""
    return write_text(path, format_poses(poses, indices))


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI odometry calib.txt: P0..P3 as (3, 4), Tr as a 4x4 transform."""
    path = Path(path)
    if not path.is_file():
        raise UserError("calibration file not found (every KITTI sequence needs calib.txt)", path)
    out: dict[str, np.ndarray] = {}
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, _, rest = line.partition(":")
        try:
            vals = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise UserError(f"line {n}: not a number", path) from None
        if vals.size != 12:
            raise UserError(f"line {n}: {key.strip()} has {vals.size} numbers, expected 12", path)
        m = vals.reshape(3, 4)
        if key.strip() == "Tr":
            T = np.eye(4)
            T[:3] = m
            out["Tr"] = T
        else:
            out[key.strip()] = m
    if "Tr" not in out:
        raise UserError("no 'Tr:' line (Velodyne-to-cam0 transform)", path)
    return out


def write_calib(path: str | Path, Tr: np.ndarray, P: list[np.ndarray] | None = None) -> Path:
    """Write a calib.txt with P0..P3 (identity-like if not given) and Tr."""
    if P is None:
        K = np.array([[718.856, 0, 607.1928, 0], [0, 718.856, 185.2157, 0], [0, 0, 1, 0]])
        P = [K] * 4
    lines = [f"P{i}: " + " ".join(f"{v:.12e}" for v in np.asarray(p).reshape(-1)) for i, p in enumerate(P)]
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(Tr)[:3, :4].reshape(-1)))
    return write_text(path, "\n".join(lines) + "\n")


def data_line(path: Path, row: int, comments: str = "#") -> int:
    """The 1-based line number of data row ``row`` of a text table (blank and comment lines skipped)."""
    k = -1
    with open(path, errors="replace") as f:
        for n, line in enumerate(f, 1):
            text = line.split(comments, 1)[0] if comments else line
            if text.strip():
                k += 1
                if k == row:
                    return n
    return row + 1


def refuse_nonfinite(a: np.ndarray, path: Path, columns: tuple[str, ...] | None = None, what: str = "value") -> None:
    """Refuse a table (rows, cols) of a text file holding NaN or inf, naming its line and column."""
    bad = np.argwhere(~np.isfinite(np.asarray(a, dtype=np.float64).reshape(len(a), -1)))
    if bad.size:
        row, col = (int(v) for v in bad[0])
        name = f" ({columns[col]})" if columns and col < len(columns) else ""
        raise UserError(f"line {data_line(path, row)}, column {col + 1}{name}: {what} "
                        f"{np.asarray(a).reshape(len(a), -1)[row, col]} is not a finite number", path)


def read_times(path: str | Path) -> np.ndarray:
    """Read times.txt (one time in seconds a line); refuse non-increasing times."""
    path = Path(path)
    if not path.is_file():
        raise UserError("times file not found", path)
    if not path.read_text().strip():
        raise UserError("times file is empty", path)
    try:
        t = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise UserError(f"not a column of numbers ({exc})", path) from None
    if t.ndim != 1:
        raise UserError("expected one number per line", path)
    if not np.isfinite(t).all():
        k = int(np.nonzero(~np.isfinite(t))[0][0])
        raise UserError(f"line {data_line(path, k)}: time {t[k]} is not a finite number", path)
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise UserError(f"line {bad[0] + 2}: timestamps are not strictly increasing", path)
    return t


def write_times(path: str | Path, times: np.ndarray) -> Path:
    return write_text(path, "".join(f"{t:.9e}\n" for t in np.asarray(times, dtype=np.float64)))


def read_bin(path: str | Path) -> np.ndarray:
    """Read a Velodyne .bin scan: (N, 4) float32 x, y, z, reflectance."""
    path = Path(path)
    if not path.is_file():
        raise UserError("scan not found", path)
    size = path.stat().st_size
    if size % 16:
        raise UserError(f"size {size} bytes is not a multiple of 16 (4 float32 a point)", path)
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def write_bin(path: str | Path, points: np.ndarray) -> Path:
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 4))
    with atomic_path(path) as tmp:
        pts.tofile(tmp)
    return Path(path)
