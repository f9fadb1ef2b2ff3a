"""Rigid platforms: the redundant-coordinate model of a planar (1R2T) or spatial (6-DOF) platform on n cables.

Conventions as :mod:`cdpr_cli.core.mechanics.model` (ERRATA preamble): ``M q̈ + Φ_qᵀ λ = f``, ``l_i = l0_i + ρ_i θ_i``,
tension ``T_i = 2 l_i λ_i``, motor equation ``J θ̈ = τ + ρ T − c θ̇``.

Coordinates (DESIGN.md "Rigid platforms"; Nikravesh, *Computer-Aided Analysis of Mechanical Systems*, ch. 6):

* spatial: ``q = [r (3); e (4); θ (n)]``, e the Euler parameters (scalar first), s = 7 + n, and constraints
  ``Φ = [Φ_cable (n); ½(eᵀe − 1)]``;
* planar: ``q = [x; y; φ; θ (n)]``, s = 3 + n, constraints ``Φ_cable`` only. The plane is x–y, φ turns about
  +z, gravity acts along −y (the plane is vertical, y up).

``r`` is the position of the platform's centre of mass, so the mass matrix is block diagonal and gravity has no
moment: a centre of mass off the platform frame's origin enters through the attachment points, taken relative
to it (``b_i − c``), and :func:`pose_of` gives the platform frame's origin back. Φ_i = ‖r + A(e) b_i − a_i‖² −
(l0_i + ρ_i θ_i)² (the squared form of eq 4), with

    G(e) = [−ε, −ε̃ + e0 I],  E(e) = [−ε, ε̃ + e0 I],  A = E Gᵀ,  ω' = 2 G ė (body),  ω = 2 E ė (world),
    M = blockdiag(m I₃, 4 Gᵀ J' G, J_m),  f_e = 2 Gᵀ n' + 8 Ġᵀ J' Ġ e,  Ġ = G(ė).

Φ_q uses the exact gradient of the polynomial A(e) b, ∂(A b)/∂e = 2[e0 b + ε × b, (εᵀb) I + ε bᵀ − b εᵀ − e0 b̃],
which is linear in e: its time derivative is the same matrix at ė, so Φ̇_q is exact off the unit sphere too.

M_e = 4 GᵀJ'G is singular (M_e e = 0). The formulations (:func:`dynamics`) solve the augmented system
(M + Φ_qᵀ K Φ_q) q̈ + Φ_qᵀ λ = f + Φ_qᵀ K b, b the stabilised acceleration constraint (Udwadia & Phohomsiri
2006): K adds a force along constraint gradients that the multipliers absorb, so q̈ and λ are those of the
original system. Udwadia–Kalaba augments the normalisation row only (k = tr J', i.e. M_e + k e eᵀ),
Udwadia–Kalaba–Phohomsiri every constraint (it needs no invertible M); the penalty formulation's matrix
M + αΦ_qᵀΦ_q is kept exactly, split as (M + k Φ_eᵀΦ_e) + Φ_qᵀ(α − K)Φ_q for its push-through form.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cdpr_cli.core.mechanics.formulations import Dynamics, Penalty, Projection, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.mechanics.robot import Robot, _frozen

KINDS = ("planar", "spatial")


# ---------------------------------------------------------------------------------------------------------------
# Euler parameters


def skew(v: np.ndarray) -> np.ndarray:
    """ṽ, the cross-product matrix (3 × 3): ṽ w = v × w."""
    x, y, z = (float(c) for c in v)  # Python floats: a nested list of numpy scalars builds 10x slower
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def g_matrix(e: np.ndarray) -> np.ndarray:
    """G(e) = [−ε, −ε̃ + e0 I] (..., 3, 4) of Euler parameters e (..., 4): body angular velocity ω' = 2 G ė."""
    e0, x, y, z = (e[..., k] for k in range(4))
    out = np.empty(e.shape[:-1] + (3, 4))
    out[..., :, 0] = -e[..., 1:]
    out[..., 0, 1:] = np.stack([e0, z, -y], axis=-1)
    out[..., 1, 1:] = np.stack([-z, e0, x], axis=-1)
    out[..., 2, 1:] = np.stack([y, -x, e0], axis=-1)
    return out


