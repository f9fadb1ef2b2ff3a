"""Geometry from data: the exit points, l0, winch radii, angle offsets (and a rigid platform's attachment points)
a robot really has.

The identification problem (DESIGN.md, "Geometry from data"). Unknowns: the poses at K chosen samples (a point
mass's positions p_k; a rigid platform's frame origin p_k and rotation R_k = exp([w_k]×) R0_k about the FK's
R0_k, planar R(φ_k)), the fitted geometry parameters β and, with a tracker in another frame, its transform
(R, t). Residuals, each divided by its 1σ:

* every measured cable length at every chosen pose, eq 3 against eq 2:
  ``e_ki = l0_i + r_i (φ_ki − o_i)/s_i − ‖p_k + R_k b_i − a_i‖`` (φ the logged angle, s the angle sign, o the
  angle offset: the robot file's convention θ = (φ − o)/s; b_i the attachment in the platform frame, 0 for a
  point mass); its pose row is −[u_kiᵀ, (R_k b_i × u_ki)ᵀ J_l(w_k)] (planar: −[u_kiᵀ, u_ki · S R_k b_i]),
  its attachment row −(R_kᵀ u_ki)ᵀ, u_ki the unit vector from the exit point to the attachment;
* with a tracker, ``p_k − (R ref_k + t)``, R = exp([ω]×) R0; on a rigid platform also its orientation,
  ``Log(R_k (R Q_k)ᵀ)`` (Q_k the tracker's rotation of the platform frame; the world-frame rotation error, its own
  1σ), both in 3-D (a planar platform at z = 0 turning about z, as its estimate is evaluated): the pose row of
  the rotation is J_l(r)⁻¹ J_l(w_k) (planar J_l(r)⁻¹ e_z), the transform's −J_l(r)⁻¹ E J_l(ω), E = R_k (R Q_k)ᵀ;
* a weak prior ``(β − β_nominal)/σ_prior`` (the nominal file's ``[calibration]`` or a tape measure's 10 mm):
  it leaves every combination the data determine alone and gives the rest the prior's σ, so each fitted
  value has a finite, honest σ; the combinations the data cannot determine are held at the nominal values
  (a truncated SVD: rows of 1σ :data:`PIN_SIGMA` along them), where the prior alone would let the data's
  faint, nonlinear pull move them.

The gauge is fixed explicitly (:func:`gauge_basis`): without a reference in the robot's own frame, a rigid
motion of the whole frame (exit points and poses together; with a tracker, absorbed by its transform) leaves
every residual unchanged, so the exit points move only orthogonally to the rigid motions of the nominal
points (Σδa_i = 0, Σ (a_i − ā) × δa_i = 0: the fit is Kabsch-aligned onto the nominal points). Without any
reference and with both l0 and winch radii fitted, a common scale of everything is free too: the exit points
then also keep the nominal's size (Σ (a_i − ā)·δa_i = 0). An angle offset and l0 of one cable enter only as
l0 − r o/s: with both asked for, the offsets are held (:func:`resolve_fit` says so). With a rigid platform's
attachments fitted, the platform frame's own choice is a gauge too (b_i → R0ᵀ(b_i − c), every pose compensating:
6 DOF spatial, 3 planar): the attachments move only orthogonally to the rigid motions of the nominal ones.

Identifiability: the poses (and their 3 or 6 columns of the Jacobian per sample) are eliminated by the Schur
complement; the eigen-decomposition of the reduced, whitened information matrix in *units* (each parameter
scaled to a change that moves a cable length by about 1 mm) gives the combinations the log determines with
their σ (1/s_j units), the ones it cannot (σ above :data:`IDENTIFIED_SIGMA` units), and the covariance.
Solved by ``scipy.optimize.least_squares`` (trust-region reflective, the analytic sparse Jacobian, LSMR).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from cdpr_cli.core.mechanics.pulleys import Pulleys, pulley_state
from cdpr_cli.core.mechanics.rigid import quat_exp, quat_to_matrix

GROUPS = ("exit_points", "attachment", "l0", "winch_radius", "angle_offset", "pulley_radius")
POINT_GROUPS = ("exit_points", "attachment")  # groups of points (n, dim), fitted in a gauge's basis
FRAMES = ("none", "robot", "fit")  # no reference / a reference in the robot's frame / in another frame
UNIT_M = 1e-3  # a parameter's unit: the change that moves a cable length by about this much
RANK_RTOL = 1e-6  # numerical rank: singular values above this fraction of the largest (s² carries ~1e-16)
PIN_SIGMA = 1e-3  # units: how tightly an unidentified combination is held at its nominal value
IDENTIFIED_SIGMA = 1.0  # a combination is identified when its 1σ is at most this many units (1 mm)
#: prior 1σ when the nominal file states none: a tape measure's 10 mm, 0.1 rad; winch radii: a fraction (1 %)
PRIOR_DEFAULT = {"exit_points": 0.01, "attachment": 0.01, "l0": 0.01, "winch_radius": 0.01, "angle_offset": 0.1,
                 "pulley_radius": 0.01}


@dataclass(frozen=True, eq=False)
class Geometry:
    """The parameters cdpr calibrates, per cable: exit points (n, dim) m, l0 (n,) m, winch radii (n,) m,
    angle offsets (n,) rad; ``angle_sign`` (n,) ±1 is a fact of the wiring, never fitted; with pulleys their radii
    (n,) m (0: a fixed exit point) and swivel axes (n, 3), never fitted; on a rigid platform the attachment points
    (n, dim) m in the platform frame (dim 3 spatial, 2 planar; a point mass: None, dim 3)."""

    exit_points: np.ndarray
    l0: np.ndarray
    winch_radius: np.ndarray
    angle_offset: np.ndarray
    angle_sign: np.ndarray
    pulley_radius: np.ndarray | None = None
    pulley_axis: np.ndarray | None = None
    attachments: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return int(self.exit_points.shape[1])

    @property
    def pose_dof(self) -> int:
        """Unknowns of a pose: 3 (a point mass's position; a planar platform's x, y, φ) or 6 (spatial)."""
        return 6 if self.attachments is not None and self.dim == 3 else 3

    def geometric(self, p: np.ndarray, R: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The cables' geometric lengths (K, n) at positions ``p`` (K, dim) (a rigid platform: its frame's origin,
        rotated by R (K, dim, dim)), their gradients u = ∂l/∂p (K, n, dim) (∂l/∂a = −u), the rotated attachments
        s = R b (K, n, dim) (None for a point mass: ∂l/∂b = Rᵀu) and, with pulleys, ∂l/∂ρ (K, n):
        ‖p + R b − a‖ (eq 2) without pulleys, the pulley model's length with
        (:mod:`cdpr_cli.core.mechanics.pulleys`)."""
        if self.pulley_radius is None:
            s = None if self.attachments is None else np.einsum("kab,ib->kia", R, self.attachments)
            diff = p[:, None, :] - self.exit_points[None]
            if s is not None:
                diff = diff + s
            d = np.linalg.norm(diff, axis=2)
            return d, diff / d[..., None], s, None
        st = pulley_state(self.exit_points, Pulleys(self.pulley_radius, self.pulley_axis), p)
        return st.l, st.u, None, st.dl_dradius

    @property
    def n(self) -> int:
        return len(self.l0)

    def lengths(self, phi: np.ndarray) -> np.ndarray:
        """Eq 3 with the robot file's angle convention: l = l0 + r (φ − o)/s, φ (..., n) logged angles."""
        return self.l0 + self.winch_radius * (phi - self.angle_offset) / self.angle_sign

    def vector(self, groups: tuple[str, ...]) -> np.ndarray:
        return np.concatenate([np.ravel(getattr(self, g)) for g in groups]) if groups else np.zeros(0)


