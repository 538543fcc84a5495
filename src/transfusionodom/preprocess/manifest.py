"""What identifies a pre-processing cache and tells whether it is fresh: keys, fingerprints, the manifest.

- :func:`cache_key` / :func:`cache_dir_for`: the cache folder of a config (a hash of the
  pre-processing config, the source and the IMU source).
- :func:`fingerprint` / :func:`file_groups` / :func:`expand_groups`: the input files a sequence
  was read from (path, size, mtime), compact in the manifest.
- :func:`read_manifest` / :func:`check_manifest` / :func:`is_fresh`: ``CACHE/manifest.json`` read
  and checked against a config; a stale cache is refused with a :class:`UserError`.
- :func:`reusable_sequences`: the sequences of an existing cache that a rebuild can keep.
- :func:`stale_reason`: why an existing cache may not be extended for a config (refused unless rebuilt).

The arrays themselves are built and read by :mod:`transfusionodom.preprocess.cache`.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

from transfusionodom.errors import UserError
from transfusionodom.io.sources import warn

CACHE_VERSION = 2
MANIFEST = "manifest.json"
# PreprocessConfig fields applied when the cache is read (not baked into the arrays)
LOAD_TIME_FIELDS = ("imu_height", "imu_width", "imu_channels")
VERTEX_DTYPES = ("float16", "float32")


# --------------------------------------------------------------------------- config keys

def cache_config(pcfg) -> dict:
    """The PreprocessConfig fields that shape the cached arrays (all but the IMU image size)."""
    d = asdict(pcfg) if not isinstance(pcfg, dict) else dict(pcfg)
    return {k: v for k, v in d.items() if k not in LOAD_TIME_FIELDS}


def source_options(cfg) -> dict:
    """What a source needs beyond root and sequence name, from ``cfg.data``."""
    opts = {}
    if cfg.data.source == "kitti":
        opts["imu_source"] = cfg.data.imu_source
        if cfg.data.imu_root:
            opts["imu_root"] = cfg.data.imu_root
    elif cfg.data.source == "gazebo":
        opts["imu"] = cfg.data.imu_source != "none"
    return opts


def cache_key(cfg, vertex_dtype: str = "float16") -> str:
    blob = json.dumps({"v": CACHE_VERSION, "pre": cache_config(cfg.preprocess), "source": cfg.data.source,
                       "imu": cfg.data.imu_source, "vertex": vertex_dtype}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


def cache_dir_for(cfg) -> Path:
    """``cfg.data.cache``, or ``<data.root>/cache/<key of the pre-processing config>``."""
    if cfg.data.cache:
        return Path(cfg.data.cache)
    return Path(cfg.data.root) / "cache" / cache_key(cfg)


# --------------------------------------------------------------------------- fingerprints

def _rel(p: Path, root: Path) -> str:
    """``str(p.resolve())`` relative to the resolved ``root`` (a folder that is itself a link resolved too)."""
    return _Resolver(root)(os.fspath(p), link=os.path.islink(p))


class _Resolver:
    """``str(Path(p).resolve())`` relative to the resolved ``root`` (absolute when outside it), on
    strings, with the resolved folders remembered: a sequence has thousands of files in a few
    folders, and ``pathlib`` per file made the freshness checks of a training start take seconds."""

    def __init__(self, root):
        self.root = os.path.realpath(os.fspath(root))
        self.dirs: dict[str, str] = {}

    def resolve(self, p: str, link: bool = False) -> str:
        """``p`` resolved; its folder once per folder, the file itself only when it is a link."""
        if link or os.path.basename(p) in ("", ".", ".."):
            return os.path.realpath(p)
        head, name = os.path.split(p)
        parent = self.dirs.get(head)
        if parent is None:
            parent = self.dirs[head] = os.path.realpath(head or ".")
        return os.path.join(parent, name)

    def relative(self, full: str) -> str:
        if full == self.root:
            return "."
        prefix = self.root.rstrip(os.sep) + os.sep
        return full[len(prefix):] if full.startswith(prefix) else full

    def __call__(self, p: str, link: bool = False) -> str:
        return self.relative(self.resolve(p, link))


def _parts_key(p: str) -> list[str]:
    """The order ``sorted(Path(...))`` gives (by ``Path.parts``: the root, then the components), on strings."""
    parts = [c for c in p.split(os.sep) if c and c != "."]
    return [os.sep, *parts] if p.startswith(os.sep) else parts


def fingerprint(files, root: Path) -> dict:
    """Hash of (path relative to ``root``, size, mtime_ns) of each file: changes when any input changes."""
    import stat as stat_mod

    h = hashlib.sha1()
    total = 0
    rel = _Resolver(root)
    names = [os.fspath(f) for f in files]
    for p in sorted(names, key=_parts_key):
        try:
            st = os.lstat(p)
            link = stat_mod.S_ISLNK(st.st_mode)
            if link:
                st = os.stat(p)
        except FileNotFoundError:
            h.update(f"{rel(p, link=True)}\0missing\n".encode())
            continue
        total += st.st_size
        h.update(f"{rel(p, link)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return {"sha1": h.hexdigest(), "files": len(names), "bytes": total}


def file_groups(files, root: Path) -> list[dict]:
    """Compact description of a file list: per folder, a suffix when every such file is included, else names."""
    by: dict[tuple[Path, str], list[Path]] = {}
    for f in files:
        f = Path(f)
        by.setdefault((f.parent, f.suffix), []).append(f)
    groups = []
    for (parent, suffix), fs in sorted(by.items(), key=lambda kv: str(kv[0])):
        every = sorted(parent.glob(f"*{suffix}")) if suffix else []
        if len(fs) > 3 and sorted(fs) == every:
            groups.append({"dir": _rel(parent, root), "suffix": suffix})
        else:
            groups.append({"dir": _rel(parent, root), "names": sorted(f.name for f in fs)})
    return groups


def expand_groups(groups: list[dict], root: Path) -> list[str]:
    """The file paths a :func:`file_groups` description stands for (strings: a freshness check builds
    tens of thousands)."""
    out: list[str] = []
    for g in groups:
        d = g["dir"] if os.path.isabs(g["dir"]) else os.path.join(os.fspath(root), g["dir"])
        if "suffix" in g:
            try:
                names = sorted(n for n in os.listdir(d) if n.endswith(g["suffix"]))   # as Path.glob("*.bin")
            except (FileNotFoundError, NotADirectoryError):
                names = []
            out += [os.path.join(d, n) for n in names]
        else:
            out += [os.path.join(d, n) for n in g["names"]]
    return out


def read_manifest(cache_dir: str | Path) -> dict:
    cache_dir = Path(cache_dir)
    path = cache_dir / MANIFEST
    if not path.is_file():
        raise UserError("no pre-processed cache here (no manifest.json); run `tfodom preprocess "
                        "--data DATA --out CACHE` first", cache_dir)
    try:
        m = json.loads(path.read_text())
    except ValueError as exc:
        raise UserError(f"manifest is not valid JSON ({exc}); re-run `tfodom preprocess`", path) from None
    if m.get("version") != CACHE_VERSION:
        raise UserError(f"cache version {m.get('version')} but this tfodom reads version {CACHE_VERSION}; "
                        "re-run `tfodom preprocess`", path)
    return m


def check_manifest(m: dict, cfg, cache_dir: Path, seqs=None, check_sources: bool = True) -> None:
    """Refuse a cache made with another config or from input files that changed since."""
    rerun = "; re-run `tfodom preprocess` (the cache is stale)"
    path = cache_dir / MANIFEST
    want = cache_config(cfg.preprocess)
    diff = [f"preprocess.{k}: cache {m['preprocess'].get(k)!r}, config {v!r}"
            for k, v in want.items() if m["preprocess"].get(k) != v]
    if diff:
        raise UserError(f"made with another pre-processing config ({'; '.join(diff)}){rerun}", path)
    if m["source"] != cfg.data.source:
        raise UserError(f"made from source {m['source']!r}, config says {cfg.data.source!r}{rerun}", path)
    if cfg.data.source == "kitti" and m["imu_source"] != cfg.data.imu_source:
        raise UserError(f"made with imu_source {m['imu_source']!r}, config says {cfg.data.imu_source!r}{rerun}", path)
    missing = [s for s in (seqs or []) if s not in m["sequences"]]
    if missing:
        raise UserError(f"sequences {missing} are not in the cache (it has {sorted(m['sequences'])}){rerun}", path)
    root = Path(m["data_root"])
    if not check_sources:
        return
    if not root.is_dir():
        warn(f"{path}: the data it was made from ({root}) is not here; its freshness is not checked")
        return
    for name in (seqs or m["sequences"]):
        info = m["sequences"][name]
        now = fingerprint(expand_groups(info["inputs"], root), root)
        if now["sha1"] != info["fingerprint"]["sha1"]:
            raise UserError(f"the input files of sequence {name} under {root} changed since the cache "
                            f"was made ({info['fingerprint']['files']} files then, {now['files']} now){rerun}", path)


def is_fresh(cache_dir: str | Path, cfg, seqs=None) -> bool:
    """True when ``cache_dir`` holds a cache that :func:`load_cache` would accept for ``cfg``."""
    try:
        m = read_manifest(cache_dir)
        check_manifest(m, cfg, Path(cache_dir), seqs)
    except UserError:
        return False
    return True


def reusable_sequences(out: Path, cfg, vertex_dtype: str) -> dict[str, dict]:
    """Sequences of an existing cache at ``out`` that are fresh for ``cfg`` (same config, unchanged inputs)."""
    if not (out / MANIFEST).is_file():
        return {}
    try:
        m = read_manifest(out)
        if m.get("vertex_dtype") != vertex_dtype:
            return {}
        check_manifest(m, cfg, out, [], check_sources=False)
    except UserError:
        return {}
    root = Path(cfg.data.root)   # fingerprints are relative to the data root: a moved data folder still matches
    keep = {}
    for name, info in m["sequences"].items():
        if fingerprint(expand_groups(info["inputs"], root), root)["sha1"] == info["fingerprint"]["sha1"]:
            keep[name] = info
    return keep


def stale_reason(out: Path, cfg, vertex_dtype: str) -> tuple[str | None, list[str]]:
    """(why the cache at ``out`` is stale for ``cfg``, the sequences it holds); (None, held) when it is
    absent or fresh. Stale: unreadable manifest, another version, vertex dtype, pre-processing config,
    source or IMU source, or a sequence whose input files (under ``cfg.data.root``) changed."""
    if not (out / MANIFEST).is_file():
        return None, []
    try:
        m = read_manifest(out)
    except UserError as exc:
        return str(exc).removeprefix(f"{out / MANIFEST}: "), []
    held = sorted(m.get("sequences", {}))
    try:
        if m.get("vertex_dtype") != vertex_dtype:
            return f"made with vertex dtype {m.get('vertex_dtype')!r}, {vertex_dtype!r} asked for", held
        check_manifest(m, cfg, out, [], check_sources=False)
    except UserError as exc:
        return str(exc).removeprefix(f"{out / MANIFEST}: ").split("; re-run")[0], held
    except (KeyError, TypeError) as exc:
        return f"manifest is damaged (no {exc})", held
    fresh = reusable_sequences(out, cfg, vertex_dtype)
    changed = [n for n in held if n not in fresh]
    if changed:
        return (f"the input files of sequence(s) {', '.join(changed)} under {cfg.data.root} changed since the "
                f"cache was made (from {m.get('data_root')})"), held
    return None, held
