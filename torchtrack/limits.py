"""A memory limit for a command: beyond it the command stops with one clear line, not the system's kill.

``torchtrack track --max-memory 8G`` (and ``batch``), or ``TORCHTRACK_MAX_MEMORY=8G`` for any
command, bounds the resident memory of the process (of each of ``batch``'s worker processes, which
inherit the limit). A watchdog thread samples the resident set every few milliseconds; past the
limit it raises :class:`MemoryLimitExceeded` in the main thread, at its next Python step, so the
command unwinds, removes what the failed run wrote, and prints one error line (exit status 2; in
``batch`` the session is recorded as failed and the others go on). Should memory still grow far
past the limit (the main thread stuck in one long native call), the process prints the same line
and exits with status 2 at once. GPU memory is not covered.

An address-space limit (``RLIMIT_AS`` / ``RLIMIT_DATA``) is not used: the BLAS libraries allocate
per-thread buffers lazily and abort or spin when such an allocation fails.
"""

from __future__ import annotations

import os
import re
import signal
import threading
import time

from torchtrack.errors import TorchtrackError

__all__ = [
    "ENV_VAR",
    "MemoryLimitExceeded",
    "parse_size",
    "format_size",
    "resident_bytes",
    "set_memory_limit",
    "clear_memory_limit",
    "memory_limit",
    "apply_from",
    "memory_error_message",
]

#: Environment variable giving the memory limit when no ``--max-memory`` is given.
ENV_VAR = "TORCHTRACK_MAX_MEMORY"

_UNITS = {"": 1, "b": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([kmgt]?)(?:i?b)?\s*$", re.IGNORECASE)
_MIN_HEADROOM = 64 << 20  # beyond what the process holds when the limit is set
_PERIOD_S = 0.005  # the watchdog's sampling period

_limit: int | None = None
_watchdog: threading.Thread | None = None


class MemoryLimitExceeded(MemoryError):
    """The process's resident memory went past the limit set by :func:`set_memory_limit`."""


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


def resident_bytes() -> int | None:
    """The process's resident memory in bytes (``/proc/self/statm``), or ``None`` where it cannot be read."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def _message(limit: int) -> str:
    return (
        f"out of memory: the command needs more than its limit of {format_size(limit)} "
        f"(--max-memory or {ENV_VAR}); stopped, nothing half-written"
    )


def _on_signal(signum, frame) -> None:
    if _limit is not None:
        raise MemoryLimitExceeded(_message(_limit))


def _watch(sig: int) -> None:
    signalled = False
    while True:
        time.sleep(_PERIOD_S)
        limit, rss = _limit, resident_bytes()
        if limit is None or rss is None:
            continue
        if rss > limit + max(limit // 2, 256 << 20):  # the main thread did not unwind: stop now
            os.write(2, f"torchtrack: error: {_message(limit)}\n".encode())
            os._exit(2)
        if rss > limit and not signalled:
            signalled = True
            signal.pthread_kill(threading.main_thread().ident, sig)
        elif rss < limit * 0.9:
            signalled = False


def set_memory_limit(nbytes: int, where: str = "--max-memory") -> None:
    """Stop this process with :class:`MemoryLimitExceeded` when its resident memory passes ``nbytes``.

    Must be called from the main thread. The limit is also put in :data:`ENV_VAR`, so the processes
    this one starts apply it too (each on its own).

    Raises:
        TorchtrackError: the platform cannot report resident memory, or the limit is below what the
            process already holds plus 64 MiB.
    """
    global _limit, _watchdog
    used = resident_bytes()
    if used is None or not hasattr(signal, "pthread_kill"):
        raise TorchtrackError(None, f"{where} needs Linux (/proc/self/statm), not available here")
    if nbytes < used + _MIN_HEADROOM:
        raise TorchtrackError(
            None,
            f"{where} {format_size(nbytes)} is below what torchtrack needs to start "
            f"({format_size(used + _MIN_HEADROOM)})",
        )
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("set_memory_limit must be called from the main thread")
    sig = signal.SIGUSR2
    signal.signal(sig, _on_signal)
    _limit = int(nbytes)
    os.environ[ENV_VAR] = str(_limit)
    if _watchdog is None or not _watchdog.is_alive():
        _watchdog = threading.Thread(target=_watch, args=(sig,), daemon=True, name="memory-limit")
        _watchdog.start()


def clear_memory_limit() -> None:
    """Lift the limit set by :func:`set_memory_limit` (the watchdog idles) and remove :data:`ENV_VAR`."""
    global _limit
    _limit = None
    os.environ.pop(ENV_VAR, None)


def memory_limit() -> int | None:
    """The limit set by :func:`set_memory_limit` in this process, or ``None``."""
    return _limit


def apply_from(value: str | None) -> bool:
    """Set the limit from a ``--max-memory`` value, else from :data:`ENV_VAR`; neither: no limit.

    Returns:
        Whether a limit was set.
    """
    if value is not None:
        set_memory_limit(parse_size(value))
    elif os.environ.get(ENV_VAR, "").strip():
        set_memory_limit(parse_size(os.environ[ENV_VAR], ENV_VAR), ENV_VAR)
    else:
        return False
    return True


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
        return _message(limit)
    return "out of memory: an allocation failed; stopped, nothing half-written"
