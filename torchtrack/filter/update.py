"""The measurement update: :func:`ekf_update` (information form, Joseph covariance, gating, grouped
rows), its textbook reference :func:`innovation_form_update`, and :func:`cancellation_damping`."""

from __future__ import annotations

import torch

from torchtrack.errors import ConfigError
from torchtrack.filter._common import _as_tensor, _check_float, _cholesky, _eye_like, _no_autocast, _state_dims, _sym
from torchtrack.filter.state import UpdateResult

__all__ = ["ekf_update", "innovation_form_update", "cancellation_damping"]


def _check_measurements(B: int, N: int, u, residual, G, r_var, mask, block: int):
    for name, t in (("residual", residual), ("G", G), ("r_var", r_var)):
        _check_float(name, t)
        if t.dtype != u.dtype or t.device != u.device:
            raise TypeError(
                f"{name} must have the dtype/device of u ({u.dtype}/{u.device}), got {t.dtype}/{t.device}"
            )
    if residual.ndim != 2 or residual.shape[0] != B:
        raise ValueError(f"residual must be (B={B}, M), got {tuple(residual.shape)}")
    M = residual.shape[1]
    if G.shape != (B, M, N):
        raise ValueError(f"G must be ({B}, {M}, {N}), got {tuple(G.shape)}")
    if r_var.shape != (B, M):
        raise ValueError(f"r_var must be ({B}, {M}), got {tuple(r_var.shape)}")
    if mask is None:
        mask = torch.ones(B, M, dtype=torch.bool, device=u.device)
    elif mask.shape != (B, M) or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool ({B}, {M}) tensor, got {mask.dtype} {tuple(mask.shape)}")
    if block < 1 or M % block:
        raise ValueError(f"block={block} must divide the number of rows M={M}")
    mask = mask.to(u.device)
    bad_r = mask & ~(torch.isfinite(r_var) & (r_var > 0))
    bad_e = mask & ~torch.isfinite(residual)
    if bool((bad_r | bad_e).any()):
        raise ValueError(
            "valid measurement rows need finite residuals and finite positive r_var "
            f"({int(bad_r.sum())} bad r_var, {int(bad_e.sum())} bad residuals); mask them out instead"
        )
    return M, mask


