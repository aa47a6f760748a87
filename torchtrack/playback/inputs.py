"""A result folder checked against its session: :func:`load_playback`."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from torchtrack._files import read_json
from torchtrack.errors import TorchtrackError

__all__ = ["PlaybackInputs", "load_playback", "landmark_links"]


@dataclass(frozen=True, eq=False)
class PlaybackInputs:
    """A result folder checked against its session.

    Attributes:
        session: the :class:`~torchtrack.io.Session`.
        result: the result folder.
        run: ``run.json`` as a dict.
        joints: ``joints.csv`` (T frames).
        links: ``links.csv`` (the same T frames).
        frame_info: ``run.json``'s per-frame entries by frame number.
        config: the :class:`~torchtrack.config.TrackerConfig` the result was tracked with.
        dtype: ``"float32"`` or ``"float64"``, as tracked.
    """

    session: Any
    result: Path
    run: dict
    joints: Any
    links: Any
    frame_info: dict[int, dict]
    config: Any
    dtype: str

    @property
    def frames(self) -> np.ndarray:
        """``(T,)`` frame numbers of the result."""
        return self.joints.frames

    def row(self, frame: int) -> int:
        """Row of ``frame`` in ``joints.csv`` / ``links.csv``."""
        i = int(np.searchsorted(self.joints.frames, frame))
        if i >= len(self.joints.frames) or self.joints.frames[i] != frame:
            raise TorchtrackError(self.result / "joints.csv", f"holds no frame {frame}")
        return i


def load_playback(session_dir: str | os.PathLike, result_dir: str | os.PathLike) -> PlaybackInputs:
    """Open a session and a result folder of it, and check that they belong together.

    Raises:
        TorchtrackError: a missing or malformed result file; joint or link names of the
            result that are not the session model's; frames beyond the session's.
    """
    from torchtrack.config import TrackerConfig, config_from_dict
    from torchtrack.io import open_session, read_joints_csv, read_links_csv

    result = Path(result_dir)
    if not result.is_dir():
        raise TorchtrackError(result, "missing result folder" if not result.exists() else "not a folder")
    run_path = result / "run.json"
    if not run_path.is_file():
        raise TorchtrackError(run_path, "missing: not a finished result folder of 'torchtrack track'")
    run = read_json(run_path)
    if not isinstance(run, dict) or not isinstance(run.get("frames"), list):
        raise TorchtrackError(run_path, "no per-frame 'frames' list: not a result of 'torchtrack track'")
    session = open_session(session_dir)
    joints = read_joints_csv(result / "joints.csv")
    if tuple(joints.names) != tuple(session.joint_names):
        extra = [n for n in joints.names if n not in session.joint_names]
        lacking = [n for n in session.joint_names if n not in joints.names]
        if extra:
            why = f"joint {extra[0]!r} is not a joint of the model {session.urdf_path.name}"
        elif lacking:
            why = f"it lacks joint {lacking[0]!r} of the model {session.urdf_path.name}"
        else:
            why = f"its joint columns are not in the order of the model {session.urdf_path.name}"
        raise TorchtrackError(result / "joints.csv", f"not a result of this session: {why}")
    if joints.frames[-1] >= session.n_frames:
        raise TorchtrackError(
            result / "joints.csv",
            f"frame {joints.frames[-1]} is beyond the session's last frame {session.n_frames - 1}",
        )
    links = read_links_csv(result / "links.csv")
    lacking = [n for n in session.link_names if n not in links.link_names]
    if lacking:
        raise TorchtrackError(result / "links.csv", f"not a result of this session: it lacks link {lacking[0]!r}")
    if not np.array_equal(links.frames, joints.frames):
        raise TorchtrackError(result / "links.csv", "its frames differ from those of joints.csv")
    frame_info: dict[int, dict] = {}
    for entry in run["frames"]:
        if isinstance(entry, dict) and isinstance(entry.get("frame"), int):
            frame_info[int(entry["frame"])] = entry
    cfg = run.get("config")
    config = config_from_dict(cfg, source=run_path) if isinstance(cfg, dict) else TrackerConfig()
    dtype = run.get("dtype") if run.get("dtype") in ("float32", "float64") else "float32"
    return PlaybackInputs(session, result, run, joints, links, frame_info, config, dtype)


def landmark_links(description) -> tuple[str, ...]:
    """The model's landmark links (:attr:`~torchtrack.model.urdf.UrdfDescription.landmark_links`).

    Args:
        description: a :class:`~torchtrack.model.urdf.UrdfDescription` (``session.urdf``).
    """
    return description.landmark_links
