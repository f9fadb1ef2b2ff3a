"""Rigid platforms (issue 25): the Euler-parameter model against Euler's equations, energy, the three formulations
against each other and against the simulator's minimal-coordinate plant, the simulator's truth, the tension
distribution and its refusal, and the robot-file checks."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cdpr_cli.config import load_robot
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation import rigid as rs
from cdpr_cli.core.simulation.sensors import Resolver, TorqueSensor
from cdpr_cli.core.simulation.simulate import MotorFriction, SimulationSettings
from cdpr_cli.errors import ConfigError
from cdpr_cli.rigid_config import load_any_robot

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"
FORMS = (UdwadiaKalaba(), UdwadiaKalabaPhohomsiri(), Penalty())


@pytest.fixture(scope="module")
def spatial() -> rg.RigidRobot:
    return load_any_robot(SPATIAL)


@pytest.fixture(scope="module")
def planar() -> rg.RigidRobot:
    return load_any_robot(PLANAR)


def _asymmetric(robot: rg.RigidRobot) -> rg.RigidRobot:
    """The robot with a full (non-diagonal) inertia and a centre of mass off the origin on every axis."""
    p = robot.platform
    if robot.kind == "spatial":
        J = np.array([[0.04, 0.002, -0.003], [0.002, 0.045, 0.001], [-0.003, 0.001, 0.05]])
        return replace(robot, platform=replace(p, inertia=J, centre_of_mass=[0.01, -0.02, -0.03]))
    return replace(robot, platform=replace(p, centre_of_mass=[0.015, -0.01]))


def _moving_state(robot: rg.RigidRobot) -> tuple[np.ndarray, np.ndarray]:
    if robot.kind == "spatial":
        e = np.array([1.0, 0.05, -0.1, 0.08])
        pose = rg.Pose(robot.cables.home + [0.1, -0.2, 0.1], e / np.linalg.norm(e), [0.3, -0.2, 0.4], [0.5, -0.3, 0.8])
    else:
        pose = rg.Pose(robot.cables.home[:2] + [0.1, -0.1], [0.1], [0.2, -0.3], [0.7])
    return rg.consistent_state(robot, pose)


# ---- the model ---------------------------------------------------------------------------------------------------


def test_free_spatial_body_follows_eulers_equations():
    """No cables: a forced asymmetric body in Euler parameters (UK, tight Baumgarte-free integration) against
    J'ω̇' + ω' × J'ω' = n', Ṙ = R ω̃' integrated separately; the rotation matrices agree to 1e-9 over 2 s."""
    J = np.array([[0.02, 0.001, -0.002], [0.001, 0.035, 0.003], [-0.002, 0.003, 0.05]])
    cables = Robot(name="free", mass=2.0, exit_points=np.zeros((0, 3)), winch_radius=[], motor_inertia=[], l0=[],
                   gravity=0.0)
    free = rg.RigidRobot(cables, rg.RigidPlatform("spatial", 2.0, J, [0.0, 0.0, 0.0], np.zeros((0, 3))))

    def torque(t):
        return np.array([0.1 * np.sin(2 * t), 0.05 * np.cos(3 * t), 0.02])

    form = UdwadiaKalaba(chi=10.0, phi=10.0)

    def rhs(t, x):
        q, qd = x[:7], x[7:]
        f = rg.generalized_forces(free, q, qd, np.zeros(0), torque=torque(t))
        return np.concatenate([qd, rg.dynamics(form, free, q, qd, f).qdd])

    def euler(t, x):
        R, w = x[:9].reshape(3, 3), x[9:]
        return np.concatenate([(R @ rg.skew(w)).ravel(), np.linalg.solve(J, torque(t) - np.cross(w, J @ w))])

    w0 = np.array([1.0, -2.0, 0.5])  # body frame
    e0 = np.array([1.0, 0.2, -0.1, 0.3]) / np.linalg.norm([1.0, 0.2, -0.1, 0.3])
    q0, qd0 = rg.consistent_state(free, rg.Pose(np.zeros(3), e0, np.zeros(3), rg.rotation(e0) @ w0))
    kw = dict(method="DOP853", rtol=1e-11, atol=1e-12, t_eval=[0.5, 1.0, 2.0])
    a = solve_ivp(rhs, (0, 2), np.concatenate([q0, qd0]), **kw)
    b = solve_ivp(euler, (0, 2), np.concatenate([rg.rotation(e0).ravel(), w0]), **kw)
    for k in range(3):
        e = a.y[3:7, k]
        assert abs(np.linalg.norm(e) - 1.0) < 1e-10
        assert np.abs(rg.rotation(e / np.linalg.norm(e)) - b.y[:9, k].reshape(3, 3)).max() < 1e-9
        assert np.abs(2.0 * rg.g_matrix(e) @ a.y[10:14, k] - b.y[9:, k]).max() < 1e-8  # ω' = 2 G ė


