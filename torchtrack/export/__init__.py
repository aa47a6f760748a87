"""Exports of a results folder to the formats of biomechanics and animation tools.

* ``markers.trc``: OpenSim marker file, every link origin and landmark, mm, y up
  (:mod:`torchtrack.export.trc`);
* ``coordinates.mot``: OpenSim motion file, joint angles in degrees (prismatic in metres)
  (:mod:`torchtrack.export.mot`);
* ``motion.c3d``: C3D, links as POINT data (mm, world z up), joints as ANALOG channels
  (``deg`` / ``m``) (:mod:`torchtrack.export.c3d`);
* ``motion.bvh``: BVH, the URDF's link tree, cm, y up (:mod:`torchtrack.export.bvh`).

Every file is written to a temporary name beside it and renamed into place.

Example:
    >>> paths = export_results("out/groove", formats=("trc", "bvh"))  # doctest: +SKIP
    >>> sorted(paths)  # doctest: +SKIP
    ['bvh', 'trc']
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from torchtrack._files import read_json
from torchtrack.errors import TorchtrackError
from torchtrack.export.bvh import UNIT_SCALE, euler_angles, write_bvh
from torchtrack.export.c3d import write_c3d
from torchtrack.export.mot import resolve_description, write_mot
from torchtrack.export.trc import Y_UP_FROM_Z_UP, sampling_rate, write_trc
from torchtrack.io.results import (
    LinkTable,
    continuous_quaternions,
    matrix_to_quaternion,
    read_joints_csv,
    read_links_csv,
)

__all__ = [
    "EXPORT_FORMATS",
    "EXPORT_NAMES",
    "UNIT_SCALE",
    "Y_UP_FROM_Z_UP",
    "export_results",
    "euler_angles",
    "resolve_description",
    "sampling_rate",
    "write_bvh",
    "write_c3d",
    "write_mot",
    "write_trc",
]

#: The formats :func:`export_results` writes.
EXPORT_FORMATS: tuple[str, ...] = ("trc", "mot", "c3d", "bvh")
#: The file each format is written to, in the output folder.
EXPORT_NAMES: dict[str, str] = {
    "trc": "markers.trc",
    "mot": "coordinates.mot",
    "c3d": "motion.c3d",
    "bvh": "motion.bvh",
}


def _run_session(results: Path):
    """The session named by ``run.json`` (``None`` when there is no ``run.json``)."""
    from torchtrack.io import open_session

    run_path = results / "run.json"
    if not run_path.is_file():
        return None
    info = read_json(run_path)
    session = info.get("session") if isinstance(info, dict) else None
    if session is None:
        return None
    if not isinstance(session, str):
        raise TorchtrackError(run_path, f"'session' must be a folder path, got {session!r}")
    if not Path(session).is_dir():
        raise TorchtrackError(run_path, f"the session {session!r} it names is not a folder (pass model=)")
    return open_session(session)


def _links_from_joints(path: Path, joints, model, root) -> LinkTable:
    """``links.csv`` computed by forward kinematics of ``joints.csv`` (float64)."""
    import torch

    from torchtrack.model import BodyModel

    if not isinstance(model, BodyModel):
        model = BodyModel(resolve_description(model), node_budget=4, dtype=torch.float64)
    model = model.to(dtype=torch.float64, device="cpu")
    if tuple(joints.names) != tuple(model.joint_names):
        raise TorchtrackError(path, "its joint columns are not the model's joints; links.csv is needed")
    root_t = None if root is None else torch.as_tensor(np.asarray(root), dtype=torch.float64)
    with torch.no_grad():
        T = model.link_poses(torch.from_numpy(joints.q), root_t).numpy()
    quats = continuous_quaternions(matrix_to_quaternion(T[..., :3, :3]))
    return LinkTable(joints.frames, joints.times, model.link_names, T[..., :3, 3].copy(), quats)


def export_results(
    results_dir: str | os.PathLike,
    formats: Sequence[str] = EXPORT_FORMATS,
    *,
    model=None,
    root=None,
    out_dir: str | os.PathLike | None = None,
) -> dict[str, Path]:
    """Export a results folder (``joints.csv``, ``links.csv``) to TRC, MOT, C3D and BVH.

    Args:
        results_dir: the results folder.
        formats: any of ``"trc"``, ``"mot"``, ``"c3d"``, ``"bvh"``.
        model: the subject model (``BodyModel``, ``UrdfDescription`` or URDF path); default:
            the model of the session named in ``run.json`` (its ``"session"`` entry).
        root: ``(4, 4)`` world pose of the root link, used only when ``links.csv`` is absent
            and link poses are computed from ``joints.csv`` (default: the session's
            ``root_pose()``, else identity).
        out_dir: where the files go (default: ``results_dir``); names are :data:`EXPORT_NAMES`.

    Returns:
        ``{format: path}`` of the files written.

    Raises:
        TorchtrackError: a missing or malformed results file, no model to be found, a
            results file that does not fit the model.
        ValueError: an unknown format.
    """
    results = Path(results_dir)
    formats = tuple(dict.fromkeys(f.lower() for f in formats))
    unknown = [f for f in formats if f not in EXPORT_FORMATS]
    if unknown:
        raise ValueError(f"unknown export format {unknown[0]!r}; choose from {', '.join(EXPORT_FORMATS)}")
    if not results.is_dir():
        raise TorchtrackError(results, "missing results folder" if not results.exists() else "not a folder")
    out = Path(out_dir) if out_dir is not None else results

    links_path, joints_path = results / "links.csv", results / "joints.csv"
    have_links = links_path.exists()
    joints = None
    if "mot" in formats or joints_path.exists() or not have_links:
        joints = read_joints_csv(joints_path)
    needs_model = bool({"mot", "c3d", "bvh"} & set(formats)) or not have_links
    try:
        session = _run_session(results)  # the frame rate, and the model when none is given
    except TorchtrackError:
        if model is None and needs_model:
            raise
        session = None
    fps = session.fps if session is not None else None
    if model is None and needs_model:
        if session is None:
            raise TorchtrackError(results, "no run.json naming the session, so no subject model; pass model=")
        model = session.urdf
    if links_path.exists():
        links = read_links_csv(links_path)
    else:
        if root is None and session is not None:
            root = session.root_pose().detach().cpu().numpy()
        links = _links_from_joints(joints_path, joints, model, root)
    if joints is not None and (joints.frames.shape != links.frames.shape or np.any(joints.frames != links.frames)):
        raise TorchtrackError(joints_path, "its frames differ from those of links.csv")

    written: dict[str, Path] = {}
    for f in formats:
        dest = out / EXPORT_NAMES[f]
        if f == "trc":
            written[f] = write_trc(dest, links, fps=fps)
        elif f == "mot":
            written[f] = write_mot(dest, joints, model)
        elif f == "c3d":
            written[f] = write_c3d(dest, links, joints, model=model, fps=fps)
        else:
            written[f] = write_bvh(dest, links, model, fps=fps)
    return written
