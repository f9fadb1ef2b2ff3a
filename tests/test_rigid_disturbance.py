"""Disturbance torques as states on rigid platforms (issues 25 and 26): x = [q̇; q; d], the point mass's first-order
Gauss–Markov torque per motor. The transition's Jacobian and the unscented step against the step itself; then a short
simulated planar log whose motors have Coulomb friction (16-bit resolvers, 1 kHz: the angles resolve the cables
finely, so the default prior carries d), estimated without ``--friction-comp``: d against the simulated friction, the
pose's σ against the truth, with d and without, and without d today's estimate unchanged."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from rigid_logs import estimate_metrics
from test_rigid_ekf import _moving_planar_state

from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.estimators import rigid_ukf as rukf
from cdpr_cli.core.estimators.ekf import Disturbance
from cdpr_cli.core.mechanics.formulations import UdwadiaKalaba
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate

ROBOT = Path(__file__).resolve().parent / "data" / "robots" / "planar4.toml"
SENSORS_TOML = Path(__file__).resolve().parents[1] / "cdpr_cli" / "tunings" / "sensors.toml"
DIST = Disturbance(sigma=(0.18, 0.2, 0.16, 0.18), tau_c=0.1)
TORQUE_COV = np.diag(np.full(4, 0.01**2))
FORM = UdwadiaKalaba(chi=250.0, phi=250.0)
# the d-off estimate of the log below by the code before d existed (main at 1d745c9): sample → x, y, phi, sigma_x,
# sigma_phi, vx
BEFORE = {1: (0.7999976868204941, 0.8500005344108026, -1.8365993141689506e-07, 0.001000099999470816,
              0.0010000499987500625, 0.0004035305161899835),
          350: (0.8106592979306302, 0.8579951499331574, 0.006829910867498918, 9.414029695505425e-07,
                1.6075401639179998e-05, 0.20940446235747912),
          699: (0.9992904050332585, 0.9994416989341517, 0.1304485918590714, 9.31298617709924e-07,
                1.5338468988063653e-05, 0.7727676677763241)}


def _augmented_state():
    robot, x, tau, dt = _moving_planar_state()
    return robot, np.r_[x, 0.05, -0.1, 0.02, 0.08], tau, dt


def _step(robot, x, tau, dt):  # noqa: ANN001, ANN202
    """The augmented transition written out: the motors get τ + d, d decays by φ."""
    m = 2 * robot.s
    return np.r_[rekf.transition(robot, FORM, x[:m], tau + x[m:], dt)[0], DIST.decay(dt) * x[m:]]


def test_the_augmented_jacobian_is_the_derivative_of_the_step():
    """A = [[A_x, Γ], [0, φ I]] against central differences of the step on every coordinate of [q̇; q; d]; Q adds
    σ²(1 − φ²) on d's diagonal and nothing across."""
    robot, x, tau, dt = _augmented_state()
    m, n = 2 * robot.s, robot.n
    P = np.zeros((m + n, m + n))
    pred = rekf.predict(robot, FORM, x, P, tau, dt, TORQUE_COV, DIST)
    np.testing.assert_allclose(pred.x, _step(robot, x, tau, dt), rtol=1e-14, atol=1e-15)
    h = 1e-5 * np.maximum(1.0, np.abs(x))
    num = np.array([(_step(robot, x + hj * e, tau, dt) - _step(robot, x - hj * e, tau, dt)) / (2 * hj)
                    for hj, e in zip(h, np.eye(x.size), strict=True)]).T
    assert np.abs(pred.A - num).max() <= 1e-6 * np.abs(num).max(), np.abs(pred.A - num).max()
    np.testing.assert_allclose(pred.A[m:, m:], DIST.decay(dt) * np.eye(n), rtol=1e-15)
    np.testing.assert_array_equal(pred.A[m:, :m], 0.0)
    np.testing.assert_allclose(np.diag(pred.P)[m:], DIST.q_diag(dt), rtol=1e-15)
    np.testing.assert_array_equal(pred.P[m:, :m], 0.0)


def test_at_a_small_covariance_the_unscented_augmented_step_is_the_ekfs():
    """The sigma points span [q̇; q; d]: at 1 µm (and 1 mN m) the step is linear over their spread, so the UKF's
    x⁻, P⁻ and Cov(x⁻, x) are the EKF's to the Jacobian's forward-difference error."""
    robot, x, tau, dt = _augmented_state()
    s, n = robot.s, robot.n
    P = np.diag(np.r_[np.full(s, 1e-10), np.full(s, 1e-12), np.full(n, 1e-6)])
    e = rekf.predict(robot, FORM, x, P, tau, dt, TORQUE_COV, DIST)
    u = rukf.predict(robot, FORM, x, P, tau, dt, TORQUE_COV, DIST)
    np.testing.assert_allclose(u.x, e.x, rtol=0, atol=1e-8)
    assert np.linalg.norm(u.P - e.P) <= 1e-6 * np.linalg.norm(e.P), np.linalg.norm(u.P - e.P) / np.linalg.norm(e.P)
    C = e.cross_covariance(P)
    assert np.linalg.norm(u.cross - C) <= 1e-6 * np.linalg.norm(C)