def test_rotation_derivative_is_the_gradient_of_A_b():
    rng = np.random.default_rng(3)
    e, b = rng.normal(size=4), rng.normal(size=(5, 3))
    J, h = rg.rotation_derivative(e, b), 1e-6
    for k in range(4):
        d = np.zeros(4)
        d[k] = h
        num = (b @ rg.rotation(e + d).T - b @ rg.rotation(e - d).T) / (2 * h)
        assert np.abs(num - J[:, :, k]).max() < 1e-8
    assert np.allclose(0.5 * J @ e, b @ rg.rotation(e).T, atol=1e-14)


@pytest.mark.parametrize("kind", ["spatial", "planar"])
def test_the_three_formulations_and_the_plant_give_one_acceleration(kind, spatial, planar):
    """At a consistent moving state: UK and UKP to round-off, the penalty converging as 1/α, and the simulator's
    minimal-coordinate plant (an independent derivation) to 1e-9; tensions alike."""
    robot = _asymmetric(spatial if kind == "spatial" else planar)
    q, qd = _moving_state(robot)
    assert np.abs(rg.phi(robot, q)).max() < 1e-13 and np.abs(rg.phi_q(robot, q) @ qd).max() < 1e-13
    tau = -0.4 + 0.05 * np.arange(robot.n)
    f = rg.generalized_forces(robot, q, qd, tau)
    uk, ukp, pen = (rg.dynamics(F, robot, q, qd, f) for F in FORMS)
    pen_hi = rg.dynamics(Penalty(alpha=1e10), robot, q, qd, f)
    scale = np.abs(uk.qdd).max()
    assert np.abs(ukp.qdd - uk.qdd).max() < 1e-12 * scale
    assert np.abs(pen.qdd - uk.qdd).max() < 1e-6 * scale
    assert np.abs(pen_hi.qdd - uk.qdd).max() < 1e-9 * scale
    T = rg.tensions(robot, q, uk.lam)
    assert np.allclose(rg.tensions(robot, q, ukp.lam), T, rtol=1e-11)
    assert np.allclose(rg.tensions(robot, q, pen_hi.lam), T, rtol=1e-8)
    assert np.allclose(rg.tensions(robot, q, rg.ideal_multipliers(robot, q, qd, f)), T, rtol=1e-9)

    plant = rs.RigidPlant(robot, MotorFriction.of(robot.cables, coulomb=False))
    r, rot, _ = rg.split(robot, q)
    rd, rotd, _ = rg.split(robot, qd)
    if kind == "spatial":
        x = np.concatenate([r, rot, rd, 2.0 * rg.e_matrix(rot) @ rotd])
    else:
        x = np.concatenate([r, [0.0], [math.cos(rot[0] / 2), 0.0, 0.0, math.sin(rot[0] / 2)], rd, [0.0], [0, 0],
                            rotd])
    vd, wd, thdd, T_plant = plant.accelerations(x, tau)
    d = robot.platform.dim
    assert np.abs(vd[:d] - uk.qdd[:d]).max() < 1e-9 * scale
    ang = 2.0 * rg.e_matrix(rot) @ uk.qdd[3:7] if kind == "spatial" else uk.qdd[2:3]
    assert np.abs((wd if kind == "spatial" else wd[2:]) - ang).max() < 1e-9 * scale
    assert np.abs(thdd - uk.qdd[-robot.n :]).max() < 1e-9 * scale
    assert np.allclose(T_plant, T, rtol=1e-9)
    assert np.all(T > 0)


