"""``torchtrack batch`` throughput: session-frames/s with 1, 2 and 4 workers, against 1 worker in the same run.

    python scripts/bench_batch.py [--sessions 8] [--frames 20] [--size 320 240] [--workers 1 2 4]
                                  [--batch-size 2] [--threads 1] [--ray] [--archive DIR] [--config FILE]

An archive of groove sessions (different seeds: same model and rig, so they group) is
rendered once (into ``--archive`` when given, and reused from there next time). Each worker
count runs ``torchtrack batch`` end to end in a fresh subprocess, into a fresh results
root: process start, planning, worker start-up, tracking, evaluation and the summary are all
in the wall time. Groups never depend on ``--workers``; keep ``--batch-size`` at most
sessions / workers so every worker gets a group. Peak memory is the largest sum of resident
memory over the batch's process tree (sampled every 0.1 s; psutil when installed, /proc
otherwise) and the largest single process in it. ``--ray`` adds a ``--ray local`` run at the
largest worker count.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path


def _tree_rss() -> tuple[Callable[[int], list[int]], str]:
    """``(rss, how)``: ``rss(pid)`` lists the resident bytes of each process of the tree (psutil or /proc)."""
    try:
        import psutil

        def rss(pid: int) -> list[int]:
            try:
                p = psutil.Process(pid)
                procs = [p, *p.children(recursive=True)]
            except psutil.Error:
                return []
            out = []
            for q in procs:
                try:
                    out.append(q.memory_info().rss)
                except psutil.Error:
                    pass
            return out

        return rss, "psutil"
    except ImportError:
        pass

    def children(pid: int) -> list[int]:
        out = []
        try:
            for task in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{task}/children") as f:
                    out += [int(c) for c in f.read().split()]
        except OSError:
            pass
        return out

    def rss(pid: int) -> list[int]:
        out, todo = [], [pid]
        while todo:
            p = todo.pop()
            try:
                with open(f"/proc/{p}/statm") as f:
                    out.append(int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE"))
            except OSError:
                continue
            todo += children(p)
        return out

    return rss, "/proc"


def _run(cmd: list[str], env: dict) -> tuple[float, int, int, int]:
    """Wall seconds, exit status, peak tree RSS and peak single-process RSS (bytes) of ``cmd``."""
    rss, _ = _tree_rss()
    peak = [0, 0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            sizes = rss(proc.pid)
            if sizes:
                peak[0], peak[1] = max(peak[0], sum(sizes)), max(peak[1], max(sizes))
            done.wait(0.1)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    _, err = proc.communicate()
    wall = time.perf_counter() - t0
    done.set()
    th.join()
    if proc.returncode != 0:
        sys.stderr.write(err)
    return wall, proc.returncode, peak[0], peak[1]


def _make_archive(folder: Path, n: int, frames: int, size: tuple[int, int]) -> float:
    from torchtrack.synth.generate import synthesize

    t0 = time.perf_counter()
    for i in range(n):
        out = folder / f"group{i % 2}" / f"s{i:02d}"  # nested, as archives are
        if not (out / "session.toml").is_file():
            synthesize("groove", out, frames=frames, size=size, progress=False, seed=100 + i)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--size", nargs=2, type=int, default=(320, 240), metavar=("W", "H"))
    ap.add_argument("--workers", nargs="+", type=int, default=(1, 2, 4))
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--ray", action="store_true", help="also run with --ray local at the largest worker count")
    ap.add_argument("--archive", help="render the sessions here (reused when present)")
    ap.add_argument("--config", help="TOML config passed to torchtrack batch")
    args = ap.parse_args()

    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    with tempfile.TemporaryDirectory() as tmp:
        archive = Path(args.archive) if args.archive else Path(tmp) / "archive"
        synth_s = _make_archive(archive, args.sessions, args.frames, tuple(args.size))
        _, how = _tree_rss()
        print(f"archive: {args.sessions} sessions x {args.frames} frames at {args.size[0]}x{args.size[1]}, "
              f"3 cameras ({archive}; rendered in {synth_s:.1f} s)")
        print(f"machine: {os.cpu_count()} CPUs; --batch-size {args.batch_size}, --threads {args.threads}; "
              f"memory via {how}")
        cases = [(w, None) for w in args.workers]
        if args.ray:
            cases.append((max(args.workers), "local"))
        rows = []
        for workers, ray in cases:
            out = Path(tmp) / f"out-w{workers}{'-ray' if ray else ''}"
            cmd = [sys.executable, "-m", "torchtrack", "batch", str(archive), "--out", str(out),
                   "--workers", str(workers), "--batch-size", str(args.batch_size), "--threads", str(args.threads)]
            if ray:
                cmd += ["--ray", ray]
            if args.config:
                cmd += ["--config", args.config]
            wall, rc, peak_tree, peak_one = _run(cmd, env)
            with open(out / "summary.csv", newline="") as f:
                summary = list(csv.DictReader(f))
            frames = sum(int(r["frames"] or 0) for r in summary)
            done = sum(r["status"] == "done" for r in summary)
            per_session = sum(float(r["time_s"] or 0) for r in summary) / max(done, 1)
            rows.append({
                "label": f"{workers} worker{'s' if workers > 1 else ''}" + (" (ray)" if ray else ""),
                "rc": rc, "done": done, "wall_s": wall, "sfps": frames / wall, "per_session_s": per_session,
                "peak_tree_mib": peak_tree / 2**20, "peak_one_mib": peak_one / 2**20,
            })
        base = rows[0]["sfps"]
        print(f"\n{'run':<16} {'done':>4} {'wall s':>7} {'sess-frames/s':>13} {'x 1 worker':>10} "
              f"{'s/session':>9} {'peak MiB':>8} {'largest':>8}")
        for r in rows:
            print(f"{r['label']:<16} {r['done']:>4} {r['wall_s']:7.1f} {r['sfps']:13.2f} {r['sfps'] / base:10.2f} "
                  f"{r['per_session_s']:9.2f} {r['peak_tree_mib']:8.0f} {r['peak_one_mib']:8.0f}")
        print("\nwall s: end to end (process start, planning, worker start-up, tracking, evaluation, summary);"
              "\ns/session: mean share of its group's set-up + tracking time per session (from summary.csv);"
              "\npeak MiB: largest summed resident memory of the process tree; largest: largest single process.")
    return 0 if all(r["rc"] in (0, 1) and r["done"] == args.sessions for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
