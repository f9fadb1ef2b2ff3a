"""The tensions' σ (cdpr_cli/core/estimators/ekf.py ``tension_jacobians``, ``tension_sigma``): J = ∂T/∂x against central
differences, the tension of a robot at rest against the structure-matrix statics, σ_T against a Monte Carlo
of T(x) over N(x, P), and on simulated logs the table's ``sigma_tension_i`` and ``ref_tension_i`` (the
simulator's true tensions) with the error inside ±2σ as often as a Gaussian's."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from test_ekf import holding

from cdpr_cli.core.estimators.ekf import _tension, tension_jacobians, tension_sigma
from cdpr_cli.core.mechanics.model import consistent_state

TUNINGS = Path(__file__).resolve().parents[1] / "cdpr_cli" / "tunings"


def _moving_state(robot, rng):
    """A state off the constraint manifold a little, moving: every term of J is exercised."""
    p = robot.exit_points.mean(axis=0) + np.array([0.05, -0.03, 0.02])
    q, qd = consistent_state(robot, p, np.array([0.1, -0.2, 0.05]))
    x = np.concatenate([qd, q])
    x[3:robot.s] += rng.normal(0.0, 0.3, robot.n)
    x[robot.s + 3:] += rng.normal(0.0, 0.01, robot.n)
    return x


def _central(f, x, h=1e-6):
    cols = []
    for c in range(x.size):
        e = np.zeros(x.size)
        e[c] = h * max(1.0, abs(x[c]))
        cols.append((f(x + e) - f(x - e)) / (2.0 * e[c]))
    return np.column_stack(cols)


def test_jacobian_is_the_central_difference_one(paper_robot):
    r = paper_robot
    rng = np.random.default_rng(3)
    x, tau = _moving_state(r, rng), rng.normal(0.5, 0.2, r.n)
    J, Jt = tension_jacobians(r, x, tau)
    np.testing.assert_allclose(J, _central(lambda y: _tension(r, y, tau), x), rtol=0, atol=1e-7 * np.abs(J).max())
    Jt_num = np.column_stack([(_tension(r, x, tau + e) - _tension(r, x, tau - e)) / 2e-6 for e in 1e-6 * np.eye(r.n)])
    np.testing.assert_allclose(Jt, Jt_num, rtol=0, atol=1e-7 * np.abs(Jt).max())


def test_at_rest_the_tension_is_the_statics_and_its_sigma_the_monte_carlo_one(paper_robot):
    """At rest under the holding torques, Σ T_i u_i = m g e_z (u_i the unit vectors to the exit points) and
    T_i = −τ_i / r_i (the winch balance); σ_T from a known P is the spread of T(x), x ~ N(x̄, P)."""
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    tau = holding(r, p)
    q, qd = consistent_state(r, p, np.zeros(3))
    x = np.concatenate([qd, q])
    T = _tension(r, x, tau)
    u = (r.exit_points - p) / np.linalg.norm(r.exit_points - p, axis=1)[:, None]
    np.testing.assert_allclose(u.T @ T, [0.0, 0.0, r.mass * r.gravity], atol=1e-9 * r.mass * r.gravity)
    np.testing.assert_allclose(T, -tau / r.winch_radius, rtol=1e-10)
    # a P of a filter's order (σ 1 mm, 1 mm/s, 0.02 rad/s, 1e-3 rad), correlated
    rng = np.random.default_rng(5)
    sd = np.concatenate([np.full(3, 1e-3), np.full(r.n, 2e-2), np.full(3, 1e-3), np.full(r.n, 1e-3)])
    C = np.corrcoef(rng.normal(size=(2 * r.s, 4 * r.s)))
    P = C * np.outer(sd, sd)
    sig = tension_sigma(r, x, tau, P)
    xs = rng.multivariate_normal(x, P, size=20_000)
    mc = np.std([_tension(r, y, tau) for y in xs], axis=0)
    np.testing.assert_allclose(sig, mc, rtol=0.03)  # 20 000 draws: the spread's own 1σ is 0.5 %
    # the stated input torque's σ adds its own part in quadrature
    ts = np.full(r.n, 0.01)
    both = tension_sigma(r, x, tau, P, ts)
    taus = tau + rng.normal(size=(20_000, r.n)) * ts
    mc2 = np.std([_tension(r, y, t) for y, t in zip(xs, taus, strict=True)], axis=0)
    np.testing.assert_allclose(both, mc2, rtol=0.03)
    assert np.all(both > sig)


@pytest.fixture(scope="module")
def simulated():
    """2 s of the line at 500 Hz without friction (the model then is the plant's), estimated with the sensors'
    tuning whose stated model torque is ~0 (σ_τ: the current sensor's noise alone), the numpy engine."""
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.jobs import simulate as sim

    tmp = Path(tempfile.mkdtemp())
    sim.run(sim.SimulateConfig(output=str(tmp / "line.csv"), trajectory="line", rate=500.0, seed=1, duration=2.0,
                               friction=False))
    text = (TUNINGS / "sensors.toml").read_text().replace("model_torque = 0.01", "model_torque = 1e-5")
    (tmp / "tight.toml").write_text(text.replace('name = "sensors"', 'name = "sensors-tight"'))
    run = est.run(est.EstimateConfig(log=str(tmp / "line.csv"), filter="ekf-p", sensors=(1, 2, 3, 4),
                                     tuning=str(tmp / "tight.toml"), engine="numpy"))
    return run


def test_the_table_has_the_tensions_sigma_and_truth(simulated):
    cols, res = simulated.table, simulated.result
    for i in range(res.n):
        np.testing.assert_array_equal(cols[f"sigma_tension_{i + 1}"], res.tension_sigma[:, i])
        assert f"ref_tension_{i + 1}" in cols
    err = np.array(simulated.metrics["tension_error"]["rms"])
    table_err = np.sqrt(np.nanmean((res.tension - np.column_stack(
        [cols[f"ref_tension_{i + 1}"] for i in range(res.n)])) ** 2, axis=0))
    np.testing.assert_allclose(err, table_err, rtol=1e-9)


def test_the_tension_error_is_inside_2_sigma_as_often_as_a_gaussians(simulated):
    """The plant is the model and the stated torque σ the sensor's noise: σ_T is the error's own. Measured:
    0.954–0.964 of the samples per cable inside ±2σ (a Gaussian: 0.954), σ_T ≈ 0.074 N."""
    cols, res = simulated.table, simulated.result
    err = res.tension - np.column_stack([cols[f"ref_tension_{i + 1}"] for i in range(res.n)])
    inside = (np.abs(err) <= 2.0 * res.tension_sigma)[50:].mean(axis=0)  # after the initial transient (0.1 s)
    assert np.all((inside > 0.9) & (inside < 0.99)), inside
