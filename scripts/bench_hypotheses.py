"""The cost of a robust start and of hypotheses, as ratios against the plain tracker in the same run.

    python scripts/bench_hypotheses.py [--frames 20] [--counts 1 8] [--repeat 2] [--session DIR]

A groove session (640x480, three cameras) is rendered once into a temporary folder (or ``--session``
is used). In one process, alternating the cases ``--repeat`` times, it tracks it

- ``given``: ``[search] init = "given"``, no re-acquisition: the tracker as it was before the search
  (the baseline of every ratio);
- ``K=1``: the defaults (``init = "auto"``, re-acquisition on) from the session's true start;
- ``K=n``: ``[hypotheses] count = n`` for each ``--counts`` above 1;

and prints the per-frame time of each with its ratio to ``given`` and to ``K=1``, and the time of the
first-frame search from no ``[initial]`` (``search``), as the median over the repeats. The wall time is
the tracking loop's; the CPU time of the process (each run's start-up included, so its ratios are
closer to 1) is given beside it, since a busy machine slows the wall clock and not the CPU time.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch


def _strip_initial(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    text = (dst / "session.toml").read_text()
    a = text.index("[initial]")
    b = text.index("[", a + 1)
    (dst / "session.toml").write_text(text[:a] + text[b:])
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--counts", nargs="*", type=int, default=[1, 8])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--session", help="use this session (with [initial]) instead of rendering one")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from torchtrack.config import TrackerConfig
    from torchtrack.pipeline import track_sessions
    from torchtrack.synth.generate import synthesize

    base = TrackerConfig().replace(output={"progress": False, "tensorboard": False})
    cases = {"given": base.replace(search={"init": "given", "reacquire": False})}
    for k in args.counts:
        cases[f"K={k}"] = base.replace(hypotheses={"count": k})
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        session = Path(args.session) if args.session else synthesize(
            "groove", tmp / "groove", frames=args.frames, progress=False)
        bare = _strip_initial(session, tmp / "bare")
        wall: dict[str, list[float]] = {n: [] for n in [*cases, "search"]}
        cpu: dict[str, list[float]] = {n: [] for n in wall}
        for r in range(args.repeat):
            for name, cfg in cases.items():
                c0 = time.process_time()
                info = track_sessions([session], [tmp / f"{name}-{r}"], cfg, frames=(0, args.frames))[0]
                n = len(info["frames"])
                per_frame = info["timings"]["tracking_s"] / n
                wall[name].append(per_frame)
                cpu[name].append((time.process_time() - c0) / n)
            c0 = time.process_time()
            info = track_sessions([bare], [tmp / f"search-{r}"], base, frames=(0, 1))[0]
            wall["search"].append(info["start"]["seconds"])
            cpu["search"].append(time.process_time() - c0)
        ref = statistics.median(wall["given"])
        ref_cpu = statistics.median(cpu["given"])
        one = statistics.median(wall["K=1"]) if "K=1" in wall else float("nan")
        one_cpu = statistics.median(cpu["K=1"]) if "K=1" in cpu else float("nan")
        print(f"{'case':<8} {'ms/frame':>9} {'ratio':>6} {'vs K=1':>7} {'cpu ms/frame':>13} {'cpu ratio':>9} "
              f"{'cpu vs K=1':>10}")
        for name in cases:
            w, c = statistics.median(wall[name]), statistics.median(cpu[name])
            print(f"{name:<8} {1000 * w:>9.1f} {w / ref:>6.2f} {w / one:>7.2f} {1000 * c:>13.1f} {c / ref_cpu:>9.2f} "
                  f"{c / one_cpu:>10.2f}")
        print(f"first-frame search from no [initial]: {statistics.median(wall['search']):.2f} s wall, "
              f"{statistics.median(cpu['search']):.2f} s CPU (whole run of one frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
