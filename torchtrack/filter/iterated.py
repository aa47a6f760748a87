"""The iterated EKF: :func:`iterated_update` (projected Gauss-Newton on the MAP objective, Huber
reweighting by :func:`huber_variance`, its first step optionally damped)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch

from torchtrack.filter._common import _no_autocast, _state_dims
from torchtrack.filter.joint_limits import _clamp_mean, _limits, apply_joint_limits
from torchtrack.filter.state import UpdateResult
from torchtrack.filter.update import _update

__all__ = ["Measure", "iterated_update", "huber_variance"]

#: ``u -> (residual, G, r_var, mask)``, or ``(residual, G, r_var, mask, group)`` with the rows' groups
#: (see :func:`ekf_update`).
Measure = Callable[[torch.Tensor], tuple[torch.Tensor, ...]]


def _any_positive(x) -> bool:
    return bool((torch.as_tensor(x) > 0).any())


def huber_variance(residual: torch.Tensor, r_var: torch.Tensor, c: float) -> torch.Tensor:
    """Row variances reweighted by Huber's weight: ``r_var / min(1, c / |residual / sqrt(r_var)|)``.

    A row whose normalised residual exceeds ``c`` counts as if its variance grew with it, so its
    pull on the estimate stays ``c`` standard deviations (the Huber cost's constant gradient).
    """
    if torch.is_tensor(c) and c.ndim > 0:  # one threshold per batch element
        c = c.to(r_var).reshape(-1, 1)
    elif not c > 0:
        raise ValueError(f"the Huber threshold must be > 0, got {c}")
    z = residual.abs() / r_var.clamp_min(torch.finfo(r_var.dtype).tiny).sqrt()
    return r_var * torch.clamp(z / c, min=1.0)


@_no_autocast
def iterated_update(
    u_pred: torch.Tensor,
    P_pred: torch.Tensor,
    measure: Measure,
    iterations: int = 3,
    gate_chi2=None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
    *,
    block: int = 1,
    form: str = "information",
    tol: float | None = None,
    huber: float | None = None,
    group_var=None,
    search_damping=0.0,
) -> UpdateResult:
    """Iterated EKF: Gauss-Newton on ``|u - u_pred|^2_{P^-1} + |z - g(u)|^2_{R^-1}``.

    Each iteration linearises at the iterate ``u_i`` and takes
    ``u_{i+1} = u_pred + K_i (e_i - G_i (u_pred - u_i))`` with ``e_i = z - g(u_i)`` and ``K_i`` the gain of
    ``(P_pred, G_i, R_i)``, i.e. a linear update of the prior with the pseudo-innovation
    ``e_i - G_i (u_pred - u_i)`` (gated afresh every iteration). With joint limits each iterate is clamped
    (projected Gauss-Newton); the covariance is the Joseph form of the last linearisation, then passed
    through :func:`apply_joint_limits`. With ``iterations=1`` this is :func:`ekf_update`.

    Args:
        u_pred: predicted mean ``(B, N)``.
        P_pred: predicted covariance ``(B, N, N)``.
        measure: ``u (B, N) -> (residual (B, M), G (B, M, N), r_var (B, M), mask (B, M) bool)`` at ``u``,
            optionally with a fifth output, the rows' ``group (B, M)`` (see :func:`ekf_update`); ``M``
            may change between calls.
        iterations: maximum number of linearisations (>= 1).
        gate_chi2: gate threshold, see :func:`ekf_update`.
        lower: lower joint limits ``(D,)`` or ``(B, D)``, or None.
        upper: upper joint limits ``(D,)`` or ``(B, D)``, or None.
        block: rows per measurement for gating.
        form: ``"information"`` or ``"innovation"``.
        tol: stop early once ``max |u_{i+1} - u_i| <= tol`` over the whole batch (None: never).
        huber: robust threshold ``c`` in standard deviations, a float or ``(B,)`` (None: plain least
            squares). Every
            linearisation reweights its rows by Huber's ``w = min(1, c / |e / sigma|)`` of its residual
            ``e`` (``r_var / w``) in the gain: iteratively reweighted least squares, which keeps the
            quadratic cost for inliers and bounds the pull of a wrong match or a local shape error. The
            gate and the NIS use the unweighted variances.
        group_var: the variance shared by the rows of a group (see :func:`ekf_update`), a float or
            ``(B,)``; used where ``measure`` returns groups.
        search_damping: the factor of :func:`cancellation_damping` (a float or ``(B,)``) in the first
            linearisation when there are more than one: its step only chooses where to linearise next
            (and, in the tracker, where to search the images for the measurements the first one lacks,
            the internal contours); a combination of states that the first measurements observe only by
            cancellation moves little from the prediction there. Every later update is the plain one,
            so a fast motion still gets there (with ``iterations >= 3``). 0: Gauss-Newton throughout.
            Needs ``form="information"``.

    Returns:
        :class:`UpdateResult` of the last linearisation (``innovation`` is its pseudo-innovation).
    """
    B, N = _state_dims(u_pred, P_pred)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    limited = lower is not None or upper is not None
    if limited:
        D = N // 2
        lo, hi = _limits(
            -math.inf if lower is None else lower, math.inf if upper is None else upper, u_pred, D
        )
    u_i = u_pred
    res = None
    for it in range(iterations):
        residual, G, r_var, mask, *rest = measure(u_i)
        group = rest[0] if rest else None
        if G.ndim != 3 or G.shape[:1] != (B,) or G.shape[-1] != N:
            raise ValueError(f"measure must return G of shape ({B}, M, {N}), got {tuple(G.shape)}")
        if mask is None:
            mask = torch.ones(residual.shape, dtype=torch.bool, device=residual.device)
        valid_g = torch.where(mask.unsqueeze(-1), G, torch.zeros((), dtype=G.dtype, device=G.device))
        pseudo = residual - (valid_g @ (u_pred - u_i).unsqueeze(-1)).squeeze(-1)
        # the gate and the NIS keep the measurement variances: reweighting only bounds the pull of a row
        r_gain = huber_variance(residual, r_var, huber) if huber is not None else None
        first_of_several = it == 0 and iterations > 1
        damp = search_damping if first_of_several and _any_positive(search_damping) else None
        res = _update(
            u_pred, P_pred, pseudo, G, r_var, mask, gate_chi2, block, form, iterations=it + 1, r_gain=r_gain,
            group=group, group_var=group_var, damping=damp,
        )
        u_next = _clamp_mean(res.u, lo, hi)[0] if limited else res.u
        step = (u_next - u_i).abs().max() if tol is not None else None
        last = it == iterations - 1 or (tol is not None and float(step) <= tol)
        if last:
            break
        u_i = u_next
    u_out, P_out = res.u, res.P
    if limited:
        u_out, P_out = apply_joint_limits(u_out, P_out, lo, hi)
    return dataclasses.replace(res, u=u_out, P=P_out)
