"""Constraint Jacobians against finite differences; formulations against each other and the reference."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_consistent_state

from cdpr_cli.core.mechanics import model
from cdpr_cli.core.mechanics.formulations import (
    Penalty,
    Projection,
    UdwadiaKalaba,
    UdwadiaKalabaPhohomsiri,
    euler_constraint_radius,
    stability_limit_dt,
)

ROBOTS = ["paper_robot", "pentagon_robot"]


def _random_q(robot, rng):
    q, qd = random_consistent_state(robot, rng)
    return q + rng.normal(0, 1e-2, q.size), qd  # inconsistent on purpose: Jacobians hold everywhere


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_phi_q_matches_finite_differences(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, _ = _random_q(robot, rng)
        J = model.phi_q(robot, q)
        h = 1e-6
        num = np.column_stack([
            (model.phi(robot, q + h * e) - model.phi(robot, q - h * e)) / (2 * h) for e in np.eye(robot.s)
        ])
        np.testing.assert_allclose(J, num, rtol=0, atol=1e-8)


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_phi_q_dot_is_time_derivative_of_phi_q(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    rng = np.random.default_rng(2)
    q, qd = _random_q(robot, rng)
    h = 1e-6
    num = (model.phi_q(robot, q + h * qd) - model.phi_q(robot, q - h * qd)) / (2 * h)
    np.testing.assert_allclose(model.phi_q_dot(robot, qd), num, rtol=0, atol=1e-8)
    # ERRATA 1 and 3: Φ̇ = Φ_q q̇ and Φ̈ = Φ_q q̈ + Φ̇_q q̇ (checked through the second difference).
    phi_dot_num = (model.phi(robot, q + h * qd) - model.phi(robot, q - h * qd)) / (2 * h)
    np.testing.assert_allclose(model.phi_q(robot, q) @ qd, phi_dot_num, atol=1e-8)


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_consistent_state_satisfies_constraints(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    q, qd = random_consistent_state(robot, np.random.default_rng(3))
    assert np.max(np.abs(model.phi(robot, q))) < 1e-12
    assert np.max(np.abs(model.phi_q(robot, q) @ qd)) < 1e-12


def _dyn(form, robot, q, qd, tau):
    return form.dynamics(robot, q, qd, model.generalized_forces(robot, qd, tau))


@pytest.mark.parametrize("robot_name", ROBOTS)
@pytest.mark.parametrize(
    ("form", "rtol"),
    [(Penalty(alpha=1e7), 2e-6), (UdwadiaKalaba(), 1e-9), (UdwadiaKalabaPhohomsiri(), 1e-9)],
    ids=["penalty", "uk", "ukp"],
)
def test_formulations_match_projection_at_consistent_states(robot_name, form, rtol, request):
    robot = request.getfixturevalue(robot_name)
    rng = np.random.default_rng(4)
    ref = Projection()
    for _ in range(10):
        q, qd = random_consistent_state(robot, rng)
        tau = -0.4 + 0.1 * rng.standard_normal(robot.n)
        d_ref = _dyn(ref, robot, q, qd, tau)
        d = _dyn(form, robot, q, qd, tau)
        scale = np.max(np.abs(d_ref.qdd))
        assert np.max(np.abs(d.qdd - d_ref.qdd)) <= rtol * scale
        np.testing.assert_allclose(d.lam, d_ref.lam, rtol=10 * rtol, atol=1e-9)


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_uk_and_ukp_agree_to_round_off(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    rng = np.random.default_rng(5)
    for _ in range(10):
        q, qd = _random_q(robot, rng)  # also off the manifold: N Bᵀ = B⁺ holds everywhere (ERRATA 6)
        tau = rng.normal(-0.3, 0.1, robot.n)
        a = _dyn(UdwadiaKalaba(), robot, q, qd, tau)
        b = _dyn(UdwadiaKalabaPhohomsiri(), robot, q, qd, tau)
        assert np.max(np.abs(a.qdd - b.qdd)) <= 1e-10 * np.max(np.abs(a.qdd))
        np.testing.assert_allclose(a.A_vv, b.A_vv, rtol=0, atol=1e-9 * np.max(np.abs(a.A_vv)))


def test_penalty_tends_to_uk_with_matching_baumgarte(paper_robot):
    """ERRATA 2: as α → ∞ the penalty model becomes UK with χ = ξω, φ = ω, also off the manifold."""
    robot = paper_robot
    rng = np.random.default_rng(6)
    q, qd = _random_q(robot, rng)
    tau = rng.normal(-0.3, 0.1, robot.n)
    xi, omega = 0.7, 30.0
    uk = _dyn(UdwadiaKalaba(chi=xi * omega, phi=omega), robot, q, qd, tau)
    errs = []
    for alpha in (1e3, 1e5, 1e7):
        pen = _dyn(Penalty(alpha=alpha, xi=xi, omega=omega), robot, q, qd, tau)
        errs.append(np.max(np.abs(pen.qdd - uk.qdd)) / np.max(np.abs(uk.qdd)))
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] == pytest.approx(1e-2 * errs[0], rel=0.05)  # error ∝ 1/α until round-off
    assert errs[2] < 1e-5


@pytest.mark.parametrize("form", [Projection(), Penalty(), UdwadiaKalaba(), UdwadiaKalabaPhohomsiri()],
                         ids=lambda f: f.name)
def test_static_equilibrium_with_holding_torques(paper_robot, form):
    """Holding torques from a static force balance keep the robot still, and λ gives those tensions."""
    robot = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    q, qd = model.consistent_state(robot, p, np.zeros(3))
    d = p - robot.exit_points
    l = np.linalg.norm(d, axis=1)
    W = (-d / l[:, None]).T  # unit vectors towards the exit points, (3, n)
    # Tensions: minimum-norm solution of W T = m g e_z, shifted along the null space to be positive.
    w = np.array([0.0, 0.0, robot.mass * robot.gravity])
    T0 = np.linalg.lstsq(W, w, rcond=None)[0]
    null = np.linalg.svd(W)[2][-1]
    bound = (5.0 - T0) / null  # T0 + k null >= 5 N: lower bounds where null > 0, upper where < 0
    k = 0.5 * (np.max(bound[null > 0]) + np.min(bound[null < 0]))
    T = T0 + k * null
    assert np.allclose(W @ T, w) and np.all(T > 0)
    tau = -robot.winch_radius * T  # J θ̈ = τ + r T = 0
    dyn = _dyn(form, robot, q, qd, tau)
    rel = 1e-7 if form.name == "penalty" else 1e-10  # penalty: cond(M + αΦ_qᵀΦ_q) ≈ 4.5e10
    assert np.max(np.abs(dyn.qdd)) < rel * robot.gravity / robot.winch_radius.min()
    np.testing.assert_allclose(model.tensions(robot, q, dyn.lam), T, rtol=1e-6)
    assert np.all(dyn.lam > 0)


def test_baumgarte_dead_beat_and_stability_limit():
    # ERRATA observation: χ = φ = 1e3 at Δt = 1 ms is dead-beat; Δt = 2 ms is on the limit (double root −1).
    assert euler_constraint_radius(1e3, 1e3, 1e-3) < 1e-6
    assert euler_constraint_radius(1e3, 1e3, 2e-3) == pytest.approx(1.0, abs=1e-6)
    assert euler_constraint_radius(1e3, 1e3, 2.5e-3) > 1.0
    assert stability_limit_dt(1e3, 1e3) == pytest.approx(2e-3, rel=1e-6)
    assert stability_limit_dt(10.0, 10.0) == pytest.approx(0.2, rel=1e-6)


@pytest.mark.parametrize(("dt", "grows"), [(1e-3, False), (2.2e-3, True)])
def test_constraint_error_under_euler_matches_the_stability_test(paper_robot, dt, grows):
    """Integrate UK with forward Euler (the filter's discretisation) from a violated state."""
    robot = paper_robot
    q, qd = model.consistent_state(robot, np.array([0.8, 0.9, 1.0]), np.zeros(3))
    q = q.copy()
    q[3] += 1e-3  # 36 µm of cable-length error on motor 1
    T = np.full(robot.n, 8.0)
    tau = -robot.winch_radius * T
    form = UdwadiaKalaba()
    e0 = np.max(np.abs(model.phi(robot, q)))
    for _ in range(60):
        d = _dyn(form, robot, q, qd, tau)
        q, qd = q + dt * qd, qd + dt * d.qdd
    e1 = np.max(np.abs(model.phi(robot, q)))
    assert (e1 > e0) == grows
    if not grows:
        assert e1 < 1e-3 * e0