@dataclass(frozen=True, eq=False)
class Problem:
    """The chosen samples: logged angles ``phi`` (K, n), rad (all finite); the tracker's positions ``ref``
    (K, 3) in its own frame or None (on a rigid platform with its rotations ``ref_rot`` (K, 3, 3) of the platform
    frame); first poses ``p0`` (K, pose_dof) in the robot's frame (a point mass: its
    positions; planar: x, y, φ; spatial: the position and a rotation vector about ``rot0`` (K, 3, 3), the
    poses' first rotations); the frame mode (:data:`FRAMES`) and, for ``fit``, the first transform
    robot ← tracker (R0, t0)."""

    phi: np.ndarray
    p0: np.ndarray
    rot0: np.ndarray | None = None
    ref: np.ndarray | None = None
    ref_rot: np.ndarray | None = None
    frame: str = "none"
    R0: np.ndarray = field(default_factory=lambda: np.eye(3))
    t0: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def K(self) -> int:
        return self.phi.shape[0]


@dataclass(frozen=True)
class Fit:
    """What is fitted and how: the parameter groups, the gauge (its names), the notes that explain any
    group held, the priors' 1σ per group, and the first 1σ of a length, a tracker coordinate and (a rigid
    platform's) a tracker's rotation (rad, about each axis)."""

    groups: tuple[str, ...]
    gauge: tuple[str, ...]
    notes: tuple[str, ...]
    prior: dict
    sigma_length: float
    sigma_ref: float = 1e-4
    sigma_rot: float = 1e-3


PLATFORM_GAUGE = "platform frame"  # the gauge's name for the platform frame's own choice (attachments fitted)


