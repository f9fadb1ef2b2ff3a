"""Ground-truth simulator of a rigid-platform robot: pose trajectories, inverse dynamics with a tension distribution,
the PD loop of :mod:`cdpr_cli.core.simulation.control` and a minimal-coordinate plant, seen through
:mod:`cdpr_cli.core.simulation.sensors`.

Truth model: the projection method in minimal coordinates (as the point-mass truth, paper §4.2), here the
platform's centre-of-mass position r, velocity v, unit Euler parameters e and world angular velocity ω; θ, θ̇ follow
by inverse kinematics, so the cable constraints hold to round-off at every instant and ‖e‖ is renormalised after
every step. With the twist ẋ = [v; ω] (planar: [v_x; v_y; ω_z]), lever arms s_i = A (b_i − c), unit vectors
u_i = (r + s_i − a_i)/l_i and the cable Jacobian J_c (rows [u_iᵀ, (s_i × u_i)ᵀ]: l̇ = J_c ẋ),

    l̈ = J_c ẍ + h,  h_i = u_i · (ω × (ω × s_i)) + (‖ṗ_i‖² − (u_i · ṗ_i)²)/l_i,  ṗ_i = v + ω × s_i,
    platform:  M_p ẍ + C = w_g − J_cᵀ T,  M_p = blockdiag(m I, A J' Aᵀ),  C = [0; ω × A J' Aᵀ ω],  w_g = [m g; 0],
    motors:    J θ̈ = f_θ + ρ T,  θ̈ = l̈/ρ,  f_θ = τ − c θ̇ − τ_C,

so (M_p + J_cᵀ (J/ρ²) J_c) ẍ = w_g − C − J_cᵀ ((J/ρ²) h − f_θ/ρ), and T = (J θ̈ − f_θ)/ρ. RK4 with the torques held over
each control period (zero-order hold), as :class:`cdpr_cli.core.simulation.simulate.Plant`.

The controller's feed-forward is the inverse dynamics of the desired pose: the wrench J_cᵀ T = w_g − C − M_p ẍ_d is
met by tensions T ≥ t_min from :func:`cdpr_cli.core.simulation.control.distribute_tensions` (the structure matrix −J_cᵀ,
its
null space, Pott et al. 2009's minimum-norm solution); a pose that needs a cable below t_min is refused with its
time, pose and cable (outside the wrench-feasible workspace). τ_ff = J θ̈_d + c θ̇_d − ρ T_d (+ the nominal Coulomb
compensation), plus the PD of :class:`cdpr_cli.core.simulation.control.PDController` on the measured angles.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.core.simulation import trajectories as tr
from cdpr_cli.core.simulation.control import (
    PDController,
    coulomb_compensation,
    default_gains,
    distribute_tensions,
    motion_projector,
)
from cdpr_cli.core.simulation.sensors import AngleSensor, EffortSensor
from cdpr_cli.core.simulation.simulate import MotorFriction, SimulationSettings, perturb_geometry, sample_times
from cdpr_cli.errors import ConfigError, DivergenceError

PLANAR_DOF = np.array([0, 1, 5])  # of the twist [v; ω]: v_x, v_y, ω_z
TWIST_NAMES = {"planar": ("x", "y", "rotation about z"),
               "spatial": ("x", "y", "z", "rotation about x", "rotation about y", "rotation about z")}
SPAN_RCOND = 1e-6  # singular values of the structure matrix below this fraction of the largest: a lost DOF
SPATIAL_DOF = np.arange(6)
_EZ, _EX = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])


# ---------------------------------------------------------------------------------------------------------------
# Pose trajectories


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (broadcast): numpy.cross's axis handling costs more than the product at n = 8."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _rot(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) by ``angle`` (N,) about a fixed unit ``axis`` (Rodrigues)."""
    K = rg.skew(axis)
    c, s_ = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    return np.eye(3) + s_ * K + (1.0 - c) * (K @ K)


