"""The pre-processing cache: ``tfodom preprocess --data DIR --out CACHE`` (:mod:`transfusionodom.cli.preprocess`).

Every sequence is pre-processed once (paper Sec. III.A: vertex and normal maps,
SG-filtered IMU resampled to gamma rows a pair) into memory-mappable ``.npy``
arrays; training reads only the cache. Layout::

    CACHE/manifest.json         version, pre-processing config, source, per-sequence
                                fingerprints of the input files, shapes, IMU statistics
    CACHE/NN/vertex.npy         (N, 3, H, W) float16 (or float32), LiDAR frame, m; 0 where empty
    CACHE/NN/normal.npy         (N, 3, H, W) float16 unit normals (eq. 2); 0 where empty
    CACHE/NN/mask.npy           (N, H, W) bool, a point landed in the pixel
    CACHE/NN/imu.npy            (N-1, gamma, 6) float32 [ax..wz], SG-filtered, resampled, not normalised
    CACHE/NN/imu_valid.npy      (N-1,) bool, pair covered by the IMU
    CACHE/NN/times.npy          (N,) float64 s
    CACHE/NN/poses.npy          (N, 4, 4) float64 GT, LiDAR frame of frame 0 (only with GT)
    CACHE/NN/rgb.npy            (N, 3, Hc, Wc) uint8     (only when the source has images)
    CACHE/NN/depth.npy          (N, Hc, Wc) float16 m    (only when the source has depth)

Maps are stored channels-first so that a window is one contiguous slice (the
loader is twice as fast as with (N, H, W, 3)). The per-channel IMU normalisation
is *not* applied here: it depends on the training split and is fitted by the
data module from these arrays.

A cache is refused (:class:`UserError`, "re-run tfodom preprocess") when its
version, pre-processing config, source or input files (size + mtime of every file
a sequence was read from) differ from what the caller has: keys, fingerprints and
the manifest checks are :mod:`transfusionodom.preprocess.manifest`, the per-frame arrays
:mod:`transfusionodom.preprocess.frames`; this module builds the cache (:func:`preprocess`; on
request only where it lacks sequences or is stale: :func:`ensure_cache`) and memory-maps it
(:func:`load_cache`).
"""

from __future__ import annotations

import errno
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from transfusionodom import __version__
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_dir, folder_lock, no_empty_leftovers, write_text
from transfusionodom.io.kitti import NoImuError
from transfusionodom.io.sources import Sequence, list_sequences, open_sequence, warn
from transfusionodom.preprocess.frames import FrameTask, image_size, imu_stats, imu_windows, run_task
from transfusionodom.preprocess.manifest import (CACHE_VERSION, MANIFEST, VERTEX_DTYPES, cache_config, cache_dir_for,
                                                 check_manifest, file_groups, fingerprint, is_fresh, read_manifest,
                                                 reusable_sequences, source_options, stale_reason)
from transfusionodom.workers import pool_initializer

CHUNK = 64            # frames per parallel task


# --------------------------------------------------------------------------- preprocess

def _open_for_cache(cfg, root: Path, seq: str) -> Sequence | None:
    try:
        return open_sequence(cfg.data.source, root, seq, **source_options(cfg))
    except NoImuError as exc:
        warn(f"sequence {seq} skipped: {exc}")
        return None


def _alloc(path: Path, dtype, shape) -> None:
    """A zero-filled ``.npy`` of ``shape``, its blocks reserved now: a full disk is an OSError (ENOSPC)
    here, not a SIGBUS when a worker later writes into the memory map."""
    a = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
    del a
    fd = os.open(path, os.O_RDWR)
    try:
        if hasattr(os, "posix_fallocate"):
            try:
                os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
            except OSError as exc:
                if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                    raise OSError(exc.errno, os.strerror(exc.errno), str(path.parent)) from None
    finally:
        os.close(fd)

def _link_tree(src: Path, dst: Path) -> None:
    dst.mkdir()
    for f in src.iterdir():
        try:
            os.link(f, dst / f.name)
        except OSError:
            shutil.copy2(f, dst / f.name)


@dataclass
class PreprocessReport:
    out: Path
    built: list[str]
    reused: list[str]
    skipped: list[str]
    frames: int               # frames pre-processed now
    seconds: float

    @property
    def up_to_date(self) -> bool:
        return not self.built


REBUILD_HINT = ("; pass --rebuild-cache (tfodom train / predict) or --force (tfodom preprocess) to rebuild it "
                "with every sequence it holds, or choose another cache folder")


