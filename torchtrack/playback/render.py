"""Writing a playback (:func:`render_playback`) and the ``torchtrack playback`` command."""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from torchtrack._files import atomic_target
from torchtrack.errors import TorchtrackError
from torchtrack.playback.inputs import landmark_links, load_playback
from torchtrack.playback.kinematics import kinematics_figure, kinematics_series
from torchtrack.playback.model_view import ModelRenderer, _skeleton_edges
from torchtrack.playback.overlay import OverlayRenderer, draw_overlay

__all__ = ["PlaybackReport", "render_playback", "add_arguments", "run_from_args"]

_WHAT = ("overlay", "model", "kinematics")


# ----------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------
def _rate(fps: float) -> Fraction:
    return Fraction(float(fps)).limit_denominator(1001)


@contextmanager
def _video(path: Path, fps: float, crf: int = 20) -> Iterator[Callable[[np.ndarray], None]]:
    """``with _video(path, fps) as add: add(rgb)...``: an H.264 MP4 (yuv420p) written atomically."""
    import av

    with atomic_target(path, suffix=".mp4") as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
        stream = None

        def add(rgb: np.ndarray) -> None:
            nonlocal stream
            if stream is None:
                h, w = rgb.shape[:2]
                stream = container.add_stream("libx264", rate=_rate(fps))
                stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
                stream.options = {"crf": str(crf)}
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)

        yield add
        if stream is None:
            raise ValueError(f"{path}: no frames to write")
        for packet in stream.encode():
            container.mux(packet)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    with atomic_target(path, suffix=".png") as tmp:
        Image.fromarray(np.ascontiguousarray(rgb)).save(tmp, format="PNG")


