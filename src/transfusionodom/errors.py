"""Errors a user can cause.

Raise :class:`UserError` for anything the user can fix (a bad file, a wrong flag,
a stale cache). The CLI turns it into one line ``tfodom: error: <message>`` on
stderr and exit status 2. Anything else is a bug and is allowed to raise.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem with the user's input: message names the file and the problem."""

    def __init__(self, message: str, path: object | None = None):
        self.path = path
        super().__init__(f"{path}: {message}" if path is not None else message)
