"""Unknown torques as states (issue 26, core/estimators/ekf.Disturbance): the Gauss–Markov discretisation and the
transition
Jacobian against closed forms and differences (the unscented prediction's: tests/test_ukf.py); a torque bias the
robot file misses recovered by the EKF and the smoother, with its σ; the sensors tuning's default prior and where it
is not carried."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest

import cdpr
from cdpr_cli.config import load_robot
from cdpr_cli.core.estimators import ekf
from cdpr_cli.core.estimators.ekf import Disturbance
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.mechanics.model import inverse_kinematics
from cdpr_cli.ingest import read_log
from cdpr_cli.jobs.estimate_config import EstimateConfig
from cdpr_cli.jobs.prepare import prepare

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LINE, CIRCLE, ROBOT = (str(SAMPLES / f) for f in ("line_encoder.mcap", "circle_resolver.mcap", "robot.toml"))
RING8 = Path(__file__).resolve().parent / "data" / "robots" / "ring8.toml"
BIAS = 0.05  # N m on motor 2 that the logged effort does not show
FORMS = [Penalty(), UdwadiaKalaba(chi=500.0, phi=500.0), UdwadiaKalabaPhohomsiri(chi=500.0, phi=500.0)]


def test_the_discretisation_keeps_the_stationary_variance():
    d = Disturbance(sigma=(0.1, 0.3), tau_c=0.2)
    for h in (1e-4, 2e-3, 0.5, 5.0):
        phi = np.exp(-h / 0.2)
        assert d.decay(h) == pytest.approx(phi, rel=1e-15)
        # Var d_k+1 = φ² σ² + q = σ²: the exact discretisation of ḋ = −d/τ + w, E[w²] = 2σ²/τ
        np.testing.assert_allclose(phi**2 * d.variance() + d.q_diag(h), d.variance(), rtol=1e-12)


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
def test_the_transition_jacobian_of_the_disturbance_is_its_derivative(paper_robot, form):
    robot = paper_robot
    s, n = robot.s, robot.n
    p = robot.exit_points.mean(axis=0) - np.array([0.1, -0.05, 0.6])
    rng = np.random.default_rng(4)
    x = np.concatenate([np.r_[0.1, -0.2, 0.05], rng.normal(size=n) * 0.5, p, inverse_kinematics(robot, p)[1],
                        rng.normal(size=n) * 0.1])
    dist = Disturbance(sigma=(0.1,) * n, tau_c=0.5)
    tau, dt = np.full(n, 0.3), 1e-3
    x1, dyn = ekf.transition(robot, form, x, tau, dt, dist)
    # the disturbance is a torque: the step under τ + d equals the plain step under τ + d
    plain, _ = ekf.transition(robot, form, x[:2 * s], tau + x[2 * s:], dt)
    np.testing.assert_array_equal(x1[:2 * s], plain)
    np.testing.assert_allclose(x1[2 * s:], np.exp(-dt / 0.5) * x[2 * s:], rtol=1e-15)
    A = ekf.transition_jacobian(robot, form, x, tau, dt, dyn.A_vv, "paper", dist)
    exact = ekf.transition_jacobian(robot, form, x, tau, dt, dyn.A_vv, "exact", dist)
    scale = np.max(np.abs(exact[:, 2 * s:]))
    np.testing.assert_allclose(A[:, 2 * s:], exact[:, 2 * s:], atol=1e-7 * scale)  # Δt ∂q̈/∂τ, analytic
    np.testing.assert_allclose(A[2 * s:, 2 * s:], np.exp(-dt / 0.5) * np.eye(n), rtol=1e-15)
    assert not np.any(A[2 * s:, :2 * s])  # the mechanical state does not drive d


@cache
def _biased_run(seconds: float = 1.0):
    """EKF-UK on the line log, all four motors, the logged current of motor 2 lowered by BIAS/k_t (the
    true torque is BIAS above what the filter is told), a disturbance of 0.1 N m correlated over 0.5 s."""
    log = read_log(LINE)
    robot = load_robot(ROBOT)
    effort = np.array(log.effort)
    effort[:, 1] -= BIAS / robot.torque_constant[1]
    log = replace(log, effort=effort)
    prep = prepare(EstimateConfig(log=LINE, robot=ROBOT, filter="ekf-uk", sensors=(1, 2, 3, 4), engine="numpy"),
                   log=log)
    fc = prep.fcfg
    fc = replace(fc, tuning=replace(fc.tuning, disturbance=Disturbance(sigma=(0.1,) * 4, tau_c=0.5)))
    N = int(np.searchsorted(prep.log.t, seconds))
    robot, t, effort = prep.model_robot, prep.log.t[:N], prep.log.effort[:N]
    res = ekf.run_filter(robot, t, prep.theta[:N], effort, prep.log.effort_kind, prep.x0, fc, record_cov=True)
    res = ekf.rts_smooth(robot, t, effort, prep.log.effort_kind, fc, res)
    return prep, res


def test_a_torque_the_robot_file_misses_is_estimated():
    prep, res = _biased_run()
    s = prep.robot.s
    assert res.x.shape[1] == 2 * s + 4 and res.disturbance is not None
    truth = np.array([0.0, BIAS, 0.0, 0.0])
    late = res.t >= res.t[-1] / 2
    d, sig = res.disturbance[late], res.sigma[late, 2 * s:]
    # torques r_i w_i along an internal tension mode w (Σ w_i u_i = 0) change no acceleration: with four cables and
    # three degrees of freedom that one combination is not observable, the rest is the bias
    mode = _internal_mode(prep.robot, res.p[late].mean(axis=0))
    err = d.mean(axis=0) - truth
    np.testing.assert_allclose(err - (err @ mode) * mode, 0.0, atol=0.1 * BIAS)
    inside = np.mean(np.abs(d - truth) <= 2 * sig, axis=0)
    assert np.all((inside >= 0.7) & (inside <= 1.0)), inside
    assert np.all(sig < 0.1)  # learnt from the angles: below the prior's 0.1 N m


def _internal_mode(robot, p: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """The unit motor-torque direction r ∘ w of the cables' internal tension mode w at p (null space of Uᵀ)."""
    u = (robot.exit_points - p) / np.linalg.norm(robot.exit_points - p, axis=1)[:, None]
    w = np.linalg.svd(u.T)[2][-1]
    mode = robot.winch_radius * w
    return mode / np.linalg.norm(mode)


