"""KITTI odometry (+ IMU from KITTI raw OXTS or the pre-aligned .mat) -> :class:`Sequence`.

Layout read (the simulator writes the same one)::

    ROOT/sequences/NN/velodyne/000000.bin   float32 x y z reflectance, Velodyne frame
    ROOT/sequences/NN/times.txt, calib.txt  (calib needs a Tr: Velodyne -> cam0)
    ROOT/sequences/NN/image_2/*.png, depth/*.png   optional (RGB; 16-bit depth in mm)
    ROOT/poses/NN.txt                       optional GT, cam0 frame (KITTI)
    IMU_ROOT/<drive>[_extract|_sync]/oxts/{timestamps.txt,data/*.txt}   (imu_source="oxts")
    IMU_ROOT/<drive>/velodyne_points/timestamps.txt                    scan times, OXTS clock
    IMU_ROOT/drives.json        {"NN": {"drive": ..., "start_frame": k}} (else KITTI's table)
    IMU_ROOT/NN.mat             imu_data_interp ((N-1)*10+1, 6)     (imu_source="mat")

Ground truth is converted to the Velodyne frame, ``T_velo = inv(Tr) T_cam0 Tr``, and
expressed relative to frame 0. OXTS samples are put on the sequence clock through the
raw Velodyne timestamps of the drive (odometry frame k is raw frame start_frame + k):
each raw scan interval maps linearly onto the matching times.txt interval.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.io import formats
from transfusionodom.io.kitti_calib import SEQUENCE_TO_DRIVE
from transfusionodom.io.sources import Sequence, read_depth_png, read_rgb, register_source, warn

MAX_GAP_S = 0.1          # IMU holes shorter than this are filled by linear interpolation
OXTS_ACC = slice(11, 14)  # ax ay az (0-based fields of an OXTS line)
OXTS_GYRO = slice(17, 20)  # wx wy wz
MAT_ROWS_PER_INTERVAL = 10
UNPUBLISHED = {"03"}     # KITTI odometry sequences whose raw drive (and IMU) was never released


class NoImuError(UserError):
    """The sequence has no IMU where one was asked for (KITTI 03, a drive not downloaded)."""


# --------------------------------------------------------------------------- layout

def list_kitti_sequences(root: Path) -> list[str]:
    seq_dir = Path(root) / "sequences"
    if not seq_dir.is_dir():
        raise UserError("no 'sequences' folder (expected the KITTI odometry layout ROOT/sequences/NN/velodyne)", root)
    return sorted(p.name for p in seq_dir.iterdir() if (p / "velodyne").is_dir())


def _images(seq_dir: Path, n: int) -> dict[str, list[Path]]:
    out = {}
    for kind, folder in (("rgb", "image_2"), ("depth", "depth")):
        d = seq_dir / folder
        if d.is_dir():
            files = sorted(d.glob("*.png"))
            if len(files) != n:
                raise UserError(f"{len(files)} images but {n} scans", d)
            out[kind] = files
    return out


def load_gt_velo(path: Path, n: int, Tr: np.ndarray) -> np.ndarray:
    """KITTI cam0 poses file -> (n, 4, 4) Velodyne poses relative to frame 0; count checked."""
    from transfusionodom.geometry import velo_from_cam

    poses, _ = formats.read_poses(path)
    if len(poses) != n:
        raise UserError(f"{len(poses)} poses but {n} scans (one pose a scan expected)", path)
    T = velo_from_cam(poses, Tr)
    return np.linalg.inv(T[0]) @ T


# --------------------------------------------------------------------------- timestamps

def read_datetimes(path: Path) -> np.ndarray:
    """KITTI raw ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff`` lines) -> seconds since that day's midnight (float64)."""
    if not path.is_file():
        raise UserError("timestamps file not found", path)
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        raise UserError("timestamps file is empty", path)
    try:
        stamps = np.array([ln.replace(" ", "T") for ln in lines], dtype="datetime64[ns]")
    except ValueError:
        for k, ln in enumerate(lines, 1):
            try:
                np.datetime64(ln.replace(" ", "T"), "ns")
            except ValueError:
                raise UserError(f"line {k}: {ln!r} is not a 'YYYY-MM-DD HH:MM:SS.f' timestamp", path) from None
        raise
    day = stamps[0].astype("datetime64[D]")
    return (stamps - day).astype(np.int64) / 1e9


# --------------------------------------------------------------------------- IMU streams

@dataclass
class ImuStream:
    """An IMU stream on the sequence clock plus where it has holes it could not fill."""

    samples: np.ndarray           # (M, 7) [t, ax, ay, az, wx, wy, wz]
    holes: list[tuple[float, float]]   # (t_a, t_b): no data strictly between
    filled: int = 0               # samples inserted into short holes
    nonfinite: int = 0            # samples dropped for a NaN / inf value (each run of them is a hole)