def e_matrix(e: np.ndarray) -> np.ndarray:
    """E(e) = [−ε, ε̃ + e0 I] (..., 3, 4) of Euler parameters e (..., 4): world angular velocity ω = 2 E ė."""
    e0, x, y, z = (e[..., k] for k in range(4))
    out = np.empty(e.shape[:-1] + (3, 4))
    out[..., :, 0] = -e[..., 1:]
    out[..., 0, 1:] = np.stack([e0, -z, y], axis=-1)
    out[..., 1, 1:] = np.stack([z, e0, -x], axis=-1)
    out[..., 2, 1:] = np.stack([-y, x, e0], axis=-1)
    return out


def rotation(e: np.ndarray) -> np.ndarray:
    """A(e) = E Gᵀ = (e0² − εᵀε) I + 2 εεᵀ + 2 e0 ε̃ (3 × 3), the platform-to-world rotation of unit Euler
    parameters e (scalar first)."""
    e0, eps = float(e[0]), e[1:]
    A = 2.0 * np.outer(eps, eps) + 2.0 * e0 * skew(eps)
    A[np.diag_indices(3)] += e0 * e0 - eps @ eps
    return A


def quaternion_of(R: np.ndarray) -> np.ndarray:
    """Unit Euler parameters (scalar first, e0 ≥ 0) of rotation matrices R (..., 3, 3)."""
    from scipy.spatial.transform import Rotation  # here: only the trajectories and tests need it

    xyzw = Rotation.from_matrix(R).as_quat()
    e = np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1)
    return e * np.where(e[..., :1] < 0, -1.0, 1.0)


def rotation_derivative(e: np.ndarray, b: np.ndarray) -> np.ndarray:
    """∂(A(e) b)/∂e (..., 3, 4) = 2[e0 b + ε × b, (εᵀb) I + ε bᵀ − b εᵀ − e0 b̃] for points b (..., 3) and Euler
    parameters e (..., 4), broadcast against each other; linear in e, and A b = ½ (∂(A b)/∂e) e."""
    e = np.asarray(e, float)
    b = np.asarray(b, float)
    e0, eps = e[..., 0, None], e[..., 1:]
    ex, ey, ez = e[..., 1], e[..., 2], e[..., 3]
    e0s = e[..., 0]
    out = np.empty(np.broadcast_shapes(e.shape[:-1], b.shape[:-1]) + (3, 4))
    out[..., 0] = e0 * b + np.cross(eps, b)
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    eb = ex * bx + ey * by + ez * bz
    # (εᵀb) I + ε bᵀ − b εᵀ − e0 b̃, row by row
    out[..., 0, 1] = eb
    out[..., 0, 2] = ex * by - bx * ey + e0s * bz
    out[..., 0, 3] = ex * bz - bx * ez - e0s * by
    out[..., 1, 1] = ey * bx - by * ex - e0s * bz
    out[..., 1, 2] = eb
    out[..., 1, 3] = ey * bz - by * ez + e0s * bx
    out[..., 2, 1] = ez * bx - bz * ex + e0s * by
    out[..., 2, 2] = ez * by - bz * ey - e0s * bx
    out[..., 2, 3] = eb
    return 2.0 * out


# ---------------------------------------------------------------------------------------------------------------
# Euler parameters, batched (forward kinematics, the filter's tangent space)