def preprocess(cfg, out: str | Path, seqs: list[str] | None = None, workers: int = 1,
               vertex_dtype: str = "float16", progress: bool = True, force: bool = False,
               rebuild: bool = False) -> PreprocessReport:
    """Pre-process the sequences of ``cfg.data.root`` into the cache folder ``out``.

    ``seqs`` defaults to every sequence found. Sequences of an existing cache at ``out`` that
    are still fresh are kept (hard links); a cache made with another pre-processing config,
    source or vertex dtype, or one whose inputs changed, is refused (:class:`UserError`) unless
    ``rebuild`` (or ``force``, which also rebuilds fresh sequences): then every sequence it holds is
    rebuilt beside ``seqs``, so a cache never loses a sequence. Sequences without IMU when one is
    needed (KITTI 03) are skipped with a warning. One writer at a time (a lock beside ``out``);
    written atomically: on any error or signal ``out`` is left as it was.
    """
    if vertex_dtype not in VERTEX_DTYPES:
        raise UserError(f"vertex dtype {vertex_dtype!r} is not one of {', '.join(VERTEX_DTYPES)}")
    out = Path(out)
    with no_empty_leftovers(out), folder_lock(out, "cache folder"):
        return _preprocess_locked(cfg, out, seqs, workers, vertex_dtype, progress, force, rebuild)


def ensure_cache(cfg, seqs, *, workers: int = 1, progress: bool = True, rebuild: bool = False) -> Path:
    """The cache folder of ``cfg`` (:func:`~transfusionodom.preprocess.manifest.cache_dir_for`), built or
    completed here so that it holds fresh copies of ``seqs``.

    Nothing is done when every sequence is already there and fresh (a sequence the cache skipped, e.g.
    one without IMU, counts as there). A stale cache is refused with a :class:`UserError` unless
    ``rebuild``: then it is rebuilt with every sequence it held (:func:`preprocess`).
    """
    out = cache_dir_for(cfg)
    seqs = list(dict.fromkeys(seqs))
    if not is_fresh(out, cfg, _present(out, seqs)) or not set(seqs) <= _known(out):
        preprocess(cfg, out, seqs, workers=workers, progress=progress, rebuild=rebuild)
    return out


def _known(out: Path) -> set[str]:
    """The sequences the cache at ``out`` holds or skipped (none when it has no readable manifest)."""
    try:
        m = read_manifest(out)
    except UserError:
        return set()
    return set(m["sequences"]) | set(m.get("skipped", []))


def _present(out: Path, seqs) -> list[str]:
    """Those of ``seqs`` the cache at ``out`` holds (all of them when it has no readable manifest)."""
    try:
        have = read_manifest(out)["sequences"]
    except UserError:
        return list(seqs)
    return [s for s in seqs if s in have]


def _preprocess_locked(cfg, out: Path, seqs, workers, vertex_dtype, progress, force, rebuild) -> PreprocessReport:
    t_start = time.perf_counter()
    root = Path(cfg.data.root)
    if out.exists() and not (out / MANIFEST).is_file() and (not out.is_dir() or any(out.iterdir())):
        raise UserError("exists and is not a tfodom cache (no manifest.json); refusing to replace it", out)
    names = list(dict.fromkeys(seqs)) if seqs else list_sequences(cfg.data.source, root)
    if not names:
        raise UserError("no sequences found", root)
    reason, held = stale_reason(out, cfg, vertex_dtype)
    if reason and not (force or rebuild):
        raise UserError(f"{reason}{REBUILD_HINT}", out)
    if force or rebuild:
        names += [n for n in held if n not in names]     # a rebuild keeps every sequence the cache had
    pcfg = cache_config(cfg.preprocess)
    H, W = int(pcfg["height"]), int(pcfg["width"])
    old = {} if (force or reason) else reusable_sequences(out, cfg, vertex_dtype)

    # open and check everything before writing anything
    opened: dict[str, Sequence] = {}
    skipped = []
    for name in names:
        if name in old:
            continue
        s = _open_for_cache(cfg, root, name)
        if s is None:
            skipped.append(name)
            continue
        if len(s) < 2:
            raise UserError(f"sequence {name} has {len(s)} frame(s), at least 2 are needed", root)
        opened[name] = s
    if not opened and not old:
        raise UserError("no sequence left to pre-process (every one was skipped)", root)
    old_manifest = read_manifest(out) if old else {}
    if not opened and set(old) == set(old_manifest.get("sequences", {})):
        return PreprocessReport(out, [], sorted(old), skipped, 0, time.perf_counter() - t_start)

    manifest = {
        "version": CACHE_VERSION, "package": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "source": cfg.data.source, "imu_source": cfg.data.imu_source,
        "data_root": str(root.resolve()), "options": source_options(cfg), "preprocess": pcfg,
        "vertex_dtype": vertex_dtype, "layout": "channels_first",
        "sequences": {k: old[k] for k in sorted(old)}, "skipped": skipped,
    }
    hw = image_size(cfg.preprocess)
    tasks: list[FrameTask] = []
    with atomic_dir(out, overwrite=True) as tmp:
        for name in old:
            _link_tree(out / name, tmp / name)
        for name, s in opened.items():
            d = tmp / name
            d.mkdir()
            n = len(s)
            imu, valid = imu_windows(s, cfg.preprocess)
            np.save(d / "imu.npy", imu)
            np.save(d / "imu_valid.npy", valid)
            np.save(d / "times.npy", s.times)
            if s.poses is not None:
                np.save(d / "poses.npy", s.poses)
            _alloc(d / "vertex.npy", vertex_dtype, (n, 3, H, W))
            _alloc(d / "normal.npy", np.float16, (n, 3, H, W))
            _alloc(d / "mask.npy", np.bool_, (n, H, W))
            kinds = s.image_kinds
            if "rgb" in kinds:
                _alloc(d / "rgb.npy", np.uint8, (n, 3, *hw))
            if "depth" in kinds:
                _alloc(d / "depth.npy", np.float16, (n, *hw))
            manifest["sequences"][name] = {
                "frames": n, "pairs_valid": int(valid.sum()), "has_poses": s.poses is not None,
                "has_imu": s.imu is not None, "images": kinds,
                "fingerprint": fingerprint(s.files, root), "inputs": file_groups(s.files, root),
                "imu_stats": imu_stats(imu, valid), "imu_holes": s.info.get("imu_holes", []),
                "imu_filled": s.info.get("imu_filled", 0), "empty_scans": [],
            }
            for a in range(0, n, CHUNK):
                tasks.append(FrameTask(cfg.data.source, str(root), name, source_options(cfg), str(d),
                                       a, min(a + CHUNK, n), pcfg, kinds))
        manifest["sequences"] = dict(sorted(manifest["sequences"].items()))
        total = sum(t.stop - t.start for t in tasks)
        bar = tqdm(total=total, unit="scan", desc="preprocess", disable=not progress, file=sys.stderr)
        workers = max(1, min(int(workers), len(tasks)))
        if workers == 1:
            _collect((run_task(t) for t in tasks), manifest, bar)
        else:
            # leaving the block (also on SIGTERM / Ctrl-C) terminates the workers; atomic_dir then
            # removes the temporary folder
            with mp.get_context("spawn").Pool(workers, initializer=pool_initializer(_worker_init)) as pool:
                _collect(pool.imap_unordered(run_task, tasks), manifest, bar)
        bar.close()
        write_text(tmp / MANIFEST, json.dumps(manifest, indent=1))
    return PreprocessReport(out, sorted(opened), sorted(old), skipped, total, time.perf_counter() - t_start)


