"""OpenSim motion files (``.mot``, the Storage format): joint values over time.

Layout, as OpenSim's ``Storage`` and ``STOFileAdapter`` read it::

    <name>
    version=1
    nRows=<T>
    nColumns=<1 + D>
    inDegrees=yes
    endheader
    time<TAB><joint 1><TAB>...
    <t><TAB><value><TAB>...

``nColumns`` counts the ``time`` column. Rotational joints (``revolute``, ``continuous``)
are written in degrees, prismatic joints in metres (OpenSim's ``inDegrees=yes`` applies to
rotational coordinates only). Columns keep the ``joints.csv`` order.

**Column names.** A joint with an equivalent coordinate in OpenSim's full-body gait models
(Rajagopal et al. 2016 and the models derived from it: OpenCap's, Pose2Sim's) takes that
coordinate's name and sign convention (:data:`OPENSIM_COORDINATES`); the others keep their
``joints.csv`` names. The equivalents are joints of the same anatomical rotation in the same
place of the same chain order (the hip's flexion, adduction, rotation; the shoulder's flexion
and adduction after it): ``*_hip_flex`` -> ``hip_flexion_*``, ``*_hip_abd`` -> ``hip_adduction_*``
(sign flipped), ``*_hip_rot`` -> ``hip_rotation_*`` (internal positive), ``*_knee`` ->
``knee_angle_*`` (flexion positive, as in Rajagopal's model), ``*_ankle`` -> ``ankle_angle_*``
(dorsiflexion positive), ``lumbar_flex`` -> ``lumbar_extension`` (sign flipped),
``*_shoulder_flex`` -> ``arm_flex_*``, ``*_shoulder_abd`` -> ``arm_add_*`` (sign flipped),
``*_elbow`` -> ``elbow_flex_*``. The free root keeps its own names: OpenSim's pelvis coordinates
are Euler angles in another order about y-up axes, so no column of ours equals one of theirs;
nor do the lumbar bending and rotation, the shoulder's axial rotation, pronation and the neck,
whose OpenSim sign conventions differ between models. ``opensim_names=False`` keeps every name.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from torchtrack.errors import TorchtrackError
from torchtrack.io.results import JointTable, atomic_write_text

__all__ = ["write_mot", "resolve_description", "joint_units", "OPENSIM_COORDINATES", "opensim_columns"]

#: joints.csv name -> (OpenSim coordinate name, sign of ours in theirs); see the module notes.
OPENSIM_COORDINATES: dict[str, tuple[str, float]] = {
    "lumbar_flex": ("lumbar_extension", -1.0),
    **{f"{s}_{ours}": (f"{theirs}_{s}", sign) for s in "rl" for ours, theirs, sign in (
        ("hip_flex", "hip_flexion", 1.0), ("hip_abd", "hip_adduction", -1.0), ("hip_rot", "hip_rotation", 1.0),
        ("knee", "knee_angle", 1.0), ("ankle", "ankle_angle", 1.0), ("shoulder_flex", "arm_flex", 1.0),
        ("shoulder_abd", "arm_add", -1.0), ("elbow", "elbow_flex", 1.0))},
}  # fmt: skip


def opensim_columns(names) -> tuple[tuple[str, ...], np.ndarray]:
    """The MOT column names of joints ``names`` and the sign each column's values take
    (:data:`OPENSIM_COORDINATES`); a name that would repeat another keeps the joints.csv name."""
    out, signs = [], []
    taken = set(names)
    for n in names:
        theirs, sign = OPENSIM_COORDINATES.get(n, (n, 1.0))
        if theirs != n and theirs in taken:
            theirs, sign = n, 1.0
        taken.add(theirs)
        out.append(theirs)
        signs.append(sign)
    return tuple(out), np.asarray(signs, dtype=np.float64)


def resolve_description(model):
    """The :class:`~torchtrack.model.urdf.UrdfDescription` of ``model``.

    Args:
        model: a :class:`~torchtrack.model.BodyModel`, a ``UrdfDescription`` or a URDF path.

    Raises:
        ModelError: the URDF cannot be read.
    """
    from torchtrack.model import BodyModel, UrdfDescription, read_urdf

    if isinstance(model, BodyModel):
        return model.description
    if isinstance(model, UrdfDescription):
        return model
    if isinstance(model, (str, os.PathLike)):
        return read_urdf(model)
    raise TypeError(f"model must be a BodyModel, a UrdfDescription or a URDF path, got {type(model).__name__}")


def joint_units(path: str | os.PathLike, names, model) -> tuple[bool, ...]:
    """Whether each named joint is rotational (``True``) or prismatic (``False``).

    Raises:
        TorchtrackError: a name that is not a non-fixed joint of the model.
    """
    desc = resolve_description(model)
    kinds = {j.name: j.is_revolute for j in desc.joints if not j.is_fixed}
    out = []
    for n in names:
        if n not in kinds:
            raise TorchtrackError(path, f"joint {n!r} is not a moving joint of the model {desc.path.name}")
        out.append(kinds[n])
    return tuple(out)


def write_mot(path: str | os.PathLike, joints: JointTable, model, *, name: str | None = None,
              opensim_names: bool = True) -> Path:
    """Write ``joints`` as an OpenSim ``.mot`` file, degrees for rotations, atomically.

    Args:
        path: destination ``.mot`` file.
        joints: the ``joints.csv`` table, ``q: (T, D)`` radians / metres.
        model: the subject model (``BodyModel``, ``UrdfDescription`` or URDF path), which
            says which joints are prismatic.
        name: the first header line (default: the file's stem).
        opensim_names: name (and sign) the columns of joints with an OpenSim equivalent as OpenSim's
            gait models do (see the module notes); False keeps the joints.csv names.

    Returns:
        ``path``.

    Raises:
        TorchtrackError: a joint the model lacks, a column name with whitespace.
    """
    path = Path(path)
    rotational = np.asarray(joint_units(path, joints.names, model), dtype=bool)
    for n in joints.names:
        if not n or any(c.isspace() for c in n):
            raise TorchtrackError(path, f"joint name {n!r} holds whitespace; a .mot column name cannot")
    values = np.where(rotational[None, :], np.degrees(joints.q), joints.q)
    columns = tuple(joints.names)
    if opensim_names:
        columns, signs = opensim_columns(columns)
        values = values * signs[None, :]
    title = (name or path.stem).replace("\n", " ")
    T, D = values.shape

    def lines():
        yield f"{title}\nversion=1\nnRows={T}\nnColumns={D + 1}\ninDegrees=yes\nendheader\n"
        yield "\t".join(("time", *columns)) + "\n"
        for i in range(T):
            row = [joints.times[i], *values[i]]
            if not all(math.isfinite(v) for v in row):
                raise TorchtrackError(path, f"frame {int(joints.frames[i])} holds a non-finite value")
            yield "\t".join(repr(float(v)) for v in row) + "\n"

    atomic_write_text(path, lines())
    return path
