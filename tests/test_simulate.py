"""The ground-truth simulator core: plant model, RK4, trajectories, tension distribution, sensors, closed loop.

Budget: about 15 s (a handful of short closed-loop runs at 0.1 ms substeps).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import random_consistent_state
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

from cdpr_cli.core.mechanics.formulations import Projection
from cdpr_cli.core.mechanics.model import consistent_state, generalized_forces, phi
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation import control, trajectories
from cdpr_cli.core.simulation.sensors import CurrentSensor, Encoder, Resolver, TorqueSensor
from cdpr_cli.core.simulation.simulate import (
    MotorFriction,
    Plant,
    SimulationSettings,
    motor_state,
    perturb_geometry,
    sample_times,
    simulate,
)
from cdpr_cli.errors import ConfigError

# ----------------------------------------------------------------------------------------------- plant


def _projection_reference(robot: Robot, friction: MotorFriction, p, v, tau):
    q, qd = consistent_state(robot, p, v)
    f = generalized_forces(robot, qd, tau)
    # generalized_forces has the viscous term; the Coulomb part (with ripple) is the simulator's
    f[3:] -= friction.torque(q[3:], qd[3:]) - robot.viscous_friction * qd[3:]
    qdd, lam = Projection().accelerations(robot, q, qd, f)
    return qdd, 2.0 * robot.cable_lengths(q[3:]) * lam


@pytest.mark.parametrize("name", ["paper_robot", "pentagon_robot"])
@pytest.mark.parametrize("coulomb", [False, True])
def test_plant_accelerations_equal_projection_model(name, coulomb, request):
    robot = request.getfixturevalue(name)
    robot = robot if np.any(robot.coulomb_friction) else replace(robot, coulomb_friction=np.full(robot.n, 0.15))
    fr = MotorFriction.of(robot, coulomb)
    plant = Plant(robot, fr)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd = random_consistent_state(robot, rng)
        tau = rng.normal(-0.5, 0.3, robot.n)
        qdd_ref, T_ref = _projection_reference(robot, fr, q[:3], qd[:3], tau)
        pdd, thdd, T = plant.accelerations(q[:3], qd[:3], tau)
        np.testing.assert_allclose(pdd[0], qdd_ref[:3], rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(thdd[0], qdd_ref[3:], rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(T[0], T_ref, rtol=1e-10, atol=1e-9)
        # the scalar right-hand side used by RK4 is the same algebra
        np.testing.assert_allclose(plant.rhs(tau)(*q[:3], *qd[:3]), pdd[0], rtol=1e-12, atol=1e-12)


def _open_loop_reference(plant: Plant, p0, v0, tau, T):
    def f(_t, y):
        return np.concatenate([y[3:], plant.rhs(tau)(*y)])

    sol = solve_ivp(f, (0.0, T), np.concatenate([p0, v0]), method="DOP853", rtol=1e-10, atol=1e-13)
    return sol.y[:3, -1], sol.y[3:, -1]


@pytest.mark.parametrize("coulomb", [False, True])
def test_rk4_matches_solve_ivp_on_a_moving_segment(paper_robot, coulomb):
    plant = Plant(paper_robot, MotorFriction.of(paper_robot, coulomb))
    p0 = np.array([0.9, 0.8, 1.0])
    v0 = np.array([0.3, -0.2, 0.25])  # all motors clearly moving: the smooth friction sign is not stiff here
    tau = np.array([-0.45, -0.30, -0.38, -0.52])
    dt, m, steps = 1e-3, 10, 50
    p, v = plant.integrate(p0, v0, np.tile(tau, (steps, 1)), dt, m)
    p_ref, v_ref = _open_loop_reference(plant, p0, v0, tau, steps * dt)
    assert np.abs(p[-1] - p0).max() > 1e-3  # it did move
    np.testing.assert_allclose(p[-1], p_ref, atol=1e-10)
    np.testing.assert_allclose(v[-1], v_ref, atol=1e-8)


def test_constant_torques_conserve_energy_without_friction(paper_robot):
    """With c = 0 and no Coulomb friction, E = ½mṗ² + ½ΣJθ̇² + mgz − Στθ is a first integral."""
    robot = replace(paper_robot, viscous_friction=np.zeros(4), coulomb_friction=np.zeros(4))
    plant = Plant(robot, MotorFriction.of(robot, False))
    tau = np.array([-0.30, -0.34, -0.28, -0.36])
    p, v = plant.integrate(np.array([0.85, 0.9, 0.95]), np.zeros(3), np.tile(tau, (500, 1)), 1e-3, 10)
    theta, omega = motor_state(robot, p, v)
    E = (0.5 * robot.mass * np.sum(v * v, axis=1) + 0.5 * np.sum(robot.motor_inertia * omega**2, axis=1)
         + robot.mass * robot.gravity * p[:, 2] - theta @ tau)
    assert np.ptp(p[:, 2]) > 0.01  # unbalanced torques: it moves
    assert np.abs(E - E[0]).max() < 1e-9 * np.abs(E).max()


@pytest.mark.parametrize("coulomb", [False, True])
def test_holding_torques_keep_the_robot_still(paper_robot, coulomb):
    p0 = np.array([0.7, 1.0, 1.1])
    U = control.motor_motion(paper_robot, p0[None], np.zeros((1, 3)), np.zeros((1, 3)))[3]
    T, ok = control.distribute_tensions(U, control.required_wrench(paper_robot, np.zeros((1, 3))), 5.0)
    assert ok[0] and T.min() >= 5.0 - 1e-9
    tau = -paper_robot.winch_radius * T[0]  # J θ̈ = τ + r T with θ̈ = 0, θ̇ = 0
    plant = Plant(paper_robot, MotorFriction.of(paper_robot, coulomb))
    p, v = plant.integrate(p0, np.zeros(3), np.tile(tau, (1000, 1)), 1e-3, 10)
    assert np.abs(p - p0).max() < 1e-12 and np.abs(v).max() < 1e-11
    np.testing.assert_allclose(plant.accelerations(p0, np.zeros(3), tau)[2][0], T[0], rtol=1e-10)


def test_friction_ripple_spans_the_papers_range(paper_robot):
    fr = MotorFriction.of(paper_robot)
    theta = np.linspace(0, 2 * np.pi, 10001)[:, None] * np.ones(4)
    level = fr.torque(theta, np.full_like(theta, 10.0)) - fr.viscous * 10.0  # tanh(1000) = 1
    assert level.min() == pytest.approx(0.15, abs=1e-6) and level.max() == pytest.approx(0.21, abs=1e-6)
    assert level.mean() == pytest.approx(0.18, abs=1e-6)
    assert np.all(fr.torque(theta, -np.full_like(theta, 10.0)) < 0)
    assert np.all(fr.torque(theta, np.zeros_like(theta)) == 0)


def test_rk4_is_stable_for_the_friction_sign_at_rest(paper_robot):
    """Largest rate of ∂p̈/∂ṗ at rest (friction as a damper F_C/ε) times h stays in RK4's stability region."""
    plant = Plant(paper_robot, MotorFriction.of(paper_robot))
    worst = 0.0
    for p in ([0.845, 0.8875, 0.95], [1.0, 1.0, 1.5], [0.3, 0.3, 1.2], [1.4, 1.5, 0.6]):
        tau = -0.3 * np.ones(4)
        acc = plant.rhs(tau)
        h = 1e-7
        Jv = np.column_stack([(np.array(acc(*p, *(h * e))) - np.array(acc(*p, *(-h * e)))) / (2 * h)
                              for e in np.eye(3)])
        worst = max(worst, np.abs(np.linalg.eigvals(Jv)).max())
    assert 1e-4 * worst < 2.78
    assert 1e-4 * worst > 0.2  # the friction really is stiff: the check is not vacuous


