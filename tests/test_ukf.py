"""The unscented filter (core/estimators/ukf.py): its transform against closed forms, its prediction against the EKF's
exact
Jacobian, and UKF-P/UK/UKP against the simulator's truth on the sample line log (issue 29: RMS ≤ 1.05× the EKF of
the same formulation, 2σ coverage per axis in [0.7, 0.999])."""

from __future__ import annotations

from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.core.estimators import ekf, ukf
from cdpr_cli.core.estimators.ekf import Block4, FilterConfig, Tuning
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.jobs.estimate import EstimateConfig, run

LINE = str(Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.mcap")
AXES = "xyz"


def _spd(rng: np.random.Generator, L: int) -> np.ndarray:
    A = rng.normal(size=(L, L))
    return A @ A.T + L * np.eye(L)


@pytest.mark.parametrize("alpha", [1e-3, 0.5, 1.0])
def test_sigma_points_reproduce_mean_and_covariance(alpha):
    rng = np.random.default_rng(1)
    L = 6
    x, P = rng.normal(size=L), _spd(rng, L)
    sp = ukf.SigmaPoints(alpha=alpha)
    X = sp.points(x, P)
    wm, wc = sp.weights(L)
    assert X.shape == (2 * L + 1, L)
    assert wm.sum() == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(wm @ X, x, atol=1e-9 / alpha**2)
    # Σ W_c,i (χ_i − x)(χ_i − x)ᵀ = P: the centre point adds nothing, the others add (L + λ)P / (L + λ)
    np.testing.assert_allclose(((X - x).T * wc) @ (X - x), P, rtol=1e-10)


def test_unscented_transform_of_a_linear_map_is_exact():
    rng = np.random.default_rng(2)
    L, m = 5, 3
    x, P = rng.normal(size=L), _spd(rng, L)
    A, b = rng.normal(size=(m, L)), rng.normal(size=m)
    sp = ukf.SigmaPoints(alpha=0.3, kappa=1.0)
    X = sp.points(x, P)
    y, Py, C = ukf.unscented_transform(X @ A.T + b, X, x, sp)
    np.testing.assert_allclose(y, A @ x + b, rtol=1e-10)
    np.testing.assert_allclose(Py, A @ P @ A.T, rtol=1e-10)
    np.testing.assert_allclose(C, A @ P, rtol=1e-10)  # Cov(y, x)


def test_matrix_sqrt_of_a_semidefinite_covariance():
    rng = np.random.default_rng(3)
    B = rng.normal(size=(6, 4))
    P = B @ B.T  # rank 4 of 6: Cholesky fails, the eigenpairs do not
    S = ukf.matrix_sqrt(P)
    np.testing.assert_allclose(S @ S.T, P, atol=1e-12 * np.abs(P).max())


@pytest.mark.parametrize("disturbed", [False, True], ids=["state", "with-disturbance"])
@pytest.mark.parametrize("form", [Penalty(omega=100.0), UdwadiaKalaba(), UdwadiaKalabaPhohomsiri()],
                         ids=lambda f: f.name)
def test_prediction_of_a_small_covariance_is_the_exact_jacobians(paper_robot, form, disturbed):
    """For a P small against the model's curvature the unscented prediction is the linearised one: the mean the
    transition of the mean, P⁻ = A P Aᵀ + Q and Cov(x⁻, x) = A P with A the exact Jacobian (ekf, ``exact``); with
    disturbance torques in the state too (issue 26)."""
    from conftest import random_consistent_state

    rng = np.random.default_rng(4)
    q, qd = random_consistent_state(paper_robot, rng)
    x = np.concatenate([qd, q] + ([rng.normal(size=paper_robot.n) * 0.05] if disturbed else []))
    P = np.diag(np.full(x.size, 1e-16))  # the second-order terms ½ tr(∂²f P) below the tolerances
    dist = ekf.Disturbance(sigma=(1e-7,) * paper_robot.n, tau_c=0.05) if disturbed else None
    tuning = Tuning(q=Block4(0.0, 0.0, 0.0, 0.0), r=1e-8, p0=Block4(1, 1, 1, 1), disturbance=dist)
    cfg = FilterConfig(formulation=form, tuning=tuning, sensors=(0, 1, 2), jacobian="exact")
    tau = np.full(paper_robot.n, -0.3)
    u = ukf.predict(paper_robot, cfg, x, P, tau, 1e-3)
    e = ekf.predict(paper_robot, cfg, x, P, tau, 1e-3)
    np.testing.assert_allclose(u.x, e.x, rtol=1e-9, atol=1e-12)
    # (the exact Jacobian's central differences carry ~1e-4 of its largest entry, dt φ², into the small ones)
    np.testing.assert_allclose(u.P, e.P, rtol=1e-3, atol=1e-3 * np.abs(e.P).max())
    np.testing.assert_allclose(u.cross_covariance(P), e.cross_covariance(P), rtol=1e-3,
                               atol=1e-3 * np.abs(e.A @ P).max())
    assert np.abs(u.cross_covariance(P) - (e.A @ P).T).max() > 0.1 * np.abs(e.A @ P).max()  # not its transpose


@cache
def _metrics(flt: str, smoother: str = "none", engine: str = "auto") -> dict:
    return run(EstimateConfig(log=LINE, filter=flt, sensors=(1, 2, 3), smoother=smoother, engine=engine)).metrics


def _rms_ratios(u: dict, e: dict) -> dict[str, float]:
    return {f"{key[0]}{ax}": u[key]["rms"][ax] / e[key]["rms"][ax]
            for key in ("position_error", "velocity_error") for ax in AXES}


@pytest.mark.parametrize(("ukf_name", "ekf_name", "smoother"),
                         [("ukf-uk", "ekf-uk", "rts"), ("ukf-p", "ekf-p", "none")])
def test_ukf_on_the_line_log_is_as_accurate_and_honest_as_the_ekf(ukf_name, ekf_name, smoother):
    u, e = _metrics(ukf_name, smoother), _metrics(ekf_name, smoother)
    assert u["filter"] == ukf_name and u["timing"]["engine"] == "numpy"
    ratios = _rms_ratios(u, e)
    assert max(ratios.values()) <= 1.05, ratios
    for kind in ("position", "velocity"):
        cov = u["consistency"][kind]["coverage_2sigma"]
        assert all(0.7 <= cov[ax] <= 0.999 for ax in AXES), (kind, cov)
    # the NIS of the sensors tuning's repeated readings sits below χ²'s mean, as the EKF's (test_sensors_acceptance)
    assert u["nis"]["mean"] == pytest.approx(e["nis"]["mean"], rel=0.1)


def test_unscented_smoother_improves_on_its_filter_and_stays_honest():
    m = _metrics("ukf-uk", "rts")
    s = m["smoothed"]
    for key in ("position_error", "velocity_error"):
        assert all(s[key]["rms"][ax] < m[key]["rms"][ax] for ax in AXES), (key, s[key]["rms"], m[key]["rms"])
    cov = s["consistency"]["position"]["coverage_2sigma"]
    assert all(0.7 <= cov[ax] <= 0.999 for ax in AXES), cov
    # the velocity at the samples' times: y 1.0 (σ 1.31 × the RMS error, as the EKF's: test_sensors_acceptance)
    v = s["consistency"]["velocity"]
    assert all(v["coverage_2sigma"][ax] >= 0.9 and v["sigma_over_rms"][ax] <= 1.5 for ax in AXES), v


def test_ukf_ukp_is_ukf_uk(paper_robot):
    """N Bᵀ = B⁺ (ERRATA 6): the two formulations' unscented filters agree to round-off, as their EKFs do."""
    from cdpr_cli.core.estimators.registry import FilterInputs, UkfNumpy
    from cdpr_cli.jobs.prepare import prepare

    prep = prepare(EstimateConfig(log=LINE, filter="ukf-uk", sensors=(1, 2, 3)))
    inp = prep.inputs()
    short = replace(inp, t=inp.t[:300], theta=inp.theta[:300], effort=inp.effort[:300])
    a = UkfNumpy().run(short, record_cov=True)
    ukp = replace(prep.fcfg, formulation=UdwadiaKalabaPhohomsiri(**prep.params))
    b = UkfNumpy().run(FilterInputs(*short.args()[:-1], ukp), record_cov=True)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(b.sigma, a.sigma, rtol=1e-6, atol=1e-12)


def test_tune_fits_the_ukf_as_it_fits_the_ekf(tmp_path):
    """`cdpr tune` on an unscented filter: on a log of white resolver noise the fitted R scale is the EKF's (whose
    fit test_tune holds to the truth), within their standard errors."""
    import math

    from click.testing import CliRunner

    from cdpr_cli.cli import cli
    from cdpr_cli.jobs import tune

    log = tmp_path / "white.mcap"
    res = CliRunner().invoke(cli, ["simulate", "--trajectory", "line", "--sensor", "resolver", "--resolver-bits", "24",
                                   "--resolver-noise", "1e-4", "--no-friction", "--seed", "5", "--rate", "100",
                                   "-q", "-o", str(log)], catch_exceptions=False)
    assert res.exit_code == 0, res.output  # 301 samples: the numpy UKF's 2s + 1 transitions a step stay cheap
    # the log has no friction: R alone is fitted, on the state without disturbance torques (which would follow
    # what R is fitted to, test_tune's fits them together)
    sensors = (Path(__file__).resolve().parents[1] / "cdpr_cli" / "tunings" / "sensors.toml").read_text()
    tuning = tmp_path / "no-disturbance.toml"
    tuning.write_text(sensors.replace("disturbance_fraction = 1.0", "disturbance_fraction = 0.0"))
    fits = {}
    for name in ("ukf-p", "ekf-p"):
        est = EstimateConfig(log=str(log), filter=name, sensors=(1, 2, 3), tuning=str(tuning))
        r = tune.run(tune.TuneConfig(logs=(str(log),), out=str(tmp_path / f"{name}.toml"), estimate=est,
                                     fit=("r_scale",)))
        se = dict(zip(r.fit.names, r.fit.log_se, strict=True))["r_scale"]
        fits[name] = (math.log(r.fit.as_dict()["r_scale"]), se)
        assert r.fit.converged and f"filter {name}" in (tmp_path / f"{name}.toml").read_text()
    (u, su), (e, se) = fits["ukf-p"], fits["ekf-p"]
    assert abs(u - e) <= math.hypot(su, se), fits


def test_a_tuning_that_puts_sigma_points_off_the_robot_is_refused(tmp_path):
    """The paper tuning's Q = 0.1 and P0 = 0.2 (σ 0.45 m): the UKF ran to 1 m RMS with exit 0 before this check;
    the EKF, whose eq 35 Jacobian ignores the curvature, is unaffected and still runs it."""
    from click.testing import CliRunner

    from cdpr_cli.cli import cli

    res = CliRunner().invoke(cli, ["estimate", LINE, "--sensors", "1,2,3", "--filter", "ukf-uk", "--tuning", "paper",
                                   "-o", str(tmp_path / "out")])
    assert res.exit_code == 2 and not (tmp_path / "out").exists()
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "--tuning" in lines[0] and "sigma points" in lines[0], res.output
