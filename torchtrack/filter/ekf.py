"""Batched extended Kalman filter for the paper's second-order motion model.

The state of every tracked body is ``u = (q_dot, q)`` (velocities first, as in the paper's
"Predicting the model's motion" section), with ``D`` degrees of freedom, so ``N = 2 D`` states.
The continuous system model is

    u_dot = A u + w,    A = [[-c I, 0], [I, 0]],    w ~ N(0, Q),

(the paper uses c = 1) and measurements are linearised as ``z - g(u) ~ G (u' - u)`` with ``G`` the
stacked node-projection Jacobians. Every function works on a leading batch dim ``B`` (sessions x
hypotheses x settings), on the device and in the dtype of its inputs (float32 or float64 only, never
under autocast), and factorises with Cholesky only: no batched ``solve``/``inv``.

The pure functions are

* :func:`discretize` -- exact discrete transition ``Phi = expm(A dt)`` and noise ``Qd``;
* :func:`ekf_predict` -- ``u' = Phi u``, ``P' = Phi P Phi^T + Qd``;
* :func:`ekf_update` -- information-form gain (cheap for ``M >> N`` measurements with a diagonal
  noise, optionally plus an error shared by each group of rows), Joseph-form covariance, masks and
  Mahalanobis gating;
* :func:`innovation_form_update` -- the textbook ``S = G P G^T + R`` reference;
* :func:`iterated_update` -- the iterated EKF (projected Gauss-Newton on the MAP objective), its first
  step optionally damped by :func:`cancellation_damping`;
* :func:`apply_joint_limits` -- clamps ``q`` to its limits with a truncated-Gaussian covariance;
* :func:`riccati_integrate` -- RK4 of the paper's continuous Riccati equation.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from torchtrack.errors import ConfigError, TorchtrackError

__all__ = [
    "EKFState",
    "UpdateResult",
    "discretize",
    "riccati_integrate",
    "ekf_predict",
    "ekf_update",
    "innovation_form_update",
    "iterated_update",
    "huber_variance",
    "cancellation_damping",
    "apply_joint_limits",
    "truncated_variance_ratio",
]

_FLOATS = (torch.float32, torch.float64)

#: ``u -> (residual, G, r_var, mask)``, or ``(residual, G, r_var, mask, group)`` with the rows' groups
#: (see :func:`ekf_update`).
Measure = Callable[[torch.Tensor], tuple[torch.Tensor, ...]]


# ----------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------
def _no_autocast(fn):
    """Run ``fn`` with autocast disabled on the device of its first tensor argument."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        dev = next((a.device.type for a in (*args, *kwargs.values()) if torch.is_tensor(a)), "cpu")
        if dev not in ("cpu", "cuda"):
            return fn(*args, **kwargs)
        with torch.autocast(device_type=dev, enabled=False):
            return fn(*args, **kwargs)

    return wrapper


def _check_float(name: str, x: torch.Tensor) -> None:
    if not torch.is_tensor(x):
        raise TypeError(f"{name} must be a tensor, got {type(x).__name__}")
    if x.dtype not in _FLOATS:
        raise TypeError(f"{name} must be float32 or float64 (filter algebra), got {x.dtype}")


def _sym(P: torch.Tensor) -> torch.Tensor:
    return 0.5 * (P + P.transpose(-1, -2))


def _eye_like(P: torch.Tensor) -> torch.Tensor:
    return torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)


