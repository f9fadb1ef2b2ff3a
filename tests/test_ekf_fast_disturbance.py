"""The compiled filter and smoother with disturbance torques as states (ekf.Disturbance) against the numpy reference.

The log: the simulator's plant with the robot's Coulomb friction and cogging under torques wobbling around a static
balance, the logged torque of motor 1 biased by 50 mN m (what d has to find), a 40 ms hole (a gap, sub-stepped by
both engines) and a masked angle. The filter compensates the stated Coulomb friction and pulls its state onto the
constraints; the start is consistent with the angles (sample 0 exact), so both engines are reproducible to
round-off (test_smoother explains why a start off the manifold is not). Held to 1e-8: x (absolute: m, rad, N m),
σ (relative), the packed P (of its largest entry), the smoothed x and σ.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("numba")

from test_ekf import holding  # noqa: E402

from cdpr_cli.core.estimators import ekf, ekf_fast  # noqa: E402
from cdpr_cli.core.estimators.ekf import Block4, Constraints, Disturbance, FilterConfig, Tuning  # noqa: E402
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri  # noqa: E402
from cdpr_cli.core.mechanics.robot import Calibration  # noqa: E402
from cdpr_cli.core.simulation.simulate import MotorFriction, Plant, motor_state  # noqa: E402

FORMS = [Penalty(), UdwadiaKalaba(chi=500, phi=500), UdwadiaKalabaPhohomsiri(chi=500, phi=500)]
SENSORS = (0, 1, 2)
BIAS = 0.05  # N m on motor 1's logged torque
TUNING = Tuning(q=Block4(7e-9, 6e-6, 2e-15, 1.4e-12), r=1e-8, p0=Block4(1e-4, 1e-1, 2.5e-5, 1e-2),
                name="disturbance", constraints=Constraints(1e-14, 1e-12),
                disturbance=Disturbance(sigma=(0.08, 0.05, 0.05, 0.03), tau_c=0.4))


@pytest.fixture(scope="module")
def log(paper_robot):
    r = paper_robot
    dt, N = 1e-3, 260
    p0 = np.array([0.8, 0.9, 0.95])
    t = np.arange(N) * dt
    tau = holding(r, p0) + 0.03 * np.sin(2 * np.pi * np.outer(t, [2.0, 3.0, 4.0, 5.0]))
    P, V = Plant(r, MotorFriction.of(r)).integrate(p0, np.zeros(3), tau[:-1], dt, 10)
    theta, _ = motor_state(r, P, V)
    theta[1:] += np.random.default_rng(5).normal(0, 1e-4, theta[1:].shape)
    theta[200, 1] = np.nan
    effort = tau + np.r_[BIAS, 0.0, 0.0, 0.0]
    keep = np.r_[0:100, 140:N]
    return t[keep], theta[keep], effort[keep], p0


def _cfg(form, jac, fric="coulomb", tuning=TUNING):
    return FilterConfig(formulation=form, tuning=tuning, sensors=SENSORS, jacobian=jac, friction_comp=fric)


def _agree(fast, ref):
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.sigma, ref.sigma, rtol=1e-8, atol=0)
    np.testing.assert_allclose(fast.tension, ref.tension, rtol=1e-8, atol=0)
    np.testing.assert_allclose(fast.tension_sigma, ref.tension_sigma, rtol=1e-8, atol=0)  # d's columns: J_τ
    np.testing.assert_allclose(fast.nis, ref.nis, rtol=1e-8, atol=0)
    np.testing.assert_array_equal(fast.n_obs, ref.n_obs)
    np.testing.assert_array_equal(fast.gaps, ref.gaps)


@pytest.mark.parametrize("smooth", [False, True], ids=["filter", "smoother"])
@pytest.mark.parametrize("jac", ["paper", "stiffness"])
@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
def test_disturbance_states_numpy_equals_compiled(paper_robot, log, form, jac, smooth):
    r = paper_robot
    t, theta, effort, p0 = log
    cfg = _cfg(form, jac)
    assert ekf_fast.supports(cfg)
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    ref = ekf.run_filter(r, t, theta, effort, "torque", x0, cfg, record_cov=smooth)
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg, record_cov=smooth, chunk=97)
    ns = 2 * r.s + r.n
    assert fast.x.shape == (t.size, ns) and ref.gaps.sum() == 1
    _agree(fast, ref)
    # the disturbance is not idle: motor 1's logged bias is found (d ≈ −bias), far beyond the tolerance
    assert -1.5 * BIAS < ref.disturbance[-1, 0] < -0.5 * BIAS
    if not smooth:
        return
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=1e-8 * np.abs(ref.cov).max())
    sm_ref = ekf.rts_smooth(r, t, effort, "torque", cfg, ref)
    sm_fast = ekf_fast.rts_smooth_fast(r, t, effort, "torque", cfg, fast, chunk=61)
    np.testing.assert_allclose(sm_fast.x_smooth, sm_ref.x_smooth, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sm_fast.sigma_smooth, sm_ref.sigma_smooth, rtol=1e-8, atol=0)
    # the smoother sees the bias from the start: d's σ shrinks backwards from the filter's
    assert sm_ref.sigma_smooth[1, 2 * r.s] < 0.5 * ref.sigma[1, 2 * r.s]


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
def test_exact_jacobian_with_disturbance_agrees_to_the_references_own_spread(paper_robot, log, form):
    """jacobian="exact" differences the augmented transition over all 2s + n entries: its central differences
    (h = 1e-7) amplify round-off, so the engines agree to ten times the reference's own spread under a one-ulp
    change of x0 (as test_ekf_fast), here ~1e-7."""
    r = paper_robot
    (t, theta, effort), p0 = (a[:110] for a in log[:3]), log[3]  # across the gap
    cfg = _cfg(form, "exact")
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    ref = ekf.run_filter(r, t, theta, effort, "torque", x0, cfg)
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg)
    ulp = ekf.run_filter(r, t, theta, effort, "torque", x0 + np.spacing(x0) * np.where(np.arange(x0.size) % 2, 1, -1),
                         cfg)
    for name in ("x", "sigma"):
        a, b, c = getattr(fast, name), getattr(ref, name), getattr(ulp, name)
        scale = 1.0 if name == "x" else np.abs(b)
        d, own = np.max(np.abs(a - b) / scale), np.max(np.abs(c - b) / scale)
        assert d <= max(1e-8, 10.0 * own), (name, d, own)
    assert ref.gaps.sum() == 1 and fast.x.shape[1] == 2 * r.s + r.n


def test_consider_covariance_with_disturbance_numpy_equals_compiled(paper_robot, log):
    """A stated geometry uncertainty (core.estimators.consider) with the disturbance states: the sensitivity D has a row
    per
    disturbance torque, propagated by the augmented A; x, σ (P + D Σ_g Dᵀ) and D Σ_g Dᵀ to 1e-8."""
    r = replace(paper_robot, calibration=Calibration(1e-3, 2e-3))
    t, theta, effort, p0 = log
    cfg = _cfg(UdwadiaKalaba(chi=500, phi=500), "paper")
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    ref = ekf.run_filter(r, t, theta, effort, "torque", x0, cfg, record_cov=True)
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg, record_cov=True, chunk=70)
    _agree(fast, ref)
    cc = np.abs(ref.cov_consider).max()
    np.testing.assert_allclose(fast.cov_consider, ref.cov_consider, rtol=0, atol=1e-8 * cc)
    ns = 2 * r.s + r.n
    diag = np.cumsum(np.r_[0, np.arange(ns, 1, -1)])  # the packed diagonal
    d_rows = diag[2 * r.s:]
    assert np.max(ref.cov_consider[:, d_rows]) > 1e-6 * np.max(ref.cov[:, d_rows])  # D's d rows are not idle


def test_one_build_serves_both_states(paper_robot, log):
    """The disturbance changes array lengths, not types: run_chunk and smooth_chunk keep one specialisation each
    (a second would be a second numba build of every run)."""
    r = paper_robot
    (t, theta, effort), p0 = (a[:30] for a in log[:3]), log[3]
    K = ekf_fast.kernels()
    for tuning in (TUNING, replace(TUNING, disturbance=None)):
        cfg = _cfg(Penalty(), "paper", tuning=tuning)
        x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
        res = ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg, record_cov=True)
        ekf_fast.rts_smooth_fast(r, t, effort, "torque", cfg, res)
        assert res.x.shape[1] == 2 * r.s + (r.n if tuning.disturbance else 0)
    assert len(K.run_chunk.signatures) == 1 and len(K.smooth_chunk.signatures) == 1
