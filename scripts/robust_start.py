"""Tracking from a wrong start: the same images, only the start handed to the tracker changed.

For every session given (or rendered: ``--protocols groove twoarm --seeds 0 1``), tracks with

- ``true``: the session's own ``[initial]`` (the true start of a synthetic session);
- ``off25``: every joint of ``[initial]`` 25 degrees off, with alternating signs (clamped to the limits);
- ``zeros``: ``[initial]`` all 0 (the model's rest pose);
- ``absent``: no ``[initial]`` at all;

with the default ``[search] init = "auto"``, and prints per case the fingertips' mean and max error
from frame 3 on, the lost frames from frame 3 on, and the start search's score and time. The first
row of each session (``true``) is the baseline of the others.

    python scripts/robust_start.py --protocols groove twoarm --frames 60 --seeds 0
    python scripts/robust_start.py SESSION_DIR ... --cases true off25 --init given
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch


def _with_initial(src: Path, dst: Path, initial: dict[str, float] | None) -> Path:
    import tomli_w

    from torchtrack._files import read_toml

    shutil.copytree(src, dst, symlinks=True)
    doc = read_toml(dst / "session.toml", ValueError)
    doc.pop("initial", None)
    if initial is not None:
        doc["initial"] = initial
    (dst / "session.toml").write_text(tomli_w.dumps(doc))
    return dst


def _cases(session: Path, names: list[str]) -> dict[str, dict[str, float] | None]:
    from torchtrack.io import open_session

    s = open_session(session)
    model = s.load_model(node_budget=16)
    lo, hi = model.lower.double().numpy(), model.upper.double().numpy()
    q = np.array([s.initial.get(n, 0.0) for n in model.joint_names])
    sign = np.where(np.arange(len(q)) % 2 == 0, 1.0, -1.0)
    off = q + sign * math.radians(25.0)
    off = np.where((off < lo) | (off > hi), q - sign * math.radians(25.0), off)
    off = np.clip(off, lo, hi)
    table = {
        "true": dict(zip(model.joint_names, map(float, q))),
        "off25": dict(zip(model.joint_names, map(float, off))),
        "zeros": dict(zip(model.joint_names, [0.0] * len(q))),
        "absent": None,
    }
    return {n: table[n] for n in names}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sessions", nargs="*", help="session folders with ground truth")
    ap.add_argument("--protocols", nargs="*", default=[], help="render these synthetic protocols")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--cases", nargs="*", default=["true", "off25", "zeros", "absent"])
    ap.add_argument("--init", default="auto", choices=("auto", "search", "given"))
    ap.add_argument("--config", help="TOML config")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--work", help="keep the sessions and results here (default: a temporary folder)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from torchtrack.config import load_config
    from torchtrack.evaluate import evaluate
    from torchtrack.pipeline import track_sessions
    from torchtrack.synth.generate import synthesize

    cfg = load_config(args.config).replace(output={"progress": False, "tensorboard": False},
                                           search={"init": args.init})
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="robust-start-"))
    work.mkdir(parents=True, exist_ok=True)
    sessions = [Path(s) for s in args.sessions]
    for proto in args.protocols:
        for seed in args.seeds:
            out = work / f"{proto}-s{seed}"
            if not (out / "session.toml").exists():
                synthesize(proto, out, frames=args.frames, seed=seed, progress=False)
            sessions.append(out)
    rows = []
    print(f"{'session':<22} {'start':<7} {'tip mean mm':>11} {'tip max mm':>10} {'lost>=3':>7} "
          f"{'search s':>8} {'source':>7}")
    for session in sessions:
        for case, initial in _cases(session, args.cases).items():
            s = _with_initial(session, work / f"{session.name}-{case}", initial)
            r = work / f"{session.name}-{case}-result"
            info = track_sessions([s], [r], cfg, overwrite=True)[0]
            ev = evaluate(s, r, frames=np.arange(3, 10**7))
            tips = [e for e in ev.links if e.link.endswith("fingertip")] or [e for e in ev.links if e.link == "chin"]
            lost = sum(1 for f in info["frames"] if f["frame"] >= 3 and f["status"] == "lost")
            start = info["start"]
            row = {"session": session.name, "case": case, "tip_mean_mm": float(np.mean([e.mean_mm for e in tips])),
                   "tip_max_mm": float(max(e.max_mm for e in tips)), "lost_from_3": lost,
                   "search_s": start.get("seconds"), "source": start["source"], "links": [e.link for e in tips],
                   "per_link_mean_mm": {e.link: e.mean_mm for e in tips}, "losses": info["losses"]}
            rows.append(row)
            print(f"{session.name:<22} {case:<7} {row['tip_mean_mm']:>11.2f} {row['tip_max_mm']:>10.1f} "
                  f"{lost:>7d} {start.get('seconds') or 0.0:>8.1f} {start['source']:>7}", flush=True)
            shutil.rmtree(s)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