def quat_to_matrix(e: np.ndarray) -> np.ndarray:
    """A(e) (..., 3, 3) of unit Euler parameters e (..., 4), scalar first
    (:func:`cdpr_cli.core.mechanics.rigid.rotation`)."""
    e0, x, y, z = (e[..., k] for k in range(4))
    out = np.empty(e.shape[:-1] + (3, 3))
    out[..., 0, 0] = e0 * e0 + x * x - y * y - z * z
    out[..., 1, 1] = e0 * e0 - x * x + y * y - z * z
    out[..., 2, 2] = e0 * e0 - x * x - y * y + z * z
    out[..., 0, 1], out[..., 1, 0] = 2 * (x * y - e0 * z), 2 * (x * y + e0 * z)
    out[..., 0, 2], out[..., 2, 0] = 2 * (x * z + e0 * y), 2 * (x * z - e0 * y)
    out[..., 1, 2], out[..., 2, 1] = 2 * (y * z - e0 * x), 2 * (y * z + e0 * x)
    return out


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a ⊗ b (..., 4), scalar first: A(a ⊗ b) = A(a) A(b)."""
    a0, av = a[..., :1], a[..., 1:]
    b0, bv = b[..., :1], b[..., 1:]
    return np.concatenate([a0 * b0 - np.sum(av * bv, axis=-1, keepdims=True),
                           a0 * bv + b0 * av + np.cross(av, bv)], axis=-1)


def quat_exp(w: np.ndarray) -> np.ndarray:
    """Unit Euler parameters of the rotation by the rotation vector w (..., 3): [cos ½|w|, sin ½|w| w/|w|]."""
    th = np.linalg.norm(w, axis=-1, keepdims=True)
    half = 0.5 * th
    k = np.where(th > 1e-12, np.sin(half) / np.where(th > 1e-12, th, 1.0), 0.5 - th * th / 48.0)
    return np.concatenate([np.cos(half), k * w], axis=-1)


def quat_log(e: np.ndarray) -> np.ndarray:
    """The rotation vector (..., 3) of unit Euler parameters e (the shorter way round)."""
    e = e * np.where(e[..., :1] < 0, -1.0, 1.0)
    v = e[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    th = 2.0 * np.arctan2(s, e[..., :1])
    return v * np.where(s > 1e-12, th / np.where(s > 1e-12, s, 1.0), 2.0)


def rotation_error(rot: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The rotation taking ``ref`` to ``rot`` (world frame): a rotation vector (..., 3) between Euler parameters
    (..., 4), or Δφ wrapped to (−π, π] between planar angles (..., 1)."""
    if rot.shape[-1] == 4:
        conj = ref * np.array([1.0, -1.0, -1.0, -1.0])
        return quat_log(quat_multiply(rot, conj))
    return np.angle(np.exp(1j * (rot - ref)))



# ---------------------------------------------------------------------------------------------------------------
# Platform and robot


@dataclass(frozen=True, eq=False)
class RigidPlatform:
    """A rigid platform: its kind, mass (kg), inertia about the centre of mass in the platform frame (kg m²),
    the centre of mass and each cable's attachment point in the platform frame (m).

    ``kind`` "spatial": ``inertia`` (3, 3), ``centre_of_mass`` (3,), ``attachments`` (n, 3). ``kind`` "planar"
    (the x–y plane): ``inertia`` (1, 1) = [[I_z]], ``centre_of_mass`` (2,), ``attachments`` (n, 2).
    """

    kind: str
    mass: float
    inertia: np.ndarray
    centre_of_mass: np.ndarray
    attachments: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"platform kind must be one of {KINDS}, not {self.kind!r}")
        d = self.dim
        set_ = object.__setattr__
        set_(self, "attachments", _frozen(self.attachments).reshape(-1, d))
        set_(self, "centre_of_mass", _frozen(self.centre_of_mass).reshape(d))
        k = 3 if self.kind == "spatial" else 1
        set_(self, "inertia", _frozen(self.inertia).reshape(k, k))

    @property
    def dim(self) -> int:
        """Coordinates of a point: 2 (planar) or 3 (spatial)."""
        return 3 if self.kind == "spatial" else 2

    @property
    def dof(self) -> int:
        """Degrees of freedom of the platform: 3 (planar) or 6 (spatial)."""
        return 6 if self.kind == "spatial" else 3

    @property
    def n_rot(self) -> int:
        """Rotation coordinates in q: 4 Euler parameters (spatial) or φ (planar)."""
        return 4 if self.kind == "spatial" else 1

    @property
    def lever(self) -> np.ndarray:
        """Attachment points relative to the centre of mass, b_i − c (n, dim), platform frame."""
        return self.attachments - self.centre_of_mass


