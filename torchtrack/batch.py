"""``torchtrack batch``: track every session of an archive, resumably.

Every folder under ``ARCHIVE`` that holds a ``session.toml`` is a session (nested folders
are fine; a session's own sub-folders are not searched, nor hidden folders or the
``*.partial`` folders a session writer leaves while it works). The results of
``ARCHIVE/a/b`` go to ``ROOT/a/b``; ``ROOT/summary.csv`` gets one row per session.

Sessions that share a subject model (its digest), a camera rig (frame sizes included), a
model root pose, a frame rate and a frame count are tracked together, in the filter's
batch dimension, in groups of at most ``--batch-size``. Groups are formed from the sorted
session list alone, never from ``--workers``, so the results do not depend on how many
workers ran them. Groups run in the calling process (``--workers 1``), in local worker
processes (``--workers N``) or as Ray tasks (``--ray ADDRESS`` or ``--ray local``).

Resuming: a session whose result folder holds ``run.json`` (written last, atomically) is
finished and is not tracked again; any other session is (re)tracked from scratch, its
stale temporary files, TensorBoard logs and ``eval.json`` removed first. Every summary row
is built from the files of the result folder (``run.json``, then ``eval.json``), so a row
reads the same whether the session was tracked by this run or by an earlier, interrupted
one. Finished results made with another config, dtype or frame range are an error, not
silently mixed in.

Statuses in ``summary.csv``:

* ``done``: results are complete (tracked by this run or an earlier one);
* ``invalid``: the session fails validation (:func:`torchtrack.io.open_session`) or the
  frame range does not fit it; nothing was tracked;
* ``failed``: tracking raised (alone, after its group failed); no results were kept.

A session that is not ``done`` is tried again by the next run over the same ``ROOT``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchtrack.errors import TorchtrackError

__all__ = [
    "SUMMARY_COLUMNS",
    "BatchOptions",
    "add_arguments",
    "find_sessions",
    "format_summary",
    "run_batch",
    "run_from_args",
    "track_group",
]

#: Columns of ``summary.csv``, in order.
SUMMARY_COLUMNS: tuple[str, ...] = (
    "session",  # path relative to the archive (POSIX separators)
    "status",  # done, invalid or failed
    "frames",  # frames in the results
    "tracked",  # frames whose state update used image evidence
    "predicted",  # frames carried by prediction alone
    "lost",  # frames the filter reported lost
    "time_s",  # the session's share of its group's set-up + tracking time
    "session_frames_per_s",  # frames / time_s
    "landmark_mean_mm",  # mean position error of the landmark links (all links when the model has none)
    "landmark_max_mm",  # largest position error of those links
    "joint_mean_deg",  # mean absolute joint error
    "joint_max_deg",  # largest absolute joint error
    "error",  # one-line reason for invalid or failed; evaluation problems of a done session
)

_LOCK_NAME = ".batch.lock"
_DTYPES = ("float32", "float64")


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


# ----------------------------------------------------------------------------------------
# the work of one group (runs in a worker)
# ----------------------------------------------------------------------------------------
def _clear_unfinished(out: Path) -> None:
    """Remove what an interrupted run may have left in a result folder without ``run.json``."""
    import shutil

    if not out.is_dir():
        return
    for p in out.iterdir():
        if p.name.startswith(".") and p.name.endswith(".tmp") and p.is_file():
            p.unlink(missing_ok=True)  # atomic_target's temporaries: never a final name
    (out / "eval.json").unlink(missing_ok=True)
    if (out / "tb").is_dir():
        shutil.rmtree(out / "tb", ignore_errors=True)


def _track(members: Sequence[tuple[str, str, str]], options: BatchOptions) -> str | None:
    import torch

    from torchtrack.pipeline import track_sessions

    try:
        track_sessions(
            [s for _, s, _ in members], [o for _, _, o in members], options.config, overwrite=True,
            device=options.device, dtype=getattr(torch, options.dtype), frames=options.frames,
            config_source=options.config_source, model=options.model,
        )
    except Exception as exc:  # noqa: BLE001 - reported per session; the caller decides on retries
        from torchtrack.limits import memory_error_message

        return memory_error_message(exc) or _one_line(exc)
    return None


def _write_evaluation(session_dir: str, out: str) -> None:
    from torchtrack.evaluate import evaluate
    from torchtrack.io.results import atomic_write_text

    if not (Path(session_dir) / "ground_truth" / "links.csv").is_file():
        return
    try:
        ev = evaluate(session_dir, out)
    except TorchtrackError:
        return  # the summary reports it when it builds the row
    atomic_write_text(Path(out) / "eval.json", ev.to_json())


def track_group(members: Sequence[tuple[str, str, str]], options: BatchOptions) -> list[tuple[str, str | None]]:
    """Track one group of compatible sessions and evaluate them against their ground truth.

    When the group fails, its sessions that got no results are tracked again one by one, so
    one bad session does not cost its batch-mates their results.

    Args:
        members: ``(relative path, session folder, result folder)`` of each session.
        options: the tracking settings.

    Returns:
        ``(relative path, error)`` per session; the error is ``None`` for finished sessions.
    """
    errors: dict[str, str | None] = dict.fromkeys((rel for rel, _, _ in members), None)
    members = [m for m in members if _read_run(Path(m[2])) is None]  # a retry after a lost worker: keep what it wrote
    if not members:
        return list(errors.items())
    for _, _, out in members:
        _clear_unfinished(Path(out))
    problem = _track(members, options)
    if problem is not None:
        if len(members) == 1:
            errors[members[0][0]] = problem
        else:
            for m in members:
                if _read_run(Path(m[2])) is not None:
                    continue  # written before the group failed
                _clear_unfinished(Path(m[2]))
                errors[m[0]] = _track([m], options)
    for rel, sdir, out in members:
        if errors[rel] is None:
            _write_evaluation(sdir, out)
    return list(errors.items())


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:  # the batch was killed: stop rather than write into a resumed run
            os._exit(1)


def _worker_init(threads: int, parent: int) -> None:
    import threading

    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(threads)
    import torch

    torch.set_num_threads(threads)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="watch-parent").start()
    from torchtrack.limits import apply_from

    apply_from(None)  # --max-memory, passed on in the environment: each worker on its own


def _ray_track_group(members: list[tuple[str, str, str]], options: BatchOptions) -> list[tuple[str, str | None]]:
    import torch

    torch.set_num_threads(options.threads)
    return track_group(members, options)


# ----------------------------------------------------------------------------------------
# where the groups run
# ----------------------------------------------------------------------------------------
class _Inline:
    """Groups run one after the other in this process."""

    limit = 1

    def __init__(self, options: BatchOptions) -> None:
        import torch

        torch.set_num_threads(options.threads)
        self.options, self.queue = options, []

    def submit(self, tag: int, members: list) -> None:
        self.queue.append((tag, members))

    def wait(self) -> Iterator[tuple[int, Any, BaseException | None]]:
        tag, members = self.queue.pop(0)
        yield tag, track_group(members, self.options), None

    def close(self) -> None:
        pass


class _Processes:
    """Groups run in local worker processes (spawned: no state shared with this one)."""

    def __init__(self, options: BatchOptions, workers: int) -> None:
        self.options, self.limit, self.pool, self.futures = options, workers, None, {}

    def _pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        if self.pool is None:
            self.pool = ProcessPoolExecutor(
                max_workers=self.limit, mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init, initargs=(self.options.threads, os.getpid()),
            )
        return self.pool

    def submit(self, tag: int, members: list) -> None:
        self.futures[self._pool().submit(track_group, members, self.options)] = tag

    def wait(self) -> Iterator[tuple[int, Any, BaseException | None]]:
        from concurrent.futures import FIRST_COMPLETED
        from concurrent.futures import wait as wait_futures
        from concurrent.futures.process import BrokenProcessPool

        finished, _ = wait_futures(list(self.futures), return_when=FIRST_COMPLETED)
        broken = False
        for fut in finished:
            tag = self.futures.pop(fut)
            exc = fut.exception()
            broken = broken or isinstance(exc, BrokenProcessPool)
            yield tag, None if exc else fut.result(), exc
        if broken:  # a worker died: every task in flight is lost with the pool; a fresh pool takes the rest
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """Groups run as Ray tasks, each reserving ``threads`` CPUs (and a GPU on a CUDA device)."""

    def __init__(self, options: BatchOptions, address: str, workers: int | None) -> None:
        try:
            import ray
        except ImportError:
            raise TorchtrackError(None, "--ray needs Ray, not installed here: pip install 'torchtrack[ray]'") from None
        import logging

        self.ray, self.options = ray, options
        try:
            if address == "local":
                cpus = (workers or os.cpu_count() or 1) * options.threads
                ray.init(address="local", num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING)
            else:
                ray.init(address=address, logging_level=logging.WARNING)
        except Exception as exc:  # noqa: BLE001 - a bad address or an unreachable cluster: one line
            raise TorchtrackError(None, f"cannot start or reach Ray at {address!r}: {_one_line(exc)}") from None
        gpus = 1 if options.device.startswith("cuda") else 0
        self.task = ray.remote(_ray_track_group).options(num_cpus=options.threads, num_gpus=gpus, max_retries=1)
        self.limit = workers if address != "local" and workers else 1 << 30  # Ray schedules by resources
        self.refs: dict[Any, int] = {}

    def submit(self, tag: int, members: list) -> None:
        self.refs[self.task.remote(members, self.options)] = tag

    def wait(self) -> Iterator[tuple[int, Any, BaseException | None]]:
        ready, _ = self.ray.wait(list(self.refs), num_returns=1)
        for ref in ready:
            tag = self.refs.pop(ref)
            try:
                yield tag, self.ray.get(ref), None
            except Exception as exc:  # noqa: BLE001 - a crashed worker or a lost node
                yield tag, None, exc

    def close(self) -> None:
        self.ray.shutdown()


def _run_groups(groups: list[list], backend, echo_result: Callable[[list], None]) -> dict[str, str | None]:
    """Run every group on ``backend``; a group lost with its worker is split and tried again."""
    outcome: dict[str, str | None] = {}
    queue = [(g, 0) for g in groups]  # (members, attempts lost with a worker so far)
    tasks: dict[int, tuple[list, int]] = {}
    tag = 0
    while queue or tasks:
        while queue and len(tasks) < backend.limit:
            members, attempts = queue.pop(0)
            tasks[tag] = (members, attempts)
            backend.submit(tag, members)
            tag += 1
        for t, result, exc in backend.wait():
            members, attempts = tasks.pop(t)
            if exc is None:
                outcome.update(result)
                echo_result(result)
            elif len(members) > 1:
                queue.extend(([m], attempts) for m in members)
            elif attempts < 1:
                queue.append((members, attempts + 1))
            else:
                result = [(members[0][0], f"the worker running it died ({_one_line(exc)})")]
                outcome.update(result)
                echo_result(result)
    return outcome


# ----------------------------------------------------------------------------------------
# the summary
# ----------------------------------------------------------------------------------------
def _landmarks(session_dir: Path) -> list[str] | None:
    """Links without geometry on fixed joints (a fingertip, the chin), or ``None`` when unknown."""
    from torchtrack._files import read_toml
    from torchtrack.model import read_urdf

    try:
        urdf_rel = read_toml(session_dir / "session.toml")["model"]["urdf"]
        urdf = read_urdf(session_dir / urdf_rel, root=os.path.realpath(session_dir), allow_outside=True)
    except Exception:  # noqa: BLE001 - the summary then averages over every link
        return None
    return list(urdf.landmark_links) or None


def _accuracy(session_dir: Path, out: Path) -> tuple[dict[str, float | None], str | None]:
    blank: dict[str, float | None] = dict.fromkeys(
        ("landmark_mean_mm", "landmark_max_mm", "joint_mean_deg", "joint_max_deg"), None
    )
    if not (session_dir / "ground_truth" / "links.csv").is_file():
        return blank, None
    try:
        ev = json.loads((out / "eval.json").read_text(encoding="utf-8"))
        links, joints = ev["links"], ev["joints"]
    except (OSError, ValueError, KeyError, TypeError):
        from dataclasses import asdict

        from torchtrack.evaluate import evaluate
        from torchtrack.io.results import atomic_write_text

        try:
            evaluation = evaluate(session_dir, out)
        except TorchtrackError as exc:
            return blank, f"evaluation failed: {exc}"
        atomic_write_text(out / "eval.json", evaluation.to_json())
        links, joints = [asdict(e) for e in evaluation.links], [asdict(e) for e in evaluation.joints]
    wanted = _landmarks(session_dir)
    chosen = [e for e in links if wanted is None or e["link"] in wanted] or links
    acc = dict(blank)
    if chosen:
        acc["landmark_mean_mm"] = sum(e["mean_mm"] for e in chosen) / len(chosen)
        acc["landmark_max_mm"] = max(e["max_mm"] for e in chosen)
    if joints:
        acc["joint_mean_deg"] = sum(e["mean_deg"] for e in joints) / len(joints)
        acc["joint_max_deg"] = max(e["max_deg"] for e in joints)
    return acc, None


def _row(rel: str, session_dir: Path, out: Path, status: str, error: str | None) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(SUMMARY_COLUMNS)
    row.update(session=rel, status=status, error=error)
    if status != "done":
        return row
    info = _read_run(out) or {}
    frames = info.get("frames", [])
    row["frames"] = len(frames)
    for key in ("tracked", "predicted", "lost"):
        row[key] = sum(1 for f in frames if isinstance(f, dict) and f.get("status") == key)
    t = info.get("timings", {})
    wall = (t.get("setup_s") or 0.0) + (t.get("tracking_s") or 0.0)
    row["time_s"] = wall / max(int(info.get("batch_size") or 1), 1)
    row["session_frames_per_s"] = len(frames) / row["time_s"] if row["time_s"] > 0 else None
    acc, problem = _accuracy(session_dir, out)
    row.update(acc)
    row["error"] = problem
    return row


_FORMATS = {"time_s": "{:.3f}", "session_frames_per_s": "{:.2f}"}


def _cell(key: str, value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if not math.isfinite(value):
            return ""
        return _FORMATS.get(key, "{:.3f}").format(value)
    return str(value)


def _write_summary(path: Path, rows: list[dict[str, Any]]) -> None:
    import csv
    import io

    from torchtrack.io.results import atomic_write_text

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(SUMMARY_COLUMNS)
    for row in rows:
        writer.writerow([_cell(k, row[k]) for k in SUMMARY_COLUMNS])
    atomic_write_text(path, buf.getvalue())


def format_summary(rows: Sequence[dict[str, Any]], width: int = 60) -> str:
    """A short table of summary rows: status, frame counts, speed, landmark error, error message."""
    head = ("session", "status", "frames", "t/p/l", "time_s", "sfps", "lm_mm", "error")
    body = []
    for r in rows:
        tpl = "" if r["frames"] is None else f"{r['tracked']}/{r['predicted']}/{r['lost']}"
        err = r["error"] or ""
        body.append((
            r["session"], r["status"], _cell("frames", r["frames"]), tpl, _cell("time_s", r["time_s"]),
            _cell("session_frames_per_s", r["session_frames_per_s"]), _cell("lm", r["landmark_mean_mm"]),
            err if len(err) <= width else err[: width - 3] + "...",
        ))
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() for line in [head, *body]]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------
# the batch
# ----------------------------------------------------------------------------------------
def _lock(root: Path):
    """An exclusive lock on ``root``: two batches never write one results root at once.

    The kernel drops the lock when its holder dies, even by ``kill -9``: it is never stale.
    """
    f = open(root / _LOCK_NAME, "a+b")  # noqa: SIM115 - held until the batch ends
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return f
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise TorchtrackError(root, "another torchtrack batch is writing this results folder") from None
    return f


def run_batch(
    archive: str | os.PathLike,
    root: str | os.PathLike,
    config=None,
    *,
    batch_size: int = 8,
    workers: int | None = None,
    threads: int = 1,
    ray: str | None = None,
    device: str = "cpu",
    dtype: str = "float32",
    frames: tuple[int, int] | None = None,
    config_source: str | None = None,
    echo: Callable[[str], None] = print,
    model: str | os.PathLike | None = None,
) -> list[dict[str, Any]]:
    """Track every session under ``archive`` into ``root`` and write ``root/summary.csv``.

    Args:
        archive: folder holding session folders (at any depth).
        root: results root; the results of ``archive/a/b`` go to ``root/a/b``.
        config: tracker settings (defaults when ``None``); the progress bar is always off.
        batch_size: most sessions per group (the filter's batch dimension).
        workers: local worker processes (default 1: groups run in this process); with
            ``ray="local"`` Ray gets ``workers * threads`` CPUs (default: every core); with a
            Ray address, the most groups in flight (default: no limit).
        threads: torch CPU threads per worker.
        ray: ``None`` for local processes, ``"local"`` to start Ray here, or a cluster address.
        device: torch device, e.g. ``cpu`` or ``cuda``.
        dtype: ``float32`` or ``float64``.
        frames: ``(start, end)`` frame range, end exclusive (default: whole sessions).
        config_source: where the config came from (recorded in every run.json).
        echo: where progress lines go.
        model: track every session with this URDF instead of its own model.

    Returns:
        The summary rows (dicts keyed by :data:`SUMMARY_COLUMNS`), sorted by session.

    Raises:
        TorchtrackError: a bad argument, no session found, finished results made with other
            settings, or another batch writing ``root``. Bad sessions are reported in the
            summary instead.
    """
    import torch

    from torchtrack.config import TrackerConfig

    for name, value in (("--batch-size", batch_size), ("--workers", workers), ("--threads", threads)):
        if value is not None and value < 1:
            raise TorchtrackError(None, f"{name} must be at least 1, got {value}")
    if dtype not in _DTYPES:
        raise TorchtrackError(None, f"dtype must be one of {', '.join(_DTYPES)}, got {dtype!r}")
    if frames is not None:
        frames = (int(frames[0]), int(frames[1]))
        if not 0 <= frames[0] < frames[1]:
            raise TorchtrackError(None, f"frame range {frames[0]}..{frames[1]} is empty or negative")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise TorchtrackError(None, f"unknown device {device!r}: {exc}") from None
    if dev.type == "cuda" and ray is None and not torch.cuda.is_available():
        raise TorchtrackError(None, f"device {device!r} asked for, but CUDA is not available here")
    config = (config or TrackerConfig()).replace(output={"progress": False})
    if model is not None and not Path(model).is_file():
        raise TorchtrackError(model, "model URDF not found")
    model = None if model is None else str(Path(model).resolve())
    options = BatchOptions(config, config_source or "defaults", str(device), dtype, frames, threads, model)

    archive, root = Path(os.path.abspath(archive)), Path(os.path.abspath(root))
    if root.exists() and not root.is_dir():
        raise TorchtrackError(root, "the results root is a file")
    if Path(os.path.realpath(root)) == Path(os.path.realpath(archive)):
        raise TorchtrackError(root, "the results root is the archive itself; choose another --out")
    find_sessions(archive)  # a missing archive fails before the results root is made
    from torchtrack.io.outputs import check_output_folder, make_folder

    check_output_folder(root, files=("summary.csv", _LOCK_NAME))  # before any work, not when it is done
    make_folder(root)
    lock = _lock(root)
    try:
        for p in root.glob(".summary.csv.*.tmp"):  # left by a killed run
            p.unlink(missing_ok=True)
        plan = _plan(archive, root, options, batch_size)
        todo = sum(len(g) for g in plan.groups)
        where = f"Ray ({ray})" if ray else f"{workers or 1} worker{'s' if (workers or 1) > 1 else ''}"
        echo(
            f"{len(plan.sessions)} sessions: {len(plan.done)} already done, {len(plan.invalid)} invalid, "
            f"{todo} to track in {len(plan.groups)} group{'s' if len(plan.groups) != 1 else ''} on {where}"
        )
        for rel, problem in plan.invalid.items():
            echo(f"{rel}: invalid: {problem}")
        count = [0]

        def echo_result(result: list[tuple[str, str | None]]) -> None:
            for rel, problem in result:
                count[0] += 1
                echo(f"[{count[0]}/{todo}] {rel}: " + ("done" if problem is None else f"failed: {problem}"))

        outcome: dict[str, str | None] = {}
        if plan.groups:
            if ray:
                backend = _Ray(options, ray, workers)
            elif (workers or 1) > 1:
                backend = _Processes(options, min(workers, len(plan.groups)))
            else:
                backend = _Inline(options)
            try:
                outcome = _run_groups(plan.groups, backend, echo_result)
            finally:
                backend.close()
        rows = []
        for rel, sdir, out in plan.sessions:
            if rel in plan.invalid:
                rows.append(_row(rel, sdir, out, "invalid", plan.invalid[rel]))
            elif rel in plan.done or outcome.get(rel, "not run") is None:
                rows.append(_row(rel, sdir, out, "done", None))
            else:
                rows.append(_row(rel, sdir, out, "failed", outcome.get(rel) or "not run"))
        _write_summary(root / "summary.csv", rows)
    finally:
        lock.close()
    n_new = sum(1 for r in outcome.values() if r is None)
    n_kept = len(plan.done)
    echo("")
    echo(format_summary(rows))
    states = {s: sum(1 for r in rows if r["status"] == s) for s in ("done", "invalid", "failed")}
    echo(
        f"\n{states['done']} done ({n_new} tracked now, {n_kept} kept from an earlier run), "
        f"{states['invalid']} invalid, {states['failed']} failed; wrote {root / 'summary.csv'}"
    )
    return rows


# ----------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command's arguments."""
    parser.add_argument("archive", help="folder of session folders (nested folders allowed)")
    parser.add_argument("--out", required=True, help="results root: ARCHIVE/a/b is written to OUT/a/b")
    parser.add_argument(
        "--config", help="TOML config, or a shipped config by name (default, fast); defaults when omitted"
    )
    parser.add_argument("--batch-size", type=int, default=8, help="most compatible sessions tracked as one batch")
    parser.add_argument(
        "--workers", type=int,
        help="local worker processes (default 1); with --ray local, Ray's CPUs / --threads; "
        "with a Ray address, most groups in flight",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads per worker (default 1)")
    parser.add_argument(
        "--ray", metavar="ADDRESS", help="run on the Ray cluster at ADDRESS ('auto', 'ray://host:10001'), "
        "or 'local' to start Ray on this machine",
    )
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--dtype", default="float32", choices=_DTYPES)
    parser.add_argument("--frames", nargs=2, type=int, metavar=("START", "END"), help="frame range, END exclusive")
    parser.add_argument("--model", metavar="URDF", help="track every session with this model (e.g. from acquire)")
    parser.add_argument(
        "--max-memory", metavar="SIZE",
        help="stop a worker's session with an error beyond this much memory per process, e.g. 8G",
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status (1 when a session is invalid or failed)."""
    from torchtrack.config import load_config

    config = load_config(args.config)  # validated before any work starts
    rows = run_batch(
        args.archive, args.out, config, batch_size=args.batch_size, workers=args.workers, threads=args.threads,
        ray=args.ray, device=args.device, dtype=args.dtype, frames=None if args.frames is None else tuple(args.frames),
        config_source=args.config or "defaults", echo=lambda line: print(line, flush=True), model=args.model,
    )
    sys.stdout.flush()
    return 0 if all(r["status"] == "done" for r in rows) else 1
