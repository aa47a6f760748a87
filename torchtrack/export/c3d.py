"""C3D files (via :mod:`ezc3d`): link origins as POINT data, joint values as ANALOG channels.

Conventions:

* POINT: one point per ``links.csv`` link, labelled with the link name, in millimetres
  (``POINT:UNITS = mm``), at ``POINT:RATE = fps``. The axes are the session world's (z up),
  the usual laboratory frame of C3D files; ``y_up=True`` rotates them as the TRC export does.
* ANALOG: one channel per ``joints.csv`` joint, labelled with the joint name, sampled once
  per frame (``ANALOG:RATE = fps``, scale 1, offset 0), rotational joints in degrees
  (``ANALOG:UNITS = deg``), prismatic joints in metres (``m``).
* The header's first frame is the results' first frame number (ezc3d counts from 0 and
  stores it as C3D's 1-based number). C3D holds evenly sampled frames only, so the frames
  must be consecutive.

C3D stores float32: values come back to about 1e-4 mm / 1e-5 degree.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from torchtrack._files import atomic_target
from torchtrack.errors import TorchtrackError
from torchtrack.export.mot import joint_units
from torchtrack.export.trc import sampling_rate, to_y_up
from torchtrack.io.results import JointTable, LinkTable

__all__ = ["write_c3d", "check_consecutive"]

_LABEL_MAX = 255


def check_consecutive(path: str | os.PathLike, frames: np.ndarray, what: str) -> None:
    """Raise unless ``frames`` are consecutive whole numbers (an evenly sampled format needs them)."""
    frames = np.asarray(frames)
    gaps = np.flatnonzero(np.diff(frames) != 1)
    if gaps.size:
        i = int(gaps[0])
        raise TorchtrackError(
            path, f"{what} holds evenly sampled frames only, but frame {frames[i + 1]} follows frame {frames[i]}"
        )


def write_c3d(
    path: str | os.PathLike,
    links: LinkTable,
    joints: JointTable | None = None,
    *,
    model=None,
    fps: float | None = None,
    y_up: bool = False,
) -> Path:
    """Write link positions (POINT, mm) and joint values (ANALOG) as a C3D file, atomically.

    Args:
        path: destination ``.c3d`` file.
        links: the ``links.csv`` table, ``positions: (T, L, 3)`` metres.
        joints: the ``joints.csv`` table (same frames), or ``None`` for points only.
        model: the subject model (``BodyModel``, ``UrdfDescription`` or URDF path), needed with
            ``joints`` to tell degrees from metres.
        fps: the frame rate (default: from the time stamps).
        y_up: rotate positions to the y-up frame of the TRC export.

    Returns:
        ``path``.

    Raises:
        TorchtrackError: frames not consecutive, joints on other frames than links, a label
            that is too long, a joint the model lacks, a bad frame rate.
    """
    import ezc3d

    path = Path(path)
    check_consecutive(path, links.frames, "C3D")
    rate = sampling_rate(path, links.times, fps)
    for n in links.link_names + (joints.names if joints is not None else ()):
        if len(n.encode("utf-8")) > _LABEL_MAX:
            raise TorchtrackError(path, f"label {n[:40]!r}... is longer than C3D's {_LABEL_MAX} bytes")
    pos = links.positions * 1000.0
    if y_up:
        pos = to_y_up(pos)
    T, L = pos.shape[:2]
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(links.link_names)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    points = np.ones((4, L, T))
    points[:3] = pos.transpose(2, 1, 0)
    c3d["data"]["points"] = points
    if joints is not None and joints.names:
        if joints.frames.shape != links.frames.shape or np.any(joints.frames != links.frames):
            raise TorchtrackError(path, "joints.csv and links.csv hold different frames")
        if model is None:
            raise TorchtrackError(path, "joint channels need the subject model (pass model=)")
        rotational = np.asarray(joint_units(path, joints.names, model), dtype=bool)
        values = np.where(rotational[None, :], np.degrees(joints.q), joints.q)  # (T, D)
        c3d["parameters"]["ANALOG"]["RATE"]["value"] = [rate]
        c3d["parameters"]["ANALOG"]["LABELS"]["value"] = list(joints.names)
        c3d["parameters"]["ANALOG"]["UNITS"]["value"] = ["deg" if r else "m" for r in rotational]
        c3d["data"]["analogs"] = values.T[None].copy()  # (1 subframe, D, T)
    c3d["header"]["points"]["first_frame"] = int(links.frames[0])
    with atomic_target(path, suffix=".c3d") as tmp:
        c3d.write(str(tmp))
    return path