def test_the_smoother_carries_the_disturbance():
    prep, res = _biased_run()
    s = prep.robot.s
    truth = np.array([0.0, BIAS, 0.0, 0.0])
    late = res.t >= res.t[-1] / 2
    filt = np.abs(res.disturbance[late] - truth)
    smooth = np.abs(res.x_smooth[late, 2 * s:] - truth)
    assert smooth.mean() <= filt.mean()
    assert np.all(res.sigma_smooth[:, 2 * s:] <= res.sigma[:, 2 * s:] * (1 + 1e-9))
    inside = np.mean(smooth <= 2 * res.sigma_smooth[late, 2 * s:], axis=0)
    assert np.all((inside >= 0.7) & (inside <= 1.0)), inside


def _prepared(log: str, sensors: tuple[int, ...], comp: str, tuning: str = "sensors"):
    return prepare(EstimateConfig(log=log, robot=ROBOT, filter="ekf-uk", sensors=sensors, friction_comp=comp,
                                  tuning=tuning, engine="numpy"))


@pytest.mark.parametrize("comp", ["none", "coulomb"])
def test_the_default_prior_is_the_robot_files_coulomb_level(comp):
    robot = load_robot(ROBOT)
    dist = _prepared(CIRCLE, (1, 2, 3, 4), comp).fcfg.disturbance
    assert dist is not None and dist.tau_c == 0.1
    np.testing.assert_allclose(dist.sigma, robot.coulomb_friction, rtol=1e-15)


def test_where_the_default_prior_is_not_carried(tmp_path):
    # the paper's {1,3}: the two cables leave a direction free, along which an unknown torque is not told from motion
    prep = _prepared(CIRCLE, (1, 3), "coulomb")
    assert prep.fcfg.disturbance is None
    assert any("motors {1,3} do not fix the position kinematically" in n for n in prep.fcfg.tuning.notes)
    # a 600 count/rev encoder: 0.38 mm of cable a step
    prep = _prepared(LINE, (1, 2, 3, 4), "coulomb")
    assert prep.fcfg.disturbance is None
    assert any("the angles resolve 0.377 mm of cable" in n for n in prep.fcfg.tuning.notes)
    # a stated disturbance torque is carried on any sensor
    text = (Path(cdpr.__file__).parents[1] / "cdpr_cli" / "tunings" / "sensors.toml").read_text()
    (tmp_path / "t.toml").write_text(text.replace("disturbance_fraction = 1.0", "disturbance_torque = 0.02"))
    dist = _prepared(LINE, (1, 2, 3, 4), "none", str(tmp_path / "t.toml")).fcfg.disturbance
    assert dist is not None and dist.sigma == (0.02,) * 4


def test_the_estimate_writes_the_disturbance(tmp_path):
    log = read_log(CIRCLE)
    k = int(np.searchsorted(log.t, 0.6))
    short = replace(log, t=log.t[:k], theta=log.theta[:k], effort=log.effort[:k],
                    truth=replace(log.truth, **{f: getattr(log.truth, f)[:k] for f in log.truth.present}))
    est = cdpr.estimate(short, robot=ROBOT, filter="ekf-uk", sensors=(1, 2, 3, 4), friction_comp="coulomb",
                        smoother="rts")
    for i in range(1, 5):
        for col in (f"disturbance_{i}", f"sigma_disturbance_{i}", f"smoothed_disturbance_{i}",
                    f"ref_disturbance_{i}"):
            assert np.all(np.isfinite(est.table[col])), col
    assert est.table["sigma_disturbance_1"].iloc[0] == pytest.approx(0.18, rel=1e-12)  # the prior's 1σ
    assert json.dumps(est.metrics)  # strict JSON


