"""``torchtrack eval``: errors of a result folder against the session's ground truth."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from torchtrack._files import read_json
from torchtrack.errors import TorchtrackError

__all__ = ["LinkError", "JointError", "Evaluation", "evaluate", "format_evaluation"]


@dataclass(frozen=True)
class LinkError:
    """Position error of one link over the frames both tables share, millimetres."""

    link: str
    mean_mm: float
    std_mm: float
    max_mm: float
    rms_mm: float


@dataclass(frozen=True)
class JointError:
    """Absolute error of one joint: degrees for a rotation, millimetres for a prismatic joint (``unit``
    says which; the field names keep ``deg``)."""

    joint: str
    mean_deg: float
    std_deg: float
    max_deg: float
    rms_deg: float
    unit: str = "deg"


@dataclass(frozen=True)
class Evaluation:
    session: str
    results: str
    frames: int
    links: list[LinkError]
    joints: list[JointError]

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    def link(self, name: str) -> LinkError:
        for e in self.links:
            if e.link == name:
                return e
        raise KeyError(name)


def _stats(err: np.ndarray) -> tuple[float, float, float, float]:
    return float(err.mean()), float(err.std()), float(err.max()), float(math.sqrt((err**2).mean()))


def _session_and_ground_truth(session_dir: Path, results_dir: Path):
    """The opened session and its ground truth, after checking that ``results_dir`` is a finished result.

    The ground truth is read through the session (:meth:`~torchtrack.io.Session.ground_truth`): its
    files must lie inside the session folder and its frames within the session's frames.
    """
    from torchtrack.io import open_session

    if not results_dir.is_dir():
        raise TorchtrackError(results_dir, "result folder not found" if not results_dir.exists() else "not a folder")
    run_path = results_dir / "run.json"
    if not run_path.is_file():
        raise TorchtrackError(run_path, "missing: not a finished torchtrack result folder (run.json marks one)")
    for name in ("links.csv", "joints.csv"):
        if not (results_dir / name).is_file():
            raise TorchtrackError(results_dir / name, "missing: not a finished torchtrack result folder")
    allow = False
    info = read_json(run_path)
    try:
        allow = bool(info["config"]["model"]["allow_outside_meshes"])
    except (KeyError, TypeError):
        pass  # an older or foreign run.json: meshes stay confined
    gt_dir = session_dir / "ground_truth"
    if not (gt_dir / "links.csv").is_file():
        raise TorchtrackError(gt_dir / "links.csv", "the session has no ground truth to evaluate against")
    session = open_session(session_dir, allow_outside_meshes=allow)
    gt = session.ground_truth()
    if gt is None or gt.links is None:
        raise TorchtrackError(gt_dir / "links.csv", "the session has no ground truth to evaluate against")
    return session, gt


def evaluate(session_dir: str | Path, results_dir: str | Path, frames: np.ndarray | None = None) -> Evaluation:
    """Compare ``results_dir``'s joints.csv and links.csv with ``session_dir/ground_truth``.

    Args:
        session_dir: the session folder (must have ground_truth/).
        results_dir: a folder written by ``torchtrack track`` (complete: it holds ``run.json``).
        frames: restrict to these frame numbers (default: all frames present in both).

    Raises:
        TorchtrackError: no ``run.json`` in ``results_dir``, a session that does not validate, ground
            truth or results outside the session (a link leading out, frames past its end), no frame in
            common.
    """
    from torchtrack.io import read_joints_csv, read_links_csv

    session_dir, results_dir = Path(session_dir), Path(results_dir)
    session, gt = _session_and_ground_truth(session_dir, results_dir)
    gt_l, gt_j = gt.links, gt.joints
    last = session.n_frames - 1
    est_l = read_links_csv(results_dir / "links.csv", max_frame=last)
    common = np.intersect1d(np.asarray(gt_l.frames), np.asarray(est_l.frames))
    if frames is not None:
        common = np.intersect1d(common, np.asarray(frames))
    if len(common) == 0:
        raise TorchtrackError(results_dir / "links.csv", "no frame in common with the ground truth")
    gi = np.searchsorted(np.asarray(gt_l.frames), common)
    ei = np.searchsorted(np.asarray(est_l.frames), common)
    links = []
    for name in est_l.link_names:
        if name not in gt_l.link_names:
            continue
        a = np.asarray(gt_l.positions)[gi, gt_l.link_names.index(name)]
        b = np.asarray(est_l.positions)[ei, est_l.link_names.index(name)]
        links.append(LinkError(name, *_stats(np.linalg.norm(a - b, axis=-1) * 1000.0)))
    joints = []
    if gt_j is not None:
        est_j = read_joints_csv(results_dir / "joints.csv", max_frame=last)
        common_j = np.intersect1d(np.intersect1d(common, np.asarray(gt_j.frames)), np.asarray(est_j.frames))
        gi = np.searchsorted(np.asarray(gt_j.frames), common_j)
        ei = np.searchsorted(np.asarray(est_j.frames), common_j)
        prismatic = {j.name for j in session.urdf.joints if j.is_prismatic}
        for name in est_j.names:
            if name not in gt_j.names:
                continue
            a = np.asarray(gt_j.q)[gi, list(gt_j.names).index(name)]
            b = np.asarray(est_j.q)[ei, list(est_j.names).index(name)]
            if name in prismatic:
                joints.append(JointError(name, *_stats(1000.0 * np.abs(a - b)), unit="mm"))
                continue
            d = np.angle(np.exp(1j * (a - b)))  # wrapped: continuous joints near +-pi
            joints.append(JointError(name, *_stats(np.degrees(np.abs(d)))))
    return Evaluation(str(session_dir), str(results_dir), int(len(common)), links, joints)


def format_evaluation(ev: Evaluation) -> str:
    """A readable table of the evaluation."""
    lines = [f"{ev.frames} frames: {ev.results} against {ev.session}/ground_truth", ""]
    w = max([4] + [len(e.link) for e in ev.links] + [len(e.joint) for e in ev.joints])
    lines.append(f"{'link':<{w}}  {'mean mm':>8} {'std mm':>8} {'max mm':>8} {'rms mm':>8}")
    for e in ev.links:
        lines.append(f"{e.link:<{w}}  {e.mean_mm:8.2f} {e.std_mm:8.2f} {e.max_mm:8.2f} {e.rms_mm:8.2f}")
    if ev.joints:
        lines.append("")
        lines.append(f"{'joint':<{w}}  {'mean':>8} {'std':>8} {'max':>8} {'rms':>8}")
        for e in ev.joints:
            stats = f"{e.mean_deg:8.2f} {e.std_deg:8.2f} {e.max_deg:8.2f} {e.rms_deg:8.2f}"
            lines.append(f"{e.joint:<{w}}  {stats}  {e.unit}")
    return "\n".join(lines)
