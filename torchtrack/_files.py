"""Small file helpers shared by the readers: TOML with one-line errors, path containment."""

from __future__ import annotations

import os
import tempfile
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from torchtrack.errors import TorchtrackError

__all__ = ["read_toml", "is_inside", "atomic_target"]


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


@contextmanager
def atomic_target(
    path: str | os.PathLike, suffix: str = ".tmp", mode: int = 0o644, *, make_parents: bool = True
) -> Iterator[Path]:
    """A temporary file beside ``path`` to write into; renamed onto ``path`` when the block succeeds.

    On any exception the temporary file is removed and an earlier file at ``path`` stays as it
    was: a crash never leaves a half-written file under the final name.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> with atomic_target(d / "a.txt") as tmp:
        ...     _ = tmp.write_text("hello")
        >>> (d / "a.txt").read_text()
        'hello'
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if make_parents:
        folder.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=folder)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, mode)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