@pytest.mark.parametrize("kind", ["spatial", "planar"])
def test_energy_of_an_unforced_frictionless_constrained_motion_is_conserved(kind, spatial, planar):
    """Zero motor torques, no friction, gravity on: ½q̇ᵀMq̇ − m g·r is constant (UKP, the singular-M formulation)."""
    robot = _asymmetric(spatial if kind == "spatial" else planar)
    robot = replace(robot, cables=replace(robot.cables, viscous_friction=np.zeros(robot.n)))
    q0, qd0 = _moving_state(robot)
    form = UdwadiaKalabaPhohomsiri(chi=10.0, phi=10.0)
    s = robot.s

    def rhs(t, x):
        f = rg.generalized_forces(robot, x[:s], x[s:], np.zeros(robot.n))
        return np.concatenate([x[s:], rg.dynamics(form, robot, x[:s], x[s:], f).qdd])

    def energy(x):
        return rg.kinetic_energy(robot, x[:s], x[s:]) + rg.potential_energy(robot, x[:s])

    x0 = np.concatenate([q0, qd0])
    sol = solve_ivp(rhs, (0, 0.5), x0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=[0.25, 0.5])
    e0 = energy(x0)
    kinetic0 = rg.kinetic_energy(robot, q0, qd0)
    for x in sol.y.T:
        assert abs(energy(x) - e0) < 1e-8 * kinetic0
        assert np.abs(rg.phi(robot, x[:s])).max() < 1e-9
    assert abs(rg.kinetic_energy(robot, sol.y[:s, -1], sol.y[s:, -1]) - kinetic0) > 1e-3 * kinetic0  # it did move


def test_plant_conserves_energy(spatial):
    """The simulator's truth (RK4 in minimal coordinates), unforced and frictionless: energy drift below 1e-7."""
    robot = _asymmetric(spatial)
    robot = replace(robot, cables=replace(robot.cables, viscous_friction=np.zeros(robot.n)))
    plant = rs.RigidPlant(robot, MotorFriction.of(robot.cables, coulomb=False))
    q0, qd0 = _moving_state(robot)
    x = np.concatenate([q0[:7], qd0[:3], 2.0 * rg.e_matrix(q0[3:7]) @ qd0[3:7]])

    def energy(x):
        q, qd = rs.state_of(robot, x)
        return rg.kinetic_energy(robot, q, qd) + rg.potential_energy(robot, q)

    e0 = energy(x)
    x = plant.step(x, np.zeros(robot.n), 2e-3, 150)
    assert abs(energy(x) - e0) < 1e-7 * rg.kinetic_energy(robot, q0, qd0)


# ---- the simulator -------------------------------------------------------------------------------------------------

FAST = SimulationSettings(rate=200.0, max_substep=5e-3, friction=False)


def test_spatial_simulation_tracks_a_tilted_circle_with_bounded_drift(spatial):
    traj = rs.tilted_circle(spatial.cables.home, radius=0.2, tilt=math.radians(10), duration=1.5, approach=0.5,
                            rest=0.1)
    sim = rs.simulate_rigid(spatial, traj, Resolver(), TorqueSensor(), np.random.default_rng(0), FAST)
    assert sim.quaternion.shape == (len(sim.t), 4) and sim.angular_velocity.shape == (len(sim.t), 3)
    assert np.abs(sim.norm_error).max() < 1e-12
    assert np.abs(sim.phi).max() < 1e-12
    assert np.linalg.norm(sim.position - sim.position_desired, axis=1).max() < 1e-3
    cos_half = np.abs(np.einsum("ij,ij->i", sim.quaternion, sim.quaternion_desired))
    assert np.degrees(2 * np.arccos(np.minimum(cos_half, 1.0))).max() < 0.1
    # the tilt really happened, and the truth's angular velocity is the quaternion's derivative
    assert np.degrees(2 * np.arccos(sim.quaternion[:, 0].min())) > 9.0
    qdot = np.gradient(sim.quaternion, sim.t, axis=0)
    w_fd = 2.0 * np.einsum("kij,kj->ki", np.stack([rg.e_matrix(e) for e in sim.quaternion]), qdot)
    assert np.abs(w_fd - sim.angular_velocity)[5:-5].max() < 0.02 * np.abs(sim.angular_velocity).max()
    assert sim.min_tension()[0] > 0.0