def resolve_fit(requested: tuple[str, ...], frame: str, n: int, kind: str = "point"
                ) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
    """The groups actually fitted, the gauge's names and notes, from the requested groups, the frame mode and
    the platform's kind (``point``, ``planar`` or ``spatial``).

    l0 and angle offset of a cable are one parameter (l0 − r o/s): with both requested, offsets are held. With the
    attachments fitted, the platform frame is a gauge of its own: b_i → R0ᵀ(b_i − c) with every pose compensating
    (p_k → p_k + R_k c, R_k → R_k R0) leaves every length unchanged (6 DOF spatial, 3 planar); with a tracker
    (``frame`` not ``none``) its measured poses fix the platform frame (the tracker's body frame) instead.
    """
    groups = tuple(g for g in GROUPS if g in requested)
    notes: list[str] = []
    if "l0" in groups and "angle_offset" in groups:
        groups = tuple(g for g in groups if g != "angle_offset")
        notes.append("angle offsets held at the robot file's values: a cable's l0 and angle offset enter only as "
                     "l0 − r·offset/sign, one parameter (fitted as l0)")
    gauge: list[str] = []
    if "exit_points" in groups and frame != "robot":
        gauge += (["translation x, y", "rotation about z"] if kind == "planar" else
                  ["translation x, y, z", "rotation about x, y, z"])
        if frame == "none" and "l0" in groups and "winch_radius" in groups:
            gauge.append("scale")
    if gauge:
        why = ("the tracker's frame transform absorbs a rigid motion of the robot's frame" if frame == "fit" else
               "cable lengths do not change under a rigid motion of the frame"
               + (" nor, with l0 and winch radii free, a common scale" if "scale" in gauge else ""))
        notes.append(f"gauge ({why}): the exit points are fitted Kabsch-aligned onto the nominal ones "
                     "(no net translation or rotation" + (" or scale" if "scale" in gauge else "") + " of them)")
    if "attachment" in groups and frame != "none":
        notes.append("the tracker measures the platform frame's pose: the attachment points are fitted in the "
                     "tracker's body frame, taken as the platform frame (no gauge)")
    elif "attachment" in groups:
        gauge.append(PLATFORM_GAUGE)
        notes.append("gauge (cable lengths do not change when the platform frame moves on the platform, the poses "
                     "compensating): the attachment points are fitted Kabsch-aligned onto the nominal ones (no net "
                     "translation or rotation of them in the platform frame)")
    return groups, tuple(gauge), tuple(notes)


def gauge_basis(a: np.ndarray, gauge: tuple[str, ...]) -> np.ndarray:
    """(dn, dn − g) orthonormal basis of the point changes δa left free by the gauge: orthogonal to the
    g infinitesimal rigid motions (and, with ``scale`` in ``gauge``, scale) of the points ``a`` (n, d) about
    their centroid (d = 3: 3 translations, 3 rotations; d = 2: 2 and the turn about z)."""
    n, dim = a.shape
    if not gauge:
        return np.eye(dim * n)
    c = a - a.mean(axis=0)
    cols = [np.tile(e, n) for e in np.eye(dim)]  # translations
    if dim == 3:
        cols += [np.cross(e, c).ravel() for e in np.eye(3)]  # rotations ω × (a_i − ā)
    else:
        cols.append(np.column_stack([-c[:, 1], c[:, 0]]).ravel())
    if "scale" in gauge:
        cols.append(c.ravel())
    T = np.column_stack(cols)
    u, s, _ = np.linalg.svd(T, full_matrices=True)
    rank = int(np.count_nonzero(s > 1e-9 * s[0]))
    return u[:, rank:]


def _so3(w: np.ndarray) -> np.ndarray:
    """[w]×, the cross-product matrices (..., 3, 3) of vectors ``w`` (..., 3)."""
    w = np.asarray(w, dtype=float)
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return W


def rotation(w: np.ndarray) -> np.ndarray:
    """exp([ω]×), Rodrigues."""
    th = float(np.linalg.norm(w))
    W = _so3(w)
    if th < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + np.sin(th) / th * W + (1.0 - np.cos(th)) / th**2 * (W @ W)


def _left_jacobian_inverse(r: np.ndarray) -> np.ndarray:
    """J_l(r)⁻¹ of SO(3) for rotation vectors ``r`` (K, 3): I − ½[r]× + (1/θ² − (1 + cos θ)/(2θ sin θ)) [r]×²."""
    th = np.linalg.norm(r, axis=1)[:, None, None]
    W = _so3(r)
    small = th < 1e-6
    safe = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0, 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    return np.eye(3) - 0.5 * W + c * (W @ W)


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """J_l(ω) of SO(3): d(exp([ω]×) v)/dω = −[exp([ω]×) v]× J_l(ω); ``w`` (3,) or (K, 3)."""
    w2 = np.atleast_2d(w)
    th = np.linalg.norm(w2, axis=1)[:, None, None]
    W = _so3(w2)
    small = th < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 0.0, (safe - np.sin(safe)) / safe**3)
    J = np.eye(3) + a * W + b * (W @ W)
    return J if np.ndim(w) == 2 else J[0]


