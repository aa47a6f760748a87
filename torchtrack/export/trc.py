"""OpenSim marker files (``.trc``): every link origin and landmark of ``links.csv`` as a marker.

The file is the tab-separated ``PathFileType 4 (X/Y/Z)`` layout OpenSim, Pose2Sim and
Mokka read: a file line, the eight header names (``DataRate CameraRate NumFrames
NumMarkers Units OrigDataRate OrigDataStartFrame OrigNumFrames``) and their values, a line
``Frame# Time <marker> <tab> <tab> ...``, a line ``X1 Y1 Z1 X2 ...``, a blank line, then one
row per frame.

Conventions:

* units are millimetres (``Units = mm`` in the header);
* OpenSim is y up, the session world is z up: by default positions are rotated by
  :data:`Y_UP_FROM_Z_UP`, ``(x, y, z) -> (x, z, -y)`` (a -90 degree turn about x: the
  world's x stays forward, z becomes y = up, and -y (the subject's right when it faces +x)
  becomes z), which is OpenSim's x forward, y up, z right. ``y_up=False`` keeps the world axes;
* ``Frame#`` is the results' frame number plus one (TRC frames count from 1) and
  ``Time`` is ``time_s``; ``OrigDataStartFrame`` is the first ``Frame#``.

Numbers are written in their shortest round-trip form, so a reader gets back exactly the
float64 millimetres that were computed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from torchtrack.errors import TorchtrackError
from torchtrack.io.results import LinkTable, atomic_write_text

__all__ = ["Y_UP_FROM_Z_UP", "write_trc", "sampling_rate", "to_y_up"]

#: Rotation taking session-world (z up) coordinates to the y-up frame of OpenSim and BVH:
#: ``(x, y, z) -> (x, z, -y)``.
Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def to_y_up(x: np.ndarray) -> np.ndarray:
    """Points ``(*, 3)`` from the z-up world to the y-up frame (:data:`Y_UP_FROM_Z_UP`)."""
    return np.asarray(x, dtype=np.float64) @ Y_UP_FROM_Z_UP.T


def sampling_rate(path: str | os.PathLike, times: np.ndarray, fps: float | None = None) -> float:
    """The frame rate to declare: ``fps`` when given, else ``1 / median(diff(times))`` (9 digits).

    Args:
        path: the file named in an error.
        times: ``(T,)`` strictly increasing seconds.
        fps: a known frame rate (the session's).

    Raises:
        TorchtrackError: ``fps`` is not a positive finite number, or a single frame without ``fps``.
    """
    if fps is not None:
        fps = float(fps)
        if not np.isfinite(fps) or fps <= 0:
            raise TorchtrackError(path, f"frame rate {fps!r} is not a positive number")
        return fps
    times = np.asarray(times, dtype=np.float64)
    if times.shape[0] < 2:
        raise TorchtrackError(path, "one frame only: the frame rate cannot be inferred; pass fps")
    return float(f"{1.0 / np.median(np.diff(times)):.9g}")  # 30.000000000000007 -> 30.0


def _num(v: float) -> str:
    return repr(float(v))


def _check_names(path: Path, names, what: str) -> None:
    for n in names:
        if not n or any(c in n for c in "\t\r\n"):
            raise TorchtrackError(path, f"{what} name {n!r} cannot be written (empty, or holds a tab or newline)")


def write_trc(path: str | os.PathLike, links: LinkTable, *, fps: float | None = None, y_up: bool = True) -> Path:
    """Write the link origins of ``links`` as an OpenSim ``.trc`` marker file (mm), atomically.

    Args:
        path: destination ``.trc`` file.
        links: the ``links.csv`` table, ``positions: (T, L, 3)`` metres in the z-up world.
        fps: ``DataRate`` / ``CameraRate`` (default: from the time stamps).
        y_up: rotate to OpenSim's y-up frame (:data:`Y_UP_FROM_Z_UP`); ``False`` keeps the world axes.

    Returns:
        ``path``.

    Raises:
        TorchtrackError: a marker name with a tab or newline, a bad frame rate.
    """
    path = Path(path)
    _check_names(path, links.link_names, "marker")
    rate = sampling_rate(path, links.times, fps)
    pos = links.positions * 1000.0
    if y_up:
        pos = to_y_up(pos)
    T, L = pos.shape[:2]
    first = int(links.frames[0]) + 1 if T else 1

    def lines():
        yield f"PathFileType\t4\t(X/Y/Z)\t{path.name}\n"
        yield "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
        yield f"{_num(rate)}\t{_num(rate)}\t{T}\t{L}\tmm\t{_num(rate)}\t{first}\t{T}\n"
        yield "Frame#\tTime\t" + "".join(f"{n}\t\t\t" for n in links.link_names).rstrip("\t") + "\n"
        yield "\t\t" + "\t".join(f"X{k}\tY{k}\tZ{k}" for k in range(1, L + 1)) + "\n"
        yield "\n"
        for i in range(T):
            cells = [str(int(links.frames[i]) + 1), _num(links.times[i])]
            cells += [_num(v) for v in pos[i].reshape(-1)]
            yield "\t".join(cells) + "\n"

    atomic_write_text(path, lines())
    return path
