"""Swivelling exit pulleys in the robot file (issue 28, item 4).

* the pulley model's geometry: the cable leaves the pulley tangentially, in the plane of the swivel axis and the
  end-effector, with the wrap angle of a hand-worked case; a radius → 0 gives the fixed exit point's length;
* its derivatives against central differences: ∂l/∂p, the Hessian's action, ∂l/∂ρ, and the model's Φ_q and Φ̇_q;
* forward kinematics inverts the pulley lengths; the loader's one-line refusals;
* acceptance: a robot with 30 mm pulleys (the paper's geometry) simulated with them; estimated with the pulley-less
  file the position is off by millimetres, with the pulleys it is at the resolver's quantisation level; the compiled
  engine is refused for it, ``auto`` takes numpy.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.config import PAPER_ROBOT, load_robot, loads_toml, robot_from_dict, robot_to_toml
from cdpr_cli.core.kinematics.fk import forward_kinematics
from cdpr_cli.core.mechanics import model
from cdpr_cli.core.mechanics.pulleys import Pulleys, pulley_state
from cdpr_cli.errors import CdprWarning, ConfigError
from cdpr_cli.jobs.estimate import EstimateConfig, run
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate

RADIUS = 0.03  # m
AXIS = "[0.0, 0.0, -1.0]"  # the cables come up the frame's posts from winches below


def pulley_toml(tmp: Path, radius: float = RADIUS, axis: str = AXIS, name: str = "pulleys.toml") -> Path:
    text = PAPER_ROBOT.read_text("utf-8").replace(
        "viscous_friction = 1.0e-3", f"viscous_friction = 1.0e-3\npulley = {{ radius = {radius!r}, axis = {axis} }}")
    out = tmp / name
    out.write_text(text, "utf-8")
    return out


def random_pulleys(rng: np.random.Generator, n: int = 5) -> tuple[np.ndarray, Pulleys, np.ndarray]:
    a = rng.normal(size=(n, 3))
    return a, Pulleys(rng.uniform(0.01, 0.2, n), rng.normal(size=(n, 3))), 3.0 * rng.normal(size=3)


# ------------------------------------------------------------------------------------------------ geometry

def test_cable_leaves_the_pulley_tangentially_in_its_plane():
    a, pul, p = random_pulleys(np.random.default_rng(1))
    st = pulley_state(a, pul, p)
    m = a + pul.radius[:, None] * st.e_u  # pulley centres
    c = m + pul.radius[:, None] * st.n_c  # tangent points
    np.testing.assert_allclose(np.linalg.norm(c - m, axis=1), pul.radius, rtol=1e-12)
    np.testing.assert_allclose(np.sum((p - c) * (c - m), axis=1), 0.0, atol=1e-12)  # tangent at C
    np.testing.assert_allclose(p - c, st.free[:, None] * st.u, atol=1e-12)  # the free segment runs along u
    np.testing.assert_allclose(np.sum(np.cross(st.e_u, pul.axis) * (p - a), axis=1), 0.0, atol=1e-12)  # in plane
    np.testing.assert_allclose(np.linalg.norm(a - m, axis=1), pul.radius, rtol=1e-12)  # A on the groove


def test_wrap_angle_of_a_worked_case():
    """Axis up (cable from above), ρ = 0.1, B = (1, 0, −1): the centre is at (0.1, 0, 0), l_f = √(0.9² + 1 − 0.01),
    the cable turns from straight down to its free direction: β = the angle between −z and u."""
    st = pulley_state(np.zeros((1, 3)), Pulleys([0.1], [[0, 0, 1]]), np.array([1.0, 0.0, -1.0]))
    free = np.sqrt(0.81 + 1.0 - 0.01)
    beta = np.arccos(-st.u[0, 2])
    assert st.free[0] == pytest.approx(free, rel=1e-14)
    assert st.l[0] == pytest.approx(0.1 * beta + free, rel=1e-14)
    assert np.degrees(beta) == pytest.approx(46.2499, abs=1e-3)


@pytest.mark.parametrize("radius", [0.0, 1e-13])
def test_zero_radius_is_the_fixed_exit_point(radius):
    a, pul, p = random_pulleys(np.random.default_rng(2))
    st = pulley_state(a, pul.with_radius(np.full(pul.n, radius)), p)
    np.testing.assert_allclose(st.l, np.linalg.norm(p - a, axis=1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(st.u, (p - a) / np.linalg.norm(p - a, axis=1)[:, None], rtol=0, atol=1e-12)


def test_derivatives_match_central_differences():
    rng = np.random.default_rng(3)
    a, pul, p = random_pulleys(rng)
    st = pulley_state(a, pul, p)
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd = (pulley_state(a, pul, p + e).l - pulley_state(a, pul, p - e).l) / (2 * h)
        np.testing.assert_allclose(st.u[:, j], fd, rtol=0, atol=1e-8)
    v = rng.normal(size=3)
    fd = (pulley_state(a, pul, p + h * v).u - pulley_state(a, pul, p - h * v).u) / (2 * h)
    np.testing.assert_allclose(st.hessian_dot(v), fd, rtol=0, atol=1e-7)
    fd = (pulley_state(a, pul.with_radius(pul.radius + h), p).l
          - pulley_state(a, pul.with_radius(pul.radius - h), p).l) / (2 * h)
    np.testing.assert_allclose(st.dl_dradius, fd, rtol=0, atol=1e-8)


def test_model_jacobians_match_central_differences(tmp_path):
    """Φ_q = ∂Φ/∂q and Φ̇_q = d(Φ_q)/dt along q̇, for the pulley robot off the constraint manifold."""
    robot = load_robot(pulley_toml(tmp_path))
    rng = np.random.default_rng(4)
    q = np.concatenate([robot.home + rng.normal(0, 0.1, 3), rng.normal(0, 2.0, 4)])
    qd = rng.normal(0, 0.5, robot.s)
    h = 1e-6
    fd = np.column_stack([(model.phi(robot, q + h * e) - model.phi(robot, q - h * e)) / (2 * h)
                          for e in np.eye(robot.s)])
    np.testing.assert_allclose(model.phi_q(robot, q), fd, rtol=0, atol=1e-7)
    fd = (model.phi_q(robot, q + h * qd) - model.phi_q(robot, q - h * qd)) / (2 * h)
    np.testing.assert_allclose(model.phi_q_dot(robot, qd, q), fd, rtol=0, atol=1e-7)


def test_tension_jacobians_match_central_differences(tmp_path):
    """The tension σ's Jacobians (ekf.tension_jacobians) for the pulley robot: ∂T/∂x and ∂T/∂τ of _tension."""
    from cdpr_cli.core.estimators import ekf

    robot = load_robot(pulley_toml(tmp_path))
    rng = np.random.default_rng(6)
    q, qd = model.consistent_state(robot, robot.home + rng.normal(0, 0.1, 3), rng.normal(0, 0.3, 3))
    x, tau = np.concatenate([qd, q]), np.full(robot.n, -0.4) + rng.normal(0, 0.05, robot.n)
    J, Jt = ekf.tension_jacobians(robot, x, tau)
    h = 1e-6
    fd = np.column_stack([(ekf._tension(robot, x + h * e, tau) - ekf._tension(robot, x - h * e, tau)) / (2 * h)
                          for e in np.eye(x.size)])
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-6)  # measured: 9e-9 of entries up to 1.8
    fd = np.column_stack([(ekf._tension(robot, x, tau + h * e) - ekf._tension(robot, x, tau - h * e)) / (2 * h)
                          for e in np.eye(robot.n)])
    np.testing.assert_allclose(Jt, fd, rtol=1e-6, atol=1e-6)


