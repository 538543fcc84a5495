"""The one record every data source yields: :class:`Frame`, and the :class:`Sequence` it comes from.

A source is a function ``open_fn(root, seq, **opts) -> Sequence`` registered in
:data:`SOURCES` (``"kitti"``: KITTI odometry + raw OXTS or pre-aligned IMU, also
the simulator's default output; ``"gazebo"``: the paper's Gazebo layout). Every
later stage (pre-processing, cache, datasets) reads sequences only through this
interface, so a new source is one function and one registry entry.

Frames and units:

- ``times`` (N,) seconds, strictly increasing (the sequence's own clock).
- ``scan(i)`` (K, 4) float32 ``x y z reflectance`` in the Velodyne (LiDAR) frame, metres.
- ``poses`` (N, 4, 4) float64: the LiDAR pose of frame i in the LiDAR frame of frame 0
  (KITTI's cam0 ground truth is converted with ``Tr``); None when there is no ground truth.
- ``imu`` (M, 7) float64 rows ``[t, ax, ay, az, wx, wy, wz]`` (same clock as ``times``,
  m/s^2 including gravity, rad/s, body frame: OXTS for KITTI, LiDAR for the simulator);
  None when the sequence has no IMU.
- ``imu_valid`` (N-1,) bool: pair i (frames i, i+1) is covered by the IMU stream.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence as SequenceT

import numpy as np

from transfusionodom.errors import UserError

IMAGE_KINDS = ("rgb", "depth")


class DataWarning(UserWarning):
    """Something odd but recoverable in a data set (an empty scan, an IMU hole, no IMU)."""


def warn(message: str) -> None:
    warnings.warn(message, DataWarning, stacklevel=2)


@dataclass
class Frame:
    """One LiDAR frame with what was recorded until the next one.

    ``imu`` holds the samples of pair (index, index+1): every sample with
    ``time <= t <= next time`` plus the nearest sample on either side (so a
    resampler can interpolate at both ends); empty for the last frame or without IMU.
    """

    index: int
    time: float                         # s
    scan: np.ndarray                    # (K, 4) float32, LiDAR frame, m
    imu: np.ndarray                     # (k, 7) float64 [t, ax, ay, az, wx, wy, wz]
    pose: np.ndarray | None             # (4, 4) float64, LiDAR frame of frame 0
    images: dict[str, np.ndarray] = field(default_factory=dict)  # "rgb" (H,W,3) uint8, "depth" (H,W) m


def read_rgb(path: str | Path) -> np.ndarray:
    """An 8-bit colour image -> (H, W, 3) uint8."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise UserError("image not found", path)
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except OSError as exc:
        raise UserError(f"not a readable image ({exc})", path) from None


