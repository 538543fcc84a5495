"""Single point clouds by their extension: KITTI ``.bin``, ``.pcd`` (ascii / binary), ``.ply``, KITTI raw ``.txt``.

Every reader returns (N, 4) float32 ``x y z intensity`` in the sensor frame (intensity 0
when the file has none; ``reflectance`` and ``i`` are taken as intensity too) and refuses a
bad file with a :class:`~transfusionodom.errors.UserError` naming it.

PLY goes through ``plyfile`` (numpy only; ascii, binary little- and big-endian); PCD through
the small reader here (no maintained PCD library without heavy dependencies reads both
ascii and binary into numpy; ``binary_compressed`` is refused with a hint).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path
from transfusionodom.io.formats import read_bin

INTENSITY_NAMES = ("intensity", "reflectance", "i")

_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4",
              ("I", 8): "<i8", ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def read_pcd(path: str | Path) -> np.ndarray:
    """A PCD point cloud (ascii or binary) -> (N, 4) float32 ``x y z intensity`` (0 if no intensity field)."""
    path = Path(path)
    if not path.is_file():
        raise UserError("point cloud not found", path)
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise UserError("PCD header has no DATA line", path)
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        n = int(header.get("POINTS", header.get("WIDTH", ["0"]))[0])
    except (KeyError, ValueError, IndexError) as exc:
        raise UserError(f"PCD header is incomplete or malformed ({exc.__class__.__name__}: {exc})", path) from None
    if "x" not in fields or "y" not in fields or "z" not in fields:
        raise UserError(f"PCD has no x y z fields (fields: {fields})", path)
    kind = (header["DATA"] or [""])[0].lower()
    if n < 0 or any(c < 1 for c in counts) or not len(fields) == len(sizes) == len(types) == len(counts):
        raise UserError(f"PCD header is malformed (FIELDS {fields}, SIZE {sizes}, TYPE {types}, COUNT {counts}, "
                        f"POINTS {n})", path)
    names, formats = [], []
    for f, s, t, c in zip(fields, sizes, types, counts):
        if (t, s) not in _PCD_TYPES:
            raise UserError(f"PCD field {f!r} has unsupported type {t}{s}", path)
        for k in range(c):
            names.append(f if c == 1 else f"{f}_{k}")
            formats.append(_PCD_TYPES[(t, s)])
    if kind == "ascii":
        text = raw[pos:].decode("ascii", "replace").split()
        if len(text) < n * len(names):
            raise UserError(f"PCD says {n} points but holds {len(text) // max(len(names), 1)}", path)
        try:
            vals = np.asarray(text[: n * len(names)], dtype=np.float64).reshape(n, len(names))
        except ValueError:
            raise UserError("PCD ascii data holds something that is not a number", path) from None
        cols = {nm: vals[:, k] for k, nm in enumerate(names)}
    elif kind == "binary":
        dt = np.dtype({"names": names, "formats": formats})
        if len(raw) - pos < n * dt.itemsize:
            raise UserError(f"PCD says {n} points but the data is {len(raw) - pos} bytes", path)
        rec = np.frombuffer(raw, dtype=dt, count=n, offset=pos)
        cols = {nm: rec[nm] for nm in names}
    else:
        raise UserError(f"PCD DATA {kind!r} not supported (ascii or binary; re-save binary_compressed clouds)", path)
    inten = next((cols[k] for k in INTENSITY_NAMES if k in cols), np.zeros(n))
    return np.column_stack([cols["x"], cols["y"], cols["z"], inten]).astype(np.float32)


def write_pcd(path: str | Path, points: np.ndarray) -> Path:
    """Write (N, 4) ``x y z intensity`` as a binary PCD (atomically)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 4))
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
            "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA binary\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(head.encode("ascii"))
            fh.write(pts.tobytes())
    return Path(path)


def _check_ply_header(path: Path) -> None:
    """Refuse what crashes plyfile's reader itself (a negative element count or an element without
    properties in a binary file ends the interpreter with SIGFPE): each element needs a count >= 0
    and at least one property."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return                                           # plyfile says what is wrong
    elements: list[list] = []
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if words[:1] == ["element"]:
            if len(words) != 3 or not words[2].isdigit():
                raise UserError(f"PLY header line {line.strip()!r}: expected 'element NAME COUNT' (COUNT >= 0)", path)
            elements.append([words[1], 0])
        elif words[:1] == ["property"] and elements:
            elements[-1][1] += 1
    empty = [name for name, props in elements if props == 0]
    if empty:
        raise UserError(f"PLY element(s) {empty} have no properties", path)


def read_ply(path: str | Path) -> np.ndarray:
    """A PLY point cloud (its ``vertex`` element: x y z [intensity]) -> (N, 4) float32."""
    from plyfile import PlyData, PlyParseError

    path = Path(path)
    if not path.is_file():
        raise UserError("point cloud not found", path)
    _check_ply_header(path)
    try:
        ply = PlyData.read(str(path))
    except (PlyParseError, ValueError, EOFError, IndexError) as exc:
        raise UserError(f"not a readable PLY file ({exc})", path) from None
    if "vertex" not in [e.name for e in ply.elements]:
        raise UserError(f"PLY has no 'vertex' element (elements: {[e.name for e in ply.elements]})", path)
    v = ply["vertex"].data
    names = v.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise UserError(f"PLY vertices have no x y z properties (properties: {list(names)})", path)
    inten = next((v[k] for k in INTENSITY_NAMES if k in names), np.zeros(len(v)))
    return np.column_stack([v["x"], v["y"], v["z"], inten]).astype(np.float32)


def read_txt(path: str | Path) -> np.ndarray:
    """A KITTI raw "extract" Velodyne text scan (``x y z reflectance`` a line) -> (N, 4) float32."""
    path = Path(path)
    if not path.is_file():
        raise UserError("scan not found", path)
    try:
        a = np.loadtxt(path, dtype=np.float32, ndmin=2)
    except ValueError as exc:
        raise UserError(f"not a table of numbers ({exc})", path) from None
    if a.size == 0:
        return np.zeros((0, 4), np.float32)
    if a.shape[1] != 4:
        raise UserError(f"{a.shape[1]} numbers a line, expected 4 (x y z reflectance)", path)
    return a


READERS = {".bin": read_bin, ".pcd": read_pcd, ".ply": read_ply, ".txt": read_txt}
SCAN_SUFFIXES = tuple(READERS)


def read_scan(path: str | Path) -> np.ndarray:
    """Any single scan by its extension (:data:`SCAN_SUFFIXES`) -> (N, 4) float32 x y z intensity."""
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise UserError(f"unknown point-cloud extension {path.suffix!r} (one of {', '.join(SCAN_SUFFIXES)})", path)
    return reader(path)
