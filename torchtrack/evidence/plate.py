"""A background plate estimated from the session's own frames, where nobody filmed the empty scene.

:func:`estimate_plate` takes frames sampled over the session (and, optionally, still images of the
same view with the subject elsewhere, such as the pictures taken for the extrinsic calibration) and
returns a background image with a mask of the pixels it knows:

1. **Temporal median.** Each pixel's median over the frames is its background wherever the subject
   covers it in fewer than half of them. Other people or objects that stand still are background.
2. **Known pixels.** A pixel is known when at least ``min_agree`` of the frames agree with its median
   (within the threshold of :class:`~torchtrack.evidence.silhouette.BackgroundModel`, ``k_sigma``
   times the difference noise plus ``margin``). Where the view keeps changing (a screen, a moving
   crowd), no value is the background, and the pixel is unknown.
3. **Ghosts.** Where the subject stands in more than half of the frames (a torso that stays on a
   force plate), the median is the subject, consistent over time, and nothing in the frames tells
   it from a background. A still shows that place empty. A region where a still (its exposure
   matched to the frames) disagrees with the median and which touches the pixels where the frames
   moved (the subject's moving limbs join its body), with a fifth of it at least in the subject's
   workspace (the convex hull of its motion), is a ghost, filled from the still. Where the subject
   moved over most of such a region, its pixels where the frames hold the median steadily and never
   show the still's value belong to the scene (a bystander who stands in the frames where the still
   shows someone else) and keep the median. A region where a still disagrees
   away from all motion is the still's own content (the subject standing
   elsewhere in it, drawings on it), and the median stays. Without a still a ghost cannot be found:
   its pixels stay in the background, and the part of the subject standing there is invisible to
   the silhouettes. Where the subject passes so often that no value holds most frames, a still's
   value is taken when more frames show it than any other.

Colour frames ``(N, 3, H, W)`` are decided on their luminance, except that a still's difference
counts towards a ghost only where it changes the colour, not where it only scales it (light that
moved between the still and the frames: a reflection on a glossy floor, a shadow); the plate then
takes each pixel's colour from where its luminance came: the per-channel median of the frames, or
the still's colour under the same exposure match.

Unknown pixels make no silhouette (:class:`~torchtrack.evidence.silhouette.BackgroundModel`'s
``known``), and no outline point is taken next to them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["PlateEstimate", "estimate_plate"]


@dataclass(frozen=True)
class PlateEstimate:
    """A background estimated from frames.

    Attributes:
        background: (H, W) float32 in [0, 1] ((3, H, W) RGB from colour frames).
        known: (H, W) bool, the pixels whose background is known.
        agree: (H, W) float32, the fraction of the frames that agree with ``background``.
        ghost: (H, W) bool, the pixels filled from a still (the subject covered them in most frames).
        sigma: the frames' noise standard deviation, image units.
    """

    background: np.ndarray
    known: np.ndarray
    agree: np.ndarray
    ghost: np.ndarray
    sigma: float


def _noise_sigma(frames: np.ndarray, median: np.ndarray) -> float:
    """The frames' noise from their deviation to the median, robustly (MAD), where they agree."""
    dev = np.abs(frames - median[None])
    small = dev[dev < np.quantile(dev, 0.5) * 4 + 1e-6]
    return float(1.4826 * np.median(small)) if small.size else 0.0


