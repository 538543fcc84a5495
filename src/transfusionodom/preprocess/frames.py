"""The arrays of a cache, computed: per-pair IMU windows, resized images, and the worker task that
projects a chunk of frames into the cache's memory maps (:func:`run_task`, run by
:func:`transfusionodom.preprocess.cache.preprocess` in one process or a pool).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from transfusionodom.io.sources import Sequence, open_sequence, warn
from transfusionodom.preprocess.imu_image import resample_imu, savgol_filter_stream
from transfusionodom.preprocess.normals import normals
from transfusionodom.preprocess.projection import ProjectionParams, project_params


# --------------------------------------------------------------------------- IMU windows

def imu_windows(seq: Sequence, pcfg) -> tuple[np.ndarray, np.ndarray]:
    """(N-1, gamma, 6) float32 IMU windows of every pair and the (N-1,) validity.

    The stream is SG-filtered segment by segment (a hole left in the stream cuts it),
    then each valid pair is resampled to ``gamma`` rows on ``[t_i, t_{i+1}]``
    (:func:`~transfusionodom.preprocess.imu_image.resample_imu`). Invalid pairs get zeros.
    """
    n_pairs, gamma = len(seq) - 1, int(pcfg.imu_gamma)
    out = np.zeros((n_pairs, gamma, 6), np.float32)
    if seq.imu is None:
        return out, np.zeros(n_pairs, bool)
    valid = seq.imu_valid.copy()
    imu = seq.imu
    cuts = [0, *[int(np.searchsorted(imu[:, 0], b)) for _, b in seq.info.get("imu_holes", [])], len(imu)]
    filt = np.concatenate([savgol_filter_stream(imu[a:b], pcfg.savgol_window, pcfg.savgol_order)
                           for a, b in zip(cuts[:-1], cuts[1:]) if b > a])
    times = seq.times
    # a stream may stop within one sample period of the first / last scan: hold its end values
    if filt[0, 0] > times[0]:
        filt = np.vstack([np.r_[times[0], filt[0, 1:]], filt])
    if filt[-1, 0] < times[-1]:
        filt = np.vstack([filt, np.r_[times[-1], filt[-1, 1:]]])
    t = filt[:, 0]
    lo = np.maximum(np.searchsorted(t, times[:-1], side="right") - 1, 0)   # last sample <= t_i
    hi = np.searchsorted(t, times[1:], side="left") + 1                   # one past first >= t_i+1
    for i in np.nonzero(valid)[0]:
        seg = filt[lo[i]:hi[i]]
        out[i] = resample_imu(seg[:, 0], seg[:, 1:], times[i], times[i + 1], gamma)
    bad = ~np.isfinite(out).all(axis=(1, 2))      # a NaN / inf reached a window: that pair is an IMU hole
    out[bad], valid[bad] = 0.0, False
    return out, valid


def imu_stats(imu: np.ndarray, valid: np.ndarray) -> dict:
    x = imu[valid].reshape(-1, 6).astype(np.float64)
    return {"count": int(len(x)), "sum": x.sum(0).tolist(), "sumsq": (x * x).sum(0).tolist()}


# --------------------------------------------------------------------------- image resize

def image_size(pcfg) -> tuple[int, int]:
    return (int(pcfg.image_height) or int(pcfg.height), int(pcfg.image_width) or int(pcfg.width))


def resize_rgb(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, h, w) uint8, bilinear (antialiased when shrinking)."""
    if img.shape[:2] != hw:
        img = np.asarray(Image.fromarray(img).resize((hw[1], hw[0]), Image.BILINEAR))
    return np.ascontiguousarray(img.transpose(2, 0, 1))


def resize_depth(d: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 m -> (h, w) float16 m, nearest (no mixing across depth edges)."""
    if d.shape != hw:
        d = np.asarray(Image.fromarray(d.astype(np.float32), mode="F").resize((hw[1], hw[0]), Image.NEAREST))
    return d.astype(np.float16)


# --------------------------------------------------------------------------- per-frame work

@dataclass
class FrameTask:
    source: str
    root: str
    seq: str
    opts: dict
    out: str
    start: int
    stop: int
    pcfg: dict
    images: list[str] = field(default_factory=list)


_SEQ_CACHE: dict[tuple, Sequence] = {}


def _open_light(task: FrameTask) -> Sequence:
    """The sequence without IMU and GT (workers need scans and images only); kept per process."""
    key = (task.source, task.root, task.seq)
    if key not in _SEQ_CACHE:
        opts = dict(task.opts, gt=False)
        if task.source == "kitti":
            opts["imu_source"] = "none"
        elif task.source == "gazebo":
            opts["imu"] = False
        _SEQ_CACHE.clear()
        _SEQ_CACHE[key] = open_sequence(task.source, task.root, task.seq, **opts)
    return _SEQ_CACHE[key]


def run_task(task: FrameTask) -> tuple[str, int, list[int]]:
    """Project frames [start, stop) of one sequence into the open memmaps; returns empty-scan indices."""
    seq = _open_light(task)
    params = ProjectionParams.from_config(_Obj(task.pcfg))
    d = Path(task.out)
    vertex = np.load(d / "vertex.npy", mmap_mode="r+")
    normal = np.load(d / "normal.npy", mmap_mode="r+")
    mask = np.load(d / "mask.npy", mmap_mode="r+")
    rgb = np.load(d / "rgb.npy", mmap_mode="r+") if "rgb" in task.images else None
    depth = np.load(d / "depth.npy", mmap_mode="r+") if "depth" in task.images else None
    hw = image_size(_Obj(task.pcfg))
    empty = []
    for i in range(task.start, task.stop):
        pts = seq.scan(i)
        ri = project_params(pts, params)
        if not ri.mask.any():
            finite = np.isfinite(pts[:, :3]).all(axis=1).any() if len(pts) else False
            why = "no point within range" if finite else ("empty scan" if not len(pts) else "all-NaN scan")
            warn(f"{seq.scan_files[i]}: {why}; its vertex and normal maps are empty")
            empty.append(i)
        n = normals(ri.vertex, ri.range, ri.mask)
        vertex[i] = ri.vertex.transpose(2, 0, 1)
        normal[i] = n.transpose(2, 0, 1)
        mask[i] = ri.mask
        if rgb is not None:
            rgb[i] = resize_rgb(seq.image(i, "rgb"), hw)
        if depth is not None:
            depth[i] = resize_depth(seq.image(i, "depth"), hw)
    for a in (vertex, normal, mask, rgb, depth):
        if a is not None:
            a.flush()
    return task.seq, task.stop - task.start, empty


class _Obj:
    def __init__(self, d: dict):
        self.__dict__.update(d)
