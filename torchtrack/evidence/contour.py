"""Silhouette outlines: boundary pixels, Canny support, ordered contours and their sub-pixel refinement.

Coordinates are pixels, ``(x, y)`` with x right and y down, pixel ``(0, 0)`` being the centre
of the top-left pixel. Traced contours follow the orientation convention of
:mod:`torchtrack.evidence.curve`: the foreground is on the *left* as seen on screen, so outer
boundaries run counter-clockwise on screen (negative shoelace area in pixel coordinates), holes
clockwise (positive area), and the outward normal of a unit tangent ``t`` is ``(-t_y, t_x)``.
"""

from __future__ import annotations

import contextlib
import math

import kornia
import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from torchtrack.errors import ConfigError
from torchtrack.evidence.silhouette import Roi, clip_roi, dilate3

__all__ = ["outline", "canny_on_outline", "trace_contours", "refine_subpixel", "signed_area"]


def outline(mask: torch.Tensor) -> torch.Tensor:
    """Inner boundary of a boolean mask: foreground pixels with a 4-neighbour in the background.

    Pixels outside the image count as background, so a silhouette cut by the border is closed
    along it. Computed by shifted boolean slices.

    Args:
        mask: ``(..., H, W)`` boolean silhouette.

    Returns:
        ``(..., H, W)`` boolean outline.

    Example:
        >>> m = torch.zeros(5, 5, dtype=torch.bool); m[1:4, 1:4] = True
        >>> int(outline(m).sum())
        8
    """
    m = mask.bool()
    inner = m.clone()
    inner[..., 1:, :] &= m[..., :-1, :]
    inner[..., :-1, :] &= m[..., 1:, :]
    inner[..., :, 1:] &= m[..., :, :-1]
    inner[..., :, :-1] &= m[..., :, 1:]
    inner[..., 0, :] = False
    inner[..., -1, :] = False
    inner[..., :, 0] = False
    inner[..., :, -1] = False
    return m & ~inner


@contextlib.contextmanager
def _mkldnn(enabled: bool):
    """Switch oneDNN convolutions on or off (``torch.backends.mkldnn.flags`` also touches TF32 and warns)."""
    before = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = before


def _gray(img: torch.Tensor) -> torch.Tensor:
    if img.dim() == 2:
        return img.unsqueeze(0)
    if img.dim() != 3:
        raise ConfigError(None, f"image must be (H, W) or (C, H, W), got {tuple(img.shape)}")
    if img.shape[0] in (1, 3):
        return img
    return img.mean(0, keepdim=True)


