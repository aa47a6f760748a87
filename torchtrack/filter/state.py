"""The filter's containers: :class:`EKFState` (mean and covariance of ``u = (q_dot, q)``) and
:class:`UpdateResult` (the outcome of a measurement update)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchtrack.filter._common import _as_tensor, _check_float, _state_dims

__all__ = ["EKFState", "UpdateResult"]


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
