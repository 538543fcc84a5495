"""The paper's public Gazebo multi-modal layout -> :class:`Sequence` (also ``tfodom simulate --layout gazebo``).

The paper's data set is extracted from rosbags by small scripts (RakugenSon/
Multi-modal-dataset-for-odometry-estimation): ground truth in TUM format, the IMU as
text, RGB and 16-bit depth PNGs named by their timestamp, point clouds as PCD named
by their timestamp. One folder per sequence::

    ROOT/<seq>/velodyne/<t>.pcd     (also lidar/, pcd/, velodyne_points/) point clouds, LiDAR frame
    ROOT/<seq>/gt.txt               (also groundtruth.txt, ground_truth.txt) ``t tx ty tz qx qy qz qw``
    ROOT/<seq>/imu.txt              ``t wx wy wz ax ay az`` (rad/s, m/s^2 incl. gravity)
    ROOT/<seq>/rgb/<t>.png          (also color/, image/) 8-bit RGB
    ROOT/<seq>/depth/<t>.png        16-bit depth, millimetres

``<t>`` is the stamp in seconds (``%.6f``, or ROS's ``sec.nsec``). The scan times are
the PCD names; the ground truth (odometry rate) is interpolated at them (linear
translation, slerp rotation) and taken as the LiDAR pose (the simulator's body frame
is the LiDAR frame; for another mounting pass ``T_body_lidar``). Images are matched
to the nearest scan time. The IMU goes through the same hole handling as KITTI's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.io.formats import refuse_nonfinite
from transfusionodom.io.kitti import MAX_GAP_S, NoImuError, check_coverage, fill_short_gaps, pair_validity
from transfusionodom.io.clouds import read_pcd, write_pcd  # noqa: F401  (re-exported: the Gazebo layout's clouds)
from transfusionodom.io.sources import Sequence, read_depth_png, read_rgb, register_source, warn

LIDAR_DIRS = ("velodyne", "lidar", "pcd", "velodyne_points", "points")
GT_FILES = ("gt.txt", "groundtruth.txt", "ground_truth.txt")
IMU_FILES = ("imu.txt",)
RGB_DIRS = ("rgb", "color", "image")
DEPTH_DIRS = ("depth",)
IMAGE_TOLERANCE_S = 0.05     # an image further than this from its scan is refused

def _stamp(p: Path) -> float:
    try:
        t = float(p.stem)
    except ValueError:
        raise UserError("file name is not a timestamp in seconds (e.g. 1650000000.123456.pcd)", p) from None
    if not np.isfinite(t):
        raise UserError("file name is not a finite timestamp in seconds (e.g. 1650000000.123456.pcd)", p)
    return t


def _first(d: Path, names, want_dir: bool) -> Path | None:
    for n in names:
        p = d / n
        if (p.is_dir() if want_dir else p.is_file()):
            return p
    return None


TUM_COLUMNS = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def read_table(path: Path, cols: int, columns: tuple[str, ...] | None = None) -> np.ndarray:
    """A whitespace table of ``cols`` numbers a line (``#`` comments) with increasing first column (the time)."""
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except ValueError as exc:
        raise UserError(f"not a table of numbers ({exc})", path) from None
    if a.size == 0:
        raise UserError("file is empty", path)
    if a.shape[1] != cols:
        raise UserError(f"{a.shape[1]} numbers a line, expected {cols}", path)
    refuse_nonfinite(a, path, columns)
    bad = np.nonzero(np.diff(a[:, 0]) <= 0)[0]
    if bad.size:
        raise UserError(f"line {bad[0] + 2}: timestamps are not monotonic", path)
    return a


def interpolate_tum(gt: np.ndarray, times: np.ndarray, path: Path) -> np.ndarray:
    """TUM rows ``t tx ty tz qx qy qz qw`` -> (N, 4, 4) poses at ``times`` (linear + slerp)."""
    from scipy.spatial.transform import Rotation, Slerp

    t = gt[:, 0]
    eps = 1e-6
    if times[0] < t[0] - eps or times[-1] > t[-1] + eps:
        raise UserError(f"ground truth spans {t[0]:.6f}..{t[-1]:.6f} s, the scans "
                        f"{times[0]:.6f}..{times[-1]:.6f} s: it does not cover every scan", path)
    tq = np.clip(times, t[0], t[-1])
    for cols, what in ((slice(0, 1), "time"), (slice(1, 4), "position"), (slice(4, 8), "quaternion")):
        bad = np.nonzero(~np.isfinite(gt[:, cols]).all(axis=1))[0]
        if bad.size:
            raise UserError(f"ground truth row {int(bad[0]) + 1} (of {len(gt)}): {what} "
                            f"{np.round(gt[bad[0], cols], 6).tolist()} is not finite", path)
    q = gt[:, 4:8]
    norms = np.linalg.norm(q, axis=1)
    if np.any(norms < 1e-6):
        raise UserError(f"ground truth row {int(np.argmax(norms < 1e-6)) + 1}: zero quaternion", path)
    T = np.tile(np.eye(4), (len(times), 1, 1))
    if len(t) == 1:
        T[:, :3, :3] = Rotation.from_quat(q[0] / norms[0]).as_matrix()
        T[:, :3, 3] = gt[0, 1:4]
        return T
    T[:, :3, :3] = Slerp(t, Rotation.from_quat(q / norms[:, None]))(tq).as_matrix()
    for k in range(3):
        T[:, k, 3] = np.interp(tq, t, gt[:, 1 + k])
    return T


def list_gazebo_sequences(root: Path) -> list[str]:
    return sorted(p.name for p in Path(root).iterdir()
                  if p.is_dir() and (lid := _first(p, LIDAR_DIRS, True)) is not None and any(lid.glob("*.pcd")))


def _match_images(folder: Path, times: np.ndarray) -> list[Path]:
    files = sorted(folder.glob("*.png"), key=_stamp)
    if not files:
        raise UserError("no .png images", folder)
    st = np.array([_stamp(f) for f in files])
    k = np.clip(np.searchsorted(st, times), 1, len(st) - 1) if len(st) > 1 else np.zeros(len(times), int)
    if len(st) > 1:
        k = np.where(np.abs(st[k - 1] - times) <= np.abs(st[k] - times), k - 1, k)
    far = np.abs(st[k] - times)
    if far.max() > IMAGE_TOLERANCE_S:
        i = int(far.argmax())
        raise UserError(f"no image within {IMAGE_TOLERANCE_S * 1e3:.0f} ms of scan {i} (t = {times[i]:.6f} s; "
                        f"nearest {far[i] * 1e3:.0f} ms away)", folder)
    return [files[j] for j in k]


@register_source("gazebo", list_gazebo_sequences)
def open_gazebo(root: str | Path, seq: str, imu: bool = True, T_body_lidar: np.ndarray | None = None,
                max_gap: float = MAX_GAP_S, gt: bool = True) -> Sequence:
    """Open sequence folder ``root/seq`` of the Gazebo layout (module docstring); ``gt=False`` skips the ground truth."""
    d = Path(root) / str(seq)
    if not d.is_dir():
        raise UserError(f"sequence {seq} not found", d)
    lidar = _first(d, LIDAR_DIRS, True)
    if lidar is None:
        raise UserError(f"no point cloud folder (one of {', '.join(LIDAR_DIRS)})", d)
    scans = sorted(lidar.glob("*.pcd"), key=_stamp)
    if not scans:
        raise UserError("no .pcd point clouds", lidar)
    times = np.array([_stamp(p) for p in scans])
    bad = np.nonzero(np.diff(times) <= 0)[0]
    if bad.size:
        raise UserError(f"two point clouds share the timestamp {times[bad[0]]:.6f} s", lidar)
    files = list(scans)

    poses = None
    gt_path = _first(d, GT_FILES, False)
    if gt and gt_path is not None:
        T = interpolate_tum(read_table(gt_path, 8, TUM_COLUMNS), times, gt_path)
        if T_body_lidar is not None:
            T = T @ np.asarray(T_body_lidar, dtype=np.float64)
        poses = np.linalg.inv(T[0]) @ T
        files.append(gt_path)

    samples, valid, info = None, None, {}
    if imu:
        imu_path = _first(d, IMU_FILES, False)
        if imu_path is None:
            raise NoImuError(f"no IMU file ({', '.join(IMU_FILES)})", d)
        a = read_table(imu_path, 7, ("t", "wx", "wy", "wz", "ax", "ay", "az"))
        raw = np.column_stack([a[:, 0], a[:, 4:7], a[:, 1:4]])          # -> [t, ax, ay, az, wx, wy, wz]
        stream = fill_short_gaps(raw, max_gap)
        check_coverage(times, stream.samples, imu_path)
        samples, valid = stream.samples, pair_validity(times, stream)
        info = {"imu_holes": stream.holes, "imu_filled": stream.filled}
        if stream.holes:
            warn(f"sequence {seq}: {len(stream.holes)} IMU holes >= {max_gap} s, "
                 f"{int((~valid).sum())} pairs marked invalid")
        files.append(imu_path)

    images = {}
    for kind, names in (("rgb", RGB_DIRS), ("depth", DEPTH_DIRS)):
        folder = _first(d, names, True)
        if folder is not None:
            images[kind] = _match_images(folder, times)
            files += sorted(set(images[kind]))

    return Sequence(str(seq), times, scans, read_pcd, Tr=np.eye(4), poses=poses, imu=samples, imu_valid=valid,
                    image_files=images, image_readers={"rgb": read_rgb, "depth": read_depth_png},
                    files=files, source="gazebo", info=info)
