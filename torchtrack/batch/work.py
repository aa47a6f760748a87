"""The work of one group of sessions, and where the groups run: in this process, in local
worker processes or as Ray tasks."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from torchtrack.batch.plan import BatchOptions, _one_line, _read_run
from torchtrack.errors import TorchtrackError

__all__ = ["track_group"]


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