# ----------------------------------------------------------------------------------------- trajectories


def test_quintic_law_is_rest_to_rest():
    s, ds, dds = trajectories.quintic(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(s, [0, 0.5, 1])
    np.testing.assert_allclose(ds[[0, 2]], 0)
    np.testing.assert_allclose(dds, 0, atol=1e-12)
    assert ds[1] == pytest.approx(1.875)


@pytest.mark.parametrize("build", ["line", "circle", "spiral", "waypoints"])
def test_trajectory_derivatives_are_consistent_and_it_rests_at_the_ends(build, paper_robot):
    home = paper_robot.home
    traj = {
        "line": lambda: trajectories.line(),
        "circle": lambda: trajectories.circle(home),
        "spiral": lambda: trajectories.spiral(home),
        "waypoints": lambda: trajectories.waypoints(home, [[1.0, 1.0, 1.2], [0.6, 0.7, 0.8]], [1.5, 2.0], [0.3, 0]),
    }[build]()
    joints = np.cumsum([seg.duration for seg in traj.segments])[:-1]
    t = np.concatenate([np.linspace(0.01, traj.duration - 0.01, 3001), joints])
    p, v, a = traj.evaluate(t)
    h = 1e-5
    (pp, vp, _), (pm, vm, _) = traj.evaluate(t + h), traj.evaluate(t - h)
    np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-8)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-4)  # the jerk jumps at the joints
    t = np.linspace(0, traj.duration, 20001)
    p, v, a = traj.evaluate(t)
    # continuous across segment joints: no step larger than the top speed allows
    assert np.linalg.norm(np.diff(p, axis=0), axis=1).max() <= 1.001 * np.linalg.norm(v, axis=1).max() * t[1]
    for k in (0, -1):
        assert np.abs(v[k]).max() < 1e-12 and np.abs(a[k]).max() < 1e-12
    # outside the time span: the end poses are held
    pe, ve, _ = traj.evaluate(np.array([-1.0, traj.duration + 1.0]))
    np.testing.assert_allclose(pe, p[[0, -1]])
    assert np.abs(ve).max() == 0