@dataclass(frozen=True)
class PoseTrajectory:
    """A desired platform motion: the platform origin's path ``position`` and an orientation path ``angles``, a
    :class:`~cdpr_cli.core.simulation.trajectories.Trajectory` whose three coordinates are (ψ, β, γ) in rad:

        R = Rz(ψ) Rx(β) Rz(γ − ψ),

    a tilt by β about the horizontal axis at azimuth ψ, then a turn by γ about z (β = 0: R = Rz(γ), the planar
    platform's φ = γ). Both paths are chains of rest-to-rest segments of the same durations (the quintic law of
    :mod:`cdpr_cli.core.simulation.trajectories`), so the platform starts and ends every segment at rest."""

    name: str
    position: tr.Trajectory
    angles: tr.Trajectory

    @property
    def duration(self) -> float:
        return self.position.duration

    def evaluate(self, t: np.ndarray | float):
        """p, v, a (N, 3) of the origin; R (N, 3, 3); ω, ω̇ (N, 3), world frame.

        ω = ψ̇ z + β̇ R1 x + (γ̇ − ψ̇) R1R2 z (R1 = Rz(ψ), R2 = Rx(β)) and ω̇ its derivative, term by term."""
        p, v, a = self.position.evaluate(t)
        ang, angd, angdd = self.angles.evaluate(t)
        psi, beta, gamma = ang.T
        R1, R2, R3 = _rot(_EZ, psi), _rot(_EX, beta), _rot(_EZ, gamma - psi)
        x1 = R1 @ _EX  # (N, 3)
        z2 = np.einsum("kab,kbc,c->ka", R1, R2, _EZ)
        d1, d2, d3 = angd[:, 0], angd[:, 1], angd[:, 2] - angd[:, 0]
        dd1, dd2, dd3 = angdd[:, 0], angdd[:, 1], angdd[:, 2] - angdd[:, 0]
        w1 = d1[:, None] * _EZ
        w = w1 + d2[:, None] * x1 + d3[:, None] * z2
        wd = (dd1[:, None] * _EZ + dd2[:, None] * x1 + dd3[:, None] * z2 + d2[:, None] * _cross(w1, x1)
              + d3[:, None] * _cross(w1 + d2[:, None] * x1, z2))
        return p, v, a, R1 @ R2 @ R3, w, wd


def _aligned(position: tr.Trajectory, stops: list[tuple[float, float, float]]) -> tr.Trajectory:
    """An angle trajectory with one line segment per position segment, from ``stops[k]`` to ``stops[k + 1]``."""
    return tr.Trajectory("angles", tuple(tr.Segment("line", seg.duration, start=stops[k], end=stops[k + 1])
                                         for k, seg in enumerate(position.segments)))


def tilted_circle(home, radius: float = 0.2, tilt: float = math.radians(10.0), duration: float = 4.0,
                  approach: float = tr.DEFAULT_APPROACH, rest: float = tr.DEFAULT_REST) -> PoseTrajectory:
    """:func:`cdpr_cli.core.simulation.trajectories.circle` about home with the platform tilted by ``tilt`` rad about
    the
    horizontal axis at the circle's phase ψ (R = Rz(ψ) Rx(β) Rz(−ψ)): the tilt builds up along the approach, turns
    with the circle (the platform wobbles, it does not spin) and is undone on the way back. Defaults: 0.2 m, 10°,
    4 s."""
    pos = tr.circle(home, radius=radius, duration=duration, approach=approach, rest=rest)
    b, two_pi = float(tilt), 2.0 * math.pi
    stops = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, b, 0.0), (two_pi, b, 0.0), (two_pi, 0.0, 0.0), (two_pi, 0.0, 0.0)]
    return PoseTrajectory("tilted-circle", pos, _aligned(pos, stops))


