"""Biovision hierarchy files (``.bvh``): the URDF's link tree with per-frame rotations.

The hierarchy is the URDF's: ``ROOT`` is the URDF root link, every other link is a
``JOINT`` named after the link (links without geometry too: the three links of a
3-dof shoulder are three BVH joints, one dof each), listed depth first with children in
URDF order; a link without children ends in an ``End Site`` at its own origin (offset 0).

Conventions:

* **axes**: BVH readers (Blender, MotionBuilder, Maya) expect y up. By default the root's
  world pose is rotated by :data:`~torchtrack.export.trc.Y_UP_FROM_Z_UP`,
  ``(x, y, z) -> (x, z, -y)``, as in the TRC export; below the root every offset and
  rotation is expressed in the parent link's URDF frame, so nothing else changes.
  ``y_up=False`` keeps the z-up world.
* **units**: centimetres by default (``units="cm"``; ``"m"`` and ``"mm"`` are accepted),
  for the root position, the offsets and prismatic translations.
* **offsets**: a joint's ``OFFSET`` is its URDF joint origin ``xyz`` (in the parent link's frame).
* **channels**: the root has ``Xposition Yposition Zposition`` then three rotations;
  every joint has three rotations; a link on a prismatic joint also has the three
  position channels, holding its actual translation in the parent frame (as Blender and
  bvhio read them: position channels replace the offset). Rotation channels are
  ``Yrotation Zrotation Xrotation`` by default (``order="YZX"``), intrinsic, in the listed
  order: ``R = Ry(a) Rz(b) Rx(c)``. With the y-up root this order has its singularity
  only where the subject lies face up or down (a ZXY root is singular standing upright).
  A revolute joint about a coordinate axis lists that axis first (``Zrotation Yrotation
  Xrotation`` for a joint about z): its rotation is then the first channel alone, and a
  free root's yaw joint turns through any angle without meeting a singularity.
* **rotations**: each joint's rotation is ``R_parent^T R_child`` from the ``links.csv``
  quaternions (it includes the URDF origin ``rpy``), decomposed in the channel order and
  unwrapped over time (no 360 degree jumps), in degrees.
* ``Frame Time`` is ``1 / fps``; the frames must be consecutive.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from torchtrack.errors import TorchtrackError
from torchtrack.export.c3d import check_consecutive
from torchtrack.export.mot import resolve_description
from torchtrack.export.trc import Y_UP_FROM_Z_UP, sampling_rate
from torchtrack.io.results import LinkTable, atomic_write_text, quaternion_to_matrix

__all__ = ["write_bvh", "euler_angles", "UNIT_SCALE"]

#: Metres to the BVH length unit.
UNIT_SCALE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


def euler_angles(R: np.ndarray, order: str = "YZX") -> np.ndarray:
    """Intrinsic Euler angles of rotations, continuous over time, in degrees.

    ``R = R_{order[0]}(a) @ R_{order[1]}(b) @ R_{order[2]}(c)``, as BVH rotation channels
    listed in ``order`` compose.

    Args:
        R: ``(T, 3, 3)`` rotation matrices over time.
        order: a permutation of ``"XYZ"``.

    Returns:
        ``(T, 3)`` angles ``(a, b, c)`` in degrees, unwrapped along time.

    >>> euler_angles(Rotation.from_euler("YZX", [[10, 20, 30]], degrees=True).as_matrix()).round(6).tolist()
    [[10.0, 20.0, 30.0]]
    """
    with warnings.catch_warnings():  # gimbal lock: scipy still returns a valid decomposition
        warnings.simplefilter("ignore", UserWarning)
        ang = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_euler(order.upper())
    return np.degrees(np.unwrap(ang.reshape(-1, 3), axis=0))


def _tree(desc):
    children: dict[str, list] = {n: [] for n in desc.link_names}
    for j in desc.joints:
        children[j.parent].append(j)
    return children


def _joint_order(joint, order: str) -> str:
    """The rotation channel order of a joint: ``order``, but for a revolute joint about a coordinate
    axis that axis first (then the others as in ``order``), so that its one rotation is the first
    channel and never meets the order's singularity (a yaw joint turning through 90 degrees would in
    the middle channel)."""
    if not joint.is_revolute:
        return order
    axis = np.abs(np.asarray(joint.axis, dtype=np.float64))
    if axis.max() < 0.999 * np.linalg.norm(axis):
        return order
    first = "XYZ"[int(np.argmax(axis))]
    return first + order.replace(first, "")


def write_bvh(
    path: str | os.PathLike,
    links: LinkTable,
    model,
    *,
    fps: float | None = None,
    units: str = "cm",
    order: str = "YZX",
    y_up: bool = True,
) -> Path:
    """Write ``links`` as a BVH animation of the model's link tree, atomically.

    Args:
        path: destination ``.bvh`` file.
        links: the ``links.csv`` table (every link of the model, consecutive frames).
        model: the subject model (``BodyModel``, ``UrdfDescription`` or URDF path).
        fps: the frame rate (default: from the time stamps); ``Frame Time = 1 / fps``.
        units: ``"cm"``, ``"m"`` or ``"mm"``.
        order: rotation channel order, a permutation of ``"XYZ"``: the root's, and every joint's but
            a revolute joint about a coordinate axis, which lists that axis first.
        y_up: rotate the root to the y-up frame (see the module notes).

    Returns:
        ``path``.

    Raises:
        TorchtrackError: a model link missing from ``links``, a link name with whitespace,
            frames not consecutive, a bad frame rate.
        ValueError: unknown ``units`` or ``order``.
    """
    path = Path(path)
    if units not in UNIT_SCALE:
        raise ValueError(f"units must be one of {sorted(UNIT_SCALE)}, got {units!r}")
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"order must be a permutation of 'XYZ', got {order!r}")
    scale = UNIT_SCALE[units]
    desc = resolve_description(model)
    check_consecutive(path, links.frames, "BVH")
    rate = sampling_rate(path, links.times, fps)
    index = {n: i for i, n in enumerate(links.link_names)}
    for n in desc.link_names:
        if n not in index:
            raise TorchtrackError(path, f"the results lack link {n!r} of the model {desc.path.name}")
        if not n or any(c.isspace() for c in n) or any(c in n for c in "{}"):
            raise TorchtrackError(path, f"link name {n!r} cannot be a BVH joint name (whitespace or braces)")
    children = _tree(desc)
    R = quaternion_to_matrix(links.quats)  # (T, L, 3, 3)
    p = links.positions
    rot_channels = [f"{a}rotation" for a in order]
    pos_channels = ["Xposition", "Yposition", "Zposition"]

    hierarchy: list[str] = ["HIERARCHY\n"]
    columns: list[np.ndarray] = []  # each (T, k), in hierarchy order

    # root
    root = desc.root_link
    r = index[root]
    A = Y_UP_FROM_Z_UP if y_up else np.eye(3)
    columns.append(p[:, r] @ A.T * scale)
    columns.append(euler_angles(A @ R[:, r], order))

    def fmt(v) -> str:
        return " ".join(repr(float(x)) for x in v)

    def emit(link: str, depth: int) -> None:
        pad = "  " * depth
        for joint in children[link]:
            c, k = joint.child, index[joint.child]
            i = index[link]
            offset = [float(f"{v * scale:.12g}") for v in joint.origin.xyz]  # 0.55 m -> 55.0 cm
            jorder = _joint_order(joint, order)
            chans = [f"{a}rotation" for a in jorder]
            R_rel = np.swapaxes(R[:, i], -1, -2) @ R[:, k]
            if joint.is_prismatic:
                chans = pos_channels + chans
                t_rel = np.einsum("tji,tj->ti", R[:, i], p[:, k] - p[:, i]) * scale
                columns.append(t_rel)
            columns.append(euler_angles(R_rel, jorder))
            hierarchy.append(f"{pad}JOINT {c}\n{pad}{{\n")
            hierarchy.append(f"{pad}  OFFSET {fmt(offset)}\n")
            hierarchy.append(f"{pad}  CHANNELS {len(chans)} {' '.join(chans)}\n")
            if children[c]:
                emit(c, depth + 1)
            else:
                hierarchy.append(f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET 0.0 0.0 0.0\n{pad}  }}\n")
            hierarchy.append(f"{pad}}}\n")

    hierarchy.append(f"ROOT {root}\n{{\n  OFFSET 0.0 0.0 0.0\n")
    hierarchy.append(f"  CHANNELS 6 {' '.join(pos_channels + rot_channels)}\n")
    if children[root]:
        emit(root, 1)
    else:
        hierarchy.append("  End Site\n  {\n    OFFSET 0.0 0.0 0.0\n  }\n")
    hierarchy.append("}\n")
    motion = np.concatenate(columns, axis=1)  # (T, channels)
    if not np.all(np.isfinite(motion)):
        raise TorchtrackError(path, "the link poses give non-finite channel values")

    def lines():
        yield from hierarchy
        yield f"MOTION\nFrames: {motion.shape[0]}\nFrame Time: {1.0 / rate!r}\n"
        for row in motion:
            yield fmt(row) + "\n"

    atomic_write_text(path, lines())
    return path
