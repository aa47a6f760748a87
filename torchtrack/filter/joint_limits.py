"""Joint limits: :func:`apply_joint_limits` clamps ``q`` and shrinks its covariance as a Gaussian
truncated at the violated bound (:func:`truncated_variance_ratio`)."""

from __future__ import annotations

import math

import torch

from torchtrack.errors import ConfigError
from torchtrack.filter._common import _as_tensor, _no_autocast, _state_dims, _sym

__all__ = ["apply_joint_limits", "truncated_variance_ratio"]


def truncated_variance_ratio(t: torch.Tensor) -> torch.Tensor:
    """Variance ratio ``Var[X | X <= b] / Var[X]`` of a Gaussian truncated at ``t = (b - mu) / sigma``.

    ``1 - t lambda - lambda^2`` with the inverse Mills ratio ``lambda = phi(t) / Phi(t)`` evaluated in log
    space (stable for ``t << 0``); clamped to ``[sqrt(eps), 1]``.

    Args:
        t: standardised truncation point ``(*)``.

    Returns:
        ratio ``(*)``.
    """
    lam = torch.exp(-0.5 * t * t - 0.5 * math.log(2.0 * math.pi) - torch.special.log_ndtr(t))
    ratio = 1.0 - t * lam - lam * lam
    return ratio.clamp(min=torch.finfo(t.dtype).eps ** 0.5, max=1.0)


def _limits(lower, upper, like: torch.Tensor, D: int):
    out = []
    for name, lim in (("lower", lower), ("upper", upper)):
        t = _as_tensor(lim, like.dtype, like.device)
        if t.ndim == 0:
            t = t.expand(D)
        if t.shape[-1] != D or t.ndim > 2:
            raise ConfigError(None, f"joint limit '{name}' must be ({D},) or (B, {D}), got {tuple(t.shape)}")
        if bool(torch.isnan(t).any()):
            raise ConfigError(None, f"joint limit '{name}' holds NaN")
        out.append(t)
    lo, hi = out
    if bool((lo > hi).any()):
        raise ConfigError(None, "joint limits have lower > upper")
    return lo, hi


def _clamp_mean(u: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """Clamp ``q`` and zero outward velocities; returns ``(u, above (B, D), below (B, D))``."""
    D = u.shape[-1] // 2
    q_dot, q = u[:, :D], u[:, D:]
    above, below = q > hi, q < lo
    q_new = torch.minimum(torch.maximum(q, lo), hi)
    outward = (above & (q_dot > 0)) | (below & (q_dot < 0))
    q_dot_new = torch.where(outward, torch.zeros_like(q_dot), q_dot)
    return torch.cat([q_dot_new, q_new], -1), above, below


@_no_autocast
def apply_joint_limits(
    u: torch.Tensor, P: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Clamp ``q`` into ``[lower, upper]`` and adjust the covariance of the clamped dofs.

    Mean: ``q_j`` is clamped to the violated bound, and its velocity is zeroed if it points outward
    (kept if it points back inside).

    Covariance: a violated bound is read as the information that ``q_j`` lies on the feasible side of it.
    The variance of ``q_j`` becomes that of the Gaussian ``N(q_j, P_jj)`` truncated at the bound,
    ``rho P_jj`` with ``rho = Var[X | X <= b] / Var[X]`` (:func:`truncated_variance_ratio`), capped by
    Popoviciu's bound ``(upper - lower)^2 / 4``; the distribution of the other states given ``q_j`` is
    kept. That is the rank-one update ``P <- P - (1 - rho) P e_j e_j^T P / P_jj``: the cross-covariances of
    ``q_j`` shrink by ``rho``, the other states lose the variance explained by ``q_j``, and ``P`` stays
    symmetric positive definite (``rho > 0``). Clamped dofs are processed one after the other.

    Args:
        u: state mean ``(B, 2D)``.
        P: state covariance ``(B, 2D, 2D)``.
        lower: lower limits of ``q`` ``(D,)`` or ``(B, D)`` (``-inf`` for none).
        upper: upper limits of ``q`` ``(D,)`` or ``(B, D)`` (``+inf`` for none).

    Returns:
        ``(u: (B, 2D), P: (B, 2D, 2D))``.
    """
    B, N = _state_dims(u, P)
    D = N // 2
    lo, hi = _limits(lower, upper, u, D)
    q = u[:, D:]
    u_new, above, below = _clamp_mean(u, lo, hi)
    if not bool((above | below).any()):
        return u_new, P
    lo_b, hi_b = torch.broadcast_to(lo, (B, D)), torch.broadcast_to(hi, (B, D))
    width2 = torch.where(torch.isfinite(hi_b - lo_b), (hi_b - lo_b) ** 2, torch.full_like(q, math.inf))
    tiny = torch.finfo(u.dtype).tiny
    for j in range(D):
        clamped = above[:, j] | below[:, j]
        if not bool(clamped.any()):
            continue
        k = D + j
        col = P[:, :, k]  # (B, N)
        var = col[:, k].clamp_min(tiny)
        sigma = var.sqrt()
        bound = torch.where(above[:, j], hi_b[:, j], lo_b[:, j])
        bound = torch.where(clamped, bound, q[:, j])
        dist = torch.where(above[:, j], bound - q[:, j], q[:, j] - bound)  # <= 0 when clamped
        rho = truncated_variance_ratio(dist / sigma)
        rho = torch.minimum(rho, (0.25 * width2[:, j] / var).clamp_min(torch.finfo(u.dtype).eps ** 0.5))
        coef = torch.where(clamped, (1.0 - rho) / var, torch.zeros_like(var))
        P = _sym(P - coef[:, None, None] * col.unsqueeze(-1) * col.unsqueeze(-2))
    return u_new, P