def test_planar_simulation_tracks_a_rotating_line(planar):
    h = planar.cables.home
    traj = rs.rotating_line(h - [0.2, 0.1, 0.0], h + [0.2, 0.1, 0.0], rotation=math.radians(15), duration=1.0,
                            rest=0.1)
    sim = rs.simulate_rigid(planar, traj, Resolver(), TorqueSensor(), np.random.default_rng(1), FAST)
    assert np.abs(sim.position[:, 2]).max() == 0.0 and np.abs(sim.angular_velocity[:, :2]).max() == 0.0
    assert np.abs(sim.phi).max() < 1e-12
    assert np.linalg.norm(sim.position - sim.position_desired, axis=1).max() < 1e-3
    yaw = 2 * np.arctan2(sim.quaternion[:, 3], sim.quaternion[:, 0])
    assert abs(np.degrees(yaw[-1]) - 15.0) < 0.1


def test_tension_distribution_keeps_every_cable_above_t_min_on_a_tilted_circle(spatial):
    traj = rs.tilted_circle(spatial.cables.home, radius=0.3, tilt=math.radians(10), duration=4.0)
    t = np.linspace(0.0, traj.duration, 401)
    plan = rs.plan(spatial, traj, t, t_min=5.0, coulomb=False)
    assert plan.tension.min() >= 5.0 - 1e-9
    assert plan.tension.max() > 20.0  # not trivially at t_min: the platform's weight and motion are carried
    # the tensions meet the required wrench: J_cᵀ T = w_g − C − M_p ẍ_d, checked here through the plant at rest
    still = rs.tilted_circle(spatial.cables.home, radius=0.3, tilt=math.radians(10), duration=4.0, rest=0.5)
    p0 = rs.plan(spatial, still, np.array([0.0]), t_min=5.0, coulomb=False)
    fr = rs.PlatformFrame.of(spatial)
    _, _, wg = rs.platform_terms(fr, np.eye(3)[None], np.zeros((1, 3)))
    assert np.allclose(p0.jacobian[0].T @ p0.tension[0], wg, atol=1e-9)


def test_a_pose_outside_the_wrench_feasible_workspace_is_refused_naming_time_pose_and_cable(spatial):
    h = spatial.cables.home
    traj = rs.rotating_line(h, h + [1.0, 0.8, 0.6], tilt=math.radians(20), duration=2.0)
    with pytest.raises(ConfigError) as exc:
        rs.plan(spatial, traj, np.linspace(0, traj.duration, 201), t_min=5.0, coulomb=False)
    msg = str(exc.value)
    assert "wrench-feasible workspace" in msg and "t = " in msg and "p = [" in msg and "rotation vector" in msg
    assert "cable " in msg and "(motor" in msg and "\n" not in msg


def test_a_singular_pose_is_refused_naming_the_lost_direction(spatial):
    h = spatial.cables.home
    traj = rs.rotating_line(h, h + [0.3, 0.0, 0.0], rotation=math.radians(90), duration=2.0)
    with pytest.raises(ConfigError, match=r"^t = 2.49\d* s: .* singular pose: at p = \[.*rotation vector .*, the "
                       r"cable lengths do not change along rotation about z"):
        rs.plan(spatial, traj, np.linspace(0, traj.duration, 201), t_min=5.0, coulomb=False)


def test_planar_trajectory_must_stay_in_the_plane(planar):
    with pytest.raises(ConfigError, match="plane"):
        rs.plan(planar, rs.tilted_circle(planar.cables.home, tilt=0.1), np.linspace(0, 1, 5), t_min=1.0,
                coulomb=False)


# ---- robot files ----------------------------------------------------------------------------------------------------


def test_rigid_robot_files_load(spatial, planar):
    assert (spatial.kind, spatial.n, spatial.s, spatial.n_constraints) == ("spatial", 8, 15, 9)
    assert (planar.kind, planar.n, planar.s, planar.n_constraints) == ("planar", 4, 7, 4)
    np.testing.assert_allclose(spatial.platform.inertia, np.diag([0.04, 0.045, 0.05]))
    # l0 defaults to the cable length at home: Φ = 0 at the home pose
    for robot in (spatial, planar):
        rot = [1.0, 0, 0, 0] if robot.kind == "spatial" else [0.0]
        q, _ = rg.consistent_state(robot, rg.Pose(robot.cables.home, rot))
        np.testing.assert_allclose(rg.split(robot, q)[2], 0.0, atol=1e-12)


