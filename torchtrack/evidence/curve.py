"""Fit2DDeformableModel: a smooth, differentiable closed curve through an occluding contour,
and the contour-plane normals ``k_z`` of the occluding-contour theorem.

The curve is a periodic uniform cubic B-spline fitted by penalised least squares (a
P-spline, Eilers & Marx 1996): the data term pulls the curve to the weighted contour points,
a second-difference penalty on the control points plays the role of the snake's rigidity.
Its normal matrix is cyclic banded; folding the control-point order
``(0, n-1, 1, n-2, ...)`` turns it into an ordinary banded SPD matrix of half-bandwidth 7,
factorised once with LAPACK's banded Cholesky in O(n). The solve is a custom autograd
function, so the control points, and everything evaluated from them, are differentiable
with respect to the contour points.

Orientation convention (shared with :mod:`torchtrack.evidence.contour`): contours are
ordered with the foreground on the *left* as seen on screen (image x right, y down), i.e.
outer boundaries run counter-clockwise on screen and holes clockwise. For a unit tangent
``t = (t_x, t_y)`` the outward normal (from the silhouette into the background) is then
``(-t_y, t_x)``.

The contour-plane normal: with ``r(z) = K^-1 [z, 1]`` the viewing ray of a contour point
``z`` and ``r_dot = K^-1 [t, 0]`` the back-projected tangent, the plane through the camera
centre containing both has normal ``k_z ∝ r × r_dot``. The same plane is the back-projection
of the image line ``l = [z, 1] × [t, 0]``, whose normal is ``K^T l`` — this is how it is
computed (no matrix inverse). ``k_z`` is signed to point to the outside of the silhouette,
so that the outward surface normal ``n`` of a body at its occluding contour satisfies
``n · k_z = 1`` (the paper's theorem; MatchPoints keeps nodes with ``n · k_z >= eps``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.linalg import cho_solve_banded, cholesky_banded

from torchtrack.errors import ConfigError

__all__ = [
    "ClosedCurve",
    "fit_closed_curve",
    "contour_plane_normals",
    "contour_normals_2d",
    "outward_normals_2d",
    "chord_length_params",
    "bspline_basis",
]

_BANDWIDTH = 7  # half-bandwidth of the folded cyclic system (2 * 3 + 1)


def _eps(x: torch.Tensor) -> float:
    return float(torch.finfo(x.dtype).eps) if x.is_floating_point() else 1e-12


def _unit(v: torch.Tensor) -> torch.Tensor:
    """Normalise the last dim, clamped before the root so that the gradient is never NaN."""
    n2 = (v * v).sum(-1, keepdim=True).clamp_min(_eps(v) ** 2)
    return v / n2.sqrt()


def outward_normals_2d(t: torch.Tensor) -> torch.Tensor:
    """Outward 2D normals ``(-t_y, t_x)`` of tangents ``t: (..., 2)`` under the orientation convention."""
    return torch.stack((-t[..., 1], t[..., 0]), dim=-1)


def contour_normals_2d(points: torch.Tensor, window: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit tangents and outward normals of an ordered closed polyline.

    The tangent at point i is the central difference ``p[i + window] - p[i - window]`` (indices
    modulo K), which averages the staircase of a pixel boundary.

    Args:
        points: ``(K, 2)`` ordered closed contour (foreground on the left as seen on screen).
        window: half-width of the difference, in points.

    Returns:
        tangents: ``(K, 2)`` unit tangents.
        normals: ``(K, 2)`` unit outward normals ``(-t_y, t_x)``.

    Example:
        >>> s = torch.linspace(0, 2 * math.pi, 65)[:-1]
        >>> ccw_on_screen = torch.stack((torch.cos(s), -torch.sin(s)), -1) * 10
        >>> _, n = contour_normals_2d(ccw_on_screen)
        >>> bool(((n * ccw_on_screen).sum(-1) > 0).all())  # outward
        True
    """
    if points.dim() != 2 or points.shape[-1] != 2 or points.shape[0] < 3:
        raise ConfigError(None, f"contour must be (K>=3, 2), got {tuple(points.shape)}")
    w = max(1, min(int(window), (points.shape[0] - 1) // 2))
    t = _unit(torch.roll(points, -w, 0) - torch.roll(points, w, 0))
    return t, outward_normals_2d(t)


def chord_length_params(points: torch.Tensor) -> tuple[torch.Tensor, float]:
    """Normalised cumulative chord length ``s_i in [0, 1)`` of a closed polyline, and its length (px)."""
    p = points.detach()
    seg = (torch.roll(p, -1, 0) - p).norm(dim=-1)
    total = float(seg.sum())
    if total <= 0:
        raise ConfigError(None, "contour has zero length")
    s = torch.cat((seg.new_zeros(1), seg.cumsum(0)[:-1])) / total
    return s, total


def _span(s: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """First control point ``j`` of the span holding each parameter, and the position ``t`` in it."""
    u = torch.remainder(s, 1.0) * n
    j = torch.floor(u).clamp(0, n - 1)
    return j.long(), u - j


def _weights(t: torch.Tensor, n: int, order: int) -> tuple[torch.Tensor, ...]:
    """The four basis values (``order`` 0) or their derivatives (1, 2) at span positions ``t``."""
    if order == 0:
        t2, t3, omt = t * t, t * t * t, 1 - t
        return omt * omt * omt / 6.0, (3 * t3 - 6 * t2 + 4) / 6.0, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6.0, t3 / 6.0
    if order == 1:
        t2, omt = t * t, 1 - t
        return (-0.5 * (omt * omt)) * n, (1.5 * t2 - 2 * t) * n, (-1.5 * t2 + t + 0.5) * n, (0.5 * t2) * n
    if order == 2:
        nn = n * n
        return (1 - t) * nn, (3 * t - 2) * nn, (1 - 3 * t) * nn, t * nn
    raise ValueError(f"order must be 0, 1 or 2, got {order}")


def bspline_basis(s: torch.Tensor, n: int, order: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform periodic cubic B-spline basis on ``n`` control points.

    Args:
        s: ``(S,)`` curve parameters (period 1).
        n: number of control points.
        order: 0 for the values, 1 or 2 for derivatives with respect to ``s``.

    Returns:
        idx: ``(S, 4)`` control-point indices (modulo n).
        w: ``(S, 4)`` basis values (or their derivatives).
    """
    j, t = _span(s, n)
    w = torch.stack(_weights(t, n, order), -1)
    idx = (j.unsqueeze(-1) + torch.arange(4, device=s.device)) % n
    return idx, w


def _fold_order(n: int) -> np.ndarray:
    """pos[i]: position of control point i in the folded order (0, n-1, 1, n-2, ...)."""
    order = np.empty(n, dtype=np.int64)
    m = np.arange((n + 1) // 2)
    order[0::2] = m
    order[1::2] = n - 1 - m[: n // 2]
    pos = np.empty(n, dtype=np.int64)
    pos[order] = np.arange(n)
    return pos


class _CyclicBandedSolve(torch.autograd.Function):
    """x = A^-1 b for a fixed SPD cyclic-banded A given by its banded Cholesky factor (folded order)."""

    @staticmethod
    def forward(ctx, b: torch.Tensor, factor: np.ndarray, pos: np.ndarray) -> torch.Tensor:  # type: ignore[override]
        ctx.factor, ctx.pos = factor, pos
        return _CyclicBandedSolve._solve(b, factor, pos)

    @staticmethod
    def _solve(b: torch.Tensor, factor: np.ndarray, pos: np.ndarray) -> torch.Tensor:
        bb = np.empty((b.shape[0], b.shape[1]), dtype=np.float64)
        bb[pos] = b.detach().cpu().double().numpy()
        xx = cho_solve_banded((factor, True), bb, check_finite=False)
        return torch.from_numpy(np.ascontiguousarray(xx[pos])).to(b)

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        return _CyclicBandedSolve._solve(g, ctx.factor, ctx.pos), None, None


@dataclass(frozen=True)
class ClosedCurve:
    """A closed uniform periodic cubic B-spline in pixel coordinates.

    The parameter ``s`` has period 1 and runs in the direction of the fitted contour.

    Attributes:
        ctrl: ``(n, 2)`` control points (pixels), differentiable.
    """

    ctrl: torch.Tensor

    @property
    def n_ctrl(self) -> int:
        """Number of control points."""
        return int(self.ctrl.shape[0])

    def _span_ctrl(self, s: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """The four ``(S, 2)`` control points of the span of each parameter, and the position in it."""
        n = self.n_ctrl
        j, t = _span(s.to(self.ctrl), n)
        ext = self.ctrl.index_select(0, torch.arange(n + 3, device=j.device) % n)  # rows j..j+3, no modulo
        return tuple(ext.index_select(0, j + k) for k in range(4)), t

    @staticmethod
    def _combine(c: tuple[torch.Tensor, ...], w: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """``sum_k w_k c_k`` over the four control points of each span, summed in order."""
        return (
            w[0].unsqueeze(-1) * c[0]
            + w[1].unsqueeze(-1) * c[1]
            + w[2].unsqueeze(-1) * c[2]
            + w[3].unsqueeze(-1) * c[3]
        )

    def _value(self, s: torch.Tensor, order: int) -> torch.Tensor:
        c, t = self._span_ctrl(s)
        return self._combine(c, _weights(t, self.n_ctrl, order))

    def evaluate(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Points, unit tangents and signed curvature at parameters ``s``.

        Args:
            s: ``(S,)`` parameters (period 1).

        Returns:
            z: ``(S, 2)`` points (pixels).
            t: ``(S, 2)`` unit tangents ``t_z`` (direction of increasing s).
            curvature: ``(S,)`` signed curvature (1/px), positive where the curve bends towards
                the foreground (on the left as seen on screen), e.g. ``1/r`` on a disc's outline.
        """
        c, t = self._span_ctrl(s)
        z = self._combine(c, _weights(t, self.n_ctrl, 0))
        d1 = self._combine(c, _weights(t, self.n_ctrl, 1))
        d2 = self._combine(c, _weights(t, self.n_ctrl, 2))
        speed2 = (d1 * d1).sum(-1).clamp_min(_eps(d1) ** 2)
        # screen-left bending is a negative cross product in (x right, y down) coordinates
        curv = -(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed2.pow(1.5)
        return z, d1 / speed2.sqrt().unsqueeze(-1), curv

    def arc_length_table(self, per_span: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
        """Dense ``(s, cumulative length)`` table (detached), with the total length as its last entry."""
        with torch.no_grad():
            m = self.n_ctrl * per_span
            s = torch.arange(m + 1, dtype=self.ctrl.dtype, device=self.ctrl.device) / m
            z = self._value(s, 0)
            seg = (z[1:] - z[:-1]).norm(dim=-1)
            cum = torch.cat((seg.new_zeros(1), seg.cumsum(0)))
        return s, cum

    def length(self) -> float:
        """Curve length in pixels."""
        return float(self.arc_length_table()[1][-1])

    def arc_length_params(self, spacing_px: float) -> torch.Tensor:
        """Parameters ``(S,)`` of points spaced ``spacing_px`` apart (roughly) along the curve."""
        if spacing_px <= 0:
            raise ConfigError(None, f"sample spacing must be > 0, got {spacing_px}")
        s, cum = self.arc_length_table()
        total = float(cum[-1])
        count = max(8, int(round(total / spacing_px)))
        target = torch.arange(count, dtype=cum.dtype, device=cum.device) * (total / count)
        i = torch.searchsorted(cum, target, right=True).clamp(1, cum.numel() - 1)
        c0, c1 = cum[i - 1], cum[i]
        f = ((target - c0) / (c1 - c0).clamp_min(_eps(cum))).clamp(0, 1)
        return s[i - 1] + f * (s[i] - s[i - 1])

    def sample(self, spacing_px: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Points and unit tangents at roughly uniform arc length.

        Args:
            spacing_px: distance between samples along the curve (pixels).

        Returns:
            z: ``(S, 2)`` points; t: ``(S, 2)`` unit tangents.
        """
        z, t, _ = self.evaluate(self.arc_length_params(spacing_px))
        return z, t


def fit_closed_curve(
    points: torch.Tensor,
    weights: torch.Tensor | None = None,
    smoothness: float = 2.0,
    n_ctrl: int | None = None,
    *,
    ctrl_spacing_px: float = 3.0,
    params: torch.Tensor | None = None,
    length_px: float | None = None,
    min_weight: float = 1e-3,
) -> ClosedCurve:
    r"""Fit a closed cubic smoothing B-spline to an ordered closed contour (Fit2DDeformableModel).

    Minimises :math:`\frac{L}{K}\sum_i w_i\,|z(s_i) - p_i|^2 + \lambda h^{-3} \sum_j |c_{j-1} - 2c_j +
    c_{j+1}|^2` with :math:`\lambda = \text{smoothness}^4` and :math:`h = L/n` the control spacing:
    a discretised :math:`\int |z - p|^2\,d\ell + \lambda\int|z''|^2\,d\ell`, so ``smoothness`` is a
    length in pixels independent of the sampling (details of wavelength below about
    :math:`2\pi\cdot\text{smoothness}` are damped; a circle of radius r shrinks by about
    :math:`\lambda/r^3`).

    The control points are differentiable with respect to ``points``; the parameters ``s_i``
    (chord length unless given), the length ``L`` and the weights are treated as constants
    (pass ``params`` and ``length_px`` to make the fit an exactly linear function of the points).

    Args:
        points: ``(K, 2)`` ordered closed contour in pixels, K >= 4.
        weights: ``(K,)`` non-negative confidences (default 1); clamped below at ``min_weight``.
        smoothness: smoothing length in pixels (>= 0).
        n_ctrl: number of control points (default ``round(L / ctrl_spacing_px)``, at least 8).
        ctrl_spacing_px: default control-point spacing along the contour.
        params: ``(K,)`` curve parameters of the points in [0, 1) (default: normalised chord length).
        length_px: contour length L used for the scaling (default: the polyline's length).
        min_weight: floor on the weights, which keeps the system well posed.

    Returns:
        the fitted :class:`ClosedCurve`.

    Example:
        >>> s = torch.arange(200, dtype=torch.float64) / 200 * 2 * math.pi
        >>> pts = torch.stack((50 + 20 * torch.cos(s), 40 - 20 * torch.sin(s)), -1)
        >>> _, _, k = fit_closed_curve(pts).evaluate(torch.tensor([0.1, 0.6]))
        >>> bool(((k - 1 / 20).abs() < 1e-3).all())
        True
    """
    if points.dim() != 2 or points.shape[-1] != 2 or points.shape[0] < 4:
        raise ConfigError(None, f"contour must be (K>=4, 2), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ConfigError(None, "contour points must be floating point")
    if smoothness < 0 or not math.isfinite(smoothness):
        raise ConfigError(None, f"smoothness must be finite and >= 0, got {smoothness}")
    k_pts = points.shape[0]
    s_chord, total = chord_length_params(points)
    s = s_chord if params is None else params.detach().to(points)
    if length_px is not None:
        if not length_px > 0:
            raise ConfigError(None, f"length_px must be > 0, got {length_px}")
        total = float(length_px)
    if n_ctrl is None:
        n_ctrl = max(8, int(round(total / max(ctrl_spacing_px, 1e-6))))
    n = int(n_ctrl)
    if n < 8:
        raise ConfigError(None, f"n_ctrl must be >= 8, got {n}")
    if weights is None:
        w = torch.ones(k_pts, dtype=torch.float64)
    else:
        if weights.shape != (k_pts,):
            raise ConfigError(None, f"weights must be ({k_pts},), got {tuple(weights.shape)}")
        w = weights.detach().to(dtype=torch.float64, device="cpu").clamp_min(min_weight)
    w = w * (total / k_pts)

    idx, basis = bspline_basis(s.detach().double().cpu(), n)
    idx_np, b_np, w_np = idx.numpy(), basis.numpy(), w.numpy()
    # cyclic diagonals A_k[i] = A[i, (i + k) % n], k = 0..3
    diags = np.zeros((4, n), dtype=np.float64)
    for a in range(4):
        for c in range(a, 4):
            diags[c - a] += np.bincount(idx_np[:, a], weights=w_np * b_np[:, a] * b_np[:, c], minlength=n)
    h = total / n
    mu = smoothness**4 / h**3
    diags[0] += 6.0 * mu
    diags[1] += -4.0 * mu
    diags[2] += 1.0 * mu
    diags[0] += 1e-12 * max(1.0, float(diags[0].max()))  # keeps the constant mode positive

    pos = _fold_order(n)
    ab = np.zeros((_BANDWIDTH + 1, n), dtype=np.float64)
    i_all = np.arange(n)
    for k in range(4):
        pi, pj = pos[i_all], pos[(i_all + k) % n]
        lo, col = np.maximum(pi, pj), np.minimum(pi, pj)
        np.add.at(ab, (lo - col, col), diags[k])
    factor = cholesky_banded(ab, lower=True, check_finite=False)

    coef = (w.to(points) * 1.0).unsqueeze(-1) * basis.to(points)  # (K, 4)
    rhs = points.new_zeros(n, 2).index_add(
        0, idx.to(points.device).reshape(-1), (coef.unsqueeze(-1) * points.unsqueeze(1)).reshape(-1, 2)
    )
    ctrl = _CyclicBandedSolve.apply(rhs, factor, pos)
    return ClosedCurve(ctrl=ctrl)


def contour_plane_normals(
    z: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    outward: torch.Tensor | None = None,
    undistort: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """Unit normals ``k_z`` (camera frame) of the planes through the camera centre, each contour
    point and its tangent, pointing to the outside of the silhouette.

    ``k_z = normalize(K^T l)`` with ``l = [z, 1] × [t, 0]`` (equal in direction to
    ``r(z) × r_dot``, ``r = K^-1 [z, 1]``, ``r_dot = K^-1 [t, 0]``), signed so that moving from
    ``z`` along the outward 2D normal increases ``k_z · X``. For the outward surface normal ``n``
    of a body at its occluding contour, ``n · k_z = 1``.

    Args:
        z: ``(S, 2)`` contour points (pixels).
        t: ``(S, 2)`` tangents (any length).
        K: ``(3, 3)`` or ``(S, 3, 3)`` intrinsics of the (undistorted) camera.
        outward: ``(S, 2)`` outward 2D normals; default ``(-t_y, t_x)``, the orientation convention.
        undistort: optional callable mapping distorted ``(N, 2)`` pixels to undistorted pixels of the
            pinhole ``K``; tangents (and ``outward``) are carried through it by a central difference of
            half a pixel.

    Returns:
        k: ``(S, 3)`` unit normals in the camera frame (x right, y down, z forward).

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> k = contour_plane_normals(torch.tensor([[320.0, 100]]), torch.tensor([[-1.0, 0]]), K)
        >>> bool(k[0, 1] < 0)  # a top edge: k points up (-y)
        True
    """
    if z.shape[-1] != 2 or t.shape != z.shape:
        raise ConfigError(None, f"z and t must both be (S, 2), got {tuple(z.shape)} and {tuple(t.shape)}")
    if K.shape[-2:] != (3, 3):
        raise ConfigError(None, f"K must be (3, 3), got {tuple(K.shape)}")
    if undistort is not None:
        hstep = 0.5
        tn = _unit(t)
        t = undistort(z + hstep * tn) - undistort(z - hstep * tn)
        if outward is not None:
            on = _unit(outward)
            outward = undistort(z + hstep * on) - undistort(z - hstep * on)
        z = undistort(z)
    K = K.to(z)
    line = torch.stack((-t[..., 1], t[..., 0], z[..., 0] * t[..., 1] - z[..., 1] * t[..., 0]), dim=-1)
    k = torch.einsum("...ji,...j->...i", K, line)
    if outward is not None:
        side = -t[..., 1] * outward[..., 0] + t[..., 0] * outward[..., 1]  # l . [n, 0]
        k = torch.where((side < 0).unsqueeze(-1), -k, k)
    return _unit(k)
