"""The filter: a batched extended Kalman filter for the paper's second-order motion model.

State ``u = (q_dot, q)``; see :mod:`torchtrack.filter.ekf`.
"""

from torchtrack.filter.ekf import (
    EKFState,
    UpdateResult,
    apply_joint_limits,
    cancellation_damping,
    discretize,
    ekf_predict,
    ekf_update,
    huber_variance,
    innovation_form_update,
    iterated_update,
    riccati_integrate,
    truncated_variance_ratio,
)

__all__ = [
    "EKFState",
    "UpdateResult",
    "apply_joint_limits",
    "cancellation_damping",
    "discretize",
    "ekf_predict",
    "ekf_update",
    "huber_variance",
    "innovation_form_update",
    "iterated_update",
    "riccati_integrate",
    "truncated_variance_ratio",
]
