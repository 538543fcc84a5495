"""Baselines on the same sequences as the learned models.

``tfodom baseline NAME --data DIR --seqs NN ... --out PRED_DIR``

NAME is one of :data:`BASELINES`:

- ``kiss-icp``: KISS-ICP (Vizzo et al., RA-L 2023), the geometric LiDAR odometry, on the
  raw scans; range limits per sensor (HDL-64 120 m, VLP-16 100 m), deskew off, voxel size by
  KISS-ICP's own rule (max_range / 100).
- ``imu``: strapdown integration of the IMU alone, from the true initial pose and velocity.
- ``zero``: no motion (every pose is the first one).
- ``constant-velocity``: the constant-velocity motion model run online on KISS-ICP: pair i is
  given the motion KISS-ICP estimated for pair i - 1 (pair 0: no motion), i.e. the prediction
  a LiDAR odometry makes before it registers the new scan. Its gap to ``kiss-icp`` is what the
  current scan adds; no ground truth is used. (Repeating the ground truth of pair 0, its old
  rule, equalled ``zero`` on every drive that starts at rest.)

Each writes, per sequence, ``PRED_DIR/NN.txt`` (KITTI format, cam0 frame, converted from
the LiDAR frame with the sequence's ``Tr``, the same as ``tfodom predict``) and
``PRED_DIR/NN_time.txt`` (one line per frame: seconds spent on that frame), and a summary
``PRED_DIR/baseline_NAME.json`` (options, per-sequence frame count and timing).

All functions below work on arrays in the LiDAR frame; only :func:`write_baseline` touches files.
The command's options live in :mod:`transfusionodom.cli.baseline`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.fsutil import write_text
from transfusionodom.io.formats import read_poses, write_poses
from transfusionodom.io.kitti import _drive_table, _find_drive, read_datetimes
from transfusionodom.io.sources import list_sequences, open_sequence

BASELINES = ("kiss-icp", "imu", "zero", "constant-velocity")
GRAVITY = 9.81                                       # m/s^2
# sensor -> (min_range, max_range) in metres for KISS-ICP
SENSOR_RANGES = {"hdl64": (1.0, 120.0), "vlp16": (1.0, 100.0)}


# ----------------------------------------------------------------------------- floors
def zero_motion(n: int) -> np.ndarray:
    """(n, 4, 4) identity poses: the vehicle never moves."""
    return np.tile(np.eye(4), (n, 1, 1))


def constant_velocity(first_f2f: np.ndarray, n: int) -> np.ndarray:
    """(n, 4, 4) poses from repeating one relative motion (4, 4): ``T_i = first_f2f ** i``."""
    out = [np.eye(4)]
    for _ in range(n - 1):
        out.append(out[-1] @ first_f2f)
    return np.stack(out)


def lagged_motion(poses: np.ndarray) -> np.ndarray:
    """The constant-velocity model on an online estimate: poses (N, 4, 4) whose pair i moves by
    the estimate's pair i - 1 (pair 0 does not move). Uses only motion known before frame i + 1."""
    P = np.asarray(poses, dtype=np.float64)
    f2f = np.linalg.solve(P[:-1], P[1:])                 # (N-1, 4, 4): inv(P_i) P_{i+1}
    out = [P[0]] if len(P) else []
    for i in range(1, len(P)):
        out.append(out[-1] @ (f2f[i - 2] if i >= 2 else np.eye(4)))
    return np.stack(out) if out else P.copy()


