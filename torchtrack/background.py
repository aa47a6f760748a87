"""``torchtrack background SESSION``: a background plate estimated from the session's own frames.

For a session filmed without an empty plate: per camera, :func:`~torchtrack.evidence.plate.estimate_plate`
over ``--samples`` frames spread over the session (and the still images of ``--stills``, pictures of
the same views with the subject elsewhere), written into the session as ``background/<cam>.png``
with ``background/<cam>.known.png`` (white where the background is known; the tracker takes no
silhouette and no outline point elsewhere) and ``background/estimate.json`` (per camera the known
and still-filled fractions, the noise, the frames used). Look at the PNGs before tracking.

A still belongs to the camera whose name begins its file name (``cam01_ext.png`` is ``cam01``'s);
``--stills`` takes files or folders. A still of another size whose width and height ratios to the
video's agree within 1 % (taken at the calibrated width of a video resampled horizontally, or at the
full size of a video imported with ``--scale``) is resampled to the video's.
The estimate is written only when every camera succeeded, each file atomically; an existing
``background/`` is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from torchtrack.errors import TorchtrackError

__all__ = ["add_arguments", "run_from_args", "estimate_session_background"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="the session folder (with frames/ or videos/, without background/)")
    p.add_argument("--stills", nargs="*", default=[], metavar="PATH",
                   help="images of the views with the subject elsewhere (files, or folders of PNG/JPEG files)")
    p.add_argument("--samples", type=int, default=60, help="frames sampled over the session (default 60)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing background/")


def _stills_for(paths: list[str], cameras: tuple[str, ...]) -> dict[str, list[Path]]:
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(f for f in p.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg"))
        elif p.is_file():
            files.append(p)
        else:
            raise TorchtrackError(p, "no such still image or folder")
    out: dict[str, list[Path]] = {c: [] for c in cameras}
    for f in files:
        owners = [c for c in cameras if f.name.startswith(c)]
        if not owners:
            raise TorchtrackError(f, f"names no camera of the session ({', '.join(cameras)}): name it <camera>...")
        out[max(owners, key=len)].append(f)
    return out


def _read_still(path: Path, size: tuple[int, int], colour: bool = False) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    from torchtrack.io.frames import to_float_image

    try:
        with Image.open(path) as im:
            a = np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError) as e:
        raise TorchtrackError(path, f"cannot read the still: {e}") from None
    from torchtrack.importer import MAX_RESAMPLE

    w, h = a.shape[1], a.shape[0]
    if (w, h) != tuple(size):
        # a still of the camera's view at another size: at the calibrated width of a video resampled
        # horizontally, or at the full size of a video imported with --scale; the two ratios agree
        rx, ry = w / size[0], h / size[1]
        if abs(rx - ry) >= MAX_RESAMPLE * ry:
            raise TorchtrackError(path, f"the still is {w}x{h}, the camera's images {size[0]}x{size[1]}")
        a = np.asarray(Image.fromarray(a).resize((size[0], size[1]), Image.BOX if rx > 1.5 else Image.BILINEAR))
    return to_float_image(a, max_value=255, colour=colour)


def estimate_session_background(session_dir, stills: list[str] = (), samples: int = 60, overwrite: bool = False,
                                colour: bool | None = None):
    """Estimate and write every camera's plate of a session (see the module); returns the report dict.

    ``colour``: write colour plates (RGB PNGs) where the frames are in colour; ``None`` (the default)
    decides from the first camera's first frame. A colour plate serves ``[evidence] colour`` and is
    read as its luminance otherwise."""
    from torchtrack._files import atomic_target
    from torchtrack.evidence.plate import estimate_plate
    from torchtrack.io import open_session
    from torchtrack.io.frames import write_png

    if samples < 3:
        raise TorchtrackError(None, f"--samples must be at least 3, got {samples}")
    session = open_session(session_dir, require_background=False)
    folder = session.root / "background"
    if session.has_masks:
        raise TorchtrackError(session.root / "masks", "the session has precomputed masks: it needs no background")
    if folder.exists() and not overwrite:
        raise TorchtrackError(folder, "exists; pass --overwrite to replace it")
    by_camera = _stills_for(list(stills), session.camera_names)
    n = session.n_frames
    frames_used = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(samples, n))})
    if len(frames_used) < 3:
        raise TorchtrackError(session.root, f"{n} frames: at least 3 are needed to estimate a background")
    if colour is None:
        colour = session.frame(session.camera_names[0], 0, colour=True).ndim == 3
    results, report = {}, {"frames": frames_used, "colour": bool(colour), "cameras": {}}
    for cam in session.camera_names:
        size = session.camera_size(cam)
        frames = np.stack([session.frame(cam, k, colour=colour) for k in frames_used])
        still_images = [_read_still(p, size, colour and frames.ndim == 4) for p in by_camera[cam]]
        est = estimate_plate(frames, still_images)
        results[cam] = est
        report["cameras"][cam] = {
            "known_fraction": round(float(est.known.mean()), 4),
            "filled_from_stills_fraction": round(float(est.ghost.mean()), 4),
            "noise_sigma": round(est.sigma, 5),
            "stills": [p.name for p in by_camera[cam]],
        }
    folder.mkdir(exist_ok=True)
    for cam, est in results.items():
        write_png(folder / f"{cam}.png", np.clip(np.round(est.background * 255), 0, 255).astype(np.uint8))
        write_png(folder / f"{cam}.known.png", est.known)
    with atomic_target(folder / "estimate.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1) + "\n")
    return report


def run_from_args(args: argparse.Namespace) -> int:
    report = estimate_session_background(args.session, args.stills, args.samples, args.overwrite)
    for cam, r in report["cameras"].items():
        print(f"{cam}: {100 * r['known_fraction']:.1f}% known, {100 * r['filled_from_stills_fraction']:.1f}% "
              f"from {len(r['stills'])} still(s), noise {r['noise_sigma']:.4f}")
    print(f"wrote {Path(args.session) / 'background'} ({len(report['frames'])} frames sampled)")
    return 0
