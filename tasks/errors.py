"""Errors that reach the user as one line, never as a traceback.

Pure cores raise :class:`MeshError` (they know arrays, not files); the task
wrappers turn it into :class:`InputError`, which names the file.
"""

from __future__ import annotations


class AnatomorphError(Exception):
    """Base class: ``str(err)`` is a complete one-line message for the user."""


class MeshError(AnatomorphError, ValueError):
    """A mesh (arrays) is unusable; the message says what is wrong with it."""


class InputError(AnatomorphError):
    """An input file is unusable: names the file and what is wrong with it."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):
        # rebuilt from its two fields, so it crosses a process boundary (a rig's worker
        # pool pickles a solve's error; the default would call __init__ with one argument)
        return type(self), (self.path, self.reason)


class SourceError(AnatomorphError):
    """A pinned template source (a wheel from the package registry) is unavailable."""


class StepError(AnatomorphError):
    """A step could not produce its result; the message says which step and why."""