def test_trajectory_shapes_follow_the_paper(paper_robot):
    home = paper_robot.home
    line = trajectories.line()
    np.testing.assert_allclose(line.start, [0.89, 0.84, 0.95])
    np.testing.assert_allclose(line.evaluate(line.duration)[0][0], [1.0, 1.0, 1.5])
    assert line.duration == pytest.approx(3.0)  # 0.5 s rest + 2 s motion + 0.5 s rest

    circ = trajectories.circle(home)
    seg = circ.segments[2]
    t = np.linspace(0, seg.duration, 2001)
    p, _, _ = seg.evaluate(t)
    np.testing.assert_allclose(np.linalg.norm(p[:, :2] - home[:2], axis=1), 0.4, atol=1e-12)
    np.testing.assert_allclose(p[:, 2], home[2])
    assert seg.duration == 4.0
    np.testing.assert_allclose(circ.start, home)
    np.testing.assert_allclose(circ.evaluate(circ.duration)[0][0], home, atol=1e-12)

    spi = trajectories.spiral(home, duration=8.0)
    seg = spi.segments[2]
    p, _, _ = seg.evaluate(np.linspace(0, 8.0, 4001))
    np.testing.assert_allclose(np.linalg.norm(p[:, :2] - home[:2], axis=1), 0.3, atol=1e-12)
    assert p[-1, 2] - p[0, 2] == pytest.approx(0.3)
    ang = np.unwrap(np.arctan2(p[:, 1] - home[1], p[:, 0] - home[0]))
    assert ang[-1] - ang[0] == pytest.approx(4 * np.pi)
    assert np.all(np.diff(p[:, 2]) >= 0)


def test_waypoints_total_duration_rescales_motion_only():
    tr = trajectories.waypoints([0, 0, 0], [[1, 0, 0], [1, 1, 0]], [1.0, 3.0], dwell=[0.5, 0.0], rest=0.2, total=2.0)
    assert tr.duration == pytest.approx(0.2 + 0.5 + 0.5 + 1.5 + 0.2)
    with pytest.raises(ValueError):
        trajectories.waypoints([0, 0, 0], [[1, 0, 0]], [0.0])


# ------------------------------------------------------------------------------------ tension distribution


def _random_wrench_cases(robot: Robot, k: int, seed: int):
    rng = np.random.default_rng(seed)
    P = np.array([random_consistent_state(robot, rng)[0][:3] for _ in range(k)])
    A = rng.normal(0, 2.0, (k, 3))
    U = control.motor_motion(robot, P, np.zeros_like(P), A)[3]
    return U, control.required_wrench(robot, A)


def test_four_cable_closed_form_is_the_minimum_norm_feasible_distribution(paper_robot):
    U, b = _random_wrench_cases(paper_robot, 200, 1)
    T, ok = control.distribute_tensions(U, b, 5.0)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(np.einsum("kia,ki->ka", U[ok], T[ok]), b[ok], atol=1e-9)
    assert T[ok].min() >= 5.0 - 1e-9
    Ut = np.swapaxes(U, 1, 2)
    for k in range(len(b)):
        T_qp, ok_qp = control._distribute_ldp(Ut[k], b[k], 5.0)
        assert ok_qp == ok[k]
        if ok[k]:
            np.testing.assert_allclose(T_qp, T[k], atol=1e-7)


def test_general_distribution_matches_a_generic_qp_solver(pentagon_robot):
    U, b = _random_wrench_cases(pentagon_robot, 25, 2)
    T, ok = control.distribute_tensions(U, b, 3.0)
    assert ok.sum() >= 10
    for k in np.flatnonzero(ok):
        E = U[k].T
        eq = {"type": "eq", "fun": lambda x, E=E, bk=b[k]: E @ x - bk, "jac": lambda x, E=E: E}
        res = minimize(lambda x: x @ x, np.full(5, 10.0), jac=lambda x: 2 * x, method="SLSQP",
                       bounds=[(3.0, None)] * 5, constraints=[eq], options={"ftol": 1e-14, "maxiter": 500})
        assert res.success
        np.testing.assert_allclose(T[k], res.x, atol=1e-5)
        np.testing.assert_allclose(E @ T[k], b[k], atol=1e-9)


