"""``torchtrack import VIDEOS_DIR --calibration FILE --model URDF --out SESSION``: a filmed session.

Writes a session folder (:doc:`docs/session-format.md`) from a folder of videos, one per camera, a
calibration of another tool (:mod:`torchtrack.camera.importers`) and a subject model:

* ``videos/<cam>.mp4``, copied (a session reads no file outside its folder), one per camera of the calibration. A
  video belongs to the camera of its file name, or, when no name matches, to the camera whose
  number it carries (``cam1.mp4`` is ``cam01``'s). A camera without a video, or a video without a
  camera, is refused, naming both lists.
* ``calibration.toml``, the calibration read and checked. A video whose size differs from its
  camera's is refused, except one of the camera's height whose width is off by less than 1 %:
  such a video was resampled horizontally from the calibrated width (the Pose2Sim demo's 1080-wide
  cam01 and cam02 of a 1088-wide calibration match their extrinsics pictures resampled better than
  any crop), and the camera's ``fx`` and ``cx`` are scaled by the ratio, which the calibration's
  ``[metadata]`` and the command's output state.
* with ``--scale S`` (0 < S < 1), the videos are re-encoded at S times their size instead (area
  resampling, H.264 at a constant quality, colour kept) and every camera's intrinsics scaled with
  them (``f' = f s``, ``c' = (c + 1/2) s - 1/2`` on each axis, ``s`` the exact ratio of the integer
  sizes); the distortion, in normalised coordinates, is unchanged. Tracking cost grows with the
  pixels a silhouette covers: a 1080x1920 portrait at ``--scale 0.5`` costs about a quarter.
* ``model/``, the URDF's folder (the URDF and its meshes), copied.
* ``session.toml``: the frame rate of the videos (which must agree, and whose frame counts must
  agree), or ``--fps``; no ``[initial]`` (the tracker searches the start).

No background is written: ``torchtrack background SESSION --stills ...`` estimates one. The folder is
built beside ``--out`` and renamed onto it when complete, so an interrupted import leaves nothing.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import tempfile
from pathlib import Path

from torchtrack.errors import TorchtrackError

__all__ = ["add_arguments", "run_from_args", "import_session"]

#: a video whose width differs by less than this fraction from its camera's is taken as resampled
MAX_RESAMPLE = 0.01


def add_arguments(p: argparse.ArgumentParser) -> None:
    from torchtrack.camera.importers import FORMATS

    p.add_argument("videos", help="a folder of videos, one <camera>.mp4 per camera")
    p.add_argument("--calibration", required=True, nargs="+", metavar="FILE", help="the rig's calibration file(s)")
    p.add_argument("--from", dest="from_format", default="pose2sim", choices=FORMATS,
                   help="the calibration's format (default pose2sim: a calibration.toml)")
    p.add_argument("--units", choices=("mm", "m"), help="the calibration's translation unit")
    p.add_argument("--model", required=True, help="the subject's URDF (its folder, with the meshes, is copied)")
    p.add_argument("--out", required=True, help="the session folder to write")
    p.add_argument("--fps", type=float, help="the frame rate, when the videos' is wrong")
    p.add_argument("--scale", type=float, default=1.0,
                   help="re-encode the videos at this fraction of their size, with the intrinsics scaled (default 1: "
                        "copied as they are)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def _number(name: str) -> int | None:
    digits = re.findall(r"\d+", name)
    return int(digits[-1]) if digits else None


def _match(cameras: tuple[str, ...], videos: dict[str, Path], folder: Path) -> dict[str, Path]:
    out = {c: videos[c] for c in cameras if c in videos}
    rest_c = [c for c in cameras if c not in out]
    rest_v = {s: p for s, p in videos.items() if p not in out.values()}
    by_number = {}
    for s, p in rest_v.items():
        n = _number(s)
        if n is not None:
            by_number.setdefault(n, []).append(p)
    for c in rest_c:
        n = _number(c)
        if n is not None and len(by_number.get(n, [])) == 1:
            out[c] = by_number.pop(n)[0]
    missing = [c for c in cameras if c not in out]
    extra = sorted(p.name for p in videos.values() if p not in out.values())
    if missing or extra:
        raise TorchtrackError(folder, f"videos and cameras do not pair up: cameras {list(cameras)}, videos "
                                      f"{sorted(p.name for p in videos.values())} (unpaired: cameras {missing}, "
                                      f"videos {extra})")
    return out


def _scaled_size(w: int, h: int, scale: float) -> tuple[int, int]:
    """The even size nearest ``scale`` times ``(w, h)`` (H.264's 4:2:0 needs even sides)."""
    return max(2, 2 * round(w * scale / 2)), max(2, 2 * round(h * scale / 2))


def _reencode(src: Path, dst: Path, size: tuple[int, int], fps: float) -> int:
    """Re-encode ``src`` at ``size`` (area resampling, colour kept) into ``dst``; returns the frames written."""
    import av

    from torchtrack.io.frames import _rate

    n = 0
    with av.open(str(src)) as inp, av.open(str(dst), mode="w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=_rate(fps))
        stream.width, stream.height = size
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "12", "preset": "fast"}
        for frame in inp.decode(inp.streams.video[0]):
            small = frame.reformat(width=size[0], height=size[1], format="yuv420p", interpolation="AREA")
            small.pts = None
            for packet in stream.encode(small):
                out.mux(packet)
            n += 1
        for packet in stream.encode():
            out.mux(packet)
    return n


def import_session(videos: str | os.PathLike, calibration: list[str], fmt: str, model: str | os.PathLike,
                   out: str | os.PathLike, *, units: str | None = None, fps: float | None = None,
                   overwrite: bool = False, scale: float = 1.0) -> list[str]:
    """Write the session (see the module) and return the lines that say what was decided."""
    import tomli_w
    import torch

    from torchtrack.camera import Cameras, save_calibration
    from torchtrack.camera.importers import import_calibration
    from torchtrack.io.frames import FrameError, VideoReader

    videos, model, out = Path(videos), Path(model), Path(out)
    if not (0 < scale <= 1):
        raise TorchtrackError(None, f"--scale must be in (0, 1], got {scale}")
    if out.exists() and not overwrite:
        raise TorchtrackError(out, "exists; pass --overwrite to replace it")
    if not videos.is_dir():
        raise TorchtrackError(videos, "not a folder of videos")
    if not model.is_file():
        raise TorchtrackError(model, "no such URDF")
    files = {p.stem: p for p in sorted(videos.iterdir()) if p.suffix.lower() == ".mp4" and not p.name.startswith(".")}
    others = sorted(p.name for p in videos.iterdir() if p.is_file() and p.suffix.lower() in (".avi", ".mov", ".mkv",
                                                                                               ".webm"))
    if not files:
        hint = f" ({', '.join(others)}: remux them to MP4, e.g. ffmpeg -i X -c copy X.mp4)" if others else ""
        raise TorchtrackError(videos, f"no .mp4 video{hint}")
    first, *more = calibration
    rig = import_calibration(first, fmt, units=units, more=more)
    pairs = _match(rig.names, files, videos)
    said, K = [], rig.K.clone()
    counts, rates, sizes = {}, {}, []
    for i, cam in enumerate(rig.names):
        try:
            reader = VideoReader(pairs[cam])  # probes the stream: size, rate, frame count
        except FrameError as e:
            raise TorchtrackError(e.path, e.problem) from None
        (w, h), (cw, ch) = reader.size, tuple(int(v) for v in rig.sizes[i].tolist())
        counts[cam], rates[cam] = reader.n_frames, reader.fps
        sizes.append((w, h))
        if (w, h) != (cw, ch):
            if h == ch and abs(w - cw) < MAX_RESAMPLE * cw:
                K[i, 0, :] *= w / cw
                said.append(f"{cam}: the video is {w}x{h}, the calibration {cw}x{ch}: taken as resampled "
                            f"horizontally, fx and cx scaled by {w}/{cw}")
            else:
                raise TorchtrackError(pairs[cam], f"the video is {w}x{h} but camera {cam!r} is calibrated at {cw}x{ch}")
    if len(set(counts.values())) > 1:
        raise TorchtrackError(videos, f"the videos' frame counts differ: {counts}")
    known = {c: r for c, r in rates.items() if r}
    if fps is None:
        if not known:
            raise TorchtrackError(videos, "the videos state no frame rate: pass --fps")
        if max(known.values()) - min(known.values()) > 1e-3 * max(known.values()):
            raise TorchtrackError(videos, f"the videos' frame rates differ: {known} (pass --fps to force one)")
        fps = float(next(iter(known.values())))
    elif not (0 < fps < 10000):
        raise TorchtrackError(None, f"--fps must be positive, got {fps}")
    if scale != 1:
        scaled = [_scaled_size(w, h, scale) for w, h in sizes]
        for i, ((w, h), (ws, hs)) in enumerate(zip(sizes, scaled)):
            sx, sy = ws / w, hs / h
            K[i, 0, 0], K[i, 0, 1], K[i, 0, 2] = K[i, 0, 0] * sx, K[i, 0, 1] * sx, (K[i, 0, 2] + 0.5) * sx - 0.5
            K[i, 1, 1], K[i, 1, 2] = K[i, 1, 1] * sy, (K[i, 1, 2] + 0.5) * sy - 0.5
        said.append(f"videos re-encoded at {scale:g} of their size ({sizes[0][0]}x{sizes[0][1]} -> "
                    f"{scaled[0][0]}x{scaled[0][1]}), intrinsics scaled")
        sizes = scaled
    rig = Cameras(rig.names, K, rig.dist, None, rig.t, torch.tensor(sizes), rvec=rig.rvec, dtype=torch.float64)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        (tmp / "videos").mkdir()
        for i, (cam, src) in enumerate(pairs.items()):
            if scale == 1:
                shutil.copyfile(src, tmp / "videos" / f"{cam}.mp4")
            elif _reencode(src, tmp / "videos" / f"{cam}.mp4", sizes[i], fps) != counts[cam]:
                raise TorchtrackError(src, f"re-encoding gave another frame count than the video's {counts[cam]}")
        save_calibration(rig, tmp / "calibration.toml", metadata={
            "imported_from": [Path(f).name for f in calibration], "format": fmt, "units": "m",
            **({"resampled": said} if said else {}), **({"scale": scale} if scale != 1 else {}),
        })
        shutil.copytree(model.parent, tmp / "model", ignore=shutil.ignore_patterns(".*", "__pycache__"))
        doc = {"session": {"name": out.name, "fps": fps}, "model": {"urdf": f"model/{model.name}"}}
        (tmp / "session.toml").write_text(tomli_w.dumps(doc))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    said.append(f"{len(pairs)} cameras, {next(iter(counts.values()))} frames at {fps:g} fps: "
                + ", ".join(f"{c} <- {p.name}" for c, p in pairs.items()))
    return said


def run_from_args(args: argparse.Namespace) -> int:
    said = import_session(args.videos, args.calibration, args.from_format, args.model, args.out, units=args.units,
                          fps=args.fps, overwrite=args.overwrite, scale=args.scale)
    for line in said:
        print(line)
    print(f"wrote {args.out}; next: torchtrack background {args.out} --stills <pictures of the empty views>")
    return 0