def _rowdot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise dot products ``(B, M, N), (B, M, N) -> (B, M)`` (einsum: no ``(B, M, N)`` temporary)."""
    return torch.einsum("bmn,bmn->bm", a, b)


def _marginals(P: torch.Tensor, G: torch.Tensor, valid: torch.Tensor):
    """``G P`` and ``diag(G P G^T)``, with a Jacobian made finite on invalid rows.

    Valid rows with a non-finite Jacobian raise. Invalid rows are zeroed only when one of them is not
    finite (otherwise their weight is exactly zero downstream), which saves a pass over ``G``. A row of
    ``G`` holding an inf or NaN always gives a non-finite ``g P g^T`` (``P`` is positive definite), so
    testing the ``(B, M)`` quadratic form is enough.
    """
    GP = G @ P  # (B, M, N)
    s = _rowdot(GP, G)
    finite = torch.isfinite(s)
    if not bool(finite.all()):
        bad = valid & ~finite
        if bool(bad.any()):
            raise ValueError(
                f"valid measurement rows need finite Jacobians ({int(bad.sum())} bad G rows); "
                "mask them out instead"
            )
        zero = torch.zeros((), dtype=G.dtype, device=G.device)
        G = torch.where(valid.unsqueeze(-1), G, zero)
        GP = torch.where(valid.unsqueeze(-1), GP, zero)
        s = torch.where(valid, s, torch.zeros_like(s))
    return G, GP, s


def _nis(GP, G, s, e, r, valid, block: int) -> torch.Tensor:
    """Per-row normalised innovation squared with the prior's marginal innovation covariance ``(B, M)``.

    ``r`` holds each row's whole marginal measurement variance (its group's shared variance included).
    """
    if block == 1:
        return torch.where(valid, e * e / (s + r), torch.zeros_like(e))
    B, M, N = G.shape
    k = block
    vb = valid.reshape(B, M // k, k)
    eb = e.reshape(B, M // k, k)  # already zero on invalid rows
    if k == 2:
        # 2x2 blocks [[s0 + r0, c], [c, s1 + r1]]; an invalid row is decoupled (c = 0, unit variance)
        c = torch.einsum("bkn,bkn->bk", GP[:, 0::2], G[:, 1::2])
        c = torch.where(vb.all(-1), c, torch.zeros_like(c))
        d = torch.where(vb, (s + r).reshape(B, M // 2, 2), torch.ones_like(eb))
        det = (d[..., 0] * d[..., 1] - c * c).clamp_min(torch.finfo(d.dtype).tiny)
        d2 = (
            d[..., 1] * eb[..., 0] ** 2 - 2.0 * c * eb[..., 0] * eb[..., 1] + d[..., 0] * eb[..., 1] ** 2
        ) / det
    else:
        GPb = GP.reshape(B, M // k, k, N)
        Gb = G.reshape(B, M // k, k, N)
        S = torch.einsum("bkin,bkjn->bkij", GPb, Gb) + torch.diag_embed(r.reshape(B, M // k, k))
        pair = vb.unsqueeze(-1) & vb.unsqueeze(-2)
        eye = torch.eye(k, dtype=S.dtype, device=S.device).expand_as(S)
        S = torch.where(pair, S, eye)
        C = _cholesky(S, "block innovation covariance")
        d2 = (eb.unsqueeze(-1) * torch.cholesky_solve(eb.unsqueeze(-1), C)).sum((-1, -2))
    nis = d2.unsqueeze(-1).expand(B, M // k, k).reshape(B, M)
    return torch.where(valid, nis, torch.zeros_like(nis))


def cancellation_damping(H: torch.Tensor, lam) -> torch.Tensor:
    """Levenberg-Marquardt damping of the combinations of states that ``H`` observes only by cancellation.

    With ``H = S C S`` (``S = diag(H)^1/2``, ``C`` the correlation matrix of ``H``) the damping is
    ``lam S (I - C)_+ S``, ``(.)_+`` the positive semi-definite part. A state that no other is
    correlated with is not damped at all; two states each well observed whose difference is not (a
    correlation ``rho`` close to 1) get about ``lam rho`` times their information along that difference,
    and none along their sum. Marquardt's ``lam diag(H)`` would damp every direction.

    Args:
        H: ``(B, N, N)`` symmetric positive semi-definite information.
        lam: a float or ``(B,)``, >= 0.

    Returns:
        ``(B, N, N)`` symmetric positive semi-definite.
    """
    s = H.diagonal(dim1=-2, dim2=-1).clamp_min(0.0).sqrt()
    ok = s > 0
    inv = torch.where(ok, 1.0 / torch.where(ok, s, torch.ones_like(s)), torch.zeros_like(s))
    C = H * inv.unsqueeze(-1) * inv.unsqueeze(-2) + torch.diag_embed((~ok).to(H.dtype))  # unobserved: C_jj = 1
    lam_c, V = torch.linalg.eigh(_sym(C))
    pos = (V * (1.0 - lam_c).clamp_min(0.0).unsqueeze(-2)) @ V.transpose(-1, -2)
    lam = _as_tensor(lam, H.dtype, H.device)
    return _sym(lam.reshape(-1, 1, 1) * s.unsqueeze(-1) * pos * s.unsqueeze(-2))


def _gain_update(u, P, e, G, r, used, form: str, group=None, group_var=None, damping=None):
    """One linear update on the rows ``used`` (others carry exactly zero weight). Returns ``(u, P, d2)``.

    ``group`` (B, M) and ``group_var`` (a float or ``(B, 1)``): the noise is ``R = diag(r) + group_var E E^T``
    with ``E`` the one-hot groups of the used rows (a negative group: none). ``damping``: the factor of
    :func:`cancellation_damping` added to the information (a search step: its covariance means nothing).
    """
    # G and r are finite everywhere here (invalid rows were zeroed / set to 1 by the caller)
    em = torch.where(used, e, torch.zeros_like(e))
    I = _eye_like(P)
    grouped = group is not None
    if grouped:
        gidx = group.clamp_min(0)
    if form == "information":
        # Y = P^-1 + G^T W G; with P = L L^T, Y^-1 = L (I + L^T H L)^-1 L^T (no P^-1 formed, I + ... >= I)
        w = torch.where(used, 1.0 / r, torch.zeros_like(r))  # exactly zero weight on unused rows
        Gw = G * w.unsqueeze(-1)
        H = _sym(G.transpose(-1, -2) @ Gw)  # (B, N, N)
        b = torch.einsum("bmn,bm->bn", Gw, em)  # G^T W e: (B, N)
        ewe = (w * em * em).sum(-1)
        if grouped:
            # Woodbury per group: R^-1 = W - W E (E^T W E + I / group_var)^-1 E^T W, with E^T W E diagonal.
            # Rows in no group go to one more group, dropped: no (B, M, N) temporary beyond G W.
            B, M, N = G.shape
            n_groups = int(gidx.max()) + 1 if M else 0
            slot = torch.where(group >= 0, gidx, n_groups)
            a = G.new_zeros(B, n_groups + 1, N).scatter_add_(1, slot.unsqueeze(-1).expand(B, M, N), Gw)[:, :-1]
            sw = w.new_zeros(B, n_groups + 1).scatter_add_(1, slot, w)[:, :-1]  # E^T W E
            cw = w.new_zeros(B, n_groups + 1).scatter_add_(1, slot, w * em)[:, :-1]  # E^T W e
            shrink = 1.0 / (sw + 1.0 / group_var)  # 0 where group_var = 0 (1 / 0 = inf)
            H = _sym(H - torch.einsum("bgn,bgm,bg->bnm", a, a, shrink))
            b = b - torch.einsum("bgn,bg->bn", a, cw * shrink)
            ewe = ewe - (cw * cw * shrink).sum(-1)
        if damping is not None:
            H = H + cancellation_damping(H, damping)
        L = _cholesky(P, "state covariance P")
        C = _cholesky(I + L.transpose(-1, -2) @ H @ L, "information matrix")
        Yinv = _sym(L @ torch.cholesky_solve(L.transpose(-1, -2), C))
        du = (Yinv @ b.unsqueeze(-1)).squeeze(-1)  # = K e
        KG = Yinv @ H
        KRKt = Yinv @ H @ Yinv  # K R K^T with K = Y^-1 G^T W (W R = I on used rows)
        # e^T S^-1 e = e^T R^-1 e - b^T Y^-1 b (Woodbury)
        d2 = ewe - (b * du).sum(-1)
    elif form == "innovation":
        if damping is not None:
            raise ValueError("a damped step needs form='information'")
        Gm = torch.where(used.unsqueeze(-1), G, torch.zeros((), dtype=G.dtype, device=G.device))
        rm = torch.where(used, r, torch.ones_like(r))
        R_full = torch.diag_embed(rm)
        if grouped:
            in_group = used & (group >= 0)
            same = (gidx.unsqueeze(-1) == gidx.unsqueeze(-2)) & in_group.unsqueeze(-1) & in_group.unsqueeze(-2)
            shared = same.to(R_full.dtype) * (group_var.unsqueeze(-1) if torch.is_tensor(group_var) else group_var)
            R_full = R_full + shared
        GP = Gm @ P  # (B, M, N)
        S = _sym(GP @ Gm.transpose(-1, -2) + R_full)
        C = _cholesky(S, "innovation covariance S")
        KT = torch.cholesky_solve(GP, C)  # S^-1 G P = K^T: (B, M, N)
        K = KT.transpose(-1, -2)
        du = (K @ em.unsqueeze(-1)).squeeze(-1)
        KG = K @ Gm
        ru = torch.where(used, r, torch.zeros_like(r))
        KRKt = (K * ru.unsqueeze(-2)) @ KT
        if grouped:
            KRKt = KRKt + K @ shared @ KT
        d2 = (em * torch.cholesky_solve(em.unsqueeze(-1), C).squeeze(-1)).sum(-1)
    else:
        raise ValueError(f"form must be 'information' or 'innovation', got {form!r}")
    A = I - KG
    P_new = _sym(A @ P @ A.transpose(-1, -2) + KRKt)
    return u + du, P_new, d2.clamp_min(0.0)


def _gate_tensor(gate_chi2, B: int, like: torch.Tensor) -> torch.Tensor | None:
    if gate_chi2 is None:
        return None
    g = _as_tensor(gate_chi2, like.dtype, like.device)
    if g.ndim > 1 or (g.ndim == 1 and g.shape[0] not in (1, B)) or bool((g <= 0).any()):
        raise ConfigError(None, "gate_chi2 must be a positive scalar or (B,) tensor")
    return g.reshape(-1, 1) if g.ndim == 1 else g


def _group_args(B: int, M: int, group, group_var, block: int, like: torch.Tensor):
    """Checked ``(group (B, M) long, group_var float or (B, 1))``, or ``(None, None)`` when rows are not grouped."""
    if group is None or group_var is None:
        return None, None
    if block != 1:
        raise ValueError(f"grouped rows need block=1, got block={block}")
    if group.shape != (B, M) or group.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"group must be an integer ({B}, {M}) tensor, got {group.dtype} {tuple(group.shape)}")
    var = _as_tensor(group_var, like.dtype, like.device)
    if var.ndim > 1 or (var.ndim == 1 and var.shape[0] not in (1, B)) or bool((var < 0).any()):
        raise ConfigError(None, "group_var must be a non-negative scalar or (B,) tensor")
    if bool((var == 0).all()):
        return None, None
    return group.to(device=like.device, dtype=torch.int64), var.reshape(-1, 1) if var.ndim == 1 else var


def _update(
    u, P, residual, G, r_var, mask, gate_chi2, block, form, iterations=1, r_gain=None, group=None, group_var=None,
    damping=None,
) -> UpdateResult:
    """The update; ``r_gain`` (default ``r_var``) are the variances of the gain, ``r_var`` those of
    the NIS and the gate (the two differ under robust reweighting)."""
    B, N = _state_dims(u, P)
    M, valid = _check_measurements(B, N, u, residual, G, r_var, mask, block)
    group, group_var = _group_args(B, M, group, group_var, block, u)
    e = torch.where(valid, residual, torch.zeros_like(residual))
    r = torch.where(valid, r_var, torch.ones_like(r_var))
    Gv, GP, s = _marginals(P, G, valid)
    # a grouped row's marginal variance includes its group's shared error
    r_marginal = r if group is None else r + torch.where(group >= 0, group_var, 0.0)
    nis = _nis(GP, Gv, s, e, r_marginal, valid, block)
    del GP, s  # free the (B, M, N) temporary before the gain's own
    gate = _gate_tensor(gate_chi2, B, u)
    gated = valid & (nis > gate) if gate is not None else torch.zeros_like(valid)
    used = valid & ~gated
    if r_gain is not None:
        r = torch.where(valid, r_gain, torch.ones_like(r_gain))
    u_new, P_new, d2 = _gain_update(u, P, e, Gv, r, used, form, group, group_var, damping)
    d = torch.sqrt(torch.where(d2 > 0, d2, torch.ones_like(d2))) * (d2 > 0)
    return UpdateResult(
        u=u_new,
        P=P_new,
        innovation=e,
        mahalanobis=d,
        n_used=used.sum(-1),
        gated=gated,
        nis=nis,
        used=used,
        iterations=iterations,
    )


@_no_autocast
def ekf_update(
    u: torch.Tensor,
    P: torch.Tensor,
    residual: torch.Tensor,
    G: torch.Tensor,
    r_var: torch.Tensor,
    mask: torch.Tensor | None = None,
    gate_chi2=None,
    *,
    block: int = 1,
    form: str = "information",
    group: torch.Tensor | None = None,
    group_var=None,
) -> UpdateResult:
    """Measurement update with a diagonal measurement noise, in information form.

    The gain is ``K = Y^-1 G^T W`` with ``W = R^-1`` (zero on unused rows) and ``Y = P^-1 + G^T W G``,
    factored without ``P^-1`` as ``Y^-1 = L (I + L^T G^T W G L)^-1 L^T`` (``P = L L^T``); its cost is
    ``O(M N^2)``, against ``O(M^3)`` for the innovation form. The covariance is the Joseph form
    ``(I - K G) P (I - K G)^T + K R K^T`` (``K G = Y^-1 H``, ``K R K^T = Y^-1 H Y^-1``, ``H = G^T W G``),
    symmetrised.

    Gating: a valid row (with ``block=k``: a k-row block, e.g. ``k = 2`` for an image point) whose
    normalised innovation squared under the prior, ``e_i^2 / (g_i P g_i^T + r_i)``, exceeds ``gate_chi2``
    is rejected, and the update uses the remaining rows. The statistic uses the prior covariance, so
    rejecting and updating with the rest is a single pass.

    Grouped rows: the rows that share a ``group`` id share one more error term of variance ``group_var``
    (an offset common to a group of measurements, such as a dilated outline), so
    ``R = diag(r_var) + group_var E E^T`` with ``E`` the one-hot groups of the rows used. The gain
    applies Woodbury per group, ``R^-1 = W - W E (E^T W E + I / group_var)^-1 E^T W`` (``E^T W E`` is
    diagonal), at the cost of one ``(B, groups, N)`` sum; what a common offset of a group can explain
    then carries no information. A row's gate and ``nis`` add ``group_var`` to its marginal variance.

    Args:
        u: predicted mean ``(B, N)``.
        P: predicted covariance ``(B, N, N)``, positive definite.
        residual: innovation ``z - g(u)`` ``(B, M)``.
        G: measurement Jacobian ``d g / d u`` ``(B, M, N)``.
        r_var: measurement variance per row ``(B, M)`` (diagonal ``R``), > 0 on valid rows.
        mask: valid rows ``(B, M)`` bool (default: all). Invalid rows get exactly zero weight; their
            residual, Jacobian and variance may hold anything, NaN included.
        gate_chi2: gate threshold (chi-square quantile with ``block`` dof), a float or ``(B,)``; None:
            no gate.
        block: rows per measurement for gating and ``nis`` (1 or 2 typically); must divide ``M``. A block
            with an invalid row is tested on its valid rows only.
        form: ``"information"`` (default) or ``"innovation"`` (the textbook reference, for ``M <~ N``).
        group: ``(B, M)`` integer group of every row, negative for a row in no group; None: no groups.
            Needs ``block=1``.
        group_var: the variance shared within a group, a float or ``(B,)``, >= 0 (0: independent rows).

    Returns:
        :class:`UpdateResult`.

    Example:
        >>> u, P = torch.zeros(1, 2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)[None]
        >>> G = torch.tensor([[[0.0, 1.0]]], dtype=torch.float64)
        >>> e, r = torch.ones(1, 1, dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64)
        >>> res = ekf_update(u, P, e, G, r)
        >>> res.u
        tensor([[0.0000, 0.5000]], dtype=torch.float64)
    """
    return _update(u, P, residual, G, r_var, mask, gate_chi2, block, form, group=group, group_var=group_var)


@_no_autocast
def innovation_form_update(
    u: torch.Tensor,
    P: torch.Tensor,
    residual: torch.Tensor,
    G: torch.Tensor,
    r_var: torch.Tensor,
    mask: torch.Tensor | None = None,
    gate_chi2=None,
    *,
    block: int = 1,
    group: torch.Tensor | None = None,
    group_var=None,
) -> UpdateResult:
    """Textbook update: ``S = G P G^T + R`` (Cholesky), ``K = P G^T S^-1``, Joseph-form covariance.

    Same arguments and result as :func:`ekf_update` (with groups, ``R`` is formed densely);
    ``O(M^3)``, kept as a reference and for small ``M``.
    """
    return _update(u, P, residual, G, r_var, mask, gate_chi2, block, "innovation", group=group, group_var=group_var)