# ----------------------------------------------------------------------------- IMU strapdown
def strapdown(t: np.ndarray, f: np.ndarray, w: np.ndarray, R0: np.ndarray, p0: np.ndarray,
              v0: np.ndarray, gravity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate specific force and angular rate (body frame) into world orientation, velocity, position.

    Args:
        t: (K,) sample times, s, increasing.
        f: (K, 3) specific force, m/s^2 (accelerometer: acceleration minus gravity, body frame).
        w: (K, 3) angular rate, rad/s, body frame.
        R0, p0, v0: world-from-body rotation (3, 3), position (3,) m and velocity (3,) m/s at t[0].
        gravity: (3,) gravity in the world frame, m/s^2 (e.g. (0, 0, -9.81)).
    Returns:
        R (K, 3, 3), v (K, 3), p (K, 3) at the sample times.

    Orientation: ``R_{k+1} = R_k exp((w_k + w_{k+1}) / 2 * dt)`` (trapezoid on the rate).
    World acceleration ``a = R f + g`` taken linear over each step, which integrates
    velocity (trapezoid) and position (``dt^2 (a_k / 3 + a_{k+1} / 6)``) exactly for it.
    """
    from transfusionodom.geometry import np_so3_exp   # torch: imported where needed, not by `--help`

    t = np.asarray(t, dtype=np.float64)
    dt = np.diff(t)                                              # (K-1,)
    dR = np_so3_exp(0.5 * (w[:-1] + w[1:]) * dt[:, None])          # (K-1, 3, 3)
    R = np.empty((len(t), 3, 3))
    R[0] = R0
    for k in range(len(dt)):
        R[k + 1] = R[k] @ dR[k]
    a = np.einsum("kij,kj->ki", R, f) + gravity                  # (K, 3) world acceleration
    dv = 0.5 * (a[:-1] + a[1:]) * dt[:, None]
    v = np.concatenate([v0[None], v0 + np.cumsum(dv, axis=0)])
    dp = v[:-1] * dt[:, None] + dt[:, None] ** 2 * (a[:-1] / 3.0 + a[1:] / 6.0)
    p = np.concatenate([p0[None], p0 + np.cumsum(dp, axis=0)])
    return R, v, p


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def imu_only(times: np.ndarray, imu: np.ndarray, gt_first: np.ndarray, gravity=(0.0, 0.0, -GRAVITY),
             T_lidar_imu: np.ndarray | None = None) -> np.ndarray:
    """Strapdown odometry of the IMU alone, given the true first two poses.

    Args:
        times: (N,) scan times, s.
        imu: (M, 7) ``[t, ax, ay, az, wx, wy, wz]``, body (IMU) frame, same clock.
        gt_first: (2, 4, 4) ground-truth LiDAR poses of frames 0 and 1 in the LiDAR frame of frame 0
            (the world of the integration).
        gravity: gravity in that world frame, m/s^2.
        T_lidar_imu: (4, 4) IMU-to-LiDAR extrinsics (maps IMU-frame points into the LiDAR frame);
            identity when the IMU is the LiDAR frame (simulator).
    Returns:
        (N, 4, 4) LiDAR poses in the LiDAR frame of frame 0.

    The initial velocity is the one that, integrated with the IMU over the first pair, lands
    exactly on the ground-truth position of frame 1: the finite difference of the first two
    poses corrected by the IMU's own double integral over that pair (the plain finite
    difference is the mean velocity of the pair, off by a * dt / 2). The IMU is linearly
    interpolated at the scan times; gaps in the stream are bridged the same way.
    """
    times = np.asarray(times, dtype=np.float64)
    imu = np.asarray(imu, dtype=np.float64)
    T_li = np.eye(4) if T_lidar_imu is None else np.asarray(T_lidar_imu, dtype=np.float64)
    T_il = np.linalg.inv(T_li)
    g = np.asarray(gravity, dtype=np.float64)
    ts = imu[:, 0]
    inside = (ts > times[0]) & (ts < times[-1])
    grid = np.union1d(ts[inside], times)                         # (K,) sample + scan times
    meas = np.stack([np.interp(grid, ts, imu[:, c]) for c in range(1, 7)], axis=1)   # (K, 6)
    at = np.searchsorted(grid, times)                            # scan time -> grid index
    T0 = gt_first[0] @ T_li                                       # world-from-IMU at frame 0
    T1 = gt_first[1] @ T_li
    R, _, p = strapdown(grid, meas[:, :3], meas[:, 3:], T0[:3, :3], T0[:3, 3], np.zeros(3), g)
    dt1 = times[1] - times[0]
    v0 = (T1[:3, 3] - p[at[1]]) / dt1                            # p(t1) = p0 + v0 dt + (IMU part)
    p = p + v0[None] * (grid - grid[0])[:, None]
    out = np.tile(np.eye(4), (len(times), 1, 1))
    out[:, :3, :3] = np.stack([_orthonormalise(r) for r in R[at]])
    out[:, :3, 3] = p[at]
    return out @ T_il                                             # world-from-LiDAR


def gravity_from_attitude(roll: float, pitch: float, g: float = GRAVITY) -> np.ndarray:
    """Gravity (3,) in a body frame with that roll and pitch (rad) w.r.t. a z-up world: ``R^T (0, 0, -g)``.

    ``R = Ry(pitch) Rx(roll)`` (yaw does not change where gravity points in the body).
    """
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [roll, pitch, 0.0])
    return R.inv().apply([0.0, 0.0, -g])


def oxts_attitude_at_first_scan(imu_root: Path, seq: str) -> tuple[float, float] | None:
    """Roll and pitch (rad) of the OXTS record nearest the sequence's first scan, or None.

    Reads the raw OXTS layout (``IMU_ROOT/drives.json`` or KITTI's table -> drive folder ->
    ``oxts/timestamps.txt``, ``oxts/data/*.txt`` fields 3 and 4, and
    ``velodyne_points/timestamps.txt`` for the first scan's time). Both the simulator and
    KITTI raw write it.
    """
    try:
        table = _drive_table(imu_root)
    except UserError:
        return None
    if seq not in table:
        return None
    drive, start = table[seq]
    for d in _find_drive(imu_root, drive):
        ts, vt = d / "oxts" / "timestamps.txt", d / "velodyne_points" / "timestamps.txt"
        if not (ts.is_file() and vt.is_file()):
            continue
        t_oxts, t_scan = read_datetimes(ts), read_datetimes(vt)
        if len(t_scan) <= start:
            return None
        k = int(np.argmin(np.abs(t_oxts - t_scan[start])))
        files = sorted((d / "oxts" / "data").glob("*.txt"))
        if k >= len(files):
            return None
        vals = files[k].read_text().split()
        try:
            return float(vals[3]), float(vals[4])
        except (IndexError, ValueError):
            return None
    return None


# ----------------------------------------------------------------------------- KISS-ICP
@dataclass
class KissOptions:
    """How KISS-ICP is configured for a sensor (metres)."""
    sensor: str = "hdl64"
    min_range: float = 1.0
    max_range: float = 120.0
    voxel_size: float = 0.0          # 0 -> KISS-ICP's rule: max_range / 100
    deskew: bool = False
    threads: int = 0                 # 0 -> all cores


def kiss_options(sensor: str, min_range: float | None = None, max_range: float | None = None,
                 voxel_size: float | None = None, threads: int = 0) -> KissOptions:
    if sensor not in SENSOR_RANGES:
        raise UserError(f"unknown sensor {sensor!r} (choose from {', '.join(SENSOR_RANGES)})")
    lo, hi = SENSOR_RANGES[sensor]
    lo = lo if min_range is None else float(min_range)
    hi = hi if max_range is None else float(max_range)
    vs = hi / 100.0 if not voxel_size else float(voxel_size)
    return KissOptions(sensor=sensor, min_range=lo, max_range=hi, voxel_size=vs, threads=threads)


def kiss_icp(scans, opts: KissOptions) -> tuple[np.ndarray, np.ndarray]:
    """Run KISS-ICP over an iterable of (K, >=3) scans (LiDAR frame).

    Returns poses (N, 4, 4) relative to the first scan and per-frame seconds (N,).
    """
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    cfg = load_config(None)
    cfg.data.max_range = opts.max_range
    cfg.data.min_range = opts.min_range
    cfg.data.deskew = opts.deskew
    cfg.mapping.voxel_size = opts.voxel_size
    cfg.registration.max_num_threads = opts.threads
    odom = KissICP(config=cfg)
    poses, secs = [], []
    empty = np.array([])
    for pts in scans:
        pts = np.asarray(pts[:, :3], dtype=np.float64)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        t0 = time.perf_counter()
        odom.register_frame(pts, empty)
        secs.append(time.perf_counter() - t0)
        poses.append(np.asarray(odom.last_pose, dtype=np.float64).copy())
    return np.stack(poses), np.asarray(secs)


# ----------------------------------------------------------------------------- command
def detect_sensor(data: Path) -> str:
    """``vlp16`` if DIR/dataset.json names a VLP-16, else ``hdl64`` (KITTI's)."""
    meta = data / "dataset.json"
    if meta.is_file():
        try:
            text = meta.read_text().lower()
        except OSError:
            return "hdl64"
        if "vlp16" in text or "vlp-16" in text or "vlp_16" in text:
            return "vlp16"
    return "hdl64"


def run_baseline(name: str, seq, opts: KissOptions | None = None,
                 gravity=(0.0, 0.0, -GRAVITY)) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 4, 4) in the LiDAR frame of frame 0 and per-frame seconds (N,) for one Sequence."""
    n = len(seq)
    needs_gt = name == "imu"
    if needs_gt and (seq.poses is None or n < 2):
        raise UserError(f"the {name} baseline needs ground-truth poses (its initial velocity comes from them)",
                        getattr(seq, "name", None))
    t0 = time.perf_counter()
    if name == "zero":
        poses = zero_motion(n)
    elif name == "constant-velocity":
        est, secs = kiss_icp((seq.scan(i) for i in range(n)), opts or kiss_options("hdl64"))
        return lagged_motion(est), secs
    elif name == "imu":
        if seq.imu is None or len(seq.imu) < 2:
            raise UserError("the imu baseline needs an IMU stream", seq.name)
        T_li = seq.info.get("T_lidar_imu") if hasattr(seq, "info") else None
        g = seq.info.get("gravity", gravity) if hasattr(seq, "info") else gravity
        poses = imu_only(seq.times, seq.imu, seq.poses[:2], g, T_li)
    elif name == "kiss-icp":
        poses, secs = kiss_icp((seq.scan(i) for i in range(n)), opts or kiss_options("hdl64"))
        return poses, secs
    else:
        raise UserError(f"unknown baseline {name!r} (choose from {', '.join(BASELINES)})")
    secs = np.full(n, (time.perf_counter() - t0) / max(n, 1))
    return poses, secs


def source_options(name: str, source: str, imu_source: str = "oxts", imu_root: str | None = None) -> dict:
    """Options for io.sources.open_sequence: only the imu baseline reads the IMU."""
    if source == "kitti":
        opts = {"imu_source": imu_source if name == "imu" else "none"}
        if imu_root and name == "imu":
            opts["imu_root"] = imu_root
        return opts
    if source == "gazebo":
        return {"imu": name == "imu"}
    return {}


def write_baseline(name: str, data: str | Path, seqs: list[str] | None, out: str | Path, *,
                   source: str = "kitti", sensor: str = "auto", min_range: float | None = None,
                   max_range: float | None = None, voxel_size: float | None = None, threads: int = 0,
                   imu_source: str = "oxts", imu_root: str | None = None, gravity: str = "oxts",
                   log=print, kiss_dir: str | Path | None = None) -> dict:
    """Run baseline ``name`` on ``seqs`` of ``data`` and write NN.txt (cam0), NN_time.txt and
    baseline_NAME.json into ``out``; return the summary. What ``tfodom baseline`` does.

    ``kiss_dir``: for ``constant-velocity``, a ``kiss-icp`` output folder of the same sequences to
    lag instead of running KISS-ICP again (the lag commutes with the change to cam0, so the poses are
    the same to rounding; the time per frame is KISS-ICP's, read from its NN_time.txt).
    Every sequence is opened before anything is written (a bad one fails the whole call).
    """
    from transfusionodom.geometry import cam_from_velo   # torch: imported where needed, not by `--help`

    if name not in BASELINES:
        raise UserError(f"unknown baseline {name!r} (choose from {', '.join(BASELINES)})")
    data, out = Path(data), Path(out)
    seqs = list(seqs) if seqs else list_sequences(source, data)
    if not seqs:
        raise UserError("no sequences found", data)
    opts = None
    if name in ("kiss-icp", "constant-velocity"):
        opts = kiss_options(detect_sensor(data) if sensor == "auto" else sensor, min_range, max_range,
                            voxel_size, threads)
    summary = {"baseline": name, "data": str(data), "options": asdict(opts) if opts else {}, "sequences": {}}
    if name == "constant-velocity":
        summary["options"]["rule"] = ("pair i moves by KISS-ICP's estimate of pair i-1 (pair 0: no motion): "
                                      "the constant-velocity prediction on an online estimate, no ground truth")
    if name == "imu":
        summary["options"]["rule"] = ("strapdown from the GT pose of frame 0 and the velocity fitting GT frame 1; "
                                      "gravity 9.81 m/s^2, direction from the OXTS roll/pitch at the first scan, "
                                      "else -z of the first LiDAR frame")
    src_opts = source_options(name, source, imu_source, imu_root)
    opened = [open_sequence(source, data, s, **src_opts) for s in seqs]
    for s, seq in zip(seqs, opened):
        g = (0.0, 0.0, -GRAVITY)
        if name == "imu":
            att = None
            if gravity == "oxts" and source == "kitti" and imu_source == "oxts":
                att = oxts_attitude_at_first_scan(Path(imu_root) if imu_root else data / "raw", s)
            if att is not None:
                g = tuple(gravity_from_attitude(*att))
            summary["options"].setdefault("gravity", {})[s] = {
                "from": "OXTS roll/pitch at the first scan" if att is not None else "-z of the first LiDAR frame",
                "vector_m_s2": [float(v) for v in g]}
        reuse = Path(kiss_dir) if kiss_dir is not None and name == "constant-velocity" else None
        if reuse is not None and (reuse / f"{s}.txt").is_file() and (reuse / f"{s}_time.txt").is_file():
            cam = lagged_motion(read_poses(reuse / f"{s}.txt")[0])
            secs = np.loadtxt(reuse / f"{s}_time.txt", ndmin=1)
            write_poses(out / f"{s}.txt", cam)
        else:
            poses, secs = run_baseline(name, seq, opts, g)
            write_poses(out / f"{s}.txt", cam_from_velo(poses, seq.Tr))
        write_text(out / f"{s}_time.txt", "".join(f"{x:.6e}\n" for x in secs))
        summary["sequences"][s] = {"frames": len(seq), "total_s": float(secs.sum()),
                                   "mean_ms": float(1e3 * secs.mean()), "median_ms": float(1e3 * np.median(secs))}
        if log is not None:
            log(f"{name} {s}: {len(seq)} frames, {1e3 * secs.mean():.2f} ms/frame -> {out / (s + '.txt')}")
    write_text(out / f"baseline_{name}.json", json.dumps(summary, indent=2) + "\n")
    return summary
