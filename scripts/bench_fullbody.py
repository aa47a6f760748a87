"""The whole body's cost: frames/s of the full body against the upper body, and per part and camera.

    python scripts/bench_fullbody.py [--frames 30] [--size 640 480] [--threads 1] [--protocol walk]

Renders into a temporary folder (or takes ``--sessions UPPER FULL4 FULL8``) the upper body's
``mocap`` session on ``ring4`` and the whole body's ``--protocol`` (``walk`` or ``fullbody``) on
``ring4`` and ``ring8``, then tracks each from its true start in this process, one after the
other, with the default settings. Prints per session the frames/s, the per-procedure split
(milliseconds per frame), the cost per part and camera, and the ratios full/upper (same rig) and
ring8/ring4 (per camera). The first two frames of each run are its warm-up and are not counted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def _track(session: str, frames: int, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from torchtrack.config import TrackerConfig
    from torchtrack.io import open_session
    from torchtrack.tracker import Tracker, initial_state

    cfg = TrackerConfig().replace(output={"progress": False, "tensorboard": False})
    sess = open_session(session)
    model = sess.load_model(node_budget=cfg.model.node_budget)
    q0 = model.q_from_dict(sess.initial)[None]
    bg = [[torch.from_numpy(sess.background(c)) for c in sess.cameras.names]]
    root = torch.as_tensor(sess.root_pose(), dtype=torch.float32)
    tracker = Tracker(model, sess.cameras, [cfg], sess.fps, root, bg, sources=[0])
    u0, P0 = initial_state(model, q0, cfg)
    end = min(frames, sess.n_frames)
    loop = tracker.motion_estimation(0, end, u0, P0,
                                     lambda k: [[torch.from_numpy(sess.frame(c, k)) for c in sess.cameras.names]])
    split: dict[str, float] = {}
    n, t0 = 0, None
    for i, report in enumerate(loop):
        if i == 2:
            t0 = time.perf_counter()
        if i >= 2:
            n += 1
            for name, s in report.timings.items():
                split[name] = split.get(name, 0.0) + s
    seconds = time.perf_counter() - t0 if t0 is not None else float("nan")
    tracker.close()
    return {"parts": len(model.part_names), "cameras": len(sess.cameras), "frames": n,
            "ms_per_frame": 1000 * seconds / max(n, 1), "split_ms": {k: 1000 * v / max(n, 1) for k, v in split.items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", nargs=2, type=int, default=(640, 480))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--protocol", default="walk", choices=("walk", "fullbody"))
    ap.add_argument("--sessions", nargs=3, metavar=("UPPER", "FULL4", "FULL8"), help="use these sessions")
    args = ap.parse_args()
    from torchtrack.synth.generate import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        if args.sessions:
            sessions = dict(zip(("upper ring4", "full ring4", "full ring8"), args.sessions))
        else:
            sessions = {}
            for label, protocol, rig in (("upper ring4", "mocap", "ring4"), ("full ring4", args.protocol, "ring4"),
                                         ("full ring8", args.protocol, "ring8")):
                out = Path(tmp) / label.replace(" ", "_")
                synthesize(protocol, out, frames=args.frames, size=tuple(args.size), rig=rig, progress=False)
                sessions[label] = str(out)
        results = {label: _track(path, args.frames, args.threads) for label, path in sessions.items()}
    for label, r in results.items():
        per = r["ms_per_frame"] / (r["parts"] * r["cameras"])
        split = ", ".join(f"{k} {v:.0f}" for k, v in r["split_ms"].items())
        print(f"{label}: {r['parts']} parts x {r['cameras']} cameras, {1000 / r['ms_per_frame']:.2f} frames/s, "
              f"{r['ms_per_frame']:.0f} ms/frame ({split}), {per:.2f} ms per part and camera")
    up, f4, f8 = (results[k]["ms_per_frame"] for k in ("upper ring4", "full ring4", "full ring8"))
    parts_up, parts_full = results["upper ring4"]["parts"], results["full ring4"]["parts"]
    print(f"full / upper body, ring4: {f4 / up:.2f}x the time per frame "
          f"({(f4 / parts_full) / (up / parts_up):.2f}x per part)")
    print(f"ring8 / ring4, full body: {f8 / f4:.2f}x the time per frame ({(f8 / 8) / (f4 / 4):.2f}x per camera)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
