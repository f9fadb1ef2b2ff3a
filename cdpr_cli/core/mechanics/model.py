"""Constraint equations and dynamics terms of the redundant-coordinate model (paper §2, §4.2).

Conventions (ERRATA preamble): ``M q̈ + Φ_qᵀ λ = f``, ``l_i = l0_i + r_i θ_i``, gravity along −z,
scleronomic constraints. A taut cable has ``λ_i > 0`` and tension ``T_i = 2 l_i λ_i``; the motor
equation reads ``J θ̈ = τ + r T`` (holding torques are negative).

All functions take a single state: ``q`` and ``qd`` of shape (s,) with s = 3 + n.

A robot with pulleys (:attr:`Robot.pulleys`) replaces the geometric length |p − a_i| of eq 4 by the pulley model's
l_i(p) (wrapped arc plus free segment, :mod:`cdpr_cli.core.mechanics.pulleys`), in the same squared form
Φ_i = l_i(p)² − (l0_i + r_i θ_i)²; its gradient 2 l_i u_i (u_i the free segment's direction) and the rate of that
gradient are analytic. Without pulleys every function computes eq 4 exactly as the paper writes it.
"""

from __future__ import annotations

import numpy as np

from cdpr_cli.core.mechanics.pulleys import PulleyState, pulley_state
from cdpr_cli.core.mechanics.robot import Robot


