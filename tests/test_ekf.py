"""EKF core: Jacobians, covariance algebra, masking, gaps, divergence and stability refusal."""

from __future__ import annotations

import numpy as np
import pytest

from cdpr_cli.core.estimators.ekf import (
    BaumgarteUnstable,
    Block4,
    FilterConfig,
    FilterDivergence,
    Tuning,
    initial_state,
    observability,
    run_filter,
    transition,
    transition_jacobian,
)
from cdpr_cli.core.mechanics import model
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri

PAPER = Tuning(q=Block4(0.1, 0.1, 0.1, 0.1), r=1e-3, p0=Block4(0.2, 0.2, 0.2, 0.2), name="paper")
FORMS = [Penalty(), UdwadiaKalaba(), UdwadiaKalabaPhohomsiri()]


def holding(robot, p):
    """Torques that hold the end-effector still at p (static balance, all tensions ≥ 5 N)."""
    d = p - robot.exit_points
    W = (-d / np.linalg.norm(d, axis=1)[:, None]).T
    w = np.array([0.0, 0.0, robot.mass * robot.gravity])
    T0 = np.linalg.lstsq(W, w, rcond=None)[0]
    null = np.linalg.svd(W)[2][-1]
    b = (5.0 - T0) / null
    T = T0 + 0.5 * (np.max(b[null > 0]) + np.min(b[null < 0])) * null
    return -robot.winch_radius * T


def static_log(robot, p, N=400, dt=1e-3):
    q, _ = model.consistent_state(robot, p, np.zeros(3))
    t = np.arange(N) * dt
    theta = np.tile(q[3:], (N, 1))
    effort = np.tile(holding(robot, p), (N, 1))
    return t, theta, effort


def test_paper_jacobian_structure(paper_robot):
    r = paper_robot
    x = initial_state(r, np.array([0.8, 0.9, 1.0]), np.zeros(r.n), (0, 1, 2))
    tau = holding(r, x[r.s : r.s + 3])
    _, dyn = transition(r, Penalty(), x, tau, 1e-3)
    A = transition_jacobian(r, Penalty(), x, tau, 1e-3, dyn.A_vv, "paper")
    s = r.s
    np.testing.assert_array_equal(A[:s, s:], 0.0)  # eq 35: no ∂q̈/∂q
    np.testing.assert_array_equal(A[s:, :s], 1e-3 * np.eye(s))
    np.testing.assert_array_equal(A[s:, s:], np.eye(s))
    np.testing.assert_allclose(A[:s, :s], np.eye(s) + 1e-3 * dyn.A_vv)


def test_exact_jacobian_velocity_block_matches_analytic_penalty_derivative(paper_robot):
    """∂q̈/∂q̇ of eq 10 = −M̄⁻¹[αΦ_qᵀ(2Φ̇_q + 2ξωΦ_q) + diag(0, c)] (Φ̇_q q̇ is quadratic in q̇)."""
    r = paper_robot
    rng = np.random.default_rng(0)
    q, qd = model.consistent_state(r, np.array([0.8, 0.9, 1.0]), np.array([0.2, -0.1, 0.3]))
    q = q + rng.normal(0, 1e-4, q.size)
    x = np.concatenate([qd, q])
    form = Penalty(alpha=1e4, xi=1.0, omega=10.0)  # moderate α: finite differences stay accurate
    tau = holding(r, q[:3])
    dt = 1e-3
    _, dyn = transition(r, form, x, tau, dt)
    A = transition_jacobian(r, form, x, tau, dt, dyn.A_vv, "exact")
    Pq, Pqd = model.phi_q(r, q), model.phi_q_dot(r, qd)
    Mbar = np.diag(r.mass_diag) + form.alpha * Pq.T @ Pq
    C = form.alpha * Pq.T @ (2 * Pqd + 2 * form.xi * form.omega * Pq)
    C[3:, 3:] += np.diag(r.viscous_friction)
    analytic = -np.linalg.solve(Mbar, C)
    s = r.s
    np.testing.assert_allclose((A[:s, :s] - np.eye(s)) / dt, analytic, rtol=1e-5, atol=1e-5 * np.abs(analytic).max())


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
def test_filter_at_rest_on_exact_data_stays_on_the_truth(paper_robot, form):
    """A fixed point: exact torques and angles of a resting robot → zero error, P stays SPD."""
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p)
    cfg = FilterConfig(formulation=form, tuning=PAPER, sensors=(0, 1, 2))
    x0 = initial_state(r, p, theta[0], cfg.sensors)
    res = run_filter(r, t, theta, effort, "torque", x0, cfg)
    tol = 1e-8 if form.name == "penalty" else 1e-10  # penalty: solves at cond ≈ 4.5e10
    assert np.max(np.abs(res.p - p)) < tol
    assert np.max(np.abs(res.v)) < 10 * tol
    assert np.all(res.sigma > 0)
    np.testing.assert_allclose(res.tension[:, 0], res.tension[0, 0], rtol=1e-6)
    assert np.all(res.tension > 4.9)


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
def test_filter_converges_from_a_wrong_initial_position(paper_robot, form):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p, N=1500)
    cfg = FilterConfig(formulation=form, tuning=PAPER, sensors=(0, 1, 2))
    x0 = initial_state(r, p + np.array([0.01, -0.01, 0.01]), theta[0], cfg.sensors)
    res = run_filter(r, t, theta, effort, "torque", x0, cfg)
    assert np.max(np.abs(res.p[-1] - p)) < 1e-4
    assert np.max(np.abs(res.p[0] - p)) > 5e-3