def canny_on_outline(
    img: torch.Tensor,
    mask: torch.Tensor,
    roi: Roi | None = None,
    *,
    low_threshold: float = 0.1,
    high_threshold: float = 0.2,
    sigma: float = 1.0,
    kernel_size: int = 5,
    tolerance_px: int = 2,
    mkldnn: bool = False,
    method: str = "band",
) -> torch.Tensor:
    """Canny edges of the image that lie on the silhouette outline.

    An edge pixel is kept when it is within ``tolerance_px`` (Chebyshev distance) of an outline
    pixel of ``mask``, which rejects the edges of a textured background and the subject's
    interior texture. Two implementations:

    * ``method="kornia"``: :func:`kornia.filters.canny` on the whole ROI, then the band test.
    * ``method="band"`` (default, several times faster): the same Canny steps — Gaussian blur
      (reflect border), unnormalised Sobel gradient (replicate border), non-maximum suppression
      along the gradient rounded to 45 degrees, double threshold and 8-connected hysteresis —
      with the blur and gradient computed densely on the ROI by separable filters and slices,
      but suppression, thresholds and hysteresis only on the band's pixels. Hysteresis can then
      only connect weak pixels through the band, which near the outline is where the edge runs.

    The thresholds are on kornia's unnormalised Sobel magnitude (about 2.6 x the contrast of a
    step after the default blur, so the defaults keep steps of contrast above about 0.04-0.08).
    oneDNN (mkldnn) convolutions are disabled by default: on ROI-sized single images on one CPU
    core the native convolution is faster (``scripts/bench_evidence.py`` measures both).

    Args:
        img: ``(H, W)`` or ``(C, H, W)`` image in [0, 1] (3 channels are converted to grey).
        mask: ``(H, W)`` boolean silhouette.
        roi: ``(x0, y0, x1, y1)`` region (``x1``, ``y1`` exclusive), default the full frame.
        low_threshold: hysteresis low threshold.
        high_threshold: hysteresis high threshold.
        sigma: Gaussian blur standard deviation in pixels.
        kernel_size: Gaussian blur window.
        tolerance_px: how far from the outline an edge may lie.
        mkldnn: let convolutions use oneDNN.
        method: ``"band"`` or ``"kornia"``.

    Returns:
        ``(H, W)`` boolean edge map, ``False`` outside the ROI.
    """
    g = _gray(img)
    h, w = g.shape[-2:]
    if mask.shape[-2:] != (h, w):
        raise ConfigError(None, f"mask {tuple(mask.shape)} does not match the image {tuple(g.shape)}")
    x0, y0, x1, y1 = clip_roi(roi, w, h)
    out = torch.zeros((h, w), dtype=torch.bool, device=g.device)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return out
    m = mask[y0:y1, x0:x1]
    if not bool(m.any()):
        return out
    if not 0 < low_threshold <= high_threshold:
        raise ConfigError(None, f"need 0 < low <= high threshold, got {low_threshold}, {high_threshold}")
    crop = g[:, y0:y1, x0:x1].unsqueeze(0)
    if crop.shape[1] == 3:
        crop = kornia.color.rgb_to_grayscale(crop)
    near = outline(m)
    for _ in range(int(tolerance_px)):
        near = dilate3(near)
    with torch.no_grad(), _mkldnn(bool(mkldnn)):
        if method == "kornia":
            _, edges = kornia.filters.canny(
                crop, low_threshold, high_threshold, (kernel_size, kernel_size), (sigma, sigma)
            )
            out[y0:y1, x0:x1] = (edges[0, 0] > 0.5) & near
        elif method == "band":
            band = _band_canny(crop[0, 0], near, low_threshold, high_threshold, sigma, kernel_size)
            out[y0:y1, x0:x1] = band
        else:
            raise ConfigError(None, f"unknown canny method {method!r} (use 'band' or 'kornia')")
    return out


