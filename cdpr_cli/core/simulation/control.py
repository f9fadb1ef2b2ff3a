"""The simulator's controller: inverse-dynamics feed-forward with a tension distribution, plus PD.

Conventions as in :mod:`cdpr_cli.core.mechanics.model`: cable i pulls the end-effector with force −T_i u_i
(u_i = (p − a_i)/l_i), so the point-mass equation is m p̈ = −m g e_z − Uᵀ T, and the motor equation is
J θ̈ = τ + r T − c θ̇ − τ_C. The desired motion p_d(t) therefore needs cable tensions with

    Uᵀ T = b,   b = −m (p̈_d + g e_z)                                    (wrench balance)

and motor torques  τ_ff = J θ̈_d + c θ̇_d − r T_d (+ τ̂_C, nominal Coulomb compensation).

With n > 3 cables the tensions are redundant; :func:`distribute_tensions` picks the minimum-norm
distribution whose every tension is ≥ ``t_min`` (closed form on the 1-D null space for n = 4, a
least-distance program on the null space for n ≥ 5), for exit points anywhere: suspended robots and
fully constrained frames whose lower cables pull down. :func:`check_workspace` refuses poses no taut
cables can hold. The PD loop acts on the *measured* (quantised) motor angles
and on a low-pass-filtered finite-difference speed (:class:`PDController`).

Everything here uses the *nominal* robot (the robot file): the controller does not know the true
geometry when the simulator adds a calibration error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_cli.core.mechanics.model import length_curvature
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError

COULOMB_FF_EPSILON = 0.01  # rad/s: the feed-forward's smooth sign tanh(θ̇_d/ε) of the Coulomb compensation
COULOMB_GUARD_TIME = 0.01  # s: see coulomb_compensation
COULOMB_GUARD_SPEED = 0.5  # rad/s


def coulomb_compensation(fc, omega_d, alpha_d, guard_time=COULOMB_GUARD_TIME, guard_speed=COULOMB_GUARD_SPEED):
    """Nominal Coulomb compensation F_C tanh((θ̇_d − δ)/ε), δ = min(guard_speed, |θ̈_d| guard_time) ≥ 0.

    A motor near a speed reversal is where compensation and true friction disagree: the true sign
    flips when the *true* speed crosses zero, a little before or after the desired one, and within a
    held (ZOH) period. With rigid cables the whole mismatch, up to 2F_C, appears at once in that
    cable's tension (T = (J θ̈ − τ + τ_fr)/r): 2F_C/r = 10 N on the paper robot, twice the default
    minimum tension. The mismatch lowers the tension only when the compensation turns to "unwinding"
    (θ̇ > 0) too early or back to "winding" too late, so the threshold is moved to +δ: the switch to
    unwinding is delayed and the switch to winding advanced by about ``guard_time``, and the
    remaining mismatch raises the tension instead. At rest (θ̇_d = θ̈_d = 0) δ = 0 and nothing is added.
    """
    delta = np.minimum(guard_speed, np.abs(alpha_d) * guard_time)
    return fc * np.tanh((omega_d - delta) / COULOMB_FF_EPSILON)


def motor_motion(robot: Robot, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray):
    """Motor angles, speeds and accelerations (each (N, n)) of an end-effector motion (inverse kinematics).

    θ = (l − l0)/r (eqs 2–3), θ̇ = u·ṗ/r, θ̈ = (u·p̈ + (|ṗ|² − (u·ṗ)²)/l)/r. Also returns U (N, n, 3), l (N, n).
    With pulleys l, u are the pulley model's and the second-order term ṗᵀ∇²l ṗ.
    """
    if robot.pulleys is not None:
        l, U, curv = length_curvature(robot, p, pd)
        r = robot.winch_radius
        thetad = np.einsum("kij,kj->ki", U, pd) / r
        return (l - robot.l0) / r, thetad, (np.einsum("kij,kj->ki", U, pdd) + curv) / r, U, l
    d = p[:, None, :] - robot.exit_points
    l = np.linalg.norm(d, axis=-1)
    U = d / l[..., None]
    r = robot.winch_radius
    up = np.einsum("kij,kj->ki", U, pd)
    theta = (l - robot.l0) / r
    thetad = up / r
    thetadd = (np.einsum("kij,kj->ki", U, pdd) + (np.einsum("kj,kj->k", pd, pd)[:, None] - up * up) / l) / r
    return theta, thetad, thetadd, U, l


def required_wrench(robot: Robot, pdd: np.ndarray) -> np.ndarray:
    """b = −m (p̈ + g e_z) (N, 3): what Σ T_i u_i must equal for the end-effector to accelerate by p̈."""
    b = -robot.mass * np.asarray(pdd, float)
    b[:, 2] -= robot.mass * robot.gravity
    return b


def _particular(U: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimum-norm solution T_p = U (UᵀU)⁻¹ b of Uᵀ T = b, batched over the leading axis."""
    G = np.einsum("kia,kib->kab", U, U)
    return np.einsum("kia,ka->ki", U, np.linalg.solve(G, b[..., None])[..., 0])