class Layout:
    """The unknown vector x = [poses (m K: a point mass's or planar platform's 3, a spatial platform's 6 per
    sample); z (exit points in the gauge's basis); z_b (attachments in the platform gauge's basis); l0; r; o;
    ω, t] and the residual rows [cables (K n); tracker (3K); prior], with the physical parameter vector of each
    group."""

    def __init__(self, nominal: Geometry, problem: Problem, fit: Fit) -> None:
        self.nominal, self.problem, self.fit = nominal, problem, fit
        n, K, dim = nominal.n, problem.K, nominal.dim
        self.m = nominal.pose_dof
        if problem.ref is not None and (nominal.attachments is None) != (problem.ref_rot is None):
            raise ValueError("a rigid platform's tracker reference needs its rotations (a point mass's has none)")
        self.P0 = self.m * K  # the pose columns come first
        self.bases = {g: gauge_basis(getattr(nominal, "exit_points" if g == "exit_points" else "attachments"),
                                     tuple(x for x in fit.gauge if (x == PLATFORM_GAUGE) == (g == "attachment")))
                      for g in POINT_GROUPS if g in fit.groups}
        self.N = self.bases.get("exit_points", np.zeros((dim * n, 0)))
        sizes = {g: n for g in GROUPS} | {g: B.shape[1] for g, B in self.bases.items()}
        self.slices: dict[str, slice] = {}
        at = self.P0
        for g in fit.groups:
            self.slices[g] = slice(at, at + sizes[g])
            at += sizes[g]
        self.n_geometry = at - self.P0
        self.frame_slice = slice(at, at + 6) if problem.frame == "fit" else slice(at, at)
        at += self.frame_slice.stop - self.frame_slice.start
        self.size = at
        self.n_cable_rows = K * n
        self.ref_per_pose = 0 if problem.ref is None else 3 if problem.ref_rot is None else 6
        self.n_ref_rows = self.ref_per_pose * K
        self.sigma_rot = fit.sigma_rot  # 1σ of a tracker's rotation (rad), re-estimated by :func:`solve`
        self.n_prior_rows = self.n_geometry
        # units: the change of each unknown that moves a length by about UNIT_M
        span = float(np.max(np.abs(problem.phi))) if problem.phi.size else 1.0
        pos0 = problem.p0[:, :dim]
        radius = float(np.max(np.linalg.norm(pos0 - pos0.mean(axis=0), axis=1))) if K else 1.0
        u = np.full(self.size, UNIT_M)
        if nominal.attachments is not None:  # a pose's rotation: a radian moves a length by the platform's size
            reach = max(float(np.max(np.linalg.norm(nominal.attachments, axis=1))), 0.01)
            u[:self.P0].reshape(K, self.m)[:, dim:] = UNIT_M / reach
        for g, sl in self.slices.items():
            if g == "winch_radius":
                u[sl] = UNIT_M / max(span, 1.0)
            elif g == "angle_offset":
                u[sl] = UNIT_M / nominal.winch_radius
        u[self.frame_slice.start:self.frame_slice.start + 3] = UNIT_M / max(radius, 0.1)
        self.units = u
        self.pin: np.ndarray | None = None  # (q, P) combinations (units) held at pin_at by PIN_SIGMA rows
        self.pin_at = np.zeros(self.size - self.P0)

    # ------------------------------------------------------------------------------------ x <-> values
    def x0(self) -> np.ndarray:
        x = np.zeros(self.size)
        x[:self.P0] = self.problem.p0.ravel()
        for g, sl in self.slices.items():
            if g not in POINT_GROUPS:
                x[sl] = getattr(self.nominal, g)
        return x

    def geometry(self, x: np.ndarray) -> Geometry:
        nom = self.nominal
        vals = {g: getattr(nom, g) for g in GROUPS if g != "attachment"} | {"attachments": nom.attachments}
        for g, sl in self.slices.items():
            if g in POINT_GROUPS:
                key = "exit_points" if g == "exit_points" else "attachments"
                vals[key] = getattr(nom, key) + (self.bases[g] @ x[sl]).reshape(-1, nom.dim)
            else:
                vals[g] = x[sl]
        return Geometry(**vals, angle_sign=nom.angle_sign, pulley_axis=nom.pulley_axis)

    def poses(self, x: np.ndarray) -> np.ndarray:
        """(K, m): the pose unknowns per sample."""
        return x[:self.P0].reshape(-1, self.m)

    def positions(self, x: np.ndarray) -> np.ndarray:
        """(K, dim): the point mass's or the platform frame origin's positions."""
        return self.poses(x)[:, :self.nominal.dim]

    def rotations(self, x: np.ndarray) -> np.ndarray | None:
        """(K, dim, dim): the platform's rotations (spatial exp([w_k]×) rot0_k, planar R(φ_k)); None for a
        point mass."""
        if self.nominal.attachments is None:
            return None
        q = self.poses(x)
        if self.nominal.dim == 2:
            c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
            return np.stack([np.stack([c, -s], axis=1), np.stack([s, c], axis=1)], axis=1)
        return quat_to_matrix(quat_exp(q[:, 3:])) @ self.problem.rot0

    def _lengths(self, x: np.ndarray) -> tuple[Geometry, np.ndarray, np.ndarray, np.ndarray | None,
                                               np.ndarray | None, np.ndarray | None]:
        """The geometry, the geometric lengths (K, n), ∂l/∂pose (K, n, m), u = ∂l/∂p (K, n, dim), ∂l/∂b (K, n, dim)
        and ∂l/∂ρ at ``x`` (module docstring: a spatial pose's rotation row is (R b × u)ᵀ J_l(w), a planar one's
        u · S R b, S the quarter turn; ∂l/∂b = Rᵀu)."""
        g = self.geometry(x)
        R = self.rotations(x)
        d, u, s, drho = g.geometric(self.positions(x), R)
        if s is None:
            return g, d, u, u, None, drho
        if g.dim == 2:
            turn = (u[..., 1] * s[..., 0] - u[..., 0] * s[..., 1])[..., None]
        else:
            turn = np.einsum("kia,kab->kib", np.cross(s, u), _left_jacobian(self.poses(x)[:, 3:]))
        return g, d, np.concatenate([u, turn], axis=2), u, np.einsum("kab,kia->kib", R, u), drho

    def transform(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R, t), robot ← tracker."""
        pr = self.problem
        if pr.frame != "fit":
            return np.eye(3), np.zeros(3)
        w = x[self.frame_slice]
        return rotation(w[:3]) @ pr.R0, pr.t0 + w[3:]

    def prior_sigma(self) -> np.ndarray:
        out = []
        for g in self.fit.groups:
            size = self.slices[g].stop - self.slices[g].start
            out.append(np.full(size, float(self.fit.prior[g])))
        return np.concatenate(out) if out else np.zeros(0)

    # ------------------------------------------------------------------------------------ residuals
    def residuals(self, x: np.ndarray, sigma_length: float, sigma_ref: float, prior: bool = True) -> np.ndarray:
        g = self.geometry(x)
        p = self.positions(x)
        d = g.geometric(p, self.rotations(x))[0]  # (K, n)
        parts = [((g.lengths(self.problem.phi) - d) / sigma_length).ravel()]
        if self.problem.ref is not None:
            e_p, e_r = self.tracker_errors(x)
            parts.append((e_p / sigma_ref if e_r is None else
                          np.concatenate([e_p / sigma_ref, e_r / self.sigma_rot], axis=1)).ravel())
        if prior and self.n_geometry:
            beta = x[self.P0:self.P0 + self.n_geometry]
            parts.append((beta - self._beta_nominal()) / self.prior_sigma())
        if prior and self.pin is not None:
            parts.append(self.pin @ ((x[self.P0:] - self.pin_at) / self.units[self.P0:]) / PIN_SIGMA)
        return np.concatenate(parts)

    def rotations3(self, x: np.ndarray) -> np.ndarray:
        """(K, 3, 3): the platform's rotations in 3-D (planar: about z by φ_k)."""
        R = self.rotations(x)
        if R.shape[1] == 3:
            return R
        out = np.zeros((R.shape[0], 3, 3))
        out[:, :2, :2], out[:, 2, 2] = R, 1.0
        return out

    def tracker_errors(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The tracker's position errors p_k − (R ref_k + t) (K, 3) (a planar platform's p at z = 0) and, on a
        rigid platform, the rotation errors Log(R_k (R Q_k)ᵀ) (K, 3) (else None)."""
        pr = self.problem
        R, t = self.transform(x)
        p = self.positions(x)
        if p.shape[1] == 2:
            p = np.column_stack([p, np.zeros(p.shape[0])])
        e_p = p - (pr.ref @ R.T + t)
        if pr.ref_rot is None:
            return e_p, None
        E = self.rotations3(x) @ np.swapaxes(R @ pr.ref_rot, 1, 2)
        return e_p, Rotation.from_matrix(E).as_rotvec()

    def _beta_nominal(self) -> np.ndarray:
        out = []
        for g, sl in self.slices.items():
            out.append(np.zeros(sl.stop - sl.start) if g in POINT_GROUPS else getattr(self.nominal, g))
        return np.concatenate(out) if out else np.zeros(0)

    def jacobian(self, x: np.ndarray, sigma_length: float, sigma_ref: float, prior: bool = True) -> sparse.csr_matrix:
        """The analytic Jacobian of :meth:`residuals`, sparse (each cable row: its pose's m columns, its cable's
        parameters and the point groups' bases; each tracker row: its pose and the transform)."""
        pr, K, n, m = self.problem, self.problem.K, self.nominal.n, self.m
        g, _, dpose, u, db, dl_drho = self._lengths(x)
        rows, cols, vals = [], [], []
        r_idx = np.arange(K * n).reshape(K, n)
        # ∂e/∂pose_k = −∂l/∂pose_k
        rows.append(np.repeat(r_idx.ravel(), m))
        cols.append((m * np.arange(K)[:, None, None] + np.arange(m)[None, None, :]).repeat(n, axis=1).ravel())
        vals.append((-dpose / sigma_length).ravel())
        for grp, sl in self.slices.items():
            if grp in POINT_GROUPS:  # ∂e_ki/∂z = u_kiᵀ N[di:di+d] (exit points), −(R_kᵀu_ki)ᵀ N_b[di:di+d]
                w = sl.stop - sl.start
                Ni = self.bases[grp].reshape(n, g.dim, w)
                grad = u if grp == "exit_points" else -db
                block = np.einsum("kic,icm->kim", grad, Ni) / sigma_length  # (K, n, w)
                rows.append(np.repeat(r_idx.ravel(), w))
                cols.append(np.tile(np.arange(sl.start, sl.stop), K * n))
                vals.append(block.ravel())
                continue
            if grp == "l0":
                d = np.ones((K, n))
            elif grp == "winch_radius":
                d = (pr.phi - g.angle_offset) / g.angle_sign
            elif grp == "pulley_radius":  # e = l_model − l_geometric(ρ)
                d = -dl_drho
            else:  # angle_offset
                d = np.broadcast_to(-g.winch_radius / g.angle_sign, (K, n))
            rows.append(r_idx.ravel())
            cols.append(np.tile(np.arange(sl.start, sl.stop), K))
            vals.append((d / sigma_length).ravel())
        at = K * n
        if pr.ref is not None:
            q = self.ref_per_pose
            rr = (at + q * np.arange(K)[:, None] + np.arange(3)).ravel()  # the position rows
            dim = self.nominal.dim if self.nominal.attachments is not None else 3
            rows.append((at + q * np.arange(K)[:, None] + np.arange(dim)).ravel())
            cols.append((m * np.arange(K)[:, None] + np.arange(dim)).ravel())
            vals.append(np.full(dim * K, 1.0 / sigma_ref))
            f0 = self.frame_slice.start
            w = x[self.frame_slice][:3] if pr.frame == "fit" else np.zeros(3)
            Jl = _left_jacobian(w)
            if pr.frame == "fit":
                v = pr.ref @ (rotation(w) @ pr.R0).T  # R ref_k
                # ∂(p − R ref − t)/∂ω = [R ref]× J_l ; ∂/∂t = −I
                dw = np.einsum("kab,bc->kac", _so3(v), Jl) / sigma_ref  # (K, 3, 3)
                rows.append(np.repeat(rr, 3))
                cols.append(np.tile(f0 + np.arange(3), 3 * K))
                vals.append(dw.ravel())
                rows.append(rr)
                cols.append(np.tile(f0 + 3 + np.arange(3), K))
                vals.append(np.full(3 * K, -1.0 / sigma_ref))
            if pr.ref_rot is not None:  # the rotation rows (module docstring)
                ro = at + q * np.arange(K)[:, None] + 3 + np.arange(3)  # (K, 3)
                R, _ = self.transform(x)
                E = self.rotations3(x) @ np.swapaxes(R @ pr.ref_rot, 1, 2)
                Ji = _left_jacobian_inverse(Rotation.from_matrix(E).as_rotvec()) / self.sigma_rot
                if dim == 2:  # ∂/∂φ_k: J_l(r)⁻¹ e_z
                    rows.append(ro.ravel())
                    cols.append(np.repeat(m * np.arange(K) + 2, 3))
                    vals.append(Ji[:, :, 2].ravel())
                else:  # ∂/∂w_k: J_l(r)⁻¹ J_l(w_k)
                    rows.append(np.repeat(ro.ravel(), 3))
                    cols.append(np.tile(m * np.arange(K)[:, None, None] + 3 + np.arange(3), (1, 3, 1)).ravel())
                    vals.append((Ji @ _left_jacobian(self.poses(x)[:, 3:])).ravel())
                if pr.frame == "fit":  # ∂/∂ω: −J_l(r)⁻¹ E J_l(ω)
                    rows.append(np.repeat(ro.ravel(), 3))
                    cols.append(np.tile(f0 + np.arange(3), 3 * K))
                    vals.append((-(Ji @ E) @ Jl).ravel())
            at += q * K
        n_rows = at
        if prior and self.n_geometry:
            c = self.P0 + np.arange(self.n_geometry)
            rows.append(at + np.arange(self.n_geometry))
            cols.append(c)
            vals.append(1.0 / self.prior_sigma())
            n_rows += self.n_geometry
        if prior and self.pin is not None:
            q, P = self.pin.shape
            dense = self.pin / self.units[self.P0:] / PIN_SIGMA
            rows.append(np.repeat(n_rows + np.arange(q), P))
            cols.append(np.tile(self.P0 + np.arange(P), q))
            vals.append(dense.ravel())
            n_rows += q
        return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                 shape=(n_rows, self.size))


