"""Tracking speed: session-frames/s with B sessions in one batch, against B = 1 in the same run.

    python scripts/bench_tracking.py [--frames 30] [--size 640 480] [--batches 1 8 32] [--threads 1]

A groove session is rendered once into a temporary folder; each batch size runs in a fresh
subprocess (so its peak memory is its own) that tracks B copies of the session as one batch.
Prints frames/s, session-frames/s, the per-procedure split, and ratios against B = 1.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _case(session: str, batch: int, threads: int, device: str) -> dict:
    import resource

    import torch

    torch.set_num_threads(threads)
    from torchtrack.config import TrackerConfig
    from torchtrack.pipeline import track_sessions

    cfg = TrackerConfig().replace(output={"progress": False, "tensorboard": False})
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", nargs=2, type=int, default=(640, 480))
    ap.add_argument("--batches", nargs="+", type=int, default=(1, 8, 32))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--session", help="use this session instead of rendering one")
    ap.add_argument("--case", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(_case(args.case[0], int(args.case[1]), args.threads, args.device)))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        session = args.session
        if session is None:
            from torchtrack.synth.generate import synthesize

            session = str(synthesize("groove", Path(tmp) / "groove", frames=args.frames, size=tuple(args.size),
                                     progress=False))
        rows = []
        for b in args.batches:
            cmd = [sys.executable, __file__, "--threads", str(args.threads), "--device", args.device,
                   "--case", session, str(b)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
    base = rows[0]["session_frames_per_s"]
    print(f"groove {args.size[0]}x{args.size[1]}, {args.frames} frames, 3 cameras, {args.threads} thread(s), "
          f"{args.device}")
    print(f"{'B':>4} {'frames/s':>9} {'session-frames/s':>17} {'ratio vs B=1':>13} {'peak MiB':>9}  split (s)")
    for r in rows:
        split = " ".join(f"{k}={v:.2f}" for k, v in r["per_procedure_s"].items())
        print(f"{r['batch']:>4} {r['frames_per_s']:>9.2f} {r['session_frames_per_s']:>17.2f} "
              f"{r['session_frames_per_s'] / base:>13.2f} {r['peak_rss_mib']:>9.0f}  {split}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