def fill_short_gaps(samples: np.ndarray, max_gap: float = MAX_GAP_S) -> ImuStream:
    """Fill holes shorter than ``max_gap`` s by linear interpolation at the nominal rate.

    The nominal period is the median sample spacing; a hole is a spacing above 1.5
    periods. Holes of ``max_gap`` or longer are left and reported in ``holes``.
    """
    t = samples[:, 0]
    if len(t) < 2:
        return ImuStream(samples, [])
    dt = np.diff(t)
    period = float(np.median(dt))
    gaps = np.nonzero(dt > 1.5 * period)[0]
    pieces, holes, filled, last = [], [], 0, 0
    for g in gaps:
        if dt[g] < max_gap:
            k = int(round(dt[g] / period)) - 1
            if k > 0:
                frac = np.arange(1, k + 1) / (k + 1)
                ins = samples[g] + frac[:, None] * (samples[g + 1] - samples[g])
                pieces += [samples[last:g + 1], ins]
                last = g + 1
                filled += k
        else:
            holes.append((float(t[g]), float(t[g + 1])))
    pieces.append(samples[last:])
    return ImuStream(np.concatenate(pieces), holes, filled)


def finite_stream(samples: np.ndarray, times: np.ndarray, max_gap: float = MAX_GAP_S) -> ImuStream:
    """:func:`fill_short_gaps` of the finite rows of ``samples`` (M, 7); each run of rows with a
    non-finite value (NaN, inf) becomes a hole between its finite neighbours (so every pair it touches
    is invalid, :func:`pair_validity`), counted in ``nonfinite``. A run at either end is a hole from
    the first / to the last scan time, the stream held at its nearest finite value there."""
    ok = np.isfinite(samples).all(axis=1)
    if ok.all():
        return fill_short_gaps(samples, max_gap)
    if ok.sum() < 2:
        return ImuStream(samples[ok], [(float(times[0]), float(times[-1]))], nonfinite=int((~ok).sum()))
    t = samples[:, 0]
    holes = []
    k = 0
    while k < len(ok):
        if ok[k]:
            k += 1
            continue
        j = k
        while j < len(ok) and not ok[j]:
            j += 1
        a = t[k - 1] if k > 0 else min(float(times[0]), float(np.nanmin(t[ok])))
        b = t[j] if j < len(ok) else max(float(times[-1]), float(np.nanmax(t[ok])))
        holes.append((float(a), float(b)))
        k = j
    good = samples[ok]
    if not ok[0] and good[0, 0] > times[0]:
        good = np.vstack([np.r_[times[0], good[0, 1:]], good])
    if not ok[-1] and good[-1, 0] < times[-1]:
        good = np.vstack([good, np.r_[times[-1], good[-1, 1:]]])
    stream = fill_short_gaps(good, max_gap)
    stream.holes = sorted(set(stream.holes) | set(holes))
    stream.nonfinite = int((~ok).sum())
    return stream


def pair_validity(times: np.ndarray, stream: ImuStream) -> np.ndarray:
    """(N-1,) bool: pair i is valid unless [t_i, t_{i+1}] overlaps a hole of the stream."""
    valid = np.ones(len(times) - 1, dtype=bool)
    for a, b in stream.holes:
        valid &= ~((times[:-1] < b) & (times[1:] > a))
    return valid


def check_coverage(times: np.ndarray, samples: np.ndarray, path: Path) -> None:
    """Refuse an IMU stream that does not reach back to the first scan or on to the last."""
    t = samples[:, 0]
    tol = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    if len(t) < 2 or t[0] > times[0] + tol or t[-1] < times[-1] - tol:
        span = f"{t[0]:.3f}..{t[-1]:.3f} s" if len(t) else "nothing"
        raise UserError(f"IMU does not cover every scan interval: it spans {span}, the scans "
                        f"{times[0]:.3f}..{times[-1]:.3f} s (sequence clock)", path)


def _drive_table(imu_root: Path) -> dict[str, tuple[str, int]]:
    table_file = imu_root / "drives.json"
    if table_file.is_file():
        try:
            raw = json.loads(table_file.read_text())
            return {str(k): (str(v["drive"]), int(v.get("start_frame", 0))) for k, v in raw.items()}
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise UserError(f"not a {{seq: {{drive, start_frame}}}} table ({exc})", table_file) from None
    return {k: (d, s) for k, (d, s, _) in SEQUENCE_TO_DRIVE.items()}


def _find_drive(imu_root: Path, drive: str) -> list[Path]:
    date = drive[:10]
    names = [drive, f"{drive}_extract", f"{drive}_sync"]
    return [base / n for base in (imu_root, imu_root / date) for n in names]


