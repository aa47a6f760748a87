"""Internal occluding contours: intensity edges searched along the model's predicted rims.

Where a part passes in front of another (a forearm across the chest), its occluding contour
lies inside the silhouette and background subtraction cannot see it. The image still shows
it as an intensity step between the two surfaces. For every predicted rim node of such an
*internal* contour, :func:`search_along_normals` samples the image along the node's image
normal and returns the strongest step within a search radius, located to sub-pixel accuracy
by a parabola through the peak of the smoothed derivative. The step's position is the
contour point ``z`` of that node (a model-driven search, as in RAPiD-style edge trackers),
and the node's image normal is the contour's normal.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["search_along_normals"]


def _gaussian_derivative(sigma: float, step: float, dtype, device) -> torch.Tensor:
    """1D kernel: derivative of a Gaussian of ``sigma`` pixels, sampled every ``step`` pixels (per pixel)."""
    half = max(1, int(math.ceil(3.0 * sigma / step)))
    t = torch.arange(-half, half + 1, dtype=dtype, device=device) * step
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g = g / g.sum()
    return -(t / sigma**2) * g  # d/dt of the normalised Gaussian, so that conv gives d profile / d t


def search_along_normals(
    image: torch.Tensor,
    uv: torch.Tensor,
    normal: torch.Tensor,
    *,
    radius_px: float = 5.0,
    step_px: float = 0.5,
    sigma_px: float = 1.0,
    width_px: float = 1.0,
    min_step: float = 0.02,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The strongest intensity step along each point's normal, to sub-pixel accuracy.

    The profile is the mean of three bilinear samplings of ``image`` along the normal, at
    ``-width_px``, 0 and ``+width_px`` along the tangent; it is smoothed by a Gaussian
    derivative of ``sigma_px``, and the peak of its magnitude within ``radius_px`` of the
    point is refined by a parabola through the peak and its two neighbours.

    Args:
        image: (H, W) float image (any intensity scale; ``min_step`` is in its units per pixel).
        uv: (M, 2) start points, pixels (x right, y down; pixel centres at integers).
        normal: (M, 2) unit image normals (the search direction; its sign does not matter).
        radius_px: farthest offset searched, pixels.
        step_px: sampling step along the normal, pixels.
        sigma_px: scale of the smoothing derivative, pixels.
        width_px: offset of the two side profiles along the tangent, pixels.
        min_step: weakest derivative magnitude accepted as an edge (intensity per pixel).

    Returns:
        z (M, 2) the edge points, strength (M,) the derivative magnitude at the edge, and found (M,)
        where an edge was found inside the image (a peak strictly within the search range and at
        least ``min_step`` strong).

    Example:
        >>> img = torch.zeros(20, 20); img[:, 10:] = 1.0
        >>> z, s, ok = search_along_normals(img, torch.tensor([[8.0, 10.0]]), torch.tensor([[1.0, 0.0]]))
        >>> round(float(z[0, 0]), 2), bool(ok[0])
        (9.5, True)
    """
    if image.ndim != 2:
        raise ValueError(f"image must be (H, W), got {tuple(image.shape)}")
    M = uv.shape[0]
    dtype, device = image.dtype, image.device
    H, W = image.shape
    if M == 0:
        empty = torch.zeros(0, dtype=dtype, device=device)
        return torch.zeros(0, 2, dtype=dtype, device=device), empty, empty.bool()
    uv = uv.to(dtype)
    normal = normal.to(dtype)
    kernel = _gaussian_derivative(sigma_px, step_px, dtype, device)
    half = (kernel.numel() - 1) // 2
    n_core = int(round(radius_px / step_px))
    t = torch.arange(-(n_core + half), n_core + half + 1, dtype=dtype, device=device) * step_px  # (T,)
    tangent = torch.stack([-normal[:, 1], normal[:, 0]], -1)
    side = torch.tensor([-width_px, 0.0, width_px], dtype=dtype, device=device)
    pts = (
        uv.view(M, 1, 1, 2)
        + t.view(1, 1, -1, 1) * normal.view(M, 1, 1, 2)
        + side.view(1, 3, 1, 1) * tangent.view(M, 1, 1, 2)
    )  # (M, 3, T, 2)
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], dtype=dtype, device=device)
    grid = (pts * scale - 1.0).view(1, M * 3, -1, 2)
    samples = F.grid_sample(image.view(1, 1, H, W), grid, mode="bilinear", padding_mode="border", align_corners=True)
    profile = samples.view(M, 3, -1).mean(1)  # (M, T)
    deriv = F.conv1d(profile.unsqueeze(1), kernel.flip(0).view(1, 1, -1)).squeeze(1)  # (M, 2 n_core + 1)
    mag = deriv.abs()
    peak = mag.argmax(1)
    last = mag.shape[1] - 1
    inner = (peak > 0) & (peak < last)
    i0 = peak.clamp(1, last - 1)
    a, b, c = (mag.gather(1, (i0 + d).unsqueeze(1)).squeeze(1) for d in (-1, 0, 1))
    denom = a - 2 * b + c
    delta = torch.where(denom < 0, 0.5 * (a - c) / denom.clamp(max=-1e-12), torch.zeros_like(b))
    offset = (peak.to(dtype) - n_core + delta.clamp(-0.5, 0.5)) * step_px
    z = uv + offset.unsqueeze(-1) * normal
    strength = mag.gather(1, peak.unsqueeze(1)).squeeze(1)
    in_image = (z[:, 0] >= 0) & (z[:, 0] <= W - 1) & (z[:, 1] >= 0) & (z[:, 1] <= H - 1)
    found = inner & (strength >= min_step) & in_image
    return z, strength, found