def test_three_cables_have_the_unique_distribution(paper_robot):
    tri = Robot(name="tri", mass=2.0, exit_points=paper_robot.exit_points[:3], winch_radius=0.03,
                motor_inertia=4e-4, l0=1.5)
    U, b = _random_wrench_cases(tri, 20, 4)
    T, _ = control.distribute_tensions(U, b, 1.0)
    np.testing.assert_allclose(np.einsum("kia,ki->ka", U, T), b, atol=1e-9)


def test_infeasible_motion_is_refused_naming_time_and_cable(paper_robot):
    tr = trajectories.line(duration=0.15)  # peak acceleration ~26 m/s^2: cables cannot push
    t = sample_times(tr.duration, 1000.0)
    with pytest.raises(ConfigError, match=r"t = \d+\.\d+ s: .*cable \d \(motor\d\).*minimum tension 5 N"):
        control.feedforward(paper_robot, t, *tr.evaluate(t), t_min=5.0, coulomb=False, name="line")


def test_motion_above_the_exit_points_is_refused(paper_robot):
    tr = trajectories.waypoints(paper_robot.home, [[0.8, 0.9, 2.0]], [2.0])
    t = sample_times(tr.duration, 500.0)
    with pytest.raises(ConfigError, match=r"leaves the workspace.*not below the exit points"):
        control.feedforward(paper_robot, t, *tr.evaluate(t), t_min=5.0, coulomb=False, name="waypoints")


def test_default_gains_are_the_documented_numbers(paper_robot):
    g = control.default_gains(paper_robot)
    np.testing.assert_allclose(g.kp, 2.165, rtol=1e-3)
    np.testing.assert_allclose(g.kd, 0.1206, rtol=1e-3)


# ---------------------------------------------------------------------------------------------- sensors


def test_encoder_reading_is_rounded_to_the_count():
    enc = Encoder(150)
    assert enc.step == pytest.approx(2 * np.pi / 600)
    th = np.linspace(-3, 3, 10001)
    y = enc.measure(th, np.zeros_like(th))
    assert np.abs(y - th).max() <= enc.step / 2 + 1e-15
    np.testing.assert_allclose(y / enc.step, np.round(y / enc.step), atol=1e-9)


def test_resolver_noise_and_step():
    res = Resolver(bits=16, noise=1e-3)
    z = np.random.default_rng(0).standard_normal(200000)
    y = res.measure(np.full_like(z, 0.3), z)
    assert np.std(y - 0.3) == pytest.approx(1e-3, rel=0.02)
    np.testing.assert_allclose(y / res.step, np.round(y / res.step), atol=1e-6)


def test_effort_sensors():
    cs = CurrentSensor(np.array([0.3, 0.5]), noise=0.0)
    np.testing.assert_allclose(cs.measure(np.array([[0.3, -1.0]]), np.zeros((1, 2))), [[1.0, -2.0]])
    ts = TorqueSensor(noise=0.1)
    np.testing.assert_allclose(ts.measure(np.array([[1.0]]), np.array([[2.0]])), [[1.2]])


def test_calibration_error_has_the_requested_size(paper_robot):
    sizes = []
    for seed in range(10):
        true = perturb_geometry(paper_robot, 1e-3, np.random.default_rng(seed))
        sizes.append(np.concatenate([(true.exit_points - paper_robot.exit_points).ravel(),
                                     true.l0 - paper_robot.l0]))
    d = np.concatenate(sizes)
    assert np.std(d) == pytest.approx(1e-3, rel=0.15) and abs(np.mean(d)) < 3e-4
    assert perturb_geometry(paper_robot, 0.0, np.random.default_rng(0)) is paper_robot


# ------------------------------------------------------------------------------------------ closed loop


def _run(robot, traj, sensor, rate=1000.0, friction=False, seed=0, true_robot=None, **kw):
    eff = CurrentSensor(robot.torque_constant, 0.01)
    return simulate(robot, traj, sensor, eff, np.random.default_rng(seed),
                    SimulationSettings(rate=rate, friction=friction, **kw), true_robot=true_robot)


@pytest.fixture(scope="module")
def line_sim(paper_robot):
    return _run(paper_robot, trajectories.line(rest=0.2), Encoder(150))


