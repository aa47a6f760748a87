"""``torchtrack acquire SESSION --out MODEL_DIR``: the modelling phase.

The subject's model is estimated from the session's images, starting from a template (the
session's own URDF, or ``--template``):

1. the session is tracked with the current model (``[initial]`` at frame 0, then the tracker);
2. the frames used are those given, or by default the tracked frames that lie farthest apart
   in joint space (farthest-point sampling, frame 0 first): limbs in many positions;
3. shape and the poses of those frames are fitted jointly to the observed outlines
   (:func:`torchtrack.acquire.fit.fit_shape`);
4. with ``rounds > 1``, steps 1 and 3 repeat with the fitted model, whose poses track better.

The standard deviation of each fitted value is the spread of the estimates from three
interleaved thirds of the frames (each refitted for shape with the poses held) divided by
sqrt(3): the standard error of their mean.

``MODEL_DIR`` receives ``subject.urdf`` (the template's links, joints, axes and limits with
fitted joint origins), ``meshes/<part>.obj`` and ``acquire.json``, written atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchtrack.acquire.fit import FitSettings, fit_shape, signed_outline_distance
from torchtrack.acquire.shape import N_SHAPE, STATIONS, part_dimensions, shape_space, write_model
from torchtrack.errors import ModelError, SessionError, TorchtrackError

__all__ = ["acquire", "observed_outlines", "select_frames", "add_arguments", "run_from_args"]

#: Frames used by default.
DEFAULT_FRAMES = 30


def observed_outlines(session, frames, evidence=None) -> tuple[torch.Tensor, np.ndarray]:
    """Signed distance maps of the observed silhouettes' outlines.

    Args:
        session: an opened session.
        frames: the T frame numbers.
        evidence: the :class:`~torchtrack.config.EvidenceSettings` of the background subtraction
            (threshold, colour, shadows; default its defaults).

    Returns:
        ``sdt: (T, C, H, W)`` float16 (pixels; infinite where a camera saw no silhouette or beyond
        64 px of its box; half precision keeps 0.02 px near the outline, where the fit samples it) and
        ``area: (T, C)`` silhouette areas (pixels).
    """
    from torchtrack.config import EvidenceSettings
    from torchtrack.evidence.silhouette import session_background_model, subtract_background

    ev = EvidenceSettings() if evidence is None else evidence
    C = len(session.camera_names)
    W = max(session.camera_size(c)[0] for c in range(C))
    H = max(session.camera_size(c)[1] for c in range(C))
    sdt = torch.full((len(frames), C, H, W), float("inf"), dtype=torch.float16)
    area = np.zeros((len(frames), C))
    bgs = []
    for c in range(C):
        bgs.append(session_background_model(session, c, ev))
    for i, k in enumerate(frames):
        for c in range(C):
            if session.has_masks:
                mask = session.mask(c, int(k))
            elif bgs[c] is None:
                raise SessionError(session.root, f"camera {session.camera_names[c]!r} has no background and no masks")
            else:
                _, m = subtract_background(torch.from_numpy(session.frame(c, int(k), colour=ev.colour)), bgs[c])
                mask = m.numpy()
            h, w = mask.shape
            area[i, c] = float(mask.sum())
            sdt[i, c, :h, :w] = torch.from_numpy(signed_outline_distance(mask))
    return sdt, area


def select_frames(q: np.ndarray, n: int, candidates: np.ndarray | None = None) -> np.ndarray:
    """Farthest-point sampling of ``n`` frames in joint space (radians), starting from the first.

    Args:
        q: (T, D) tracked joint values.
        n: how many frames.
        candidates: (T,) bool, the frames that may be chosen (default all).

    Returns:
        Sorted frame indices into ``q``.
    """
    idx = np.flatnonzero(np.ones(len(q), bool) if candidates is None else candidates)
    if len(idx) <= n:
        return idx
    chosen = [idx[0]]
    d = np.linalg.norm(q[idx] - q[idx[0]], axis=1)
    d[0] = -1.0
    for _ in range(n - 1):
        j = int(np.argmax(d))
        if d[j] < 0:
            break
        chosen.append(idx[j])
        d = np.minimum(d, np.linalg.norm(q[idx] - q[idx[j]], axis=1))
        d[j] = -1.0  # equal poses are all taken before any is taken twice
    return np.sort(np.array(chosen))


def _track(session_dir, urdf: Path, end: int, workdir: Path, tag: str, config) -> tuple[np.ndarray, list[str]]:
    """Track frames ``0..end`` with the model ``urdf`` under ``config``: joint values (end, D) and per-frame status."""
    from torchtrack.io.results import read_joints_csv
    from torchtrack.pipeline import track_sessions

    config = config.replace(output={"progress": False, "tensorboard": False})
    out = workdir / f"track-{tag}"
    (info,) = track_sessions([session_dir], [out], config, frames=(0, end), model=urdf, dtype=torch.float32)
    joints = read_joints_csv(out / "joints.csv", error=TorchtrackError)
    return np.asarray(joints.q, dtype=np.float64), [f["status"] for f in info["frames"]]


def _write_atomic(out: Path, overwrite: bool, fill) -> None:
    """Create ``out`` by ``fill(tmp)`` into a temporary folder beside it, then rename; an existing ``out`` is
    replaced only with ``overwrite`` and only when it holds an ``acquire.json``."""
    if out.exists():
        if not overwrite:
            raise TorchtrackError(out, "exists; pass --overwrite to replace it")
        if not (out / "acquire.json").is_file():
            raise TorchtrackError(out, "exists and is not an acquired model folder; refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial.", dir=out.parent))
    old = None
    try:
        fill(tmp)
        if out.exists():
            old = out.with_name(f".{out.name}.old.{os.getpid()}")
            os.replace(out, old)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _searched_start(session, model, cameras, root, cfg) -> torch.Tensor:
    """(D,) frame 0's pose by the pose search (:func:`~torchtrack.search.find_start`) on its silhouettes."""
    from torchtrack.evidence.silhouette import session_background_model, subtract_background
    from torchtrack.search import find_start

    sils = []
    for c in range(len(session.camera_names)):
        if session.has_masks:
            sils.append(torch.as_tensor(session.mask(c, 0)) > 0.5)
            continue
        frame = torch.from_numpy(session.frame(c, 0, colour=cfg.evidence.colour)).float()
        sils.append(subtract_background(frame, session_background_model(session, c, cfg.evidence))[1])
    q, _ = find_start(model, cameras, root, sils, cfg.search, None, mode="search")
    return q.to(torch.float64)