def _safe_name(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


@dataclass
class PlaybackReport:
    """What :func:`render_playback` wrote.

    Attributes:
        folder: ``OUT/playback``.
        files: every file written.
        frames: the frames drawn (in the videos, or the stills alone with ``video=False``).
        seconds: wall-clock seconds per stage: ``overlay`` (re-deriving and drawing every camera),
            ``model`` (rendering), ``encode`` (video encoding and PNG writing), ``kinematics``.
        frames_drawn: frames drawn per stage.
    """

    folder: Path
    files: list[Path] = field(default_factory=list)
    frames: list[int] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    frames_drawn: dict[str, int] = field(default_factory=dict)

    def per_frame(self, stage: str) -> float | None:
        """Seconds per frame of a stage (``None`` if it drew nothing)."""
        n = self.frames_drawn.get(stage, 0)
        return self.seconds.get(stage, 0.0) / n if n else None


def render_playback(
    session_dir: str | os.PathLike,
    result_dir: str | os.PathLike,
    *,
    frames: tuple[int, int] | None = None,
    cameras: Sequence[str] | None = None,
    links: Sequence[str] | None = None,
    stills: Sequence[int] | None = None,
    video: bool = True,
    fps: float | None = None,
    overwrite: bool = False,
    view: tuple[float, float] | None = None,
    elevation: float = 15.0,
    view_size: tuple[int, int] = (640, 480),
    what: Sequence[str] = _WHAT,
    progress: bool = False,
) -> PlaybackReport:
    """Write the playback of a result folder into ``result_dir/playback/``.

    Args:
        session_dir: the session that was tracked.
        result_dir: the result folder of ``torchtrack track``.
        frames: ``(start, end)`` frame range, end exclusive (default: every frame of the result).
        cameras: cameras to overlay (default: all).
        links: links to plot (default: :func:`landmark_links`).
        stills: frames written as PNG (default: the first, middle and last of the range).
        video: write the MP4s (else only the stills and plots).
        fps: frame rate of the videos (default: the session's).
        overwrite: replace files from an earlier playback.
        view: fixed ``(azimuth, elevation)`` in degrees of the model animation (azimuth from world +x
            towards +y, see :meth:`ModelRenderer.camera`); default: one turn over the range from
            azimuth 0 at ``elevation``.
        elevation: elevation of the orbit, degrees.
        view_size: ``(width, height)`` of the model animation.
        what: any of ``"overlay"``, ``"model"``, ``"kinematics"``.
        progress: show a progress bar.

    Raises:
        TorchtrackError: bad inputs (see :func:`load_playback`), an unknown camera or link, a frame
            range or still outside the result, a file that exists without ``overwrite``.
    """
    inputs = load_playback(session_dir, result_dir)
    s = inputs.session
    rf = inputs.frames
    what = tuple(what)
    bad = [w for w in what if w not in _WHAT]
    if bad or not what:
        raise TorchtrackError(None, f"unknown output {bad[0] if bad else ''!r}; choose from {', '.join(_WHAT)}")
    if frames is None:
        lo, hi = int(rf[0]), int(rf[-1]) + 1
    else:
        lo, hi = int(frames[0]), int(frames[1])
        if not (rf[0] <= lo < hi <= rf[-1] + 1):
            raise TorchtrackError(
                inputs.result / "joints.csv",
                f"frame range {lo}..{hi} is outside the result's frames {rf[0]}..{rf[-1] + 1}",
            )
    sel_frames = [int(f) for f in rf if lo <= f < hi]
    if not sel_frames:
        raise TorchtrackError(inputs.result / "joints.csv", f"holds no frame in {lo}..{hi}")
    if stills is None:
        stills = sorted({sel_frames[0], sel_frames[len(sel_frames) // 2], sel_frames[-1]})
    stills = sorted({int(k) for k in stills})
    off = [k for k in stills if k not in sel_frames]
    if off:
        raise TorchtrackError(inputs.result / "joints.csv", f"still frame {off[0]} is not a result frame in {lo}..{hi}")
    cams = tuple(s.camera_names if cameras is None else cameras)
    for c in cams:
        if c not in s.camera_names:
            raise TorchtrackError(
                s.root / "calibration.toml", f"no camera named {c!r}; cameras are {', '.join(s.camera_names)}"
            )
    links = tuple(landmark_links(s.urdf) if links is None else links)
    for name in links:
        if name not in inputs.links.link_names:
            raise TorchtrackError(
                inputs.result / "links.csv", f"no link {name!r}; links are {', '.join(inputs.links.link_names)}"
            )
    fps = s.fps if fps is None else float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise TorchtrackError(None, f"--fps must be a positive number, got {fps}")
    w, h = int(view_size[0]), int(view_size[1])
    if w < 16 or h < 16 or w * h > 1 << 26:
        raise TorchtrackError(None, f"the view size must be at least 16x16 pixels and at most 64 Mpx, got {w}x{h}")

    folder = inputs.result / "playback"
    plan: list[Path] = []
    if "overlay" in what:
        for c in cams:
            if video:
                plan.append(folder / f"overlay_{_safe_name(c)}.mp4")
            plan += [folder / f"overlay_{_safe_name(c)}_{k:06d}.png" for k in stills]
    if "model" in what:
        if video:
            plan.append(folder / "model.mp4")
        plan += [folder / f"model_{k:06d}.png" for k in stills]
    if "kinematics" in what:
        plan += [folder / f"kinematics_{_safe_name(n)}.png" for n in links]
    if len(set(plan)) != len(plan):
        raise TorchtrackError(folder, "two cameras or links share a file name after sanitising")
    if not overwrite:
        exists = next((p for p in plan if p.exists()), None)
        if exists is not None:
            raise TorchtrackError(exists, "exists; pass --overwrite to replace the playback")

    report = PlaybackReport(folder, frames=sel_frames if video else list(stills))
    drawn = sel_frames if video else list(stills)
    still_set = set(stills)
    folder.mkdir(parents=True, exist_ok=True)

    def bar(total: int, desc: str):
        from tqdm.auto import tqdm

        return tqdm(total=total, desc=desc, unit="frame", disable=not progress)

    if "overlay" in what:
        renderer = OverlayRenderer(inputs, cams)
        sizes = {c: s.camera_size(c) for c in cams}
        t_draw = t_io = 0.0
        with ExitStack() as stack, bar(len(drawn), "overlays") as pbar:
            sinks = {}
            if video:
                for c in cams:
                    p = folder / f"overlay_{_safe_name(c)}.mp4"
                    sinks[c] = stack.enter_context(_video(p, fps))
            for k in drawn:
                t0 = time.perf_counter()
                images = {ov.camera: draw_overlay(ov, renderer.part_names, sizes[ov.camera], s.fps)
                          for ov in renderer.analyse(k)}
                t1 = time.perf_counter()
                for c in cams:
                    if video:
                        sinks[c](images[c])
                    if k in still_set:
                        p = folder / f"overlay_{_safe_name(c)}_{k:06d}.png"
                        _write_png(p, images[c])
                        report.files.append(p)
                t_draw += t1 - t0
                t_io += time.perf_counter() - t1
                pbar.update(1)
        if video:
            report.files += [folder / f"overlay_{_safe_name(c)}.mp4" for c in cams]
        report.seconds["overlay"] = t_draw
        report.seconds["encode"] = report.seconds.get("encode", 0.0) + t_io
        report.frames_drawn["overlay"] = len(drawn)
        model = renderer.model
    else:
        model = None

    if "model" in what:
        if model is None:
            import torch

            model = s.load_model(node_budget=4, dtype=torch.float64)
        lt = inputs.links
        gt = s.ground_truth()
        gtl = None if gt is None else gt.links
        mr = ModelRenderer(model, lt.link_names, (w, h), edges=None)
        poses = lt.poses()
        rows = {int(f): i for i, f in enumerate(lt.frames)}
        mr.fit(poses[[rows[k] for k in sel_frames]])
        if gtl is not None:
            mr.edges = _skeleton_edges(s.urdf, gtl.link_names)
            gt_rows = {int(f): i for i, f in enumerate(gtl.frames)}
            gt_poses = gtl.poses()
        t_draw = t_io = 0.0
        n = len(sel_frames)
        with ExitStack() as stack, bar(len(drawn), "model") as pbar:
            add = stack.enter_context(_video(folder / "model.mp4", fps)) if video else None
            for k in drawn:
                t0 = time.perf_counter()
                i = sel_frames.index(k)
                az, el = view if view is not None else (360.0 * i / max(n, 1), elevation)
                skel = gt_poses[gt_rows[k]] if gtl is not None and k in gt_rows else None
                text = [f"frame {k}  t {k / s.fps:.2f} s", f"azimuth {az % 360:.0f}  elevation {el:.0f}"]
                if skel is not None:
                    text.append("white: ground-truth skeleton")
                img = mr.render(poses[rows[k]], az, el, skeleton=skel, lines=text)
                t1 = time.perf_counter()
                if add is not None:
                    add(img)
                if k in still_set:
                    p = folder / f"model_{k:06d}.png"
                    _write_png(p, img)
                    report.files.append(p)
                t_draw += t1 - t0
                t_io += time.perf_counter() - t1
                pbar.update(1)
        if video:
            report.files.append(folder / "model.mp4")
        report.seconds["model"] = t_draw
        report.seconds["encode"] = report.seconds.get("encode", 0.0) + t_io
        report.frames_drawn["model"] = len(drawn)

    if "kinematics" in what and links:
        t0 = time.perf_counter()
        for name, series in kinematics_series(inputs, links, (lo, hi)).items():
            p = folder / f"kinematics_{_safe_name(name)}.png"
            fig = kinematics_figure(series)
            with atomic_target(p, suffix=".png") as tmp:
                fig.savefig(tmp, format="png")
            report.files.append(p)
        report.seconds["kinematics"] = time.perf_counter() - t0
    return report


# ----------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------
def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated names, got {text!r}")
    return names


def _frame_list(text: str) -> tuple[int, ...]:
    if text.strip().lower() == "none":
        return ()
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated frame numbers or 'none', got {text!r}") from None


def _what(text: str) -> tuple[str, ...]:
    names = _names(text)
    bad = [n for n in names if n not in _WHAT]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown output(s) {', '.join(bad)}; choose from {', '.join(_WHAT)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command's arguments."""
    parser.add_argument("session", help="session folder that was tracked")
    parser.add_argument("out", help="result folder written by 'torchtrack track' (output goes to OUT/playback/)")
    parser.add_argument("--frames", nargs=2, type=int, metavar=("START", "END"), help="frame range, END exclusive")
    parser.add_argument(
        "--cameras", type=_names, metavar="NAMES", help="comma-separated cameras to overlay (default all)"
    )
    parser.add_argument(
        "--links", type=_names, metavar="NAMES",
        help="comma-separated links to plot (default: the landmarks, e.g. fingertips and chin)",
    )
    parser.add_argument(
        "--stills", type=_frame_list, metavar="FRAMES",
        help="comma-separated frames written as PNG, or 'none' (default: first, middle and last)",
    )
    parser.add_argument("--only", type=_what, metavar="WHAT", help="comma-separated subset of overlay,model,kinematics")
    parser.add_argument("--no-video", action="store_true", help="write only the stills and plots, no MP4")
    parser.add_argument("--fps", type=float, help="frame rate of the videos (default: the session's)")
    parser.add_argument(
        "--view", nargs=2, type=float, metavar=("AZIMUTH", "ELEVATION"),
        help="fixed viewpoint of the model animation, degrees (azimuth from world +x towards +y; default: one orbit)",
    )
    parser.add_argument(
        "--view-size", nargs=2, type=int, default=(640, 480), metavar=("W", "H"), help="model animation size"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace files of an earlier playback")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_from_args(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    report = render_playback(
        args.session, args.out, frames=None if args.frames is None else tuple(args.frames), cameras=args.cameras,
        links=args.links, stills=args.stills, video=not args.no_video, fps=args.fps, overwrite=args.overwrite,
        view=None if args.view is None else tuple(args.view), view_size=tuple(args.view_size),
        what=args.only or _WHAT, progress=not args.no_progress,
    )
    print(f"wrote {len(report.files)} files to {report.folder}")
    for stage, label in (("overlay", "overlays"), ("model", "model animation")):
        per = report.per_frame(stage)
        if per is not None:
            print(f"{label}: {1000 * per:.1f} ms/frame over {report.frames_drawn[stage]} frames")
    if report.seconds.get("encode"):
        print(f"encoding and writing: {report.seconds['encode']:.2f} s")
    return 0