def rotating_line(start, end, rotation: float = math.radians(20.0), tilt: float = 0.0, duration: float = 2.0,
                  rest: float = tr.DEFAULT_REST) -> PoseTrajectory:
    """:func:`cdpr_cli.core.simulation.trajectories.line` from ``start`` to ``end`` while the platform turns by
    ``rotation`` rad
    about z (and tilts by ``tilt`` rad about x), rest to rest."""
    pos = tr.line(start, end, duration=duration, rest=rest)
    g, b = float(rotation), float(tilt)
    stops = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, b, g), (0.0, b, g)]
    return PoseTrajectory("rotating-line", pos, _aligned(pos, stops))



def rpy_matrix(rpy) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (rad, ROS's fixed-axis roll–pitch–yaw) for rows ``rpy`` (k, 3): (k, 3, 3)."""
    r = np.asarray(rpy, float).reshape(-1, 3)
    cr, sr, cp, sp, cy, sy = np.cos(r[:, 0]), np.sin(r[:, 0]), np.cos(r[:, 1]), np.sin(r[:, 1]), np.cos(r[:, 2]), \
        np.sin(r[:, 2])
    return np.stack([np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
                     np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
                     np.stack([-sp, cp * sr, cp * cr], -1)], -2)


def tilt_angles(R: np.ndarray, previous: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """(ψ, β, γ) of :class:`PoseTrajectory` with R = Rz(ψ) Rx(β) Rz(γ − ψ): ZXZ Euler angles (β = acos R₃₃, ψ from
    the third column, γ − ψ from the third row), ψ and γ taken within π of ``previous`` so a path between stops
    turns the short way; at β = 0, where ψ is free, ψ stays at the previous stop's."""
    beta = math.acos(min(1.0, max(-1.0, float(R[2, 2]))))
    if math.sin(beta) < 1e-12:
        psi, gamma = previous[0], math.atan2(R[1, 0], R[0, 0])
    else:
        psi = math.atan2(R[0, 2], -R[1, 2])
        gamma = psi + math.atan2(R[2, 0], R[2, 1])
    psi = previous[0] + math.remainder(psi - previous[0], 2.0 * math.pi)
    gamma = previous[2] + math.remainder(gamma - previous[2], 2.0 * math.pi)
    return psi, beta, gamma


def pose_waypoints(start, points, rpy, durations, dwell=None, rest: float = tr.DEFAULT_REST,
                   total: float | None = None, start_rpy=(0.0, 0.0, 0.0)) -> PoseTrajectory:
    """:func:`cdpr_cli.core.simulation.trajectories.waypoints` for the platform origin, its orientation moving with it
    from ``start_rpy`` through each waypoint's roll–pitch–yaw ``rpy`` (k, 3) rad (:func:`rpy_matrix`), linear in
    :func:`tilt_angles` along each segment under the same rest-to-rest law: every waypoint is reached at rest, in
    position and orientation at once."""
    pos = tr.waypoints(start, points, durations, dwell, rest=rest, total=total)
    dw = np.zeros(len(durations)) if dwell is None else np.asarray(dwell, float).reshape(-1)
    stop = tilt_angles(rpy_matrix(start_rpy)[0])
    stops = [stop, stop]
    for k, R in enumerate(rpy_matrix(rpy)):
        stop = tilt_angles(R, stop)
        stops += [stop, stop] if dw[k] > 0 else [stop]
    stops.append(stop)
    return PoseTrajectory("waypoints", pos, _aligned(pos, stops))

# ---------------------------------------------------------------------------------------------------------------
# Geometry in 3-D (a planar robot lives in z = 0)


@dataclass(frozen=True, eq=False)
class PlatformFrame:
    """The robot's constants in 3-D for the vectorised algebra: levers b_i − c (n, 3), exits (n, 3), J' (3, 3;
    planar: diag(1, 1, I_z), whose x, y entries the planar DOF never reach), gravity (3,), the DOF of the twist, and
    per-cable ρ, J, l0."""

    lever: np.ndarray
    exits: np.ndarray
    inertia: np.ndarray
    gravity: np.ndarray
    dof: np.ndarray
    mass: float
    rho: np.ndarray
    jm: np.ndarray
    l0: np.ndarray

    @classmethod
    def of(cls, robot: rg.RigidRobot) -> PlatformFrame:
        p, c = robot.platform, robot.cables
        lever = np.zeros((robot.n, 3))
        lever[:, : p.dim] = p.lever
        exits = np.array(c.exit_points, float)
        g = np.zeros(3)
        g[p.dim - 1] = -c.gravity
        if robot.kind == "spatial":
            inertia, dof = np.array(p.inertia, float), SPATIAL_DOF
        else:
            exits[:, 2] = 0.0
            inertia, dof = np.diag([1.0, 1.0, p.inertia[0, 0]]), PLANAR_DOF
        return cls(lever, exits, inertia, g, dof, float(p.mass), np.array(c.winch_radius, float),
                   np.array(c.motor_inertia, float), np.array(c.l0, float))


def _com_of(robot: rg.RigidRobot, p, v, a, R, w, wd):
    """The centre of mass's r, ṙ, r̈ (N, 3) of an origin motion: r = p + R c, ṙ = v + ω × Rc,
    r̈ = a + ω̇ × Rc + ω × (ω × Rc)."""
    c = np.zeros(3)
    c[: robot.platform.dim] = robot.platform.centre_of_mass
    rc = R @ c
    wr = _cross(w, rc)
    return p + rc, v + wr, a + _cross(wd, rc) + _cross(w, wr)


def cable_motion(fr: PlatformFrame, r, v, R, w, a=None, wd=None):
    """Cable lengths l, rates l̇, accelerations l̈ (N, n; l̈ None without ``a``), the cable Jacobian J_c (N, n, dof)
    and the velocity term h of l̈ = J_c ẍ + h, for centre-of-mass motions (r, v, a) and orientations (R, ω, ω̇)."""
    s_ = np.einsum("kab,ib->kia", R, fr.lever)
    d = r[:, None, :] + s_ - fr.exits
    l = np.linalg.norm(d, axis=-1)
    u = d / l[..., None]
    Jc = np.concatenate([u, _cross(s_, u)], axis=-1)[..., fr.dof]
    wb = w[:, None, :]
    ws = _cross(wb, s_)
    pd = v[:, None, :] + ws
    ld = np.einsum("kia,kia->ki", u, pd)
    h = np.einsum("kia,kia->ki", u, _cross(wb, ws)) + (np.einsum("kia,kia->ki", pd, pd) - ld * ld) / l
    ldd = None
    if a is not None:
        xdd = np.concatenate([a, wd], axis=1)[:, fr.dof]
        ldd = np.einsum("kid,kd->ki", Jc, xdd) + h
    return l, ld, ldd, Jc, h


def platform_terms(fr: PlatformFrame, R, w):
    """M_p (N, dof, dof), C (N, dof), w_g (dof,) of the platform equation M_p ẍ + C = w_g − J_cᵀ T."""
    N = len(R)
    Jw = R @ fr.inertia @ np.swapaxes(R, 1, 2)
    Mp = np.zeros((N, 6, 6))
    Mp[:, [0, 1, 2], [0, 1, 2]] = fr.mass
    Mp[:, 3:, 3:] = Jw
    C = np.zeros((N, 6))
    C[:, 3:] = _cross(w, np.einsum("kab,kb->ka", Jw, w))
    wg = np.concatenate([fr.mass * fr.gravity, np.zeros(3)])
    i = fr.dof
    return Mp[:, i][:, :, i], C[:, i], wg[i]


# ---------------------------------------------------------------------------------------------------------------
# Plant


class RigidPlant:
    """The true rigid-platform robot with its motor friction: accelerations and RK4 on the state
    x = [r (3), e (4), v (3), ω (3)] (centre of mass, Euler parameters, its velocity, world angular velocity)."""

    def __init__(self, robot: rg.RigidRobot, friction: MotorFriction) -> None:
        self.robot = robot
        self.friction = friction
        self.frame = fr = PlatformFrame.of(robot)
        self.spatial = robot.kind == "spatial"
        self._w = fr.jm / fr.rho**2  # J/ρ²
        self._wg = platform_terms(fr, np.eye(3)[None], np.zeros((1, 3)))[2]
        self._mp = platform_terms(fr, np.eye(3)[None], np.zeros((1, 3)))[0][0]  # the planar M_p (constant)

    def accelerations(self, x: np.ndarray, tau: np.ndarray):
        """(v̇, ω̇) (3, 3), θ̈ (n,), T (n,) at the state x under torques ``tau``: the algebra of :func:`cable_motion`
        and :func:`platform_terms` (the module docstring) written for one state, which the integrator calls 4 times
        per substep."""
        fr = self.frame
        r, v, w = x[:3], x[7:10], x[10:]
        R = rg.rotation(x[3:7])
        s_ = fr.lever @ R.T
        d = r + s_ - fr.exits
        l = np.sqrt((d * d).sum(axis=1))
        u = d / l[:, None]
        ws = _cross(w, s_)
        pd = v + ws
        ld = (u * pd).sum(axis=1)
        h = (u * _cross(w, ws)).sum(axis=1) + ((pd * pd).sum(axis=1) - ld * ld) / l
        Jc = np.concatenate([u, _cross(s_, u)], axis=1)
        f_th = tau - self.friction.torque((l - fr.l0) / fr.rho, ld / fr.rho)
        rhs = self._wg - (Jc.T @ (self._w * h - f_th / fr.rho))[fr.dof]
        if self.spatial:
            Jw = R @ fr.inertia @ R.T
            Mp = np.zeros((6, 6))
            Mp[[0, 1, 2], [0, 1, 2]] = fr.mass
            Mp[3:, 3:] = Jw
            rhs[3:] -= _cross(w, Jw @ w)
        else:
            Jc = Jc[:, fr.dof]
            Mp = self._mp
        xdd = np.linalg.solve(Mp + Jc.T @ (self._w[:, None] * Jc), rhs)
        thdd = (Jc @ xdd + h) / fr.rho
        full = np.zeros(6)
        full[fr.dof] = xdd
        return full[:3], full[3:], thdd, (fr.jm * thdd - f_th) / fr.rho

    def derivative(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        vd, wd, _, _ = self.accelerations(x, tau)
        e0, eps, w = x[3], x[4:7], x[10:]  # ė = ½ Eᵀ ω = ½ [−ε·ω; e0 ω − ε × ω]
        return np.concatenate([x[7:10], [-0.5 * (eps @ w)], 0.5 * (e0 * w - _cross(eps, w)), vd, wd])

    def step(self, x: np.ndarray, tau: np.ndarray, h: float, substeps: int) -> np.ndarray:
        """``substeps`` classic RK4 steps of ``h`` s with the torques held; e renormalised after each."""
        f = self.derivative
        for _ in range(substeps):
            k1 = f(x, tau)
            k2 = f(x + 0.5 * h * k1, tau)
            k3 = f(x + 0.5 * h * k2, tau)
            k4 = f(x + h * k3, tau)
            x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
            x[3:7] /= np.linalg.norm(x[3:7])
        return x


def state_of(robot: rg.RigidRobot, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The redundant (q, q̇) of :mod:`cdpr_cli.core.mechanics.rigid` of a plant state x (θ, θ̇ by inverse
    kinematics)."""
    e, w, d = x[3:7], x[10:], robot.platform.dim
    rot, w = (e, w) if robot.kind == "spatial" else (np.array([2.0 * math.atan2(e[3], e[0])]), w[2:])
    ac = rg.world_com(robot, rot)  # the plant carries the centre of mass; a Pose, the platform origin
    pose = rg.Pose(x[:d] - ac, rot, x[7 : 7 + d] - rg.cross(robot, w, ac), w)
    return rg.consistent_state(robot, pose)


# ---------------------------------------------------------------------------------------------------------------
# Inverse dynamics and the closed loop


@dataclass(frozen=True, eq=False)
class RigidPlan:
    """The desired motion at the sample times: motor θ_d, θ̇_d, θ̈_d (N, n), cable Jacobian J_c (N, n, dof),
    tensions T_d and feed-forward torques (N, n)."""

    theta: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    jacobian: np.ndarray
    tension: np.ndarray
    torque: np.ndarray


def _describe_pose(robot: rg.RigidRobot, p: np.ndarray, R: np.ndarray) -> str:
    pos = ", ".join(f"{x:.4g}" for x in p[: robot.platform.dim])
    if robot.kind == "planar":
        return f"p = [{pos}] m, φ = {math.degrees(math.atan2(R[1, 0], R[0, 0])):.3g}°"
    from scipy.spatial.transform import Rotation

    rv = np.degrees(Rotation.from_matrix(R).as_rotvec())
    return f"p = [{pos}] m, rotation vector [{rv[0]:.3g}, {rv[1]:.3g}, {rv[2]:.3g}]°"


def plan(robot: rg.RigidRobot, trajectory: PoseTrajectory, t: np.ndarray, *, t_min: float, coulomb: bool) -> RigidPlan:
    """Inverse dynamics of ``trajectory`` at times ``t`` on the nominal robot; :class:`ConfigError` naming the time, the
    pose and the cable when some cable would need less than ``t_min`` (outside the wrench-feasible workspace)."""
    fr = PlatformFrame.of(robot)
    p, v, a, R, w, wd = trajectory.evaluate(t)
    if robot.kind == "planar" and (np.abs(p[:, 2]).max() > 0 or np.abs(w[:, :2]).max() > 0):
        raise ConfigError(f"the {trajectory.name} trajectory leaves the plane of a planar robot (z = 0, rotation "
                          "about z only)")
    r, rd, rdd = _com_of(robot, p, v, a, R, w, wd)
    l, ld, ldd, Jc, _ = cable_motion(fr, r, rd, R, w, rdd, wd)
    Mp, C, wg = platform_terms(fr, R, w)
    xdd = np.concatenate([rdd, wd], axis=1)[:, fr.dof]
    wrench = wg - C - np.einsum("kab,kb->ka", Mp, xdd)
    _, sv, vt = np.linalg.svd(Jc)
    lost = sv[:, -1] < SPAN_RCOND * sv[:, 0]
    if np.any(lost):
        k = int(np.flatnonzero(lost)[0])
        raise ConfigError(
            f"the {trajectory.name} trajectory passes a singular pose: at {_describe_pose(robot, p[k], R[k])}, the "
            f"cable lengths do not change along {TWIST_NAMES[robot.kind][int(np.argmax(np.abs(vt[k, -1])))]}, so the "
            "cables cannot hold the platform", where=f"t = {t[k]:.4f} s",
            hint="keep the rotation smaller or the pose further from the workspace border")
    T, ok = distribute_tensions(Jc, wrench, t_min)
    if not np.all(ok):
        k = int(np.flatnonzero(~ok)[0])
        i = int(np.argmin(T[k]))
        raise ConfigError(
            f"the {trajectory.name} trajectory leaves the wrench-feasible workspace: cable {i + 1} "
            f"({robot.cables.motor_names[i]}) cannot be kept at or above the minimum tension {t_min:g} N (best "
            f"possible {T[k, i]:.4g} N) at {_describe_pose(robot, p[k], R[k])}",
            where=f"t = {t[k]:.4f} s",
            hint="slow the motion down, keep the pose further from the workspace border, or lower --min-tension",
        )
    theta, omega, alpha = (l - fr.l0) / fr.rho, ld / fr.rho, ldd / fr.rho
    c = robot.cables
    tau = fr.jm * alpha + c.viscous_friction * omega - fr.rho * T
    if coulomb:
        tau = tau + coulomb_compensation(c.coulomb_friction, omega, alpha)
    return RigidPlan(theta=theta, omega=omega, alpha=alpha, jacobian=Jc, tension=T, torque=tau)


@dataclass(frozen=True, eq=False)
class RigidSimulation:
    """The truth and the sensor readings of a rigid-platform run, one row per sample. Pose of the platform frame's
    origin: ``position`` (N, 3), ``quaternion`` (N, 4) (qw, qx, qy, qz), ``velocity`` (N, 3),
    ``angular_velocity`` (N, 3) world; motors as :class:`cdpr_cli.core.simulation.simulate.Simulation`. ``phi`` (N, n)
    is the
    cable constraints' residual (m²) and ``norm_error`` (N,) ‖e‖ − 1 of the redundant state :func:`state_of` gives."""

    t: np.ndarray
    theta_measured: np.ndarray
    effort: np.ndarray
    effort_kind: str
    torque: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    tension: np.ndarray
    position_desired: np.ndarray
    quaternion_desired: np.ndarray
    robot: rg.RigidRobot
    substeps: int
    phi: np.ndarray = field(repr=False)
    norm_error: np.ndarray = field(repr=False)

    def min_tension(self) -> tuple[float, float, int]:
        """(lowest true tension N, its time s, its cable index from 0)."""
        k, i = np.unravel_index(int(np.argmin(self.tension)), self.tension.shape)
        return float(self.tension[k, i]), float(self.t[k]), int(i)


def perturb_rigid_geometry(robot: rg.RigidRobot, sigma: float, rng: np.random.Generator) -> rg.RigidRobot:
    """The 'true' rigid robot of a calibration error: exit points and l0 as
    :func:`~cdpr_cli.core.simulation.simulate.perturb_geometry`, and the attachment points, off by N(0, σ²) per
    coordinate (σ in m); a planar robot's exit points stay in its plane. Always draws n·3 + n + n·dim normals."""
    cab = perturb_geometry(robot.cables, sigma, rng)
    db = rng.standard_normal(robot.platform.attachments.shape)
    if sigma == 0:
        return robot
    if robot.kind == "planar":
        a = cab.exit_points.copy()
        a[:, 2] = robot.cables.exit_points[:, 2]
        cab = cab.with_geometry(a, cab.l0)
    return rg.RigidRobot(cab, replace(robot.platform, attachments=robot.platform.attachments + sigma * db))


def simulate_rigid(
    robot: rg.RigidRobot,
    trajectory: PoseTrajectory,
    angle_sensor: AngleSensor,
    effort_sensor: EffortSensor,
    rng: np.random.Generator,
    settings: SimulationSettings = SimulationSettings(),
    progress: Callable[[int], None] | None = None,
    true_robot: rg.RigidRobot | None = None,
) -> RigidSimulation:
    """Run the closed loop on a rigid-platform robot, as :func:`cdpr_cli.core.simulation.simulate.simulate` on a point
    mass.

    At each sample the angle sensor reads the true θ(t_k), the PD of the measured angles plus the feed-forward
    planned at the period's middle gives τ_k, held while the truth is integrated to t_k+1. The robot starts at rest
    at the trajectory's first pose. ``rng`` supplies an (N, n) block of angle-noise, then of effort-noise normals.
    Raises :class:`ConfigError` outside the wrench-feasible workspace and :class:`DivergenceError` when a true
    cable goes slack. ``true_robot`` (a calibration error): the plant's geometry (exit and attachment points, l0),
    the plan and the controller keep ``robot``'s, as a real controller does with its nominal file.
    """
    t = sample_times(trajectory.duration, settings.rate)
    N, n = len(t), robot.n
    desired = plan(robot, trajectory, t, t_min=settings.min_tension, coulomb=False)
    ff = plan(robot, trajectory, t + 0.5 / settings.rate, t_min=settings.min_tension, coulomb=settings.friction)
    U_pinv = motion_projector(desired.jacobian)
    z_angle = rng.standard_normal((N, n))
    z_effort = rng.standard_normal((N, n))
    c = robot.cables
    friction = MotorFriction.of(c, settings.friction, ripple=np.asarray(settings.friction_ripple, float),
                                cogging=np.asarray(settings.friction_cogging, float),
                                epsilon=settings.friction_epsilon, phase=np.asarray(settings.friction_phase, float))
    plant = RigidPlant(robot if true_robot is None else true_robot, friction)
    fr = plant.frame
    gains = settings.gains if settings.gains is not None else default_gains(c)
    dt, m = settings.dt, settings.substeps

    p0, _, _, R0, _, _ = trajectory.evaluate(t[:1])
    r0, _, _ = _com_of(robot, p0, np.zeros((1, 3)), np.zeros((1, 3)), R0, np.zeros((1, 3)), np.zeros((1, 3)))
    x = np.concatenate([r0[0], rg.quaternion_of(R0[0]), np.zeros(6)])
    states = np.empty((N, 13))
    theta_m = np.empty((N, n))
    torque = np.empty((N, n))
    controller: PDController | None = None
    chunk = max(1, N // 100)
    for k in range(N):
        states[k] = x
        l = cable_motion(fr, x[None, :3], x[None, 7:10], rg.rotation(x[3:7])[None], x[None, 10:])[0][0]
        theta_m[k] = angle_sensor.measure((l - fr.l0) / fr.rho, z_angle[k])
        if controller is None:
            deadband = angle_sensor.step if settings.pd_deadband is None else settings.pd_deadband
            controller = PDController(gains, dt, desired.theta[0] - theta_m[0], c.winch_radius, deadband)
        torque[k] = controller(theta_m[k], desired.theta[k], ff.torque[k], desired.jacobian[k], U_pinv[k])
        if k + 1 < N:
            x = plant.step(x, torque[k], dt / m, m)
            if not np.all(np.isfinite(x)):
                raise DivergenceError("the simulated state is no longer finite", where=f"t = {t[k + 1]:.4f} s")
        if progress is not None and (k + 1) % chunk == 0:
            progress(chunk)
    if progress is not None and N % chunk:
        progress(N % chunk)
    return _result(plant.robot, plant, t, states, theta_m, torque, effort_sensor, z_effort, trajectory, m)


def _result(robot, plant, t, states, theta_m, torque, effort_sensor, z_effort, trajectory, substeps) -> RigidSimulation:
    """The truth of the plant states: origin pose and twist, motor angles and speeds, tensions, residuals."""
    fr = plant.frame
    R = np.stack([rg.rotation(e) for e in states[:, 3:7]])
    r, v, w = states[:, :3], states[:, 7:10], states[:, 10:]
    l, ld, _, _, _ = cable_motion(fr, r, v, R, w)
    c = np.zeros(3)
    c[: robot.platform.dim] = robot.platform.centre_of_mass
    rc = R @ c
    tension = np.stack([plant.accelerations(x, tau)[3] for x, tau in zip(states, torque, strict=True)])
    qs = [state_of(robot, x)[0] for x in states]
    phi = np.stack([rg.phi(robot, q)[: robot.n] for q in qs])
    norm_error = np.linalg.norm(states[:, 3:7], axis=1) - 1.0
    p_d, _, _, R_d, _, _ = trajectory.evaluate(t)
    sim = RigidSimulation(
        t=t, theta_measured=theta_m, effort=effort_sensor.measure(torque, z_effort), effort_kind=effort_sensor.kind,
        torque=torque, position=r - rc, quaternion=states[:, 3:7].copy(), velocity=v - _cross(w, rc),
        angular_velocity=w, theta=(l - fr.l0) / fr.rho, omega=ld / fr.rho, tension=tension, position_desired=p_d,
        quaternion_desired=rg.quaternion_of(R_d), robot=robot, substeps=substeps, phi=phi, norm_error=norm_error,
    )
    t_low, t_at, i_low = sim.min_tension()
    if t_low <= 0.0:
        raise DivergenceError(
            f"cable {i_low + 1} ({robot.cables.motor_names[i_low]}) went slack in the simulation (tension "
            f"{t_low:.3g} N); the rigid-cable model no longer holds",
            where=f"t = {t_at:.4f} s", hint="raise --min-tension or slow the motion down",
        )
    return sim
