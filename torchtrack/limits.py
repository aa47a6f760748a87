"""A memory limit for a command: beyond it the command stops with one clear line, not the system's kill.

``torchtrack track --max-memory 8G`` (and ``batch``), or ``TORCHTRACK_MAX_MEMORY=8G`` for any
command, sets the process's data limit (``RLIMIT_DATA``: heap and private memory maps, what numpy
and torch allocate on the CPU). The limit is inherited by ``batch``'s worker processes. An
allocation beyond it fails at once; the command turns that failure into one error line and exit
status 2, and the result files, written atomically, are never left half-written. GPU memory is
not covered.
"""

from __future__ import annotations

import os
import re

from torchtrack.errors import TorchtrackError

__all__ = [
    "ENV_VAR", "parse_size", "format_size", "set_memory_limit", "memory_limit", "apply_from", "memory_error_message"
]

#: Environment variable giving the memory limit when no ``--max-memory`` is given.
ENV_VAR = "TORCHTRACK_MAX_MEMORY"

_UNITS = {"": 1, "b": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([kmgt]?)(?:i?b)?\s*$", re.IGNORECASE)
_MIN_HEADROOM = 64 << 20  # beyond what the process holds when the limit is set

_limit: int | None = None


def parse_size(text: str, where: str = "--max-memory") -> int:
    """Bytes of a size such as ``8G``, ``512M``, ``1.5GiB`` or ``1000000`` (binary units).

    >>> parse_size("1.5G")
    1610612736
    """
    m = _SIZE_RE.match(str(text))
    if m is None:
        raise TorchtrackError(None, f"{where} must be a size such as 8G, 512M or a number of bytes, got {text!r}")
    value = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not value >= 1:
        raise TorchtrackError(None, f"{where} must be positive, got {text!r}")
    return int(value)


def format_size(n: int) -> str:
    """``n`` bytes in the largest binary unit that keeps it above 1, e.g. ``1.5 GiB``."""
    for unit, size in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n} B"


def _data_in_use() -> int | None:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmData:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def set_memory_limit(nbytes: int, where: str = "--max-memory") -> None:
    """Limit the process's data memory to ``nbytes`` (``RLIMIT_DATA``), for it and the processes it starts.

    Raises:
        TorchtrackError: the platform has no such limit, the limit is below what the process already
            uses (plus 64 MiB to start), or above the hard limit set for this process.
    """
    global _limit
    try:
        import resource
    except ImportError:
        raise TorchtrackError(None, f"{where} needs a POSIX system (no resource limits here)") from None
    used = _data_in_use()
    if used is not None and nbytes < used + _MIN_HEADROOM:
        raise TorchtrackError(
            None,
            f"{where} {format_size(nbytes)} is below what torchtrack needs to start "
            f"({format_size(used + _MIN_HEADROOM)})",
        )
    soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    if hard != resource.RLIM_INFINITY and nbytes > hard:
        raise TorchtrackError(
            None, f"{where} {format_size(nbytes)} is above this process's hard limit {format_size(hard)}"
        )
    try:
        resource.setrlimit(resource.RLIMIT_DATA, (nbytes, hard))
    except (ValueError, OSError) as exc:
        raise TorchtrackError(None, f"cannot set {where} to {format_size(nbytes)}: {exc}") from None
    _limit = nbytes


def memory_limit() -> int | None:
    """The limit set by :func:`set_memory_limit` in this process, or ``None``."""
    return _limit


def apply_from(value: str | None) -> None:
    """Set the limit from a ``--max-memory`` value, else from :data:`ENV_VAR`; neither: no limit."""
    if value is not None:
        set_memory_limit(parse_size(value))
    elif os.environ.get(ENV_VAR, "").strip():
        set_memory_limit(parse_size(os.environ[ENV_VAR], ENV_VAR), ENV_VAR)


def memory_error_message(exc: BaseException) -> str | None:
    """One line for an allocation failure (``MemoryError``, torch's allocator error), else ``None``."""
    text = str(exc)
    if not (
        isinstance(exc, MemoryError)
        or (isinstance(exc, RuntimeError) and ("can't allocate memory" in text or "not enough memory" in text))
    ):
        return None
    limit = _limit
    if limit is None:
        raw = os.environ.get(ENV_VAR, "")
        try:
            limit = parse_size(raw) if raw.strip() else None
        except TorchtrackError:
            limit = None
    if limit is not None:
        return (
            f"out of memory: the command needs more than its limit of {format_size(limit)} "
            f"(--max-memory or {ENV_VAR}); stopped, nothing half-written"
        )
    return "out of memory: an allocation failed; stopped, nothing half-written"
