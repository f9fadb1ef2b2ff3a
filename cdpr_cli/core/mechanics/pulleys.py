"""Swivelling exit pulleys: the cable length and its derivatives when the exit point moves with the cable.

Model (Pott, "Cable-Driven Parallel Robots", 2018, ch. 4; the pulley kinematics of Tempel's cdpyr/ISW tooling).
The cable comes from its winch along the pulley's swivel axis k (unit) and touches the pulley groove at the fixed
point A — the robot file's ``exit_point`` — whatever the swivel angle. The pulley (radius ρ) turns about that axis
so that its plane contains the platform point B = p; its centre is M = A + ρ e_u, e_u the unit direction of
b = p − A perpendicular to k. The cable wraps the groove from A by the angle β and leaves it tangentially at C
towards B. In the pulley plane (coordinates along e_u and k, M at the origin, m = B − M = (h − ρ, w) with
h = |b − (b·k) k| and w = b·k):

    free segment   l_f = √(|m|² − ρ²),
    tangent point  φ = atan2(m_w, m_u) − atan2(l_f, ρ),  C = M + ρ (cos φ e_u + sin φ k),
    wrap angle     β = φ − π  (mod 2π, in [0, 2π)),
    length         l = ρ β + l_f,

with k pointing from A towards the winch (the incoming cable runs along −k into A). As ρ → 0 the length is
|p − A|, the fixed exit point of the pulley-less model.

Derivatives (the tangent point and the swivel angle make the length stationary, so the envelope theorem applies):
∂l/∂p = u_f = (B − C)/l_f = −sin φ e_u + cos φ k, the free segment's unit direction; ∂l/∂A = −u_f;
∂l/∂ρ = β − u_f·e_u; the Hessian applied to a velocity v, H v = ∂u_f/∂p · v = −φ̇ (cos φ e_u + sin φ k)
− sin φ (e_v·v / h) e_v with e_v = k × e_u, φ̇ = α̇ − δ̇, α̇ = (m_u ẇ − m_w ḣ)/|m|², δ̇ = ρ (m_u ḣ + m_w ẇ)/(|m|² l_f),
ḣ = e_u·v, ẇ = k·v.

Everything is vectorised: positions p (..., 3) give lengths (..., n) and directions (..., n, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Pulleys:
    """Per cable: pulley radius ρ (n,) m (0: a fixed exit point, no pulley) and unit swivel axis k (n, 3), pointing
    from the exit point towards the winch (the direction the cable comes from)."""

    radius: np.ndarray
    axis: np.ndarray
    perp: np.ndarray = field(init=False, repr=False)  # (n, 3) a unit vector ⟂ k: the swivel direction on the axis

    def __post_init__(self) -> None:
        r = np.array(self.radius, dtype=float).reshape(-1)
        k = np.array(self.axis, dtype=float).reshape(r.size, 3)
        k = k / np.linalg.norm(k, axis=1)[:, None]
        for name, v in (("radius", r), ("axis", k)):
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        # a unit vector ⟂ k per cable: the swivel direction when p lies on the axis (only a zero radius allows it)
        ref = np.where(np.abs(k[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
        perp = np.cross(k, ref)
        perp /= np.linalg.norm(perp, axis=1)[:, None]
        perp.setflags(write=False)
        object.__setattr__(self, "perp", perp)

    @property
    def n(self) -> int:
        return int(self.radius.size)

    def subset(self, sel: list[int] | np.ndarray) -> Pulleys:
        return Pulleys(self.radius[sel], self.axis[sel])

    def with_radius(self, radius: np.ndarray) -> Pulleys:
        return Pulleys(radius, self.axis)


@dataclass(frozen=True, eq=False)
class PulleyState:
    """The pulley model at positions p (..., 3): lengths ``l`` (..., n), free segment's unit direction ``u``
    (..., n, 3) (= ∂l/∂p), ``dl_dradius`` (..., n) and the intermediate quantities the Hessian needs."""

    l: np.ndarray
    u: np.ndarray
    dl_dradius: np.ndarray
    e_u: np.ndarray
    n_c: np.ndarray
    h: np.ndarray
    m_u: np.ndarray
    m_w: np.ndarray
    free: np.ndarray
    sin_phi: np.ndarray
    radius: np.ndarray
    axis: np.ndarray

    def hessian_dot(self, v: np.ndarray) -> np.ndarray:
        """H_i v (..., n, 3): the rate of the direction u_i at velocity ``v`` (..., 3) (the Hessian of l_i times v)."""
        v = np.asarray(v, dtype=float)[..., None, :]
        k = self.axis
        hd = np.sum(self.e_u * v, axis=-1)
        wd = np.sum(k * v, axis=-1)
        m2 = self.m_u * self.m_u + self.m_w * self.m_w
        alpha_d = (self.m_u * wd - self.m_w * hd) / m2
        with np.errstate(invalid="ignore", divide="ignore"):
            delta_d = np.where(self.radius > 0, self.radius * (self.m_u * hd + self.m_w * wd)
                               / (m2 * self.free), 0.0)
        phi_d = alpha_d - delta_d
        e_v = np.cross(k, self.e_u)
        swivel = np.sum(e_v * v, axis=-1) / self.h
        return -phi_d[..., None] * self.n_c - (self.sin_phi * swivel)[..., None] * e_v


def pulley_state(exit_points: np.ndarray, pulleys: Pulleys, p: np.ndarray) -> PulleyState:
    """The pulley model (module docstring) at positions ``p`` (..., 3) for exit points (n, 3)."""
    p = np.asarray(p, dtype=float)
    k, r = pulleys.axis, pulleys.radius
    b = p[..., None, :] - exit_points
    w = np.sum(b * k, axis=-1)
    bp = b - w[..., None] * k
    h = np.sqrt(np.sum(bp * bp, axis=-1))
    on_axis = h == 0.0
    e_u = np.where(on_axis[..., None], pulleys.perp, bp / np.where(on_axis, 1.0, h)[..., None])
    m_u = h - r
    free = np.sqrt(np.maximum(m_u * m_u + w * w - r * r, 0.0))
    phi = np.arctan2(w, m_u) - np.arctan2(free, r)
    beta = phi + np.pi
    beta = np.where(beta < 0.0, beta + 2.0 * np.pi, beta)
    c, s = np.cos(phi), np.sin(phi)
    u = -s[..., None] * e_u + c[..., None] * k
    n_c = c[..., None] * e_u + s[..., None] * k
    l = r * beta + free
    dl_dr = beta - np.sum(u * e_u, axis=-1)
    return PulleyState(l, u, dl_dr, e_u, n_c, h, m_u, w, free, s, r, k)


def scalar_cable(ax: float, ay: float, az: float, kx: float, ky: float, kz: float, rho: float,
                 perp: tuple[float, float, float], px: float, py: float, pz: float, vx: float, vy: float,
                 vz: float) -> tuple[float, float, float, float, float]:
    """One cable of :func:`pulley_state` in Python floats, for the simulator's scalar right-hand side:
    (l, u_x, u_y, u_z, vᵀ∇²l v) at position p and velocity v."""
    bx, by, bz = px - ax, py - ay, pz - az
    w = bx * kx + by * ky + bz * kz
    qx, qy, qz = bx - w * kx, by - w * ky, bz - w * kz
    h = math.sqrt(qx * qx + qy * qy + qz * qz)
    if h > 0.0:
        ex, ey, ez = qx / h, qy / h, qz / h
    else:
        ex, ey, ez = perp
    mu = h - rho
    m2 = mu * mu + w * w
    free = math.sqrt(max(m2 - rho * rho, 0.0))
    phi = math.atan2(w, mu) - math.atan2(free, rho)
    beta = phi + math.pi
    if beta < 0.0:
        beta += 2.0 * math.pi
    c, s = math.cos(phi), math.sin(phi)
    ux, uy, uz = -s * ex + c * kx, -s * ey + c * ky, -s * ez + c * kz
    hd = ex * vx + ey * vy + ez * vz
    wd = kx * vx + ky * vy + kz * vz
    phi_d = (mu * wd - w * hd) / m2 - (rho * (mu * hd + w * wd) / (m2 * free) if rho > 0.0 else 0.0)
    gx, gy, gz = ky * ez - kz * ey, kz * ex - kx * ez, kx * ey - ky * ex  # e_v = k × e_u
    sv = gx * vx + gy * vy + gz * vz
    nv = c * hd + s * wd  # n_C · v
    return rho * beta + free, ux, uy, uz, -phi_d * nv - s * sv * sv / h