def test_line_truth_is_consistent_tracks_and_stays_taut(line_sim, paper_robot):
    sim = line_sim
    assert sim.substeps == 10
    assert sim.max_abs_phi <= 1e-9
    for k in range(0, len(sim.t), 97):  # the model's own Φ and consistent_state agree with the truth
        assert np.abs(phi(paper_robot, np.concatenate([sim.p[k], sim.theta[k]]))).max() <= 1e-9
        q, qd = consistent_state(paper_robot, sim.p[k], sim.v[k])
        np.testing.assert_allclose(q[3:], sim.theta[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(qd[3:], sim.omega[k], rtol=0, atol=1e-12)
    assert sim.tension.min() >= 5.0 - 0.5
    assert sim.tracking_error.max() < 1e-3
    np.testing.assert_allclose(sim.p[-1], [1.0, 1.0, 1.5], atol=1e-3)
    # commanded currents are torque / k_t plus 0.01 A noise
    assert np.std(sim.effort - sim.torque / paper_robot.torque_constant) == pytest.approx(0.01, rel=0.05)


def test_encoder_log_is_quantised_to_the_count(line_sim):
    step = 2 * np.pi / 600
    d = np.diff(line_sim.theta_measured, axis=0)
    distinct = np.unique(np.round(np.abs(d[d != 0]), 12))
    assert distinct.size >= 1
    np.testing.assert_allclose(distinct / step, np.round(distinct / step), atol=1e-6)
    assert distinct.min() == pytest.approx(step)
    assert np.abs(line_sim.theta_measured - line_sim.theta).max() <= step / 2 + 1e-12


@pytest.mark.parametrize("kind", ["circle", "spiral"])
def test_paper_section5_trajectories_with_friction(kind, paper_robot):
    home = paper_robot.home
    traj = (trajectories.circle(home, approach=1.0, rest=0.1) if kind == "circle"
            else trajectories.spiral(home, duration=6.0, approach=1.0, rest=0.1))
    sim = _run(paper_robot, traj, Resolver(), rate=500.0, friction=True)
    assert sim.substeps == 20
    assert sim.max_abs_phi <= 1e-9
    # Coulomb friction flips at speed reversals a little before or after its compensation does; the
    # internal-force part of that mismatch is invisible to the PD loop, so tensions dip below the plan
    assert sim.tension.min() > 0.5 * 5.0
    assert sim.tracking_error.max() < 3e-3
    assert np.sqrt(np.mean(sim.tracking_error**2)) < 1e-3


def test_without_friction_the_truth_keeps_the_planned_minimum(paper_robot):
    sim = _run(paper_robot, trajectories.circle(paper_robot.home, approach=1.0, rest=0.1), Resolver(), rate=500.0)
    assert sim.tension.min() >= 5.0 - 0.05
    assert sim.tracking_error.max() < 1e-4


def test_same_seed_same_log_other_seed_other_noise(paper_robot):
    traj = trajectories.line(duration=0.8, rest=0.1)
    a = _run(paper_robot, traj, Resolver(), seed=5)
    b = _run(paper_robot, traj, Resolver(), seed=5)
    c = _run(paper_robot, traj, Resolver(), seed=6)
    for key in ("theta_measured", "effort", "p", "v", "tension"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    assert not np.array_equal(a.theta_measured, c.theta_measured)
    assert not np.array_equal(a.effort, c.effort)
    assert np.abs(a.p - c.p).max() < 1e-3  # same motion, different noise


def test_calibration_error_truth_uses_the_true_robot(paper_robot):
    true = perturb_geometry(paper_robot, 2e-3, np.random.default_rng(1))
    sim = _run(paper_robot, trajectories.line(duration=1.5, rest=0.2), Resolver(), true_robot=true)
    assert sim.true_robot is true
    assert sim.max_abs_phi <= 1e-9  # consistent with the true geometry ...
    q = np.concatenate([sim.p[-1], sim.theta[-1]])
    assert np.abs(phi(paper_robot, q)).max() > 1e-4  # ... and not with the nominal one
    assert sim.tension.min() > 0.0
    assert sim.tracking_error.max() < 1e-2


def test_progress_reports_every_sample_once(paper_robot):
    done = []
    traj = trajectories.line(duration=0.8, rest=0.05)
    sim = simulate(paper_robot, traj, Encoder(150), CurrentSensor(paper_robot.torque_constant),
                   np.random.default_rng(0), SimulationSettings(rate=500.0), progress=done.append)
    assert sum(done) == len(sim.t) and len(done) >= 50