def split(q: np.ndarray, robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """``q = [p; θ]`` → (p, θ)."""
    return q[:3], q[3 : 3 + robot.n]


def pulley_geometry(robot: Robot, p: np.ndarray) -> PulleyState:
    """The pulley model of a robot with pulleys at positions ``p`` (..., 3): lengths, directions, derivatives."""
    return pulley_state(robot.exit_points, robot.pulleys, p)


def cable_geometry(robot: Robot, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geometric cable lengths l (..., n) at positions ``p`` (..., 3) and their gradients ∂l_i/∂p, the unit
    directions u (..., n, 3) of the cables' free segments: (p − a_i)/|p − a_i| without pulleys (eq 2)."""
    if robot.pulleys is not None:
        st = pulley_geometry(robot, p)
        return st.l, st.u
    d = np.asarray(p, dtype=float)[..., None, :] - robot.exit_points
    l = np.linalg.norm(d, axis=-1)
    return l, d / l[..., None]


def length_curvature(robot: Robot, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(l, u, vᵀ∇²l_i v) at positions ``p`` and velocities ``v`` (..., 3): the geometric lengths, their gradients and
    the second-order term of l̈_i = u_i·p̈ + vᵀ∇²l_i v ((|v|² − (u_i·v)²)/l_i for a fixed exit point)."""
    if robot.pulleys is not None:
        st = pulley_geometry(robot, p)
        v = np.asarray(v, dtype=float)
        return st.l, st.u, np.sum(st.hessian_dot(v) * v[..., None, :], axis=-1)
    l, u = cable_geometry(robot, p)
    v = np.asarray(v, dtype=float)
    up = np.sum(u * v[..., None, :], axis=-1)
    return l, u, (np.sum(v * v, axis=-1)[..., None] - up * up) / l


def phi(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Eq 4: Φ_i = |p − a_i|² − (l0_i + r_i θ_i)²  (m²), shape (n,); or (N, n) for q of shape (N, s).
    With pulleys |p − a_i| is the pulley model's length l_i(p)."""
    q = np.asarray(q)
    a = robot.exit_points
    l = robot.l0 + robot.winch_radius * q[..., 3:]
    out = -(l * l)
    if robot.pulleys is not None:
        lg = pulley_geometry(robot, q[..., :3]).l
        return out + lg * lg
    # one cable at a time: no (…, n, 3) temporary (345 MB for an hour-long log at once)
    for i in range(robot.n):
        dx, dy, dz = q[..., 0] - a[i, 0], q[..., 1] - a[i, 1], q[..., 2] - a[i, 2]
        out[..., i] += dx * dx + dy * dy + dz * dz
    return out


def phi_q(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Eq 42 for n cables: row i = 2 [(p − a_i)ᵀ, 0…, −r_i (l0_i + r_i θ_i), …0], shape (n, s); with pulleys
    (p − a_i) becomes l_i(p) u_i, the gradient of l_i²/2."""
    n = robot.n
    p, theta = q[:3], q[3:]
    out = np.zeros((n, 3 + n))
    if robot.pulleys is not None:
        lg, u = cable_geometry(robot, p)
        out[:, :3] = 2.0 * lg[:, None] * u
    else:
        out[:, :3] = 2.0 * (p - robot.exit_points)
    l = robot.l0 + robot.winch_radius * theta
    out[np.arange(n), 3 + np.arange(n)] = -2.0 * robot.winch_radius * l
    return out


def phi_q_dot(robot: Robot, qd: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
    """Time derivative of Φ_q: row i = 2 [ṗᵀ, 0…, −r_i² θ̇_i, …0], shape (n, s). Depends on q̇ only — except with
    pulleys, whose p block 2 (l̇_i u_i + l_i u̇_i) (l̇_i = u_i·ṗ, u̇_i = ∇²l_i ṗ, analytic) needs the position ``q``."""
    n = robot.n
    out = np.zeros((n, 3 + n))
    if robot.pulleys is not None:
        if q is None:
            raise ValueError("phi_q_dot of a robot with pulleys needs the position q")
        st = pulley_geometry(robot, q[:3])
        ld = st.u @ qd[:3]
        out[:, :3] = 2.0 * (ld[:, None] * st.u + st.l[:, None] * st.hessian_dot(qd[:3]))
    else:
        out[:, :3] = 2.0 * qd[:3]
    out[np.arange(n), 3 + np.arange(n)] = -2.0 * robot.winch_radius**2 * qd[3:]
    return out


def generalized_forces(robot: Robot, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """f = [0, 0, −m g, τ_i − c_i θ̇_i]: gravity, motor torques ``tau`` (n,), viscous friction.

    ``tau`` is the net motor torque; Coulomb friction, when modelled, is subtracted by the caller
    (the simulator for the truth, eq 48 for the filter input).
    """
    f = np.empty(robot.s)
    f[:2] = 0.0
    f[2] = -robot.mass * robot.gravity
    f[3:] = tau - robot.viscous_friction * qd[3:]
    return f


def tensions(robot: Robot, q: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Cable tensions T_i = 2 l_i λ_i (N) from the Lagrange multipliers."""
    return 2.0 * (robot.l0 + robot.winch_radius * q[3:]) * lam


def inverse_kinematics(robot: Robot, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cable lengths and motor angles for positions ``p`` (..., 3): l_i = |p − a_i| (eq 2; with pulleys the pulley
    model's length), θ from eq 3."""
    p = np.asarray(p, dtype=float)
    if robot.pulleys is not None:
        l = pulley_geometry(robot, p).l
        return l, (l - robot.l0) / robot.winch_radius
    l = np.linalg.norm(p[..., None, :] - robot.exit_points, axis=-1)
    return l, (l - robot.l0) / robot.winch_radius


def consistent_state(robot: Robot, p: np.ndarray, pd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (q, q̇) satisfying Φ = 0 and Φ̇ = 0 for an end-effector position and velocity."""
    if robot.pulleys is not None:
        l, u = cable_geometry(robot, p)
        return (np.concatenate([p, (l - robot.l0) / robot.winch_radius]),
                np.concatenate([pd, (u @ pd) / robot.winch_radius]))
    d = p - robot.exit_points
    l = np.linalg.norm(d, axis=1)
    theta = (l - robot.l0) / robot.winch_radius
    thetad = (d @ pd) / (l * robot.winch_radius)
    return np.concatenate([p, theta]), np.concatenate([pd, thetad])