def _read_oxts_lines(data_dir: Path, n: int, ts_path: Path) -> np.ndarray:
    files = sorted(data_dir.glob("*.txt"))
    if len(files) != n:
        raise UserError(f"{len(files)} OXTS data files but {n} timestamps in {ts_path.name}", data_dir)
    out = np.empty((n, 6))
    for k, f in enumerate(files):
        vals = f.read_text().split()
        if len(vals) < 20:
            raise UserError(f"{len(vals)} numbers, an OXTS line has 30", f)
        try:
            out[k, :3] = [float(v) for v in vals[OXTS_ACC]]
            out[k, 3:] = [float(v) for v in vals[OXTS_GYRO]]
        except ValueError:
            raise UserError("not a number", f) from None
    return out


def read_oxts(imu_root: Path, seq: str, times: np.ndarray, max_gap: float = MAX_GAP_S
              ) -> tuple[ImuStream, np.ndarray, list[Path]]:
    """OXTS of sequence ``seq`` on its clock: (stream, imu_valid (N-1,), files read).

    Raises :class:`NoImuError` when the drive is unknown or not present.
    """
    if seq in UNPUBLISHED and not (imu_root / "drives.json").is_file():
        raise NoImuError(f"KITTI sequence {seq} has no IMU: its raw drive was never published", imu_root)
    table = _drive_table(imu_root)
    if seq not in table:
        raise NoImuError(f"no raw drive known for sequence {seq} (drives.json or KITTI's table)", imu_root)
    drive, start = table[seq]
    cands = [d for d in _find_drive(imu_root, drive) if (d / "oxts" / "timestamps.txt").is_file()]
    if not cands:
        raise NoImuError(f"OXTS of drive {drive} (sequence {seq}) not found under this folder", imu_root)
    ddir = cands[0]
    ts_path = ddir / "oxts" / "timestamps.txt"
    t_raw = read_datetimes(ts_path)
    vals = _read_oxts_lines(ddir / "oxts" / "data", len(t_raw), ts_path)
    dt = np.diff(t_raw)
    back = np.nonzero(dt < 0)[0]
    if back.size:
        raise UserError(f"line {back[0] + 2}: timestamps are not monotonic (time goes back "
                        f"{-dt[back[0]]:.3f} s)", ts_path)
    dup = np.nonzero(dt == 0)[0]
    if dup.size:
        warn(f"{ts_path}: {dup.size} repeated timestamps dropped")
        keep = np.ones(len(t_raw), dtype=bool)
        keep[dup + 1] = False
        t_raw, vals = t_raw[keep], vals[keep]

    # scan times of this sequence in the OXTS clock; a sync folder beside an extract one
    # holds the frame numbering the odometry benchmark uses
    vt_cands = [ddir.with_name(drive + "_sync") / "velodyne_points" / "timestamps.txt",
                ddir / "velodyne_points" / "timestamps.txt"]
    vt_path = next((p for p in vt_cands if p.is_file()), vt_cands[-1])
    velo_raw = read_datetimes(vt_path)
    n = len(times)
    if len(velo_raw) < start + n:
        raise UserError(f"{len(velo_raw)} scan timestamps, sequence {seq} needs raw frames "
                        f"{start}..{start + n - 1}", vt_path)
    scan_raw = velo_raw[start:start + n]
    if np.any(np.diff(scan_raw) <= 0):
        k = int(np.nonzero(np.diff(scan_raw) <= 0)[0][0])
        raise UserError(f"line {start + k + 2}: timestamps are not monotonic", vt_path)
    drift = np.abs((scan_raw - scan_raw[0]) - (times - times[0])).max()
    if drift > 0.05:
        warn(f"{vt_path}: raw scan times differ from times.txt by up to {drift:.3f} s "
             f"(is start_frame {start} right for sequence {seq}?)")
    t_seq = to_sequence_clock(t_raw, scan_raw, times)
    stream = finite_stream(np.column_stack([t_seq, vals]), times, max_gap)
    if stream.nonfinite:
        warn(f"{ddir / 'oxts' / 'data'}: {stream.nonfinite} OXTS records with a non-finite acceleration or "
             "angular rate: read as IMU holes")
    check_coverage(times, stream.samples, ts_path)
    files = [ts_path, vt_path, *sorted((ddir / "oxts" / "data").glob("*.txt"))]
    return stream, pair_validity(times, stream), files


def to_sequence_clock(t: np.ndarray, scan_raw: np.ndarray, scan_seq: np.ndarray) -> np.ndarray:
    """Map raw-clock times onto the sequence clock, each raw scan interval linearly onto its times.txt interval."""
    out = np.interp(t, scan_raw, scan_seq)
    before, after = t < scan_raw[0], t > scan_raw[-1]
    out[before] = t[before] - scan_raw[0] + scan_seq[0]
    out[after] = t[after] - scan_raw[-1] + scan_seq[-1]
    return out


