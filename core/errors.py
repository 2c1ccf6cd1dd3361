"""Typed errors. The CLI turns a ``ToolkitError`` into a one-line message and exit code 1."""
from __future__ import annotations


class ToolkitError(Exception):
    """A user-facing error: bad input, a missing file, an unreadable device. Message says the fix."""


class SessionError(ToolkitError):
    """A session folder that breaks the data contract (CONVENTIONS.md)."""

    def __init__(self, path, field: str | None, problem: str, fix: str | None = None):
        self.path = str(path)
        self.field = field
        where = self.path if field is None else f"{self.path} [{field}]"
        msg = f"{where}: {problem}"
        if fix:
            msg += f" ({fix})"
        super().__init__(msg)


class ShapeError(ToolkitError, ValueError):
    """An array with the wrong shape or dtype passed to an algorithm."""