def acquire(
    session_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    frames: tuple[int, int] | None = None,
    template: str | os.PathLike | None = None,
    symmetric: bool = True,
    overwrite: bool = False,
    n_frames: int = DEFAULT_FRAMES,
    rounds: int = 1,
    settings: FitSettings | None = None,
    config=None,
    progress: bool = True,
) -> dict:
    """Estimate the subject's model from a session's images and write it to ``out``.

    Args:
        session_dir: the session folder.
        out: the model folder to write (``subject.urdf``, ``meshes/``, ``acquire.json``).
        frames: ``(start, end)`` frame range to take the frames from (end exclusive; default the session).
        template: the template URDF (default: the session's model).
        symmetric: left and right parts share their segment lengths.
        overwrite: replace an existing model folder written by this command.
        n_frames: how many frames of the range are used (farthest apart in joint space).
        rounds: track-then-fit rounds.
        settings: the fit's settings (default :class:`~torchtrack.acquire.fit.FitSettings`).
        config: the :class:`~torchtrack.config.TrackerConfig` of the tracking and the background
            subtraction (default its defaults; ``configs/filmed.toml`` for colour footage).
        progress: print one line per step.

    Returns:
        The content of ``acquire.json``.
    """
    from torchtrack.config import TrackerConfig
    from torchtrack.io import open_session
    from torchtrack.model import BodyModel

    settings = FitSettings() if settings is None else settings
    config = TrackerConfig() if config is None else config
    t_start, cpu_start = time.perf_counter(), time.process_time()
    out = Path(out)
    if out.exists() and not overwrite:
        raise TorchtrackError(out, "exists; pass --overwrite to replace it")
    session = open_session(session_dir)
    template_path = Path(template).resolve() if template is not None else session.urdf_path
    if template is not None and not template_path.is_file():
        raise ModelError(template_path, "template URDF not found")
    model = BodyModel.from_urdf(
        template_path, root=None if template is not None else session.root, node_budget=400, dtype=torch.float64
    )
    for name in session.initial:
        if name not in model.joint_names:
            raise SessionError(
                session.root / "session.toml",
                f"[initial] names joint {name!r}, which the template {template_path} lacks",
            )
    start, end = (0, session.n_frames) if frames is None else (int(frames[0]), int(frames[1]))
    if not 0 <= start < end <= session.n_frames:
        raise TorchtrackError(session.root, f"frame range {start}..{end} is outside 0..{session.n_frames}")
    space = shape_space(model, symmetric=symmetric)
    cameras = session.cameras.to(dtype=torch.float64)
    root = torch.as_tensor(session.root_pose(), dtype=torch.float64)
    say = print if progress else (lambda *a, **k: None)

    theta = torch.zeros(space.n_parts, N_SHAPE, dtype=torch.float64)
    timings: dict[str, float] = {"first_frame_s": 0.0, "tracking_s": 0.0, "outlines_s": 0.0, "fit_s": 0.0}
    with tempfile.TemporaryDirectory(prefix="torchtrack-acquire-") as work:
        work = Path(work)
        urdf = template_path
        if start == 0:
            # a first shape from frame 0, whose pose [initial] gives: the tracker then keeps the limbs
            t0 = time.perf_counter()
            sdt0, _ = observed_outlines(session, [0], config.evidence)
            if session.initial:
                q_init = torch.as_tensor(session.initial_q(), dtype=torch.float64)[None]
            else:  # no [initial]: the pose search finds frame 0's pose with the template
                q_init = _searched_start(session, model, cameras, root, config)[None]
            quick = dataclasses.replace(
                settings, rounds=min(settings.rounds, 3), iterations=min(settings.iterations, 20)
            )
            first = fit_shape(model, space, cameras, root, sdt0, q_init, theta, quick)
            theta = first.theta
            urdf = write_model(model, space, theta, work / "model-first", urdf_name="subject.urdf")
            timings["first_frame_s"] = time.perf_counter() - t0
            say("frame 0: outline residual per camera "
                + ", ".join(f"{c} {r:.2f} px" for c, r in zip(session.camera_names, first.residual_px.tolist())))
        used = None
        for rnd in range(max(1, rounds)):
            t0 = time.perf_counter()
            q_track, status = _track(session.root, urdf, end, work, str(rnd), config)
            timings["tracking_s"] += time.perf_counter() - t0
            if used is None:
                ok = np.array([s != "lost" for s in status])
                ok[:start] = False
                if not ok.any():
                    ok[start:end] = True
                used = select_frames(q_track, n_frames, ok)
                t0 = time.perf_counter()
                sdt, area = observed_outlines(session, used, config.evidence)
                timings["outlines_s"] += time.perf_counter() - t0
            q0 = torch.as_tensor(q_track[used], dtype=torch.float64)
            t0 = time.perf_counter()
            fit = fit_shape(model, space, cameras, root, sdt, q0, theta, settings)
            timings["fit_s"] += time.perf_counter() - t0
            theta = fit.theta
            say(f"round {rnd + 1}: outline residual per camera "
                + ", ".join(f"{c} {r:.2f} px" for c, r in zip(session.camera_names, fit.residual_px.tolist())))
            if rnd + 1 < rounds:
                urdf = write_model(model, space, theta, work / f"model-{rnd}", urdf_name="subject.urdf")

        # spread of the estimate: thirds of the frames, shape refitted with the poses held
        t0 = time.perf_counter()
        parts = []
        for g in range(3):
            w = torch.zeros(len(used), dtype=torch.float64)
            w[g::3] = 1.0
            if w.sum() == 0:
                continue
            sub = fit_shape(
                model, space, cameras, root, sdt, fit.q, theta,
                dataclasses.replace(settings, rounds=1, iterations=min(settings.iterations, 15)), hold_q=True,
                frame_weight=w,
            )
            parts.append(sub.theta)
        timings["spread_s"] = time.perf_counter() - t0
    spread = torch.stack(parts).std(0) / math.sqrt(len(parts)) if len(parts) > 1 else torch.zeros_like(theta)

    dims = part_dimensions(space, theta)
    result_parts = {}
    for p, name in enumerate(space.part_names):
        s = torch.exp(theta[p])
        sd = (s * spread[p]).tolist()  # d exp(x) = exp(x) dx
        d = dims[name]
        result_parts[name] = {
            "estimated": bool(fit.estimated[p]),
            "outline_points": int(fit.points[p]),
            "length_scale": float(s[0]), "length_scale_std": sd[0],
            "girth_scale": [float(v) for v in s[1:]], "girth_scale_std": sd[1:],
            "length_mm": d["length_mm"], "length_mm_std": d["length_mm"] * float(spread[p, 0]),
            "radius_mm": [d[f"radius_{k}_mm"] for k in range(3)],
            "radius_mm_std": [d[f"radius_{k}_mm"] * float(spread[p, k + 1]) for k in range(3)],
            "length_tied_with": [space.part_names[o] for o in range(space.n_parts)
                                 if o != p and space.length_group[o] == space.length_group[p]],
        }
    missing = [n for p, n in enumerate(space.part_names) if not fit.estimated[p]]
    timings["total_s"] = time.perf_counter() - t_start
    timings["cpu_s"] = time.process_time() - cpu_start  # this process's CPU time, all its threads
    info = {
        "session": str(session.root),
        "template": str(template_path),
        "frames": [int(k) for k in used],
        "symmetric": bool(symmetric),
        "rounds": int(rounds),
        "residual_px": {c: float(r) for c, r in zip(session.camera_names, fit.residual_px.tolist())},
        "not_estimated": missing,
        "parts": result_parts,
        "stations": list(STATIONS),
        "timings": timings,
    }
    if missing:
        say(f"could not estimate {', '.join(missing)} (too little of their outline seen apart): template kept")

    def fill(tmp: Path) -> None:
        write_model(model, space, theta, tmp / "model", urdf_name="subject.urdf")
        for item in (tmp / "model").iterdir():
            os.replace(item, tmp / item.name)
        (tmp / "model").rmdir()
        (tmp / "acquire.json").write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")

    _write_atomic(out, overwrite, fill)
    return info


