"""The stated geometry uncertainty as a consider covariance (cdpr_cli.core.estimators.consider, issue 12).

* closed-form Jacobians ∂Φ/∂g, ∂(Φ_q q̇)/∂g against central differences of the model itself;
* ∂q̈/∂g against central differences of each formulation's pull onto a shifted manifold (the part the
  consider model keeps: the stabilisation's stiffness, as ekf.constraint_stiffness for ∂q̈/∂q);
* the linearised error recursion against the filter's own sensitivity: two filters on one log whose robot
  files differ by δg give estimates apart by ≈ −D δg (D = ∂e/∂g, e = x − x̂);
* the compiled loop against the numpy reference (σ and the packed D Σ_g Dᵀ to 1e-8);
* no [calibration]: the same bits as before (no D carried), and the robot file's table read and checked.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.core.estimators import consider, ekf
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.mechanics.model import consistent_state, phi, phi_q
from cdpr_cli.core.mechanics.robot import Calibration, Robot

FORMS = [Penalty(), UdwadiaKalaba(chi=500.0, phi=500.0), UdwadiaKalabaPhohomsiri(chi=500.0, phi=500.0)]


def _with_g(robot: Robot, g: np.ndarray) -> Robot:
    n = robot.n
    return robot.with_geometry(g[:3 * n].reshape(n, 3), g[3 * n:])


def _g(robot: Robot) -> np.ndarray:
    return np.concatenate([robot.exit_points.ravel(), robot.l0])


def _numeric(fun, g0: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(g0.size):
        e = np.zeros(g0.size)
        e[j] = h
        cols.append((fun(g0 + e) - fun(g0 - e)) / (2 * h))
    return np.column_stack(cols)


@pytest.fixture(scope="module")
def state(paper_robot):
    rng = np.random.default_rng(5)
    q, qd = consistent_state(paper_robot, np.array([0.8, 0.95, 0.9]), np.array([0.2, -0.1, 0.05]))
    q = q + rng.normal(0, 1e-3, q.shape)  # off the manifold: the terms that vanish on it are tested too
    qd = qd + rng.normal(0, 1e-2, qd.shape)
    return q, qd


def test_phi_g_matches_finite_differences(paper_robot, state):
    q, qd = state
    g0 = _g(paper_robot)
    num = _numeric(lambda g: phi(_with_g(paper_robot, g), q), g0)
    np.testing.assert_allclose(consider.phi_g(paper_robot, q), num, rtol=0, atol=1e-8)
    num_d = _numeric(lambda g: phi_q(_with_g(paper_robot, g), q) @ qd, g0)
    np.testing.assert_allclose(consider.phi_dot_g(paper_robot, qd), num_d, rtol=0, atol=1e-8)


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
def test_accel_g_is_the_stabilisation_pull_of_a_shifted_manifold(paper_robot, state, form):
    """∂q̈/∂g of the formulation's stiffness term: −M̄⁻¹αω²Φ_qᵀΦ (penalty), −φ² M^{−½}B⁺Φ (UK), Φ_q held."""
    q, _ = state
    r = paper_robot
    Pq = phi_q(r, q)
    w = 1.0 / np.sqrt(r.mass_diag)

    def pull(g):
        ph = phi(_with_g(r, g), q)
        if form.name == "penalty":
            Mbar = np.diag(r.mass_diag) + form.alpha * (Pq.T @ Pq)
            return -np.linalg.solve(Mbar, form.alpha * form.omega**2 * (Pq.T @ ph))
        return -(form.phi**2) * (w * (form.gen_inverse(Pq * w) @ ph))

    num = _numeric(pull, _g(r), h=1e-3)  # Φ is quadratic in g: central differences are exact but for round-off
    ana = consider.accel_g(r, form, q)
    np.testing.assert_allclose(ana, num, rtol=0, atol=1e-6 * np.abs(ana).max())


