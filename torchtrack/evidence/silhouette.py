"""Background subtraction: the subject's silhouette in one camera.

The paper obtains "the region of interest by subtracting the current image from the known
background". This module estimates the camera noise from the background itself, thresholds
the background difference at a multiple of that noise, cleans the binary mask with a 3x3
opening and closing, and drops small connected components.

On colour images the difference is the largest over the channels, and shadows and highlights
can be told from the subject by the brightness and chromaticity distortions of Horprasert,
Harwood & Davis ("A statistical approach for real-time robust background subtraction and shadow
detection", ICCV Frame-Rate Workshop 1999): with the brightness distortion ``a = (I . B) / (B . B)``,
the brightness scale that brings the background colour ``B`` closest to the pixel's ``I``, a pixel
whose ``a`` lies in the model's ``shadow`` range is compared with ``a B`` instead of ``B``. A shadow
(the same colour, darker) or a highlight then differs by its chromaticity distortion
``I - a B``, about the noise, and is background; the subject, of another colour, keeps its
difference. A subject of the background's very colour, only darker or brighter within the range,
is taken for a shadow: the range trades the two.

All work happens inside a region of interest (ROI) around the predicted silhouette, so a
640x480 frame is never processed in full once tracking runs. Regions are integer pixel
bounds ``(x0, y0, x1, y1)`` with ``x1``/``y1`` exclusive (pixel ``(0, 0)`` is the *centre*
of the top-left pixel, so the ROI covers the continuous box ``[x0 - 0.5, x1 - 0.5)``).

Connected components (8-connected foreground) are found on the ROI as connected runs of
pixels along the rows, a small graph for :func:`scipy.sparse.csgraph.connected_components`:
on CPU it costs well under a millisecond for a typical ROI, less than :func:`scipy.ndimage.label`
on the pixels and far less than ``kornia.contrib.connected_components``, which iterates
max-pooling until convergence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from torchtrack.errors import ConfigError

__all__ = [
    "BackgroundModel",
    "estimate_noise_sigma",
    "subtract_background",
    "clip_roi",
    "pad_roi",
    "roi_from_mask",
    "dilate3",
    "dilate_box",
    "erode3",
    "open_close3",
    "remove_small_components",
    "luminance",
    "colour_distortions",
    "session_background_model",
]

Roi = tuple[int, int, int, int]

# Immerkaer's mask: the difference of two Laplacians, blind to planar intensity ramps.
_IMMERKAER = ((1.0, -2.0, 1.0), (-2.0, 4.0, -2.0), (1.0, -2.0, 1.0))
_IMMERKAER_NORM = 6.0  # sqrt(sum of squared mask entries): the filtered noise has std 6 sigma


def _as_chw(img: torch.Tensor, name: str = "image") -> torch.Tensor:
    if not torch.is_tensor(img) or img.dim() not in (2, 3):
        got = getattr(img, "shape", type(img).__name__)
        raise ConfigError(None, f"{name} must be a (H, W) or (C, H, W) tensor, got {got}")
    if not img.is_floating_point():
        raise ConfigError(None, f"{name} must be a floating tensor in [0, 1], got {img.dtype}")
    return img.unsqueeze(0) if img.dim() == 2 else img


def luminance(img: torch.Tensor) -> torch.Tensor:
    """``(H, W)`` BT.601 luminance of a ``(3, H, W)`` RGB image; a ``(H, W)`` or ``(1, H, W)`` one as it is."""
    if img.dim() == 3 and img.shape[0] == 3:
        return 0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]
    return img[0] if img.dim() == 3 else img


def estimate_noise_sigma(img: torch.Tensor, method: str = "mad") -> torch.Tensor:
    r"""Standard deviation of additive white noise in an image, from the image alone.

    The image is filtered with Immerkaer's 3x3 mask ``[[1,-2,1],[-2,4,-2],[1,-2,1]]``, which
    cancels constant and linear intensity so that what is left is (mostly) noise, with standard
    deviation :math:`6\sigma`.

    * ``method="mad"`` (default): :math:`\sigma = 1.4826\,\mathrm{median}|I * N| / 6`. The
      median ignores the minority of pixels on texture edges, so a textured background does
      not inflate the estimate.
    * ``method="immerkaer"``: Immerkaer's original
      :math:`\sigma = \sqrt{\pi/2}\,\mathrm{mean}|I * N| / 6` (J. Immerkaer, CVIU 1996), exact
      for flat images and biased upwards by texture.

    Args:
        img: image ``(H, W)`` or ``(C, H, W)``, values in [0, 1]; H, W >= 3.
        method: ``"mad"`` or ``"immerkaer"``.

    Returns:
        sigma: ``()`` the noise standard deviation (the median over channels), in image units.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> img = 0.5 + 0.01 * torch.randn(200, 200, generator=g)
        >>> abs(float(estimate_noise_sigma(img)) - 0.01) < 0.001
        True
    """
    x = _as_chw(img)
    if x.shape[-1] < 3 or x.shape[-2] < 3:
        raise ConfigError(None, f"image too small for a noise estimate: {tuple(x.shape)}")
    k = torch.tensor(_IMMERKAER, dtype=x.dtype, device=x.device).view(1, 1, 3, 3)
    r = F.conv2d(x.unsqueeze(1), k).abs().flatten(1)  # (C, (H-2)(W-2)) valid region only
    if method == "mad":
        s = 1.482602218505602 * r.median(dim=1).values / _IMMERKAER_NORM
    elif method == "immerkaer":
        s = math.sqrt(math.pi / 2.0) * r.mean(dim=1) / _IMMERKAER_NORM
    else:
        raise ConfigError(None, f"unknown noise estimator {method!r} (use 'mad' or 'immerkaer')")
    return s.median()


@dataclass(frozen=True)
class BackgroundModel:
    """The static background of one camera and the threshold that separates the subject from it.

    A pixel is foreground when ``max_c |frame_c - background_c| > threshold`` with
    ``threshold = k_sigma * sqrt(2) * sigma + margin``: the ``sqrt(2)`` accounts for the noise
    of both the frame and a single background image; ``k_sigma = 4`` leaves about 6e-5 false
    positives per pixel under Gaussian noise (removed by the morphological clean-up), and
    ``margin = 0.02`` (five 8-bit grey levels) absorbs quantisation, slight illumination drift
    and compression.

    Attributes:
        background: ``(C, H, W)`` background image in [0, 1].
        sigma: ``()`` per-pixel noise standard deviation of a frame.
        k_sigma: multiple of the difference noise used as threshold (default 4).
        margin: constant added to the threshold, in image units (default 0.02).
        known: ``(H, W)`` bool, the pixels whose background is known (None: all). An unknown pixel
            (where a plate estimated from the frames, :mod:`torchtrack.evidence.plate`, has no
            value) is never foreground.
        shadow: ``(low, high)`` range of the brightness distortion taken for a shadow (below 1) or a
            highlight (above 1) on a colour background (module docstring); None: no suppression.
    """

    background: torch.Tensor
    sigma: torch.Tensor
    k_sigma: float = 4.0
    margin: float = 0.02
    known: torch.Tensor | None = None
    shadow: tuple[float, float] | None = None

    @property
    def threshold(self) -> float:
        """The foreground threshold ``k_sigma * sqrt(2) * sigma + margin`` on the background difference."""
        return float(self.k_sigma * math.sqrt(2.0) * float(self.sigma) + self.margin)

    @property
    def size(self) -> tuple[int, int]:
        """Image size ``(width, height)``."""
        return int(self.background.shape[-1]), int(self.background.shape[-2])

    @classmethod
    def from_images(
        cls, backgrounds: torch.Tensor, k_sigma: float = 4.0, margin: float = 0.02, sigma: float | None = None,
        known: torch.Tensor | None = None, shadow: tuple[float, float] | None = None,
    ) -> BackgroundModel:
        """Build the model from one or several background images of the empty scene.

        With several images the background is their mean and the noise is the temporal
        standard deviation (the robust single-image estimator otherwise).

        Args:
            backgrounds: ``(H, W)``, ``(C, H, W)`` one image, or ``(N, C, H, W)`` N images.
            k_sigma: see the class docstring.
            margin: see the class docstring.
            sigma: force the noise level instead of estimating it.
            known: ``(H, W)`` bool, the pixels whose background is known (default: all).
            shadow: the brightness range of shadows and highlights (see the class docstring).

        Returns:
            the background model.
        """
        if not torch.is_tensor(backgrounds) or not backgrounds.is_floating_point():
            raise ConfigError(None, "background must be a floating tensor in [0, 1]")
        if k_sigma <= 0 or margin < 0:
            raise ConfigError(None, f"need k_sigma > 0 and margin >= 0, got {k_sigma}, {margin}")
        if shadow is not None and not (0 < float(shadow[0]) <= 1 <= float(shadow[1])):
            raise ConfigError(None, f"the shadow range needs 0 < low <= 1 <= high, got {tuple(shadow)}")
        if backgrounds.dim() == 4:
            bg = backgrounds.mean(0)
            if sigma is None and backgrounds.shape[0] >= 2:
                # pooled unbiased per-pixel variance over the images: the noise of one frame
                est = backgrounds.var(dim=0, unbiased=True).mean().sqrt()
            elif sigma is None:
                est = estimate_noise_sigma(bg)
        else:
            bg = _as_chw(backgrounds, "background")
            if sigma is None:
                est = estimate_noise_sigma(bg)
        if sigma is not None:
            if sigma < 0:
                raise ConfigError(None, f"sigma must be >= 0, got {sigma}")
            est = torch.as_tensor(float(sigma), dtype=bg.dtype, device=bg.device)
        s = est
        if known is not None:
            known = torch.as_tensor(known, dtype=torch.bool, device=bg.device)
            if known.shape != bg.shape[-2:]:
                raise ConfigError(None, f"known mask {tuple(known.shape)} does not match the background "
                                        f"{tuple(bg.shape)}")
            known = None if bool(known.all()) else known
        shadow = None if shadow is None else (float(shadow[0]), float(shadow[1]))
        return cls(background=bg, sigma=s.detach(), k_sigma=float(k_sigma), margin=float(margin), known=known,
                   shadow=shadow)


def clip_roi(roi: Roi | None, width: int, height: int) -> Roi:
    """Clip an ROI ``(x0, y0, x1, y1)`` (``x1``, ``y1`` exclusive) to the image; ``None``: the full frame."""
    if roi is None:
        return (0, 0, int(width), int(height))
    if len(roi) != 4:
        raise ConfigError(None, f"roi must be (x0, y0, x1, y1), got {roi}")
    x0, y0, x1, y1 = (int(math.floor(float(v))) for v in roi)
    x0, y0 = max(0, min(x0, width)), max(0, min(y0, height))
    x1, y1 = max(x0, min(x1, width)), max(y0, min(y1, height))
    return (x0, y0, x1, y1)


def pad_roi(roi: Roi, pad: int, width: int, height: int) -> Roi:
    """Grow an ROI by ``pad`` pixels on every side and clip it to the image."""
    x0, y0, x1, y1 = roi
    return clip_roi((x0 - pad, y0 - pad, x1 + pad, y1 + pad), width, height)


def roi_from_mask(mask: torch.Tensor, pad: int = 0) -> Roi | None:
    """Bounding ROI of the ``True`` pixels of a ``(H, W)`` mask, padded; ``None`` when the mask is empty."""
    rows = mask.any(dim=1).nonzero()
    if rows.numel() == 0:
        return None
    cols = mask.any(dim=0).nonzero()
    h, w = mask.shape[-2:]
    return pad_roi((int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1), pad, w, h)


def dilate3(m: torch.Tensor) -> torch.Tensor:
    """3x3 binary dilation of a boolean ``(..., H, W)`` mask by shifted slices (outside is ``False``)."""
    r = m.clone()
    r[..., 1:, :] |= m[..., :-1, :]
    r[..., :-1, :] |= m[..., 1:, :]
    c = r.clone()
    c[..., :, 1:] |= r[..., :, :-1]
    c[..., :, :-1] |= r[..., :, 1:]
    return c


def erode3(m: torch.Tensor) -> torch.Tensor:
    """3x3 binary erosion of a boolean ``(..., H, W)`` mask (outside the image counts as ``True``,
    so a shape touching the border is not eaten from it, as kornia's geodesic border does)."""
    r = m.clone()
    r[..., 1:, :] &= m[..., :-1, :]
    r[..., :-1, :] &= m[..., 1:, :]
    c = r.clone()
    c[..., :, 1:] &= r[..., :, :-1]
    c[..., :, :-1] &= r[..., :, 1:]
    return c


def dilate_box(m: torch.Tensor, r: int) -> torch.Tensor:
    """Binary dilation of a boolean ``(..., H, W)`` mask by a ``(2r + 1)``-square (outside is ``False``).

    The same as ``r`` times :func:`dilate3`, by shifted slices along each axis in turn.
    """
    if r <= 0:
        return m
    rows = m.clone()
    for s in range(1, r + 1):
        rows[..., s:, :] |= m[..., :-s, :]
        rows[..., :-s, :] |= m[..., s:, :]
    out = rows.clone()
    for s in range(1, r + 1):
        out[..., :, s:] |= rows[..., :, :-s]
        out[..., :, :-s] |= rows[..., :, s:]
    return out


def open_close3(m: torch.Tensor) -> torch.Tensor:
    """Opening then closing with a 3x3 square: removes isolated pixels, then fills pinholes."""
    return erode3(dilate_box(erode3(m), 2))  # the two middle 3x3 dilations make one 5x5


def _row_runs(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal runs of ``True`` in a boolean ``(H, W)`` array, in row-major order.

    Returns:
        starts, ends: flat indices in the ``(H, W + 1)`` layout (each row followed by one ``False``
        pixel), ``ends`` exclusive, so that a run never crosses a row.
    """
    h, w = m.shape
    p = np.zeros((h, w + 1), dtype=bool)
    p[:, :w] = m
    flat = p.ravel()
    t = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    if flat[0]:
        t = np.r_[0, t]
    return t[0::2], t[1::2]


def _run_components(starts: np.ndarray, ends: np.ndarray, w: int) -> np.ndarray:
    """8-connected component label of each run of :func:`_row_runs` (``w``: the image width)."""
    n = starts.size
    stride = w + 1
    # the runs of the next row that touch run a, diagonally included, are those ending after
    # a's start and starting before a's end, one row down
    lo = np.searchsorted(ends, starts + stride, side="left")
    hi = np.searchsorted(starts, ends + stride, side="right")
    count = np.maximum(hi - lo, 0)
    src = np.repeat(np.arange(n), count)
    dst = lo[src] + np.arange(src.size) - np.repeat(np.cumsum(count) - count, count)
    graph = csr_matrix((np.ones(src.size, dtype=bool), (src, dst)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def remove_small_components(mask: torch.Tensor, min_area_fraction: float = 0.02, min_area_px: int = 20) -> torch.Tensor:
    """Keep the 8-connected components of a ``(H, W)`` boolean mask whose area is at least
    ``max(min_area_px, min_area_fraction * largest_area)``.

    An empty mask stays empty. The components are those of :func:`scipy.ndimage.label` with a
    3x3 structure, found on the CPU as connected runs of pixels along the rows.
    """
    m = mask.detach().cpu().numpy()
    if not m.any():
        return mask
    h, w = m.shape
    starts, ends = _row_runs(m)
    lab = _run_components(starts, ends, w)
    areas = np.bincount(lab, weights=ends - starts)
    if areas.size <= 1:
        return mask if int(areas.sum()) >= min_area_px else torch.zeros_like(mask)
    keep_min = max(float(min_area_px), float(min_area_fraction) * float(areas.max()))
    keep = areas[lab] >= keep_min
    if keep.all():
        return mask
    # paint the kept runs: +1 at each start, -1 at each end, running sum
    step = np.bincount(starts[keep], minlength=h * (w + 1) + 1) - np.bincount(ends[keep], minlength=h * (w + 1) + 1)
    kept = (np.cumsum(step[:-1]) > 0).reshape(h, w + 1)[:, :w]
    return torch.from_numpy(np.ascontiguousarray(kept)).to(mask.device)


def subtract_background(
    frame: torch.Tensor,
    model: BackgroundModel,
    roi: Roi | None = None,
    *,
    clean: bool = True,
    min_area_fraction: float = 0.02,
    min_area_px: int = 20,
    trim_half_contrast: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The soft background difference and the cleaned binary silhouette of one frame.

    Only the pixels inside ``roi`` are processed; outside it both outputs are zero/``False``.
    An empty silhouette is a normal result (an all-``False`` mask), not an error.

    Args:
        frame: ``(H, W)`` or ``(C, H, W)`` image in [0, 1], the same size and channels as the background.
        model: the camera's :class:`BackgroundModel`.
        roi: ``(x0, y0, x1, y1)`` pixel bounds, ``x1``/``y1`` exclusive, or ``None`` for the full frame.
        clean: apply the 3x3 opening and closing and the small-component removal.
        min_area_fraction: components smaller than this fraction of the largest one are dropped.
        min_area_px: components smaller than this many pixels are dropped.
        trim_half_contrast: drop boundary pixels whose difference is below half that of their
            strongest 3x3 neighbour, so that the mask approximates the half-coverage region of an
            anti-aliased silhouette rather than the (larger) region above the noise threshold.

    Returns:
        diff: ``(H, W)`` ``max_c |frame_c - background_c|`` inside the ROI, 0 outside.
        mask: ``(H, W)`` boolean silhouette.
    """
    x = _as_chw(frame, "frame")
    bg = model.background
    if x.shape[0] != bg.shape[0] and x.shape[0] == 3 and bg.shape[0] == 1:
        x = luminance(x).unsqueeze(0)
    if x.shape != bg.shape:
        raise ConfigError(None, f"frame {tuple(x.shape)} does not match the background {tuple(bg.shape)}")
    h, w = x.shape[-2:]
    x0, y0, x1, y1 = clip_roi(roi, w, h)
    diff = torch.zeros((h, w), dtype=x.dtype, device=x.device)
    mask = torch.zeros((h, w), dtype=torch.bool, device=x.device)
    if x1 <= x0 or y1 <= y0:
        return diff, mask
    d = diff[y0:y1, x0:x1]
    xb, bb = x[:, y0:y1, x0:x1], bg[:, y0:y1, x0:x1].to(x)
    ad = (xb - bb).abs()
    if ad.shape[0] > 1:
        torch.amax(ad, dim=0, out=d)
    else:
        d.copy_(ad[0])
    if model.shadow is not None and x.shape[0] == 3:
        d.copy_(_shadow_suppressed(xb, bb, d, model.shadow, model.threshold))
    if model.known is not None:  # no silhouette where the background is unknown
        d.masked_fill_(~model.known[y0:y1, x0:x1].to(d.device), 0.0)
    m = torch.from_numpy(d.detach().cpu().numpy() > model.threshold).to(x.device)  # faster than torch on the CPU
    if clean:
        m = open_close3(m)
        m = remove_small_components(m, min_area_fraction, min_area_px)
    mask[y0:y1, x0:x1] = m
    if trim_half_contrast:
        # boundary pixels below half the contrast of their strongest neighbour are mostly
        # background (coverage < 1/2): dropping them makes the mask the 1/2-coverage region
        edge = np.flatnonzero((m & ~erode3(m)).cpu().numpy())
        if edge.size:
            r, c = np.divmod(edge, x1 - x0)
            drop = torch.from_numpy(_below_half_local_max(d, r, c)).to(x.device)
            rows = torch.from_numpy(r + y0).to(x.device)[drop]
            cols = torch.from_numpy(c + x0).to(x.device)[drop]
            mask[rows, cols] = False
    return diff, mask


def colour_distortions(x: torch.Tensor, b: torch.Tensor, threshold: float):
    """Horprasert et al.'s distortions of RGB images ``x`` from ``b`` (3, H, W): the brightness distortion
    ``a = x.b / b.b``, the chromaticity distortion ``max_c |x_c - a b_c|``, both (H, W), and where ``b`` is
    bright enough (``|b|`` over three ``threshold``) for its chromaticity to count."""
    bb = (b * b).sum(0)
    a = (x * b).sum(0) / bb.clamp_min(1e-12)
    return a, (x - a * b).abs().amax(0), bb > (3.0 * threshold) ** 2


def _shadow_suppressed(x: torch.Tensor, b: torch.Tensor, d: torch.Tensor, shadow: tuple[float, float],
                       threshold: float) -> torch.Tensor:
    """The difference ``d`` (H, W) with the pixels whose brightness distortion lies in ``shadow`` compared with
    the scaled background ``a B`` (module docstring). Too dark a background has no reliable chromaticity
    and keeps its difference."""
    a, scaled, bright = colour_distortions(x, b, threshold)
    lit = (a >= shadow[0]) & (a <= shadow[1]) & bright
    return torch.where(lit, torch.minimum(scaled, d), d)


def session_background_model(session, cam: int, evidence) -> BackgroundModel | None:
    """Camera ``cam``'s :class:`BackgroundModel` of an opened session under the evidence settings ``evidence``
    (threshold, colour, shadows, known pixels), or None when the session has no plate for it."""
    bg = session.background(cam, colour=evidence.colour)
    if bg is None:
        return None
    known = session.background_known(cam)
    return BackgroundModel.from_images(torch.from_numpy(bg).float(), k_sigma=evidence.k_sigma, margin=evidence.margin,
                                       shadow=evidence.shadow, known=None if known is None else torch.from_numpy(known))


def _below_half_local_max(d: torch.Tensor, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Whether ``d`` at pixels ``(r, c)`` is below half the maximum of ``d`` on their 3x3 neighbourhood.

    Neighbours outside the image are ignored (clamping them to the border repeats pixels
    already in the neighbourhood).
    """
    h, w = d.shape
    offs = np.arange(-1, 2)
    rr = np.clip(r[:, None, None] + offs[None, :, None], 0, h - 1)
    cc = np.clip(c[:, None, None] + offs[None, None, :], 0, w - 1)
    v = torch.take(d, torch.from_numpy((rr * w + cc).reshape(r.size, 9)).to(d.device))
    return (v[:, 4] < 0.5 * v.amax(dim=1)).cpu().numpy()
