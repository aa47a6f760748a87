"""The ``torchtrack`` command line.

Every sub-command is a thin layer over library functions. User mistakes
(:class:`~torchtrack.errors.TorchtrackError`) are printed as one line and exit with
status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from torchtrack.errors import TorchtrackError

__all__ = ["main", "build_parser"]


def _cmd_validate(args: argparse.Namespace) -> int:
    from torchtrack.io import describe_session, open_session
    from torchtrack.io.preflight import check_trackable

    session = open_session(args.session, allow_outside_meshes=args.allow_outside_meshes)
    model = session.load_model()
    check_trackable(session, model)  # what track refuses, validate refuses
    for cam in session.camera_names:  # decode one frame per camera: catches unreadable videos early
        session.frame(cam, 0)
        session.background(cam)
        session.mask(cam, 0)
    session.ground_truth()
    print(describe_session(session))
    print(f"model: {len(model.part_names)} parts, {model.nodes_local.shape[0]} surface nodes")
    print("ok")
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from torchtrack.synth.generate import run_from_args

    out = run_from_args(args)
    print(f"wrote {out}")
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    import torch

    from torchtrack.config import load_config
    from torchtrack.pipeline import track_sessions

    config = load_config(args.config)  # validated before any work starts
    if args.threads is not None:
        if args.threads < 1:
            raise TorchtrackError(None, f"--threads must be at least 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    if args.no_progress:
        config = config.replace(output={"progress": False})
    if args.init is not None:
        config = config.replace(search={"init": args.init})
    sessions = [args.session, *args.more]
    if len(sessions) == 1:
        outs = [args.out]
    else:
        from pathlib import Path

        outs = [str(Path(args.out) / Path(s).resolve().name) for s in sessions]
    frames = None if args.frames is None else tuple(args.frames)
    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    infos = track_sessions(
        sessions, outs, config, overwrite=args.overwrite, device=args.device, dtype=dtype, frames=frames,
        config_source=args.config or "defaults", model=args.model,
    )
    for o, info in zip(outs, infos):
        c = info["frame_counts"]
        print(f"{o}: {c['tracked']} tracked, {c['predicted']} predicted-only, {c['lost']} lost "
              f"({info['timings']['frames_per_s']:.1f} frames/s)")
        if args.export:
            _export(o, args.export)
    return 0


_FORMATS = ("trc", "mot", "c3d", "bvh")


def _formats(text: str) -> tuple[str, ...]:
    fmts = tuple(f.strip().lower() for f in text.split(",") if f.strip())
    bad = [f for f in fmts if f not in _FORMATS]
    if bad or not fmts:
        raise argparse.ArgumentTypeError(
            f"unknown format(s) {', '.join(bad) or text!r}; choose from {', '.join(_FORMATS)}"
        )
    return fmts


def _export(results: str, formats: tuple[str, ...]) -> None:
    from torchtrack.export import export_results

    for fmt, path in export_results(results, formats).items():
        print(f"{fmt}: {path}")


def _cmd_export(args: argparse.Namespace) -> int:
    _export(args.results, args.to)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from torchtrack.evaluate import evaluate, format_evaluation
    from torchtrack.io.outputs import check_output_folder
    from torchtrack.io.results import atomic_write_text

    out = Path(args.json) if args.json else Path(args.results) / "eval.json"
    check_output_folder(out.parent, files=(out.name,))  # before the work, not after it
    ev = evaluate(args.session, args.results)
    print(format_evaluation(ev))
    atomic_write_text(out, ev.to_json())
    print(f"\nwrote {out}")
    return 0


def _cmd_calibration_import(args: argparse.Namespace) -> int:
    from pathlib import Path

    from torchtrack.camera import save_calibration
    from torchtrack.camera.importers import import_calibration

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise TorchtrackError(out, "exists; pass --overwrite to replace it")
    if out.is_dir():
        raise TorchtrackError(out, "is a folder: give the calibration file to write")
    first, *more = args.files
    rig = import_calibration(first, args.from_format, units=args.units, binning=args.binning, more=more)
    save_calibration(rig, out, metadata={"imported_from": [Path(f).name for f in args.files],
                                         "format": args.from_format})
    for name, (w, h), K in zip(rig.names, rig.sizes.tolist(), rig.K.tolist()):
        print(f"{name}: {w}x{h}, f = {K[0][0]:.1f} / {K[1][1]:.1f} px, centre ({K[0][2]:.1f}, {K[1][2]:.1f})")
    print(f"wrote {out} ({len(rig.names)} cameras)")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.real is not None:
        from torchtrack.demo_real import run_real_demo

        run_real_demo(args.real or None, args.workdir or "torchtrack-real-demo", frames=args.frames,
                      threads=args.threads)
        return 0
    from torchtrack.demo import run_demo

    run_demo(args.workdir or "torchtrack-demo", frames=args.frames or 120, size=tuple(args.size),
             config_path=args.config)
    return 0


_COMMAND_MODULES = {"import": "torchtrack.importer"}  # commands whose module is not torchtrack.<name>

_CONFIG_HELP = "TOML config, or a shipped config by name (default, fast, filmed); defaults when omitted"


def build_parser() -> argparse.ArgumentParser:
    from torchtrack import __version__

    parser = argparse.ArgumentParser(
        prog="torchtrack",
        description="Model-based 3D human motion capture from multi-camera occluding contours.",
    )
    parser.add_argument("--version", action="version", version=f"torchtrack {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("validate", help="check a session folder against the file contract")
    p.add_argument("session", help="session folder")
    p.add_argument(
        "--allow-outside-meshes", action="store_true", help="let mesh paths point outside the session folder"
    )
    p.set_defaults(func=_cmd_validate)

    from torchtrack.synth.generate import add_arguments

    p = sub.add_parser("synth", help="write a synthetic session with ground truth")
    add_arguments(p)
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("track", help="track a session (or several sharing model and rig, as one batch)")
    p.add_argument("session", help="session folder")
    p.add_argument("more", nargs="*", help="more sessions, tracked in the same batch")
    p.add_argument("--out", required=True, help="result folder (with several sessions: a parent folder)")
    p.add_argument("--config", help=_CONFIG_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace earlier results")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--frames", nargs=2, type=int, metavar=("START", "END"), help="frame range, END exclusive")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--threads", type=int, help="torch CPU threads (default: torch's choice; 1 is fastest on a busy machine)"
    )
    p.add_argument("--export", type=_formats, metavar="FORMATS", help="also export, e.g. trc,mot,c3d,bvh")
    p.add_argument(
        "--init", choices=("auto", "search", "given"),
        help="start pose: search it in the first frame ('search'), take the session's [initial] ('given'), or "
        "'auto' (the default: [initial] when it fits the first frame, else a search)",
    )
    p.add_argument("--model", metavar="URDF", help="track with this model (e.g. from 'torchtrack acquire')")
    p.add_argument("--max-memory", metavar="SIZE", help="stop with an error beyond this much memory, e.g. 8G")
    p.set_defaults(func=_cmd_track)

    p = sub.add_parser("export", help="export a result folder to TRC, MOT, C3D or BVH")
    p.add_argument("results", help="result folder written by 'torchtrack track'")
    p.add_argument("--to", type=_formats, default=_FORMATS, metavar="FORMATS", help="comma-separated: trc,mot,c3d,bvh")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("eval", help="errors of a result folder against the session's ground truth")
    p.add_argument("session", help="session folder with ground_truth/")
    p.add_argument("results", help="result folder written by 'torchtrack track'")
    p.add_argument("--json", help="where to write the JSON (default RESULTS/eval.json)")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("demo", help="render, track and evaluate the paper's groove experiment (--real: track "
                                    "Pose2Sim's filmed demo end to end)")
    p.add_argument("--workdir", help="folder for the session, results and figure (default torchtrack-demo, or "
                                     "torchtrack-real-demo with --real)")
    p.add_argument("--frames", type=int, help="frames (default 120; with --real, all 100)")
    p.add_argument("--size", nargs=2, type=int, default=(640, 480), metavar=("W", "H"))
    p.add_argument("--config", help=_CONFIG_HELP)
    p.add_argument("--real", nargs="?", const="", metavar="PATH",
                   help="import, model, track and export Pose2Sim's filmed demo (default PATH: the repository's "
                        "data/pose2sim-demo)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads, with --real (default 1)")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("calibration", help="calibration files: import another tool's")
    csub = p.add_subparsers(dest="calibration_command", required=True, metavar="ACTION")
    c = csub.add_parser("import", help="write another tool's calibration as calibration.toml")
    c.add_argument("files", nargs="+", metavar="FILE",
                   help="the calibration file (Qualisys .qca.txt; OpenCV .yml/.xml, intrinsics then extrinsics; "
                        "Pose2Sim or anipose .toml)")
    c.add_argument("--from", dest="from_format", required=True,
                   choices=("qualisys", "opencv", "pose2sim", "anipose"),
                   help="the file's format")
    c.add_argument("--out", required=True, help="the calibration.toml to write")
    c.add_argument("--units", choices=("mm", "m"), help="the file's translation unit (default: the format's own)")
    c.add_argument("--binning", type=int, default=1, help="Qualisys: the cameras' pixel binning (default 1)")
    c.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    c.set_defaults(func=_cmd_calibration_import)

    import importlib

    for name, text in (
        ("playback", "draw a result: overlays per camera, a free-viewpoint animation, kinematics plots"),
        ("batch", "track every session of an archive (resumable; local workers or Ray)"),
        ("sweep", "run a config sweep over sessions and rank the settings"),
        ("acquire", "estimate the subject's model from a session's images (the modelling phase)"),
        ("background", "estimate a session's background plate from its frames (no empty plate filmed)"),
        ("import", "write a session from filmed videos, another tool's calibration and a model"),
    ):
        mod = importlib.import_module(_COMMAND_MODULES.get(name, f"torchtrack.{name}"))  # heavy imports deferred
        p = sub.add_parser(name, help=text)
        mod.add_arguments(p)
        p.set_defaults(func=mod.run_from_args)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from torchtrack import limits

    env, limited = os.environ.get(limits.ENV_VAR), False
    try:
        limited = limits.apply_from(getattr(args, "max_memory", None))
        return int(args.func(args) or 0)
    except TorchtrackError as exc:
        print(f"torchtrack: error: {exc}", file=sys.stderr)
        return 2
    except (MemoryError, RuntimeError) as exc:
        message = limits.memory_error_message(exc)
        if message is None:
            raise
        print(f"torchtrack: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchtrack: interrupted", file=sys.stderr)
        return 130
    finally:
        if limited:  # main() called in-process: the next call starts unlimited, as a new process would
            limits.clear_memory_limit()
            if env is not None:
                os.environ[limits.ENV_VAR] = env


if __name__ == "__main__":
    raise SystemExit(main())