def test_torques_that_only_pull_the_cables_against_each_other_do_not_move_the_platform():
    """The projector onto the torques with no q̈: 4 cables on 3 degrees of freedom leave one such direction, and q̈
    under τ + that direction is q̈ under τ."""
    robot, x, tau, dt = _moving_planar_state()
    Pn = rekf.unmoving_torques(robot, FORM, x[None], tau[None])[0]
    assert np.trace(Pn) == pytest.approx(1.0, abs=1e-9)
    v = Pn @ np.ones(robot.n)
    v = v / np.linalg.norm(v)
    a = rekf.transition(robot, FORM, x, tau, dt)[0]
    b = rekf.transition(robot, FORM, x, tau + 0.3 * v, dt)[0]
    assert np.abs(b - a).max() <= 1e-9 * np.abs(a).max()


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """The main motion of a 1 s line on the planar robot with Coulomb friction (0.18 N m, no ripple), 0.7 s at 1 kHz
    with 16-bit resolvers."""
    tmp = tmp_path_factory.mktemp("dist-log")
    simulate(SimulateConfig(output=str(tmp / "full.mcap"), trajectory="line", robot=str(ROBOT), rate=1000.0,
                            duration=1.0, friction=True, friction_ripple=0.0, min_tension=10.0, sensor="resolver"))
    write_log(read_log(tmp / "full.mcap").slice(slice(300, 1000)), tmp / "log.mcap")
    return tmp / "log.mcap"


def _off_tuning(tmp: Path) -> Path:
    path = tmp / "off.toml"
    path.write_text(SENSORS_TOML.read_text().replace("disturbance_fraction = 1.0", "disturbance_fraction = 0.0"))
    return path


def _estimate(log: Path, out: Path, *args: str) -> tuple[dict, dict[str, np.ndarray]]:
    m = estimate_metrics(log, ROBOT, out, *args)
    with open(out / "estimate.csv") as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    return m, {k: np.array([float(r[k] or "nan") for r in rows]) for k in rows[0]}


@pytest.fixture(scope="module")
def runs(log, tmp_path_factory) -> dict:
    """name → (metrics, table): the default tuning (d carried) with the smoother, and d off."""
    tmp = tmp_path_factory.mktemp("dist-out")
    return {"on": _estimate(log, tmp / "on", "--smoother", "rts"),
            "off": _estimate(log, tmp / "off", "--tuning", str(_off_tuning(tmp))), "on_dir": tmp / "on"}


def test_the_disturbance_follows_the_friction(runs):
    """d against the friction the model misses (−F_C tanh(θ̇/ε), 0.15 N m RMS): the part of its error that moves the
    platform is 12–15 % of that RMS per motor (≤ 25 % asserted); the whole error 29–35 % (≤ 40 %), the rest being
    the torque along which the four cables only pull against each other, which no angle tells (d keeps its prior
    there, and its ±2σ covers 99.9–100 % of the samples). The smoother's d is closer than the filter's over the
    motors (measured 0.092 against 0.096 N m, the norm of the per-motor RMS)."""
    m, cols = runs["on"]
    assert any(n.startswith("disturbance torques as states: 1σ 0.18 N m") for n in m["tuning_notes"])
    d = m["disturbance_error"]
    for i in range(4):
        assert d["truth_rms"][i] > 0.1, d
        assert d["observable_relative"][i] <= 0.25, d
        assert d["relative"][i] <= 0.4, d
        assert d["coverage_2sigma"][i] >= 0.95, d
        assert np.all(cols[f"sigma_disturbance_{i + 1}"] > 0)

    def rms(prefix: str) -> np.ndarray:
        return np.array([np.sqrt(np.mean((cols[f"{prefix}disturbance_{i}"] - cols[f"ref_disturbance_{i}"]) ** 2))
                         for i in range(1, 5)])

    np.testing.assert_allclose(rms(""), d["rms"], rtol=1e-9)
    assert np.linalg.norm(rms("smoothed_")) < np.linalg.norm(rms(""))
    from mcap.reader import make_reader

    with open(runs["on_dir"] / "estimate.mcap", "rb") as fh:  # estimate.mcap's /cdpr/estimate holds every column
        schemas = make_reader(fh).get_summary().schemas.values()
    text = b" ".join(sc.data for sc in schemas if sc.name == "cdpr/msg/RigidEstimate").decode()
    for c in ("disturbance_4", "sigma_disturbance_4", "smoothed_disturbance_4", "ref_disturbance_4"):
        assert c in text, c