def _convex_hull_mask(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels inside the convex hull of the True pixels of ``mask`` (none: all False)."""
    from PIL import Image, ImageDraw
    from scipy.spatial import ConvexHull, QhullError

    ys, xs = np.nonzero(mask)
    out = np.zeros(mask.shape, dtype=bool)
    if len(xs) < 3:
        out[ys, xs] = True
        return out
    pts = np.stack([xs, ys], 1).astype(np.float64)
    try:
        hull = pts[ConvexHull(pts).vertices]
    except QhullError:  # collinear: the pixels themselves
        out[ys, xs] = True
        return out
    im = Image.new("1", (mask.shape[1], mask.shape[0]), 0)
    ImageDraw.Draw(im).polygon([tuple(p) for p in hull], fill=1, outline=1)
    return np.asarray(im, dtype=bool) | mask


def _match_exposure(still: np.ndarray, median: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The still with the gain and offset that best match it to the median where the two agree (the
    half of the pixels that differ least, twice): a still taken at another time, under other light.
    Returns the matched still, the gain and the offset."""
    a, b = 1.0, 0.0
    for _ in range(2):
        r = np.abs(a * still + b - median)
        sel = r <= np.median(r)
        x, y = still[sel].astype(np.float64), median[sel].astype(np.float64)
        var = x.var()
        if var < 1e-8:
            break
        a = float(((x - x.mean()) * (y - y.mean())).mean() / var)
        b = float(y.mean() - a * x.mean())
    return np.clip(a * still + b, 0.0, 1.0).astype(np.float32), a, b


def _luminance(img: np.ndarray) -> np.ndarray:
    """(..., H, W) luminance of (..., 3, H, W) RGB."""
    return (0.299 * img[..., 0, :, :] + 0.587 * img[..., 1, :, :] + 0.114 * img[..., 2, :, :]).astype(np.float32)


def _changes_colour(a: np.ndarray, b: np.ndarray, tol: float, light: tuple[float, float] = (0.5, 1.5)) -> np.ndarray:
    """(H, W) bool: where RGB ``a`` (3, H, W) is not ``b`` under a brightness scale within ``light``: the
    chromaticity distortion of the shadow test (:func:`~torchtrack.evidence.silhouette.colour_distortions`)
    exceeds ``tol``, the brightness distortion lies outside the range, or ``b`` is too dark to tell."""
    import torch

    from torchtrack.evidence.silhouette import colour_distortions

    scale, distortion, bright = (v.numpy() for v in colour_distortions(torch.from_numpy(a), torch.from_numpy(b), tol))
    return (distortion > tol) | (scale < light[0]) | (scale > light[1]) | ~bright


def _median_over_frames(frames: np.ndarray, rows: int = 64) -> np.ndarray:
    """The per-pixel median over axis 0 of (N, ..., H, W), a band of rows at a time (bounded temporaries)."""
    out = np.empty(frames.shape[1:], dtype=np.float32)
    for y in range(0, frames.shape[-2], rows):
        out[..., y : y + rows, :] = np.median(frames[..., y : y + rows, :], axis=0)
    return out


def estimate_plate(frames: np.ndarray, stills: Sequence[np.ndarray] = (), *, k_sigma: float = 4.0,
                   margin: float = 0.02, min_agree: float = 0.5, motion_reach_px: int = 6,
                   min_region_px: int = 50, max_ghost_fraction: float = 0.25,
                   min_still_agree: float = 0.1, min_motion: float = 0.1, steady: float = 0.9,
                   min_still_seen: float = 0.02, moving_region: float = 0.5) -> PlateEstimate:
    """Estimate one camera's background from its frames (and stills), with the pixels it knows.

    Args:
        frames: (N, H, W) frames in [0, 1], sampled over the session (N >= 3; the more the subject
            moves between them, the better), or (N, 3, H, W) colour frames.
        stills: (H, W) images of the same view with the subject elsewhere or absent ((3, H, W) with
            colour frames).
        k_sigma, margin: the foreground threshold, as :class:`~torchtrack.evidence.silhouette.BackgroundModel`'s.
        min_agree: the fraction of frames that must agree with a pixel's median for it to be known.
        motion_reach_px: a still's disagreement within this many pixels of the frames' motion is a ghost.
        min_motion: a pixel moved when at least this fraction of the frames disagree with its median.
        min_region_px: smaller disagreement regions are noise, left as they are.
        max_ghost_fraction: larger ones are a change of the scene, not a subject, and left too.
        min_still_agree: a still's value replaces a pixel's when more frames agree with it than with
            the current value, and at least this fraction (the subject covers it in most frames).
        steady: a pixel whose frames agree with its median at least this often holds steady ...
        min_still_seen: ... unless this fraction of the frames shows the still's value there.
        moving_region: in a ghost region whose pixels are at least this fraction unsteady (a subject that
            moved), its steady pixels are the scene, not the ghost (module docstring).

    Returns:
        The :class:`PlateEstimate`.
    """
    from scipy import ndimage

    f = np.asarray(frames, dtype=np.float32)
    colour = f.ndim == 4 and f.shape[1] == 3
    if colour:
        rgb, f = f, _luminance(f)
    if f.ndim != 3 or f.shape[0] < 3:
        raise ValueError(f"frames must be (N >= 3, H, W) or (N >= 3, 3, H, W), got shape {np.shape(frames)}")
    median = _median_over_frames(f)
    median_rgb = _median_over_frames(rgb) if colour else None
    # where each pixel's value comes from: -1 the frames' median, i the i-th still
    source = np.full(median.shape, -1, dtype=np.int64)
    gains = []
    sigma = _noise_sigma(f, median)
    tol = k_sigma * math.sqrt(2.0) * sigma + margin
    agree_each = np.abs(f - median[None]) <= tol
    agree = agree_each.mean(0).astype(np.float32)
    background, ghost = median.copy(), np.zeros(median.shape, dtype=bool)
    seen = np.zeros(median.shape, dtype=bool)  # pixels whose value a still gives and some frames show
    # where something moved in a good share of the frames: the subject's path (and the ghost's neighbours),
    # not the flicker of compression or of a lamp in a frame or two
    moving = ndimage.binary_opening(~agree_each, structure=np.ones((1, 3, 3), bool)).mean(0)
    moved = ndimage.binary_opening(moving >= min_motion, structure=np.ones((3, 3), bool))
    near_motion = ndimage.binary_dilation(moved, iterations=max(1, motion_reach_px))
    # the subject's workspace, the convex hull of its motion: a ghost (the body inside its moving limbs)
    # lies in it, a still's own subject standing elsewhere does not
    workspace = _convex_hull_mask(near_motion)
    for i, still in enumerate(stills):
        s = np.asarray(still, dtype=np.float32)
        if colour:
            if s.shape != rgb.shape[1:]:
                raise ValueError(f"a still of shape {s.shape} does not match the frames' {rgb.shape[1:]}")
            s = _luminance(s)
        if s.shape != median.shape:
            raise ValueError(f"a still of shape {s.shape} does not match the frames' {median.shape}")
        s, gain, offset = _match_exposure(s, median)
        gains.append((gain, offset))
        differs = np.abs(s - median) > tol
        if colour:  # a change of light (a reflection, a shadow) scales the colour; a ghost changes it
            differs &= _changes_colour(np.clip(gain * np.asarray(still, np.float32) + offset, 0, 1), median_rgb, tol)
        differs = ndimage.binary_opening(differs, structure=np.ones((3, 3), bool))
        labels, n = ndimage.label(differs)
        if n == 0:
            continue
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        touches = np.bincount(labels[near_motion].ravel(), minlength=n + 1) > 0
        inside = np.bincount(labels[workspace].ravel(), minlength=n + 1) / np.maximum(sizes, 1)  # share in it
        take = (sizes >= min_region_px) & touches & (inside >= 0.2) & (sizes <= max_ghost_fraction * median.size)
        take[0] = False
        agree_s = (np.abs(f - s[None]) <= tol).mean(0).astype(np.float32)
        # in a region that varies over most of it (a subject that moved), the pixels where the frames vary, or
        # show the still's value now and then, are the subject's ghost; where they hold the median steadily
        # and never show the still's value, the median is the scene and the still holds something else
        # (someone standing where a bystander stands in the frames). A region that is mostly steady is taken
        # whole: a subject that hardly moved
        varies = (agree < steady) | (agree_s >= min_still_seen)
        moving = np.bincount(labels[varies].ravel(), minlength=n + 1) >= moving_region * sizes
        region = take[labels]
        fill = region & (varies | ~moving[labels])
        fill = ndimage.binary_fill_holes(fill) & region & ~ghost  # the ghost's steady core, enclosed
        background[fill] = s[fill]
        source[fill] = i
        ghost |= fill
        # where the subject passes often, no value holds most frames; the still's holds those it is absent from
        better = ~ghost & (agree_s > agree) & (agree_s >= min_still_agree)
        background[better], agree[better] = s[better], agree_s[better]
        source[better] = i
        seen |= better
    known = (agree >= min_agree) | ghost | seen
    if colour:
        background = median_rgb
        for i, (gain, offset) in enumerate(gains):
            at = source == i
            if at.any():
                still = np.asarray(stills[i], dtype=np.float32)
                background[:, at] = np.clip(gain * still[:, at] + offset, 0.0, 1.0)
    return PlateEstimate(background, known, agree, ghost, sigma)
