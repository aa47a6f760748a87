"""Cost of active camera selection: groove tracked with ``method = "visible"`` and ``"active"``.

A groove session (640x480, three cameras, upper body) is rendered once into a temporary folder
(or ``--session``); in one process and on one thread it is tracked alternately with
``[selection] method = "visible"`` and ``"active"``, ``--repeat`` times each, through
:func:`torchtrack.pipeline.track_sessions`. Printed per method: the median per-frame time and its
``select`` share; then the ratio of the per-frame times (active / visible), and the selection's
overhead (active's select step over visible's per-frame time), which is what the budget bounds
(at most 30 %). Last, the selection step alone (:class:`torchtrack.selection.CameraSelector`,
visibility raster + observability, on predicted and current appearances of the session's first
frames), as thread CPU time, which other processes on the machine disturb less than wall time.

    python scripts/bench_selection.py --frames 30 --repeat 3
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench_configs


def _track(session: Path, out: Path, method: str, frames: int) -> dict:
    """Per-frame time and its ``select`` share (ms) with ``[selection] method = method``."""
    from bench_configs import _track as track_config

    from torchtrack.config import TrackerConfig

    cfg = TrackerConfig().replace(selection={"method": method}, output={"progress": False, "tensorboard": False})
    r = track_config(session, out, cfg, frames)
    return {"frame_ms": r["frame_ms"], "select_ms": r.get("select", 0.0)}


def _selector_alone(session: Path, frames: int, repeat: int) -> dict:
    """Thread CPU ms of one CameraSelector call (active), median over frames and repeats."""
    from torchtrack.appearance import OccluderPoints, synthesize_appearance
    from torchtrack.config import SelectionSettings
    from torchtrack.io import open_session, read_joints_csv
    from torchtrack.selection import CameraSelector

    s = open_session(session)
    model = s.load_model(node_budget=600, dtype=torch.float32)
    cams = s.cameras.to(dtype=torch.float32)
    root = torch.as_tensor(s.root_pose(), dtype=torch.float32)
    gt = read_joints_csv(session / "ground_truth" / "joints.csv")
    names = list(gt.names)
    qs = torch.as_tensor(np.asarray(gt.q)[:, [names.index(j) for j in model.joint_names]], dtype=torch.float32)
    occ = OccluderPoints.from_model(model)
    selector = CameraSelector(model, cams, SelectionSettings(method="active"), root)
    times, parts = [], {"visibility": [], "observability": []}
    from torchtrack.selection import motion_observability

    for k in range(1, min(frames, len(qs))):
        cur = synthesize_appearance(model, cams, qs[k - 1 : k], root, occluders=occ)
        q = qs[k : k + 1]
        pred = synthesize_appearance(model, cams, q, root, occluders=occ)
        selector(pred, q, cur)  # warm
        for _ in range(repeat):
            t0 = time.thread_time()
            selector(pred, q, cur)
            times.append(1e3 * (time.thread_time() - t0))
            t0 = time.thread_time()
            selector.visibility(q)
            parts["visibility"].append(1e3 * (time.thread_time() - t0))
            t0 = time.thread_time()
            with torch.no_grad():
                motion_observability(cur, pred, model.node_part, len(model.part_names), bins=selector.bins)
            parts["observability"].append(1e3 * (time.thread_time() - t0))
    return {"select_ms": statistics.median(times), **{k: statistics.median(v) for k, v in parts.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--size", type=int, nargs=2, default=(640, 480))
    p.add_argument("--session", help="use this session instead of rendering a groove one")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from torchtrack.synth.generate import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        session = Path(args.session) if args.session else Path(tmp) / "groove"
        if not args.session:
            synthesize("groove", session, frames=args.frames, size=tuple(args.size), progress=False)
        from torchtrack.io import open_session

        args.frames = min(args.frames, open_session(session).n_frames)
        runs: dict[str, list[dict]] = {"visible": [], "active": []}
        _track(session, Path(tmp) / "warm", "active", min(3, args.frames))  # imports, allocator
        for _ in range(args.repeat):
            for method in runs:  # alternate, so that a change of machine load hits both
                runs[method].append(_track(session, Path(tmp) / method, method, args.frames))
        alone = _selector_alone(session, min(args.frames, 10), args.repeat)
    med = {m: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for m, rs in runs.items()}
    print(f"groove {args.size[0]}x{args.size[1]}, 3 cameras, upper body, {args.frames} frames x {args.repeat}, "
          f"{torch.get_num_threads()} thread(s); median per-frame wall time")  # fmt: skip
    for m, r in med.items():
        print(f"  {m:<8} {r['frame_ms']:7.1f} ms/frame   select {r['select_ms']:6.1f} ms/frame")
    ratio = med["active"]["frame_ms"] / med["visible"]["frame_ms"]
    overhead = (med["active"]["select_ms"] - med["visible"]["select_ms"]) / med["visible"]["frame_ms"]
    print(f"  ratio active / visible: {ratio:.3f}   selection overhead: {100 * overhead:.1f} % of a visible frame "
          f"(budget 30 %)")  # fmt: skip
    print(f"  CameraSelector alone (thread CPU time, median): {alone['select_ms']:.1f} ms "
          f"(visibility {alone['visibility']:.1f} ms, observability {alone['observability']:.1f} ms)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
