"""Which sessions an archive holds, which are finished or invalid, and how the rest is grouped."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchtrack.errors import TorchtrackError

__all__ = ["BatchOptions", "find_sessions"]


@dataclass(frozen=True)
class BatchOptions:
    """The tracking settings every group runs with (picklable, sent to the workers).

    Attributes:
        config: the tracker settings (:class:`torchtrack.config.TrackerConfig`).
        config_source: where the config came from (recorded in run.json).
        device: torch device of the filter and the model.
        dtype: ``"float32"`` or ``"float64"``.
        frames: ``(start, end)`` frame range, end exclusive, or ``None`` for whole sessions.
        threads: torch CPU threads per worker.
        model: a URDF every session is tracked with instead of its own model (``None``: its own).
    """

    config: Any
    config_source: str = "defaults"
    device: str = "cpu"
    dtype: str = "float32"
    frames: tuple[int, int] | None = None
    threads: int = 1
    model: str | None = None


# ----------------------------------------------------------------------------------------
# finding sessions
# ----------------------------------------------------------------------------------------
def find_sessions(archive: str | os.PathLike, *, exclude: Sequence[str | os.PathLike] = ()) -> list[tuple[str, Path]]:
    """Every session under ``archive``: ``(relative path, folder)`` pairs sorted by relative path.

    A session is a folder holding ``session.toml``; its sub-folders are not searched. Hidden
    folders, ``*.partial`` folders and the folders in ``exclude`` (e.g. a results root inside
    the archive) are skipped; symbolic links to folders are followed once. When ``archive``
    is itself a session its relative path is its folder name.

    Raises:
        TorchtrackError: ``archive`` is not a folder.
    """
    archive = Path(os.path.abspath(archive))
    if not archive.is_dir():
        raise TorchtrackError(archive, "archive folder not found" if not archive.exists() else "not a folder")
    if (archive / "session.toml").is_file():
        return [(archive.name, archive)]
    skip = {os.path.realpath(p) for p in exclude}
    seen: set[str] = set()
    found: list[tuple[str, Path]] = []
    for here, dirs, files in os.walk(archive, followlinks=True):
        real = os.path.realpath(here)
        if real in seen or real in skip:
            dirs[:] = []
            continue
        seen.add(real)
        if "session.toml" in files and Path(here) != archive:
            found.append((Path(here).relative_to(archive).as_posix(), Path(here)))
            dirs[:] = []
            continue
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and not d.endswith(".partial"))
    return sorted(found)


# ----------------------------------------------------------------------------------------
# planning: which sessions are finished, which are invalid, how the rest is grouped
# ----------------------------------------------------------------------------------------
def _one_line(exc: BaseException) -> str:
    if isinstance(exc, TorchtrackError):
        return str(exc)
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _read_run(out: Path) -> dict | None:
    """``run.json`` of a finished result folder, or ``None`` when the results are not complete."""
    from torchtrack._files import read_json

    try:
        info = read_json(out / "run.json")
    except TorchtrackError:
        return None
    if not isinstance(info, dict) or not isinstance(info.get("frames"), list) or "timings" not in info:
        return None
    return info


def _plain(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def _mismatch(info: dict, options: BatchOptions, n_frames: int | None = None) -> str | None:
    """Why finished results do not answer this run's settings, or ``None`` when they do.

    ``n_frames``: the session's frame count, the end of the range when the run asks for no range.
    """
    from torchtrack.config import config_to_dict, result_settings

    want = result_settings(_plain(config_to_dict(options.config)))
    have = info.get("config")
    if not isinstance(have, dict):
        return "its run.json records no config"
    have = result_settings(have)
    for group in sorted(set(want) | set(have)):
        a, b = want.get(group, {}), have.get(group, {})
        a, b = (a if isinstance(a, dict) else {}), (b if isinstance(b, dict) else {})
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                return f"made with [{group}] {key} = {b.get(key)!r}, this run has {a.get(key)!r}"
    if info.get("dtype", options.dtype) != options.dtype:
        return f"made with dtype {info.get('dtype')}, this run has {options.dtype}"
    frames = [f.get("frame") for f in info["frames"] if isinstance(f, dict)]
    if frames:
        start, end = (0, n_frames) if options.frames is None else options.frames
        if frames[0] != start or (end is not None and frames[-1] + 1 != end):
            return f"made over frames {frames[0]}..{frames[-1] + 1}, this run asks for another range"
    return None


def _digest(*arrays: Any) -> str:
    import numpy as np

    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _group_key(session, frames: tuple[int, int] | None) -> tuple:
    """Sessions with equal keys may share the filter's batch dimension."""
    from torchtrack.pipeline import _model_key

    cams = session.cameras
    rig = _digest(cams.K.cpu(), cams.dist.cpu(), cams.R.cpu(), cams.t.cpu(), cams.sizes.cpu())
    length = session.n_frames if frames is None else 0  # with a frame range every valid session covers it
    return (
        _model_key(session), tuple(cams.names), rig, _digest(session.root_pose()), float(session.fps), length,
        bool(session.has_masks),
    )


@dataclass
class _Plan:
    sessions: list[tuple[str, Path, Path]]  # (relative path, session folder, result folder), sorted
    done: set[str]
    invalid: dict[str, str]
    groups: list[list[tuple[str, str, str]]]


def _plan(archive: Path, root: Path, options: BatchOptions, batch_size: int) -> _Plan:
    from torchtrack.io import open_session
    from torchtrack.io.outputs import check_output_folder
    from torchtrack.io.preflight import check_session

    found = find_sessions(archive, exclude=[root])
    if not found:
        raise TorchtrackError(archive, "no session (a folder holding session.toml) found")
    sessions, done, invalid, mismatched = [], set(), {}, []
    keyed: dict[tuple, list[tuple[str, str, str]]] = {}
    allow = options.config.model.allow_outside_meshes
    for rel, sdir in found:
        out = root / rel
        real_out, real_s = Path(os.path.realpath(out)), Path(os.path.realpath(sdir))
        if real_out == real_s or real_out.is_relative_to(real_s):
            raise TorchtrackError(out, f"the results of {sdir} would land inside the session folder")
        sessions.append((rel, sdir, out))
        info = _read_run(out)
        if info is not None:
            try:
                n_frames = open_session(sdir, allow_outside_meshes=allow).n_frames
            except Exception:  # noqa: BLE001 - a session gone bad since: its finished results stand
                n_frames = None
            problem = _mismatch(info, options, n_frames)
            if problem:
                mismatched.append((out, problem))
            done.add(rel)
            continue
        try:
            check_output_folder(out)
            session = open_session(sdir, allow_outside_meshes=allow)
            check_session(session)  # what track would refuse is invalid here, not failed later
            if options.frames is not None:
                start, end = options.frames
                if not (0 <= start < end <= session.n_frames):
                    raise TorchtrackError(sdir, f"frame range {start}..{end} is outside 0..{session.n_frames}")
            key = _group_key(session, options.frames)
        except Exception as exc:  # noqa: BLE001 - any bad session is reported, the others go on
            invalid[rel] = _one_line(exc)
            continue
        keyed.setdefault(key, []).append((rel, str(sdir), str(out)))
    if mismatched:
        out, problem = mismatched[0]
        more = f" (and {len(mismatched) - 1} more)" if len(mismatched) > 1 else ""
        raise TorchtrackError(
            out, f"finished results were {problem}{more}; use another --out or remove the old results"
        )
    groups = [members[i : i + batch_size] for members in keyed.values() for i in range(0, len(members), batch_size)]
    return _Plan(sessions, done, invalid, groups)
