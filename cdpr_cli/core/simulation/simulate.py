"""Ground-truth simulator: the true robot under a sampled-data controller, seen through sensor models.

Truth model (paper §4.2: the reference system is the projection-matrix method, eqs 5–7). The state is
the minimal coordinates z = p, ż = ṗ; θ, θ̇ follow by inverse kinematics, so Φ = 0 and Φ̇ = 0 hold to
round-off at every instant. p̈ solves M̄ p̈ = f̄ with

    M̄ = m I + Σ (J_i/r_i²) u_i u_iᵀ,
    f̄ = −m g e_z + Σ u_i (f_θ,i − J_i ḋ_i)/r_i,   ḋ_i = (|ṗ|² − (u_i·ṗ)²)/(l_i r_i)  (the θ rows of Ṫż),
    f_θ,i = τ_i − c_i θ̇_i − τ_C,i(θ_i, θ̇_i),

exactly :meth:`cdpr_cli.core.mechanics.formulations.Projection.accelerations` (a test checks it), written out
in scalar floating-point arithmetic for speed: :class:`Plant` integrates it with classic RK4 at
substeps h ≤ ``max_substep`` (0.1 ms) while the motor torques are held constant over each control
period (zero-order hold; the control period is the sample period). Tensions T = 2 l λ with
λ = (J θ̈ − f_θ)/(2 r l) (ERRATA preamble), i.e. T = (J θ̈ − f_θ)/r.

Friction of the true motors (:class:`MotorFriction`, paper §5.4): Coulomb friction whose level
ripples with the cogging of the motor, F_C(θ) = F̄_C (1 + ρ sin(N_c θ)), ρ = 1/6 so that F̄_C = 0.18 N m
varies between 0.15 and 0.21 N m, with N_c = 48 cogging periods per revolution (the least common
multiple of slots and poles of a common 12-slot/16-pole servo motor; the period count sets how fast
the ripple is at a given speed, and so how much of it the motion filters out), times a smooth sign
tanh(θ̇/ε), ε = 0.01 rad/s; plus viscous friction c θ̇ from the robot file. ε is Coulomb-like (99.5 % of
F_C above 3ε = 0.03 rad/s, far below the speeds of the motions) yet keeps RK4 stable at 0.1 ms: near
θ̇ = 0 the friction acts as a damper F_C/ε, whose largest Cartesian rate on the paper robot is
5.7e3 1/s at home and 9.5e3 1/s near the corners of the workspace, so h·|λ| ≤ 0.95 < 2.78 (RK4's
real-axis stability limit).

Control and sensors: :mod:`cdpr_cli.core.simulation.control`, :mod:`cdpr_cli.core.simulation.sensors`. The controller
uses
the nominal robot; the truth may use a perturbed one (:func:`perturb_geometry`, calibration error).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cdpr_cli.core.mechanics.model import cable_geometry, inverse_kinematics, length_curvature
from cdpr_cli.core.mechanics.pulleys import scalar_cable
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation.control import (
    PDController,
    PDGains,
    default_gains,
    feedforward,
    motion_projector,
    motor_motion,
)
from cdpr_cli.core.simulation.sensors import AngleSensor, EffortSensor
from cdpr_cli.core.simulation.trajectories import Trajectory
from cdpr_cli.errors import ConfigError, DivergenceError

State = tuple[float, float, float, float, float, float]  # (x, y, z, ẋ, ẏ, ż)


@dataclass(frozen=True, eq=False)
class MotorFriction:
    """Friction torque of the true motors: τ_fr = c θ̇ + F̄_C (1 + ripple·sin(cogging·θ + phase)) tanh(θ̇/epsilon).

    ``coulomb`` (n,) is the average Coulomb level F̄_C, ``viscous`` (n,) the coefficient c (N m s/rad);
    ``coulomb`` all zero disables the Coulomb part (the viscous part is the robot model's own). ``ripple``,
    ``cogging`` and ``phase`` are one value for every motor or one per motor (a robot file's ``[cogging]``).
    """

    coulomb: np.ndarray
    viscous: np.ndarray
    ripple: float | np.ndarray = 1.0 / 6.0
    cogging: int | np.ndarray = 48
    epsilon: float = 0.01
    phase: float | np.ndarray = 0.0

    @classmethod
    def of(cls, robot: Robot, coulomb: bool = True, **kw: float) -> MotorFriction:
        fc = robot.coulomb_friction if coulomb else np.zeros(robot.n)
        return cls(coulomb=np.array(fc, float), viscous=np.array(robot.viscous_friction, float), **kw)

    @property
    def has_coulomb(self) -> bool:
        return bool(np.any(self.coulomb != 0))

    def torque(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """τ_fr(θ, θ̇), vectorised; subtracted from the motor torque in f_θ."""
        level = self.coulomb * (1.0 + self.ripple * np.sin(self.cogging * theta + self.phase))
        return self.viscous * omega + level * np.tanh(omega / self.epsilon)


class Plant:
    """The true robot with its motor friction; accelerations and RK4 on (p, ṗ)."""

    def __init__(self, robot: Robot, friction: MotorFriction) -> None:
        self.robot = robot
        self.friction = friction
        a = robot.exit_points
        r = robot.winch_radius
        # per-cable constants as Python floats for the scalar right-hand side
        rip, ncog, phase = (np.broadcast_to(np.asarray(v, float), (robot.n,))
                            for v in (friction.ripple, friction.cogging, friction.phase))
        self._cables = [
            (float(a[i, 0]), float(a[i, 1]), float(a[i, 2]), float(1.0 / r[i]), float(robot.motor_inertia[i]),
             float(robot.motor_inertia[i] / r[i] ** 2), float(friction.viscous[i]), float(friction.coulomb[i]),
             float(robot.l0[i]), float(rip[i]), float(ncog[i]), float(phase[i]))
            for i in range(robot.n)
        ]

    def accelerations(self, p: np.ndarray, v: np.ndarray, tau: np.ndarray):
        """p̈ (N, 3), θ̈ (N, n) and tensions T (N, n) at states (p, ṗ) under torques ``tau``, vectorised."""
        rb = self.robot
        p, v, tau = np.atleast_2d(p), np.atleast_2d(v), np.atleast_2d(tau)
        r, J = rb.winch_radius, rb.motor_inertia
        if rb.pulleys is not None:
            l, U, curv = length_curvature(rb, p, v)
            up = np.einsum("kij,kj->ki", U, v)
            tdz = curv / r
        else:
            d = p[:, None, :] - rb.exit_points
            l = np.linalg.norm(d, axis=-1)
            U = d / l[..., None]
            up = np.einsum("kij,kj->ki", U, v)
            tdz = (np.einsum("kj,kj->k", v, v)[:, None] - up * up) / (l * r)
        omega = up / r
        theta = (l - rb.l0) / r
        f_th = tau - self.friction.torque(theta, omega)
        Mbar = rb.mass * np.eye(3) + np.einsum("kia,kib,i->kab", U, U, J / r**2)
        fbar = np.einsum("kia,ki->ka", U, (f_th - J * tdz) / r)
        fbar[:, 2] -= rb.mass * rb.gravity
        pdd = np.linalg.solve(Mbar, fbar[..., None])[..., 0]
        thdd = np.einsum("kia,ka->ki", U, pdd) / r + tdz
        return pdd, thdd, (J * thdd - f_th) / r

    def rhs(self, tau: np.ndarray) -> Callable[..., tuple[float, float, float]]:
        """Scalar p̈(p, ṗ) at fixed torques ``tau``: the same algebra as :meth:`accelerations`, in floats."""
        if self.robot.pulleys is not None:
            return self._rhs_pulleys(tau)
        cab = [(*c, float(t)) for c, t in zip(self._cables, tau, strict=True)]
        mass, mg = float(self.robot.mass), float(self.robot.mass * self.robot.gravity)
        ieps = 1.0 / self.friction.epsilon
        coulomb = self.friction.has_coulomb
        sqrt, sin, tanh = math.sqrt, math.sin, math.tanh

        def acc(px: float, py: float, pz: float, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
            vv = vx * vx + vy * vy + vz * vz
            m00 = m11 = m22 = mass
            m01 = m02 = m12 = 0.0
            f0 = f1 = 0.0
            f2 = -mg
            for ax, ay, az, ir, j, w, c, fc, l0, rip, ncog, ph, tq in cab:
                dx, dy, dz = px - ax, py - ay, pz - az
                l = sqrt(dx * dx + dy * dy + dz * dz)
                il = 1.0 / l
                ux, uy, uz = dx * il, dy * il, dz * il
                up = ux * vx + uy * vy + uz * vz
                thd = up * ir
                ft = tq - c * thd
                if coulomb:
                    ft -= fc * (1.0 + rip * sin(ncog * (l - l0) * ir + ph)) * tanh(thd * ieps)
                g = (ft - j * (vv - up * up) * il * ir) * ir
                f0 += ux * g
                f1 += uy * g
                f2 += uz * g
                wx, wy = w * ux, w * uy
                m00 += wx * ux
                m01 += wx * uy
                m02 += wx * uz
                m11 += wy * uy
                m12 += wy * uz
                m22 += w * uz * uz
            # symmetric 3x3 solve by the adjugate
            c00 = m11 * m22 - m12 * m12
            c01 = m02 * m12 - m01 * m22
            c02 = m01 * m12 - m02 * m11
            c11 = m00 * m22 - m02 * m02
            c12 = m01 * m02 - m00 * m12
            c22 = m00 * m11 - m01 * m01
            idet = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)
            return ((c00 * f0 + c01 * f1 + c02 * f2) * idet, (c01 * f0 + c11 * f1 + c12 * f2) * idet,
                    (c02 * f0 + c12 * f1 + c22 * f2) * idet)

        return acc

    def _rhs_pulleys(self, tau: np.ndarray) -> Callable[..., tuple[float, float, float]]:
        """:meth:`rhs` of a robot with pulleys: each cable's length, direction and ṗᵀ∇²l ṗ from the pulley model
        (:func:`cdpr_cli.core.mechanics.pulleys.scalar_cable`), then the same M̄ p̈ = f̄."""
        pul = self.robot.pulleys
        geo = [(*map(float, self.robot.exit_points[i]), *map(float, pul.axis[i]), float(pul.radius[i]),
                tuple(map(float, pul.perp[i]))) for i in range(self.robot.n)]
        cab = [(g, *c[3:], float(t)) for g, c, t in zip(geo, self._cables, tau, strict=True)]
        mass, mg = float(self.robot.mass), float(self.robot.mass * self.robot.gravity)
        ieps = 1.0 / self.friction.epsilon
        coulomb = self.friction.has_coulomb
        sin, tanh = math.sin, math.tanh

        def acc(px: float, py: float, pz: float, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
            M = [mass, 0.0, 0.0, mass, 0.0, mass]  # m00 m01 m02 m11 m12 m22
            f = [0.0, 0.0, -mg]
            for g, ir, j, w, c, fc, l0, rip, ncog, ph, tq in cab:
                l, ux, uy, uz, curv = scalar_cable(*g, px, py, pz, vx, vy, vz)
                thd = (ux * vx + uy * vy + uz * vz) * ir
                ft = tq - c * thd
                if coulomb:
                    ft -= fc * (1.0 + rip * sin(ncog * (l - l0) * ir + ph)) * tanh(thd * ieps)
                gg = (ft - j * curv * ir) * ir
                f[0] += ux * gg
                f[1] += uy * gg
                f[2] += uz * gg
                M[0] += w * ux * ux
                M[1] += w * ux * uy
                M[2] += w * ux * uz
                M[3] += w * uy * uy
                M[4] += w * uy * uz
                M[5] += w * uz * uz
            m00, m01, m02, m11, m12, m22 = M
            c00, c01, c02 = m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11
            c11, c12, c22 = m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01
            idet = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)
            f0, f1, f2 = f
            return ((c00 * f0 + c01 * f1 + c02 * f2) * idet, (c01 * f0 + c11 * f1 + c12 * f2) * idet,
                    (c02 * f0 + c12 * f1 + c22 * f2) * idet)

        return acc

    def step(self, state: State, tau: np.ndarray, h: float, substeps: int) -> State:
        """Advance (p, ṗ) by ``substeps`` classic RK4 steps of ``h`` s with the torques held at ``tau``."""
        acc = self.rhs(tau)
        px, py, pz, vx, vy, vz = state
        h2, h6 = 0.5 * h, h / 6.0
        for _ in range(substeps):
            a1x, a1y, a1z = acc(px, py, pz, vx, vy, vz)
            b1x, b1y, b1z = vx + h2 * a1x, vy + h2 * a1y, vz + h2 * a1z
            a2x, a2y, a2z = acc(px + h2 * vx, py + h2 * vy, pz + h2 * vz, b1x, b1y, b1z)
            b2x, b2y, b2z = vx + h2 * a2x, vy + h2 * a2y, vz + h2 * a2z
            a3x, a3y, a3z = acc(px + h2 * b1x, py + h2 * b1y, pz + h2 * b1z, b2x, b2y, b2z)
            b3x, b3y, b3z = vx + h * a3x, vy + h * a3y, vz + h * a3z
            a4x, a4y, a4z = acc(px + h * b2x, py + h * b2y, pz + h * b2z, b3x, b3y, b3z)
            px += h6 * (vx + 2.0 * (b1x + b2x) + b3x)
            py += h6 * (vy + 2.0 * (b1y + b2y) + b3y)
            pz += h6 * (vz + 2.0 * (b1z + b2z) + b3z)
            vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
            vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
            vz += h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
        return (px, py, pz, vx, vy, vz)

    def integrate(self, p0: np.ndarray, v0: np.ndarray, torques: np.ndarray, dt: float,
                  substeps: int) -> tuple[np.ndarray, np.ndarray]:
        """Open-loop run: torques (N, n) held for ``dt`` each; returns p, ṗ at the N + 1 period boundaries."""
        state: State = (*map(float, p0), *map(float, v0))  # type: ignore[assignment]
        out = np.empty((len(torques) + 1, 6))
        out[0] = state
        for k, tau in enumerate(torques):
            state = self.step(state, tau, dt / substeps, substeps)
            out[k + 1] = state
        return out[:, :3], out[:, 3:]


def perturb_geometry(robot: Robot, sigma: float, rng: np.random.Generator) -> Robot:
    """The 'true' robot of a calibration error: exit points and l0 off by N(0, σ²) per coordinate (σ in m).

    Always draws n·3 + n standard normals (so the stream that follows does not depend on σ).
    """
    da = rng.standard_normal((robot.n, 3))
    dl = rng.standard_normal(robot.n)
    if sigma == 0:
        return robot
    return robot.with_geometry(robot.exit_points + sigma * da, robot.l0 + sigma * dl)


def motor_state(robot: Robot, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """θ, θ̇ (N, n) consistent with end-effector positions and velocities (N, 3): Φ = 0, Φ̇ = 0."""
    l, theta = inverse_kinematics(robot, p)
    if robot.pulleys is not None:
        return theta, np.einsum("kij,kj->ki", cable_geometry(robot, p)[1], v) / robot.winch_radius
    d = p[:, None, :] - robot.exit_points
    return theta, np.einsum("kij,kj->ki", d, v) / (l * robot.winch_radius)


def phi_of(robot: Robot, p: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Eq 4 for many samples: Φ_i = |p − a_i|² − (l0_i + r_i θ_i)² (N, n), m² (with pulleys |p − a_i| the pulley
    model's length)."""
    l = robot.l0 + robot.winch_radius * theta
    if robot.pulleys is not None:
        lg = cable_geometry(robot, p)[0]
        return lg * lg - l * l
    d = p[:, None, :] - robot.exit_points
    return np.einsum("kij,kij->ki", d, d) - l * l


@dataclass(frozen=True)
class SimulationSettings:
    """Numerical and control settings of :func:`simulate`.

    ``rate`` Hz is both the sample rate and the control rate; the truth is integrated with
    ceil(1/(rate · max_substep)) RK4 substeps per period. ``friction`` switches the Coulomb friction
    (with ripple) of the true motors and its nominal compensation in the controller.
    ``gains`` None = :func:`cdpr_cli.core.simulation.control.default_gains` of the nominal robot.
    """

    rate: float = 1000.0
    max_substep: float = 1e-4
    min_tension: float = 5.0
    friction: bool = True
    gains: PDGains | None = None
    friction_ripple: float | tuple[float, ...] = 1.0 / 6.0  # one for every motor or one per motor
    friction_cogging: int | tuple[int, ...] = 48
    pd_deadband: float | None = None  # rad; None = one count of the angle sensor
    friction_epsilon: float = 0.01
    friction_phase: float | tuple[float, ...] = 0.0  # rad, the ripple's phase at θ = 0

    @property
    def dt(self) -> float:
        return 1.0 / self.rate

    @property
    def substeps(self) -> int:
        return max(1, math.ceil(self.dt / self.max_substep - 1e-9))


@dataclass(frozen=True, eq=False)
class Simulation:
    """Everything a simulated log is made of; arrays have one row per sample."""

    t: np.ndarray  # (N,) s
    theta_measured: np.ndarray  # (N, n) sensor reading, model convention (before angle_sign/offset)
    effort: np.ndarray  # (N, n) sensor reading: A for a current sensor, N m for a torque sensor
    effort_kind: str
    torque: np.ndarray  # (N, n) commanded torque, held over [t_k, t_k+1)
    p: np.ndarray  # (N, 3) true end-effector position
    v: np.ndarray  # (N, 3)
    theta: np.ndarray  # (N, n) true motor angles
    omega: np.ndarray  # (N, n)
    tension: np.ndarray  # (N, n) true cable tensions at t_k (under torque[k])
    p_desired: np.ndarray  # (N, 3)
    true_robot: Robot
    substeps: int
    phi: np.ndarray = field(repr=False)  # (N, n) constraint residual of the truth, m²

    @property
    def max_abs_phi(self) -> float:
        return float(np.abs(self.phi).max())

    @property
    def tracking_error(self) -> np.ndarray:
        """|p − p_d| (N,) m."""
        return np.linalg.norm(self.p - self.p_desired, axis=1)

    def min_tension(self) -> tuple[float, float, int]:
        """(lowest true tension N, its time s, its cable index from 0)."""
        k, i = np.unravel_index(int(np.argmin(self.tension)), self.tension.shape)
        return float(self.tension[k, i]), float(self.t[k]), int(i)


def sample_count(duration: float, rate: float) -> int:
    """Number of samples t_k = k/rate in [0, duration]: floor(duration · rate) + 1."""
    return int(math.floor(duration * rate + 1e-9)) + 1


def sample_times(duration: float, rate: float) -> np.ndarray:
    """t_k = k/rate for k = 0 … floor(duration · rate) (the end included when it falls on a sample)."""
    return np.arange(sample_count(duration, rate)) / rate


def simulate(
    nominal: Robot,
    trajectory: Trajectory,
    angle_sensor: AngleSensor,
    effort_sensor: EffortSensor,
    rng: np.random.Generator,
    settings: SimulationSettings = SimulationSettings(),
    true_robot: Robot | None = None,
    progress: Callable[[int], None] | None = None,
) -> Simulation:
    """Run the closed loop: nominal-robot controller, true-robot plant, sensor models.

    At each sample t_k: the angle sensor reads the true θ(t_k); the controller computes τ_k from the
    reading and the feed-forward plan at t_k; the effort sensor reports τ_k; τ_k is held while the truth
    is integrated to t_k+1. The robot starts at rest at the trajectory's first point. ``rng`` supplies,
    in this order, an (N, n) block of angle-noise and an (N, n) block of effort-noise standard normals.
    ``progress(k)`` is called with the number of samples done since the last call.

    Raises :class:`ConfigError` for a trajectory the nominal robot cannot follow (see
    :func:`cdpr_cli.core.simulation.control.feedforward`) and :class:`DivergenceError` when a true cable goes slack.
    """
    true_robot = nominal if true_robot is None else true_robot
    if true_robot.n != nominal.n:
        raise ConfigError(f"true robot has {true_robot.n} cables, nominal {nominal.n}")
    t = sample_times(trajectory.duration, settings.rate)
    N, n = len(t), nominal.n
    p_d, v_d, a_d = trajectory.evaluate(t)
    theta_d, _, _, U_d, _ = motor_motion(nominal, p_d, v_d, a_d)
    U_pinv = motion_projector(U_d)
    # the torque held over [t_k, t_k+1) is planned at the middle of the period (ZOH half-period delay)
    t_mid = t + 0.5 / settings.rate
    ff = feedforward(nominal, t_mid, *trajectory.evaluate(t_mid), t_min=settings.min_tension,
                     coulomb=settings.friction, name=trajectory.name)
    z_angle = rng.standard_normal((N, n))
    z_effort = rng.standard_normal((N, n))

    friction = MotorFriction.of(true_robot, settings.friction, ripple=np.asarray(settings.friction_ripple, float),
                                cogging=np.asarray(settings.friction_cogging, float),
                                epsilon=settings.friction_epsilon, phase=np.asarray(settings.friction_phase, float))
    plant = Plant(true_robot, friction)
    gains = settings.gains if settings.gains is not None else default_gains(nominal)
    dt, m = settings.dt, settings.substeps
    h = dt / m

    a_true, l0_true, r_true = true_robot.exit_points, true_robot.l0, true_robot.winch_radius
    states = np.empty((N, 6))
    theta_m = np.empty((N, n))
    torque = np.empty((N, n))
    state: State = (*map(float, p_d[0]), 0.0, 0.0, 0.0)  # type: ignore[assignment]
    controller: PDController | None = None
    chunk = max(1, N // 100)
    for k in range(N):
        states[k] = state
        if true_robot.pulleys is not None:
            th = (cable_geometry(true_robot, np.array(state[:3]))[0] - l0_true) / r_true
        else:
            d = np.array(state[:3]) - a_true
            th = (np.sqrt(np.einsum("ij,ij->i", d, d)) - l0_true) / r_true
        theta_m[k] = angle_sensor.measure(th, z_angle[k])
        if controller is None:
            deadband = angle_sensor.step if settings.pd_deadband is None else settings.pd_deadband
            controller = PDController(gains, dt, theta_d[0] - theta_m[0], nominal.winch_radius, deadband)
        torque[k] = controller(theta_m[k], theta_d[k], ff.torque[k], U_d[k], U_pinv[k])
        if k + 1 < N:
            state = plant.step(state, torque[k], h, m)
            if not all(map(math.isfinite, state)):
                raise DivergenceError("the simulated state is no longer finite", where=f"t = {t[k + 1]:.4f} s")
        if progress is not None and (k + 1) % chunk == 0:
            progress(chunk)
    if progress is not None and N % chunk:
        progress(N % chunk)

    p, v = states[:, :3], states[:, 3:]
    theta, omega = motor_state(true_robot, p, v)
    _, _, tension = plant.accelerations(p, v, torque)
    sim = Simulation(
        t=t, theta_measured=theta_m, effort=effort_sensor.measure(torque, z_effort),
        effort_kind=effort_sensor.kind, torque=torque, p=p, v=v, theta=theta, omega=omega, tension=tension,
        p_desired=p_d, true_robot=true_robot, substeps=m, phi=phi_of(true_robot, p, theta),
    )
    t_low, t_at, i_low = sim.min_tension()
    if t_low <= 0.0:
        raise DivergenceError(
            f"cable {i_low + 1} ({nominal.motor_names[i_low]}) went slack in the simulation (tension "
            f"{t_low:.3g} N); the rigid-cable model no longer holds",
            where=f"t = {t_at:.4f} s", hint="raise --min-tension, slow the motion down or reduce the calibration error",
        )
    return sim