@dataclass(frozen=True, eq=False)
class RigidRobot:
    """A cable robot with a rigid platform: the winches, motors and exit points of ``cables`` (a point-mass
    :class:`~cdpr_cli.core.mechanics.robot.Robot` whose ``mass`` is the platform's and whose ``home`` is the platform
    frame origin's rest position, identity orientation) and the ``platform``. Planar: exit points' z is 0."""

    cables: Robot
    platform: RigidPlatform

    def __post_init__(self) -> None:
        if len(self.platform.attachments) != self.cables.n:
            raise ValueError(f"{len(self.platform.attachments)} attachment points for {self.cables.n} cables")

    @property
    def kind(self) -> str:
        return self.platform.kind

    @property
    def name(self) -> str:
        return self.cables.name

    @property
    def n(self) -> int:
        return self.cables.n

    @property
    def dof(self) -> int:
        return self.platform.dof

    @property
    def s(self) -> int:
        """Redundant coordinates: 7 + n (spatial) or 3 + n (planar)."""
        return self.platform.dim + self.platform.n_rot + self.n

    @property
    def n_constraints(self) -> int:
        """n cable constraints, plus the normalisation of e on a spatial platform."""
        return self.n + (1 if self.kind == "spatial" else 0)

    @property
    def exits(self) -> np.ndarray:
        """Exit points in the platform's coordinates (n, dim): the planar robot's x, y."""
        return self.cables.exit_points[:, : self.platform.dim]

    @property
    def gravity_vector(self) -> np.ndarray:
        """g (dim,): along −z (spatial) or −y (planar)."""
        g = np.zeros(self.platform.dim)
        g[-1] = -self.cables.gravity
        return g

    def augmentation(self) -> float:
        """k of M_e + k e eᵀ: tr J' (spatial); 0 for a planar platform, whose M is invertible."""
        return float(np.trace(self.platform.inertia)) if self.kind == "spatial" else 0.0


