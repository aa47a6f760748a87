"""Where a frame's time goes: per procedure, per torch kernel and per Python function.

    python scripts/profile_frame.py SESSION [--frames 25] [--warmup 5] [--hypotheses 1]

Tracks SESSION (from its ``[initial]``, defaults otherwise) with :class:`~torchtrack.tracker.Tracker`,
skips ``--warmup`` frames, then profiles the rest with torch.profiler and cProfile at once (which
roughly doubles the times), and prints the per-procedure milliseconds per frame, the fifteen
most expensive torch kernels by self time and the fifteen most expensive Python functions.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time

import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session")
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--hypotheses", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from torch.profiler import ProfilerActivity, profile

    from torchtrack.config import TrackerConfig
    from torchtrack.io import open_session
    from torchtrack.tracker import Tracker, initial_state

    cfg = TrackerConfig().replace(output={"progress": False, "tensorboard": False},
                                  hypotheses={"count": args.hypotheses})
    sess = open_session(args.session)
    model = sess.load_model(node_budget=cfg.model.node_budget)
    K = args.hypotheses
    q0 = model.q_from_dict(sess.initial)[None].expand(K, -1).clone()
    bg = [[torch.from_numpy(sess.background(c)) for c in sess.cameras.names]]
    known = [[sess.background_known(c) for c in sess.cameras.names]]
    root = torch.as_tensor(sess.root_pose(), dtype=torch.float32)
    tracker = Tracker(model, sess.cameras, [cfg] * K, sess.fps, root, bg, sources=[0] * K, known=known)
    u0, P0 = initial_state(model, q0, cfg)

    def frames(k):
        return [[torch.from_numpy(sess.frame(c, k)) for c in sess.cameras.names]]

    end = min(args.frames, sess.n_frames)
    loop = tracker.motion_estimation(0, end, u0, P0, frames, hypotheses=torch.zeros(K, dtype=torch.long) if K > 1
                                     else None)
    for _ in range(min(args.warmup, end - 1)):
        next(loop)
    per_procedure: dict[str, float] = {}
    py = cProfile.Profile()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        py.enable()
        t0, n = time.perf_counter(), 0
        for report in loop:
            n += 1
            for name, s in report.timings.items():
                per_procedure[name] = per_procedure.get(name, 0.0) + s
        seconds = time.perf_counter() - t0
        py.disable()
    tracker.close()
    n = max(n, 1)
    print(f"{n} frames profiled: {1000 * seconds / n:.1f} ms/frame under the profilers")
    print("per procedure, ms/frame: " + ", ".join(f"{k} {1000 * v / n:.1f}" for k, v in per_procedure.items()))
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=40))
    out = io.StringIO()
    pstats.Stats(py, stream=out).sort_stats("tottime").print_stats(15)
    print(out.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(main())