def _collect(results, manifest: dict, bar) -> None:
    for name, count, empty in results:
        manifest["sequences"][name]["empty_scans"] = sorted(manifest["sequences"][name]["empty_scans"] + empty)
        bar.update(count)


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    warnings.formatwarning = format_warning

def format_warning(message, category, filename, lineno, line=None) -> str:
    """``tfodom: warning: MESSAGE``: one line a warning (``warnings.formatwarning``)."""
    return f"tfodom: warning: {message}\n"


# --------------------------------------------------------------------------- load

@dataclass
class CachedSequence:
    """One sequence of a cache: memory-mapped arrays (see the module docstring for shapes)."""

    name: str
    times: np.ndarray
    vertex: np.ndarray
    normal: np.ndarray
    mask: np.ndarray
    imu: np.ndarray
    imu_valid: np.ndarray
    poses: np.ndarray | None = None
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.times)

    @property
    def n_pairs(self) -> int:
        return len(self.times) - 1

def load_cache(cache_dir: str | Path, cfg=None, seqs=None, check_sources: bool = True) -> dict[str, CachedSequence]:
    """Memory-map the arrays of a cache: ``{name: CachedSequence}`` for ``seqs`` (default: all).

    With ``cfg`` the cache is checked against it (pre-processing config, source,
    freshness of the input files) and refused with a :class:`UserError` when stale.
    """
    cache_dir = Path(cache_dir)
    m = read_manifest(cache_dir)
    names = list(seqs) if seqs is not None else sorted(m["sequences"])
    if cfg is not None:
        check_manifest(m, cfg, cache_dir, names, check_sources)
    out = {}
    for name in names:
        if name not in m["sequences"]:
            raise UserError(f"sequence {name} is not in the cache (it has {sorted(m['sequences'])})", cache_dir)
        d = cache_dir / name

        def arr(key, required=True):
            p = d / f"{key}.npy"
            if not p.is_file():
                if required:
                    raise UserError(f"cache is incomplete ({key}.npy missing); re-run `tfodom preprocess`", d)
                return None
            return np.load(p, mmap_mode="c")   # copy-on-write: torch can wrap it, the file never changes

        out[name] = CachedSequence(
            name=name, times=np.asarray(arr("times")), vertex=arr("vertex"), normal=arr("normal"),
            mask=arr("mask"), imu=arr("imu"), imu_valid=np.asarray(arr("imu_valid")),
            poses=None if (a := arr("poses", False)) is None else np.asarray(a),
            rgb=arr("rgb", False), depth=arr("depth", False))
    return out
