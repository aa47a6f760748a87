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

They live in ``state.py`` (the containers), ``motion.py`` (the model and the time update),
``update.py`` (the measurement update), ``iterated.py`` and ``joint_limits.py``; this module
gathers them under one name.
"""

from torchtrack.filter.iterated import Measure as Measure  # the type of iterated_update's measure
from torchtrack.filter.iterated import huber_variance, iterated_update
from torchtrack.filter.joint_limits import apply_joint_limits, truncated_variance_ratio
from torchtrack.filter.motion import discretize, ekf_predict, riccati_integrate
from torchtrack.filter.state import EKFState, UpdateResult
from torchtrack.filter.update import cancellation_damping, ekf_update, innovation_form_update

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
