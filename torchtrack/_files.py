"""Small file helpers shared by the readers: TOML with one-line errors, path containment."""

from __future__ import annotations

import tomllib
from pathlib import Path

from torchtrack.errors import TorchtrackError

__all__ = ["read_toml", "is_inside"]


def read_toml(path: Path, error: type[TorchtrackError] = TorchtrackError, *, missing: str = "file not found") -> dict:
    """Parse a TOML file; every failure is ``error(path, problem)`` on one line.

    Args:
        path: the file.
        error: the :class:`~torchtrack.errors.TorchtrackError` subclass to raise.
        missing: the problem reported when the file does not exist.
    """
    path = Path(path)
    if not path.exists():
        raise error(path, missing)
    if not path.is_file():
        raise error(path, "not a file")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise error(path, "malformed TOML: not UTF-8 text") from None
    except OSError as exc:
        raise error(path, f"cannot read the file ({exc.strerror or exc})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(path, f"malformed TOML: {exc}") from None


def is_inside(path: Path, root: Path) -> bool:
    """Whether ``path`` lies under ``root`` (both already resolved)."""
    return Path(path).is_relative_to(root)