def test_simulator_right_hand_side_is_the_projection_model(tmp_path):
    """The simulator's scalar RK4 right-hand side, its vectorised accelerations and the projection formulation
    agree for the pulley robot (Coulomb friction with ripple on); the consistent state is on Φ = 0, Φ̇ = 0 and the
    accelerations keep it there (Φ̈ = 0)."""
    from cdpr_cli.core.mechanics.formulations import Projection
    from cdpr_cli.core.simulation.simulate import MotorFriction, Plant

    robot = load_robot(pulley_toml(tmp_path))
    fr = MotorFriction.of(robot, True)
    plant = Plant(robot, fr)
    rng = np.random.default_rng(8)
    for _ in range(10):
        p, v = robot.home + rng.normal(0, 0.2, 3), rng.normal(0, 0.5, 3)
        tau = rng.normal(-0.5, 0.3, robot.n)
        q, qd = model.consistent_state(robot, p, v)
        np.testing.assert_allclose(model.phi(robot, q), 0.0, atol=1e-13)
        np.testing.assert_allclose(model.phi_q(robot, q) @ qd, 0.0, atol=1e-13)
        f = model.generalized_forces(robot, qd, tau)
        f[3:] -= fr.torque(q[3:], qd[3:]) - robot.viscous_friction * qd[3:]
        qdd, _ = Projection().accelerations(robot, q, qd, f)
        pdd, thdd, _ = plant.accelerations(p, v, tau)
        np.testing.assert_allclose(pdd[0], qdd[:3], rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(thdd[0], qdd[3:], rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(plant.rhs(tau)(*p, *v), pdd[0], rtol=1e-12, atol=1e-12)
        # Φ̈ = 0: the accelerations keep the cable lengths on the manifold (Φ_q q̈ + Φ̇_q q̇ = 0)
        np.testing.assert_allclose(model.phi_q(robot, q) @ qdd + model.phi_q_dot(robot, qd, q) @ qd, 0.0, atol=1e-9)


def test_forward_kinematics_inverts_the_pulley_lengths(tmp_path):
    robot = load_robot(pulley_toml(tmp_path))
    p = robot.home + np.random.default_rng(5).uniform(-0.4, 0.4, (50, 3))
    l, _ = model.inverse_kinematics(robot, p)
    for scheme in (None, "FK123", "FK134"):
        sol = forward_kinematics(robot, l, scheme)
        assert not sol.flagged.any()
        np.testing.assert_allclose(sol.p, p, rtol=0, atol=1e-10)


def test_robot_file_round_trip_and_default_l0(tmp_path):
    robot = load_robot(pulley_toml(tmp_path))
    np.testing.assert_array_equal(robot.pulleys.radius, RADIUS)
    np.testing.assert_allclose(robot.l0, model.inverse_kinematics(robot, robot.home)[0], rtol=1e-15)
    again = robot_from_dict(loads_toml(robot_to_toml(robot)))
    np.testing.assert_array_equal(again.pulleys.radius, robot.pulleys.radius)
    np.testing.assert_array_equal(again.pulleys.axis, robot.pulleys.axis)
    assert load_robot(PAPER_ROBOT).pulleys is None


@pytest.mark.parametrize(("radius", "axis", "message"), [
    (0.0, AXIS, r"cable\[1\]\.pulley\.radius"),
    (-0.03, AXIS, r"cable\[1\]\.pulley\.radius"),
    (30.0, AXIS, r"cable\[1\]\.pulley\.radius: 30 m is not a plausible value"),
    (RADIUS, "[0.0, 0.0, 0.0]", r"cable\[1\]\.pulley\.axis: the pulley's swivel axis is zero"),
    (RADIUS, "[0.0, 0.0]", r"cable\[1\]\.pulley\.axis"),
    (2.0, AXIS, r"cable\[1\]\.pulley: the home pose lies within the pulley's 2 m radius"),
])
def test_degenerate_pulleys_are_refused_in_one_line(tmp_path, radius, axis, message):
    path = pulley_toml(tmp_path, radius, axis)
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    text = str(exc.value)
    assert "\n" not in text and re.search(message, text), text


def test_home_on_the_swivel_axis_is_refused(tmp_path):
    path = pulley_toml(tmp_path)
    text = path.read_text("utf-8").replace("home = [0.845, 0.8875, 0.95]", "home = [0.0, 0.0, 0.95]")
    path.write_text(text.replace("[1.69, 1.775, 1.89]", "[1.69, 1.775, 1.5]"), "utf-8")
    with pytest.raises(ConfigError, match=r"cable\[1\]\.pulley: the home pose lies on the pulley's swivel axis"):
        load_robot(path)


# ------------------------------------------------------------------------------------------------ acceptance

@cache
def _log(tmp: str) -> tuple[Path, Path]:
    robot = pulley_toml(Path(tmp))
    log = Path(tmp) / "line.mcap"
    simulate(SimulateConfig(output=str(log), trajectory="line", robot=str(robot), sensor="resolver", rate=500.0,
                            duration=1.0))
    return log, robot


@pytest.fixture(scope="module")
def pulley_log(tmp_path_factory):
    return _log(str(tmp_path_factory.mktemp("pulleys")))


@contextmanager
def _no_pulley_code():
    """Every entry into the pulley model raises while inside."""
    def boom(*args, **kw):
        raise AssertionError("the pulley model was called for a robot without pulleys")

    with pytest.MonkeyPatch.context() as mp:
        for mod in ("mechanics.model", "kinematics.fk", "calibration.identify"):
            mp.setattr(f"cdpr_cli.core.{mod}.pulley_state", boom)
        mp.setattr("cdpr_cli.core.simulation.simulate.scalar_cable", boom)
        yield


def _position_rms(log: Path, robot: Path | None, engine: str = "numpy"):
    res = run(EstimateConfig(log=str(log), robot=None if robot is None else str(robot), filter="ekf-uk",
                             engine=engine))
    return res, np.sqrt(np.mean((res.result.x[:, res.robot.s:res.robot.s + 3] - res.log.truth.p) ** 2, axis=0))


def test_estimate_needs_the_pulleys_of_the_robot_and_runs_on_numpy(pulley_log):
    """Resolver (16 bit, 5e-5 rad noise) on 36 mm winches: one count is r·2π/2¹⁶ = 3.45 µm of cable. Estimated with
    the pulleys the position RMS is at that level; with the pulley-less file the wrapped arc (≈ 2.5 rad · 30 mm per
    cable, varying with the pose) is read as cable length and the position is off by millimetres."""
    log, robot = pulley_log
    count = 0.036 * 2 * np.pi / 2**16
    res, with_pulleys = _position_rms(log, robot, engine="auto")
    assert res.metrics["timing"]["engine"] == "numpy"  # auto: the compiled kernels cannot model pulleys
    # a file without pulleys runs today's code (no pulley function is ever called), and its NIS tells it is wrong
    with _no_pulley_code(), pytest.warns(CdprWarning, match="mean NIS .* the angles do not fit the model"):
        _, without = _position_rms(log, None)
    assert (with_pulleys < 2 * count).all(), with_pulleys
    assert (without > 300 * count).all(), without


def test_compiled_engine_is_refused(pulley_log):
    log, robot = pulley_log
    with pytest.raises(ConfigError, match=r"--engine: robot 'paper-cspr' has pulleys.*use --engine numpy"):
        run(EstimateConfig(log=str(log), robot=str(robot), filter="ekf-uk", engine="compiled"))


def test_calibrate_fits_the_pulley_radii_against_a_tracker(pulley_log, tmp_path):
    """A nominal file with 25 mm pulleys (l0 at home from them), the log made with 30 mm: with a tracker (100 Hz,
    0.1 mm noise, the robot's frame) ``--fit pulley_radius,l0`` recovers the radii and l0 to 0.15 mm."""
    from cdpr_cli.ingest import read_log
    from cdpr_cli.ingest.reference import ReferenceOptions
    from cdpr_cli.jobs.calibrate import CalibrateConfig
    from cdpr_cli.jobs.calibrate import run as calibrate
    from cdpr_cli.jobs.reference_eval import ReferenceConfig

    log_path, robot_path = pulley_log
    log = read_log(log_path)
    t = np.arange(log.t[0], log.t[-1], 0.01)
    p = np.column_stack([np.interp(t, log.t, log.truth.p[:, c]) for c in range(3)])
    p += np.random.default_rng(7).normal(0.0, 1e-4, p.shape)
    tracker = tmp_path / "tracker.csv"
    np.savetxt(tracker, np.column_stack([t, p]), delimiter=",", header="t,x,y,z", comments="", fmt="%.9f")
    nominal = pulley_toml(tmp_path, radius=0.025, name="nominal.toml")
    ref = ReferenceConfig(path=str(tracker), options=ReferenceOptions(), align=False)
    res = calibrate(CalibrateConfig(logs=(str(log_path),), out=str(tmp_path / "cal.toml"), robot=str(nominal),
                                    fit=("pulley_radius", "l0"), reference=ref, plot=False))
    truth = load_robot(robot_path)
    assert np.abs(res.robot.pulleys.radius - RADIUS).max() < 1.5e-4, res.robot.pulleys.radius
    assert np.abs(res.robot.l0 - truth.l0).max() < 1.5e-4, res.robot.l0 - truth.l0
    np.testing.assert_array_equal(load_robot(tmp_path / "cal.toml").pulleys.radius, res.robot.pulleys.radius)


def test_calibrate_refuses_pulley_radius_without_pulleys(pulley_log, tmp_path):
    from cdpr_cli.jobs.calibrate import CalibrateConfig
    from cdpr_cli.jobs.calibrate import run as calibrate

    with pytest.raises(ConfigError, match=r"--fit: pulley_radius: cable 1 of robot 'paper-cspr' has no pulley"):
        calibrate(CalibrateConfig(logs=(str(pulley_log[0]),), out=str(tmp_path / "cal.toml"), fit=("pulley_radius",),
                                  plot=False))


def test_many_runs_of_a_pulley_robot_build_no_compiled_kernels(tmp_path, monkeypatch):
    """A batch or sweep over a pulley robot runs on numpy: the compiled kernels are not built for it up front."""
    from cdpr_cli.core.estimators import ekf_fast
    from cdpr_cli.jobs.estimate import build_kernels_once

    built: list[bool] = []
    monkeypatch.setattr(ekf_fast, "available", lambda: True)
    monkeypatch.setattr(ekf_fast, "compiled_for", lambda smoother: False)
    monkeypatch.setattr(ekf_fast, "build", lambda smoother: built.append(smoother))
    robot = str(pulley_toml(tmp_path))
    build_kernels_once([EstimateConfig(log="a.mcap", robot=robot), EstimateConfig(log="b.mcap", robot=robot)],
                       lambda note: None)
    assert built == []
    build_kernels_once([EstimateConfig(log="a.mcap"), EstimateConfig(log="b.mcap")], lambda note: None)
    assert built == [False]
