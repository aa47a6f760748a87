"""Benchmark of the per-camera evidence step: 3 cameras, 640x480, a subject covering ~15% of the image.

Prints the time per frame (all three cameras) of each stage, full frame against ROI processing,
Canny with and without oneDNN, and the ratio of each figure to the full-frame baseline measured
in the same process. One CPU thread.

    python scripts/bench_evidence.py [--repeats 15] [--device cpu]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from torchtrack.evidence import (  # noqa: E402
    BackgroundModel,
    EvidenceSettings,
    canny_on_outline,
    contour_normals_2d,
    contour_plane_normals,
    extract_evidence,
    fit_closed_curve,
    refine_subpixel,
    roi_from_mask,
    subtract_background,
    trace_contours,
)
from torchtrack.evidence.silhouette import dilate3, erode3  # noqa: E402

W, H = 640, 480


def _box_sdf(x, y, cx, cy, hw, hh, rad, theta):
    c, s = math.cos(theta), math.sin(theta)
    u = (c * (x - cx) + s * (y - cy)).abs()
    v = (-s * (x - cx) + c * (y - cy)).abs()
    qx, qy = u - (hw - rad), v - (hh - rad)
    return torch.sqrt(qx.clamp_min(0) ** 2 + qy.clamp_min(0) ** 2) + torch.maximum(qx, qy).clamp_max(0) - rad


def _person(cx: float, cy: float, scale: float, pose: float):
    """A body-like silhouette: head, torso, two arms, two legs (union of rounded boxes)."""

    def inside(x, y):
        s = scale
        parts = [
            torch.sqrt((x - cx) ** 2 + (y - (cy - 128 * s)) ** 2) - 24 * s,  # head
            _box_sdf(x, y, cx, cy - 30 * s, 40 * s, 72 * s, 14 * s, 0.0),  # torso
            _box_sdf(x, y, cx - 75 * s, cy - 60 * s, 52 * s, 10 * s, 9 * s, 0.5 + pose),  # arms
            _box_sdf(x, y, cx + 75 * s, cy - 60 * s, 52 * s, 10 * s, 9 * s, -0.3 - pose),
            _box_sdf(x, y, cx - 20 * s, cy + 105 * s, 13 * s, 66 * s, 11 * s, 0.12),  # legs
            _box_sdf(x, y, cx + 20 * s, cy + 105 * s, 13 * s, 66 * s, 11 * s, -0.12 - pose),
        ]
        return torch.stack(parts).amin(0) < 0

    return inside


def _grid():
    ar = torch.arange
    return torch.meshgrid(ar(H, dtype=torch.float64), ar(W, dtype=torch.float64), indexing="ij")


def _coverage(inside, ss: int = 8) -> torch.Tensor:
    yy, xx = _grid()
    centre = inside(xx, yy)
    cov = centre.double()
    near = dilate3(dilate3(centre)) & ~erode3(erode3(centre))
    r, c = near.nonzero(as_tuple=True)
    o = (torch.arange(ss, dtype=torch.float64) + 0.5) / ss - 0.5
    oy, ox = torch.meshgrid(o, o, indexing="ij")
    sx, sy = c.double()[:, None] + ox.reshape(1, -1), r.double()[:, None] + oy.reshape(1, -1)
    cov[r, c] = inside(sx, sy).double().mean(-1)
    return cov


def _cameras(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    yy, xx = _grid()
    frames, models, rois = [], [], []
    for cam in range(3):
        bg = 0.35 + 0.08 * torch.sin(xx / (7.0 + cam) + cam) * torch.cos(yy / 9.0)
        bg = bg + 0.03 * torch.sin((xx + yy) / 13)
        bg = bg + 0.2 * ((xx < 60) & ((xx // 5) % 2 == 0)).double()  # sharp texture away from the subject
        a = _coverage(_person(320.0 + 7.3 * cam, 250.0 - 3.1 * cam, 1.43, 0.1 * cam))
        sigma = 2.0 / 255.0
        noise = sigma * torch.randn(H, W, generator=g, dtype=torch.float64)
        frame = (a * 0.78 + (1 - a) * bg + noise).clamp(0, 1)
        bgn = (bg + sigma * torch.randn(H, W, generator=g, dtype=torch.float64)).clamp(0, 1)
        frames.append(frame.float()[None])
        models.append(BackgroundModel.from_images(bgn.float()[None]))
        rois.append(roi_from_mask(a > 0.5, pad=0))
    return frames, models, rois


def _time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(1)
    frames, models, rois = _cameras()
    K = torch.tensor([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    cfg = EvidenceSettings()
    full_rois = [None] * 3
    pad_rois = [
        (r[0] - cfg.roi_pad_px, r[1] - cfg.roi_pad_px, r[2] + cfg.roi_pad_px, r[3] + cfg.roi_pad_px) for r in rois
    ]
    masks = [subtract_background(f, m)[1] for f, m in zip(frames, models)]
    print(f"subject coverage: {100 * float(sum(m.float().mean() for m in masks)) / 3:.1f}% of the image; "
          f"ROI {pad_rois[0][2] - pad_rois[0][0]}x{pad_rois[0][3] - pad_rois[0][1]} px")
    contours = [trace_contours(m, r)[0][0] for m, r in zip(masks, pad_rois)]
    print(f"contour length: {contours[0].shape[0]} cracks per camera")

    def stage_evidence(roi_list):
        return lambda: [extract_evidence(f, m, K, r, cfg) for f, m, r in zip(frames, models, roi_list)]

    cfg_kornia = EvidenceSettings(canny_method="kornia", canny_mkldnn=True)

    def stage_evidence_kornia_full():
        return [extract_evidence(f, m, K, None, cfg_kornia) for f, m in zip(frames, models)]

    def stage_subtract(roi_list):
        return lambda: [subtract_background(f, m, r) for f, m, r in zip(frames, models, roi_list)]

    def stage_canny(roi_list, mk, method="band"):
        return lambda: [
            canny_on_outline(f, m, r, mkldnn=mk, method=method) for f, m, r in zip(frames, masks, roi_list)
        ]

    normals = [contour_normals_2d(c, cfg.normal_window)[1] for c in contours]
    x0s = [r for r in pad_rois]
    signed = [(f - m.background)[:, r[1]:r[3], r[0]:r[2]] for f, m, r in zip(frames, models, x0s)]
    bgs = [m.background[:, r[1]:r[3], r[0]:r[2]] for m, r in zip(models, x0s)]

    def stage_refine():
        return [
            refine_subpixel(c, n, s, m.threshold, background=b, offset=(float(r[0]), float(r[1])))
            for c, n, s, b, m, r in zip(contours, normals, signed, bgs, models, x0s)
        ]

    refined = stage_refine()

    def stage_fit():
        out = []
        for (p, w) in refined:
            curve = fit_closed_curve(p, w, cfg.smoothness_px, ctrl_spacing_px=cfg.ctrl_spacing_px)
            z, t = curve.sample(cfg.contour_spacing_px)
            out.append(contour_plane_normals(z, t, K))
        return out

    rows = [
        ("evidence, full frame, kornia canny (baseline)", stage_evidence_kornia_full),
        ("evidence, full frame", stage_evidence(full_rois)),
        ("evidence, ROI", stage_evidence(rois)),
        ("  background subtraction, full frame", stage_subtract(full_rois)),
        ("  background subtraction, ROI", stage_subtract(pad_rois)),
        ("  kornia canny, full frame, mkldnn on", stage_canny(full_rois, True, "kornia")),
        ("  kornia canny, full frame, mkldnn off", stage_canny(full_rois, False, "kornia")),
        ("  kornia canny, ROI, mkldnn on", stage_canny(pad_rois, True, "kornia")),
        ("  kornia canny, ROI, mkldnn off", stage_canny(pad_rois, False, "kornia")),
        ("  band canny, ROI, mkldnn on", stage_canny(pad_rois, True)),
        ("  band canny, ROI, mkldnn off (default)", stage_canny(pad_rois, False)),
        ("  contour tracing, full frame", lambda: [trace_contours(m) for m in masks]),
        ("  contour tracing, ROI", lambda: [trace_contours(m, r) for m, r in zip(masks, pad_rois)]),
        ("  sub-pixel refine", stage_refine),
        ("  curve fit + sample + k_z", stage_fit),
    ]
    base = None
    print(f"{'stage (3 cameras, 640x480, 1 thread)':46s} {'ms/frame':>9s} {'x baseline':>10s}")
    for name, fn in rows:
        ms = _time(fn, args.repeats)
        base = ms if base is None else base
        print(f"{name:46s} {ms:9.2f} {ms / base:10.3f}")
    ev = stage_evidence(rois)()
    print(f"points per camera: {[e.num_points for e in ev]}, mean weight {float(ev[0].weights.mean()):.3f}")


if __name__ == "__main__":
    main()