def _band_canny(img: torch.Tensor, band: torch.Tensor, low: float, high: float, sigma: float, ksize: int):
    """Canny edges restricted to the pixels of ``band`` (see :func:`canny_on_outline`)."""
    h, w = img.shape
    x = img[None, None]
    if ksize > 1:
        xs = torch.arange(ksize, dtype=img.dtype, device=img.device) - (ksize - 1) / 2
        k1 = torch.exp(-(xs * xs) / (2.0 * sigma * sigma))
        k1 = k1 / k1.sum()  # the kernel of kornia.filters.get_gaussian_kernel1d
        p = ksize // 2
        x = F.pad(x, (p, p, p, p), mode="reflect")
        x = F.conv2d(F.conv2d(x, k1.view(1, 1, 1, -1)), k1.view(1, 1, -1, 1))
    q = F.pad(x, (1, 1, 1, 1), mode="replicate")[0, 0]
    sx = q[:-2] + 2 * q[1:-1] + q[2:]  # vertical smoothing, (h, w + 2)
    gx = sx[:, 2:] - sx[:, :-2]
    sy = q[:, :-2] + 2 * q[:, 1:-1] + q[:, 2:]  # horizontal smoothing, (h + 2, w)
    gy = sy[2:] - sy[:-2]
    flat = band.reshape(-1).nonzero()[:, 0]
    if flat.numel() == 0:
        return torch.zeros_like(band)
    r, c = flat // w, flat % w
    bx, by = torch.take(gx, flat), torch.take(gy, flat)
    mag_pad = torch.zeros((h + 2, w + 2), dtype=img.dtype, device=img.device)  # zero outside: never a maximum
    mag_pad[1:-1, 1:-1] = (gx * gx + gy * gy + 1e-6).sqrt()
    pflat = (r + 1) * (w + 2) + (c + 1)
    mag = torch.take(mag_pad, pflat)
    ang = torch.rad2deg(torch.atan2(by, bx))
    sector = torch.remainder(torch.round(ang / 45.0), 4).long()  # 0: x, 1: +45 deg (y down), 2: y, 3: -45 deg
    step = torch.tensor([1, (w + 2) + 1, (w + 2), (w + 2) - 1], device=img.device)[sector]
    fwd = torch.take(mag_pad, pflat + step)
    bwd = torch.take(mag_pad, pflat - step)
    diagonal = (sector == 1) | (sector == 3)
    keep = torch.where(diagonal, (mag > fwd) & (mag > bwd), (mag > bwd) & (mag >= fwd))
    weak = keep & (mag > low)
    strong = keep & (mag > high)
    if not bool(strong.any()):
        return torch.zeros_like(band)
    wmap = np.zeros(h * w, dtype=bool)
    flat_np = flat.cpu().numpy()
    wmap[flat_np[weak.cpu().numpy()]] = True
    lab, n = ndimage.label(wmap.reshape(h, w), structure=np.ones((3, 3), dtype=bool))
    lab = lab.reshape(-1)
    good = np.zeros(n + 1, dtype=bool)
    good[lab[flat_np[strong.cpu().numpy()]]] = True
    good[0] = False
    return torch.from_numpy(good[lab].reshape(h, w)).to(band.device)


def signed_area(poly: torch.Tensor) -> torch.Tensor:
    """Shoelace area of a closed polyline ``(K, 2)`` in pixel coordinates.

    Negative for a contour running counter-clockwise on screen (x right, y down).
    """
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * (x * torch.roll(y, -1) - torch.roll(x, -1) * y).sum()


