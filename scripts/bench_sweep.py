"""Sweep speed: 16 settings tracked as one batched run against 16 sequential runs.

    python scripts/bench_sweep.py [--frames 20] [--size 320 240] [--threads 1] [--device cpu] [--repeat 1]

A groove session is rendered once into a temporary folder. The sweep (4 values of
``filter.acc_std`` x 2 of ``filter.meas_std_px`` x 2 of ``matching.eps_scale``, all per-batch
settings) runs through :func:`torchtrack.sweep.run_sweep` three times, each in a fresh
subprocess so that its peak memory is its own:

* ``batched``: one run of 16 batch elements (the session's frames decoded once, its evidence
  extracted once per camera, in the union of the elements' regions of interest);
* ``separate-ev``: the same run with ``share_evidence=False`` (every element's evidence in its own
  region: the results of separate runs);
* ``sequential``: ``max_batch = 1``, i.e. 16 runs one after the other.

Prints the tracking time (sum over runs), the wall time of the whole sweep (setup, tracking,
evaluation), session-frames/s, the peak resident memory, the per-procedure split, the speed-ups
and how far each batched mode's estimates are from the sequential ones. With ``--repeat N`` the
modes alternate N times and the fastest run of each is reported (for a busy machine).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SWEEP = """
[sweep]
sessions = ["{session}"]
[grid]
"filter.acc_std" = [30.0, 60.0, 120.0, 240.0]
"filter.meas_std_px" = [1.0, 2.0]
"matching.eps_scale" = [0.8, 1.0]
"""


def _case(sweep: str, out: str, max_batch: int, share: bool, threads: int, device: str, dtype: str) -> dict:
    import resource

    import torch

    torch.set_num_threads(threads)
    from torchtrack.sweep import load_sweep, run_sweep

    spec = load_sweep(sweep)
    t0 = time.perf_counter()
    rows = run_sweep(spec, out, device=device, dtype=getattr(torch, dtype), progress=False, max_batch=max_batch,
                     share_evidence=share, log=lambda _: None)
    wall = time.perf_counter() - t0
    runs = {r["run"]: r["tracking_s"] for r in rows}
    split: dict[str, float] = {}
    label = spec.sessions[0].resolve().name
    for run in runs:  # one result folder per run: the run's timings
        r = next(r for r in rows if r["run"] == run)
        info = json.loads((Path(out) / r["setting"] / label / "run.json").read_text())
        for k, v in info["timings"]["per_procedure_s"].items():
            split[k] = split.get(k, 0.0) + v
    return {
        "per_procedure_s": split,
        "max_batch": max_batch,
        "runs": len(runs),
        "tracking_s": sum(runs.values()),
        "wall_s": wall,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "landmark_mean_mm": {r["setting"]: r["landmark_mean_mm"] for r in rows},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--size", nargs=2, type=int, default=(320, 240))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--repeat", type=int, default=1, help="alternate the two modes this many times; report the best")
    ap.add_argument("--session", help="use this session instead of rendering one")
    ap.add_argument("--case", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        sweep, out, max_batch, share = args.case
        print(json.dumps(_case(sweep, out, int(max_batch), share == "1", args.threads, args.device, args.dtype)))
        return 0
    import numpy as np

    from torchtrack.io import read_joints_csv

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        session = args.session
        if session is None:
            from torchtrack.synth.generate import synthesize

            session = str(synthesize("groove", tmp / "groove", frames=args.frames, size=tuple(args.size),
                                     progress=False))
        sweep = tmp / "sweep.toml"
        sweep.write_text(SWEEP.format(session=Path(session).resolve()))
        rows: dict[str, dict] = {}
        for rep in range(max(1, args.repeat)):
            for name, max_batch, share in (("batched", 16, 1), ("separate-ev", 16, 0), ("sequential", 1, 1)):
                cmd = [sys.executable, __file__, "--threads", str(args.threads), "--device", args.device,
                       "--dtype", args.dtype, "--case", str(sweep), str(tmp / f"{name}{rep}"), str(max_batch),
                       str(share)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                r = json.loads(out.strip().splitlines()[-1])
                r["folder"] = tmp / f"{name}{rep}"
                if name not in rows or r["tracking_s"] < rows[name]["tracking_s"]:
                    rows[name] = r
        label = Path(session).resolve().name
        settings = list(rows["batched"]["landmark_mean_mm"])
        dq = {
            mode: [float(np.abs(read_joints_csv(rows[mode]["folder"] / s / label / "joints.csv").q
                                - read_joints_csv(rows["sequential"]["folder"] / s / label / "joints.csv").q).max())
                   for s in settings]
            for mode in ("batched", "separate-ev")
        }
    n = len(settings)
    print(f"groove {args.size[0]}x{args.size[1]}, {args.frames} frames, 3 cameras, {n} settings, "
          f"{args.threads} thread(s), {args.device}, {args.dtype}, best of {max(1, args.repeat)}")
    print(f"{'mode':>10} {'runs':>5} {'tracking s':>11} {'wall s':>8} {'session-frames/s':>17} {'peak MiB':>9}"
          "  split (s)")
    for name, r in rows.items():
        split = " ".join(f"{k}={v:.2f}" for k, v in r["per_procedure_s"].items())
        print(f"{name:>10} {r['runs']:>5} {r['tracking_s']:>11.2f} {r['wall_s']:>8.2f} "
              f"{n * args.frames / r['tracking_s']:>17.2f} {r['peak_rss_mib']:>9.0f}  {split}")
    s = rows["sequential"]
    for mode in ("batched", "separate-ev"):
        b = rows[mode]
        d_mm = [abs(b["landmark_mean_mm"][k] - s["landmark_mean_mm"][k]) for k in settings]
        close = sum(np.degrees(d) <= 0.1 for d in dq[mode])
        print(f"{mode} vs sequential: speed-up tracking {s['tracking_s'] / b['tracking_s']:.2f}x, wall "
              f"{s['wall_s'] / b['wall_s']:.2f}x; {close}/{n} settings with every joint within 0.1 deg (max "
              f"{np.degrees(max(dq[mode])):.3g} deg), {sum(d <= 0.5 for d in d_mm)}/{n} with landmark_mean_mm "
              f"within 0.5 mm (max difference {max(d_mm):.3g} mm)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
