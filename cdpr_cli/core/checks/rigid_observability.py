"""Observability of a rigid platform's pose from a set of motor angles, before filtering (issue 25 item 5).

The point-mass :func:`cdpr_cli.core.estimators.ekf.observability` on a platform: the Gramian
W = Σ_k (C Φ_k)ᵀ (C Φ_k)/noise² of the linearised minimal-coordinate dynamics, z = [δp; δφ; v; ω] (the platform
frame origin's position, a world rotation vector about the linearisation pose, the origin's velocity and the world
angular velocity; planar: [x, y, φ, v_x, v_y, ω_z]), measured angles θ_i = l_i/ρ_i of the chosen motors, with the
truth model of :class:`cdpr_cli.core.simulation.rigid.RigidPlant` (the robot file's mass, inertia, centre of mass,
motor inertia and viscous friction; the filter's own model carries no Coulomb term) under the given torques. A and C
by central differences, Φ_k = exp(A k Δt). The kinematic span (:func:`cdpr_cli.core.kinematics.rigid.kinematic_span`)
names the directions of (δp, L δφ) the cables leave free; :meth:`RigidObservability.std` says how well the
dynamics fix each one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cdpr_cli.core.estimators.ekf import gramian
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.core.simulation.rigid import RigidPlant
from cdpr_cli.core.simulation.simulate import MotorFriction

_H = 1e-6  # central-difference step in z (m, rad, m/s, rad/s)


@dataclass(frozen=True)
class RigidObservability:
    """The Gramian ``gramian`` (2 dof, 2 dof) of z after ``window`` s of ``noise`` rad white angle noise per
    sample, its numerical ``rank`` and ``worst_std`` (the worst direction of z: 1/√λ_min, m, rad, m/s, rad/s);
    ``scale`` L (m) of the directions' rotation part (:func:`cdpr_cli.core.kinematics.rigid.size`)."""

    rank: int
    worst_std: float
    window: float
    noise: float
    scale: float
    gramian: np.ndarray = field(compare=False)

    def std(self, direction: np.ndarray) -> float:
        """σ (m) of the pose along the unit ``direction`` (dof,) of (δp, L δφ), the twist unknown: the functional
        y = dᵀ [δp; L δφ] has variance (S d)ᵀ W⁻¹ (S d), S d = [d_p; L d_φ] padded with zeros, over W's
        numerically non-zero eigenvalues (inf where W has none along it)."""
        d = np.asarray(direction, float)
        dof = d.size
        c = np.zeros(2 * dof)
        c[:dof] = d
        dim = 2 if dof == 3 else 3
        c[dim:dof] *= self.scale
        ev, vec = np.linalg.eigh(0.5 * (self.gramian + self.gramian.T))
        w = vec.T @ c
        null = ev <= ev[-1] * 1e-13
        if np.any(np.abs(w[null]) > 1e-6 * np.linalg.norm(c)):
            return float("inf")
        return float(np.sqrt(np.sum(w[~null] ** 2 / ev[~null])))


def _jl_inv(phi: np.ndarray) -> np.ndarray:
    """dδφ/dt = J_l⁻¹(δφ) ω for R = exp([δφ]×) R₀, to second order in δφ (the Gramian needs its first)."""
    S = rg.skew(phi)
    return np.eye(3) - 0.5 * S + (S @ S) / 12.0


def linearise(robot: rg.RigidRobot, position: np.ndarray, rot: np.ndarray, twist: np.ndarray, tau: np.ndarray,
              sensors: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(A, C): δż ≈ A δz and the (0-based) ``sensors``' angles δθ ≈ C δz about the platform-frame pose
    (``position`` (dim,), ``rot`` (4,) or (1,)) with ``twist`` [v; ω] (dof,) of the origin under motor torques
    ``tau`` (n,), by central differences (module docstring)."""
    plant = RigidPlant(robot, MotorFriction.of(robot.cables, coulomb=False))
    spatial = robot.kind == "spatial"
    dim, dof = robot.platform.dim, robot.dof
    c = np.zeros(3)
    c[:dim] = robot.platform.centre_of_mass
    idx = np.array(sensors, dtype=int)
    rho = np.asarray(robot.cables.winch_radius, float)[idx]
    phi0 = 0.0 if spatial else float(np.asarray(rot).reshape(-1)[0])

    def pose(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (3,), rotation matrix and the rotation coordinates of z's pose."""
        p = np.zeros(3)
        p[:dim] = position + z[:dim]
        if spatial:
            e = rg.quat_multiply(rg.quat_exp(z[3:6]), np.asarray(rot, float))
            e = e / np.linalg.norm(e)
            return p, rg.rotation(e), e
        a = phi0 + z[2]
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        return p, R, np.array([a])

    def fz(z: np.ndarray) -> np.ndarray:
        p, R, e = pose(z)
        v, w = np.zeros(3), np.zeros(3)
        v[:dim] = z[dof:dof + dim]
        if spatial:
            w[:] = z[dof + 3:]
        else:
            w[2] = z[-1]
        rc = R @ c
        x = np.concatenate([p + rc, e if spatial else [np.cos(e[0] / 2), 0.0, 0.0, np.sin(e[0] / 2)],
                            v + np.cross(w, rc), w])
        a_com, wd, _, _ = plant.accelerations(x, tau)
        a = a_com - np.cross(wd, rc) - np.cross(w, np.cross(w, rc))  # the origin's: r̈ − ω̇ × Rc − ω × (ω × Rc)
        if spatial:
            return np.concatenate([v, _jl_inv(z[3:6]) @ w, a, wd])
        return np.concatenate([v[:2], [w[2]], a[:2], [wd[2]]])

    def gz(z: np.ndarray) -> np.ndarray:
        p, _, e = pose(z)
        return rk.lengths(robot, p[:dim], e)[idx] / rho

    z0 = np.concatenate([np.zeros(dof), np.asarray(twist, float)])
    E = np.eye(2 * dof)
    A = np.column_stack([(fz(z0 + _H * e) - fz(z0 - _H * e)) / (2 * _H) for e in E])
    C = np.column_stack([(gz(z0 + _H * e) - gz(z0 - _H * e)) / (2 * _H) for e in E])
    return A, C


def observability(robot: rg.RigidRobot, position: np.ndarray, rot: np.ndarray, twist: np.ndarray, tau: np.ndarray,
                  sensors: tuple[int, ...], *, dt: float = 1e-3, window: float = 1.0, noise: float = 1e-3,
                  ) -> RigidObservability:
    """The Gramian of the (0-based) ``sensors`` over ``window`` s of samples ``dt`` apart at the linearisation of
    :func:`linearise` (module docstring)."""
    A, C = linearise(robot, position, rot, twist, tau, sensors)
    W, rank, worst = gramian(A, C, dt=dt, window=window, noise=noise)
    return RigidObservability(rank=rank, worst_std=worst, window=window, noise=noise, scale=rk.size(robot),
                              gramian=W)


def twist_between(robot: rg.RigidRobot, position: np.ndarray, rot: np.ndarray, span_t: float) -> np.ndarray:
    """The origin's twist [v; ω] (dof,) by central differences of two poses (``position`` (2, dim), ``rot`` (2, ·))
    ``span_t`` s apart."""
    v = (position[1] - position[0]) / span_t
    w = rg.rotation_error(rot[1], rot[0]) / span_t
    return np.concatenate([v, w])
