"""User-facing errors: CommandError (one line, exit status 2) and the exception types a command
reports."""

from __future__ import annotations

USER_ERRORS = (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2."""