def read_imu_mat(path: Path, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pre-aligned KITTI IMU (``imu_data_interp``, 11 rows per interval, shared ends) on the clock of ``times``.

    Returns ``(samples (M, 7), imu_valid (N-1,))``; rows ``10 i .. 10 (i+1)`` get times
    evenly spaced over ``[t_i, t_{i+1}]``. Intervals with non-finite rows are invalid.
    """
    import scipy.io

    if not path.is_file():
        raise NoImuError("pre-aligned IMU file not found", path)
    try:
        m = scipy.io.loadmat(path)
    except Exception as exc:  # scipy raises several types for corrupt files
        raise UserError(f"not a readable MATLAB file ({exc.__class__.__name__})", path) from None
    if "imu_data_interp" not in m:
        raise UserError(f"no 'imu_data_interp' array (keys: {[k for k in m if not k.startswith('__')]})", path)
    a = np.asarray(m["imu_data_interp"], dtype=np.float64)
    n = len(times)
    need = (n - 1) * MAT_ROWS_PER_INTERVAL + 1
    if a.ndim != 2 or a.shape[1] != 6:
        raise UserError(f"imu_data_interp has shape {a.shape}, expected (rows, 6)", path)
    if a.shape[0] != need:
        raise UserError(f"IMU does not cover every scan interval: {a.shape[0]} rows, {n} scans need "
                        f"(N-1)*{MAT_ROWS_PER_INTERVAL}+1 = {need}", path)
    t = np.interp(np.arange(need) / MAT_ROWS_PER_INTERVAL, np.arange(n), times)
    finite = np.isfinite(a).all(axis=1)
    r = MAT_ROWS_PER_INTERVAL
    valid = np.array([finite[r * i: r * (i + 1) + 1].all() for i in range(n - 1)], dtype=bool)
    return np.column_stack([t, a]), valid


# --------------------------------------------------------------------------- the source

@register_source("kitti", list_kitti_sequences)
def open_kitti(root: str | Path, seq: str, imu_source: str = "oxts", imu_root: str | Path | None = None,
               max_gap: float = MAX_GAP_S, gt: bool = True) -> Sequence:
    """Open KITTI odometry sequence ``seq`` under ``root`` (also the simulator's output).

    ``imu_source``: "oxts" (raw OXTS under ``imu_root``, default ROOT/raw), "mat"
    (pre-aligned NN.mat under ``imu_root``, default ROOT/imu) or "none".
    ``gt=False`` skips the ground truth (scan-only readers).
    Raises :class:`NoImuError` when an IMU is asked for but the sequence has none.
    """
    root = Path(root)
    seq = str(seq)
    seq_dir = root / "sequences" / seq
    if not seq_dir.is_dir():
        raise UserError(f"sequence {seq} not found", seq_dir)
    scans = sorted((seq_dir / "velodyne").glob("*.bin"))
    if not scans:
        raise UserError("no .bin scans", seq_dir / "velodyne")
    times_path = seq_dir / "times.txt"
    times = formats.read_times(times_path)
    if len(times) != len(scans):
        raise UserError(f"{len(times)} times but {len(scans)} scans", times_path)
    calib_path = seq_dir / "calib.txt"
    Tr = formats.read_calib(calib_path)["Tr"]
    files = [times_path, calib_path, *scans]

    pose_path = root / "poses" / f"{seq}.txt"
    poses = None
    if gt and pose_path.is_file():
        poses = load_gt_velo(pose_path, len(scans), Tr)
        files.append(pose_path)

    images = _images(seq_dir, len(scans))
    for v in images.values():
        files += v

    imu, valid, info = None, None, {}
    if imu_source == "oxts":
        iroot = Path(imu_root) if imu_root else root / "raw"
        stream, valid, ifiles = read_oxts(iroot, seq, times, max_gap)
        imu, files = stream.samples, files + ifiles
        info = {"imu_holes": stream.holes, "imu_filled": stream.filled, "imu_nonfinite": stream.nonfinite}
        if stream.holes:
            warn(f"sequence {seq}: {len(stream.holes)} IMU holes >= {max_gap} s, "
                 f"{int((~valid).sum())} pairs marked invalid")
    elif imu_source == "mat":
        mat = (Path(imu_root) if imu_root else root / "imu") / f"{seq}.mat"
        imu, valid = read_imu_mat(mat, times)
        files.append(mat)
    elif imu_source != "none":
        raise UserError(f"imu_source {imu_source!r} is not one of oxts, mat, none")

    return Sequence(seq, times, scans, formats.read_bin, Tr=Tr, poses=poses, imu=imu, imu_valid=valid,
                    image_files=images, image_readers={"rgb": read_rgb, "depth": read_depth_png},
                    files=files, source="kitti", info=info)