def test_point_mass_files_are_read_as_before():
    a, b = load_robot(ROBOTS / "box8.toml"), load_any_robot(ROBOTS / "box8.toml")
    assert isinstance(b, Robot) and b.mass == a.mass
    assert np.array_equal(a.exit_points, b.exit_points) and np.array_equal(a.l0, b.l0)


def test_point_mass_loader_refuses_a_rigid_platform_in_one_line():
    with pytest.raises(ConfigError) as exc:
        load_robot(SPATIAL)
    msg = str(exc.value)
    assert "spatial8.toml" in msg and "rigid platform" in msg and "orientation" in msg and "\n" not in msg


def _variant(tmp_path, src: Path, old: str, new: str, count: int = 1) -> Path:
    text = src.read_text(encoding="utf-8")
    assert old in text, old
    out = tmp_path / "bad.toml"
    out.write_text(text.replace(old, new, count), encoding="utf-8")
    return out


@pytest.mark.parametrize("src, old, new, expect", [
    (SPATIAL, "inertia = [0.04, 0.045, 0.05]", "inertia = [0.04, 0.0, 0.05]",
     "platform.inertia: the inertia is singular"),
    (SPATIAL, "inertia = [0.04, 0.045, 0.05]", "inertia = [0.01, 0.01, 0.05]", "triangle inequality"),
    (SPATIAL, "inertia = [0.04, 0.045, 0.05]", "inertia = [[0.04, 0.01, 0], [0, 0.045, 0], [0, 0, 0.05]]",
     "not symmetric"),
    (SPATIAL, "inertia = [0.04, 0.045, 0.05]", "inertia = 0.04", "3x3 matrix"),
    (PLANAR, "inertia = 6.25e-3", "inertia = [6.25e-3, 1, 1]", "one number"),
    (SPATIAL, "[platform]", "[end_effector]\nmass = 3.0\n\n[platform]", "both [end_effector]"),
    (SPATIAL, "attachment = [0.15, -0.15, 0.15]\n", "", "cable[1].attachment: a cable of a rigid platform needs"),
    (PLANAR, "attachment = [-0.1, 0.05]", "attachment = [-0.1, 0.05, 0.2]", "cable[1].attachment: z = 0.2 m"),
    (PLANAR, "exit_point = [0.0, 2.0, 0.0]", "exit_point = [0.0, 2.0, 0.5]", "cable[1].exit_point: z = 0.5 m"),
    (SPATIAL, "mass = 3.0", "mass = 3e6", "platform.mass"),
    (SPATIAL, 'kind = "spatial"', 'kind = "cubic"', "platform.kind"),
    (SPATIAL, "attachment = [0.15, -0.15, 0.15]\n", "attachment = [0.15, -0.15, 0.15]\npulley = {radius = 0.03, "
     "axis = [0.0, 0.0, 1.0]}\n", "cable[1].pulley: pulleys are not modelled on a rigid platform"),
])
def test_bad_rigid_robot_files_are_refused_in_one_line(tmp_path, src, old, new, expect):
    with pytest.raises(ConfigError) as exc:
        load_any_robot(_variant(tmp_path, src, old, new))
    msg = str(exc.value)
    assert expect in msg and "bad.toml" in msg and "\n" not in msg


def test_attachments_at_one_point_or_on_a_line_are_refused(tmp_path):
    text = SPATIAL.read_text(encoding="utf-8")
    one = re.sub(r"attachment = \[[^\]]*\]", "attachment = [0.0, 0.0, 0.0]", text)
    (tmp_path / "one.toml").write_text(one, encoding="utf-8")
    with pytest.raises(ConfigError, match="every attachment point is at one point"):
        load_any_robot(tmp_path / "one.toml")
    k = iter(range(100))
    line = re.sub(r"attachment = \[[^\]]*\]", lambda m: f"attachment = [{0.02 * next(k) - 0.07}, 0.0, 0.0]", text)
    (tmp_path / "line.toml").write_text(line, encoding="utf-8")
    with pytest.raises(ConfigError, match="on one line"):
        load_any_robot(tmp_path / "line.toml")