def test_joseph_form_keeps_covariance_symmetric_positive(paper_robot):
    r = paper_robot
    p = np.array([0.9, 0.9, 1.1])
    t, theta, effort = static_log(r, p, N=300)
    rng = np.random.default_rng(1)
    theta = theta + rng.normal(0, 1e-3, theta.shape)
    tun = Tuning(q=Block4(1e-10, 1e-5, 1e-10, 1e-5), r=1e-8, p0=Block4(1e-6, 1e-6, 1e-15, 1e-15))
    cfg = FilterConfig(formulation=UdwadiaKalaba(), tuning=tun, sensors=(0, 2))
    res = run_filter(r, t, theta, effort, "torque", initial_state(r, p, theta[0], (0, 2)), cfg)
    assert np.all(np.isfinite(res.sigma)) and np.all(res.sigma >= 0)
    assert np.all(res.n_obs[1:] == 2)


def test_missing_angles_are_masked(paper_robot):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p)
    theta = theta.copy()
    theta[100:110, 1] = np.nan
    theta[200, :] = np.nan
    cfg = FilterConfig(formulation=Penalty(), tuning=PAPER, sensors=(0, 1, 2))
    res = run_filter(r, t, theta, effort, "torque", initial_state(r, p, theta[0], cfg.sensors), cfg)
    assert np.all(res.n_obs[100:110] == 2) and res.n_obs[200] == 0 and res.n_obs[150] == 3
    assert np.isnan(res.nis[200]) and np.isfinite(res.nis[150])
    assert np.max(np.abs(res.p - p)) < 1e-8


def test_gap_is_predicted_through_in_substeps(paper_robot):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p)
    t = t.copy()
    t[200:] += 0.05  # a 51 ms hole in a 1 ms log
    cfg = FilterConfig(formulation=UdwadiaKalaba(), tuning=PAPER, sensors=(0, 1, 2))
    res = run_filter(r, t, theta, effort, "torque", initial_state(r, p, theta[0], cfg.sensors), cfg)
    assert res.gaps[200] and res.gaps.sum() == 1
    assert np.max(np.abs(res.p - p)) < 1e-8  # the UK Baumgarte limit (2 ms) is respected inside the gap


def test_unstable_baumgarte_is_refused(paper_robot):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p, N=50, dt=2e-3)  # the paper's experiments run at 500 Hz
    cfg = FilterConfig(formulation=UdwadiaKalaba(chi=1e3, phi=1e3), tuning=PAPER, sensors=(0, 1, 2))
    with pytest.raises(BaumgarteUnstable, match="chi=1000"):
        run_filter(r, t, theta, effort, "torque", initial_state(r, p, theta[0], cfg.sensors), cfg)
    ok = FilterConfig(formulation=UdwadiaKalaba(chi=500, phi=500), tuning=PAPER, sensors=(0, 1, 2))
    run_filter(r, t, theta, effort, "torque", initial_state(r, p, theta[0], ok.sensors), ok)


def test_divergence_is_reported_with_its_time(paper_robot):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p, N=2000)
    effort = effort * 1e6  # torques in the wrong unit: the model flies off
    cfg = FilterConfig(formulation=Penalty(), tuning=PAPER, sensors=(0, 1, 2), open_loop=True)
    with pytest.raises(FilterDivergence) as exc:
        run_filter(r, t, theta, effort, "torque", initial_state(r, p, theta[0], cfg.sensors), cfg)
    assert 0 < exc.value.t < t[-1]


def test_observability(paper_robot):
    """Paper §5.3: two angles + gravity make the state observable; one angle does not, in practice."""
    r = paper_robot
    for p in (np.array([0.8, 0.9, 1.0]), np.array([0.845, 0.8875, 0.95])):
        tau = holding(r, p)
        three = observability(r, p, np.zeros(3), tau, (0, 1, 2))
        two = observability(r, p, np.zeros(3), tau, (0, 2))
        one = observability(r, p, np.zeros(3), tau, (0,))
        assert three.rank == two.rank == 6
        assert three.worst_std < 1e-4 and two.worst_std < 1e-2
        assert one.worst_std > 0.5
        assert three.worst_std < two.worst_std < one.worst_std
