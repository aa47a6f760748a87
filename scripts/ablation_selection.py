"""Camera-selection ablation: every camera vs visible vs active selection, against ground truth.

Three synthetic cases (rendered once into ``--work`` and reused while their parameters match):

* ``twoarm``: the two-arm crossing protocol, ``orthogonal3`` rig, 640x480, noise sigma 2;
* ``mocap``: the tennis serve, ``orthogonal3`` rig, 640x480, noise sigma 2;
* ``twoarm-degenerate4``: the two-arm protocol seen by ``degenerate4`` (``orthogonal3`` plus a camera
  looking nearly along the right forearm in the middle of the motion), 320x240, noise sigma 4;
* ``twoarm-320-noise4`` (only with ``--cases``): the same images without the axial camera
  (``orthogonal3``), to tell the axial camera's effect from that of the image size and noise;
* ``twoarm-degenerate4-640`` (only with ``--cases``): ``degenerate4`` at 640x480, noise sigma 2.

Each case is tracked with every selection method (``all``, ``visible``, ``active``; more variants with
``--methods``) on one thread, and evaluated with :func:`torchtrack.evaluate.evaluate`. The table gives
the fingertip position errors (mean over frames of both tips, and the largest), the joint angle
errors (mean over joints and frames, and the largest), the frames reported lost, and the tracking
time per frame with the share of it spent selecting cameras.

    python scripts/ablation_selection.py                    # short clips (about 10-15 min, 1 thread)
    python scripts/ablation_selection.py --full             # the protocols' full lengths
    python scripts/ablation_selection.py --cases twoarm --frames 60
    python scripts/ablation_selection.py --seeds 0 1 2                    # three sessions per case
    python scripts/ablation_selection.py --methods all active "active:max_cameras=2" "active:min_observability=0.2"
    python scripts/ablation_selection.py --config damped.toml    # over a config ([filter] search_damping = 1)

A method is ``NAME[:key=value,...]``: the keys are ``[selection]`` settings.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


@dataclass(frozen=True)
class Case:
    """One synthetic session of the ablation."""

    name: str
    protocol: str
    rig: str
    size: tuple[int, int]
    noise: float
    frames: int
    full_frames: int


CASES = (
    Case("twoarm", "twoarm", "orthogonal3", (640, 480), 2.0, 120, 180),
    Case("mocap", "mocap", "orthogonal3", (640, 480), 2.0, 100, 150),
    Case("twoarm-degenerate4", "twoarm", "degenerate4", (320, 240), 4.0, 120, 180),
    # not run by default: the harder rig's image size and noise without its axial camera
    Case("twoarm-320-noise4", "twoarm", "orthogonal3", (320, 240), 4.0, 120, 180),
    # not run by default: the degenerate rig at the default image size and noise
    Case("twoarm-degenerate4-640", "twoarm", "degenerate4", (640, 480), 2.0, 120, 180),
)
DEFAULT_CASES = ("twoarm", "mocap", "twoarm-degenerate4")
TIPS = ("r_fingertip", "l_fingertip")


def _session(case: Case, frames: int, work: Path, seed: int) -> Path:
    """The case's session folder, rendered unless a matching one is there."""
    from torchtrack.synth.generate import synthesize

    params = {"protocol": case.protocol, "rig": case.rig, "size": list(case.size), "noise": case.noise,
              "frames": frames, "seed": seed}  # fmt: skip
    name = f"{case.name}-{frames}" + (f"-s{seed}" if seed else "")
    out = work / name
    stamp = work / f"{name}.json"
    if out.is_dir() and stamp.is_file() and json.loads(stamp.read_text()) == params:
        return out
    t0 = time.perf_counter()
    synthesize(case.protocol, out, frames=frames, size=case.size, noise=case.noise, rig=case.rig, seed=seed,
               overwrite=True, progress=False)  # fmt: skip
    stamp.write_text(json.dumps(params))
    print(f"  rendered {out} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def _parse_method(spec: str) -> tuple[str, dict]:
    """``"active:max_cameras=2"`` -> (label, [selection] overrides)."""
    name, _, rest = spec.partition(":")
    sel = {"method": name}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        sel[key] = json.loads(value)
    return spec, sel


def _track(session: Path, out: Path, sel: dict, base) -> dict:
    """Track one session with the given selection settings over the config ``base``; its run info."""
    from torchtrack.pipeline import track_sessions

    cfg = base.replace(selection=sel, output={"progress": False, "tensorboard": False})
    return track_sessions([session], [out], cfg, overwrite=True)[0]


def _row(case: str, method: str, session: Path, out: Path, info: dict) -> dict:
    from torchtrack.evaluate import evaluate

    ev = evaluate(session, out)
    tips = [ev.link(t) for t in TIPS]
    n = len(info["frames"])
    per = info["timings"]["per_procedure_s"]
    # how often each part left out a camera it could have used
    frames = info["frames"]
    n_cams = max(len(c) for f in frames for c in f["cameras"].values()) if frames else 0
    dropped = sum(1 for f in frames for c in f["cameras"].values() if len(c) < n_cams)
    return {
        "case": case,
        "method": method,
        "frames": n,
        "tip_mean_mm": float(np.mean([t.mean_mm for t in tips])),
        "tip_max_mm": float(max(t.max_mm for t in tips)),
        "r_tip_mean_mm": tips[0].mean_mm,
        "joint_mean_deg": float(np.mean([j.mean_deg for j in ev.joints if j.unit == "deg"])),
        "joint_max_deg": float(max(j.max_deg for j in ev.joints)),
        "lost": info["frame_counts"]["lost"],
        "ms_per_frame": 1e3 * info["timings"]["tracking_s"] / n,
        "select_ms_per_frame": 1e3 * per.get("select", 0.0) / n,
        "part_frames_with_fewer_cameras": dropped,
    }


DIVERGED_MM = 50.0


def _summary(rows: list[dict]) -> str:
    """One line per (case, method) over the seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["case"], r["method"]), []).append(r)
    lines = [f"{'case':<24} {'method':<30} {'seeds':>5} {'tip mean':>9} {'tip max':>8} {'joint mean':>10} {'lost':>5} "
             f"{'diverged':>8}"]  # fmt: skip
    for (case, method), rs in groups.items():
        lines.append(
            f"{case:<24} {method:<30} {len(rs):>5} {np.mean([r['tip_mean_mm'] for r in rs]):>9.2f} "
            f"{max(r['tip_max_mm'] for r in rs):>8.2f} {np.mean([r['joint_mean_deg'] for r in rs]):>10.2f} "
            f"{sum(r['lost'] for r in rs):>5} {sum(r['tip_max_mm'] > DIVERGED_MM for r in rs):>8}"
        )
    return "\n".join(lines)


def _table(rows: list[dict]) -> str:
    head = (f"{'case':<24} {'seed':>4} {'method':<30} {'frames':>6} {'tip mean':>9} {'tip max':>8} {'joint mean':>10} "
            f"{'joint max':>9} {'lost':>5} {'ms/frame':>9} {'select ms':>9}")  # fmt: skip
    lines = [head, f"{'':<24} {'':>4} {'':<30} {'':>6} {'mm':>9} {'mm':>8} {'deg':>10} {'deg':>9}", "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['case']:<24} {r.get('seed', 0):>4} {r['method']:<30} {r['frames']:>6} {r['tip_mean_mm']:>9.2f} "
            f"{r['tip_max_mm']:>8.2f} "
            f"{r['joint_mean_deg']:>10.2f} {r['joint_max_deg']:>9.2f} {r['lost']:>5} {r['ms_per_frame']:>9.1f} "
            f"{r['select_ms_per_frame']:>9.1f}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--work", default=str(Path(tempfile.gettempdir()) / "torchtrack-ablation"),
        help="session and result folder (reused)",
    )
    p.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES), choices=[c.name for c in CASES])
    p.add_argument("--methods", nargs="+", default=["all", "visible", "active"])
    p.add_argument("--frames", type=int, default=None, help="frames of every case (default: per case)")
    p.add_argument("--full", action="store_true", help="the protocols' full lengths")
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="session seeds (motion perturbation, shape error, noise); several give a summary")  # fmt: skip
    p.add_argument("--config", help="tracker config TOML under the methods' settings (default: the defaults)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="also write the rows here")
    args = p.parse_args(argv)
    from torchtrack.config import load_config

    base = load_config(args.config)
    torch.set_num_threads(args.threads)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    t_all = time.perf_counter()
    for case in (c for c in CASES if c.name in args.cases):
        frames = args.frames or (case.full_frames if args.full else case.frames)
        for seed in args.seeds:
            print(f"{case.name}: {case.protocol}, {case.rig}, {case.size[0]}x{case.size[1]}, noise {case.noise}, "
                  f"{frames} frames, seed {seed}", flush=True)  # fmt: skip
            session = _session(case, frames, work, seed)
            for spec in args.methods:
                label, sel = _parse_method(spec)
                folder = label.replace(":", "_").replace(",", "_")
                out = work / "results" / session.name / folder
                info = _track(session, out, sel, base)
                rows.append({"seed": seed, **_row(case.name, label, session, out, info)})
                r = rows[-1]
                print(f"  {label:<30} tip {r['tip_mean_mm']:.2f}/{r['tip_max_mm']:.2f} mm, joints "
                      f"{r['joint_mean_deg']:.2f}/{r['joint_max_deg']:.2f} deg, lost {r['lost']}, "
                      f"{r['ms_per_frame']:.0f} ms/frame", flush=True)  # fmt: skip
    print()
    print(_table(rows))
    if len(args.seeds) > 1:
        print(f"\nover seeds {args.seeds}: mean of the tip and joint means, largest maxima, lost frames summed, "
              f"and the runs that diverged (a tip more than {DIVERGED_MM:g} mm off)")  # fmt: skip
        print(_summary(rows))
    print(f"\n{time.perf_counter() - t_all:.0f} s in all, {torch.get_num_threads()} thread(s)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
