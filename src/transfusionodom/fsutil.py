"""Atomic output: a killed run never leaves a half-written file or folder."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Iterator

from transfusionodom.errors import UserError

UMASK = os.umask(0)
os.umask(UMASK)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    Works for files written by libraries that want a file name (np.save, savefig,
    torch.save). The temporary name keeps the suffix so such libraries pick the
    right format.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix,
                               dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():  # mkstemp makes 0600 files; give them the usual umask permissions
            os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        _name_full_disk(exc, path.parent)
        raise


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it becomes ``path``.

    With ``overwrite`` an existing ``path`` is replaced only once the new one is
    complete. On failure the temporary folder is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    os.chmod(tmp, 0o777 & ~UMASK)
    try:
        yield tmp
        if path.exists():
            if not overwrite:
                raise FileExistsError(path)
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        _name_full_disk(exc, path)
        raise


_FULL = (errno.ENOSPC, errno.EDQUOT)


def _name_full_disk(exc: BaseException, target: Path) -> None:
    """A full disk while writing a temporary file or folder: raise it naming the target folder (the
    temporary name is gone), so the user's one line says which output did not fit."""
    if isinstance(exc, OSError) and exc.errno in _FULL:
        raise OSError(exc.errno, os.strerror(exc.errno), str(target)) from None


def full_disk(folder: str | os.PathLike, margin: int = 1 << 20) -> bool:
    """True when the file system of ``folder`` has less than ``margin`` bytes left (after a failed write)."""
    try:
        return shutil.disk_usage(folder).free < margin
    except OSError:
        return False


@contextlib.contextmanager
def folder_lock(path: str | os.PathLike, what: str = "output folder") -> Iterator[Path]:
    """Hold an exclusive lock on the output folder ``path`` while writing into it.

    The lock is ``.NAME.lock`` beside the folder (the folder itself may be replaced atomically),
    an ``flock`` that the kernel releases when the holder dies, so a killed run never leaves a
    stale lock. A second writer is refused with a :class:`~transfusionodom.errors.UserError`
    naming the holder's process id. Re-entrant within one process.
    """
    import fcntl

    path = Path(path).absolute()
    lock = path.parent / f".{path.name}.lock"
    if lock in _HELD:
        yield lock
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666 & ~UMASK)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise UserError(f"another tfodom process (pid {holder}) is writing this {what}; wait for it to "
                            "finish or choose another folder", path) from None
        try:   # the previous holder may have removed the file between our open and flock: retry
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError as exc:   # a full disk: say which folder
        os.close(fd)
        os.unlink(lock)
        raise OSError(exc.errno, os.strerror(exc.errno), str(path)) from None
    _HELD.add(lock)
    try:
        yield lock
    finally:
        _HELD.discard(lock)
        try:
            os.unlink(lock)
        except OSError:
            pass
        os.close(fd)


_HELD: set[Path] = set()


# --------------------------------------------------------------------------- the output-path guard

NAME_MAX = 255
PREDICTION_MARKER = "predict.json"      # written by tfodom predict beside NN.txt: which model wrote the folder
_PREDICTION_FILE = re.compile(r".+_(sigma_raw|cov|traj_cov|traj_sigma)\.txt")


def _path_problem(exc: OSError, path: Path, what: str) -> UserError:
    why = {errno.ELOOP: "is a symbolic-link loop", errno.ENAMETOOLONG: "has a name too long for the file system",
           errno.ENOTDIR: "lies under a file, not a folder", errno.EACCES: "cannot be reached (permission denied)"}
    return UserError(f"{what} {why.get(exc.errno, os.strerror(exc.errno or 0).lower())}; choose another {what}",
                     path)


def _stat(path: Path, what: str) -> os.stat_result | None:
    """``os.stat(path)``; None when it does not exist; a UserError for a loop, a too long name, a file on the way."""
    try:
        return os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            raise UserError(f"{what} is a symbolic link to nothing; choose another {what}", path) from None
        return None
    except OSError as exc:
        raise _path_problem(exc, path, what) from None


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_name(name: str, what: str = "--seq") -> str:
    """Refuse a name that would not stay one entry of its folder: empty, ``.``, ``..``, hidden
    (``.x``), with a ``/``, ``\\`` or NUL, surrounding blanks, or too long."""
    if not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in "/\\\0") \
            or name.startswith(".") or name != name.strip() or len(os.fsencode(name)) > NAME_MAX - 32:
        raise UserError(f"{what} {name!r} is not a plain name (no '/', '\\', '..', leading '.', blanks or "
                        f"empty name; at most {NAME_MAX - 32} bytes)")
    return name


