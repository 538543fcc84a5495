"""Errors a user can cause.

Raise :class:`UserError` for anything the user can fix (a bad file, a wrong flag,
a stale cache). The CLI turns it into one line ``tfodom: error: <message>`` on
stderr and exit status 2; so does an ``OSError`` the user can fix (permission denied, disk full,
read-only file system: :func:`os_error_line`). Anything else is a bug: the CLI prints one line
``tfodom CMD: bug: ... (full traceback in PATH)`` and exits 1 (:func:`write_traceback`).
SIGTERM raises :class:`Terminated` (:func:`on_terminate`), which unwinds like Ctrl-C.
"""

from __future__ import annotations

import errno
import os
import re


class UserError(Exception):
    """A problem with the user's input: message names the file and the problem."""

    def __init__(self, message: str, path: object | None = None):
        self.path = path
        super().__init__(f"{path}: {message}" if path is not None else message)


def first_line(exc: BaseException, limit: int = 200) -> str:
    """``Type: first line of the message`` (just the type when the message is empty), for a UserError."""
    lines = str(exc).strip().splitlines()
    text = f"{exc.__class__.__name__}: {lines[0]}" if lines else exc.__class__.__name__
    return text[:limit]


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: raised in the main thread so that ``finally`` blocks stop workers and remove
    temporary folders, as for Ctrl-C."""


def on_terminate() -> None:
    """Make SIGTERM raise :class:`Terminated` in this (main) process."""
    import signal

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)   # a second SIGTERM does not interrupt the clean-up
        raise Terminated()

    signal.signal(signal.SIGTERM, handler)


_USER_ERRNOS = {errno.EACCES: "permission denied", errno.EPERM: "operation not permitted",
                errno.EROFS: "read-only file system", errno.ENOSPC: "no space left on the device",
                errno.EDQUOT: "disk quota exceeded", errno.EEXIST: "exists already",
                errno.EISDIR: "is a folder, a file was expected", errno.ENOTDIR: "a part of this path is a file, not a folder",
                errno.ENAMETOOLONG: "file name too long", errno.ELOOP: "too many levels of symbolic links (a loop?)"}
_PATH_ERRNOS = (errno.EEXIST, errno.EISDIR, errno.ENOTDIR, errno.ENAMETOOLONG, errno.ELOOP)


# numpy's tofile / array writes report a short write this way, without an errno (seen on a full disk)
_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written")


def os_error_line(exc: OSError) -> str | None:
    """The one-line message for an OSError the user can fix (permissions, full disk), else None."""
    what = _USER_ERRNOS.get(exc.errno)
    if what is None and exc.errno is None and _SHORT_WRITE.fullmatch(str(exc)):
        what = "a write stopped short (\"" + str(exc) + "\"): the disk is probably full"
        return what + " (choose another --out or --cache, or free space)"
    if what is None:
        return None
    path = exc.filename
    hint = " (choose another --out or --cache, or free space)" if exc.errno in (errno.ENOSPC, errno.EDQUOT) \
        else " (choose another path)" if exc.errno in _PATH_ERRNOS \
        else " (choose a folder you may write, e.g. --out or --cache)"
    return f"{path}: {what}{hint}" if path else f"{what}{hint}"


def bug_log_dir() -> str:
    """Where the CLI writes the traceback of a bug: $TFODOM_LOG_DIR, else ~/.cache/tfodom/bugs."""
    return os.environ.get("TFODOM_LOG_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "tfodom", "bugs")


def write_traceback(exc: BaseException, argv: list[str]) -> str | None:
    """Write ``exc``'s full traceback (and the command line) to a new file; returns its path (None on failure)."""
    import tempfile
    import time
    import traceback

    text = "command: " + " ".join(argv) + "\n\n" + "".join(traceback.format_exception(exc))
    name = f"{time.strftime('%Y%m%d-%H%M%S')}-{argv[1] if len(argv) > 1 else 'tfodom'}-{os.getpid()}.log"
    for folder in (bug_log_dir(), tempfile.gettempdir()):
        try:
            os.makedirs(folder, exist_ok=True)
            path = os.path.join(folder, name)
            with open(path, "w") as f:
                f.write(text)
            return path
        except OSError:
            continue
    return None
