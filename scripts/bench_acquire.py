"""The modelling phase on synthetic sessions: fitted dimensions, tracking with the acquired model, cost.

Renders (or reuses) an acquisition session and tracking sessions of one subject whose model
files are a generic template ``--template-error`` % off, acquires the subject's model, and
reports:

* each part's fitted segment length and station radii against the rendered subject's (the
  asset's joint origins; radii measured on the rendered, shape-error-deformed meshes);
* the fingertips' errors when each tracking session is tracked with the template, with the
  acquired model and with the subject's own model (the baseline, same process);
* the acquisition's wall-clock and CPU time.

Example:
    python scripts/bench_acquire.py --work bench-acquire --frames 30 --track groove twoarm
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def subject_asset(protocol: str):
    """The asset a synthetic protocol renders (the subject's own model)."""
    from torchtrack.synth.generate import _asset
    from torchtrack.synth.protocols import protocol_model

    return _asset(protocol_model(protocol))


def subject_dimensions(session) -> dict[str, dict[str, float]]:
    """Segment lengths and station radii (mm) of the subject a synthetic session rendered."""
    from torchtrack.acquire.shape import _station_radii, shape_space
    from torchtrack.model import BodyModel
    from torchtrack.synth.render import deform_mesh

    syn = session.extra["synthetic"]
    asset = BodyModel.from_urdf(subject_asset(syn["protocol"]), dtype=torch.float64)
    space = shape_space(asset)
    out = {}
    for p, name in enumerate(asset.part_names):
        rng = np.random.default_rng([int(syn["seed"]), 7, p])  # as synthesize() deforms part p
        mesh, _ = deform_mesh(asset.part_meshes[name], float(syn["shape_error_mm"]) * 1e-3, rng,
                              keep_rigid=bool(syn["shape_error_rigid"]))
        r = _station_radii(np.asarray(mesh.vertices), space.axis[p], space.length[p])
        out[name] = {"length_mm": 1e3 * float(space.length[p]), "radius_mm": (1e3 * r).tolist()}
    return out


def model_dimensions(urdf) -> dict[str, dict[str, float]]:
    """The same measurement on a model file."""
    from torchtrack.acquire.shape import shape_space
    from torchtrack.model import BodyModel

    space = shape_space(BodyModel.from_urdf(urdf, dtype=torch.float64))
    return {n: {"length_mm": 1e3 * float(space.length[p]), "radius_mm": (1e3 * space.radius[p]).tolist()}
            for p, n in enumerate(space.part_names)}


def tip_errors(session_dir, results) -> str:
    """Fingertips' mean / max errors; for a whole body also the joint centres' mean and max."""
    from torchtrack.evaluate import evaluate

    ev = evaluate(session_dir, results)
    info = json.loads((Path(results) / "run.json").read_text())
    lost = info["frame_counts"]["lost"]
    tips = [ev.link(n) for n in ("r_fingertip", "l_fingertip")]
    text = ", ".join(f"{t.link} {t.mean_mm:.2f}/{t.max_mm:.1f}" for t in tips)
    centres = [e for e in ev.links if e.link.endswith("_centre")]
    if centres:
        mean = float(np.mean([e.mean_mm for e in centres]))
        text += f", joint centres {mean:.2f}/{max(e.max_mm for e in centres):.1f}"
    return text + f" mm (mean/max), {lost} lost"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for sessions, models and results")
    ap.add_argument("--frames", type=int, default=30, help="frames of the acquisition session")
    ap.add_argument("--track", nargs="*", default=["groove", "twoarm"], help="protocols tracked afterwards")
    ap.add_argument("--track-frames", type=int, default=60)
    ap.add_argument("--template-error", type=float, default=10.0, help="percent")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shape-error", type=float, default=3.0, help="mm RMS of the rendered subject's shape error")
    ap.add_argument("--no-symmetric", action="store_true", help="left and right parts get their own lengths")
    ap.add_argument("--acquire-from", help="acquire from this protocol's session instead of the 'acquire' protocol")
    ap.add_argument("--rig", default="orthogonal3", help="the sessions' rig")
    ap.add_argument("--skip-template", action="store_true",
                    help="do not track with the template (lost nearly every frame, and slow for it)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from torchtrack.acquire import acquire
    from torchtrack.config import TrackerConfig
    from torchtrack.io import open_session
    from torchtrack.pipeline import track_sessions
    from torchtrack.synth import synthesize

    def session(protocol, frames):
        path = args.work / (f"{protocol}-{frames}-te{args.template_error:g}-se{args.shape_error:g}-s{args.seed}"
                            f"-{Path(args.rig).stem}")
        if not (path / "session.toml").is_file():
            synthesize(protocol, path, frames=frames, seed=args.seed, template_error=args.template_error,
                       shape_error_mm=args.shape_error, rig=args.rig, progress=False)
        return path

    args.work.mkdir(parents=True, exist_ok=True)
    src = session(args.acquire_from or "acquire", args.frames if not args.acquire_from else args.track_frames)
    model_dir = args.work / f"model-{src.name}{'-asym' if args.no_symmetric else ''}"
    t0, c0 = time.perf_counter(), time.process_time()
    info = acquire(src, model_dir, overwrite=True, progress=False, symmetric=not args.no_symmetric)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"acquired from {src.name}: {len(info['frames'])} frames, {wall:.1f} s wall, {cpu:.1f} s CPU")
    print("outline residual per camera (px): " + ", ".join(f"{c} {r:.2f}" for c, r in info["residual_px"].items()))

    truth = subject_dimensions(open_session(src))
    fitted = model_dimensions(model_dir / "subject.urdf")
    template = model_dimensions(open_session(src).urdf_path)
    print(f"\n{'part':>12} | {'length error (mm)':>22} | radius errors at 0.15 / 0.5 / 0.85 (mm): template -> acquired")
    worst_l = worst_r = 0.0
    for name in truth:
        dl_t = template[name]["length_mm"] - truth[name]["length_mm"]
        dl_f = fitted[name]["length_mm"] - truth[name]["length_mm"]
        dr_t = np.subtract(template[name]["radius_mm"], truth[name]["radius_mm"])
        dr_f = np.subtract(fitted[name]["radius_mm"], truth[name]["radius_mm"])
        worst_l, worst_r = max(worst_l, abs(dl_f)), max(worst_r, float(np.abs(dr_f).max()))
        rt = " ".join(f"{x:+5.1f}" for x in dr_t)
        rf = " ".join(f"{x:+5.1f}" for x in dr_f)
        print(f"{name:>12} | {dl_t:+7.1f} -> {dl_f:+6.1f} (sd {info['parts'][name]['length_mm_std']:.1f}) | "
              f"{rt} -> {rf}")
    print(f"largest errors: length {worst_l:.1f} mm (target 3), radius {worst_r:.1f} mm (target 2)")

    config = TrackerConfig().replace(output={"progress": False, "tensorboard": False})
    for protocol in args.track:
        s = session(protocol, args.track_frames)
        print(f"\n{s.name}:")
        models = [("subject's own", "own", subject_asset(protocol)),
                  ("acquired", "acquired", model_dir / "subject.urdf")]
        for label, tag, urdf in models + ([] if args.skip_template else [("template", "template", None)]):
            out = args.work / f"track-{s.name}-{tag}-{model_dir.name}"
            track_sessions([s], [out], config, overwrite=True, model=urdf)
            print(f"  {label:>14}: {tip_errors(s, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
