"""The unscented Kalman filter and its RTS smoother on rigid platforms (issue 25 item 2, core): the time update against
a Monte Carlo of the step and against the EKF's at a small P; filter and smoother against the rigid simulator's truth
beside the EKF of the same formulation (tests/test_rigid_ekf.py's cases)."""

from __future__ import annotations

import numpy as np
import pytest
from test_rigid_ekf import _moving_planar_state, _run

from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.estimators import rigid_ukf as rukf
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri

FORMS = [UdwadiaKalaba(chi=250.0, phi=250.0), UdwadiaKalabaPhohomsiri(chi=250.0, phi=250.0),
         Penalty(xi=1.0, omega=250.0)]
TORQUE_COV = np.diag(np.full(4, 0.01**2))


def test_the_registry_chooses_the_rigid_estimator_by_algorithm():
    for name, kind in estimators.FILTERS.items():
        est = estimators.choose_rigid(kind, "auto")
        assert est.algorithm == kind.algorithm, name
        assert est.predictor is (rukf.predict if kind.algorithm == "ukf" else rekf.predict), name
    with pytest.raises(ValueError, match="no compiled kernels"):
        estimators.choose_rigid(estimators.filter_kind("ukf-uk"), "compiled")


@pytest.mark.parametrize("form", FORMS)
def test_the_batched_propagation_is_each_states_step_and_the_ekfs_torque_gain(form):
    """The sigma points' one batched call: each row the single-state step, and Γ the EKF's ∂x_{k+1}/∂τ."""
    robot, x, tau, dt = _moving_planar_state()
    X = x + np.random.default_rng(3).normal(scale=1e-3, size=(5, x.size))
    Y, G = rukf.propagate(robot, form, X, tau, dt)
    for Xi, Yi in zip(X, Y, strict=True):
        np.testing.assert_allclose(Yi, rekf.transition(robot, form, Xi, tau, dt)[0], rtol=1e-13, atol=1e-14)
    G_ekf = rekf.linearised_step(robot, form, X[0], tau, dt)[2]
    np.testing.assert_allclose(G, G_ekf, rtol=1e-12, atol=1e-12 * np.abs(G_ekf).max())


@pytest.mark.parametrize("form", FORMS)
def test_at_a_small_covariance_the_unscented_update_is_the_ekfs(form):
    """σ of 1 µm (10 µm/s): the step is linear over the sigma points' spread, so P⁻ and Cov(x⁻, x) are the EKF's
    A P Aᵀ + Q and A P to the Jacobian's forward-difference error (measured 2e-9 and 2e-8 relative), and x⁻ is f(x)
    but for the curvature's shift of the mean, quadratic in σ (measured 1.1e-9 here, 1.1e-5 at σ of 0.1 mm)."""
    robot, x, tau, dt = _moving_planar_state()
    s = robot.s
    P = np.diag(np.r_[np.full(s, 1e-10), np.full(s, 1e-12)])
    e = rekf.predict(robot, form, x, P, tau, dt, TORQUE_COV)
    u = rukf.predict(robot, form, x, P, tau, dt, TORQUE_COV)
    np.testing.assert_allclose(u.x, e.x, rtol=0, atol=1e-8)
    assert np.linalg.norm(u.P - e.P) <= 1e-6 * np.linalg.norm(e.P), np.linalg.norm(u.P - e.P) / np.linalg.norm(e.P)
    C = e.cross_covariance(P)
    assert np.linalg.norm(u.cross - C) <= 1e-6 * np.linalg.norm(C)


@pytest.mark.parametrize("form", FORMS[::2])
def test_the_unscented_mean_is_the_monte_carlo_mean_where_the_ekfs_is_not(form):
    """σ of 3 cm and 0.03 rad (0.3 m/s) on the moving platform: the step's curvature shifts the mean of x_{k+1}. The
    unscented mean is the mean of 20 000 states pushed through the step to within 4 of its standard errors on every
    coordinate (measured ≤ 0.4); the EKF's x⁻ = f(x) is off by more (measured 8.6 on the worst coordinate)."""
    robot, x, tau, dt = _moving_planar_state()
    s = robot.s
    sig = np.r_[np.full(s, 0.3), np.full(s, 0.03)]
    samples = x + np.random.default_rng(1).standard_normal((20_000, x.size)) * sig
    Y = rekf.transition(robot, form, samples, tau, dt)[0]
    se = Y.std(axis=0) / np.sqrt(Y.shape[0])
    P = np.diag(sig**2)
    u = rukf.predict(robot, form, x, P, tau, dt, TORQUE_COV)
    e = rekf.predict(robot, form, x, P, tau, dt, TORQUE_COV)
    z_u, z_e = np.abs(u.x - Y.mean(axis=0)) / se, np.abs(e.x - Y.mean(axis=0)) / se
    assert z_u.max() <= 4.0, z_u
    assert z_e.max() >= 6.0, z_e


def _check_against_ekf(kind: str, form: str, duration: float, samples: int | None = None) -> None:
    """The UKF beside the EKF of the same formulation on the same log: RMS ≤ 1.05× the EKF's on every axis, filter and
    smoother; the pose's σ covering 0.7-0.999 of the errors, the twist's ≥ 0.7; the pose blocks' mean NEES within
    0.5-1.5 of its dof, the twist's at most 1.5 of it (the twist's σ is conservative, the EKF's as much: every mean NEES
    within 5 % of the EKF's); the smoother better than the filter on every axis, no smoothed variance negative."""
    robot, ekf_out = _run(kind, form, duration, samples)
    _, out = _run(kind, form, duration, samples, algorithm="ukf")
    rms, cov, d, r = out["filter"]
    srms, scov, _, _ = out["smoother"]
    assert np.all(rms <= 1.05 * ekf_out["filter"][0]), (rms, ekf_out["filter"][0])
    assert np.all(srms <= 1.05 * ekf_out["smoother"][0]), (srms, ekf_out["smoother"][0])
    assert np.all((cov[:d + r] >= 0.7) & (cov[:d + r] <= 0.999)), cov
    assert np.all(cov[d + r:] >= 0.7) and np.all(scov >= 0.7), (cov, scov)
    assert np.all(srms < rms), (srms, rms)
    dof = {"position": d, "orientation": r, "velocity": d, "angular_velocity": r}
    for name in ("filter_nees", "smoother_nees"):
        for b, v in out[name].items():
            lo = 0.5 * dof[b] if b in ("position", "orientation") else 0.0
            assert lo <= v <= 1.5 * dof[b], (name, b, v)
            assert abs(v - ekf_out[name][b]) <= 0.05 * ekf_out[name][b], (name, b, v, ekf_out[name][b])
    assert out["smoothed_min_variance"] >= 0.0


@pytest.mark.parametrize("form", ["uk", "ukp", "p"])
def test_planar_ukf_matches_the_ekf_against_the_truth(form):
    """The planar cases of tests/test_rigid_ekf.py (a line with a 15° turn, 500 Hz), every formulation."""
    _check_against_ekf("planar", form, 1.0)


def test_spatial_ukf_matches_the_ekf_against_the_truth():
    """The spatial case of tests/test_rigid_ekf.py (the 8-cable frame, a tilted circle), UKF-UK, its first 200
    samples."""
    _check_against_ekf("spatial", "uk", 1.5, samples=200)