@pytest.fixture(scope="module")
def ring8(tmp_path_factory):
    """The 8-cable suspended robot on a 5 s circle with friction and cogging, 16-bit resolvers, all motors (a shorter
    one ends at rest too soon: the truth's Coulomb friction then holds the motors as a damper of F_C/ε, which a torque
    correlated over 0.1 s does not describe, and velocity NEES rises there)."""
    from cdpr_cli.jobs import simulate as simulate_job
    from cdpr_cli.jobs.simulate import SimulateConfig

    tmp = tmp_path_factory.mktemp("ring8")
    robot = RING8
    simulate_job.run(SimulateConfig(output=str(tmp / "circle.mcap"), robot=str(robot), trajectory="circle",
                                    sensor="resolver", rate=500.0, duration=5.0, seed=5))
    log = read_log(tmp / "circle.mcap")

    @cache
    def run(tuning: str = "sensors") -> dict:
        return cdpr.estimate(log, robot=robot, filter="ekf-uk", sensors=tuple(range(1, 9)), tuning=tuning,
                             smoother="rts").metrics

    return run, tmp


def test_an_eight_cable_robot_with_friction_gets_honest_sigma(ring8):
    run, _ = ring8
    m = run()
    assert any(n.startswith("disturbance torques as states") for n in m["tuning_notes"])
    for kind in ("position", "velocity"):
        c = m["consistency"][kind]
        assert all(0.7 <= c["coverage_2sigma"][a] <= 0.999 for a in "xyz"), (kind, c["coverage_2sigma"])
        assert c["nees"]["mean"] <= 1.5 * c["nees"]["dof"], (kind, c["nees"])
    assert m["verdict"]["sigma"] == "honest", m["verdict"]["text"]
    # the smoothed position keeps its honesty (its velocity: test_the_smoothed_velocity_of_an_eight_cable_robot…)
    assert all(0.7 <= m["smoothed"]["consistency"]["position"]["coverage_2sigma"][a] <= 0.999 for a in "xyz")


def test_without_the_disturbance_the_same_run_is_called_over_confident(ring8):
    run, tmp = ring8
    text = (Path(cdpr.__file__).parents[1] / "cdpr_cli" / "tunings" / "sensors.toml").read_text()
    (tmp / "off.toml").write_text(text.replace("disturbance_fraction = 1.0", "disturbance_fraction = 0.0"))
    m = run(str(tmp / "off.toml"))
    v = m["verdict"]
    assert v["sigma"] == "over-confident" and v["k"] > 5, v
    assert f"×{v['k']:.2g}"[:3] in v["text"] or "over-confident ×" in v["text"], v["text"]


def test_the_smoothed_velocity_of_an_eight_cable_robot_is_honest(ring8):
    """Issue 26 asks the smoother's coverage in [0.7, 0.999] per axis. Measured 0.98 / 0.98 / 0.89 with the smoothed
    velocity at its sample's time (ekf.SampleTimeVelocity); 0.42 / 0.65 / 0.89 as the states' own velocities, half a
    step later (0.8 mm/s at 1.3 m/s² where σ is 0.17 mm/s). The position keeps its 0.97."""
    run, _ = ring8
    sm = run()["smoothed"]
    for kind in ("velocity", "position"):
        c = sm["consistency"][kind]["coverage_2sigma"]
        assert all(0.7 <= c[a] <= 0.999 for a in "xyz"), (kind, c)
    assert all(sm["velocity_error"]["rms"][a] < 0.3e-3 for a in "xyz"), sm["velocity_error"]["rms"]  # 0.15-0.2 mm/s
    assert sm["verdict"]["sigma"] == "honest", sm["verdict"]["text"]


def test_with_every_motor_the_disturbance_is_the_friction_the_model_misses():
    """circle_resolver.mcap, all four motors, the default tuning (no compensation): d against the simulated motors'
    Coulomb friction with its cogging ripple (``ref_disturbance_i``), ≤ 25 % of that torque's RMS (issue 26)."""
    m = cdpr.estimate(read_log(CIRCLE), robot=ROBOT, filter="ekf-uk", sensors=(1, 2, 3, 4)).metrics
    e = m["disturbance_error"]
    assert all(0.1 < t < 0.25 for t in e["truth_rms"]), e  # the Coulomb level 0.18 N m, switching with the motion
    assert all(r <= 0.25 for r in e["relative"]), e  # measured 0.18-0.21
    assert all(0.7 <= c <= 1.0 for c in e["coverage_2sigma"]), e
