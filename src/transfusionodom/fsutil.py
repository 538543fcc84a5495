"""Atomic output: a killed run never leaves a half-written file or folder."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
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