@dataclass(frozen=True, eq=False)
class Identifiability:
    """The reduced (poses eliminated), whitened information of the parameters in units: its eigenvalues s²
    and vectors (columns, in the unknown vector's parameter order), the covariance with the prior and the
    data's numerical rank and condition."""

    singular_values: np.ndarray  # s_j, descending; σ of combination j is 1/s_j units
    vectors: np.ndarray  # (P, P), column j = combination j in units
    covariance: np.ndarray  # (P, P) in units, data + prior
    identified: np.ndarray  # (P,) bool per combination
    rank: int
    condition: float  # s_max / s_min over the identified combinations

    @property
    def n_identified(self) -> int:
        return int(np.count_nonzero(self.identified))


def _pose_blocks(layout: Layout, x: np.ndarray, sigma_length: float, sigma_ref: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The whitened data rows of the Jacobian in units, pose by pose: A_k (K, m, d) on the pose's own d columns
    and B_k (K, m, P) on the parameters (m = n cable rows, + 3 tracker rows)."""
    K, n, d = layout.problem.K, layout.nominal.n, layout.m
    J = (layout.jacobian(x, sigma_length, sigma_ref, prior=False) @ sparse.diags(layout.units)).tocsr()
    P0 = layout.P0
    idx = [np.arange(K * n).reshape(K, n)]
    if layout.problem.ref is not None:
        q = layout.ref_per_pose
        idx.append(K * n + np.arange(q * K).reshape(K, q))
    rows = np.concatenate(idx, axis=1)  # (K, m)
    where = np.empty(J.shape[0], dtype=np.int64)  # row -> its place among its pose's rows
    where[rows.ravel()] = np.tile(np.arange(rows.shape[1]), K)
    coo = J[:, :P0].tocoo()
    Ak = np.zeros((K, rows.shape[1], d))  # each row's d pose columns are its own pose's
    np.add.at(Ak, (coo.col // d, where[coo.row], coo.col % d), coo.data)
    Bk = J[:, P0:].toarray()[rows]
    return Ak, Bk


def _schur(Ak: np.ndarray, Bk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F = Σ_k B_kᵀB_k − B_kᵀA_k(A_kᵀA_k)⁻¹A_kᵀB_k (the poses eliminated) and the G_k⁻¹H_k of each pose."""
    G = np.einsum("kmi,kmj->kij", Ak, Ak)
    H = np.einsum("kmi,kmp->kip", Ak, Bk)
    GH = np.linalg.solve(G, H)
    return np.einsum("kmp,kmq->pq", Bk, Bk) - np.einsum("kip,kiq->pq", H, GH), GH


def reduced_information(layout: Layout, x: np.ndarray, sigma_length: float, sigma_ref: float) -> np.ndarray:
    """The Schur complement of the poses in JᵀJ (data rows only, whitened, in units)."""
    return _schur(*_pose_blocks(layout, x, sigma_length, sigma_ref))[0]


def _prior_information(layout: Layout) -> np.ndarray:
    P = layout.size - layout.P0
    out = np.zeros(P)
    if layout.n_geometry:
        out[:layout.n_geometry] = (layout.units[layout.P0:][:layout.n_geometry]
                                   / layout.prior_sigma()) ** 2
    return out


def identifiability(layout: Layout, x: np.ndarray, sigma_length: float, sigma_ref: float) -> Identifiability:
    F = reduced_information(layout, x, sigma_length, sigma_ref)
    Pn = F.shape[0]
    prior = _prior_information(layout)
    ev, V = np.linalg.eigh(F)
    order = np.argsort(ev)[::-1]
    ev, V = ev[order], V[:, order]
    s = np.sqrt(np.clip(ev, 0.0, None))
    identified = s * IDENTIFIED_SIGMA >= 1.0
    cov = np.linalg.inv(F + np.diag(prior)) if Pn else np.zeros((0, 0))
    rank = int(np.count_nonzero(s > (s[0] if Pn else 0.0) * RANK_RTOL))
    cond = float(s[0] / s[identified][-1]) if identified.any() else float("inf")
    return Identifiability(s, V, cov, identified, rank, cond)


@dataclass(frozen=True, eq=False)
class Solution:
    layout: Layout
    x: np.ndarray
    geometry: Geometry
    positions: np.ndarray
    R: np.ndarray
    t: np.ndarray
    sigma_length: float
    sigma_ref: float
    ident: Identifiability
    cost: float
    nfev: int
    residual_length: np.ndarray  # (K, n) m, l_model − ‖p − a‖ at the solution
    residual_ref: np.ndarray | None  # (K, 3) m
    converged: bool = True  # the last solve met its tolerances (not its evaluation limit)
    sigma_rot: float | None = None  # rad, a rigid platform's tracker rotation 1σ (None: no tracker rotations)
    residual_rot: np.ndarray | None = None  # (K, 3) rad, Log(R_k (R Q_k)ᵀ) at the solution

    def parameter_sigma(self) -> dict[str, np.ndarray]:
        """1σ of every physical parameter per group (exit points, attachments (n, dim) via the gauges' bases),
        from the posterior covariance (data and prior) in units."""
        lay, C = self.layout, self.ident.covariance
        off = lay.P0
        out = {}
        for g, sl in lay.slices.items():
            i = slice(sl.start - off, sl.stop - off)
            Cu = C[i, i] * np.outer(lay.units[sl], lay.units[sl])
            if g in POINT_GROUPS:
                B = lay.bases[g]
                out[g] = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", B, Cu, B), 0, None)).reshape(-1, lay.nominal.dim)
            else:
                out[g] = np.sqrt(np.clip(np.diag(Cu), 0, None))
        if lay.problem.frame == "fit":
            i = slice(lay.frame_slice.start - off, lay.frame_slice.stop - off)
            out["frame"] = np.sqrt(np.clip(np.diag(C[i, i]), 0, None)) * lay.units[lay.frame_slice]
        return out


def _components(layout: Layout) -> list[tuple[str, int, np.ndarray]]:
    """(name, ...) of every physical parameter with its column (units) in the reduced parameter space."""
    n, off, dim = layout.nominal.n, layout.P0, layout.nominal.dim
    out = []
    for g, sl in layout.slices.items():
        i0 = sl.start - off
        if g in POINT_GROUPS:
            letter = "a" if g == "exit_points" else "b"
            for c in range(dim * n):
                out.append((f"{letter}{c // dim + 1}.{'xyz'[c % dim]}", i0, layout.bases[g][c]))
        else:
            short = {"l0": "l0", "winch_radius": "r", "angle_offset": "offset", "pulley_radius": "rho"}[g]
            for i in range(n):
                e = np.zeros(sl.stop - sl.start)
                e[i] = 1.0
                out.append((f"{short}{i + 1}", i0, e))
    if layout.problem.frame == "fit":
        i0 = layout.frame_slice.start - off
        for j, name in enumerate(("frame.rx", "frame.ry", "frame.rz", "frame.tx", "frame.ty", "frame.tz")):
            e = np.zeros(6)
            e[j] = 1.0
            out.append((name, i0, e))
    return out


def physical_map(layout: Layout) -> tuple[list[str], np.ndarray]:
    """Names of the physical parameters and the (n_phys, P) map from the reduced unknowns (units) to them
    (units): exit-point coordinates through the gauge's basis, the others one to one."""
    comps = _components(layout)
    P = layout.size - layout.P0
    M = np.zeros((len(comps), P))
    for r, (_, i0, e) in enumerate(comps):
        M[r, i0:i0 + e.size] = e
    return [c[0] for c in comps], M


def describe_combination(names: list[str], M: np.ndarray, v: np.ndarray, top: int = 4, floor: float = 0.15) -> str:
    """A combination (units) in physical parameters, its largest weights first: '0.71 a1.z − 0.70 a2.z'."""
    w = M @ v
    norm = float(np.linalg.norm(w))
    if norm == 0:
        return "0"
    w = w / norm
    idx = [i for i in np.argsort(-np.abs(w)) if abs(w[i]) >= floor][:top] or [int(np.argmax(np.abs(w)))]
    text = ""
    for k, i in enumerate(idx):
        sign = "-" if w[i] < 0 else "+"
        text += (f"{'-' if sign == '-' else ''}" if k == 0 else f" {sign} ") + f"{abs(w[i]):.2f} {names[i]}"
    return text + (" + …" if np.count_nonzero(np.abs(w) >= floor) > top else "")


def _solve(layout: Layout, x0: np.ndarray, sl: float, sr: float, max_nfev: int) -> tuple[np.ndarray, float, int, bool]:
    res = least_squares(layout.residuals, x0, jac=layout.jacobian, args=(sl, sr), method="trf", tr_solver="lsmr",
                        x_scale=layout.units, ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev,
                        # LSMR's default tolerances leave each step inexact: the trust region then crawls
                        tr_options={"atol": 1e-12, "btol": 1e-12, "maxiter": 4 * layout.size})
    return res.x, float(res.cost), int(res.nfev), bool(res.status > 0)


def _redundancy(layout: Layout, x: np.ndarray, sl: float, sr: float) -> tuple[float, float, float]:
    """Redundancy of the cable, the tracker's position and its rotation rows (Förstner's variance components:
    Σ (1 − h_ii) per group),
    h_ii = j_iᵀ(JᵀJ)⁻¹j_i by the block inverse of the poses' arrow-shaped normal matrix (with the prior)."""
    Ak, Bk = _pose_blocks(layout, x, sl, sr)
    F, GH = _schur(Ak, Bk)
    S_inv = np.linalg.inv(F + np.diag(_prior_information(layout))) if F.size else np.zeros((0, 0))
    G_inv = np.linalg.inv(np.einsum("kmi,kmj->kij", Ak, Ak))
    h = np.einsum("kmi,kij,kmj->km", Ak, G_inv, Ak)
    Z = Bk - np.einsum("kmi,kip->kmp", Ak, GH)
    h += np.einsum("kmp,pq,kmq->km", Z, S_inv, Z)
    n = layout.nominal.n
    return float(np.sum(1.0 - h[:, :n])), float(np.sum(1.0 - h[:, n:n + 3])), float(np.sum(1.0 - h[:, n + 3:]))


def solve(nominal: Geometry, problem: Problem, fit: Fit, *, max_nfev: int = 200, rounds: int = 3) -> Solution:
    """Least squares of the identification problem; the 1σ of a length (and of a tracker coordinate) re-estimated
    from the residuals of each round (variance components, Förstner 1979) and the solve repeated with them
    (``rounds=0``: the fit's σ as given)."""
    layout = Layout(nominal, problem, fit)
    x = layout.x0()
    sl, sr = fit.sigma_length, fit.sigma_ref
    nfev = 0
    for _ in range(rounds):
        x, cost, k, _ = _solve(layout, x, sl, sr, max_nfev)
        nfev += k
        rc, rr, ro = _redundancy(layout, x, sl, sr)
        res = layout.residuals(x, sl, sr, prior=False)
        nc = layout.n_cable_rows
        tracker = res[nc:nc + layout.n_ref_rows].reshape(problem.K, -1)
        new_sl = sl * np.sqrt(np.sum(res[:nc] ** 2) / rc) if rc > 0.5 else sl
        new_sr = sr * np.sqrt(np.sum(tracker[:, :3] ** 2) / rr) if rr > 0.5 else sr
        so = layout.sigma_rot
        new_so = so * np.sqrt(np.sum(tracker[:, 3:] ** 2) / ro) if ro > 0.5 else so
        done = all(abs(a / b - 1.0) < 0.05 for a, b in ((new_sl, sl), (new_sr, sr), (new_so, so)))
        sl, sr, layout.sigma_rot = max(float(new_sl), 1e-9), max(float(new_sr), 1e-9), max(float(new_so), 1e-9)
        if done:
            break
    x, cost, k, converged = _solve(layout, x, sl, sr, max_nfev)
    nfev += k
    ident = identifiability(layout, x, sl, sr)
    if not ident.identified.all():  # hold what the data cannot tell at the nominal (truncated SVD): no drift there
        layout.pin = ident.vectors[:, ~ident.identified].T
        layout.pin_at = x[layout.P0:].copy()
        layout.pin_at[:layout.n_geometry] = layout._beta_nominal()
        x, cost, k, converged = _solve(layout, x, sl, sr, max_nfev)
        nfev += k
        ident = identifiability(layout, x, sl, sr)
    g = layout.geometry(x)
    p = layout.positions(x)
    R, t = layout.transform(x)
    e_len = g.lengths(problem.phi) - g.geometric(p, layout.rotations(x))[0]
    e_ref, e_rot = (None, None) if problem.ref is None else layout.tracker_errors(x)
    return Solution(layout, x, g, p, R, t, sl, sr, ident, cost, nfev, e_len, e_ref, converged,
                    None if e_rot is None else layout.sigma_rot, e_rot)