def test_cables_that_cannot_span_the_dof_are_refused(tmp_path):
    text = PLANAR.read_text(encoding="utf-8")
    # every cable's line through the platform's centre: nothing turns it (rotation about z is not spanned)
    for old, new in (("[-0.1, 0.05]", "[-0.0707107, 0.0707107]"), ("[0.1, 0.05]", "[0.0707107, 0.0707107]"),
                     ("[0.1, -0.05]", "[0.0707107, -0.0707107]"), ("[-0.1, -0.05]", "[-0.0707107, -0.0707107]")):
        text = text.replace(f"attachment = {old}", f"attachment = {new}")
    text = text.replace("centre_of_mass = [0.0, -0.01]", "centre_of_mass = [0.0, 0.0]")
    (tmp_path / "c.toml").write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match="do not change along rotation about z"):
        load_any_robot(tmp_path / "c.toml")
    five = SPATIAL.read_text(encoding="utf-8").split("[[cable]]")
    (tmp_path / "five.toml").write_text("[[cable]]".join(five[:6]), encoding="utf-8")
    with pytest.raises(ConfigError, match="5 cables cannot span the 6 degrees of freedom"):
        load_any_robot(tmp_path / "five.toml")


def test_attachment_without_a_platform_is_refused(tmp_path):
    path = _variant(tmp_path, ROBOTS / "box8.toml", 'exit_point = [0.0, 0.0, 2.5]',
                    'exit_point = [0.0, 0.0, 2.5]\nattachment = [0.1, 0.0, 0.0]')
    with pytest.raises(ConfigError, match=r"cable\[1\].attachment: an attachment point needs a rigid platform"):
        load_any_robot(path)


def _suspended_toml() -> str:
    """A suspended spatial robot (CoGiRo-like): two exit points atop each of four posts of a 4 × 3 × 2.5 m frame, the
    cables crossing to the top corners of a 0.3 m platform."""
    home, h = np.array([2.0, 1.5, 1.0]), 0.15
    lines = ['[robot]', 'name = "suspended8"', 'home = [2.0, 1.5, 1.0]', '', '[platform]', 'kind = "spatial"',
             'mass = 3.0', 'inertia = [0.04, 0.045, 0.05]', 'centre_of_mass = [0.0, 0.0, -0.05]']
    for k, post in enumerate(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])):
        d = np.sign(home[:2] - post)
        for j, e in enumerate(([post[0] + 0.2 * d[0], post[1], 2.5], [post[0], post[1] + 0.2 * d[1], 2.5])):
            c = np.sign(np.array(e[:2]) - home[:2]) * h
            a = [-c[0], c[1], h] if j == 0 else [c[0], -c[1], h]
            lines += ['', '[[cable]]', f'name = "m{2 * k + j + 1}"', f"exit_point = {[float(x) for x in e]}",
                      f"attachment = {[float(x) for x in a]}", "winch_radius = 0.036", "motor_inertia = 5.12e-4"]
    return "\n".join(lines) + "\n"


def test_a_suspended_spatial_platform_is_simulated(tmp_path):
    path = tmp_path / "suspended8.toml"
    path.write_text(_suspended_toml(), encoding="utf-8")
    robot = load_any_robot(path)
    assert np.all(robot.cables.exit_points[:, 2] == 2.5)  # every cable pulls up: gravity keeps them taut
    traj = rs.tilted_circle(robot.cables.home, radius=0.2, tilt=math.radians(3), duration=3.0, approach=1.0,
                            rest=0.1)
    # the platform's 3 kg share out to a few newtons a cable: a lower floor than the fully constrained frame's
    sim = rs.simulate_rigid(robot, traj, Resolver(), TorqueSensor(), np.random.default_rng(2),
                            replace(FAST, min_tension=1.0))
    assert np.linalg.norm(sim.position - sim.position_desired, axis=1).max() < 1e-3
    assert sim.min_tension()[0] > 0.0 and np.abs(sim.phi).max() < 1e-12
