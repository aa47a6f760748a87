"""The paper's motion model and the time update: :func:`discretize` (exact ``Phi`` and ``Qd``),
:func:`ekf_predict`, and :func:`riccati_integrate` (the continuous Riccati equation, a reference)."""

from __future__ import annotations

import math

import torch

from torchtrack.errors import ConfigError
from torchtrack.filter._common import _FLOATS, _as_tensor, _check_float, _no_autocast, _state_dims, _sym

__all__ = ["discretize", "riccati_integrate", "ekf_predict"]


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