# ---------------------------------------------------------------------------- command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``torchtrack acquire`` arguments."""
    p.add_argument("session", help="session folder (an acquisition protocol, or any tracked session)")
    p.add_argument("--out", required=True, help="model folder to write: subject.urdf, meshes/, acquire.json")
    p.add_argument("--frames", nargs=2, type=int, metavar=("A", "B"), help="take the frames from A..B (B exclusive)")
    p.add_argument("--template", help="template URDF (default: the session's model)")
    p.add_argument(
        "--symmetric", action=argparse.BooleanOptionalAction, default=True,
        help="left and right parts share their segment lengths (default: on)",
    )
    p.add_argument("--n-frames", type=int, default=DEFAULT_FRAMES, help=f"frames used (default {DEFAULT_FRAMES})")
    p.add_argument("--overwrite", action="store_true", help="replace a model folder written earlier")
    p.add_argument("--silhouette-weight", type=float, default=FitSettings.silhouette_weight,
                   help="weight of the soft-silhouette term in the fit's last round (default "
                        f"{FitSettings.silhouette_weight:g}: outlines only)")
    p.add_argument("--config", help="TOML config of the tracking and the background subtraction, or a shipped "
                                     "config by name (default, fast, filmed); defaults when omitted")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")


def run_from_args(args: argparse.Namespace) -> int:
    """Run :func:`acquire` from parsed arguments and print a summary."""
    if args.threads < 1:
        raise TorchtrackError(None, f"--threads must be at least 1, got {args.threads}")
    if args.n_frames < 1:
        raise TorchtrackError(None, f"--n-frames must be at least 1, got {args.n_frames}")
    if not (math.isfinite(args.silhouette_weight) and args.silhouette_weight >= 0):
        raise TorchtrackError(None, f"--silhouette-weight must be >= 0, got {args.silhouette_weight}")
    from torchtrack.config import load_config

    config = load_config(args.config)  # validated before any work starts
    torch.set_num_threads(args.threads)
    info = acquire(
        args.session, args.out, frames=None if args.frames is None else tuple(args.frames),
        template=args.template, symmetric=args.symmetric, overwrite=args.overwrite, n_frames=args.n_frames,
        settings=FitSettings(silhouette_weight=args.silhouette_weight), config=config,
    )
    for name, p in info["parts"].items():
        flag = "" if p["estimated"] else "  (not estimated: template kept)"
        r = ", ".join(f"{v:.1f}" for v in p["radius_mm"])
        print(f"{name:>14}: length {p['length_mm']:.1f} +- {p['length_mm_std']:.1f} mm, radii {r} mm{flag}")
    print(f"wrote {Path(args.out) / 'subject.urdf'} ({len(info['frames'])} frames, "
          f"{info['timings']['total_s']:.1f} s)")
    return 0
