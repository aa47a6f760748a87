"""User-facing errors.

Every mistake a user can make (a malformed session, a bad config, a missing file) is
raised as a :class:`TorchtrackError`, whose message is one line naming the file and the
problem. The command line prints that line and exits with status 2, without a traceback.
"""

from __future__ import annotations

from os import PathLike

__all__ = ["TorchtrackError", "SessionError", "ModelError", "CalibrationError", "ConfigError"]


class TorchtrackError(Exception):
    """A user mistake, reported as ``"<path>: <problem>"`` on one line.

    Args:
        path: the file or folder at fault, or ``None`` when no file is involved.
        problem: what is wrong, as a short sentence without a trailing full stop.
    """

    def __init__(self, path: str | PathLike | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = " ".join(str(problem).split())  # always one line
        super().__init__(str(self))

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}" if self.path else self.problem

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.path, self.problem))


class SessionError(TorchtrackError):
    """A session folder violates docs/session-format.md."""


class ModelError(TorchtrackError):
    """A subject model (URDF or mesh) cannot be loaded."""


class CalibrationError(TorchtrackError):
    """A calibration file is malformed."""


class ConfigError(TorchtrackError):
    """A configuration file has an unknown key or an out-of-range value."""
