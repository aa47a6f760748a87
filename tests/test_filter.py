"""Tests of the batched EKF against slow, obvious references (numpy textbook filter, scipy expm,
numerical integration, scipy least squares)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.optimize
import scipy.spatial.transform
import scipy.stats
import torch

from torchtrack.errors import ConfigError, TorchtrackError
from torchtrack.filter import (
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
from torchtrack.testing import assert_close, gradcheck64

F64 = torch.float64
FORMS = ["information", "innovation"]


# --------------------------------------------------------------------------------------------------------
# references
# --------------------------------------------------------------------------------------------------------
def np_system(D: int, c: np.ndarray) -> np.ndarray:
    """A = [[-c I, 0], [I, 0]] for per-dof damping c: (D,)."""
    A = np.zeros((2 * D, 2 * D))
    A[:D, :D] = -np.diag(c)
    A[D:, :D] = np.eye(D)
    return A


def np_van_loan(A: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    n = A.shape[0]
    Mx = np.zeros((2 * n, 2 * n))
    Mx[:n, :n] = -A
    Mx[:n, n:] = Qc
    Mx[n:, n:] = A.T
    E = scipy.linalg.expm(Mx * dt)
    Phi = E[n:, n:].T
    return Phi, Phi @ E[:n, n:]


def np_kf_step(x, P, Phi, Qd, z, H, R):
    """Textbook linear Kalman filter step with explicit inverses (float64)."""
    x = Phi @ x
    P = Phi @ P @ Phi.T + Qd
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (z - H @ x)
    P = (np.eye(len(x)) - K @ H) @ P
    return x, 0.5 * (P + P.T)


def random_spd(B: int, n: int, scale: float = 1.0, dtype=F64) -> torch.Tensor:
    X = torch.randn(B, n, n, dtype=dtype)
    return scale * (X @ X.transpose(-1, -2) / n + 0.3 * torch.eye(n, dtype=dtype))


def random_problem(B=3, N=8, M=40, dtype=F64):
    u = torch.randn(B, N, dtype=dtype)
    P = random_spd(B, N, 0.5, dtype)
    G = torch.randn(B, M, N, dtype=dtype)
    r = 0.05 + torch.rand(B, M, dtype=dtype)
    e = torch.randn(B, M, dtype=dtype)
    return u, P, e, G, r


def assert_spd(P: torch.Tensor) -> None:
    torch.testing.assert_close(P, P.transpose(-1, -2), rtol=0, atol=0)
    assert bool((torch.linalg.eigvalsh(P) > 0).all())


# --------------------------------------------------------------------------------------------------------
# (a) textbook linear Kalman filter
# --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("form", FORMS)
def test_matches_textbook_kalman_filter(form):
    rng = np.random.default_rng(1)
    B, D, steps, dt = 4, 3, 30, 0.05
    N = 2 * D
    damping = rng.uniform(0.0, 2.0, (B, D))
    damping[0, 0] = 0.0
    qa = rng.uniform(0.1, 2.0, (B, D))
    qv = rng.uniform(0.0, 0.1, (B, D))
    Phi, Qd = discretize(dt, D, torch.tensor(damping), torch.tensor(qa), torch.tensor(qv), dtype=F64)
    refs = []
    for b in range(B):
        refs.append(np_van_loan(np_system(D, damping[b]), np.diag(np.r_[qa[b], qv[b]]), dt))
    x_true = rng.normal(size=(B, N))
    x_ref = [np.zeros(N) for _ in range(B)]
    P_ref = [np.eye(N) for _ in range(B)]
    u = torch.zeros(B, N, dtype=F64)
    P = torch.eye(N, dtype=F64).repeat(B, 1, 1)
    for k in range(steps):
        M = 10 if k % 3 else 4  # more and fewer rows than states
        H = rng.normal(size=(B, M, N))
        rv = rng.uniform(0.05, 0.5, (B, M))
        z = np.empty((B, M))
        for b in range(B):
            x_true[b] = refs[b][0] @ x_true[b] + rng.multivariate_normal(np.zeros(N), refs[b][1])
            z[b] = H[b] @ x_true[b] + rng.normal(size=M) * np.sqrt(rv[b])
            x_ref[b], P_ref[b] = np_kf_step(x_ref[b], P_ref[b], *refs[b], z[b], H[b], np.diag(rv[b]))
        u, P = ekf_predict(u, P, Phi, Qd)
        Ht = torch.tensor(H)
        resid = torch.tensor(z) - (Ht @ u.unsqueeze(-1)).squeeze(-1)
        res = ekf_update(u, P, resid, Ht, torch.tensor(rv), form=form)
        u, P = res.u, res.P
        torch.testing.assert_close(u, torch.tensor(np.stack(x_ref)), rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(P, torch.tensor(np.stack(P_ref)), rtol=1e-9, atol=1e-9)
    assert_spd(P)


def test_information_equals_innovation_form_with_gating_and_blocks():
    u, P, e, G, r = random_problem(B=3, N=10, M=60)
    e[0, 7] += 30.0
    mask = torch.rand(3, 60) > 0.2
    mask[0, 6:8] = True
    for block in (1, 2):
        a = ekf_update(u, P, e, G, r, mask, gate_chi2=6.0, block=block)
        b = innovation_form_update(u, P, e, G, r, mask, gate_chi2=6.0, block=block)
        for f in ("u", "P", "innovation", "mahalanobis", "nis"):
            torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=1e-10, atol=1e-10)
        assert torch.equal(a.gated, b.gated) and torch.equal(a.n_used, b.n_used)
        assert bool(a.gated.any())


def test_mahalanobis_and_nis_against_dense_formulas():
    u, P, e, G, r = random_problem(B=2, N=6, M=12)
    res = ekf_update(u, P, e, G, r)
    for b in range(2):
        S = G[b] @ P[b] @ G[b].T + torch.diag(r[b])
        d2 = e[b] @ torch.linalg.inv(S) @ e[b]
        torch.testing.assert_close(res.mahalanobis[b] ** 2, d2, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(res.nis[b], e[b] ** 2 / S.diagonal(), rtol=1e-12, atol=1e-12)
    res2 = ekf_update(u, P, e, G, r, block=2)
    S = G[0] @ P[0] @ G[0].T + torch.diag(r[0])
    blk = S[2:4, 2:4]
    torch.testing.assert_close(res2.nis[0, 2], e[0, 2:4] @ torch.linalg.inv(blk) @ e[0, 2:4])
    torch.testing.assert_close(res2.nis[0, 3], res2.nis[0, 2])
    res3 = ekf_update(u, P, e, G, r, block=3)  # general block size path
    torch.testing.assert_close(res3.nis[0, 3], e[0, 3:6] @ torch.linalg.inv(S[3:6, 3:6]) @ e[0, 3:6])


def _dense_grouped_update(u, P, e, G, r, used, group, group_var):
    """Textbook update with the dense noise R = diag(r) + group_var [same group] on the rows ``used``."""
    n = len(u)
    Gm, em, g = G[used], e[used], group[used]
    R = np.diag(r[used]) + group_var * ((g[:, None] == g[None]) & (g[:, None] >= 0))
    S = Gm @ P @ Gm.T + R
    K = P @ Gm.T @ np.linalg.inv(S)
    A = np.eye(n) - K @ Gm
    return u + K @ em, A @ P @ A.T + K @ R @ K.T, em @ np.linalg.inv(S) @ em


@pytest.mark.parametrize("form", FORMS)
def test_grouped_rows_match_dense_textbook_update(form):
    torch.manual_seed(3)
    B, N, M = 3, 8, 40
    u, P, e, G, r = random_problem(B=B, N=N, M=M)
    group = torch.randint(-1, 5, (B, M))  # -1: a row in no group
    mask = torch.rand(B, M) > 0.15
    e[1, 4] += 40.0  # an outlier for the gate
    mask[1, 4] = True
    group_var = torch.tensor([0.7, 2.0, 0.0])  # the last element: independent rows
    res = ekf_update(u, P, e, G, r, mask, gate_chi2=9.0, form=form, group=group, group_var=group_var)
    assert bool(res.gated[1, 4])
    for b in range(B):
        gv = float(group_var[b])
        g = group[b].numpy()
        marginal = (G[b] @ P[b] @ G[b].T).diagonal().numpy() + r[b].numpy() + gv * (g >= 0)
        nis = np.where(mask[b].numpy(), e[b].numpy() ** 2 / marginal, 0.0)
        np.testing.assert_allclose(res.nis[b].numpy(), nis, rtol=1e-10, atol=1e-12)
        used = mask[b].numpy() & (nis <= 9.0)
        assert torch.equal(res.used[b], torch.tensor(used))
        u_ref, P_ref, d2 = _dense_grouped_update(
            u[b].numpy(), P[b].numpy(), e[b].numpy(), G[b].numpy(), r[b].numpy(), used, g, gv
        )
        np.testing.assert_allclose(res.u[b].numpy(), u_ref, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(res.P[b].numpy(), P_ref, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(float(res.mahalanobis[b]) ** 2, d2, rtol=1e-9)
    plain = ekf_update(u, P, e, G, r, mask, gate_chi2=9.0, form=form)
    torch.testing.assert_close(res.u[2], plain.u[2], rtol=0, atol=1e-12)  # group_var = 0: no groups


def test_a_groups_common_offset_carries_no_information():
    # a large shared variance: an offset added to every row of a group barely moves the estimate, while
    # the same offset on independent rows moves it
    u, P, e, G, r = random_problem(B=2, N=6, M=30)
    group = (torch.arange(30) // 10).expand(2, 30).contiguous()
    shifted = e + 5.0 * (group == 1)
    for form in FORMS:
        a = ekf_update(u, P, e, G, r, form=form, group=group, group_var=1e8)
        b = ekf_update(u, P, shifted, G, r, form=form, group=group, group_var=1e8)
        torch.testing.assert_close(a.u, b.u, rtol=0, atol=1e-5)
        c, d = ekf_update(u, P, e, G, r, form=form), ekf_update(u, P, shifted, G, r, form=form)
        assert float((c.u - d.u).abs().max()) > 0.1


def test_iterated_update_takes_the_groups_of_its_measure():
    u_pred, P_pred, measure, z, h, r = _projection_problem()
    B, M = z.shape
    group = (torch.arange(M) % 3).expand(B, M).contiguous()
    one = iterated_update(u_pred, P_pred, lambda u: (*measure(u), group), iterations=1, group_var=0.5)
    ref = ekf_update(u_pred, P_pred, *measure(u_pred), group=group, group_var=0.5)
    torch.testing.assert_close(one.u, ref.u, rtol=0, atol=0)
    torch.testing.assert_close(one.P, ref.P, rtol=0, atol=0)
    assert not torch.allclose(one.u, ekf_update(u_pred, P_pred, *measure(u_pred)).u)


def test_grouped_rows_reject_bad_settings():
    u, P, e, G, r = random_problem(B=2, N=4, M=8)
    group = torch.zeros(2, 8, dtype=torch.long)
    with pytest.raises(ValueError, match="block=1"):
        ekf_update(u, P, e, G, r, block=2, group=group, group_var=1.0)
    with pytest.raises(ValueError, match="group must be"):
        ekf_update(u, P, e, G, r, group=group[:, :4], group_var=1.0)
    with pytest.raises(ConfigError):
        ekf_update(u, P, e, G, r, group=group, group_var=-1.0)


def test_cancellation_damping_against_its_definition():
    torch.manual_seed(4)
    # two states observed alike (correlation rho) and an independent one: only their difference is damped
    rho, lam = 0.9, 2.0
    H = torch.tensor([[4.0, rho * 6.0, 0.0], [rho * 6.0, 9.0, 0.0], [0.0, 0.0, 5.0]], dtype=F64)[None]
    D = cancellation_damping(H, lam)[0]
    diff = torch.tensor([1 / 2.0, -1 / 3.0, 0.0], dtype=F64)  # S^-1 (1, -1, 0): the cancelling combination
    same = torch.tensor([1 / 2.0, 1 / 3.0, 0.0], dtype=F64)
    torch.testing.assert_close(diff @ D @ diff, torch.tensor(2 * lam * rho, dtype=F64))
    torch.testing.assert_close(same @ D @ same, torch.tensor(0.0, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(D[2], torch.zeros(3, dtype=F64), atol=1e-12, rtol=0)
    # random information with unobserved states (zero rows, like the velocities): the definition, by numpy
    X = torch.randn(3, 9, 6, dtype=F64)
    H = torch.zeros(3, 8, 8, dtype=F64)
    H[:, 2:, 2:] = X.transpose(-1, -2) @ X
    lam = torch.tensor([0.5, 1.0, 0.0], dtype=F64)
    D = cancellation_damping(H, lam)
    for b in range(3):
        h = H[b, 2:, 2:].numpy()
        sd = np.sqrt(np.diag(h))
        w, V = np.linalg.eigh(h / np.outer(sd, sd))
        ref = np.zeros((8, 8))
        ref[2:, 2:] = float(lam[b]) * np.outer(sd, sd) * (V @ np.diag(np.clip(1 - w, 0, None)) @ V.T)
        np.testing.assert_allclose(D[b].numpy(), ref, rtol=1e-9, atol=1e-10)
        assert float(torch.linalg.eigvalsh(D[b]).min()) > -1e-10


def test_search_damping_steps_then_a_plain_last_update():
    # a linear measurement: the last (undamped) linearisation gives the plain update from any point, and
    # the damped first step is u_pred + (P^-1 + H + D)^-1 G^T W e
    torch.manual_seed(5)
    u, P, e, G, r = random_problem(B=2, N=6, M=30)
    G[:, :, :3] = 0.0  # the velocities are not measured, as in the tracker
    G[:, :, 4] = G[:, :, 3] + 0.05 * G[:, :, 4]  # states 3 and 4 observed almost only together
    z = e + (G @ u.unsqueeze(-1)).squeeze(-1)
    seen = []

    def measure(x):
        seen.append(x.clone())
        return z - (G @ x.unsqueeze(-1)).squeeze(-1), G, r, torch.ones_like(r, dtype=torch.bool)

    res = iterated_update(u, P, measure, iterations=2, search_damping=1.0)
    plain = ekf_update(u, P, e, G, r)
    torch.testing.assert_close(res.u, plain.u, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(res.P, plain.P, rtol=1e-9, atol=1e-9)
    H = G.transpose(-1, -2) @ (G / r.unsqueeze(-1))
    b = (G.transpose(-1, -2) @ (e / r).unsqueeze(-1)).squeeze(-1)
    Y = torch.linalg.inv(P) + H + cancellation_damping(H, 1.0)
    step = u + torch.linalg.solve(Y, b.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(seen[1], step, rtol=1e-8, atol=1e-9)
    # the damped step keeps the nearly unobserved difference of states 3 and 4 nearer the prediction
    diff = lambda x: (x[:, 3] - x[:, 4]) - (u[:, 3] - u[:, 4])  # noqa: E731
    assert bool((diff(seen[1]).abs() < diff(plain.u).abs()).all())
    with pytest.raises(ValueError, match="information"):
        iterated_update(u, P, measure, iterations=2, search_damping=1.0, form="innovation")
    # with three linearisations only the first is damped: the second step already lands on the plain update
    seen.clear()
    res3 = iterated_update(u, P, measure, iterations=3, search_damping=1.0)
    torch.testing.assert_close(seen[1], step, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(seen[2], plain.u, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(res3.u, plain.u, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------------------------
# (b) discretisation
# --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("c", [1.0, 0.3, 0.0, 1e-9, 1e-3, 0.2, 3.0, 50.0])
@pytest.mark.parametrize("dt", [0.04, 1.0])
def test_discretize_against_expm_and_quadrature(c, dt):
    D = 2
    qa, qv = np.array([0.7, 1.9]), np.array([0.0, 0.3])
    Phi, Qd = discretize(dt, D, c, torch.tensor(qa), torch.tensor(qv), dtype=F64)
    A = np_system(D, np.full(D, c))
    Qc = np.diag(np.r_[qa, qv])
    np.testing.assert_allclose(Phi.numpy(), scipy.linalg.expm(A * dt), rtol=1e-13, atol=1e-15)
    integ, _ = scipy.integrate.quad_vec(
        lambda s: scipy.linalg.expm(A * s) @ Qc @ scipy.linalg.expm(A * s).T,
        0.0,
        dt,
        epsabs=1e-16,
        epsrel=1e-13,
    )
    np.testing.assert_allclose(Qd.numpy(), integ, rtol=1e-11, atol=1e-16)
    if c * dt <= 5.0:  # Van Loan through expm loses accuracy once e^{c dt} is large
        np.testing.assert_allclose(Qd.numpy(), np_van_loan(A, Qc, dt)[1], rtol=1e-8, atol=1e-15)


def test_discretize_batched_settings_and_series_branch():
    # settings in the batch dim: (B, D) damping and noise, (B,) dt
    c = torch.tensor([[1.0, 0.0], [0.25, 0.2500001]], dtype=F64)  # straddles the series/closed-form switch
    qa = torch.tensor([[1.0, 2.0], [0.5, 0.5]], dtype=F64)
    dt = torch.tensor([0.1, 1.0], dtype=F64)
    Phi, Qd = discretize(dt, 2, c, qa, 0.0)
    assert Phi.shape == Qd.shape == (2, 4, 4)
    for b in range(2):
        A = np_system(2, c[b].numpy())
        Phi_r, Qd_r = np_van_loan(A, np.diag(np.r_[qa[b].numpy(), 0.0, 0.0]), float(dt[b]))
        np.testing.assert_allclose(Phi[b].numpy(), Phi_r, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(Qd[b].numpy(), Qd_r, rtol=1e-9, atol=1e-15)
    Phi32, Qd32 = discretize(0.04, 3, 1.0, 1.0, dtype=torch.float32)
    assert Phi32.dtype == torch.float32 and bool(torch.isfinite(Qd32).all())
    assert_close(Qd32, discretize(0.04, 3, 1.0, 1.0, dtype=F64)[1])


def test_discretize_rejects_bad_settings():
    with pytest.raises(ConfigError, match="damping"):
        discretize(0.1, 2, -1.0, 1.0, dtype=F64)
    with pytest.raises(ConfigError, match="dt"):
        discretize(0.0, 2, 1.0, 1.0, dtype=F64)
    with pytest.raises(ConfigError, match="q_acc_var"):
        discretize(0.1, 2, 1.0, torch.ones(3, dtype=F64))


# --------------------------------------------------------------------------------------------------------
# (c) continuous Riccati flow
# --------------------------------------------------------------------------------------------------------
def test_discrete_filter_converges_to_riccati_flow():
    D, N, M, T = 2, 4, 3, 0.5
    torch.manual_seed(3)
    A = torch.tensor(np_system(D, np.ones(D)))  # the paper's A
    Qc = torch.diag(torch.tensor([1.0, 0.5, 0.01, 0.02], dtype=F64))
    G = torch.randn(1, M, N, dtype=F64)
    V = torch.tensor([[0.2, 0.5, 0.1]], dtype=F64)
    P0 = random_spd(1, N)
    P_rk = riccati_integrate(P0, A, Qc, G, 1.0 / V, T, 2000)
    # RK4 itself is converged
    torch.testing.assert_close(
        P_rk, riccati_integrate(P0, A, Qc, G, torch.diag_embed(1.0 / V), T, 1000), rtol=1e-9, atol=1e-10
    )
    errs = []
    for n in (250, 500, 1000):
        h = T / n
        Phi, Qd = discretize(h, D, 1.0, Qc.diagonal()[:D], Qc.diagonal()[D:])
        u, P = torch.zeros(1, N, dtype=F64), P0.clone()
        for _ in range(n):
            u, P = ekf_predict(u, P, Phi, Qd)
            res = ekf_update(u, P, torch.zeros(1, M, dtype=F64), G, V / h)  # sampled noise: R = V / h
            u, P = res.u, res.P
        errs.append(float((P - P_rk).abs().max() / P_rk.abs().max()))
    assert errs[-1] < 5e-3
    # first-order convergence in the step length
    assert 1.7 < errs[0] / errs[1] < 2.3 and 1.7 < errs[1] / errs[2] < 2.3, errs


# --------------------------------------------------------------------------------------------------------
# (d) batch invariance, (e) masks
# --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("form", FORMS)
def test_batch_invariance(form):
    u, P, e, G, r = random_problem(B=5, N=8, M=30)
    mask = torch.rand(5, 30) > 0.3
    e[2, 3] = 50.0
    gate = torch.tensor([4.0, 9.0, 9.0, 16.0, 25.0], dtype=F64)
    batched = ekf_update(u, P, e, G, r, mask, gate, block=2, form=form)
    for b in range(5):
        s = slice(b, b + 1)
        one = ekf_update(u[s], P[s], e[s], G[s], r[s], mask[s], float(gate[b]), block=2, form=form)
        for f in ("u", "P", "innovation", "mahalanobis", "nis"):
            torch.testing.assert_close(getattr(one, f), getattr(batched, f)[s], rtol=1e-12, atol=1e-12)
        assert torch.equal(one.gated, batched.gated[s]) and torch.equal(one.n_used, batched.n_used[s])
    Phi, Qd = discretize(0.1, 4, torch.rand(5, 4, dtype=F64), 1.0)
    ub, Pb = ekf_predict(u, P, Phi, Qd)
    for b in range(5):
        ui, Pi = ekf_predict(u[b : b + 1], P[b : b + 1], Phi[b], Qd[b])
        torch.testing.assert_close(ui, ub[b : b + 1], rtol=1e-14, atol=1e-14)
        torch.testing.assert_close(Pi, Pb[b : b + 1], rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("form", FORMS)
def test_masked_rows_equal_dropped_rows(form):
    u, P, e, G, r = random_problem(B=2, N=8, M=25)
    keep = torch.ones(25, dtype=torch.bool)
    keep[[1, 4, 5, 20]] = False
    mask = keep.expand(2, 25).clone()
    e2, G2, r2 = e.clone(), G.clone(), r.clone()
    e2[:, ~keep] = float("nan")  # garbage in masked rows must not leak
    G2[:, ~keep] = float("inf")
    r2[:, ~keep] = 0.0
    a = ekf_update(u, P, e2, G2, r2, mask, form=form)
    b = ekf_update(u, P, e[:, keep], G[:, keep], r[:, keep], form=form)
    torch.testing.assert_close(a.u, b.u, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a.P, b.P, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a.mahalanobis, b.mahalanobis, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a.nis[:, keep], b.nis)
    assert a.n_used.tolist() == [21, 21]
    assert bool(torch.isfinite(a.innovation).all()) and bool((a.nis[:, ~keep] == 0).all())
    # everything masked: the prior comes back
    none = ekf_update(u, P, e2, G2, r2, torch.zeros_like(mask), form=form)
    torch.testing.assert_close(none.u, u, rtol=0, atol=0)
    torch.testing.assert_close(none.P, P, rtol=1e-14, atol=1e-14)
    assert none.n_used.tolist() == [0, 0] and none.mahalanobis.tolist() == [0.0, 0.0]


def test_invalid_measurements_raise():
    u, P, e, G, r = random_problem(B=1, N=4, M=5)
    r[0, 2] = -1.0
    with pytest.raises(ValueError, match="r_var"):
        ekf_update(u, P, e, G, r)
    G2 = G.clone()
    G2[0, 1, 3] = float("nan")
    with pytest.raises(ValueError, match="bad G rows"):
        ekf_update(u, P, e, G2, r.abs())
    with pytest.raises(TypeError, match="float32 or float64"):
        ekf_update(u.half(), P.half(), e.half(), G.half(), r.half())
    with pytest.raises(TorchtrackError, match="positive definite"):
        ekf_update(u, -P, e, G, r.abs())


# --------------------------------------------------------------------------------------------------------
# (f) gating
# --------------------------------------------------------------------------------------------------------
def test_gating_rejects_outlier_keeps_inliers():
    B, N, M = 2, 6, 40
    u, P, _, G, r = random_problem(B=B, N=N, M=M)
    x_true = u + (torch.linalg.cholesky(P) @ torch.randn(B, N, 1, dtype=F64))[..., 0]
    e = (G @ (x_true - u).unsqueeze(-1)).squeeze(-1) + 0.3 * r.sqrt() * torch.randn(B, M, dtype=F64)
    e[1, 17] += 25.0
    res = ekf_update(u, P, e, G, r, gate_chi2=9.0)
    expected = torch.zeros(B, M, dtype=torch.bool)
    expected[1, 17] = True
    assert torch.equal(res.gated, expected)
    assert res.n_used.tolist() == [M, M - 1]
    ref = ekf_update(u, P, e, G, r, ~expected)
    torch.testing.assert_close(res.u, ref.u, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(res.P, ref.P, rtol=1e-13, atol=1e-13)
    assert float(res.nis[1, 17]) > 9.0
    # 2-row blocks: an outlying image point loses both rows, with the chi2(2) gate
    e[1, 17] -= 25.0
    e[0, 10:12] += torch.tensor([12.0, -9.0], dtype=F64)
    gate2 = float(scipy.stats.chi2.ppf(0.999, 2))
    res2 = ekf_update(u, P, e, G, r, gate_chi2=gate2, block=2)
    expected2 = torch.zeros(B, M, dtype=torch.bool)
    expected2[0, 10:12] = True
    assert torch.equal(res2.gated, expected2)
    assert res2.n_used.tolist() == [M - 2, M]


# --------------------------------------------------------------------------------------------------------
# (g) iterated EKF on a nonlinear measurement
# --------------------------------------------------------------------------------------------------------
def _projection_problem(B=2):
    """A 3-D point (q, D = 3) seen by three pinhole cameras; state (q_dot, q)."""
    R_cams = [
        torch.tensor(scipy.spatial.transform.Rotation.from_rotvec(v).as_matrix(), dtype=F64)
        for v in ([0, 0, 0], [0, 1.2, 0], [0.9, 0, 0.2])
    ]
    t_cams = [torch.tensor(t, dtype=F64) for t in ([0, 0, 3.0], [0.2, 0, 2.5], [0, -0.1, 2.0])]
    f = 1.5

    def h(q: torch.Tensor) -> torch.Tensor:  # (B, 3) -> (B, 6)
        out = []
        for Rc, tc in zip(R_cams, t_cams):
            X = q @ Rc.T + tc
            out.append(f * X[:, :2] / X[:, 2:3])
        return torch.cat(out, -1)

    q_true = torch.tensor([[0.3, -0.2, 0.1], [-0.25, 0.15, 0.3]], dtype=F64)[:B]
    z = h(q_true) + 0.002 * torch.randn(B, 6, dtype=F64)
    r = torch.full((B, 6), 0.002**2, dtype=F64)
    u_pred = torch.cat([torch.randn(B, 3, dtype=F64), q_true + 0.2 * torch.randn(B, 3, dtype=F64)], -1)
    X = torch.randn(B, 6, 6, dtype=F64)
    P_pred = 0.05 * (X @ X.transpose(-1, -2) / 6 + 0.5 * torch.eye(6, dtype=F64))

    def measure(u: torch.Tensor):
        q = u[:, 3:]
        Jq = torch.func.vmap(torch.func.jacrev(lambda x: h(x[None])[0]))(q)  # (B, 6, 3)
        G = torch.cat([torch.zeros_like(Jq), Jq], -1)
        return z - h(q), G, r, torch.ones(B, 6, dtype=torch.bool)

    return u_pred, P_pred, measure, z, h, r


def test_iterated_update_reaches_map_solution():
    u_pred, P_pred, measure, z, h, r = _projection_problem()
    res = iterated_update(u_pred, P_pred, measure, iterations=30, tol=1e-11)
    assert res.iterations < 30
    for b in range(u_pred.shape[0]):
        Linv = np.linalg.inv(np.linalg.cholesky(P_pred[b].numpy()))

        def objective(x, b=b, Linv=Linv):
            xt = torch.tensor(x)
            prior = Linv @ (x - u_pred[b].numpy())
            meas = ((z[b] - h(xt[None, 3:])[0]) / r[b].sqrt()).numpy()
            return np.r_[prior, meas]

        sol = scipy.optimize.least_squares(objective, u_pred[b].numpy(), xtol=1e-15, ftol=1e-15, gtol=1e-15)
        np.testing.assert_allclose(res.u[b].numpy(), sol.x, rtol=1e-8, atol=1e-10)
    one = iterated_update(u_pred, P_pred, measure, iterations=1)
    ref = ekf_update(u_pred, P_pred, *measure(u_pred))
    torch.testing.assert_close(one.u, ref.u, rtol=0, atol=0)
    torch.testing.assert_close(one.P, ref.P, rtol=0, atol=0)
    # plain EKF is further from the MAP estimate than the iterated one
    assert float((ref.u - res.u).abs().max()) > 1e-6


def test_huber_update_reaches_robust_map_solution():
    # with outliers, the reweighted iterated update converges to the minimiser of the prior term plus
    # Huber's cost of the normalised residuals, found here by a general-purpose optimiser
    u_pred, P_pred, measure, z, h, r = _projection_problem()
    z = z.clone()
    z[:, :3] += 40.0 * r[:, :3].sqrt()  # three gross outliers per batch element
    c = 1.5

    def measure_out(u):
        _, G, r_var, mask = measure(u)
        return z - h(u[:, 3:]), G, r_var, mask

    res = iterated_update(u_pred, P_pred, measure_out, iterations=200, tol=1e-12, huber=c)
    plain = iterated_update(u_pred, P_pred, measure_out, iterations=30, tol=1e-12)
    for b in range(u_pred.shape[0]):
        Linv = np.linalg.inv(np.linalg.cholesky(P_pred[b].numpy()))

        def cost(x, b=b, Linv=Linv):
            prior = Linv @ (x - u_pred[b].numpy())
            e = np.abs(((z[b] - h(torch.tensor(x)[None, 3:])[0]) / r[b].sqrt()).numpy())
            return 0.5 * prior @ prior + np.where(e <= c, 0.5 * e**2, c * e - 0.5 * c**2).sum()

        sol = scipy.optimize.minimize(cost, u_pred[b].numpy(), method="BFGS", options={"gtol": 1e-10})
        np.testing.assert_allclose(res.u[b].numpy(), sol.x, rtol=1e-5, atol=1e-7)
        assert cost(res.u[b].numpy()) < cost(plain.u[b].numpy())  # least squares pays for the outliers
    # a threshold above every residual changes nothing; per-batch thresholds act per element
    e, _, v, _ = measure_out(u_pred)
    big = float((e.abs() / v.sqrt()).max()) + 1.0
    torch.testing.assert_close(huber_variance(e, v, big), v, rtol=0, atol=0)
    per = huber_variance(e, v, torch.tensor([c, big]))
    torch.testing.assert_close(per[0], huber_variance(e, v, c)[0], rtol=0, atol=0)
    torch.testing.assert_close(per[1], v[1], rtol=0, atol=0)
    with pytest.raises(ValueError):
        huber_variance(e, v, 0.0)
    # the reweighting moves the estimate, not the statistics: NIS and gate decisions are the plain ones
    gate = float(iterated_update(u_pred, P_pred, measure_out, iterations=1).nis.median())  # gates about half
    robust1 = iterated_update(u_pred, P_pred, measure_out, iterations=1, huber=c, gate_chi2=gate)
    plain1 = iterated_update(u_pred, P_pred, measure_out, iterations=1, gate_chi2=gate)
    torch.testing.assert_close(robust1.nis, plain1.nis, rtol=0, atol=0)
    assert torch.equal(robust1.gated, plain1.gated) and bool(robust1.gated.any())


# --------------------------------------------------------------------------------------------------------
# (h) joint limits
# --------------------------------------------------------------------------------------------------------
def test_truncated_variance_ratio_against_scipy():
    t = torch.tensor([-8.0, -3.0, -1.0, -0.1, 0.0, 2.0], dtype=F64)
    ref = [scipy.stats.truncnorm(-np.inf, float(x)).var() for x in t]
    torch.testing.assert_close(
        truncated_variance_ratio(t), torch.tensor(ref, dtype=F64), rtol=1e-9, atol=1e-12
    )
    far = truncated_variance_ratio(torch.tensor([-1e3, -1e8], dtype=F64))
    assert bool(torch.isfinite(far).all()) and bool((far > 0).all())


def test_joint_limits():
    B, D = 6, 4
    N = 2 * D
    lower = torch.tensor([-1.0, -0.5, -float("inf"), 0.0], dtype=F64)
    upper = torch.tensor([1.0, 0.5, float("inf"), 0.01], dtype=F64)
    u = 1.5 * torch.randn(B, N, dtype=F64)
    u[0, D:] = torch.tensor([2.0, -0.6, 5.0, 0.005], dtype=F64)  # upper, lower, free, inside
    u[0, :D] = torch.tensor([1.0, 1.0, 1.0, 1.0])  # outward at dof 0, inward at dof 1
    u[1, D:] = torch.tensor([0.0, 0.0, 0.0, 0.005], dtype=F64)  # nothing clamped
    P = random_spd(B, N)
    u2, P2 = apply_joint_limits(u, P, lower, upper)
    q2 = u2[:, D:]
    assert bool((q2 >= lower).all()) and bool((q2 <= upper).all())
    assert u2[0, D:].tolist() == [1.0, -0.5, 5.0, 0.005]
    assert u2[0, :D].tolist() == [0.0, 1.0, 1.0, 1.0]
    torch.testing.assert_close(u2[1], u[1], rtol=0, atol=0)
    torch.testing.assert_close(P2[1], P[1], rtol=0, atol=0)
    assert_spd(P2)
    above, below = u[:, D:] > upper, u[:, D:] < lower
    clamped = above | below
    assert bool(
        (P2.diagonal(dim1=-2, dim2=-1)[:, D:][clamped] < P.diagonal(dim1=-2, dim2=-1)[:, D:][clamped]).all()
    )
    assert bool((P2.diagonal(dim1=-2, dim2=-1) <= P.diagonal(dim1=-2, dim2=-1) + 1e-15).all())
    # one clamped dof: rank-one truncated-Gaussian update, computed by hand
    k = D  # dof 0 of item 0
    one_u = u[:1].clone()
    one_u[0, D + 1 :] = 0.0
    _, P1 = apply_joint_limits(one_u, P[:1], lower, upper)
    var = P[0, k, k]
    rho = scipy.stats.truncnorm(-np.inf, float((upper[0] - one_u[0, k]) / var.sqrt())).var()
    Pk = P[0, :, k]
    expected = P[0] - (1 - rho) * torch.outer(Pk, Pk) / var
    torch.testing.assert_close(P1[0], expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(P1[0, :, k], rho * P[0, :, k], rtol=1e-10, atol=1e-12)
    # narrow range: Popoviciu cap (width 0.01 -> variance <= 2.5e-5)
    assert bool((P2[:, 2 * D - 1, 2 * D - 1][clamped[:, 3]] <= 0.25 * 0.01**2 * (1 + 1e-9)).all())


def test_iterated_update_with_limits_is_projected():
    u_pred, P_pred, measure, *_ = _projection_problem()
    free = iterated_update(u_pred, P_pred, measure, iterations=10)
    upper = free.u[:, 3:].min(0).values - 0.05  # every solution violates every upper bound
    lower = torch.full((3,), -10.0, dtype=F64)
    res = iterated_update(u_pred, P_pred, measure, iterations=10, lower=lower, upper=upper)
    assert bool((res.u[:, 3:] <= upper).all())
    assert_spd(res.P)
    assert res.iterations == 10


def test_gradients_are_finite_and_correct():
    u, P, e, G, r = random_problem(B=2, N=4, M=6)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[1, 2] = False

    def fn(e, G, r):
        res = ekf_update(u, P, e, G, r, mask, block=2)
        return res.u, res.P, res.mahalanobis

    assert gradcheck64(fn, (e, G, r))
    # the c -> 0 limit and the series branch of the discretisation have finite gradients
    c = torch.tensor([0.0, 1e-3, 0.1, 2.0], dtype=F64, requires_grad=True)
    Phi, Qd = discretize(0.5, 4, c, 1.0, 0.1)
    (g,) = torch.autograd.grad(Phi.sum() + Qd.sum(), c)
    assert bool(torch.isfinite(g).all())
    assert gradcheck64(lambda c: discretize(0.5, 3, c, 1.0)[1], (c.detach()[1:],))


# --------------------------------------------------------------------------------------------------------
# containers, (i) float32, (j) devices
# --------------------------------------------------------------------------------------------------------
def test_state_container():
    s = EKFState.from_prior(torch.randn(2, 3, dtype=F64), q_var=torch.tensor([1.0, 2.0, 3.0]), q_dot_var=0.5)
    assert s.n_dof == 3 and s.q.shape == (2, 3) and s.q_dot.tolist() == [[0.0] * 3] * 2
    assert s.q_var.tolist() == [[1.0, 2.0, 3.0]] * 2
    assert s.P[0, 0, 0] == 0.5 and s.u.data_ptr() == s.q_dot.data_ptr()
    s32 = s.to(torch.float32)
    assert s32.u.dtype == s32.P.dtype == torch.float32
    with pytest.raises(ValueError):
        EKFState(torch.zeros(2, 4), torch.zeros(2, 3, 3))
    with pytest.raises(AttributeError):
        s.u = s.u  # frozen
    res = ekf_update(
        s.u, s.P, torch.zeros(2, 1, dtype=F64), torch.ones(2, 1, 6, dtype=F64), torch.ones(2, 1, dtype=F64)
    )
    assert isinstance(res, UpdateResult) and isinstance(res.state, EKFState)


def _run_tracking(dtype, device="cpu", steps=40, B=3, D=10, M=600):
    gen = torch.Generator().manual_seed(7)
    N = 2 * D
    Phi, Qd = discretize(1 / 30, D, 1.0, 2.0, 1e-4, dtype=dtype, device=device)
    u = torch.zeros(B, N, dtype=dtype, device=device)
    P = 0.1 * torch.eye(N, dtype=dtype, device=device).repeat(B, 1, 1)
    x = torch.zeros(B, N, dtype=F64)
    Phi64, Qd64 = (t.to("cpu", F64) for t in (Phi, Qd))
    L = torch.linalg.cholesky(Qd64)
    for _ in range(steps):
        x = x @ Phi64.T + (L @ torch.randn(B, N, 1, dtype=F64, generator=gen))[..., 0]
        G = torch.randn(B, M, N, dtype=F64, generator=gen) * 10.0
        G[..., :D] = 0.0  # measurements see q only, as image forces do
        r = torch.full((B, M), 4.0, dtype=F64)
        z = (G @ x.unsqueeze(-1))[..., 0] + 2.0 * torch.randn(B, M, dtype=F64, generator=gen)
        mask = torch.rand(B, M, generator=gen) > 0.1
        u, P = ekf_predict(u, P, Phi, Qd)
        Gd = G.to(device, dtype)
        e = z.to(device, dtype) - (Gd @ u.unsqueeze(-1))[..., 0]
        res = ekf_update(u, P, e, Gd, r.to(device, dtype), mask.to(device), gate_chi2=16.0, block=2)
        u, P = res.u, res.P
    return u, P, x


def test_float32_stays_finite_and_close_to_float64():
    u32, P32, x = _run_tracking(torch.float32)
    u64, P64, _ = _run_tracking(F64)
    assert u32.dtype == P32.dtype == torch.float32
    assert bool(torch.isfinite(u32).all()) and bool(torch.isfinite(P32).all())
    assert bool((torch.linalg.eigvalsh(P32.double()) > 0).all())
    torch.testing.assert_close(u32.double(), u64, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(P32.double(), P64, rtol=1e-2, atol=1e-6)
    assert float((u64[:, 10:] - x[:, 10:]).abs().max()) < 0.05  # the filter actually tracks q


def test_autocast_is_disabled():
    u, P, e, G, r = random_problem(B=2, N=6, M=20, dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        res = ekf_update(u, P, e, G, r)
        u2, P2 = ekf_predict(u, P, *discretize(0.1, 3, dtype=torch.float32))
        it = iterated_update(u, P, lambda x: (e, G, r, None), iterations=2, huber=1.5)
    assert res.u.dtype == res.P.dtype == u2.dtype == P2.dtype == it.u.dtype == torch.float32
    assert_close(res.u, ekf_update(u, P, e, G, r).u)
    assert_close(it.u, iterated_update(u, P, lambda x: (e, G, r, None), iterations=2, huber=1.5).u)


def test_device_fixture_path(device):
    u, P, e, G, r = (t.to(device) for t in random_problem(B=2, N=8, M=30))
    res = ekf_update(u, P, e, G, r, gate_chi2=9.0, block=2)
    assert res.u.device.type == device.type and res.P.device.type == device.type
    Phi, Qd = discretize(torch.tensor(0.1, device=device, dtype=F64), 4, 1.0, 1.0)
    assert Phi.device.type == device.type


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_cuda_matches_cpu():
    for dtype in (torch.float32, F64):
        u_c, P_c, _ = _run_tracking(dtype, "cuda", steps=10)
        u_h, P_h, _ = _run_tracking(dtype, "cpu", steps=10)
        assert u_c.device.type == "cuda"
        tol = dict(rtol=1e-3, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(u_c.cpu(), u_h, **tol)
        torch.testing.assert_close(P_c.cpu(), P_h, **tol)
    u_pred, P_pred, measure, *_ = _projection_problem()
    cpu = iterated_update(u_pred, P_pred, measure, iterations=5)
    cuda_measure = lambda u: tuple(t.cuda() for t in measure(u.cpu()))  # noqa: E731
    lim = torch.full((3,), 1.0, dtype=F64)
    gpu = iterated_update(u_pred.cuda(), P_pred.cuda(), cuda_measure, iterations=5, lower=-lim, upper=lim)
    torch.testing.assert_close(gpu.u.cpu(), cpu.u, rtol=1e-9, atol=1e-11)


def test_pose_prior_is_a_textbook_measurement_of_the_held_joints():
    """``[filter] pose_prior_std``: the appended rows are the measurement ``q_j = rest_j`` with variance
    ``std^2`` for the full body's revolute joints with limits, and the update they give alone
    is the textbook Kalman update; an element whose prior is off gets no row."""
    from torchtrack.assets import full_body_urdf
    from torchtrack.filter import ekf_update
    from torchtrack.model import BodyModel
    from torchtrack.tracker import _pose_prior, _with_pose_prior

    model = BodyModel.from_urdf(full_body_urdf(), dtype=torch.float64, node_budget=400)
    joints, rest = _pose_prior(model)
    names = [model.joint_names[j] for j in joints.tolist()]
    assert [n for n in names if n.startswith("pelvis_")] == ["pelvis_tilt", "pelvis_list"]  # not yaw, not xyz
    assert "lumbar_flex" in names and "r_ankle" in names and len(names) == model.n_dof - 4
    assert float(rest[names.index("r_knee")]) == 0.0  # the rest pose, inside the limits
    D = model.n_dof
    N = 2 * D
    gen = torch.Generator().manual_seed(4)
    u = torch.randn(2, N, generator=gen, dtype=torch.float64) * 0.3
    A = torch.randn(2, N, N, generator=gen, dtype=torch.float64)
    P = A @ A.transpose(1, 2) / N + 0.1 * torch.eye(N, dtype=torch.float64)
    empty = (u.new_zeros(2, 0), u.new_zeros(2, 0, N), u.new_zeros(2, 0), torch.zeros(2, 0, dtype=torch.bool))
    var = torch.tensor([0.25, 0.0], dtype=torch.float64)
    residual, G, r_var, mask = _with_pose_prior(empty, u, joints, rest, var)
    assert residual.shape == (2, len(joints)) and bool(mask[0].all()) and not bool(mask[1].any())
    res = ekf_update(u, P, residual, G, r_var, mask)
    # textbook: K = P H^T (H P H^T + R)^-1 on element 0; element 1 unchanged
    H = torch.zeros(len(joints), N, dtype=torch.float64)
    H[torch.arange(len(joints)), D + joints] = 1.0
    S = H @ P[0] @ H.T + 0.25 * torch.eye(len(joints), dtype=torch.float64)
    K = P[0] @ H.T @ torch.linalg.inv(S)
    u_ref = u[0] + K @ (rest - u[0, D + joints])
    P_ref = (torch.eye(N, dtype=torch.float64) - K @ H) @ P[0]
    assert_close(res.u[0], u_ref, atol=1e-9, rtol=0)
    assert_close(res.P[0], P_ref, atol=1e-9, rtol=0)
    assert_close(res.u[1], u[1], atol=0, rtol=0)
