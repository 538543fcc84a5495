"""Writing an imported sequence into the KITTI-odometry layout the ``kitti`` source reads.

One import builds its sequence in a temporary folder beside ``--out``; only when every file
is written does it move in (the whole folder when ``--out`` is new; else ``sequences/NN``,
``poses/NN.txt`` and ``raw/<drive>``, after checking that none is there already, then
``raw/drives.json`` and ``dataset.json`` rewritten with the new entry). A failed import
leaves ``--out`` as it was. What is written::

    sequences/NN/velodyne/000000.bin   (linked to the source scans, or written)
    sequences/NN/times.txt, calib.txt  (Tr: LiDAR -> cam0; identity for bags and folders)
    sequences/NN/image_2, depth        (bags with --rgb-topic / --depth-topic)
    poses/NN.txt                       KITTI cam0 convention, frame 0 = identity
    raw/<drive>/oxts/{timestamps.txt,dataformat.txt,data/*.txt}, raw/<drive>/velodyne_points/timestamps.txt
    raw/drives.json                    {"NN": {"drive": ..., "start_frame": 0}}
    dataset.json                       what each sequence was imported from, and how
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from transfusionodom import __version__
from transfusionodom.errors import UserError
from transfusionodom.fsutil import UMASK, check_name, write_text
from transfusionodom.io.formats import write_bin, write_calib, write_poses, write_times
from transfusionodom.io.kitti import OXTS_ACC, OXTS_GYRO
from transfusionodom.io.kitti_raw import OXTS_FIELDS


def stamp_line(ns: int) -> str:
    """Nanoseconds since the Unix epoch -> a KITTI ``YYYY-MM-DD HH:MM:SS.fffffffff`` timestamp line."""
    sec, frac = divmod(int(ns), 10 ** 9)
    day = _dt.datetime(1970, 1, 1) + _dt.timedelta(seconds=sec)
    return f"{day:%Y-%m-%d %H:%M:%S}.{frac:09d}"


def oxts_lines_from_imu(imu: np.ndarray, rpy: np.ndarray | None = None) -> list[str]:
    """(M, 7) ``[t, ax, ay, az, wx, wy, wz]`` -> OXTS lines (30 numbers) the ``kitti`` source reads as IMU.

    Only the IMU fields and, when known (``rpy`` (M, 3)), roll / pitch / yaw are filled;
    position and velocities are 0 and the status fields -1 (not a GNSS fix).
    """
    rec = np.zeros((len(imu), len(OXTS_FIELDS)))
    rec[:, OXTS_ACC] = imu[:, 1:4]
    rec[:, OXTS_GYRO] = imu[:, 4:7]
    if rpy is not None:
        rec[:, 3:6] = rpy
    rec[:, 25:] = -1
    return [" ".join(f"{v:.10g}" for v in r[:25]) + " " + " ".join(str(int(v)) for v in r[25:]) for r in rec]


class StagedSequence:
    """One sequence written into a temporary dataset root; :meth:`install` moves it into ``out``."""

    def __init__(self, root: Path, seq: str, drive: str):
        self.root, self.seq, self.drive = Path(root), str(seq), drive
        self.seq_dir = self.root / "sequences" / self.seq
        self.raw_dir = self.root / "raw" / drive
        (self.seq_dir / "velodyne").mkdir(parents=True)

    def scan_path(self, i: int) -> Path:
        return self.seq_dir / "velodyne" / f"{i:06d}.bin"

    def link_scans(self, files: Iterable[Path]) -> int:
        """Symlink KITTI .bin scans (absolute targets) as 000000.bin, ...; returns the count."""
        n = 0
        for n, f in enumerate(files, 1):
            os.symlink(Path(f).resolve(), self.scan_path(n - 1))
        return n

    def write_scan(self, i: int, points: np.ndarray) -> None:
        write_bin(self.scan_path(i), points)

    def write_frames(self, times: np.ndarray, Tr: np.ndarray, poses_cam0: np.ndarray | None,
                     P: list[np.ndarray] | None = None) -> None:
        write_times(self.seq_dir / "times.txt", np.asarray(times) - times[0])
        write_calib(self.seq_dir / "calib.txt", Tr, P if P and len(P) else None)
        if poses_cam0 is not None:
            write_poses(self.root / "poses" / f"{self.seq}.txt", poses_cam0)

    def write_oxts(self, oxts_stamps: list[str], oxts_lines: list[str], scan_stamps: list[str]) -> None:
        """The IMU as KITTI raw OXTS (``oxts/`` + ``velodyne_points/timestamps.txt`` of the scans kept)."""
        data = self.raw_dir / "oxts" / "data"
        data.mkdir(parents=True)
        write_text(self.raw_dir / "oxts" / "timestamps.txt", "".join(s + "\n" for s in oxts_stamps))
        write_text(self.raw_dir / "oxts" / "dataformat.txt", "".join(f + "\n" for f in OXTS_FIELDS))
        for k, line in enumerate(oxts_lines):
            (data / f"{k:010d}.txt").write_text(line + "\n")
        vel = self.raw_dir / "velodyne_points"
        vel.mkdir(parents=True)
        write_text(vel / "timestamps.txt", "".join(s + "\n" for s in scan_stamps))

    def install(self, out: Path, provenance: dict, force: bool = False) -> None:
        install(self.root, Path(out), self.seq, self.drive if self.raw_dir.is_dir() else None, provenance, force)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        d = json.loads(path.read_text())
    except ValueError as exc:
        raise UserError(f"not valid JSON ({exc})", path) from None
    if not isinstance(d, dict):
        raise UserError("expected a JSON object", path)
    return d


def _entries(root: Path, seq: str, drive: str | None) -> list[Path]:
    """The paths of one sequence relative to a dataset root."""
    rel = [Path("sequences") / seq, Path("poses") / f"{seq}.txt"]
    if drive:
        rel.append(Path("raw") / drive)
    return [r for r in rel if (root / r).exists()]


def install(tmp: Path, out: Path, seq: str, drive: str | None, provenance: dict, force: bool) -> None:
    """Move sequence ``seq`` (and its raw drive) from ``tmp`` into ``out``; refuse clashes unless ``force``."""
    if out.exists() and not out.is_dir():
        raise UserError("--out exists and is not a folder", out)
    rel = _entries(tmp, seq, drive)
    clashes = [r for r in _entries(out, seq, drive)] if out.is_dir() else []
    drives = _read_json(out / "raw" / "drives.json")
    base = drive.rsplit("_", 1)[0] if drive and drive.endswith(("_sync", "_extract")) else drive
    if drive:
        users = sorted(s for s, v in drives.items() if s != seq and isinstance(v, dict) and v.get("drive") == base)
        if users and (out / "raw" / drive).exists():
            raise UserError(f"raw/{drive} holds the OXTS of sequence {users[0]}: a drive goes into a dataset "
                            "once (import this copy into another --out)", out)
    if clashes and not force:
        raise UserError(f"already holds {clashes[0]} (import under another --seq, or pass --force)", out)
    meta = _read_json(out / "dataset.json") or {"format": "kitti-odometry", "sequences": {}}
    if drive:
        drives[seq] = {"drive": base, "start_frame": 0}      # io.kitti finds base, base_sync, base_extract
    meta.setdefault("sequences", {})[seq] = {**provenance, "tfodom_version": __version__,
                                             "imported": _dt.datetime.now().isoformat(timespec="seconds")}
    write_text(tmp / "raw" / "drives.json", json.dumps(drives, indent=2, sort_keys=True) + "\n")
    write_text(tmp / "dataset.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
    if not out.exists() or not any(out.iterdir()):
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
        return
    for r in clashes:
        target = out / r
        shutil.rmtree(target) if target.is_dir() and not target.is_symlink() else target.unlink()
    for r in rel:
        (out / r).parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / r, out / r)
    for name in ("raw/drives.json", "dataset.json"):
        os.replace(tmp / name, out / name)
    shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def staged(out: Path, seq: str, drive: str) -> Iterator[StagedSequence]:
    """A :class:`StagedSequence` in a temporary folder beside ``out``, removed on failure (and after install)."""
    out = Path(out)
    check_name(str(seq), "--seq")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.import.", dir=out.parent))
    os.chmod(tmp, 0o777 & ~UMASK)
    try:
        yield StagedSequence(tmp, seq, drive)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