def _cholesky(A: torch.Tensor, what: str, retries: int = 6) -> torch.Tensor:
    """Lower Cholesky factor of SPD ``A: (*, n, n)``, retrying failed items with growing diagonal jitter.

    The jitter starts at ``eps * mean(diag)`` and grows tenfold per retry; only the items whose
    factorisation failed are perturbed. Raises :class:`TorchtrackError` if ``A`` stays indefinite.
    """
    L, info = torch.linalg.cholesky_ex(A)
    bad = info > 0
    if not bool(bad.any()):
        return L
    eps = torch.finfo(A.dtype).eps
    scale = A.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(torch.finfo(A.dtype).tiny)
    eye = _eye_like(A)
    for k in range(retries):
        jitter = (eps * 10.0**k * scale)[..., None, None] * eye
        L2, info2 = torch.linalg.cholesky_ex(A + jitter)
        L = torch.where(bad[..., None, None], L2, L)
        bad = bad & (info2 > 0)
        if not bool(bad.any()):
            return L
    raise TorchtrackError(None, f"{what} is not positive definite (items {bad.nonzero().flatten().tolist()})")


def _as_tensor(x, dtype, device) -> torch.Tensor:
    if torch.is_tensor(x):
        return x.to(dtype=dtype, device=device)
    return torch.tensor(x, dtype=dtype, device=device)


def _state_dims(u: torch.Tensor, P: torch.Tensor) -> tuple[int, int]:
    _check_float("u", u)
    _check_float("P", P)
    if u.ndim != 2 or u.shape[-1] % 2:
        raise ValueError(f"u must be (B, 2D), got {tuple(u.shape)}")
    B, N = u.shape
    if P.shape != (B, N, N):
        raise ValueError(f"P must be (B, {N}, {N}) to match u {tuple(u.shape)}, got {tuple(P.shape)}")
    if P.dtype != u.dtype or P.device != u.device:
        raise TypeError(
            f"u and P must share dtype and device, got {u.dtype}/{u.device} and {P.dtype}/{P.device}"
        )
    return B, N