def test_with_the_disturbance_sigma_covers_the_pose_errors(runs):
    """With d, 2σ covers the position and orientation errors on 70–99.9 % of the samples per axis (measured
    0.95–0.96) and the NEES means are within 3 times their degrees of freedom (measured 1.8 and 1.05 for 2 and 1);
    without d the same log is over-confident: NEES 950 and 140 (over 30 times asserted), x covered on 28 % of the
    samples; the NIS 3.5 against 741 for 4 angles."""
    on, off = runs["on"][0], runs["off"][0]
    for block in ("position", "orientation"):
        nees, nees_off = on["consistency"][block]["nees"], off["consistency"][block]["nees"]
        assert nees["mean"] < 3 * nees["dof"], (block, nees)
        assert nees_off["mean"] > 30 * nees_off["dof"], (block, nees_off)
        for axis, c in on["consistency"][block]["coverage_2sigma"].items():
            if c is not None:
                assert 0.7 <= c <= 0.999, (block, axis, c)
    assert off["consistency"]["position"]["coverage_2sigma"]["x"] < 0.5
    assert on["nis"]["mean"] < 2 * on["nis_dof"] < off["nis"]["mean"]


def test_without_the_disturbance_the_estimate_is_todays(runs):
    """disturbance_fraction = 0: no d columns or metrics, and the estimate the code before d gave on this log (to
    round-off: measured bit-identical with the same numpy; the oldest supported numpy's LAPACK moves a component
    near zero by 1.6e-14 absolute, 3e-10 of itself)."""
    m, cols = runs["off"]
    assert "disturbance_error" not in m and "disturbance_1" not in cols
    for k, want in BEFORE.items():
        got = [cols[c][k] for c in ("x", "y", "phi", "sigma_x", "sigma_phi", "vx")]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_not_carried_where_the_cables_leave_a_direction_free(log, tmp_path):
    """Motors {1,2} do not fix the pose kinematically: the default prior is dropped with the point mass's note, and
    the estimate is the d-off tuning's exactly."""
    short = tmp_path / "short.mcap"
    write_log(read_log(log).slice(slice(0, 150)), short)
    m, cols = _estimate(short, tmp_path / "free", "--sensors", "1,2")
    assert "no disturbance torques as states: motors {1,2} do not fix the pose kinematically" in " ".join(
        m["tuning_notes"])
    assert "disturbance_1" not in cols and "disturbance_error" not in m
    _, off = _estimate(short, tmp_path / "off", "--sensors", "1,2", "--tuning", str(_off_tuning(tmp_path)))
    assert cols.keys() == off.keys()
    for k in cols:
        np.testing.assert_array_equal(cols[k], off[k], err_msg=k)


def test_tune_fits_the_disturbance_where_it_is_carried(log, tmp_path):
    """`cdpr tune` on a rigid log that carries d fits disturbance_torque with the default set, from the prior's
    0.18 N m; the innovations' likelihood prefers less (a full fit of this log gives 0.070 N m ±5 %, NIS 3.96 for 4
    angles, and the estimate with it keeps 2σ coverage 0.94–0.97 and NEES 1.8 and 1.15, d's ±2σ then covering
    84–99 % instead of 100 %)."""
    from types import SimpleNamespace

    from cdpr_cli.config import load_tuning
    from cdpr_cli.jobs import tune
    from cdpr_cli.jobs.estimate_config import EstimateConfig
    from cdpr_cli.rigid_config import load_any_robot

    short = tmp_path / "short.mcap"
    write_log(read_log(log).slice(slice(0, 300)), short)
    prepared = tune._rigid_prepared(EstimateConfig(log=str(short), robot=str(ROBOT)), load_any_robot(ROBOT))
    assert tune._carried_disturbance(prepared) == pytest.approx(0.18)
    params = tune._parameters(SimpleNamespace(fit=None), load_tuning("sensors").sensors, 0.18, rigid=True)
    assert [(p.name, p.start) for p in params if p.name.startswith("disturbance")] == [("disturbance_torque", 0.18)]
    prior, fitted = (tune.score_rigid(prepared, {"disturbance_torque": v}) for v in (0.18, 0.07))
    assert fitted.loglik > prior.loglik
