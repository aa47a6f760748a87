"""Camera rigs for synthetic sessions.

* ``orthogonal3`` — the paper's 3D studio: three mutually orthogonal cameras, ``front`` on
  the +x axis (the subject faces +x), ``side`` on the subject's right (-y) and ``top``
  above, each 2.5 m from the centre of the working volume and looking at it.
* ``ring4`` — four cameras around the subject at 2.5 m, slightly elevated (15 degrees),
  at the front-right, back-right, back-left and front-left.
* ``ring8`` — eight cameras around the subject at 3.5 m, every 45 degrees from the front,
  elevated by 15 degrees: the whole body's rig (``ring4``'s four and four between them).
* ``degenerate4`` — ``orthogonal3`` plus a fourth camera (``axial``) looking nearly along
  the right forearm's axis in the middle pose of the ``twoarm`` protocol: a degenerate view
  for camera-selection ablations.

The focal length is chosen so that a working volume of ``extent`` metres fits the shorter
image side at the rig distance, and scales with the image size.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from torchtrack.errors import ConfigError

__all__ = ["RIGS", "RIG_DISTANCE", "make_rig", "focal_for"]

RIGS = ("orthogonal3", "ring4", "ring8", "degenerate4")
#: Camera distance from the working-volume centre (the paper's observation distance).
RIG_DISTANCE = 2.5
#: Rigs at another distance than :data:`RIG_DISTANCE` (when ``make_rig`` is not given one).
_RIG_DISTANCES = {"ring8": 3.5}
_DEFAULT_TARGET = (0.1, 0.0, 1.5)
_DEFAULT_EXTENT = 1.5


def focal_for(size: tuple[int, int], extent: float, distance: float = RIG_DISTANCE) -> float:
    """Focal length (pixels) so that ``extent`` metres at ``distance`` span 95% of the shorter side."""
    short = min(int(size[0]), int(size[1]))
    # a sphere of diameter `extent` around the target, seen from `distance`
    half = np.arcsin(min(0.99, 0.5 * extent / distance))
    return 0.95 * 0.5 * short / np.tan(half)


def _forearm_eye(target: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Eye and look-at point of a camera nearly along the right forearm of ``twoarm``'s mid pose."""
    import torch

    from torchtrack.assets import upper_body_urdf
    from torchtrack.model import BodyModel
    from torchtrack.synth.protocols import SUBJECT_ROOT_XYZ, twoarm

    model = BodyModel.from_urdf(upper_body_urdf(), dtype=torch.float64)
    motion = twoarm(model, 180, 30.0, 0)  # the whole motion; its middle pose
    q = torch.as_tensor(motion.q[len(motion.q) // 2])[None]
    T = model.link_poses(q)[0].numpy()
    li = list(model.link_names)
    elbow = T[li.index("r_forearm"), :3, 3]
    tip = T[li.index("r_fingertip"), :3, 3]
    wrist = elbow + (tip - elbow) * (0.26 / 0.45)
    mid = 0.5 * (elbow + wrist) + np.asarray(SUBJECT_ROOT_XYZ)
    axis = (wrist - elbow) / np.linalg.norm(wrist - elbow)
    # look from the hand's side (away from the body), 8 degrees off the axis
    side = np.cross(axis, [0.0, 0.0, 1.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.array([1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    d = np.cos(np.radians(8)) * axis + np.sin(np.radians(8)) * side
    return mid + distance * d, mid


def make_rig(
    name: str | os.PathLike,
    size: tuple[int, int] = (640, 480),
    *,
    target=None,
    extent: float | None = None,
    distance: float | None = None,
):
    """Build a named rig, or load a ``calibration.toml``.

    Args:
        name: one of :data:`RIGS`, or a path to a calibration file.
        size: ``(width, height)`` of every camera.
        target: (3,) world point the cameras look at (default: the upper body's working volume).
        extent: working-volume size in metres that must fit the images (default 1.5: the upper
            body with raised arms).
        distance: camera distance from ``target`` (default: :data:`RIG_DISTANCE`, 3.5 m for ``ring8``).

    Returns:
        ``torchtrack.camera.Cameras`` (float64).

    Raises:
        ConfigError: unknown rig name; CalibrationError from a bad calibration file.
    """
    from torchtrack.camera import Cameras, load_calibration

    sname = str(name)
    if sname not in RIGS:
        p = Path(sname)
        if p.suffix == ".toml" or p.is_file():
            if not p.is_file():
                raise ConfigError(p, "calibration file not found")
            return load_calibration(p)
        raise ConfigError(
            None, f"unknown rig {sname!r}; choose one of {', '.join(RIGS)} or a calibration.toml"
        )
    distance = float(_RIG_DISTANCES.get(sname, RIG_DISTANCE) if distance is None else distance)
    w, h = int(size[0]), int(size[1])
    if w < 8 or h < 8:
        raise ConfigError(None, f"image size must be at least 8x8, got {w}x{h}")
    c = np.asarray(_DEFAULT_TARGET if target is None else target, dtype=np.float64)
    ext = _DEFAULT_EXTENT if extent is None else float(extent)
    f = focal_for((w, h), ext, distance)
    names, eyes, ups = [], [], []
    if sname in ("orthogonal3", "degenerate4"):
        names += ["front", "side", "top"]
        eyes += [c + [distance, 0, 0], c + [0, -distance, 0], c + [0, 0, distance]]
        ups += [[0, 0, 1], [0, 0, 1], [1, 0, 0]]  # top view: the subject's front is image-up
    ring = {"ring4": [("front_right", -45.0), ("back_right", -135.0), ("back_left", 135.0), ("front_left", 45.0)],
            "ring8": [(f"cam{k * 45:03d}", 45.0 * k) for k in range(8)]}.get(sname, [])
    el = np.radians(15.0)  # a ring's cameras are raised by 15 degrees
    for nm, az in ring:
        a = np.radians(az)
        names.append(nm)
        eyes.append(c + distance * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)]))
        ups.append([0, 0, 1])
    targets = [c] * len(names)
    if sname == "degenerate4":
        eye, look = _forearm_eye(c, distance)
        names.append("axial")
        eyes.append(eye)
        targets.append(look)
        ups.append([0, 0, 1])
    return Cameras.look_at(
        names, np.stack(eyes), np.stack(targets), up=np.asarray(ups, dtype=np.float64), size=(w, h), focal=f
    )