def check_output(out: str | os.PathLike, what: str = "--out", kind: str = "folder", inputs=(),
                 protected=()) -> Path:
    """The output-path guard every writing command runs before it reads or computes anything.

    Refuses, with a one-line :class:`~transfusionodom.errors.UserError` naming ``out``:

    - a path whose name is too long, a symbolic-link loop or a link to nothing, a path under a file,
      a folder one may not write into;
    - ``kind="folder"``: an existing file; ``kind="file"``: an existing folder;
    - a path equal to or inside one of ``inputs`` (the data a command reads: a dataset root, a
      raw drive, a bag folder, a scan folder);
    - a path equal to or inside one of ``protected``, pairs ``(path, what it is)`` (an input's own
      files: ground-truth ``poses/``, ``sequences/``), or equal to it for triples ``(path, what, True)``.

    Returns ``out`` as a Path. Nothing is created.
    """
    raw = os.fspath(out)
    if not raw.strip():
        raise UserError(f"{what} is empty; give a path")
    out = Path(raw)
    parts = [p for p in out.parts if p not in ("/", "")]
    long = next((p for p in parts if len(os.fsencode(p)) > NAME_MAX), None)
    if long is not None or len(os.fsencode(os.path.abspath(out))) >= 4096:
        raise UserError(f"{what} has a name too long for the file system "
                        f"({len(os.fsencode(long or raw))} bytes; at most {NAME_MAX} a name)", raw[:80] + "...")
    st = _stat(out, what)
    if st is not None:
        is_dir = stat.S_ISDIR(st.st_mode)
        if kind == "folder" and not is_dir:
            raise UserError(f"{what} exists and is not a folder", out)
        if kind == "file" and is_dir:
            raise UserError(f"{what} is a folder; give a file name", out)
        probe = out if is_dir else (out.parent if str(out.parent) else Path("."))
    else:
        probe = None
        for parent in out.absolute().parents:
            pst = _stat(parent, what)
            if pst is None:
                continue
            if not stat.S_ISDIR(pst.st_mode):
                raise UserError(f"{what} lies under a file, not a folder ({parent}); choose another {what}", out)
            probe = parent
            break
    if probe is not None and not os.access(probe, os.W_OK | os.X_OK):
        raise UserError(f"cannot write there (permission denied; choose a folder you may write, e.g. {what})", probe)
    real = Path(os.path.realpath(out))
    for inp in inputs:
        if inp is not None and str(inp) and _inside(real, Path(os.path.realpath(inp))):
            raise UserError(f"{what} lies inside the input {inp}; write the output elsewhere", out)
    for path, desc, *exact in protected:
        if path is None:
            continue
        target = Path(os.path.realpath(path))
        if real == target if exact and exact[0] else _inside(real, target):
            raise UserError(f"{what} is {desc} ({path}); choose another {what}", out)
    return out


def dataset_parts(root: str | os.PathLike) -> list[tuple[Path, str]]:
    """The folders of a dataset root a command must never write into, as ``protected`` entries of
    :func:`check_output`: the root itself (as the output; a folder inside it is fine) and its KITTI layout
    folders (nothing inside them)."""
    root = Path(root)
    parts = [(root, "the dataset root", True)]
    for name, desc in (("poses", "the ground-truth poses of the dataset"), ("sequences", "the dataset's sequences"),
                       ("raw", "the dataset's raw OXTS"), ("imu", "the dataset's IMU files")):
        parts.append((root / name, desc))
    return parts


def prediction_model(folder: str | os.PathLike) -> str | None:
    """Which model's predictions ``folder`` holds: the model path its ``predict.json`` records, ``"an
    unknown model"`` for prediction files without one (NN_sigma_raw.txt, NN_cov.txt, ...), else None."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    marker = folder / PREDICTION_MARKER
    if marker.is_file():
        try:
            return str(json.loads(marker.read_text())["model"])
        except (ValueError, KeyError, TypeError):
            return "an unknown model"
    if any(_PREDICTION_FILE.fullmatch(p.name) for p in folder.iterdir()):
        return "an unknown model"
    return None


def check_foreign_predictions(folder: str | os.PathLike, model: str | os.PathLike, force: bool,
                              what: str = "--out") -> None:
    """Refuse to write into a folder holding another model's predictions unless ``force``."""
    owner = prediction_model(folder)
    if owner is None or force or owner == os.path.realpath(model):
        return
    raise UserError(f"{what} holds the predictions of {owner}; choose another {what} or pass --force to "
                    "replace them", folder)


def write_prediction_marker(folder: str | os.PathLike, model: str | os.PathLike, data: str | os.PathLike,
                            seqs) -> Path:
    """``folder/predict.json``: which model predicted which sequences of which dataset (read by
    :func:`prediction_model`)."""
    marker, model = Path(folder) / PREDICTION_MARKER, os.path.realpath(model)
    try:
        old = json.loads(marker.read_text()) if marker.is_file() else {}
        kept = list(old.get("sequences", [])) if old.get("model") == model else []
    except (ValueError, AttributeError, TypeError):
        kept = []
    return write_text(marker, json.dumps({"model": model, "data": os.path.realpath(data),
                                          "sequences": sorted(set(kept) | set(seqs))}, indent=1) + "\n")


@contextlib.contextmanager
def no_empty_leftovers(path: str | os.PathLike) -> Iterator[Path]:
    """On an error or interrupt inside the block, remove the folders the block created for ``path`` that
    are still empty: ``path`` (with its empty sub-folders, when the block created it) and its missing parents
    (a refused ``preprocess`` leaves no empty ``DATA/cache/``, a Ctrl-C'd demo no empty ``--out``).
    Files are never removed."""
    path = Path(path).absolute()
    missing = [p for p in (path, *path.parents) if not os.path.lexists(p)]
    try:
        yield path
    except BaseException:
        if missing and missing[0] == path and path.is_dir() and not path.is_symlink():
            for folder, _, _ in sorted(os.walk(path), key=lambda w: -len(w[0])):
                try:
                    os.rmdir(folder)
                except OSError:
                    pass
        for p in missing:
            try:
                os.rmdir(p)
            except FileNotFoundError:
                continue
            except OSError:
                break
        raise
