"""Datasets over a pre-processed cache: windows of W consecutive pairs with f2f / f2g targets.

A *pair* i is frames (i, i+1) of a sequence. A window starting at frame s holds
pairs s .. s+W-1 (frames s .. s+W). Each sample is the batch dict of
docs/ARCHITECTURE.md without the batch axis::

    {"inputs": {"vertex": (W, 6, H, W) [vertex_i; vertex_i+1], "normal": (W, 6, H, W),
                "imu": (W, C, Hi, Wi) normalised IMU image of pair i,
                "rgb": (W, 6, Hc, Wc) in [0, 1], "depth": (W, 2, Hc, Wc) m},   # those asked for
     "f2f": (W, 4, 4) inv(T_i) T_i+1,  "f2g": (W, 4, 4) inv(T_s) T_i+1,   # LiDAR frame, float32
     "valid": (W,) bool (IMU covers the pair), "seq": str, "start": int}

``torch.utils.data.default_collate`` turns a list of them into the batch dict.
With ``batched=True`` the dataset also answers the DataLoader's ``__getitems__``
with a whole batch written straight into its tensors (no stacking copy; the fast
path the data module uses); :func:`collate_windows` then passes it through.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterable

import numpy as np
import torch
from torch.utils.data import Dataset, default_collate

from transfusionodom.errors import UserError
from transfusionodom.io.sources import warn
from transfusionodom.preprocess.cache import CachedSequence
from transfusionodom.preprocess.imu_image import ImuNormalizer, endpoint_ramp, imu_image

LIDAR = ("vertex", "normal")
IMAGES = ("rgb", "depth")
MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])                  # y -> -y, as a 4x4 (MIRROR @ T @ MIRROR)
MIRROR_IMU = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])  # [ax, ay, az, wx, wy, wz] under y -> -y
REVERSE_IMU = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])  # under t -> -t: the gyro changes sign


class single_thread:
    """Run the loader's large copies on one intra-op thread (restored afterwards).

    The copies are memory-bound; with more threads on a busy machine OpenMP's
    barriers spin against other processes (measured on 2 busy cores: 80 pairs/s
    with 2 threads, 700 with 1).
    """

    def __enter__(self):
        self.n = torch.get_num_threads()
        if self.n != 1:
            torch.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        if self.n != 1:
            torch.set_num_threads(self.n)
        return False


def tune_malloc() -> bool:
    """Let glibc keep freed large blocks (batches are ~100 MB each) instead of returning them to the OS.

    Without it every fresh batch tensor pays new page faults (measured: ~2.5x the cost of
    filling memory malloc kept). Process-wide; set ``TFODOM_MALLOPT=0`` to leave malloc alone.
    Returns whether it was applied.
    """
    import ctypes
    import os

    if os.environ.get("TFODOM_MALLOPT", "1") == "0":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 4 << 30))
    except (OSError, AttributeError):
        return False


def worker_init(_: int) -> None:
    """DataLoader ``worker_init_fn``: one thread per worker, malloc tuned."""
    torch.set_num_threads(1)
    tune_malloc()


def relative_targets(poses: np.ndarray, start: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """f2f (W, 4, 4) ``inv(T_i) T_{i+1}`` and f2g (W, 4, 4) ``inv(T_s) T_{i+1}`` for i = s .. s+W-1 (float64)."""
    T = np.asarray(poses[start:start + window + 1], dtype=np.float64)        # (W+1, 4, 4)
    inv = np.linalg.inv(T)
    f2f = inv[:-1] @ T[1:]
    f2g = inv[0] @ T[1:]
    return f2f, f2g


def fit_normalizer(seqs: Iterable[CachedSequence]) -> ImuNormalizer:
    """Per-channel IMU statistics over the valid pairs of ``seqs`` (the training split)."""
    arrays = [np.asarray(s.imu)[s.imu_valid] for s in seqs]
    arrays = [a for a in arrays if len(a)]
    if not arrays:
        raise UserError("no valid IMU pair in the training sequences to fit the IMU normaliser on")
    return ImuNormalizer.fit(arrays)


class WindowDataset(Dataset):
    """Windows of ``window`` consecutive pairs, starting every ``stride`` pairs, over cached sequences.

    Args:
        seqs: cached sequences (``load_cache(...)`` values or a dict of them).
        window: W, pairs per sample (paper: 8).
        stride: pairs between window starts.
        modalities: inputs to build, a subset of vertex, normal, imu, rgb, depth.
        normalizer: IMU normaliser (fitted on the training split); None fits one on ``seqs``.
        imu_size: (Hi, Wi) of the IMU image; None -> the LiDAR image size.
        imu_channels: planes of the IMU image (1 or 3).
        drop_invalid: leave out windows holding a pair without IMU (training); only
            when "imu" is among the modalities.
        require_poses: refuse sequences without ground truth (training / validation);
            without it, f2f / f2g are NaN for such sequences (prediction).
        tail: also add a last window ending at the sequence's last pair when the
            stride does not land there (so every pair is covered at least once).
        batched: answer ``__getitems__`` with a pre-batched dict (use with
            :func:`collate_windows`; torch's default collate wants per-sample dicts).
        reverse: also add every window played backwards in time (training augmentation,
            ``data.augment_reverse``): frames s+W .. s, so pair j stacks [frame_{s+W-j};
            frame_{s+W-j-1}], its target is the inverse motion, and its IMU window is the
            original one with time reversed and the gyro negated (under t -> -t angular
            velocity changes sign while acceleration, hence specific force, does not).
            Exact for snapshot scans (the simulator); real scans carry motion distortion
            that does not reverse.
        mirror: also add every window mirrored left-right (training augmentation,
            ``data.augment_mirror``): the world reflected in the LiDAR's x-z plane (y -> -y).
            Image columns flip (the projection's column of azimuth -phi is W-1-u), the y
            channel of vertex and normal maps changes sign, the IMU's ay, wx and wz change
            sign (a reflection maps a vector v to S v and an angular velocity w to -S w,
            S = diag(1, -1, 1)), and every pose T becomes S T S. A mirrored town is a
            town a car could drive; exact when the IMU axes are the LiDAR's (the simulator).
            LiDAR and IMU modalities only.

    ``index`` holds ``(sequence, start)``; ``reversed`` and ``mirrored`` (same length) say
    which entries are played backwards and which are mirrored. ``sparse_imu`` (an attribute, off; see
    :func:`sparse_imu_view`) gives every pair's IMU as a one-sample-a-scan IMU would
    (:func:`~transfusionodom.preprocess.imu_image.endpoint_ramp`).
    """

    def __init__(self, seqs, window: int = 8, stride: int = 4,
                 modalities: Iterable[str] = ("vertex", "normal", "imu"),
                 normalizer: ImuNormalizer | None = None, imu_size: tuple[int, int] | None = None,
                 imu_channels: int = 1, drop_invalid: bool = True, require_poses: bool = True,
                 tail: bool = False, batched: bool = False, reverse: bool = False, mirror: bool = False):
        self.seqs: dict[str, CachedSequence] = dict(seqs) if isinstance(seqs, dict) else {s.name: s for s in seqs}
        if window < 1 or stride < 1:
            raise UserError(f"window ({window}) and stride ({stride}) must be >= 1")
        self.window, self.stride = int(window), int(stride)
        self.modalities = tuple(modalities)
        for name, s in self.seqs.items():
            for m in self.modalities:
                if m in IMAGES and getattr(s, m) is None:
                    raise UserError(f"modality {m!r} asked for but sequence {name} of the cache has no {m} "
                                    "images (simulate with --camera and re-run tfodom preprocess)")
            if require_poses and s.poses is None:
                raise UserError(f"sequence {name} has no ground-truth poses (needed for training targets)")
        if "imu" in self.modalities and normalizer is None:
            normalizer = fit_normalizer(self.seqs.values())
        self.normalizer = normalizer or ImuNormalizer.identity()
        first = next(iter(self.seqs.values()), None)
        hw = tuple(first.vertex.shape[-2:]) if first is not None else (1, 1)
        self.imu_size = tuple(int(v) for v in (imu_size or hw))
        self.imu_channels = int(imu_channels)
        self.drop_invalid = bool(drop_invalid) and "imu" in self.modalities
        self.index: list[tuple[str, int]] = []
        self.dropped = 0
        for name, s in self.seqs.items():
            last = s.n_pairs - self.window                      # last possible start
            if last < 0:
                warn(f"sequence {name}: {s.n_pairs} pairs, fewer than one window of {self.window}")
                continue
            starts = list(range(0, last + 1, self.stride))
            if tail and starts[-1] != last:
                starts.append(last)
            for st in starts:
                if self.drop_invalid and not s.imu_valid[st:st + self.window].all():
                    self.dropped += 1
                    continue
                self.index.append((name, st))
        self.reversed: list[bool] = [False] * len(self.index)
        if reverse:
            self.index += list(self.index)
            self.reversed += [True] * (len(self.index) // 2)
        self.mirrored: list[bool] = [False] * len(self.index)
        if mirror:
            images = [m for m in self.modalities if m in IMAGES]
            if images:
                raise UserError(f"data.augment_mirror is for LiDAR and IMU inputs; {images} cannot be mirrored "
                                "exactly (turn one of them off)")
            n = len(self.index)
            self.index += list(self.index)
            self.reversed += list(self.reversed)
            self.mirrored += [True] * n
        self.sparse_imu = False
        if batched:
            self.__getitems__ = self.get_batch   # the DataLoader fetcher looks this name up

    def __len__(self) -> int:
        return len(self.index)

    def __repr__(self) -> str:
        return (f"WindowDataset({len(self)} windows of {self.window} pairs, stride {self.stride}, "
                f"{len(self.seqs)} sequences, {self.dropped} dropped for missing IMU, {self.modalities})")

    # ------------------------------------------------------------------ building blocks

    @staticmethod
    def _stack_pairs(x: np.ndarray, out: torch.Tensor, scale: float | None = None) -> None:
        """(W+1, c, H, W) frames -> out (W, 2c, H, W) = [frame_i; frame_i+1] (float32)."""
        t = torch.from_numpy(np.ascontiguousarray(x))
        if t.dim() == 3:
            t = t.unsqueeze(1)                                   # (W+1, 1, H, W)
        c = t.shape[1]
        out[:, :c].copy_(t[:-1])
        out[:, c:].copy_(t[1:])
        if scale is not None:
            out.mul_(scale)

    def _fill(self, k: int, sample_out: dict[str, torch.Tensor], f2f: torch.Tensor, f2g: torch.Tensor,
              valid: torch.Tensor) -> tuple[str, int]:
        name, s0 = self.index[k]
        back, flip = self.reversed[k], self.mirrored[k]
        s, W = self.seqs[name], self.window
        frames = slice(s0, s0 + W + 1)
        for m in self.modalities:
            if m == "imu":
                raw = np.asarray(s.imu[s0:s0 + W])                                  # (W, gamma, 6)
                if self.sparse_imu:
                    raw = endpoint_ramp(raw)
                if back:
                    raw = raw[::-1, ::-1] * REVERSE_IMU
                if flip:
                    raw = raw * MIRROR_IMU
                win = self.normalizer(raw)
                img = imu_image(win, *self.imu_size, self.imu_channels)           # (W, C, Hi, Wi)
                sample_out[m].copy_(torch.from_numpy(img))
            else:
                x = getattr(s, m)[frames]
                self._stack_pairs(x[::-1] if back else x, sample_out[m], 1.0 / 255.0 if m == "rgb" else None)
                if flip:                                   # vertex / normal: (W, 6, H, W), y at channels 1, 4
                    out = sample_out[m]
                    out.copy_(out.flip(-1))
                    out[:, 1::3].neg_()
        if s.poses is not None:
            a, b = relative_targets(self._window_poses(k), 0, W)
            f2f.copy_(torch.from_numpy(a))
            f2g.copy_(torch.from_numpy(b))
        else:
            f2f.fill_(float("nan"))
            f2g.fill_(float("nan"))
        ok = np.asarray(s.imu_valid[s0:s0 + W])
        valid.copy_(torch.from_numpy(np.ascontiguousarray(ok[::-1] if back else ok)))
        return name, s0

    def _window_poses(self, k: int) -> np.ndarray:
        """Ground-truth poses (W+1, 4, 4) of window ``k``'s frames in the order it plays them."""
        name, s0 = self.index[k]
        poses = np.asarray(self.seqs[name].poses[s0:s0 + self.window + 1])
        if self.mirrored[k]:
            poses = MIRROR @ poses @ MIRROR
        return poses[::-1] if self.reversed[k] else poses

    def f2f_targets(self) -> np.ndarray:
        """The f2f targets (M, W, 4, 4) of every window, as the samples hold them (float64)."""
        out = [relative_targets(self._window_poses(k), 0, self.window)[0] for k in range(len(self.index))]
        return np.stack(out) if out else np.zeros((0, self.window, 4, 4))

    def _shapes(self) -> dict[str, tuple[int, ...]]:
        s = next(iter(self.seqs.values()))
        W = self.window
        shapes = {}
        for m in self.modalities:
            if m == "imu":
                shapes[m] = (W, self.imu_channels, *self.imu_size)
            elif m == "depth":
                shapes[m] = (W, 2, *s.depth.shape[-2:])
            else:
                shapes[m] = (W, 2 * getattr(s, m).shape[1], *getattr(s, m).shape[-2:])
        return shapes

    # ------------------------------------------------------------------ Dataset API

    def __getitem__(self, k: int) -> dict:
        if not -len(self) <= k < len(self):
            raise IndexError(k)
        k = k % len(self)
        W = self.window
        inputs = {m: torch.empty(shape) for m, shape in self._shapes().items()}
        f2f, f2g = torch.empty(W, 4, 4), torch.empty(W, 4, 4)
        valid = torch.empty(W, dtype=torch.bool)
        with single_thread():
            name, s0 = self._fill(k, inputs, f2f, f2g, valid)
        return {"inputs": inputs, "f2f": f2f, "f2g": f2g, "valid": valid, "seq": name, "start": s0}

    def get_batch(self, ks: list[int]) -> dict:
        """A whole batch (B, ...) of windows ``ks`` written straight into its tensors (no stacking copy)."""
        if torch.utils.data.get_worker_info() is not None:
            # in a worker, torch's collate writes the batch straight into shared memory
            # (measured faster than filling a shared batch in place)
            return {**default_collate([self[k] for k in ks]), "_batched": True}
        B, W = len(ks), self.window
        inputs = {m: torch.empty((B, *shape)) for m, shape in self._shapes().items()}
        f2f, f2g = torch.empty(B, W, 4, 4), torch.empty(B, W, 4, 4)   # small: always fresh
        valid = torch.empty(B, W, dtype=torch.bool)
        names, starts = [], []
        with single_thread():
            for b, k in enumerate(ks):
                name, s0 = self._fill(k, {m: v[b] for m, v in inputs.items()}, f2f[b], f2g[b], valid[b])
                names.append(name)
                starts.append(s0)
        return {"inputs": inputs, "f2f": f2f, "f2g": f2g, "valid": valid, "seq": names,
                "start": torch.tensor(starts, dtype=torch.int64), "_batched": True}


class SequencePairs(WindowDataset):
    """Every consecutive pair of one sequence, in order, for prediction: samples are windows of one pair.

    Batches therefore have W = 1: ``inputs["vertex"]`` is (B, 1, 6, H, W); ``start`` is
    the pair index i. Pairs without IMU are kept (``valid`` says which); sequences
    without ground truth are allowed (f2f / f2g are NaN).
    """

    def __init__(self, seq: CachedSequence, modalities: Iterable[str] = ("vertex", "normal", "imu"),
                 normalizer: ImuNormalizer | None = None, imu_size: tuple[int, int] | None = None,
                 imu_channels: int = 1, batched: bool = False):
        super().__init__({seq.name: seq}, window=1, stride=1, modalities=modalities, normalizer=normalizer,
                         imu_size=imu_size, imu_channels=imu_channels, drop_invalid=False, require_poses=False,
                         batched=batched)


def collate_windows(items) -> dict:
    """Collate samples into the batch dict; a pre-batched dict from :meth:`WindowDataset.get_batch` passes through."""
    if isinstance(items, dict) and items.get("_batched"):
        out = dict(items)
        out.pop("_batched")
        return out
    with single_thread():
        return default_collate(items)


@contextmanager
def sparse_imu_view(dataset):
    """Inside the block, every :class:`WindowDataset` in ``dataset`` (itself, or inside a ``Subset`` /
    ``ConcatDataset``) gives its pairs' IMU as a one-sample-a-scan IMU (KITTI sync) would; restored after."""
    found, stack = [], [dataset]
    while stack:
        d = stack.pop()
        if isinstance(d, WindowDataset):
            found.append(d)
        stack += list(getattr(d, "datasets", [])) + ([d.dataset] if hasattr(d, "dataset") else [])
    before = [d.sparse_imu for d in found]
    try:
        for d in found:
            d.sparse_imu = True
        yield dataset
    finally:
        for d, b in zip(found, before):
            d.sparse_imu = b
