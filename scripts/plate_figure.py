"""A background plate estimated from real footage: the Pose2Sim demo's videos and extrinsics pictures.

    python scripts/plate_figure.py DEMO_FOLDER [CAMERA] [--frames 50] [--out plate.png]

DEMO_FOLDER holds ``balancing/videos/<cam>.mp4`` and ``calibration/extrinsics/<cam>_ext.png`` (the
layout of Pose2Sim's demo). Prints the known and still-filled fractions and the time, and writes a
figure: a frame, the median alone (the subject's ghost where it stands), the plate with the
extrinsics picture as the still, its known mask and the pixels filled from the still.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo")
    ap.add_argument("camera", nargs="?", default="cam03")
    ap.add_argument("--frames", type=int, default=50, help="frames sampled, every second one")
    ap.add_argument("--out", default="plate.png")
    args = ap.parse_args(argv)
    import av
    from PIL import Image

    from torchtrack.evidence.plate import estimate_plate
    from torchtrack.io.frames import to_luminance

    demo = Path(args.demo)
    with av.open(str(demo / "balancing" / "videos" / f"{args.camera}.mp4")) as f:
        frames = [to_luminance(fr.to_ndarray(format="rgb24"), max_value=255)
                  for i, fr in enumerate(f.decode(video=0)) if i % 2 == 0][: args.frames]
    frames = np.stack(frames)
    with Image.open(demo / "calibration" / "extrinsics" / f"{args.camera}_ext.png") as im:
        still = to_luminance(np.asarray(im.convert("RGB")), max_value=255)
    if still.shape != frames.shape[1:]:
        print(f"the still is {still.shape[::-1]}, the video {frames.shape[:0:-1]}: choose another camera")
        return 2
    t0 = time.perf_counter()
    alone = estimate_plate(frames)
    plate = estimate_plate(frames, [still])
    print(f"{args.camera}: {len(frames)} frames, {time.perf_counter() - t0:.1f} s for both estimates; known "
          f"{100 * alone.known.mean():.1f} % (median alone), {100 * plate.known.mean():.1f} % (with the still), "
          f"{100 * plate.ghost.mean():.1f} % filled from it")
    w, h = frames.shape[2] // 4, frames.shape[1] // 4
    tiles = [frames[0], alone.background, plate.background, plate.known.astype(float), plate.ghost.astype(float)]
    out = Image.new("L", (w * len(tiles), h))
    for i, a in enumerate(tiles):
        out.paste(Image.fromarray((np.clip(a, 0, 1) * 255).astype(np.uint8)).resize((w, h)), (i * w, 0))
    out.save(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
