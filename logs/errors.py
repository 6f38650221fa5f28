"""The log package's errors: one base, ``LogError``, so a caller can catch everything the log
format refuses in one clause. A ``ValueError`` like the rest of the project's "bad input" errors.
"""

from __future__ import annotations


class LogError(ValueError):
    """Something about a sidecar log that cannot be done or read."""


class LogReadError(LogError):
    """The file is not an MCAP log, or holds records a sidecar log cannot hold (as opposed to a
    log that merely ends early: a truncated file is read up to where its data ends)."""


class RecoverError(LogError):
    """``recover`` cannot write what it was asked to (e.g. the source given as its destination)."""


class LogClosedError(LogError, RuntimeError):
    """A record given to a ``McapLog`` after ``close()`` (a ``RuntimeError`` as it always was)."""