def split(robot: RigidRobot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q (..., s) → (r, rotation coordinates (e or [φ]), θ), each (..., ·)."""
    d, k = robot.platform.dim, robot.platform.n_rot
    return q[..., :d], q[..., d : d + k], q[..., d + k :]


def _planar_rotation(phi_) -> np.ndarray:
    """R(φ) (..., 2, 2) of angles φ (...)."""
    c, s_ = np.cos(phi_), np.sin(phi_)
    return np.stack([np.stack([c, -s_], axis=-1), np.stack([s_, c], axis=-1)], axis=-2)


def _mv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A v over leading axes: matrices (..., m, k) times vectors (..., k) → (..., m)."""
    return (A @ v[..., None])[..., 0]


def _levers(robot: RigidRobot, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World lever arms s_i = A b_i (..., n, dim) and their gradients ∂s_i/∂(rotation coordinates)
    (..., n, dim, n_rot) at rotation coordinates (..., n_rot)."""
    b = robot.platform.lever
    if robot.kind == "spatial":
        Jr = rotation_derivative(rot[..., None, :], b)
        return 0.5 * _mv(Jr, rot[..., None, :]), Jr
    R = _planar_rotation(rot[..., 0])
    s_ = b @ np.swapaxes(R, -1, -2)
    # ∂(R b)/∂φ = S R b, S = [[0, −1], [1, 0]]
    return s_, np.stack([-s_[..., 1], s_[..., 0]], axis=-1)[..., None]


def _levers_dot(robot: RigidRobot, rot: np.ndarray, rotd: np.ndarray) -> np.ndarray:
    """d/dt ∂s_i/∂(rotation coordinates) (..., n, dim, n_rot): ∂(A b)/∂e at ė (linear in e); −R b φ̇ (planar)."""
    b = robot.platform.lever
    if robot.kind == "spatial":
        return rotation_derivative(rotd[..., None, :], b)
    return -(b @ np.swapaxes(_planar_rotation(rot[..., 0]), -1, -2))[..., None] * rotd[..., None, None, :]


def cable_lengths(robot: RigidRobot, theta: np.ndarray) -> np.ndarray:
    """l = l0 + ρ θ (eq 3)."""
    return robot.cables.cable_lengths(theta)


def phi(robot: RigidRobot, q: np.ndarray) -> np.ndarray:
    """Φ (..., n_constraints) at q (..., s): ‖r + A b_i − a_i‖² − l_i² (m²), then ½(eᵀe − 1) on a spatial
    platform."""
    r, rot, theta = split(robot, q)
    s_, _ = _levers(robot, rot)
    d = r[..., None, :] + s_ - robot.exits
    l = cable_lengths(robot, theta)
    out = np.einsum("...ij,...ij->...i", d, d) - l * l
    if robot.kind != "spatial":
        return out
    return np.concatenate([out, 0.5 * (np.einsum("...i,...i->...", rot, rot) - 1.0)[..., None]], axis=-1)


def phi_q(robot: RigidRobot, q: np.ndarray) -> np.ndarray:
    """Φ_q (..., n_constraints, s) at q (..., s): cable row i = 2[d_iᵀ, d_iᵀ ∂s_i/∂e, 0…, −ρ_i l_i, …0]; the
    normalisation row [0, eᵀ, 0]."""
    r, rot, theta = split(robot, q)
    s_, Jr = _levers(robot, rot)
    d = r[..., None, :] + s_ - robot.exits
    n, dim, k = robot.n, robot.platform.dim, robot.platform.n_rot
    out = np.zeros(q.shape[:-1] + (robot.n_constraints, robot.s))
    out[..., :n, :dim] = 2.0 * d
    out[..., :n, dim : dim + k] = 2.0 * np.einsum("...ij,...ijk->...ik", d, Jr)
    rho = robot.cables.winch_radius
    out[..., np.arange(n), dim + k + np.arange(n)] = -2.0 * rho * cable_lengths(robot, theta)
    if robot.kind == "spatial":
        out[..., n, dim : dim + k] = rot
    return out


def phi_q_dot(robot: RigidRobot, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Φ̇_q = d/dt Φ_q (..., n_constraints, s): row i = 2[ḋ_iᵀ, ḋ_iᵀ ∂s_i/∂e + d_iᵀ (∂s_i/∂e)˙, 0…, −ρ_i² θ̇_i, …0]
    with ḋ_i = ṙ + (∂s_i/∂e) ė; the normalisation row [0, ėᵀ, 0]. Φ̈ = Φ_q q̈ + Φ̇_q q̇."""
    r, rot, _ = split(robot, q)
    rd, rotd, thetad = split(robot, qd)
    s_, Jr = _levers(robot, rot)
    Jrd = _levers_dot(robot, rot, rotd)
    d = r[..., None, :] + s_ - robot.exits
    dd = rd[..., None, :] + _mv(Jr, rotd[..., None, :])
    n, dim, k = robot.n, robot.platform.dim, robot.platform.n_rot
    out = np.zeros(q.shape[:-1] + (robot.n_constraints, robot.s))
    out[..., :n, :dim] = 2.0 * dd
    out[..., :n, dim : dim + k] = 2.0 * (np.einsum("...ij,...ijk->...ik", dd, Jr)
                                         + np.einsum("...ij,...ijk->...ik", d, Jrd))
    out[..., np.arange(n), dim + k + np.arange(n)] = -2.0 * robot.cables.winch_radius**2 * thetad
    if robot.kind == "spatial":
        out[..., n, dim : dim + k] = rotd
    return out


def mass_matrix(robot: RigidRobot, q: np.ndarray) -> np.ndarray:
    """M(q) (..., s, s) at q (..., s): blockdiag(m I₃, 4 GᵀJ'G, J_m) (spatial, singular) or diag(m, m, I_z, J_m)
    (planar)."""
    _, rot, _ = split(robot, q)
    p = robot.platform
    dim, k = p.dim, p.n_rot
    M = np.zeros(q.shape[:-1] + (robot.s, robot.s))
    M[..., np.arange(dim), np.arange(dim)] = p.mass
    if robot.kind == "spatial":
        G = g_matrix(rot)
        M[..., dim : dim + k, dim : dim + k] = 4.0 * np.swapaxes(G, -1, -2) @ p.inertia @ G
    else:
        M[..., dim, dim] = p.inertia[0, 0]
    i = np.arange(dim + k, robot.s)
    M[..., i, i] = robot.cables.motor_inertia
    return M


def generalized_forces(robot: RigidRobot, q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
                       force: np.ndarray | None = None, torque: np.ndarray | None = None) -> np.ndarray:
    """f (..., s) at (q, q̇) (..., s): gravity on the centre of mass, the quadratic-velocity term 8 ĠᵀJ'Ġ e
    (spatial), motor torques ``tau`` (..., n) less viscous friction c θ̇, and an optional external ``force`` (world,
    on the centre of mass) and ``torque`` (spatial: body frame, entering as 2 Gᵀ n'; planar: about z).

    ``tau`` is the net motor torque: Coulomb friction, when modelled, is subtracted by the caller (as
    :func:`cdpr_cli.core.mechanics.model.generalized_forces`). Cable forces need no term: Φ_qᵀλ gives them.
    """
    _, rot, _ = split(robot, q)
    _, rotd, thetad = split(robot, qd)
    p = robot.platform
    dim, k = p.dim, p.n_rot
    f = np.zeros(np.broadcast_shapes(q.shape, qd.shape))
    f[..., :dim] = p.mass * robot.gravity_vector
    if force is not None:
        f[..., :dim] += force
    if robot.kind == "spatial":
        Gd = g_matrix(rotd)
        f[..., dim : dim + k] = 8.0 * _mv(np.swapaxes(Gd, -1, -2), _mv(p.inertia, _mv(Gd, rot)))
        if torque is not None:
            f[..., dim : dim + k] += 2.0 * _mv(np.swapaxes(g_matrix(rot), -1, -2), np.asarray(torque, float))
    elif torque is not None:
        t_ = np.asarray(torque, float)
        f[..., dim] += t_.reshape(-1)[-1] if t_.ndim <= 1 else t_[..., -1]
    f[..., dim + k :] = tau - robot.cables.viscous_friction * thetad
    return f


def tensions(robot: RigidRobot, q: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Cable tensions T_i = 2 l_i λ_i (N) from the cable multipliers (the first n of λ)."""
    return 2.0 * cable_lengths(robot, split(robot, q)[2]) * lam[..., : robot.n]


# ---------------------------------------------------------------------------------------------------------------
# Poses


@dataclass(frozen=True, eq=False)
class Pose:
    """Platform pose and twist, of the platform frame's origin: ``position`` (dim,), ``orientation`` (4,) unit Euler
    parameters (spatial) or [φ] (planar), ``velocity`` (dim,), ``angular_velocity`` (3,) world (planar: [φ̇])."""

    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))


def world_com(robot: RigidRobot, rot: np.ndarray) -> np.ndarray:
    """A c (..., dim): the centre of mass relative to the platform origin, world frame, at rotation coordinates
    (..., n_rot)."""
    c = robot.platform.centre_of_mass
    if robot.kind != "spatial":
        return _mv(_planar_rotation(rot[..., 0]), c)
    return rotation(rot) @ c if rot.ndim == 1 else _mv(quat_to_matrix(rot), c)


def cross(robot: RigidRobot, w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """ω × v (..., dim) in the platform's coordinates (planar: φ̇ S v)."""
    if robot.kind == "spatial":
        return np.cross(w, v)
    return w[..., :1] * np.stack([-v[..., 1], v[..., 0]], axis=-1)


def consistent_state(robot: RigidRobot, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(q, q̇) with Φ = 0 and Φ̇ = 0 for a platform pose and twist: r = p + A c, ṙ = v + ω × A c, ė = ½ Eᵀ ω,
    θ and θ̇ by inverse kinematics (l = ‖r + A b_i − a_i‖, l̇ = u_i · (ṙ + ω × A b_i))."""
    dim = robot.platform.dim
    rot = np.asarray(pose.orientation, float).reshape(-1)
    if robot.kind == "spatial":
        rot = rot / np.linalg.norm(rot)
    w = np.asarray(pose.angular_velocity, float).reshape(-1)
    w = w if robot.kind == "spatial" else w[-1:]
    ac = world_com(robot, rot)
    r = np.asarray(pose.position, float)[:dim] + ac
    rd = np.asarray(pose.velocity, float)[:dim] + cross(robot, w, ac)
    rotd = 0.5 * e_matrix(rot).T @ w if robot.kind == "spatial" else w
    s_, Jr = _levers(robot, rot)
    d = r + s_ - robot.exits
    l = np.linalg.norm(d, axis=1)
    ld = np.einsum("ij,ij->i", d, rd + Jr @ rotd) / l
    rho = robot.cables.winch_radius
    return (np.concatenate([r, rot, (l - robot.cables.l0) / rho]), np.concatenate([rd, rotd, ld / rho]))


def pose_of(robot: RigidRobot, q: np.ndarray, qd: np.ndarray) -> Pose:
    """The platform-origin :class:`Pose` of a state (q, q̇): p = r − A c, v = ṙ − ω × A c, ω = 2 E ė (states (..., s):
    each field with the leading axes)."""
    r, rot, _ = split(robot, q)
    rd, rotd, _ = split(robot, qd)
    w = 2.0 * _mv(e_matrix(rot), rotd) if robot.kind == "spatial" else rotd
    ac = world_com(robot, rot)
    return Pose(position=r - ac, orientation=rot.copy(), velocity=rd - cross(robot, w, ac), angular_velocity=w)


# ---------------------------------------------------------------------------------------------------------------
# The three formulations on a general M


def _kinematics(robot: RigidRobot, q: np.ndarray, qd: np.ndarray):
    return mass_matrix(robot, q), phi_q(robot, q), phi_q_dot(robot, q, qd), phi(robot, q)


def _t(A: np.ndarray) -> np.ndarray:
    """Aᵀ of each matrix of a stack (..., m, k)."""
    return np.swapaxes(A, -1, -2)


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A⁻¹ b over leading axes for vectors b (..., m) (numpy's solve reads a stacked b as matrices)."""
    return np.linalg.solve(A, b[..., None])[..., 0]


def _gen_inverse(form, B: np.ndarray) -> np.ndarray:
    """The formulation's B⁺ of each matrix of a stack B (..., m, s) → (..., s, m): Udwadia–Kalaba's SVD
    pseudo-inverse takes a stack whole; Udwadia–Kalaba–Phohomsiri's null-space basis is each matrix's own."""
    if B.ndim == 2 or type(form) is UdwadiaKalaba:
        return form.gen_inverse(B)
    flat = B.reshape((-1,) + B.shape[-2:])
    return np.stack([form.gen_inverse(b) for b in flat]).reshape(B.shape[:-2] + B.shape[:-3:-1])


def _uk_family(form: UdwadiaKalaba, K: np.ndarray, M, A, Ad, Phi, qd, f) -> Dynamics:
    """Eq 18 / eq 20 (ERRATA 3–6) on the augmented system (M + AᵀKA) q̈ + Aᵀλ = f + AᵀK b, b = −(Φ̇_q + 2χΦ_q) q̇ − φ²Φ
    the stabilised acceleration constraint; with M + AᵀKA = L Lᵀ, B = A L^{−T}, q̈ = L^{−T}(g + B⁺(b − B g)),
    g = L⁻¹ f̂, λ = −(B⁺)ᵀ B⁺(b − B g), A_vv = −L^{−T} B⁺ (Φ̇_q + 2χΦ_q). B⁺ is the formulation's own (SVD or N Bᵀ).
    Every array may carry the same leading axes (a batch of states)."""
    c1, c2, _ = form.coefficients()
    D = Ad + c1 * A
    b = -_mv(D, qd) - c2 * Phi
    L = np.linalg.cholesky(M + (_t(A) * K[..., None, :]) @ A)
    B = _t(np.linalg.solve(L, _t(A)))
    g = _solve(L, f + _mv(_t(A), K * b))
    Bp = _gen_inverse(form, B)
    y = _mv(Bp, b - _mv(B, g))
    Lt = _t(L)
    qdd = _solve(Lt, g + y)
    return Dynamics(qdd, -_mv(_t(Bp), y), -np.linalg.solve(Lt, Bp @ D))


def _penalty(form: Penalty, K: np.ndarray, M, A, Ad, Phi, qd, f) -> Dynamics:
    """Eq 10, (M + αΦ_qᵀΦ_q) q̈ = f − αΦ_qᵀ c, c = (Φ̇_q + 2ξωΦ_q) q̇ + ω²Φ, with M + αAᵀA = M̃ + AᵀΛA, M̃ = M + AᵀKA = L Lᵀ,
    Λ = α − K: push-through form with B = A L^{−T}, R = Λ⁻¹ + BBᵀ, u = R⁻¹(B g + αΛ⁻¹ c), q̈ = L^{−T}(g − Bᵀ u),
    λ = α(Φ_q q̈ + c) = α(1 − αΛ⁻¹) c + αΛ⁻¹ u, A_vv = −L^{−T} Bᵀ R⁻¹ αΛ⁻¹ (Φ̇_q + 2ξωΦ_q).
    K = 0 is the point-mass algebra of :class:`~cdpr_cli.core.mechanics.formulations.Penalty`. Every array may carry
    the same leading axes."""
    c1, c2, alpha = form.coefficients()
    D = Ad + c1 * A
    c = _mv(D, qd) + c2 * Phi
    lam_ = alpha - K
    L = np.linalg.cholesky(M + (_t(A) * K[..., None, :]) @ A)
    B = _t(np.linalg.solve(L, _t(A)))
    g = _solve(L, f)
    R = np.eye(K.shape[-1]) * (1.0 / lam_)[..., None, :] + B @ _t(B)
    w = alpha / lam_
    u = _solve(R, _mv(B, g) + w * c)
    Lt = _t(L)
    qdd = _solve(Lt, g - _mv(_t(B), u))
    lam = alpha * (1.0 - w) * c + w * u
    A_vv = -np.linalg.solve(Lt, _t(B) @ np.linalg.solve(R, w[..., :, None] * D))
    return Dynamics(qdd, lam, A_vv)


def ukp_weight(M: np.ndarray, A: np.ndarray):
    """The weight w of Udwadia–Phohomsiri's M + w AᵀA: tr M / tr AᵀA, so neither term swamps the other (a float, or
    one per matrix of stacks M (..., s, s), A (..., m, s))."""
    w = np.trace(M, axis1=-2, axis2=-1) / np.maximum(np.einsum("...ij,...ij->...", A, A), np.finfo(float).tiny)
    return float(w) if np.ndim(w) == 0 else w


def dynamics(form, robot: RigidRobot, q: np.ndarray, qd: np.ndarray, f: np.ndarray) -> Dynamics:
    """q̈, λ (n_constraints,) and A_vv (s × s) of a rigid-platform robot under ``form``, one of
    :class:`~cdpr_cli.core.mechanics.formulations.Penalty`,
    :class:`~cdpr_cli.core.mechanics.formulations.UdwadiaKalaba`,
    :class:`~cdpr_cli.core.mechanics.formulations.UdwadiaKalabaPhohomsiri` (the module docstring gives the
    augmentations). States (q, q̇, f) (..., s) with leading axes give every result with those axes: a batch of states
    in one call (the filter's difference Jacobian)."""
    M, A, Ad, Phi = _kinematics(robot, q, qd)
    nc = robot.n_constraints
    K = np.zeros(nc)
    if isinstance(form, UdwadiaKalabaPhohomsiri):
        return _uk_family(form, np.asarray(ukp_weight(M, A))[..., None] * np.ones(nc), M, A, Ad, Phi, qd, f)
    if robot.kind == "spatial":
        K[-1] = robot.augmentation()
    if isinstance(form, UdwadiaKalaba):
        return _uk_family(form, K, M, A, Ad, Phi, qd, f)
    if isinstance(form, Penalty):
        return _penalty(form, K, M, A, Ad, Phi, qd, f)
    if isinstance(form, Projection):
        raise TypeError("the projection method of a rigid platform is the simulator's plant (rigid_simulate)")
    raise TypeError(f"unknown formulation {form!r}")


def ideal_multipliers(robot: RigidRobot, q: np.ndarray, qd: np.ndarray, f: np.ndarray) -> np.ndarray:
    """λ that keeps Φ̈ = 0 without stabilisation (Udwadia–Kalaba with χ = φ = 0): the cable forces, as
    :func:`cdpr_cli.core.mechanics.formulations.ideal_multipliers` for the point mass."""
    return dynamics(UdwadiaKalaba(chi=0.0, phi=0.0), robot, q, qd, f).lam


def kinetic_energy(robot: RigidRobot, q: np.ndarray, qd: np.ndarray) -> float:
    """½ q̇ᵀ M q̇ (J): platform translation and rotation (½ ω'ᵀJ'ω' = 2 ėᵀGᵀJ'Gė) and the motors."""
    return float(0.5 * qd @ mass_matrix(robot, q) @ qd)


def potential_energy(robot: RigidRobot, q: np.ndarray) -> float:
    """−m g·r (J): gravity on the centre of mass."""
    return float(-robot.platform.mass * robot.gravity_vector @ split(robot, q)[0])
