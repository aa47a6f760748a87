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
rotational coordinates only). Columns keep the ``joints.csv`` names and order.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from torchtrack.errors import TorchtrackError
from torchtrack.io.results import JointTable, atomic_write_text

__all__ = ["write_mot", "resolve_description", "joint_units"]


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


def write_mot(path: str | os.PathLike, joints: JointTable, model, *, name: str | None = None) -> Path:
    """Write ``joints`` as an OpenSim ``.mot`` file, degrees for rotations, atomically.

    Args:
        path: destination ``.mot`` file.
        joints: the ``joints.csv`` table, ``q: (T, D)`` radians / metres.
        model: the subject model (``BodyModel``, ``UrdfDescription`` or URDF path), which
            says which joints are prismatic.
        name: the first header line (default: the file's stem).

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
    title = (name or path.stem).replace("\n", " ")
    T, D = values.shape

    def lines():
        yield f"{title}\nversion=1\nnRows={T}\nnColumns={D + 1}\ninDegrees=yes\nendheader\n"
        yield "\t".join(("time", *joints.names)) + "\n"
        for i in range(T):
            row = [joints.times[i], *values[i]]
            if not all(math.isfinite(v) for v in row):
                raise TorchtrackError(path, f"frame {int(joints.frames[i])} holds a non-finite value")
            yield "\t".join(repr(float(v)) for v in row) + "\n"

    atomic_write_text(path, lines())
    return path
