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
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from torchtrack.errors import ConfigError
from torchtrack.evidence.silhouette import Roi, clip_roi, dilate_box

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
      with the blur (separable multiply-adds, the same sums as a convolution) and gradient
      computed densely on the ROI, but the gradient magnitude, suppression, thresholds and
      hysteresis only on the band's pixels. Hysteresis can then only connect weak pixels
      through the band, which near the outline is where the edge runs.

    The thresholds are on kornia's unnormalised Sobel magnitude (about 2.6 x the contrast of a
    step after the default blur, so the defaults keep steps of contrast above about 0.04-0.08).
    oneDNN (mkldnn) convolutions, used by the kornia method only, are disabled by default: on
    ROI-sized single images on one CPU core the native convolution is faster
    (``scripts/bench_evidence.py`` measures both).

    Args:
        img: ``(H, W)`` or ``(C, H, W)`` image in [0, 1] (3 channels are converted to grey).
        mask: ``(H, W)`` boolean silhouette.
        roi: ``(x0, y0, x1, y1)`` region (``x1``, ``y1`` exclusive), default the full frame.
        low_threshold: hysteresis low threshold.
        high_threshold: hysteresis high threshold.
        sigma: Gaussian blur standard deviation in pixels.
        kernel_size: Gaussian blur window.
        tolerance_px: how far from the outline an edge may lie.
        mkldnn: let the kornia method's convolutions use oneDNN.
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
    near = dilate_box(outline(mask[y0:y1, x0:x1]), int(tolerance_px))
    band = np.flatnonzero(near.cpu().numpy())
    if band.size == 0:  # an empty silhouette has an empty outline
        return out
    if not 0 < low_threshold <= high_threshold:
        raise ConfigError(None, f"need 0 < low <= high threshold, got {low_threshold}, {high_threshold}")
    crop = g[:, y0:y1, x0:x1].unsqueeze(0)
    if crop.shape[1] == 3:
        crop = kornia.color.rgb_to_grayscale(crop)
    with torch.no_grad():
        if method == "kornia":
            with _mkldnn(bool(mkldnn)):
                _, edges = kornia.filters.canny(
                    crop, low_threshold, high_threshold, (kernel_size, kernel_size), (sigma, sigma)
                )
            out[y0:y1, x0:x1] = (edges[0, 0] > 0.5) & near
        elif method == "band":
            idx = _band_canny(crop[0, 0], band, low_threshold, high_threshold, sigma, kernel_size)
            cw = x1 - x0
            rows = torch.from_numpy(idx // cw + y0).to(g.device)
            cols = torch.from_numpy(idx % cw + x0).to(g.device)
            out[rows, cols] = True
        else:
            raise ConfigError(None, f"unknown canny method {method!r} (use 'band' or 'kornia')")
    return out


def _correlate_taps(x: torch.Tensor, k1: torch.Tensor, dim: int) -> torch.Tensor:
    """Valid correlation of ``x`` with the 1-D kernel ``k1`` along ``dim`` (0: y, 1: x).

    The taps are multiply-added in order, which gives the same float32 sums as ``conv2d`` with
    the kernel, without its im2col copy.
    """
    n = x.shape[dim] - k1.numel() + 1
    acc = x.narrow(dim, 0, n) * k1[0]
    for i in range(1, k1.numel()):
        acc = torch.addcmul(acc, x.narrow(dim, i, n), k1[i])
    return acc


def _find(sorted_idx: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Positions of the values ``want`` in the sorted array ``sorted_idx``, -1 where absent."""
    if sorted_idx.size == 0:
        return np.full(want.shape, -1)
    j = np.minimum(np.searchsorted(sorted_idx, want), sorted_idx.size - 1)
    return np.where(sorted_idx[j] == want, j, -1)


def _shifted(idx: np.ndarray, w: int, dy: int, dx: int) -> np.ndarray:
    """Flat indices of the pixels ``(dy, dx)`` away from ``idx`` (row width ``w``), -1 off the row."""
    col = idx % w + dx
    return np.where((col >= 0) & (col < w), idx + dy * w + dx, -1)


def _label8(idx: np.ndarray, w: int) -> np.ndarray:
    """Component labels of the 8-connected pixel set given by sorted flat indices ``idx`` (row width ``w``)."""
    n = idx.size
    # each pixel links to its right, lower-left, lower and lower-right neighbours, or to itself
    nbr = np.stack([_find(idx, _shifted(idx, w, dy, dx)) for dy, dx in ((0, 1), (1, -1), (1, 0), (1, 1))], -1)
    nbr = np.where(nbr >= 0, nbr, np.arange(n)[:, None])
    graph = csr_matrix((np.ones(4 * n, dtype=bool), nbr.ravel(), np.arange(0, 4 * n + 1, 4)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _hysteresis(band: np.ndarray, weak: np.ndarray, strong: np.ndarray, w: int) -> np.ndarray:
    """The weak band pixels 8-connected to a strong one through weak pixels (``strong`` implies ``weak``).

    A component of the weak-only pixels is kept when one of its pixels touches a strong pixel,
    so only the (usually few) weak-only pixels are labelled.

    Returns:
        the sorted flat indices of the kept pixels.
    """
    only = np.flatnonzero(weak & ~strong)
    if only.size == 0:
        return band[strong]
    only_idx, strong_idx = band[only], band[strong]
    lab = _label8(only_idx, w)
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    touch = np.zeros(only.size, dtype=bool)
    for dy, dx in offsets:
        touch |= _find(strong_idx, _shifted(only_idx, w, dy, dx)) >= 0
    good = np.zeros(int(lab.max()) + 1, dtype=bool)
    good[lab[touch]] = True
    keep = strong.copy()
    keep[only[good[lab]]] = True
    return band[keep]


# suppression neighbour (row, column) offsets of the four gradient sectors
_SECTOR_DR = np.array([0, 1, 1, 1])
_SECTOR_DC = np.array([1, 1, 0, -1])


def _band_canny(img: torch.Tensor, band: np.ndarray, low: float, high: float, sigma: float, ksize: int) -> np.ndarray:
    """Canny edges restricted to the band pixels (see :func:`canny_on_outline`).

    The blur and the Sobel gradient are dense; the gradient magnitude is computed at the band's
    pixels and at their two suppression neighbours only, and hysteresis links the weak band
    pixels as a sparse 8-connected graph.

    Args:
        img: ``(H, W)`` grey image.
        band: sorted flat indices (row-major) of the band's pixels.
        low: hysteresis low threshold.
        high: hysteresis high threshold.
        sigma: Gaussian blur standard deviation.
        ksize: Gaussian blur window.

    Returns:
        the sorted flat indices of the edge pixels.
    """
    h, w = img.shape
    x = img
    if ksize > 1:
        xs = torch.arange(ksize, dtype=img.dtype, device=img.device) - (ksize - 1) / 2
        k1 = torch.exp(-(xs * xs) / (2.0 * sigma * sigma))
        k1 = k1 / k1.sum()  # the kernel of kornia.filters.get_gaussian_kernel1d
        p = ksize // 2
        x = F.pad(x[None, None], (p, p, p, p), mode="reflect")[0, 0]
        x = _correlate_taps(_correlate_taps(x, k1, 1), k1, 0)
    q = F.pad(x[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    gx = torch.add(q[:-2], q[1:-1], alpha=2) + q[2:]  # vertical smoothing, (h, w + 2)
    gx = gx[:, 2:] - gx[:, :-2]
    gy = torch.add(q[:, :-2], q[:, 1:-1], alpha=2) + q[:, 2:]  # horizontal smoothing, (h + 2, w)
    gy = gy[2:] - gy[:-2]
    flat = torch.from_numpy(band).to(img.device)
    bx, by = torch.take(gx, flat), torch.take(gy, flat)
    mag = (bx * bx + by * by + 1e-6).sqrt()
    ang = torch.rad2deg(torch.atan2(by, bx))
    sector = torch.remainder(torch.round(ang / 45.0), 4).long()  # 0: x, 1: +45 deg (y down), 2: y, 3: -45 deg
    # the suppression neighbours along the sector, forward then backward; outside the image the
    # magnitude is zero, never a maximum
    sec = sector.cpu().numpy()
    r, c = np.divmod(band, w)
    dr, dc = _SECTOR_DR[sec], _SECTOR_DC[sec]
    nr, nc = np.concatenate((r + dr, r - dr)), np.concatenate((c + dc, c - dc))
    inside_np = (nr >= 0) & (nr < h) & (nc >= 0) & (nc < w)
    nflat = torch.from_numpy(np.where(inside_np, nr * w + nc, 0)).to(img.device)
    inside = torch.from_numpy(inside_np).to(img.device)
    nx, ny = torch.take(gx, nflat), torch.take(gy, nflat)
    nmag = torch.where(inside, (nx * nx + ny * ny + 1e-6).sqrt(), 0.0).cpu().numpy()
    fwd, bwd = nmag[: band.size], nmag[band.size :]
    mag_np = mag.cpu().numpy()  # the comparisons in NumPy, many times faster than torch's on the CPU
    keep = np.where(sec % 2 == 1, (mag_np > fwd) & (mag_np > bwd), (mag_np > bwd) & (mag_np >= fwd))
    weak = keep & (mag_np > low)
    strong = keep & (mag_np > high)
    if not strong.any():
        return np.zeros(0, dtype=np.int64)
    return _hysteresis(band, weak, strong, w)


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
    p = np.zeros((h + 2, w + 2), dtype=bool)
    p[1:-1, 1:-1] = m
    inner = p[:-2, 1:-1] & p[1:-1, :-2] & p[2:, 1:-1] & p[1:-1, 2:]
    r, c = np.divmod(np.flatnonzero(m & ~inner), w)  # boundary pixels, one scan of the image
    pf, wp = p.ravel(), w + 2
    k = (r + 1) * wp + (c + 1)
    up, lf, dn, rt = ~pf[k - wp], ~pf[k - 1], ~pf[k + wp], ~pf[k + 1]  # background 4-neighbours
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
    for sel, (si, sj), (ei, ej), d, (mx, my) in specs:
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
    ``unsupported_weight`` (one lookup per point in the edge map dilated by ``support_px``).
    The profile positions are computed in NumPy, so gradients reach ``refined`` from
    ``points`` and ``normals_2d`` directly, with the found shift taken as a constant.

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
    # the sample positions as rows of interleaved (x, y) pairs, (N, 2M), tiled in NumPy, which is
    # much faster at it than torch's broadcasting over a trailing dimension of 2
    p_np, nrm_np, o_np = p.detach().cpu().numpy(), nrm.detach().cpu().numpy(), o.cpu().numpy()
    pos = np.tile(p_np, (1, m)) + np.repeat(o_np, 2) * np.tile(nrm_np, (1, m))
    scale = np.array([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], dtype=pos.dtype)
    grid = torch.from_numpy(pos * np.tile(scale, m) - 1.0).to(dev).view(1, n, m, 2)  # align_corners=True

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
    # (N, M): positive inside, negative outside
    gp = g[0] * u[0].unsqueeze(-1) if nc == 1 else (g * u.unsqueeze(-1)).sum(0)
    g0, g1 = gp[:, :-1], gp[:, 1:]
    gp_np = gp.detach().cpu().numpy()
    down = torch.from_numpy((gp_np[:, :-1] > 0) & (gp_np[:, 1:] <= 0)).to(dev)  # NumPy compares faster
    frac = g0 / (g0 - g1).where(down, 1.0)  # a crossing where down (there g0 - g1 > 0); no inf elsewhere
    s_cross = o[:-1] + step * frac.clamp(0, 1)
    cand = torch.where(down, s_cross.abs(), math.inf)
    dist, best = cand.min(dim=1)  # the first crossing nearest to the start point
    s_best = s_cross.gather(1, best[:, None])[:, 0]
    ok = torch.isfinite(dist) & (contrast > threshold)
    shift = torch.where(ok, s_best, torch.zeros_like(s_best))
    refined = points.to(dtype) + shift.unsqueeze(-1) * nrm
    weights = ok.to(dtype)
    if edges is not None and bool(ok.any()):
        r = int(support_px)
        eh, ew = edges.shape[-2:]
        supported = torch.zeros(n, dtype=torch.bool, device=dev)
        if r >= 0:
            # an edge pixel within r of a point is an edge pixel of the r-dilated map at the point
            near = torch.zeros((eh + 2 * r, ew + 2 * r), dtype=torch.bool, device=dev)
            near[r : r + eh, r : r + ew] = edges.bool()
            near = dilate_box(near, r)
            q = torch.round(refined - torch.tensor(offset, dtype=dtype, device=dev)).long() + r
            qx, qy = q[:, 0], q[:, 1]
            inside = (qx >= 0) & (qx < ew + 2 * r) & (qy >= 0) & (qy < eh + 2 * r)
            supported = near[qy.clamp(0, eh + 2 * r - 1), qx.clamp(0, ew + 2 * r - 1)] & inside
        weights = torch.where(supported, weights, weights * unsupported_weight)
    return refined.to(points.dtype), weights.to(points.dtype)