def _null_vector_4(U: np.ndarray) -> np.ndarray:
    """Unit vector spanning null(Uᵀ) for n = 4: the generalised cross product of the rows of Uᵀ."""
    cols = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    Ut = np.swapaxes(U, 1, 2)  # (N, 3, 4)
    nv = np.stack([(-1) ** j * np.linalg.det(Ut[:, :, c]) for j, c in enumerate(cols)], axis=1)
    return nv / np.linalg.norm(nv, axis=1, keepdims=True)


def _distribute_4(U: np.ndarray, b: np.ndarray, t_min: float) -> tuple[np.ndarray, np.ndarray]:
    """n = 4: T = T_p + α v with v spanning null(Uᵀ); each T_i ≥ t_min bounds α to an interval.

    The minimum-norm feasible α is the projection of 0 on that interval (T_p ⟂ v). When the interval
    is empty the α that maximises min_i T_i is returned (to name the cable that cannot be kept taut).
    """
    Tp = _particular(U, b)
    v = _null_vector_4(U)
    tiny = 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = (t_min - Tp) / v
    lo = np.max(np.where(v > tiny, bound, -np.inf), axis=1)
    hi = np.min(np.where(v < -tiny, bound, np.inf), axis=1)
    flat_ok = np.all((np.abs(v) > tiny) | (Tp >= t_min - 1e-9), axis=1)
    ok = (lo <= hi + 1e-12) & flat_ok
    alpha = np.clip(0.0, lo, hi)
    if not np.all(ok):
        # maximin α over the breakpoints of the concave piecewise-linear min_i T_i(α): where two lines cross
        bad = np.flatnonzero(~ok)
        i, j = np.triu_indices(4, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            cand = (Tp[bad][:, j] - Tp[bad][:, i]) / (v[bad][:, i] - v[bad][:, j])  # (m, 6)
        cand = np.where(np.isfinite(cand), cand, 0.0)
        Tc = Tp[bad, None, :] + cand[..., None] * v[bad, None, :]  # (m, 6 candidates, 4 cables)
        alpha[bad] = cand[np.arange(len(bad)), np.argmax(Tc.min(axis=2), axis=1)]
    return Tp + alpha[:, None] * v, ok


def _distribute_ldp(Ut: np.ndarray, b: np.ndarray, t_min: float) -> tuple[np.ndarray, bool]:
    """General n: min ‖T‖ subject to Uᵀ T = b, T ≥ t_min, for one sample (any exit-point geometry).

    The redundancy is parametrised as in Pott et al. (2009): T = T_p + N λ, T_p = U (UᵀU)⁻¹ b the minimum-norm
    solution and N (n × (n − 3)) an orthonormal basis of null(Uᵀ). T_p ⟂ N λ, so ‖T‖² = ‖T_p‖² + ‖λ‖² and the
    problem is the least-distance program min ‖λ‖ s.t. N λ ≥ h, h = t_min − T_p, solved exactly through its
    dual by NNLS (Lawson & Hanson 1974, ch. 23): u = argmin_{u ≥ 0} ‖E u − f‖ with E = [Nᵀ; hᵀ], f = e_last,
    r = E u − f, λ = −r_{1:n−3}/r_last (r = 0: infeasible). Where no T ≥ t_min exists the returned T is the
    one that maximises min_i T_i (a linear program), so the caller can name the cable and the best tension.
    """
    from scipy.optimize import linprog, nnls  # here, not at import: only the controller needs scipy.optimize

    dof, n = Ut.shape  # 3 for a point mass; the platform's DOF for a rigid one
    N = np.linalg.svd(Ut.T, full_matrices=True)[0][:, dof:]
    Tp = _particular(Ut.T[None], b[None])[0]
    h = t_min - Tp
    E = np.vstack([N.T, h[None]])
    f = np.zeros(n - dof + 1)
    f[-1] = 1.0
    u, _ = nnls(E, f, maxiter=50 * n)
    r = E @ u - f
    scale = max(1.0, float(np.abs(b).max()), t_min)
    if r[-1] < -1e-12:
        T = Tp + N @ (-r[:-1] / r[-1])
        if T.min() >= t_min - 1e-9 * scale:
            return T, True
    # infeasible: maximise s subject to T_p + N λ ≥ s (variables λ, s; the last one maximised)
    res = linprog(np.r_[np.zeros(n - dof), -1.0], A_ub=np.hstack([-N, np.ones((n, 1))]), b_ub=Tp,
                  bounds=[(None, None)] * (n - dof + 1), method="highs")
    T = Tp + N @ res.x[:-1] if res.status == 0 else Tp
    return T, bool(T.min() >= t_min - 1e-9 * scale)


def distribute_tensions(U: np.ndarray, b: np.ndarray, t_min: float) -> tuple[np.ndarray, np.ndarray]:
    """Cable tensions T (N, n) with Uᵀ T = b and T ≥ t_min, minimum Euclidean norm; and a feasibility mask (N,).

    ``U`` (N, n, 3) holds the unit vectors u_i = (p − a_i)/l_i, ``b`` (N, 3) the wrench of
    :func:`required_wrench`; the exit points may lie anywhere (suspended or fully constrained robots).
    n = 3: the unique solution; n = 4: closed form; n ≥ 5: :func:`_distribute_ldp` per sample.
    A rigid platform passes its cable Jacobian (N, n, dof) as ``U`` and its wrench (N, dof) as ``b``:
    n = dof is the unique solution, n = 4 on 3 DOF the closed form, any other n the least-distance program.
    Where infeasible the returned tensions are a best effort (the caller refuses the trajectory).
    """
    N, n, dof = U.shape
    if n == dof:
        T = np.linalg.solve(np.swapaxes(U, 1, 2), b[..., None])[..., 0]
        return T, T.min(axis=1) >= t_min - 1e-9
    if n == 4 and dof == 3:
        return _distribute_4(U, b, t_min)
    T = np.empty((N, n))
    ok = np.empty(N, dtype=bool)
    Ut = np.swapaxes(U, 1, 2)
    for k in range(N):
        T[k], ok[k] = _distribute_ldp(Ut[k], b[k], t_min)
    return T, ok


def workspace_facets(robot: Robot) -> np.ndarray | None:
    """Half-spaces [n, d] (k, 4), n·p + d < 0 inside, of the poses where taut cables can hold the point mass at rest.

    The cable forces on the mass lie in the cone of the directions a_i − p, which must contain the force that
    balances gravity, +m g e_z: so p + s e_z must lie in the convex hull of the exit points for some s ≥ 0, i.e.
    p ∈ hull(a) − ℝ₊ e_z (below the exit points of a suspended robot, inside or under the frame of a fully
    constrained one); without gravity, p ∈ hull(a). The ray is closed by a cap far below (100 spans).
    None when the region has no volume (coplanar exit points without gravity): the tensions alone decide.
    """
    from scipy.spatial import ConvexHull, QhullError  # here: only the simulator's plan needs it

    a = robot.exit_points
    span = float(np.ptp(a, axis=0).max())
    pts = a if robot.gravity <= 0 else np.vstack([a, a - [0.0, 0.0, 100.0 * span]])
    try:
        return ConvexHull(pts).equations
    except (QhullError, ValueError):
        return None


def workspace_room(robot: Robot, point: np.ndarray) -> float:
    """Distance (m) from ``point`` to the border of :func:`workspace_facets`' region (inf without one, < 0 outside)."""
    facets = workspace_facets(robot)
    if facets is None:
        return float("inf")
    return float(-(facets[:, :3] @ np.asarray(point, float) + facets[:, 3]).max())


def check_workspace(robot: Robot, t: np.ndarray, p: np.ndarray, name: str) -> None:
    """Refuse a desired motion that leaves :func:`workspace_facets`' region (or touches its border)."""
    facets = workspace_facets(robot)
    if facets is None:
        return
    span = float(np.ptp(robot.exit_points, axis=0).max())
    dist = p @ facets[:, :3].T + facets[:, 3]
    out = np.flatnonzero(dist.max(axis=1) > -1e-9 * span)
    if not out.size:
        return
    k = int(out[0])
    j = int(np.argmax(dist[k]))
    normal = facets[j, :3]
    if normal[2] > 1.0 - 1e-9:  # a horizontal top face: above the exit points
        what = f"is not below the exit points (z < {-facets[j, 3] / normal[2]:.4g} m)"
        hint = "lower the path, or use a robot file that fits it"
    else:
        what = (f"lies {max(dist[k, j], 0.0):.3g} m outside the exit points' convex hull"
                + (" (extended downward under gravity)" if robot.gravity > 0 else "")
                + ": no taut cables hold it there")
        hint = "move the path inside the frame, or use a robot file that fits it"
    raise ConfigError(
        f"the {name} trajectory leaves the workspace: p = [{p[k, 0]:.4g}, {p[k, 1]:.4g}, {p[k, 2]:.4g}] m {what}",
        where=f"t = {t[k]:.4f} s", hint=hint,
    )


@dataclass(frozen=True, eq=False)
class FeedForward:
    """The controller's plan at the sample times: desired motor motion, tensions and torques (all (N, n))."""

    theta: np.ndarray
    omega: np.ndarray
    tension: np.ndarray
    torque: np.ndarray


def feedforward(
    robot: Robot, t: np.ndarray, p: np.ndarray, pd: np.ndarray, pdd: np.ndarray, *, t_min: float,
    coulomb: bool, name: str = "desired",
) -> FeedForward:
    """Inverse dynamics of the desired motion on the nominal robot.

    τ_ff = J θ̈_d + c θ̇_d − r T_d, plus τ̂_C = F_C tanh(θ̇_d/ε) (ε = ``COULOMB_FF_EPSILON``) when
    ``coulomb``. Raises :class:`ConfigError` naming the time and cable when the motion leaves the
    workspace or needs a tension below ``t_min`` in some cable.
    """
    check_workspace(robot, t, p, name)
    theta, omega, alpha, U, _ = motor_motion(robot, p, pd, pdd)
    T, ok = distribute_tensions(U, required_wrench(robot, pdd), t_min)
    if not np.all(ok):
        k = int(np.flatnonzero(~ok)[0])
        i = int(np.argmin(T[k]))
        raise ConfigError(
            f"the {name} trajectory cannot keep cable {i + 1} ({robot.motor_names[i]}) at or above the minimum "
            f"tension {t_min:g} N (best possible {T[k, i]:.4g} N) at p = [{p[k, 0]:.4g}, {p[k, 1]:.4g}, "
            f"{p[k, 2]:.4g}] m",
            where=f"t = {t[k]:.4f} s",
            hint="slow the motion down (--duration), keep it further from the workspace border, "
            "or lower --min-tension",
        )
    r = robot.winch_radius
    tau = robot.motor_inertia * alpha + robot.viscous_friction * omega - r * T
    if coulomb:
        tau = tau + coulomb_compensation(robot.coulomb_friction, omega, alpha)
    return FeedForward(theta=theta, omega=omega, tension=T, torque=tau)


@dataclass(frozen=True, eq=False)
class PDGains:
    """Per-motor PD gains on the motor angle error e = θ_d − θ_m: τ = τ_ff + kp e + kd ė (:class:`PDController`).

    ``speed_cutoff_hz``: bandwidth of the first-order low-pass filter on the finite-difference speed
    (paper §4.2 uses 15 Hz for the same purpose).
    """

    kp: np.ndarray  # (n,) N m/rad
    kd: np.ndarray  # (n,) N m s/rad
    speed_cutoff_hz: float = 15.0


def default_gains(
    robot: Robot, bandwidth_hz: float = 4.0, damping: float = 0.7, speed_cutoff_hz: float = 15.0
) -> PDGains:
    """Gains giving a closed-loop natural frequency ``bandwidth_hz`` and damping ratio ``damping``.

    With n cables spread around the end-effector, Σ u_i u_iᵀ ≈ (n/3) I, so a motor stiffness k_p
    becomes a Cartesian stiffness ≈ (n/3) k_p/r² acting on m + (n/3) J/r². Per motor that reads
    k_p = ω² J_eff and k_d = 2ζω J_eff with J_eff = J + 3 m r²/n (for the paper robot at 4 Hz, ζ = 0.7:
    k_p = 2.17 N m/rad, k_d = 0.121 N m s/rad). The bandwidth is low enough for the 15 Hz speed filter
    and for the quantisation of a 600 counts/rev encoder (one count gives 0.023 N m, 0.63 N of tension).
    """
    w = 2.0 * np.pi * bandwidth_hz
    j_eff = robot.motor_inertia + 3.0 * robot.mass * robot.winch_radius**2 / robot.n
    return PDGains(kp=w * w * j_eff, kd=2.0 * damping * w * j_eff, speed_cutoff_hz=speed_cutoff_hz)


def motion_projector(U: np.ndarray) -> np.ndarray:
    """U⁺ = (UᵀU)⁻¹Uᵀ (N, 3, n): with U it projects cable-force vectors onto range(U), the part that moves p."""
    G = np.einsum("kia,kib->kab", U, U)
    return np.linalg.solve(G, np.swapaxes(U, 1, 2))


class PDController:
    """Discrete PD on measured motor angles, one call per sample.

    τ_k = τ_ff,k + r ⊙ P_k[(k_p e_k + k_d ė_k)/r] with e = θ_d − θ_m (θ_m the sensor reading) and ė a
    first-order low-pass (cut-off ``speed_cutoff_hz``, exact discretisation) of the finite difference
    (e_k − e_k−1)/Δt, i.e. the filtered finite-difference speed of the measured angle compared with the
    equally filtered desired speed, so that the filter's lag does not bias the damping term.

    P_k = U U⁺ (at the desired pose) removes the component of the PD cable forces in null(Uᵀ): with
    n > 3 cables that component moves nothing and would only change the internal tension, so angle
    errors that no pose explains (quantisation, calibration error) do not make the motors fight each other.

    ``deadband`` (rad, per motor) is the drive's in-position window: errors within it count as zero and
    larger ones are reduced by it, e ← sign(e)·max(|e| − deadband, 0). With one count of a coarse encoder
    (2π/600 rad) it stops the hunting limit cycle a PD on quantised feedback otherwise sustains at rest
    (on the paper robot the truth would dither between two counts at rest, ~1.2 mm/s RMS).
    """

    def __init__(self, gains: PDGains, dt: float, error0: np.ndarray, radius: np.ndarray,
                 deadband: float | np.ndarray = 0.0) -> None:
        self.deadband = np.broadcast_to(np.asarray(deadband, float), np.shape(radius))
        self.kp = np.asarray(gains.kp, float)
        self.kd = np.asarray(gains.kd, float)
        self.r = np.asarray(radius, float)
        self.dt = float(dt)
        self.beta = 1.0 - np.exp(-2.0 * np.pi * gains.speed_cutoff_hz * dt)
        self.prev = np.array(error0, float)
        self.rate = np.zeros_like(self.prev)

    def __call__(self, theta_m: np.ndarray, theta_d: np.ndarray, tau_ff: np.ndarray,
                 U: np.ndarray | None = None, U_pinv: np.ndarray | None = None) -> np.ndarray:
        e = theta_d - theta_m
        e = np.sign(e) * np.maximum(np.abs(e) - self.deadband, 0.0)
        self.rate = self.rate + self.beta * ((e - self.prev) / self.dt - self.rate)
        self.prev = e
        y = (self.kp * e + self.kd * self.rate) / self.r
        if U is not None and U_pinv is not None:
            y = U @ (U_pinv @ y)
        return tau_ff + self.r * y
