"""Tracking speed: frames/s of one session, whole-process wall time, and session-frames/s with B sessions
in one batch, each against a baseline measured in the same run.

    python scripts/bench_tracking.py [--frames 150] [--size 640 480] [--batches 1 8 32] [--threads 1]
                                     [--baseline REV] [--repeats 3] [--device cpu] [--session DIR]
                                     [--config FILE]

A groove session is rendered once into a temporary folder (or ``--session`` is used). Every case
runs in a fresh subprocess, so that its peak memory is its own:

* ``track``: ``torchtrack track`` end to end (process start, imports, setup, tracking, writing the
  results; defaults, TensorBoard on): its wall time and frames/s over the whole process;
* ``B = n``: n copies of the session tracked as one batch (each with its own evidence, as n
  different sessions would have; TensorBoard off): frames/s and session-frames/s of the loop.

With ``--baseline REV`` the same cases also run on commit REV (checked out into a temporary git
worktree), alternating with this tree's ``--repeats`` times, and every figure is printed with its
ratio to the baseline's median. Without it, the batches are compared with B = 1. Peak memory is the
tracking process's; the evidence worker, a child of the fork server, is not in it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _case(session: str, batch: int, threads: int, device: str, config: str | None) -> dict:
    import resource

    import torch

    torch.set_num_threads(threads)
    from torchtrack.config import TrackerConfig, load_config
    from torchtrack.pipeline import track_sessions

    cfg = TrackerConfig() if config is None else load_config(config)
    cfg = cfg.replace(output={"progress": False, "tensorboard": False})
    with tempfile.TemporaryDirectory() as tmp:
        outs = [Path(tmp) / f"r{b}" for b in range(batch)]
        t0 = time.perf_counter()
        # copies of one session, but each with its own evidence, as B different sessions would have
        info = track_sessions([session] * batch, outs, cfg, device=device, share_evidence=False)[0]
        wall = time.perf_counter() - t0
    return {
        "batch": batch,
        "frames_per_s": info["timings"]["frames_per_s"],
        "session_frames_per_s": info["timings"]["session_frames_per_s"],
        "per_procedure_s": info["timings"]["per_procedure_s"],
        "wall_s": wall,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _env(tree: Path, threads: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    return env


def _run_case(tree: Path, session: str, batch: int, args) -> dict:
    cmd = [sys.executable, str(HERE / "scripts" / "bench_tracking.py"), "--threads", str(args.threads),
           "--device", args.device, "--case", session, str(batch)]
    if args.config:
        cmd += ["--config", args.config]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=_env(tree, args.threads),
                         cwd=str(tree)).stdout
    return json.loads(out.strip().splitlines()[-1])


def _run_cli(tree: Path, session: str, frames: int, args) -> dict:
    """``torchtrack track`` as a user runs it, timed from process start to exit."""
    import resource

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result"
        cmd = [sys.executable, "-m", "torchtrack", "track", session, "--out", str(out), "--threads",
               str(args.threads), "--no-progress", "--device", args.device]
        if args.config:
            cmd += ["--config", args.config]
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        t0 = time.perf_counter()
        subprocess.run(cmd, capture_output=True, text=True, check=True, env=_env(tree, args.threads), cwd=str(tree))
        wall = time.perf_counter() - t0
        info = json.loads((out / "run.json").read_text())
    return {"wall_s": wall, "frames_per_s_whole": frames / wall, "frames_per_s": info["timings"]["frames_per_s"],
            "peak_rss_mib": max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024}


def _median(rows: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", nargs=2, type=int, default=(640, 480))
    ap.add_argument("--batches", nargs="*", type=int, default=(1, 8, 32))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--session", help="use this session instead of rendering one")
    ap.add_argument("--config", help="a config file for every case (default: the defaults)")
    ap.add_argument("--baseline", help="also run every case on this commit, alternating with this tree")
    ap.add_argument("--repeats", type=int, default=1, help="runs of every case (the median is printed)")
    ap.add_argument("--no-cli", action="store_true", help="skip the end-to-end `torchtrack track` case")
    ap.add_argument("--case", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(_case(args.case[0], int(args.case[1]), args.threads, args.device, args.config)))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"this tree": HERE}
        if args.baseline:
            base = Path(tmp) / "baseline"
            subprocess.run(["git", "-C", str(HERE), "worktree", "add", "--detach", str(base), args.baseline],
                           check=True, capture_output=True)
            trees = {f"baseline {args.baseline}": base, "this tree": HERE}
        try:
            session = args.session
            frames = args.frames
            if session is None:
                from torchtrack.synth.generate import synthesize

                session = str(synthesize("groove", Path(tmp) / "groove", frames=args.frames, size=tuple(args.size),
                                         progress=False))
            else:
                from torchtrack.io import open_session

                frames = open_session(session).n_frames
            cli: dict[str, list[dict]] = {name: [] for name in trees}
            batch: dict[tuple[str, int], list[dict]] = {}
            for _ in range(args.repeats):  # alternate the trees so that both see the machine's same moods
                for name, tree in trees.items():
                    if not args.no_cli:
                        cli[name].append(_run_cli(tree, session, frames, args))
                    for b in args.batches:
                        batch.setdefault((name, b), []).append(_run_case(tree, session, b, args))
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(HERE), "worktree", "remove", "--force", str(base)],
                               capture_output=True)
    names = list(trees)
    ref = names[0]
    print(f"groove {args.size[0]}x{args.size[1]}, {frames} frames, 3 cameras, {args.threads} thread(s), "
          f"{args.device}, median of {args.repeats}; ratios against {ref}")
    if not args.no_cli:
        print(f"{'torchtrack track':<28} {'wall s':>8} {'frames/s whole':>15} {'tracking frames/s':>18} "
              f"{'ratio':>6} {'peak MiB':>9}")
        for name in names:
            rows = cli[name]
            fps = _median(rows, "frames_per_s_whole")
            print(f"{name:<28} {_median(rows, 'wall_s'):>8.1f} {fps:>15.2f} {_median(rows, 'frames_per_s'):>18.2f} "
                  f"{fps / _median(cli[ref], 'frames_per_s_whole'):>6.2f} {_median(rows, 'peak_rss_mib'):>9.0f}")
    if args.batches:
        print(f"{'batch':<28} {'B':>4} {'frames/s':>9} {'session-frames/s':>17} {'ratio':>6} {'vs B=1':>7} "
              f"{'peak MiB':>9}  split, ms per frame")
        for name in names:
            one = _median(batch[(name, args.batches[0])], "session_frames_per_s")
            for b in args.batches:
                rows = batch[(name, b)]
                sfps = _median(rows, "session_frames_per_s")
                split = rows[len(rows) // 2]["per_procedure_s"]
                n = frames
                split_s = " ".join(f"{k}={1000 * v / n:.1f}" for k, v in split.items())
                print(f"{name:<28} {b:>4} {_median(rows, 'frames_per_s'):>9.2f} {sfps:>17.2f} "
                      f"{sfps / _median(batch[(ref, b)], 'session_frames_per_s'):>6.2f} {sfps / one:>7.2f} "
                      f"{_median(rows, 'peak_rss_mib'):>9.0f}  {split_s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