def _trace_numpy(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crack-following on a boolean (H, W) array.

    Returns the crack midpoints (n, 2) ordered cycle by cycle, the cycle start offsets, and the
    shoelace area of each cycle.
    """
    h, w = m.shape
    p = np.pad(m, 1)
    fg = p[1:-1, 1:-1]
    up, lf, dn, rt = ~p[:-2, 1:-1], ~p[1:-1, :-2], ~p[2:, 1:-1], ~p[1:-1, 2:]
    r, c = np.nonzero(fg & (up | lf | dn | rt))  # boundary pixels, one scan of the image
    wv = w + 1  # vertices (i, j), i in 0..h, j in 0..w, at pixel corners (j - 0.5, i - 0.5)
    parts = []
    # (crack test, start vertex offset (di, dj), end offset, direction, midpoint offset (dx, dy));
    # directions on screen: 0 = +x, 1 = +y, 2 = -x, 3 = -y; the foreground lies on the left
    specs = (
        (up, (0, 1), (0, 0), 2, (0.0, -0.5)),  # top side, walked right to left
        (lf, (0, 0), (1, 0), 1, (-0.5, 0.0)),  # left side, walked downwards
        (dn, (1, 0), (1, 1), 0, (0.0, 0.5)),  # bottom side, walked left to right
        (rt, (1, 1), (0, 1), 3, (0.5, 0.0)),  # right side, walked upwards
    )
    for side, (si, sj), (ei, ej), d, (mx, my) in specs:
        sel = side[r, c]
        rr, cc = r[sel], c[sel]
        parts.append(
            (
                (rr + si) * wv + (cc + sj),
                (rr + ei) * wv + (cc + ej),
                np.full(rr.shape, d, dtype=np.int64),
                np.stack((cc + mx, rr + my), -1),
            )
        )
    start = np.concatenate([q[0] for q in parts])
    end = np.concatenate([q[1] for q in parts])
    dirs = np.concatenate([q[2] for q in parts])
    mid = np.concatenate([q[3] for q in parts]).astype(np.float64)
    n = start.size
    if n == 0:
        return mid.reshape(0, 2), np.zeros(0, dtype=np.int64), np.zeros(0)
    # outgoing crack by (start vertex, direction): a sorted key table, O(n log n) in the boundary length
    keys = start * 4 + dirs
    key_order = np.argsort(keys, kind="stable")
    sorted_keys = keys[key_order]

    def _out(q: np.ndarray) -> np.ndarray:
        i = np.minimum(np.searchsorted(sorted_keys, q), n - 1)
        return np.where(sorted_keys[i] == q, key_order[i], -1)

    base = end * 4
    right = _out(base + (dirs + 1) % 4)  # at a saddle, turning right joins diagonal pixels (8-connected)
    straight = _out(base + dirs)
    left = _out(base + (dirs + 3) % 4)
    succ = np.where(right >= 0, right, np.where(straight >= 0, straight, left))
    # cycle labels: the smallest edge id of each cycle, by pointer jumping
    steps = int(math.ceil(math.log2(max(n, 2)))) + 1
    lab = np.arange(n)
    nxt = succ.copy()
    for _ in range(steps):
        lab = np.minimum(lab, lab[nxt])
        nxt = nxt[nxt]
    # rank inside each cycle: distance to the cycle's tail (the edge before its head), Wyllie's list ranking
    is_head = lab == np.arange(n)
    tail = is_head[succ]
    nxt = np.where(tail, np.arange(n), succ)
    dist = np.where(tail, 0, 1)
    for _ in range(steps):
        dist = dist + dist[nxt]
        nxt = nxt[nxt]
    order = np.lexsort((-dist, lab))
    lab_sorted = lab[order]
    starts = np.flatnonzero(np.r_[True, lab_sorted[1:] != lab_sorted[:-1]])
    pts = mid[order]
    nxt_pts = np.roll(pts, -1, axis=0)
    ends = np.r_[starts[1:], n]
    nxt_pts[ends - 1] = pts[starts]  # close each cycle
    cross = pts[:, 0] * nxt_pts[:, 1] - nxt_pts[:, 0] * pts[:, 1]
    area = 0.5 * np.add.reduceat(cross, starts)
    return pts, starts, area


def trace_contours(
    mask: torch.Tensor,
    roi: Roi | None = None,
    *,
    min_points: int = 8,
    dtype: torch.dtype = torch.float32,
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Ordered closed boundary polylines of a binary silhouette (outer boundaries and holes).

    The boundary between each foreground pixel and a 4-neighbour in the background is a unit
    "crack"; cracks are chained into cycles (at a saddle the foreground is taken as
    8-connected, the background as 4-connected, as in :func:`scipy.ndimage.label` with a 3x3
    structure). Each cycle is returned as the ordered midpoints of its cracks — exactly the
    polyline that marching squares gives at level 0.5 on the pixel-centre grid — with the
    foreground on its left as seen on screen: outer boundaries counter-clockwise on screen,
    holes clockwise. Chaining, cycle labelling (pointer jumping) and ordering (list ranking)
    are vectorised in NumPy.

    Args:
        mask: ``(H, W)`` boolean silhouette; pixels outside count as background.
        roi: only trace inside ``(x0, y0, x1, y1)``; coordinates stay those of the full image.
        min_points: cycles with fewer cracks are dropped (isolated pixels have 4).
        dtype: floating dtype of the result.

    Returns:
        outer: list of ``(K, 2)`` outer contours, longest first.
        holes: list of ``(K, 2)`` hole contours, longest first.

    Example:
        >>> m = torch.zeros(6, 6, dtype=torch.bool); m[1:5, 1:5] = True; m[2:4, 2:4] = False
        >>> outer, holes = trace_contours(m, min_points=4)
        >>> [c.shape[0] for c in outer], [c.shape[0] for c in holes]
        ([16], [8])
    """
    if mask.dim() != 2:
        raise ConfigError(None, f"mask must be (H, W), got {tuple(mask.shape)}")
    h, w = mask.shape
    x0, y0, x1, y1 = clip_roi(roi, w, h)
    m = mask[y0:y1, x0:x1].detach().bool().cpu().numpy()
    pts, starts, area = _trace_numpy(m)
    outer: list[torch.Tensor] = []
    holes: list[torch.Tensor] = []
    if pts.shape[0] == 0:
        return outer, holes
    pts = pts + np.array([x0, y0], dtype=np.float64)
    ends = np.r_[starts[1:], pts.shape[0]]
    for a, b, ar in zip(starts, ends, area):
        if b - a < min_points:
            continue
        c = torch.from_numpy(np.ascontiguousarray(pts[a:b])).to(device=mask.device, dtype=dtype)
        (outer if ar < 0 else holes).append(c)
    outer.sort(key=lambda c: -c.shape[0])
    holes.sort(key=lambda c: -c.shape[0])
    return outer, holes


def refine_subpixel(
    points: torch.Tensor,
    normals_2d: torch.Tensor,
    diff_img: torch.Tensor,
    threshold: float,
    *,
    background: torch.Tensor | None = None,
    radius: float = 3.0,
    step: float = 0.25,
    edges: torch.Tensor | None = None,
    support_px: int = 2,
    unsupported_weight: float = 0.3,
    offset: tuple[float, float] = (0.0, 0.0),
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Move contour points along their normals to the sub-pixel half-contrast crossing.

    For each point a profile is sampled bilinearly (``grid_sample``) along its outward normal at
    offsets ``-radius .. radius`` (step ``step``). With the signed background difference
    ``d = I - B`` an anti-aliased boundary gives ``d = a (F - B)`` (``a`` the foreground
    coverage), so the boundary (``a = 1/2``) is where :math:`g = d - \tfrac12 (F - B)` changes
    sign. The local foreground ``F`` is the mean of the frame on the inner end of the profile;
    with ``background`` given, ``B`` is sampled along the profile, so a textured background does
    not bias the crossing; without it the level is the mean of the inner and outer ends of ``d``.
    Several channels are projected onto the local contrast direction. The crossing nearest to
    the start point is found by linear interpolation between profile samples.

    A point keeps weight 1 when its contrast exceeds ``threshold`` and a crossing exists; it is
    left in place with weight 0 otherwise. With ``edges`` (Canny on the outline), points with no
    edge pixel within ``support_px`` (Chebyshev) of the refined position get
    ``unsupported_weight``.

    Args:
        points: ``(N, 2)`` contour points (pixels, image coordinates).
        normals_2d: ``(N, 2)`` unit outward normals.
        diff_img: ``(H, W)`` or ``(C, H, W)`` background difference, preferably signed ``I - B``
            (an absolute difference works where the subject is brighter or darker all round).
        threshold: minimum contrast ``|F - B|`` for a valid crossing.
        background: ``(H, W)`` or ``(C, H, W)`` background image over the same pixels.
        radius: half-length of the profile (pixels).
        step: sampling step along the profile (pixels).
        edges: ``(H, W)`` boolean Canny edges over the same pixels.
        support_px: search radius for a supporting edge.
        unsupported_weight: weight of refined points without Canny support.
        offset: ``(x0, y0)`` image position of ``diff_img[..., 0, 0]`` (for ROI crops).

    Returns:
        refined: ``(N, 2)`` refined points (image coordinates).
        weights: ``(N,)`` confidences in [0, 1].
    """
    if points.dim() != 2 or points.shape[-1] != 2 or normals_2d.shape != points.shape:
        raise ConfigError(None, f"points and normals must be (N, 2), got {tuple(points.shape)}")
    if radius <= 0 or step <= 0:
        raise ConfigError(None, f"radius and step must be > 0, got {radius}, {step}")
    d = diff_img.unsqueeze(0) if diff_img.dim() == 2 else diff_img
    nc, h, w = d.shape
    n = points.shape[0]
    dtype, dev = d.dtype, d.device
    if n == 0:
        return points.clone(), points.new_zeros(0)
    p = points.to(dtype) - torch.tensor(offset, dtype=dtype, device=dev)
    nrm = normals_2d.to(dtype)
    m = int(round(2 * radius / step)) + 1
    o = torch.linspace(-radius, radius, m, dtype=dtype, device=dev)
    pos = p.unsqueeze(1) + o.view(1, m, 1) * nrm.unsqueeze(1)  # (N, M, 2)
    scale = torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], dtype=dtype, device=dev)
    grid = (pos * scale - 1.0).unsqueeze(0)  # align_corners=True: pixel centres at integers

    def _sample(img: torch.Tensor) -> torch.Tensor:
        v = F.grid_sample(img.unsqueeze(0), grid, mode="bilinear", padding_mode="border", align_corners=True)
        return v[0]  # (C, N, M)

    prof = _sample(d)
    n_end = max(1, int(round(1.0 / step)))  # the last pixel at each end of the profile
    d_in = prof[..., :n_end].mean(-1)  # (C, N)
    d_out = prof[..., -n_end:].mean(-1)
    if background is not None:
        b = background.unsqueeze(0) if background.dim() == 2 else background
        bprof = _sample(b.to(dtype))
        f_in = d_in + bprof[..., :n_end].mean(-1)  # foreground level F
        g = prof - 0.5 * (f_in.unsqueeze(-1) - bprof)
        contrast_vec = f_in - bprof[..., -n_end:].mean(-1)
    else:
        g = prof - 0.5 * (d_in + d_out).unsqueeze(-1)
        contrast_vec = d_in - d_out
    contrast = contrast_vec.norm(dim=0)  # (N,)
    u = contrast_vec / contrast.clamp_min(torch.finfo(dtype).eps)
    gp = (g * u.unsqueeze(-1)).sum(0)  # (N, M): positive inside, negative outside
    g0, g1 = gp[:, :-1], gp[:, 1:]
    down = (g0 > 0) & (g1 <= 0)
    frac = g0 / (g0 - g1).where(down, torch.ones_like(g0))
    s_cross = o[:-1] + step * frac.clamp(0, 1)
    cand = torch.where(down, s_cross.abs(), torch.full_like(s_cross, math.inf))
    best = cand.argmin(dim=1)
    found = torch.isfinite(cand.gather(1, best[:, None]))[:, 0]
    s_best = s_cross.gather(1, best[:, None])[:, 0]
    ok = found & (contrast > threshold)
    shift = torch.where(ok, s_best, torch.zeros_like(s_best))
    refined = points.to(dtype) + shift.unsqueeze(-1) * nrm
    weights = ok.to(dtype)
    if edges is not None and bool(ok.any()):
        e = edges.bool()
        q = torch.round(refined - torch.tensor(offset, dtype=dtype, device=dev)).long()
        r = int(support_px)
        k = torch.arange(-r, r + 1, device=dev)
        qx = (q[:, 0:1, None] + k.view(1, 1, -1)).expand(-1, 2 * r + 1, -1)
        qy = (q[:, 1:2, None] + k.view(1, -1, 1)).expand(-1, -1, 2 * r + 1)
        inside = (qx >= 0) & (qx < e.shape[1]) & (qy >= 0) & (qy < e.shape[0])
        hit = e[qy.clamp(0, e.shape[0] - 1), qx.clamp(0, e.shape[1] - 1)] & inside
        supported = hit.flatten(1).any(dim=1)
        weights = torch.where(supported, weights, weights * unsupported_weight)
    return refined.to(points.dtype), weights.to(points.dtype)