# ----------------------------------------------------------------------------------------------------------
# containers
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EKFState:
    """Filter state: mean and covariance of ``u = (q_dot, q)``.

    Attributes:
        u: state mean ``(B, 2D)``, velocities first.
        P: state covariance ``(B, 2D, 2D)``.

    Example:
        >>> s = EKFState.from_prior(torch.zeros(3, 4, dtype=torch.float64), q_var=0.01, q_dot_var=1.0)
        >>> s.q.shape, s.P.shape
        (torch.Size([3, 4]), torch.Size([3, 8, 8]))
    """

    u: torch.Tensor
    P: torch.Tensor

    def __post_init__(self) -> None:
        _state_dims(self.u, self.P)

    @property
    def n_dof(self) -> int:
        """Number of degrees of freedom ``D``."""
        return self.u.shape[-1] // 2

    @property
    def q_dot(self) -> torch.Tensor:
        """Velocities ``(B, D)`` (a view of ``u``)."""
        return self.u[:, : self.n_dof]

    @property
    def q(self) -> torch.Tensor:
        """Generalised coordinates ``(B, D)`` (a view of ``u``)."""
        return self.u[:, self.n_dof :]

    @property
    def q_var(self) -> torch.Tensor:
        """Marginal variances of ``q``: ``(B, D)``."""
        return self.P.diagonal(dim1=-2, dim2=-1)[:, self.n_dof :]

    def to(self, *args, **kwargs) -> EKFState:
        """Move/cast both tensors, as :meth:`torch.Tensor.to`."""
        return EKFState(self.u.to(*args, **kwargs), self.P.to(*args, **kwargs))

    @classmethod
    def from_prior(cls, q: torch.Tensor, q_var, q_dot: torch.Tensor | None = None, q_dot_var=1.0) -> EKFState:
        """Uncorrelated Gaussian prior around ``q: (B, D)`` (velocity ``q_dot: (B, D)``, zero by default).

        ``q_var`` and ``q_dot_var`` are scalars, ``(D,)``, ``(B, 1)`` (one value per batch element) or
        ``(B, D)`` variances.
        """
        _check_float("q", q)
        q_dot = torch.zeros_like(q) if q_dot is None else q_dot.to(q)
        qv = torch.broadcast_to(_as_tensor(q_var, q.dtype, q.device), q.shape)
        vv = torch.broadcast_to(_as_tensor(q_dot_var, q.dtype, q.device), q.shape)
        return cls(torch.cat([q_dot, q], -1), torch.diag_embed(torch.cat([vv, qv], -1)))


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of a measurement update.

    Attributes:
        u: posterior mean ``(B, 2D)``.
        P: posterior covariance ``(B, 2D, 2D)`` (Joseph form, symmetric).
        innovation: innovation ``e = z - g(u)`` per row ``(B, M)``, zero on invalid rows (for the iterated
            update: the linearised innovation ``e_i - G_i (u_pred - u_i)`` of the last linearisation).
        mahalanobis: Mahalanobis distance ``sqrt(e^T S^-1 e)`` of the rows used, ``S = G P G^T + R`` (its
            square is chi-square with ``n_used`` dof), ``(B,)``.
        n_used: number of rows used ``(B,)`` (int64).
        gated: rows that were valid but rejected by the gate ``(B, M)`` bool.
        nis: normalised innovation squared per row ``(B, M)``: ``e_i^2 / s_i`` with the marginal
            ``s_i = g_i P g_i^T + r_i`` (plus ``group_var`` for a grouped row; with ``block=k``: the k-row
            block's ``e^T S_blk^-1 e``, repeated on its rows); zero on invalid rows.
        used: rows used by the update ``(B, M)`` bool (valid and not gated).
        iterations: number of linearisations performed (1 for :func:`ekf_update`).
    """

    u: torch.Tensor
    P: torch.Tensor
    innovation: torch.Tensor
    mahalanobis: torch.Tensor
    n_used: torch.Tensor
    gated: torch.Tensor
    nis: torch.Tensor
    used: torch.Tensor
    iterations: int = 1

    @property
    def state(self) -> EKFState:
        """The posterior as an :class:`EKFState`."""
        return EKFState(self.u, self.P)


# ----------------------------------------------------------------------------------------------------------
# motion model
# ----------------------------------------------------------------------------------------------------------
def _series_b2(x: torch.Tensor, terms: int = 20) -> torch.Tensor:
    """``(1/dt^3) int_0^dt b(s)^2 ds`` with ``b(s) = (1 - e^{-cs})/c`` as a series in ``x = c dt``.

    ``= sum_{n>=2} (-1)^n (2^n - 2) x^(n-2) / (n+1)!``; accurate to round-off for ``x <= 0.25``.
    """
    out = torch.zeros_like(x)
    for n in range(terms + 1, 1, -1):  # Horner, highest power first
        coef = (-1.0) ** n * (2.0**n - 2.0) / math.factorial(n + 1)
        out = out * x + coef
    return out


def _per_dof(name: str, value, D: int, dtype, device) -> torch.Tensor:
    t = _as_tensor(value, dtype, device)
    if t.ndim == 0:
        t = t.expand(D)
    if t.shape[-1] != D or t.ndim > 2:
        raise ConfigError(None, f"{name} must be a scalar, ({D},) or (B, {D}), got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
        raise ConfigError(None, f"{name} must be finite and >= 0")
    return t


@_no_autocast
def discretize(
    dt,
    n_dof: int,
    damping=1.0,
    q_acc_var=1.0,
    q_vel_var=0.0,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact discrete equivalent of ``u_dot = A u + w`` over a step ``dt``.

    With ``A = [[-c I, 0], [I, 0]]`` (``c = damping``; the paper's ``c = 1``) and the continuous noise
    density ``Q = diag(q_acc_var, q_vel_var)`` (on ``q_dot`` and ``q`` rows), per dof:

    * ``Phi = expm(A dt) = [[a, 0], [b, 1]]`` with ``a = e^{-c dt}``, ``b = (1 - e^{-c dt})/c`` (``-> dt`` as
      ``c -> 0``);
    * ``Qd = int_0^dt Phi(s) Q Phi(s)^T ds`` in closed form:
      ``Qd_vv = q_acc (1 - e^{-2x})/(2c)``, ``Qd_vq = q_acc dt^2 (expm1(-x)/x)^2 / 2``,
      ``Qd_qq = q_acc dt^3 [x + 2 expm1(-x) - expm1(-2x)/2]/x^3 + q_vel dt`` with ``x = c dt``
      (the bracket as its series for small ``x``, where the closed form cancels).

    Args:
        dt: step length, a float or a tensor ``()`` / ``(B,)``; > 0.
        n_dof: ``D``.
        damping: ``c >= 0``: scalar, ``(D,)`` or ``(B, D)`` (a per-batch value ``c: (B,)`` is passed as
            ``c[:, None].expand(B, D)``).
        q_acc_var: continuous white-noise density on the accelerations: scalar, ``(D,)`` or ``(B, D)``.
        q_vel_var: continuous white-noise density on the velocities (``q`` equation); same shapes.
        dtype: result dtype; default: that of the first floating tensor argument, else the default dtype.
        device: result device; default: that of the first tensor argument, else CPU.

    Returns:
        ``Phi: (2D, 2D)`` and ``Qd: (2D, 2D)``, or ``(B, 2D, 2D)`` when any argument has a batch dim.

    Example:
        >>> Phi, Qd = discretize(0.04, 2, damping=1.0, q_acc_var=1.0, dtype=torch.float64)
        >>> Phi.shape, bool(torch.allclose(Qd, Qd.T))
        (torch.Size([4, 4]), True)
    """
    tensors = [x for x in (dt, damping, q_acc_var, q_vel_var) if torch.is_tensor(x)]
    if dtype is None:
        dtype = next((x.dtype for x in tensors if x.is_floating_point()), torch.get_default_dtype())
    if device is None:
        device = tensors[0].device if tensors else torch.device("cpu")
    if dtype not in _FLOATS:
        raise TypeError(f"dtype must be float32 or float64, got {dtype}")
    D = int(n_dof)
    if D < 1:
        raise ConfigError(None, f"n_dof must be >= 1, got {n_dof}")
    dt_t = _as_tensor(dt, dtype, device)
    if dt_t.ndim > 1 or not bool(torch.isfinite(dt_t).all()) or bool((dt_t <= 0).any()):
        raise ConfigError(None, "dt must be a finite positive scalar or (B,) tensor")
    c = _per_dof("damping", damping, D, dtype, device)
    qa = _per_dof("q_acc_var", q_acc_var, D, dtype, device)
    qv = _per_dof("q_vel_var", q_vel_var, D, dtype, device)
    h = dt_t[..., None]  # (1,) or (B, 1)
    c, qa, qv, h = torch.broadcast_tensors(c, qa, qv, h)  # (D,) or (B, D)

    x = c * h
    small = x < 1e-12
    x_safe = torch.where(small, torch.ones_like(x), x)
    em1 = torch.expm1(-x_safe)  # e^{-x} - 1
    a = torch.exp(-x)
    f1 = torch.where(small, 1.0 - 0.5 * x, -em1 / x_safe)  # (1 - e^{-x})/x
    b = h * f1
    f2x = torch.where(small, 1.0 - x, -torch.expm1(-2.0 * x_safe) / (2.0 * x_safe))  # (1 - e^{-2x})/(2x)
    i_vv = h * f2x
    i_vq = 0.5 * h**2 * f1**2
    use_series = x <= 0.25
    x_big = torch.where(use_series, torch.ones_like(x), x)
    closed = (x_big + 2.0 * torch.expm1(-x_big) - 0.5 * torch.expm1(-2.0 * x_big)) / x_big**3
    i_qq = h**3 * torch.where(use_series, _series_b2(torch.where(use_series, x, torch.zeros_like(x))), closed)

    one = torch.ones_like(a)
    zero = torch.zeros_like(a)
    Phi = torch.cat(
        [torch.cat([torch.diag_embed(a), torch.diag_embed(zero)], -1),
         torch.cat([torch.diag_embed(b), torch.diag_embed(one)], -1)], -2)  # fmt: skip
    Qvq = torch.diag_embed(qa * i_vq)
    Qd = torch.cat(
        [torch.cat([torch.diag_embed(qa * i_vv), Qvq], -1),
         torch.cat([Qvq, torch.diag_embed(qa * i_qq + qv * h)], -1)], -2)  # fmt: skip
    return Phi, Qd


def _mat_or_diag(Vinv: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """``V^-1`` as a matrix ``(..., M, M)`` from a full or diagonal argument (:func:`riccati_integrate`)."""
    return Vinv if Vinv.ndim == G.ndim else torch.diag_embed(Vinv)


@_no_autocast
def riccati_integrate(
    P: torch.Tensor,
    A: torch.Tensor,
    Q: torch.Tensor,
    G: torch.Tensor,
    Vinv: torch.Tensor,
    dt: float,
    steps: int,
) -> torch.Tensor:
    """Integrate the paper's Riccati equation ``P_dot = A P + P A^T + Q - P G^T V^-1 G P`` with RK4.

    Args:
        P: initial covariance ``(*, N, N)``.
        A: system matrix ``(*, N, N)``.
        Q: continuous process-noise density ``(*, N, N)``.
        G: measurement Jacobian ``(*, M, N)``, constant over the interval.
        Vinv: inverse continuous measurement-noise density, full ``(*, M, M)`` or diagonal ``(*, M)``
            (told apart by ``Vinv.ndim`` vs ``G.ndim``).
        dt: total duration integrated.
        steps: number of RK4 steps of length ``dt / steps``.

    Returns:
        ``P(dt): (*, N, N)``, symmetrised.
    """
    for name, t in (("P", P), ("A", A), ("Q", Q), ("G", G), ("Vinv", Vinv)):
        _check_float(name, t)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    GtVG = G.transpose(-1, -2) @ _mat_or_diag(Vinv, G) @ G
    At = A.transpose(-1, -2)

    def f(X: torch.Tensor) -> torch.Tensor:
        return A @ X + X @ At + Q - X @ GtVG @ X

    h = float(dt) / steps
    for _ in range(steps):
        k1 = f(P)
        k2 = f(P + 0.5 * h * k1)
        k3 = f(P + 0.5 * h * k2)
        k4 = f(P + h * k3)
        P = _sym(P + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4))
    return P


# ----------------------------------------------------------------------------------------------------------
# predict / update
# ----------------------------------------------------------------------------------------------------------
@_no_autocast
def ekf_predict(
    u: torch.Tensor, P: torch.Tensor, Phi: torch.Tensor, Qd: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Time update ``u' = Phi u``, ``P' = Phi P Phi^T + Qd`` (symmetrised).

    Args:
        u: state mean ``(B, N)``.
        P: state covariance ``(B, N, N)``.
        Phi: transition ``(N, N)`` or ``(B, N, N)``.
        Qd: discrete process noise ``(N, N)`` or ``(B, N, N)``.

    Returns:
        ``(u: (B, N), P: (B, N, N))``.
    """
    B, N = _state_dims(u, P)
    for name, t in (("Phi", Phi), ("Qd", Qd)):
        _check_float(name, t)
        if t.shape[-2:] != (N, N) or t.ndim not in (2, 3) or (t.ndim == 3 and t.shape[0] not in (1, B)):
            raise ValueError(f"{name} must be ({N}, {N}) or ({B}, {N}, {N}), got {tuple(t.shape)}")
    Phi = Phi.to(u)
    Qd = Qd.to(u)
    u_new = (Phi @ u.unsqueeze(-1)).squeeze(-1)
    P_new = _sym(Phi @ P @ Phi.transpose(-1, -2) + Qd)
    return u_new, P_new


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


# ----------------------------------------------------------------------------------------------------------
# joint limits
# ----------------------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------------------
# iterated EKF
# ----------------------------------------------------------------------------------------------------------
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