def read_depth_png(path: str | Path, scale: float = 1e-3) -> np.ndarray:
    """A 16-bit depth PNG (``scale`` metres per unit; millimetres by default) -> (H, W) float32 m, 0 = no depth."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise UserError("depth image not found", path)
    try:
        with Image.open(path) as im:
            d = np.asarray(im, dtype=np.float32)
    except OSError as exc:
        raise UserError(f"not a readable depth image ({exc})", path) from None
    if d.ndim != 2:
        raise UserError(f"depth image must have one channel, has shape {d.shape}", path)
    return d * np.float32(scale)


class Sequence:
    """A recorded (or simulated) drive: times, scans, optional poses, IMU and images.

    Scans and images stay on disk and are read on demand by ``scan(i)`` /
    ``image(i, kind)``; everything else is in memory. ``files`` lists the input
    files the sequence was built from (the cache fingerprints them).
    """

    def __init__(
        self,
        name: str,
        times: np.ndarray,
        scan_files: SequenceT[Path],
        scan_reader: Callable[[Path], np.ndarray],
        *,
        Tr: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        imu: np.ndarray | None = None,
        imu_valid: np.ndarray | None = None,
        image_files: dict[str, SequenceT[Path]] | None = None,
        image_readers: dict[str, Callable[[Path], np.ndarray]] | None = None,
        files: SequenceT[Path] = (),
        source: str = "",
        info: dict | None = None,
    ):
        self.name = str(name)
        self.times = np.asarray(times, dtype=np.float64)
        self.scan_files = [Path(p) for p in scan_files]
        self._scan_reader = scan_reader
        self.Tr = np.eye(4) if Tr is None else np.asarray(Tr, dtype=np.float64)
        self.poses = None if poses is None else np.asarray(poses, dtype=np.float64)
        self.imu = None if imu is None else np.asarray(imu, dtype=np.float64)
        n_pairs = max(len(self.times) - 1, 0)
        if imu_valid is None:
            imu_valid = np.full(n_pairs, self.imu is not None)
        self.imu_valid = np.asarray(imu_valid, dtype=bool)
        self.image_files = {k: [Path(p) for p in v] for k, v in (image_files or {}).items()}
        self._image_readers = dict(image_readers or {})
        self.files = [Path(p) for p in files]
        self.source = source
        self.info = dict(info or {})
        self._check()

    def _check(self) -> None:
        n = len(self.times)
        if len(self.scan_files) != n:
            raise ValueError(f"{self.name}: {len(self.scan_files)} scans but {n} times")
        if self.poses is not None and self.poses.shape != (n, 4, 4):
            raise ValueError(f"{self.name}: poses {self.poses.shape}, expected ({n}, 4, 4)")
        if self.imu_valid.shape != (max(n - 1, 0),):
            raise ValueError(f"{self.name}: imu_valid {self.imu_valid.shape}, expected ({n - 1},)")
        for kind, paths in self.image_files.items():
            if kind not in IMAGE_KINDS:
                raise ValueError(f"unknown image kind {kind!r}")
            if len(paths) != n:
                raise ValueError(f"{self.name}: {len(paths)} {kind} images but {n} scans")

    def __len__(self) -> int:
        return len(self.times)

    def __repr__(self) -> str:
        imu = "no IMU" if self.imu is None else f"IMU {len(self.imu)} samples, {int(self.imu_valid.sum())}/{len(self.imu_valid)} pairs valid"
        return (f"Sequence({self.source}:{self.name}, {len(self)} frames, "
                f"{'GT' if self.poses is not None else 'no GT'}, {imu}, images {sorted(self.image_files)})")

    @property
    def has_imu(self) -> bool:
        return self.imu is not None

    @property
    def image_kinds(self) -> list[str]:
        return [k for k in IMAGE_KINDS if k in self.image_files]

    def scan(self, i: int) -> np.ndarray:
        """(K, 4) float32 points of frame i in the LiDAR frame (may be empty or hold NaN)."""
        return self._scan_reader(self.scan_files[i])

    def image(self, i: int, kind: str) -> np.ndarray:
        """``"rgb"`` (H, W, 3) uint8 or ``"depth"`` (H, W) float32 metres of frame i."""
        if kind not in self.image_files:
            raise UserError(f"sequence {self.name} has no {kind} images", self.scan_files[i].parent.parent)
        reader = self._image_readers.get(kind, read_rgb if kind == "rgb" else read_depth_png)
        return reader(self.image_files[kind][i])

    def pair_imu(self, i: int) -> np.ndarray:
        """IMU samples of pair (i, i+1): ``t_i <= t <= t_{i+1}`` plus one neighbour each side. (k, 7)."""
        if self.imu is None or i >= len(self) - 1:
            return np.zeros((0, 7))
        t = self.imu[:, 0]
        lo = np.searchsorted(t, self.times[i], side="left")
        hi = np.searchsorted(t, self.times[i + 1], side="right")
        return self.imu[max(lo - 1, 0): min(hi + 1, len(t))]

    def frame(self, i: int, images: bool = True) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        imgs = {k: self.image(i, k) for k in self.image_kinds} if images else {}
        return Frame(index=i, time=float(self.times[i]), scan=self.scan(i), imu=self.pair_imu(i),
                     pose=None if self.poses is None else self.poses[i], images=imgs)

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)


# name -> open function; filled by register_source in io/kitti.py and io/gazebo.py
SOURCES: dict[str, Callable[..., Sequence]] = {}
_SOURCE_MODULES = {"kitti": "transfusionodom.io.kitti", "gazebo": "transfusionodom.io.gazebo"}
# name -> function listing the sequence names found under a root
_LISTERS: dict[str, Callable[[Path], list[str]]] = {}


def register_source(name: str, lister: Callable[[Path], list[str]] | None = None):
    """Decorator: ``@register_source("kitti", list_fn)`` puts an open function into :data:`SOURCES`."""

    def deco(fn):
        SOURCES[name] = fn
        if lister is not None:
            _LISTERS[name] = lister
        return fn

    return deco


def _load_all() -> None:
    import importlib

    for mod in _SOURCE_MODULES.values():
        importlib.import_module(mod)


def open_sequence(source: str, root: str | Path, seq: str, **opts) -> Sequence:
    """Open sequence ``seq`` of the data set at ``root`` with source ``source`` (a :data:`SOURCES` key)."""
    _load_all()
    if source not in SOURCES:
        raise UserError(f"unknown data source {source!r} (choose from {', '.join(sorted(SOURCES))})")
    return SOURCES[source](root, seq, **opts)


def list_sequences(source: str, root: str | Path) -> list[str]:
    """Sequence names present under ``root`` for ``source``, sorted."""
    _load_all()
    root = Path(root)
    if not root.is_dir():
        raise UserError("data folder not found", root)
    if source not in _LISTERS:
        raise UserError(f"unknown data source {source!r} (choose from {', '.join(sorted(_LISTERS))})")
    return _LISTERS[source](root)
