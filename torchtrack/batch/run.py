"""Running a batch over an archive (:func:`run_batch`) and the ``torchtrack batch`` command."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torchtrack.batch.plan import BatchOptions, _plan, find_sessions
from torchtrack.batch.summary import _row, _write_summary, format_summary
from torchtrack.batch.work import _Inline, _Processes, _Ray, _run_groups
from torchtrack.errors import TorchtrackError

__all__ = ["run_batch", "add_arguments", "run_from_args"]

_LOCK_NAME = ".batch.lock"
_DTYPES = ("float32", "float64")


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