def _moving_log(robot: Robot, N: int = 400):
    """The simulator's plant under torques wobbling around a static balance, 500 Hz, angles with 1e-4 rad noise."""
    from test_ekf import holding

    from cdpr_cli.core.simulation.simulate import MotorFriction, Plant, motor_state

    dt = 2e-3
    p0 = np.array([0.8, 0.9, 0.95])
    t = np.arange(N) * dt
    tau = holding(robot, p0) + 0.03 * np.sin(2 * np.pi * np.outer(t, [1.0, 1.5, 2.0, 2.5]))
    P, V = Plant(robot, MotorFriction.of(robot, coulomb=False)).integrate(p0, np.zeros(3), tau[:-1], dt, 10)
    theta, _ = motor_state(robot, P, V)
    theta = theta + np.random.default_rng(3).normal(0, 1e-4, theta.shape)
    return t, theta, tau, p0


TIGHT = ekf.Tuning(q=ekf.Block4(1e-8, 1e-4, 1e-12, 1e-9), r=1e-8, p0=ekf.Block4(1e-4, 1e-2, 1e-6, 1e-4),
                   constraints=ekf.Constraints(1e-14, 1e-12), name="tight")


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
@pytest.mark.parametrize("constrained", [True, False], ids=["constraints", "none"])
def test_sensitivity_predicts_the_estimate_shift_of_a_geometry_change(paper_robot, form, constrained):
    """Filter the same log assuming the geometry g and g + δg: x̂(g + δg) − x̂(g) ≈ D δg (e = x − x̂ ≈ e₀ + D (g_true −
    g_assumed), so assuming δg more moves the error by −D δg and the estimate by +D δg)."""
    r = replace(paper_robot, calibration=Calibration(exit_point=1e-3, l0=1e-3))
    t, theta, tau, p0 = _moving_log(paper_robot)
    tun = TIGHT if constrained else replace(TIGHT, constraints=None)
    cfg = ekf.FilterConfig(formulation=form, tuning=tun, sensors=(0, 2))
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    res = ekf.run_filter(r, t, theta, tau, "torque", x0, cfg, record_cov=True)
    rng = np.random.default_rng(8)
    dg = rng.normal(0, 2e-5, 4 * r.n)  # small: the linearisation holds
    r2 = _with_g(r, _g(r) + dg)
    # the same initial position, θ of unobserved motors by inverse kinematics with the changed geometry
    res2 = ekf.run_filter(r2, t, theta, tau, "torque", ekf.initial_state(r2, p0, theta[0], cfg.sensors), cfg)
    D = _sensitivity(r, t, theta, tau, x0, cfg)
    shift = res2.x - res.x
    pred = D @ dg
    s = r.s
    for k in (len(t) // 2, len(t) - 1):
        # along the measured cables (the manifold's shift, which the consider model holds); the free arc across
        # them also moves through the cables' force directions, ∂(Φ_qᵀλ)/∂g, which it leaves out
        # (docs/tuning-and-consistency.md)
        d = res.x[k, s:s + 3] - r.exit_points[list(cfg.sensors)]
        u = d / np.linalg.norm(d, axis=1)[:, None]
        a, b = u @ shift[k, s:s + 3], u @ pred[k, s:s + 3]
        assert np.all(np.abs(a - b) <= 0.05 * np.abs(b).max()), (k, a, b)


def _sensitivity(r, t, theta, tau, x0, cfg):
    """D at every sample, from the numpy filter's own recursion (ekf.run_filter's steps)."""
    out = []
    x, P = x0.copy(), np.diag(cfg.tuning.p0.diag(r.n))
    D = consider.initial_sensitivity(r, x, cfg.sensors)
    if cfg.tuning.constraints is not None:
        x, P, D = ekf.constrain_step(r, cfg, x, P, D)
    out.append(D)
    obs = np.array(cfg.sensors)
    for k in range(1, len(t)):
        dt = t[k] - t[k - 1]
        D = ekf.predict_consider(r, cfg, x, D, tau[k - 1], dt)
        x, P = ekf.predict(r, cfg, x, P, tau[k - 1], dt)[:2]
        c = ekf.correct(r, cfg, x, P, theta[k, obs])
        x, P = c.x, c.P
        D = consider.correct_sensitivity(D, c.gain, r.s + 3 + obs)
        if cfg.tuning.constraints is not None:
            x, P, D = ekf.constrain_step(r, cfg, x, P, D)
        out.append(D)
    return np.array(out)


def test_no_calibration_changes_nothing(paper_robot):
    t, theta, tau, p0 = _moving_log(paper_robot, 200)
    cfg = ekf.FilterConfig(formulation=FORMS[1], tuning=TIGHT, sensors=(0, 2))
    x0 = ekf.initial_state(paper_robot, p0, theta[0], cfg.sensors)
    a = ekf.run_filter(paper_robot, t, theta, tau, "torque", x0, cfg, record_cov=True)
    zero = replace(paper_robot, calibration=Calibration(0.0, 0.0))
    b = ekf.run_filter(zero, t, theta, tau, "torque", x0, cfg, record_cov=True)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.sigma, b.sigma)
    assert a.cov_consider is None and b.cov_consider is None
    cal = replace(paper_robot, calibration=Calibration(1e-3, 1e-3))
    c = ekf.run_filter(cal, t, theta, tau, "torque", x0, cfg, record_cov=True)
    np.testing.assert_array_equal(a.x, c.x)  # Bierman: the gain is left alone, the estimate is the same bits
    np.testing.assert_array_equal(a.cov, c.cov)
    assert np.all(c.sigma >= a.sigma) and np.median(c.sigma[:, 7:10] / a.sigma[:, 7:10]) > 1.5


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
@pytest.mark.parametrize("constrained", [True, False], ids=["constraints", "none"])
def test_compiled_loop_carries_the_same_consider_covariance(paper_robot, form, constrained):
    """x, σ and D Σ_g Dᵀ within 1e-8 of the reference, or ten times its own spread under a one-ulp change of x0
    (as test_ekf_fast: the penalty's cond(M̄) ≈ 4.5e10 spreads the reference itself by ~2e-8)."""
    pytest.importorskip("numba")
    from cdpr_cli.core.estimators import ekf_fast

    r = replace(paper_robot, calibration=Calibration(1e-3, 2e-3))
    t, theta, tau, p0 = _moving_log(paper_robot, 300)
    theta[150, 0] = np.nan  # a masked angle: one measurement in that correction
    tun = TIGHT if constrained else replace(TIGHT, constraints=None)
    cfg = ekf.FilterConfig(formulation=form, tuning=tun, sensors=(0, 2))
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    ref = ekf.run_filter(r, t, theta, tau, "torque", x0, cfg, record_cov=True)
    fast = ekf_fast.run_filter_fast(r, t, theta, tau, "torque", x0, cfg, record_cov=True, chunk=70)
    ulp = x0 + np.spacing(x0) * np.where(np.arange(x0.size) % 2, 1.0, -1.0)
    spread = ekf.run_filter(r, t, theta, tau, "torque", ulp, cfg, record_cov=True)
    scale = np.abs(ref.cov_consider).max()

    def diffs(a):
        return (np.abs(a.x - ref.x).max(), np.abs(a.sigma / ref.sigma - 1.0).max(),
                np.abs(a.cov_consider - ref.cov_consider).max() / scale)

    for name, d, own in zip(("x", "sigma", "cov_consider"), diffs(fast), diffs(spread), strict=True):
        assert d <= max(1e-8, 10.0 * own), (name, d, own)
    diag = np.cumsum(np.r_[0, np.arange(14, 1, -1)])  # σ² = diag P + diag D Σ_g Dᵀ, P recorded alone (the smoother's)
    np.testing.assert_allclose(fast.sigma**2, fast.cov[:, diag] + fast.cov_consider[:, diag], rtol=1e-12)


def test_robot_file_calibration_table(tmp_path):
    from cdpr_cli.config import load_robot, robot_to_toml
    from cdpr_cli.errors import ConfigError

    base = tmp_path / "r.toml"
    src = Path(__file__).resolve().parents[1] / "sample_logs" / "robot_calibrated.toml"
    text = src.read_text()
    r = load_robot(src)
    assert r.calibration == Calibration(exit_point=0.001, l0=0.001)
    np.testing.assert_array_equal(r.geometry_sigma(), np.full(16, 1e-3))
    base.write_text(robot_to_toml(r))
    assert load_robot(base).calibration == r.calibration  # serialised with the robot (the simulator embeds it)
    base.write_text(text.replace("l0 = 0.001", "l0 = 1.0"))
    with pytest.raises(ConfigError, match="calibration"):
        load_robot(base)
    base.write_text(text.replace("l0 = 0.001", "l0m = 0.001"))
    with pytest.raises(ConfigError):
        load_robot(base)
    assert load_robot(src.parent / "robot.toml").geometry_sigma() is None
