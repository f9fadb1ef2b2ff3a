"""Extended Kalman filter on the redundant-coordinate model (paper §3, eqs 32–40).

State ``x = [q̇; q]`` (2s entries, s = 3 + n). One step k−1 → k with the log's own Δt_k is
:func:`predict` then :func:`correct` (then :func:`constrain` when the tuning asks for it):

* prediction (eqs 33–35, forward Euler with ZOH input): q̇⁻ = q̇ + Δt q̈(q, q̇, u), q⁻ = q + Δt q̇,
  where q̈ comes from the chosen formulation (EKF-P / EKF-UK / EKF-UKP) and the input u is the
  generalised force f̄ of eq 24 built from the motor torques at sample k−1 (ERRATA 8);
* covariance (eq 37): P⁻ = A_d P Aᵀ_d + Q, with the paper's approximate Jacobian
  A_d ≈ I + Δt [[A_vv, 0], [I, 0]] (eq 35) or, with ``jacobian="exact"``, the central-difference
  Jacobian of the discrete transition itself;
* correction (eqs 36, 38–40): H selects the observed motor angles from x (ERRATA 9); motors whose
  value is NaN at sample k are left out of that correction (masked measurement). Covariance update
  in Joseph form, P = (I − KH) P⁻ (I − KH)ᵀ + K R Kᵀ, which keeps P symmetric positive semi-definite;
* constraints (optional): Φ(q) = 0 and Φ_q q̇ = 0 as tight pseudo-measurements (D. Simon, IET CTA
  2010, §2.3), so that x lies on the constraint manifold and P has no variance across it.

The compiled loop (:mod:`cdpr_cli.core.estimators.ekf_fast`) has one kernel per function here. The filter core
is pure numpy; progress is reported through an optional callback.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal, NamedTuple

import numpy as np

from cdpr_cli.core.estimators import consider
from cdpr_cli.core.mechanics.formulations import (
    Formulation,
    euler_constraint_radius,
    ideal_multipliers,
    stability_limit_dt,
)
from cdpr_cli.core.mechanics.model import generalized_forces, inverse_kinematics, phi, phi_q, phi_q_dot, tensions
from cdpr_cli.core.mechanics.robot import Robot

Jacobian = Literal["paper", "exact", "stiffness"]
FrictionComp = Literal["none", "coulomb"]
FRICTION_EPS = 0.05  # rad/s, width of the smooth sign tanh(θ̇/ε) of eq 48's Coulomb model


@dataclass(frozen=True)
class Block4:
    """Per-block diagonal values of a 2s × 2s covariance for x = [ṗ; θ̇; p; θ]."""

    pd: float
    thetad: float
    p: float
    theta: float

    def diag(self, n: int) -> np.ndarray:
        parts = [np.full(3, self.pd), np.full(n, self.thetad), np.full(3, self.p), np.full(n, self.theta)]
        return np.concatenate(parts)


@dataclass(frozen=True)
class Constraints:
    """Variances of the constraint pseudo-measurements Φ(q) = 0 (m⁴) and Φ_q q̇ = 0 (m⁴/s²)."""

    phi: float
    phi_dot: float


@dataclass(frozen=True)
class Disturbance:
    """A first-order Gauss–Markov torque per motor appended to the state: ḋ = −d/τ_c + w, E[w²] = 2σ²/τ_c.

    It stands for the friction, cogging and cable effects the robot file leaves out, with a memory of τ_c that
    white process noise cannot express. Over a step h it decays by φ = exp(−h/τ_c) and gains σ²(1 − φ²) of
    variance (the exact discretisation: its stationary variance stays σ²)."""

    sigma: tuple[float, ...]  # stationary 1σ per motor (N m)
    tau_c: float  # correlation time (s)

    def decay(self, h: float) -> float:
        """φ = exp(−h/τ_c) over a step of h seconds."""
        return float(np.exp(-h / self.tau_c))

    def variance(self) -> np.ndarray:
        """σ² per motor (n,): the stationary variance, and P0's."""
        return np.asarray(self.sigma, dtype=float) ** 2

    def q_diag(self, h: float) -> np.ndarray:
        """σ²(1 − φ²) per motor (n,): the variance one step of h adds."""
        return self.variance() * (1.0 - self.decay(h) ** 2)


@dataclass(frozen=True)
class Tuning:
    """Noise covariances (diagonal) of the filter. ``r`` is the variance of one angle measurement (rad²),
    or one per motor; ``constraints`` the pseudo-measurement variances (None: not applied, as the paper);
    ``disturbance`` the unknown torques carried as states (None: none, the paper's state)."""

    q: Block4
    r: float | tuple[float, ...]
    p0: Block4
    name: str = "custom"
    constraints: Constraints | None = None
    notes: tuple[str, ...] = ()  # how the values were obtained (shown in the run's summary)
    # quantisation step Δ per motor (rad) when R holds Δ²/12 of a rounded reading: a reading equal to the
    # previous one then gets the correlated rounding error's variance (:func:`repeat_variance`); None: R is white
    quant_step: tuple[float, ...] | None = None
    # the rounding variance R holds per motor (rad²): Δ²/12 times a fitted tuning's r_scale; None: Δ²/12, at most R
    quant_var: tuple[float, ...] | None = None
    disturbance: Disturbance | None = None

    def state_size(self, s: int, n: int) -> int:
        """Entries of the state: 2s for x = [q̇; q], n more for the disturbance torques d."""
        return 2 * s + (n if self.disturbance is not None else 0)

    def p0_diag(self, n: int) -> np.ndarray:
        """P0's diagonal: the mechanical blocks' and, with a disturbance, its stationary variance."""
        d = self.p0.diag(n)
        return d if self.disturbance is None else np.concatenate([d, self.disturbance.variance()])

    def q_diag(self, n: int, h: float) -> np.ndarray:
        """The variance one (sub)step of h seconds adds: Q's blocks and the disturbance's σ²(1 − φ²)."""
        d = self.q.diag(n)
        return d if self.disturbance is None else np.concatenate([d, self.disturbance.q_diag(h)])
    # 1σ of the input torque per motor (N m) that the tuning states (the sensors' tuning: the effort's noise and
    # the stated model torque, from which its Q is built): the tensions' σ includes it; None: not stated
    torque_sigma: tuple[float, ...] | None = None

    def quant_var_diag(self, n: int) -> np.ndarray:
        """The rounding part of R's diagonal (n,): what :func:`fresh_reading` replaces (0 where not quantised)."""
        step = np.zeros(n) if self.quant_step is None else np.asarray(self.quant_step, dtype=float)
        if self.quant_var is not None:
            return np.asarray(self.quant_var, dtype=float).copy()
        return np.minimum(step**2 / 12.0, self.r_diag(n))

    def r_diag(self, n: int) -> np.ndarray:
        """R's diagonal for every motor (n,)."""
        r = np.asarray(self.r, dtype=float)
        return np.full(n, float(r)) if r.ndim == 0 else r.copy()


@dataclass(frozen=True)
class FilterConfig:
    """Everything the filter needs besides the robot model and the data."""

    formulation: Formulation
    tuning: Tuning
    sensors: tuple[int, ...]  # 0-based indices of the observed motors
    jacobian: Jacobian = "paper"
    friction_comp: FrictionComp = "none"
    friction_eps: float = FRICTION_EPS
    open_loop: bool = False  # prediction only (paper §4.5, ΔM rows of Table 3)
    gap_factor: float = 5.0  # Δt > gap_factor × median Δt: a gap, predicted through (sub-stepped)

    @property
    def disturbance(self) -> Disturbance | None:
        """The tuning's disturbance torques (None: the state is [q̇; q])."""
        return self.tuning.disturbance


@dataclass(frozen=True, eq=False)
class EstimateResult:
    """Filter output, one row per log sample (row 0 is the initial state)."""

    t: np.ndarray  # (N,)
    x: np.ndarray  # (N, 2s) posterior [q̇; q]
    sigma: np.ndarray  # (N, 2s) posterior 1σ (sqrt of diag P)
    tension: np.ndarray  # (N, n) tensions T = 2 l λ (ideal-constraint λ) at the posterior and its input
    nis: np.ndarray  # (N,) normalised innovation squared (NaN where no correction)
    n_obs: np.ndarray  # (N,) number of angles used in the correction
    predict_s: np.ndarray  # (N,) CPU time of the prediction (s), NaN at row 0
    correct_s: np.ndarray  # (N,) CPU time of the correction (s), NaN at row 0
    gaps: np.ndarray  # (N,) True where the step before this sample was a gap
    n: int = 0
    meta: dict = field(default_factory=dict)
    cov: np.ndarray | None = None  # (N, 2s(2s+1)/2) packed upper triangle of P (row-major), when recorded
    x_smooth: np.ndarray | None = None  # (N, 2s) RTS-smoothed state, when smoothed
    sigma_smooth: np.ndarray | None = None  # (N, 2s) its 1σ
    log_det_s: np.ndarray | None = None  # (N,) log det S of each correction (NaN where none), for the likelihood
    # (N, 2s(2s+1)/2) packed D Σ_g Dᵀ, the stated geometry uncertainty's part of the covariance
    # (core.estimators.consider),
    # when the robot states one and P is recorded: ``cov`` stays P (the smoother's), ``sigma`` includes it
    cov_consider: np.ndarray | None = None
    # (N, n) 1σ of ``tension`` linearised under the filter's P (:func:`tension_sigma`); the smoother leaves both
    tension_sigma: np.ndarray | None = None

    @property
    def s(self) -> int:
        return 3 + self.n

    @property
    def p(self) -> np.ndarray:
        return self.x[:, self.s : self.s + 3]

    @property
    def v(self) -> np.ndarray:
        return self.x[:, :3]

    @property
    def theta(self) -> np.ndarray:
        return self.x[:, self.s + 3 : 2 * self.s]

    @property
    def disturbance(self) -> np.ndarray | None:
        """(N, n) the estimated disturbance torques d (N m), when the tuning carries them."""
        return self.x[:, 2 * self.s :] if self.x.shape[1] > 2 * self.s else None

    @property
    def omega(self) -> np.ndarray:
        return self.x[:, 3 : self.s]


class FilterDivergence(Exception):
    """Raised by the core when the filter leaves its valid regime; carries the time (s)."""

    def __init__(self, what: str, t: float) -> None:
        super().__init__(what)
        self.what = what
        self.t = t


class BaumgarteUnstable(ValueError):
    """The formulation's constraint-error dynamics are unstable at the log's Δt."""


def check_stability(formulation: Formulation, dt_max: float) -> None:
    """Refuse Baumgarte/penalty settings whose Euler-discretised constraint error grows (see formulations)."""
    bg = formulation.baumgarte()
    if bg is None:
        return
    chi, phi_ = bg
    rho = euler_constraint_radius(chi, phi_, dt_max)
    if rho >= 1.0 - 1e-9:
        limit = stability_limit_dt(chi, phi_)
        names = formulation.baumgarte_names
        raise BaumgarteUnstable(
            f"{names[0]}={chi:g}, {names[1]}={phi_:g} make the constraint error grow under forward Euler at "
            f"dt={dt_max * 1e3:.4g} ms (spectral radius {rho:.3g}); stable only for dt < {limit * 1e3:.4g} ms; "
            f"dead-beat at {names[0]} = {names[1]} = 1/dt = {1.0 / dt_max:.4g}"
        )


def input_torques(
    robot: Robot, effort: np.ndarray, effort_kind: str, omega_hat: np.ndarray, cfg: FilterConfig,
    theta_hat: np.ndarray | None = None,
) -> np.ndarray:
    """Motor torques fed to the model: k_t i (or τ) minus the estimated Coulomb friction (eq 48), whose level
    ripples with the estimated angle θ̂ when the robot file states a cogging ripple (:meth:`Robot.coulomb_level`)."""
    if effort_kind == "current":
        tau = robot.torque_constant * effort
    else:
        tau = effort
    if cfg.friction_comp == "coulomb":
        tau = tau - coulomb_torque(robot, omega_hat, cfg.friction_eps, theta_hat)
    return tau


def coulomb_torque(robot: Robot, omega_hat: np.ndarray, eps: float = FRICTION_EPS,
                   theta_hat: np.ndarray | None = None) -> np.ndarray:
    """Eq 48's estimated Coulomb friction F_C tanh(θ̂̇/ε) of the motors (``omega_hat`` (..., n) rad/s), its level
    rippling with the estimated angles θ̂ when the robot file states a cogging ripple (:meth:`Robot.coulomb_level`):
    what the compensation subtracts from the motor torques (point mass: :func:`input_torques`; rigid platform:
    :func:`cdpr_cli.core.estimators.rigid_ekf.run`)."""
    if robot.has_ripple:
        if theta_hat is None:
            raise ValueError("the robot states a cogging ripple: the compensation needs the estimated angles")
        level = robot.coulomb_level(theta_hat)
    else:
        level = robot.coulomb_friction
    return level * np.tanh(omega_hat / eps)


def transition(robot: Robot, form: Formulation, x: np.ndarray, tau: np.ndarray, dt: float,
               dist: Disturbance | None = None):
    """Eq 33's forward-Euler step x → [q̇ + Δt q̈; q + Δt q̇] under held torques ``tau``, and the formulation's
    :class:`~cdpr_cli.core.mechanics.formulations.Dynamics` at x. With a disturbance the state ends in d: the motors
    get τ + d, and d decays by φ (:class:`Disturbance`)."""
    s = robot.s
    qd, q = x[:s], x[s:2 * s]
    f = generalized_forces(robot, qd, applied_torques(robot, x, tau))
    dyn = form.dynamics(robot, q, qd, f)
    parts = [qd + dt * dyn.qdd, q + dt * qd]
    if dist is not None:
        parts.append(dist.decay(dt) * x[2 * s:])
    return np.concatenate(parts), dyn


def applied_torques(robot: Robot, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The torques the motors apply at state x: the input τ, plus the disturbance d when x carries one."""
    return tau + x[2 * robot.s:] if x.size > 2 * robot.s else tau


def _tension(robot: Robot, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Cable tensions T = 2 l λ at state x with the ideal-constraint multipliers (no stabilisation forces)."""
    s = robot.s
    qd, q = x[:s], x[s:2 * s]
    f = generalized_forces(robot, qd, applied_torques(robot, x, tau))
    return tensions(robot, q, ideal_multipliers(robot, q, qd, f))


TENSION_COND_MAX = 1e6  # κ_F(G) from which λ is a minimum-norm least-squares solution (the compiled _tension's cut)


def tension_jacobians(robot: Robot, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J = ∂T/∂x (n × 2s) and J_τ = ∂T/∂τ (n × n) of :func:`_tension` at x under the input ``tau``.

    T_i = 2 l_i λ_i, G λ = b with G = Φ_q M⁻¹ Φ_qᵀ (eq 42's Φ_q) and b = Φ_q M⁻¹ f + Φ̇_q q̇, so
    dλ = G⁻¹ (db − dG λ) and dT_i = 2 l_i dλ_i + 2 r_i λ_i dθ_i. Per column of x = [ṗ; θ̇; p; θ]
    (d_i = p − a_i, l_i = l0_i + r_i θ_i, m_j the diagonal of M⁻¹, c_i the viscous friction), the input held
    (as A_d of eq 35 holds it):

    * ṗ_j: db_i = 4 ṗ_j (the 2|ṗ|² of Φ̇_q q̇), dG = 0;
    * θ̇_i: db_i = 2 r_i l_i m_{3+i} c_i − 4 r_i² θ̇_i;
    * p_j: db_i = 2 m_j f_j, (dG λ)_i = 4 m_j (Σ_l d_lj λ_l + d_ij Σ_l λ_l);
    * θ_i: db_i = −2 r_i² m_{3+i} f_{3+i}, (dG λ)_i = 8 r_i³ l_i m_{3+i} λ_i;

    and τ_m enters b through f_{3+m} = τ_m − c_m θ̇_m: J_τ[i, m] = 2 l_i (G⁻¹)_{im} (−2 r_m l_m) m_{3+m}.
    Both NaN where G is too ill-conditioned for an LU solve (κ_F ≥ :data:`TENSION_COND_MAX`: a cable of zero
    length), where λ is a least-squares solution whose derivative these are not. With pulleys the θ, θ̇ and τ
    columns are the same (Φ_q's θ block is), the ṗ columns db = 2 Φ̇_q's p block (the 4 ṗ above), and the p columns
    by central differences of b − G λ at fixed λ (:func:`_pulley_position_columns`).
    """
    n, s = robot.n, robot.s
    qd, q = x[:s], x[s:2 * s]
    minv, r = 1.0 / robot.mass_diag, robot.winch_radius
    mt = minv[3:]
    l = robot.l0 + r * q[3:]
    d = q[:3] - robot.exit_points
    f = generalized_forces(robot, qd, applied_torques(robot, x, tau))
    Pq = phi_q(robot, q)
    G = (Pq * minv) @ Pq.T
    nan = np.full((n, 2 * s), np.nan), np.full((n, n), np.nan)
    try:
        Ginv = np.linalg.inv(G)
    except np.linalg.LinAlgError:
        return nan
    if not np.sqrt(np.sum(G * G) * np.sum(Ginv * Ginv)) < TENSION_COND_MAX:
        return nan
    i = np.arange(n)
    B = np.zeros((n, 2 * s))
    if robot.pulleys is not None:
        Pqd = phi_q_dot(robot, qd, q)
        lam = Ginv @ (Pq @ (minv * f) + Pqd @ qd)
        B[:, :3] = 2.0 * Pqd[:, :3]  # ∂(Φ̇_q q̇)/∂ṗ = 2 Φ̇_q's p block (4 ṗ without pulleys)
        B[:, s:s + 3] = _pulley_position_columns(robot, q, qd, f, lam, minv)
    else:
        lam = Ginv @ (Pq @ (minv * f) + phi_q_dot(robot, qd) @ qd)
        B[:, :3] = 4.0 * qd[:3]
        B[:, s:s + 3] = 2.0 * minv[:3] * f[:3] - 4.0 * minv[:3] * (d.T @ lam + d * lam.sum())
    B[i, 3 + i] = 2.0 * r * l * mt * robot.viscous_friction - 4.0 * r**2 * qd[3:]
    B[i, s + 3 + i] = -2.0 * r**2 * mt * f[3:] - 8.0 * r**3 * l * mt * lam
    GL = 2.0 * l[:, None] * Ginv
    J = GL @ B
    J[i, s + 3 + i] += 2.0 * r * lam
    return J, GL * (-2.0 * r * l * mt)


def _pulley_position_columns(robot: Robot, q: np.ndarray, qd: np.ndarray, f: np.ndarray, lam: np.ndarray,
                             minv: np.ndarray) -> np.ndarray:
    """∂(b − G λ)/∂p (n × 3) at fixed λ and f for a robot with pulleys, by central differences (steps 1e-6 m): the
    p columns of :func:`tension_jacobians`, whose closed form would need the pulley length's third derivatives."""
    def g(p: np.ndarray) -> np.ndarray:
        qq = np.concatenate([p, q[3:]])
        Pq = phi_q(robot, qq)
        return Pq @ (minv * f) + phi_q_dot(robot, qd, qq) @ qd - (Pq * minv) @ (Pq.T @ lam)

    h = 1e-6
    return np.column_stack([(g(q[:3] + h * e) - g(q[:3] - h * e)) / (2.0 * h) for e in np.eye(3)])


def tension_sigma(robot: Robot, x: np.ndarray, tau: np.ndarray, P: np.ndarray,
                  torque_sigma: np.ndarray | None = None) -> np.ndarray:
    """1σ of the tensions of :func:`_tension`, linearised: σ_T_i² = J_i P J_iᵀ + Σ_m (J_τ[i, m] σ_τ_m)² with
    J, J_τ of :func:`tension_jacobians`, P the state's covariance and ``torque_sigma`` the input torque's
    independent 1σ per motor (:attr:`Tuning.torque_sigma`; None: the state's part alone). A disturbance d in the
    state enters as a torque: its columns of J are J_τ."""
    J, Jt = tension_jacobians(robot, x, tau)
    if P.shape[0] > J.shape[1]:
        J = np.hstack([J, Jt])
    var = np.sum((J @ P) * J, axis=1)
    if torque_sigma is not None:
        var = var + np.sum((Jt * torque_sigma) ** 2, axis=1)
    return np.sqrt(np.maximum(var, 0.0))


def transition_jacobian(
    robot: Robot, form: Formulation, x: np.ndarray, tau: np.ndarray, dt: float, A_vv: np.ndarray, kind: Jacobian,
    dist: Disturbance | None = None,
) -> np.ndarray:
    """A_d of eq 35 (``paper``), the same with the constraint stabilisation's stiffness ∂q̈/∂q
    (``stiffness``, :func:`constraint_stiffness`), or the central-difference Jacobian of the discrete
    transition (``exact``).

    The exact one includes ∂q̈/∂q (constraint stiffness, Baumgarte terms, gravity through the
    geometry) and the velocity dependence of the friction and of Φ̇_q; the input torque is held fixed.
    With a disturbance, A = [[A_x, Δt ∂ẋ/∂τ], [0, φ I]] (:func:`torque_gain`).
    """
    s = robot.s
    A = np.eye(x.size)
    if kind in ("paper", "stiffness"):
        A[:s, :s] += dt * A_vv
        A[s:2 * s, :s] += dt * np.eye(s)
        if kind == "stiffness":
            A[:s, s:2 * s] += dt * constraint_stiffness(robot, form, x[s:2 * s])
        if dist is not None:
            A[:s, 2 * s:] = dt * torque_gain(robot, form, x[s:2 * s])
            A[2 * s:, 2 * s:] *= dist.decay(dt)
        return A
    for j in range(x.size):
        h = 1e-7 * max(1.0, abs(x[j]))
        e = np.zeros(x.size)
        e[j] = h
        xp, _ = transition(robot, form, x + e, tau, dt, dist)
        xm, _ = transition(robot, form, x - e, tau, dt, dist)
        A[:, j] = (xp - xm) / (2 * h)
    return A


def torque_gain(robot: Robot, form: Formulation, q: np.ndarray) -> np.ndarray:
    """∂q̈/∂τ (s × n): how a torque on each motor accelerates the state, M^{−½}(I − W B)M^{−½} on the motor rows of f
    (:func:`cdpr_cli.core.estimators.consider.accel_tau`); the disturbance's column of the transition Jacobian is Δt
    times it."""
    Pq = phi_q(robot, q)
    w = 1.0 / np.sqrt(robot.mass_diag)
    return consider.accel_tau(robot, Pq, w, form.gen_inverse(Pq * w))


def constraint_stiffness(robot: Robot, form: Formulation, q: np.ndarray) -> np.ndarray:
    """The dominant ∂q̈/∂q: the stabilisation's pull back onto Φ = 0 (analytic, no differences).

    Penalty (eq 10): −M̄⁻¹ αω² Φ_qᵀΦ_q = −ω² M^{−½} W Φ_q (W of :class:`~cdpr_cli.core.mechanics.formulations.Penalty`);
    Udwadia–Kalaba (eq 18) and UKP: −φ² M^{−½} B⁺ Φ_q. Eq 35 drops it; the RTS smoother needs it (its gain
    carries errors back along A), and unlike the exact Jacobian's central differences it adds no round-off.
    """
    Pq = phi_q(robot, q)
    w = 1.0 / np.sqrt(robot.mass_diag)
    Bp = form.gen_inverse(Pq * w)
    k = form.stiffness()
    return -k * (w[:, None] * (Bp @ Pq))


def initial_state(
    robot: Robot, p0: np.ndarray, theta_meas: np.ndarray, sensors: tuple[int, ...]
) -> np.ndarray:
    """x0 = [0; p0; θ0]: θ of observed motors as measured, the others by inverse kinematics of p0."""
    _, theta = inverse_kinematics(robot, p0)
    theta = np.array(theta, dtype=float)
    for i in sensors:
        if np.isfinite(theta_meas[i]):
            theta[i] = theta_meas[i]
    return np.concatenate([np.zeros(robot.s), p0, theta])


class Prediction(NamedTuple):
    """x⁻ and P⁻ of one step, and the cross-covariance Cov(x⁻, x) that the smoother's gain needs: the EKF's
    A P with A the step's transition Jacobian (the product over its sub-steps), an unscented filter's from its
    sigma points (``A`` None)."""

    x: np.ndarray
    P: np.ndarray
    A: np.ndarray | None
    cross: np.ndarray | None = None  # Cov(x⁻, x) when A does not give it (A P)
    # (P⁻)⁺ when P⁻ is singular (a rigid platform's constraints leave it so along Φ's gradients): the smoother's gain
    # multiplies by it in place of solving with P⁻
    P_pinv: np.ndarray | None = None

    def cross_covariance(self, P_f: np.ndarray) -> np.ndarray:
        """Cov(x_k+1|k, x_k|k): ``cross``, or A P_k|k (Särkkä 2013, eq 8.6's P Aᵀ transposed)."""
        return self.cross if self.cross is not None else self.A @ P_f


def predict(robot: Robot, cfg: FilterConfig, x: np.ndarray, P: np.ndarray, tau: np.ndarray, dt: float,
            substeps: int = 1) -> Prediction:
    """Eqs 33–35 and 37 over one sample step of ``substeps`` × ``dt`` (a gap is sub-stepped), input held.

    Parameters
    ----------
    robot, cfg : the filter's model and configuration.
    x, P : posterior of the previous sample.
    tau : motor torques held over the step (:func:`input_torques`).
    dt : sub-step length (s).
    substeps : number of sub-steps.
    """
    Qd = cfg.tuning.q_diag(robot.n, dt)
    A_step = np.eye(x.size)
    for _ in range(substeps):
        x_new, dyn = transition(robot, cfg.formulation, x, tau, dt, cfg.disturbance)
        A = transition_jacobian(robot, cfg.formulation, x, tau, dt, dyn.A_vv, cfg.jacobian, cfg.disturbance)
        P = A @ P @ A.T + np.diag(Qd)
        A_step = A @ A_step
        x = x_new
    return Prediction(x, P, A_step)


class Correction(NamedTuple):
    """Posterior of one update, its normalised innovation squared νᵀS⁻¹ν, the number of values used and
    log det S (with the NIS, the innovation's Gaussian log-likelihood, :func:`innovation_loglik`)."""

    x: np.ndarray
    P: np.ndarray
    nis: float
    m: int
    log_det_s: float = float("nan")
    gain: np.ndarray | None = None  # K (2s × m), for the consider sensitivity (cdpr_cli.core.estimators.consider)


def kalman_update(x: np.ndarray, P: np.ndarray, H: np.ndarray, nu: np.ndarray, R: np.ndarray) -> Correction:
    """Eqs 38–40 for a dense H and diagonal R (``R`` its diagonal), Joseph form; ν the innovation."""
    Ph = P @ H.T
    S = H @ Ph + np.diag(R)
    Kt = np.linalg.solve(S, Ph.T)  # Kᵀ, no explicit inverse
    x = x + Kt.T @ nu
    IKH = np.eye(x.size) - Kt.T @ H
    P = IKH @ P @ IKH.T + (Kt.T * R) @ Kt
    P = 0.5 * (P + P.T)
    return Correction(x, P, float(nu @ np.linalg.solve(S, nu)), int(nu.size), _log_det(S), Kt.T)


REPEAT_WEIGHT_MIN = 1e-12  # numerical floor of the weight w of a repeated reading (w = 0: no information)


def repeat_weight(u: np.ndarray) -> np.ndarray:
    """Weight w ∈ (0, 1] of a rounded reading equal to the previous one when the angle moved ``u`` steps Δ since.

    The rounding error of an angle that moves slowly is not white: for a uniformly distributed phase it
    is a sawtooth of the angle, whose autocorrelation at a displacement of u steps is
    ρ(u) = 1 − 6u(1 − u) for 0 ≤ u ≤ 1 (Widrow & Kollár, *Quantization Noise*, 2008, §10: quantisation
    noise is white only when the input moves by many Δ between samples). N readings with correlation ρ
    carry the information of N (1 − ρ)/(1 + ρ) independent ones (the effective sample size of an AR(1)
    sequence; Bayley & Hammersley, JRSS Suppl. 8, 1946), so each repeated reading counts
    w = (1 − ρ)/(1 + ρ) ≈ 3u of a white one: a motor at rest (u → 0) repeats the one rounding error and
    adds nothing. w is capped at 1: ρ < 0 (0.21 < u < 0.79) is not taken as extra information (uncapped,
    w = 3 at u = ½, the smoother's position coverage on the sample line log fell to 0.59–0.74). A repeat at
    u ≥ 1 (the prediction moved a whole step, the reading did not) is taken as white (ρ = 0).
    """
    u = np.asarray(u, dtype=float)
    rho = np.where(u < 1.0, 1.0 - 6.0 * u * (1.0 - u), 0.0)
    return np.clip((1.0 - rho) / (1.0 + rho), REPEAT_WEIGHT_MIN, 1.0)


def repeat_variance(r: np.ndarray, step: np.ndarray, repeated: np.ndarray, speed: np.ndarray,
                    dt: float) -> np.ndarray:
    """R of each reading: a repeated reading's rounding part Δ²/12 divided by :func:`repeat_weight`.

    Parameters
    ----------
    r : white variance of each reading, Δ²/12 + σ² (rad²).
    step : quantisation step Δ of each (rad).
    repeated : True where the reading equals the previous sample's exactly.
    speed : the prediction's RMS speed √(θ̇² + P_θ̇θ̇) (rad/s), so u = speed Δt / Δ: how far the angle may
        have moved, which also keeps w from hanging on a speed estimate near zero.
    dt : the step since the previous sample (s).
    """
    q = step**2 / 12.0
    w = repeat_weight(np.where(step > 0, speed * dt / np.where(step > 0, step, 1.0), np.inf))
    return np.where(repeated & (step > 0), r + q * (1.0 / w - 1.0), r)


FRESH_TOL = 1e-6  # a change is "one step" when within this fraction of Δ of it


def fresh_reading(nu: np.ndarray, r: np.ndarray, step: np.ndarray, qvar: np.ndarray, change: np.ndarray,
                  speed: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ν and R of rounded readings that changed by one step Δ while the angle moved u = speed Δt / Δ < 1 steps.

    The count changed, so the angle crossed the cell boundary b = y ∓ Δ/2 during the step, and it moved
    at most uΔ since: it lies in [b, b ± uΔ], not anywhere in the cell. Its rounding error θ − y is uniform
    there (a uniform phase of the crossing), mean ∓(1 − u)Δ/2 and variance (uΔ)²/12, instead of the white
    reading's 0 and Δ²/12 (the crossing time of an encoder edge, as edge-timing velocity estimators use
    it: Merry, van de Molengraft & Steinbuch, Mechatronics 20, 2010). Taking the white model there put
    every fresh reading of a slow motion Δ/2 ahead of the angle, a bias along the path that the down-weighted
    repeats did not balance. From u ≥ 1 (or a change of several steps) the reading is white again.

    Parameters
    ----------
    nu, r : innovation y − θ⁻ (rad) and variance (rad²) of each reading.
    step : quantisation step Δ (rad; 0: not quantised, left as is).
    qvar : the rounding part of each R (rad²; Δ²/12 unless a fitted r_scale scaled it): replaced by its u² share.
    change : y − y_prev, the reading's change since the previous sample (rad).
    speed : the prediction's RMS speed √(θ̇² + P_θ̇θ̇) (rad/s), as :func:`repeat_variance`.
    dt : the step since the previous sample (s).
    """
    u = np.where(step > 0, speed * dt / np.where(step > 0, step, 1.0), 1.0)  # 1: unquantised, left white
    one = (step > 0) & (np.abs(np.abs(change) - step) <= FRESH_TOL * step) & (u < 1.0)
    shift = -np.sign(change) * (1.0 - u) * 0.5 * step  # E[θ − y | the boundary was crossed in the step]
    return np.where(one, nu + shift, nu), np.where(one, r - (1.0 - u**2) * qvar, r)


def quantised_reading(nu: np.ndarray, r: np.ndarray, step: np.ndarray, qvar: np.ndarray, y: np.ndarray,
                      y_prev: np.ndarray, x: np.ndarray, P: np.ndarray, speed_idx: np.ndarray, dt: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """ν and R of rounded readings ``y`` after their previous ones ``y_prev``: :func:`repeat_variance` where a reading
    repeats, :func:`fresh_reading` where it changed by one step, at the prediction's RMS motor speed
    √(θ̇² + P_θ̇θ̇) of the state entries ``speed_idx`` of (x, P) (the point-mass and the rigid filters' θ̇)."""
    speed = np.sqrt(x[speed_idx] ** 2 + P[speed_idx, speed_idx])
    r = repeat_variance(r, step, y == y_prev, speed, dt)
    return fresh_reading(nu, r, step, qvar, y - y_prev, speed, dt)


def correct(robot: Robot, cfg: FilterConfig, x: np.ndarray, P: np.ndarray, y: np.ndarray,
            y_prev: np.ndarray | None = None, dt: float = 0.0) -> Correction:
    """Eqs 36, 38–40 with the finite angles ``y`` of the observed motors (H a selector, ERRATA 9).

    Parameters
    ----------
    robot, cfg : the filter's model and configuration (``cfg.sensors`` are the motors of ``y``).
    x, P : prediction of the sample.
    y : measured angles of ``cfg.sensors`` (NaN = missing, left out).
    y_prev, dt : the previous sample's readings and the step since (s): with a tuning's ``quant_step``,
        a reading equal to its previous one gets :func:`repeat_variance` at the prediction's RMS speed, one
        that changed by one step :func:`fresh_reading`'s mean and variance.
    """
    s = robot.s
    obs = np.array(cfg.sensors, dtype=int)
    ok = np.isfinite(y)
    idx = s + 3 + obs[ok]
    m = idx.size
    if not m:
        return Correction(x, P, float("nan"), 0)
    nu = y[ok] - x[idx]
    Ph = P[:, idx]  # P Hᵀ
    r = cfg.tuning.r_diag(robot.n)[obs[ok]]
    if cfg.tuning.quant_step is not None and y_prev is not None:
        nu, r = quantised_reading(nu, r, np.asarray(cfg.tuning.quant_step, dtype=float)[obs[ok]],
                                  cfg.tuning.quant_var_diag(robot.n)[obs[ok]], y[ok], y_prev[ok], x, P, 3 + obs[ok], dt)
    S = Ph[idx] + np.diag(r)  # H P Hᵀ + R
    Kt = np.linalg.solve(S, Ph.T)  # Kᵀ, no explicit inverse
    x = x + Kt.T @ nu
    # Joseph form: (I − KH) P (I − KH)ᵀ + K R Kᵀ
    IKH = np.eye(x.size)
    IKH[:, idx] -= Kt.T
    r0 = r[0]  # K R Kᵀ = r0 K (R/r0) Kᵀ: for equal variances the paper's r K Kᵀ, bit for bit
    P = IKH @ P @ IKH.T + r0 * ((Kt.T * (r / r0)) @ Kt)
    P = 0.5 * (P + P.T)
    return Correction(x, P, float(nu @ np.linalg.solve(S, nu)), m, _log_det(S), Kt.T)


def _log_det(S: np.ndarray) -> float:
    """log det of a positive-definite innovation covariance (NaN if it is not)."""
    sign, ld = np.linalg.slogdet(S)
    return float(ld) if sign > 0 else float("nan")


def constraint_residual(robot: Robot, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g(x) = [Φ(q); Φ_q q̇] and its Jacobian H_c = [[0, Φ_q], [Φ_q, Φ̇_q]] (∂(Φ_q q̇)/∂q = Φ̇_q for eq 4)."""
    s, n = robot.s, robot.n
    qd, q = x[:s], x[s:2 * s]
    Pq = phi_q(robot, q)
    H = np.zeros((2 * n, x.size))  # a disturbance's columns are zero: the constraints do not involve d
    H[:n, s:2 * s] = Pq
    H[n:, :s] = Pq
    H[n:, s:2 * s] = phi_q_dot(robot, qd, q)
    return np.concatenate([phi(robot, q), Pq @ qd]), H


def scalar_update(x: np.ndarray, P: np.ndarray, h: np.ndarray, nu: float,
                  r: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Eqs 38–40 for one scalar measurement: u = P h, s = hᵀu + r, x ← x + u ν/s, P ← P − u uᵀ/s.

    For a scalar the Joseph form (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ with k = u/s is P − u uᵀ/s
    algebraically; written so, P's entries keep their own scale and P stays exactly symmetric. u and s
    are summed over h's non-zeros in column order, as the compiled kernel does: the pseudo-measurements'
    tiny r (1e-14 against H P Hᵀ ≈ 1e-4 from a wide P0) turn any other order's round-off into 1e-8 of σ.
    Returns x, P, s and u.

    Parameters
    ----------
    x, P : the estimate and its covariance.
    h : the measurement's row of H (2s,).
    nu : its innovation.
    r : its variance.
    """
    cols = np.flatnonzero(h)
    u = np.zeros_like(x)
    for c in cols:  # P h as a sum of rows of the symmetric P
        u += h[c] * P[c]
    s = float(r)
    for c in cols:
        s += float(h[c] * u[c])
    P = P - np.outer(u, u) * (1.0 / s)  # u_i u_j = u_j u_i: exactly symmetric
    return x + u * (nu / s), P, s, u


def sequential_update(x: np.ndarray, P: np.ndarray, H: np.ndarray, nu: np.ndarray, R: np.ndarray) -> Correction:
    """:func:`kalman_update` as m scalar updates (R diagonal: Bar-Shalom et al. 2001, §3.4, sequential
    processing), the same posterior in exact arithmetic, no m × m solve.

    H and ν are the batch's, linearised once at the prior x₀: update j takes the innovation
    ν_j − h_j (x − x₀) of the estimate so far. The NIS is Σ ν_j²/s_j and log det S = Σ log s_j (S's LDLᵀ
    factors in that order).

    Parameters
    ----------
    x, P : the prior.
    H : the measurements' Jacobian (m, 2s).
    nu : the batch innovation z − h(x₀) (m,).
    R : the variances (m,).
    """
    x0 = x
    nis = 0.0
    log_det = 0.0
    K = np.zeros((x.size, nu.size))  # x − x₀ = K ν: the batch gain (for the consider sensitivity)
    for j in range(nu.size):
        v = float(nu[j])
        cols = np.flatnonzero(H[j])
        for c in cols:  # − h_j (x − x₀), term by term as the compiled kernel
            v -= float(H[j, c] * (x[c] - x0[c]))
        x, P, s, u = scalar_update(x, P, H[j], v, float(R[j]))
        c_j = np.eye(nu.size)[j]  # update j adds (u/s)(ν_j − h_j K ν)
        for c in cols:
            c_j = c_j - H[j, c] * K[c]
        K = K + np.outer(u, c_j / s)
        nis += v * v / s
        log_det += float(np.log(s)) if s > 0 else float("nan")
    return Correction(x, P, nis, int(nu.size), log_det, K)


def constrain(robot: Robot, cfg: FilterConfig, x: np.ndarray, P: np.ndarray) -> Correction:
    """Φ(q) = 0 and Φ_q q̇ = 0 as pseudo-measurements z = 0 of variance ``cfg.tuning.constraints``.

    Simon (IET CTA 2010) eq 21: the tight-measurement form of the projection; x moves onto the
    manifold and P loses its variance across it. The 2n rows are applied one at a time
    (:func:`sequential_update`; Φ's first, then Φ_q q̇'s). Returns x, P and the constraints' NIS (not a sensor's).
    """
    c = cfg.tuning.constraints
    g, H = constraint_residual(robot, x)
    R = np.concatenate([np.full(robot.n, c.phi), np.full(robot.n, c.phi_dot)])
    return sequential_update(x, P, H, -g, R)


def posterior_sigma(P: np.ndarray, D: np.ndarray | None, sigma_g: np.ndarray | None) -> np.ndarray:
    """The reported 1σ: √diag(P), plus the consider part diag(D Σ_g Dᵀ) when a geometry uncertainty is stated."""
    d = np.diag(P)
    if D is not None:
        d = d + np.einsum("ij,ij->i", D * sigma_g, D * sigma_g)
    return np.sqrt(np.maximum(d, 0.0))


def predict_consider(robot: Robot, cfg: FilterConfig, x: np.ndarray, D: np.ndarray, tau: np.ndarray, dt: float,
                     substeps: int = 1) -> np.ndarray:
    """The consider sensitivity over :func:`predict`'s step
    (:func:`cdpr_cli.core.estimators.consider.predict_sensitivity`),
    from the same posterior x and input, with eq 35's A plus the constraint stiffness.

    Parameters
    ----------
    robot, cfg : the filter's model and configuration.
    x, D : posterior of the previous sample and its sensitivity ∂e/∂g.
    tau, dt, substeps : as :func:`predict`.
    """
    s = robot.s
    for _ in range(substeps):
        x_new, dyn = transition(robot, cfg.formulation, x, tau, dt, cfg.disturbance)
        A = transition_jacobian(robot, cfg.formulation, x, tau, dt, dyn.A_vv, "stiffness", cfg.disturbance)
        D = consider.predict_sensitivity(D, A, dt, consider.accel_g(robot, cfg.formulation, x[s:2 * s]))
        x = x_new
    return D


def constrain_step(robot: Robot, cfg: FilterConfig, x: np.ndarray, P: np.ndarray, D: np.ndarray | None):
    """:func:`constrain`, and the consider sensitivity through it when one is carried: (x, P, D)."""
    c = constrain(robot, cfg, x, P)
    if D is not None:
        s = robot.s
        _, H = constraint_residual(robot, x)
        h_g = np.vstack([consider.phi_g(robot, x[s:2 * s]), consider.phi_dot_g(robot, x[:s], x[s:2 * s])])
        D = consider.constrain_sensitivity(D, c.gain, H, h_g)
    return c.x, c.P, D


def pack_upper(P: np.ndarray) -> np.ndarray:
    """The upper triangle of a symmetric matrix, row by row (what the smoother's spill stores)."""
    return P[np.triu_indices(P.shape[0])]


def unpack_upper(v: np.ndarray, m: int) -> np.ndarray:
    """Inverse of :func:`pack_upper`."""
    P = np.zeros((m, m))
    iu = np.triu_indices(m)
    P[iu] = v
    P.T[iu] = v
    return P


@dataclass(frozen=True)
class Steps:
    """The step structure of a log: Δt per step, which steps are gaps and their sub-steps."""

    dts: np.ndarray
    is_gap: np.ndarray
    dt_nominal: float

    def substeps(self, k: int) -> tuple[int, float]:
        """(number of sub-steps, sub-step length) of step k → k + 1."""
        dt = float(self.dts[k])
        if self.is_gap[k]:
            m = int(np.ceil(dt / self.dt_nominal))
            return m, dt / m
        return 1, dt

    def leads(self) -> np.ndarray:
        """(N,) how far after its sample the velocity of eq 33's state is: half the first (sub-)step out of it.

        Forward Euler moves q by h q̇_k over the first step after sample k, so the q̇_k that best explains the
        angles is the mean velocity over that step, the velocity at t_k + h/2 to O(h²). The last sample takes
        the step before it."""
        if not self.dts.size:
            return np.zeros(1)
        sub = np.where(self.is_gap, self.dts / np.ceil(self.dts / max(self.dt_nominal, 1e-300)), self.dts)
        return 0.5 * np.append(sub, sub[-1])


class SampleTimeVelocity:
    """The smoothed velocities q̇ at their samples' own times rather than :meth:`Steps.leads` after them, a part
    of rows at a time in order (the last row of a part is carried to the next).

    Linear in time between consecutive smoothed states' velocities, each at its t + lead:
    v(t_k) = (1 − w) q̇_k−1 + w q̇_k, w = (t_k − t_k−1 − lead_k−1) / (t_k + lead_k − t_k−1 − lead_k−1) (½ on a
    uniform clock; the error is O(Δt²) q⃛ where the state's own is a Δt/2). Its variance is that of the linear
    combination, (1 − w)² P_k−1 + w² P_k + 2 w (1 − w) Cov(q̇_k−1, q̇_k | N), the last the smoother's lag-one
    cross-covariance C_k−1 P_k|N (Särkkä, *Bayesian Filtering and Smoothing*, §8; the ``cross`` of the
    :class:`RtsBlocks` blocks). Row 0, the initial state, is kept; positions and the other states are unchanged.
    """

    def __init__(self, t: np.ndarray, steps: Steps, s: int) -> None:
        self.t, self.leads, self.s = np.asarray(t, dtype=float), steps.leads(), s
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the previous row's q̇, P_vv, cross
        self.next = 0  # the row the next part starts at

    def part(self, start: int, x: np.ndarray, sigma: np.ndarray, cross: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows start … of the smoothed (x, σ), given their lag-one ``cross`` (rows, s): the same with q̇ and its
        σ at the samples' times."""
        s, m = self.s, x.shape[0]
        if start != self.next:
            raise ValueError(f"sample-time velocities: part at row {start}, expected {self.next}")
        if m == 0:
            return x, sigma
        self.next = start + m
        qd, var = x[:, :s], sigma[:, :s] ** 2
        first = (qd[0], var[0], np.zeros(s)) if self.last is None else self.last
        pq, pv, pc = (np.vstack([f[None], a[:-1]]) for f, a in zip(first, (qd, var, cross), strict=True))
        k = np.arange(start, start + m)
        km = np.maximum(k - 1, 0)
        ta, tb = self.t[km] + self.leads[km], self.t[k] + self.leads[k]
        w = np.where(k > 0, (self.t[k] - ta) / np.where(k > 0, tb - ta, 1.0), 1.0)[:, None]
        self.last = (qd[-1].copy(), var[-1].copy(), np.asarray(cross[-1], dtype=float).copy())
        xo, so = x.copy(), sigma.copy()
        xo[:, :s] = pq + w * (qd - pq)
        so[:, :s] = np.sqrt(np.maximum((1 - w) ** 2 * pv + w**2 * var + 2 * w * (1 - w) * pc, 0.0))
        return xo, so


def steps_of(t: np.ndarray, cfg: FilterConfig) -> Steps:
    """Check the time axis and the formulation's stability at it; the log's :class:`Steps`."""
    dts = np.diff(t)
    if t.shape[0] >= 2:
        if not np.all(dts > 0):
            k = int(np.argmax(~(dts > 0))) + 1
            raise ValueError(f"sample times are not strictly increasing at sample {k} (t={t[k]:.6g} s)")
        dt_nominal = float(np.median(dts))
        is_gap = dts > cfg.gap_factor * dt_nominal
        check_stability(cfg.formulation, float(np.max(np.where(is_gap, dt_nominal, dts))))
    else:
        dt_nominal = 0.0
        is_gap = np.zeros(0, dtype=bool)
    return Steps(dts, is_gap, dt_nominal)


def check_step(robot: Robot, x: np.ndarray, P: np.ndarray, tk: float) -> None:
    """Raise :class:`FilterDivergence` when x or P stopped being finite, P lost definiteness or x left the robot."""
    d = np.diag(P)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(d))):
        raise FilterDivergence("state or covariance is no longer finite", tk)
    if np.min(d) < -1e-12 * max(1.0, float(np.max(d))):
        raise FilterDivergence("covariance lost positive definiteness (negative variance)", tk)
    s = robot.s
    if np.max(np.abs(x[s : s + 3] - robot.exit_points.mean(axis=0))) > 100.0:
        raise FilterDivergence("end-effector estimate left the robot's workspace by more than 100 m", tk)


Predictor = Callable[..., Prediction]  # predict's signature: (robot, cfg, x, P, tau, dt, substeps) -> Prediction


def run_filter(
    robot: Robot,
    t: np.ndarray,
    theta_meas: np.ndarray,
    effort: np.ndarray,
    effort_kind: str,
    x0: np.ndarray,
    cfg: FilterConfig,
    progress: Callable[[int], None] | None = None,
    *,
    record_cov: bool = False,
    predictor: Predictor = predict,
) -> EstimateResult:
    """Run the EKF over a whole log (arrays of one robot), returning every posterior.

    ``robot`` is the filter's model (already mass-scaled for §4.5 studies). ``theta_meas`` (N, n)
    holds the measured angles of all motors; only ``cfg.sensors`` are used. ``record_cov`` keeps
    every posterior P (packed) in ``cov``, which :func:`rts_smooth` needs. Raises
    :class:`FilterDivergence` (with the time) when the state or covariance stops being finite or P
    loses positive definiteness, and :class:`BaumgarteUnstable` when the Δt of the log is too long
    for the formulation's constraint stabilisation. ``predictor`` is the time update (the EKF's
    :func:`predict`; an unscented filter passes its own, :mod:`cdpr_cli.core.estimators.ukf`).
    """
    N = t.shape[0]
    n, s = robot.n, robot.s
    ns = cfg.tuning.state_size(s, n)
    steps = steps_of(t, cfg)
    obs_idx = np.array(cfg.sensors, dtype=int)
    constrained = cfg.tuning.constraints is not None

    X = np.empty((N, ns))
    SIG = np.empty((N, ns))
    TEN = np.full((N, n), np.nan)
    TSIG = np.full((N, n), np.nan)
    tsig_in = None if cfg.tuning.torque_sigma is None else np.asarray(cfg.tuning.torque_sigma, dtype=float)
    NIS = np.full(N, np.nan)
    LDS = np.full(N, np.nan)
    NOBS = np.zeros(N, dtype=int)
    TP = np.full(N, np.nan)
    TC = np.full(N, np.nan)
    GAPS = np.zeros(N, dtype=bool)
    COV = np.empty((N, ns * (ns + 1) // 2)) if record_cov else None
    sig_g = robot.consider_sigma()  # stated geometry uncertainty: carried as a consider covariance
    COVC = np.empty_like(COV) if (COV is not None and sig_g is not None) else None

    x = np.zeros(ns)
    x[:x0.size] = x0  # a disturbance starts at 0, its stationary variance in P0
    P = np.diag(cfg.tuning.p0_diag(n))
    D = None if sig_g is None else consider.initial_sensitivity(robot, x, cfg.sensors)
    if constrained and not cfg.open_loop:
        x, P, D = constrain_step(robot, cfg, x, P, D)
    X[0] = x
    SIG[0] = posterior_sigma(P, D, sig_g)
    if COV is not None:
        COV[0] = pack_upper(P)
    if COVC is not None:
        COVC[0] = pack_upper(consider.consider_cov(D, sig_g))
    step_report = max(1, N // 200)
    perf = time.perf_counter

    for k in range(1, N):
        t0 = perf()
        tau = input_torques(robot, effort[k - 1], effort_kind, x[3:s], cfg, x[s + 3:2 * s])
        TEN[k - 1] = _tension(robot, x, tau)  # at the posterior of k−1 under its own input
        TSIG[k - 1] = tension_sigma(robot, x, tau, P, tsig_in)
        m_sub, dt = steps.substeps(k - 1)
        GAPS[k] = bool(steps.is_gap[k - 1])
        if D is not None:
            D = predict_consider(robot, cfg, x, D, tau, dt, m_sub)
        pred = predictor(robot, cfg, x, P, tau, dt, m_sub)
        x, P = pred.x, pred.P
        t1 = perf()
        if not cfg.open_loop:
            # the previous sample's readings were used in a correction from k = 2 on (sample 0 only gave x0)
            prev = theta_meas[k - 1, obs_idx] if k >= 2 else None
            x, P, nis, m, lds, K = correct(robot, cfg, x, P, theta_meas[k, obs_idx], prev, m_sub * dt)
            if m:
                NIS[k], NOBS[k], LDS[k] = nis, m, lds
                if D is not None:
                    D = consider.correct_sensitivity(D, K, s + 3 + obs_idx[np.isfinite(theta_meas[k, obs_idx])])
            if constrained:
                x, P, D = constrain_step(robot, cfg, x, P, D)
        t2 = perf()
        TP[k] = t1 - t0
        TC[k] = t2 - t1
        check_step(robot, x, P, float(t[k]))
        X[k] = x
        SIG[k] = posterior_sigma(P, D, sig_g)
        if COV is not None:
            COV[k] = pack_upper(P)
        if COVC is not None:
            COVC[k] = pack_upper(consider.consider_cov(D, sig_g))
        if progress is not None and k % step_report == 0:
            progress(step_report)
    tau = input_torques(robot, effort[N - 1], effort_kind, x[3:s], cfg, x[s + 3:2 * s])
    TEN[N - 1], TSIG[N - 1] = _tension(robot, x, tau), tension_sigma(robot, x, tau, P, tsig_in)
    if progress is not None:
        progress((N - 1) % step_report)
    return EstimateResult(t=np.asarray(t, dtype=float), x=X, sigma=SIG, tension=TEN, nis=NIS, n_obs=NOBS,
                          predict_s=TP, correct_s=TC, gaps=GAPS, n=n, cov=COV, log_det_s=LDS, cov_consider=COVC,
                          tension_sigma=TSIG)


def rts_step(x_f: np.ndarray, P_f: np.ndarray, pred: Prediction, x_s: np.ndarray, P_s: np.ndarray):
    """One backward step of the Rauch–Tung–Striebel smoother (Särkkä, *Bayesian Filtering and Smoothing*, eqs 8.6
    and 9.3 for the unscented one; the gain from :meth:`Prediction.cross_covariance`):

    C = Cov(x_k, x_k+1|k) (P_k+1|k)⁻¹, x_k|N = x_k|k + C (x_k+1|N − x_k+1|k), P_k|N = P_k|k + C (P_k+1|N − P_k+1|k) Cᵀ;
    with :attr:`Prediction.P_pinv`, (P_k+1|k)⁺ in place of the inverse. Returns (x_k|N, P_k|N, Cᵀ).
    """
    cross = pred.cross_covariance(P_f)
    Ct = np.linalg.solve(pred.P, cross) if pred.P_pinv is None else pred.P_pinv @ cross  # Cᵀ (P⁻ symmetric)
    x = x_f + Ct.T @ (x_s - pred.x)
    P = P_f + Ct.T @ (P_s - pred.P) @ Ct
    return x, 0.5 * (P + P.T), Ct


def lag_one_diagonal(Ct: np.ndarray, P_s: np.ndarray, s: int) -> np.ndarray:
    """The velocities' entries of diag Cov(x_k, x_k+1 | N) = diag(C P_k+1|N) (Särkkä, *Bayesian Filtering and
    Smoothing*, §8), from the step's Cᵀ and the smoothed P of sample k + 1: :class:`SampleTimeVelocity`'s."""
    return np.einsum("lj,lj->j", Ct[:, :s], P_s[:, :s])


def smoother_config(cfg: FilterConfig) -> FilterConfig:
    """The configuration of the smoother's re-predictions (see :func:`rts_smooth`)."""
    return replace(cfg, jacobian="stiffness")


class RtsBlocks:
    """The numpy RTS backward pass a block of samples at a time, in reverse (the streamed job spills the filtered
    x and P to disk and smooths them block by block; :func:`rts_smooth` is one block over the whole log).

    Each step's prediction is computed again from the stored posterior with the same input by ``predictor``
    (:func:`predict` with eq 35's A plus the constraint stiffness, :func:`constraint_stiffness`, whatever the
    forward pass used: the gain C = P Aᵀ (P⁻)⁻¹ carries errors back along A, and eq 35 alone (no ∂q̈/∂q)
    made the smoothed positions worse than the filtered ones on the sample line log). ``block(a, b, x_f,
    cov_f)`` takes the filtered x and packed P of samples a … b − 1 and returns their smoothed (x, σ) and the
    velocities' lag-one cross-covariances (:func:`lag_one_diagonal`, zero at the last sample); the first block
    ends at the last sample, each next one where the previous began. The velocities are the states' own, each
    :meth:`Steps.leads` after its sample (:class:`SampleTimeVelocity` takes them to the samples' times).
    """

    def __init__(self, robot: Robot, t: np.ndarray, effort: np.ndarray, effort_kind: str, cfg: FilterConfig,
                 predictor: Predictor = predict) -> None:
        self.robot, self.effort, self.effort_kind, self.predictor = robot, effort, effort_kind, predictor
        self.cfg = smoother_config(cfg)
        self.steps = steps_of(np.asarray(t, dtype=float), self.cfg)
        self.next_x: np.ndarray | None = None
        self.next_P: np.ndarray | None = None

    def block(self, a: int, b: int, x_f: np.ndarray,
              cov_f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Smoothed (x, σ, lag-one cross) of samples a … b − 1 from their filtered x (b − a, 2s) and packed P."""
        robot, s, ns = self.robot, self.robot.s, x_f.shape[1]
        XS, SS, XC = np.empty_like(x_f), np.empty_like(x_f), np.zeros((x_f.shape[0], s))
        hi = b
        if self.next_x is None:  # the last sample: smoothed = filtered
            self.next_x, self.next_P = x_f[-1].copy(), unpack_upper(cov_f[-1], ns)
            XS[-1], SS[-1] = self.next_x, np.sqrt(np.maximum(np.diag(self.next_P), 0.0))
            hi = b - 1
        for k in range(hi - 1, a - 1, -1):
            xf, Pf = x_f[k - a], unpack_upper(cov_f[k - a], ns)
            tau = input_torques(robot, self.effort[k], self.effort_kind, xf[3:s], self.cfg, xf[s + 3:2 * s])
            m_sub, dt = self.steps.substeps(k)
            pred = self.predictor(robot, self.cfg, xf, Pf, tau, dt, m_sub)
            P_next = self.next_P
            self.next_x, self.next_P, Ct = rts_step(xf, Pf, pred, self.next_x, P_next)
            XS[k - a], SS[k - a] = self.next_x, np.sqrt(np.maximum(np.diag(self.next_P), 0.0))
            XC[k - a] = lag_one_diagonal(Ct, P_next, s)
        return XS, SS, XC


def rts_smooth(robot: Robot, t: np.ndarray, effort: np.ndarray, effort_kind: str, cfg: FilterConfig,
               res: EstimateResult, predictor: Predictor = predict) -> EstimateResult:
    """The filtered ``res`` (run with ``record_cov``) smoothed backwards: ``x_smooth`` and ``sigma_smooth``
    (:class:`RtsBlocks` over the whole log), the velocities at the samples' times (:class:`SampleTimeVelocity`)."""
    sm = RtsBlocks(robot, t, effort, effort_kind, cfg, predictor)
    XS, SS = SampleTimeVelocity(t, sm.steps, robot.s).part(0, *sm.block(0, res.x.shape[0], res.x, res.cov))
    return replace(res, x_smooth=XS, sigma_smooth=SS)


# ---- innovation consistency (post hoc, on EstimateResult.nis) -----------------------------------------
#
# Measured on the bundled sample logs (359 runs: every filter, sensor sets {1,2,3}, {1,2,3,4}, {1,3}, {1,2},
# {2,4}, both tunings, mass ×0.8/×1.2, Coulomb compensation, ω = 100): the largest 0.5 s windowed NIS was
# 4.2e4 times its χ² bound (EKF-P, calibration.mcap, experiment tuning, mass ×0.8 — mistuned on purpose);
# the acceptance cases stay below 1e3 (the paper tuning's R = 1e-3 rad² keeps them near 1e-3). A 16-turn
# encoder-counter wrap (a 100.5 rad step on one motor) mid-way gave 5e5–6e6 under the experiment tuning.
# 2e5 sits between: five times above the worst measured legitimate run, 2.5 times below the faults.
NIS_WINDOW_S = 0.5
NIS_FALSE_ALARM = 1e-12
NIS_FACTOR = 2e5
# Under a calibrated tuning (R the sensors' own quantisation and noise: the `sensors` tuning) the NIS is the
# innovation in units of the sensor's noise, so it converts to cable length (ν ≈ √(NIS R) r). Correct runs
# reach 0.11 mm windowed RMS on the exact-geometry encoder log, 0.63 mm on the resolver logs (robot file off
# by the paper's 1 mm calibration error) and 3.2 mm on the suite's short (1-1.4 s) simulated line logs; the
# confident wrong answers of issue 13 on the encoder log 22 mm (an encoder frozen) and 25 mm (a current sign
# flipped), far more for a flipped angle sign or a whole-turn offset (two swapped motors, 4.4 mm, are left to
# the wiring checks). 10 mm sits between: three times the largest legitimate level, half the faults'.
CABLE_MISMATCH_M = 10e-3


@dataclass(frozen=True)
class NisExcess:
    """A window [t_start, t_end] whose innovations are far beyond what the filter's own covariance allows.

    ``nis_mean`` — mean NIS per measured angle over the window; ``bound`` — χ²(M)⁻¹(1 − false_alarm)/M
    for the M angles of the window (≈ 1.3 for 0.5 s of three 1 kHz encoders); ``factor`` the margin
    applied; ``t_peak`` the sample of the window with the largest NIS (where the fault most likely is).
    """

    t_start: float
    t_end: float
    t_peak: float
    nis_mean: float
    bound: float
    factor: float
    false_alarm: float
    per_angle_limit: float = float("inf")  # the calibrated limit (calibrated_nis_limit), when it was the one crossed

    @property
    def ratio(self) -> float:
        return self.nis_mean / self.bound


NIS_BLOCK = 1 << 16  # samples of windows tested at a time (their temporaries: ~6 MB, at the run's RSS peak)


def _nis_terms(nis: np.ndarray, n_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The NIS and the angle counts of the corrected samples (0 elsewhere), behind a leading 0: what
    :func:`_nis_sums` adds up."""
    n_obs = np.asarray(n_obs)
    ok = np.isfinite(nis) & (n_obs > 0)
    z = np.zeros(ok.size + 1)  # the sums are built in place: an hour-long log has no N-long temporaries here
    np.copyto(z[1:], nis, where=ok)
    m = np.zeros(ok.size + 1, dtype=np.int64)
    np.copyto(m[1:], n_obs, where=ok)
    return z, m


def _nis_sums(nis: np.ndarray, n_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Running sums (with a leading 0) of the NIS and of the angle counts of the corrected samples."""
    z, m = _nis_terms(nis, n_obs)
    np.cumsum(z[1:], out=z[1:])
    np.cumsum(m[1:], out=m[1:])
    return z, m


def _windows(t: np.ndarray, z: np.ndarray, m: np.ndarray, window: float, a: int, b: int):
    lo = np.searchsorted(t, t[a:b] - window, side="right")
    return z[a + 1: b + 1] - z[lo], m[a + 1: b + 1] - m[lo], lo


def windowed_nis(t: np.ndarray, nis: np.ndarray, n_obs: np.ndarray, window: float = NIS_WINDOW_S):
    """(Σ NIS, Σ m, index of the window's first sample) over the samples in (t_k − window, t_k], for every k.

    Samples without a correction (NaN NIS: open loop, every angle missing) count for nothing. Running
    sums make this O(N) for any window (an hour at 1 kHz is 3.6 M samples).
    """
    t = np.asarray(t, dtype=float)
    z, m = _nis_sums(np.asarray(nis, dtype=float), n_obs)
    return _windows(t, z, m, window, 0, t.size)


def windowed_blocks(t: np.ndarray, nis: np.ndarray, n_obs: np.ndarray, window: float = NIS_WINDOW_S):
    """:func:`windowed_nis` a block of :data:`NIS_BLOCK` windows at a time, for a search that stops at its first
    hit: ``(a, S, M, lo)`` for the windows ending at samples a … a + len(S) − 1 (``t`` sorted).

    The running sums are built a block at a time too, each block's continuing the last one's (the same additions in
    the same order as :func:`_nis_sums` over the whole log, so the same bits), and only the part of them the next
    block's windows reach back to is kept: no N-long array at all.
    """
    t, nis, n_obs = np.asarray(t, dtype=float), np.asarray(nis, dtype=float), np.asarray(n_obs)
    r0, z, m = 0, np.zeros(1), np.zeros(1, dtype=np.int64)  # the sums at samples r0 … a (leading 0: r0 = a = 0)
    for a in range(0, t.size, NIS_BLOCK):
        b = min(t.size, a + NIS_BLOCK)
        zb, mb = _nis_terms(nis[a:b], n_obs[a:b])
        if a:  # continued from the sum before the block: z[a] + x_a, … as the whole log's cumsum adds them
            zb[0], mb[0] = z[-1], m[-1]
            np.cumsum(zb, out=zb)
            np.cumsum(mb, out=mb)
        else:  # the whole log's first sums exactly (x_0, not 0 + x_0: a −0.0 would lose its sign)
            np.cumsum(zb[1:], out=zb[1:])
            np.cumsum(mb[1:], out=mb[1:])
        z, m = np.concatenate([z[:-1], zb]), np.concatenate([m[:-1], mb])  # the sums at samples r0 … b
        lo = np.searchsorted(t, t[a:b] - window, side="right")
        yield a, z[a + 1 - r0:] - z[lo - r0], m[a + 1 - r0:] - m[lo - r0], lo
        keep = int(lo[-1]) - r0  # the next windows start at lo[-1] or later
        r0, z, m = r0 + keep, z[keep:], m[keep:]


def calibrated_nis_limit(winch_radius: np.ndarray, r_diag: np.ndarray, mismatch: float = CABLE_MISMATCH_M) -> float:
    """The NIS per angle of an innovation of ``mismatch`` metres of cable length, for a tuning whose R is the
    sensors' own variance: (mismatch / r_i)² / R_i, the median over the measured cables (one odd channel, e.g. a
    frozen encoder whose inferred R is a floor, does not set it).

    Parameters
    ----------
    winch_radius : winch radius r_i (m) of each measured motor.
    r_diag : R_i (rad²) of each measured motor.
    mismatch : cable length (m) no calibration error explains (:data:`CABLE_MISMATCH_M`).
    """
    r = np.asarray(winch_radius, dtype=float)
    return float(np.median((mismatch / r) ** 2 / np.asarray(r_diag, dtype=float)))


def nis_divergence(
    t: np.ndarray, nis: np.ndarray, n_obs: np.ndarray, *, window: float = NIS_WINDOW_S,
    false_alarm: float = NIS_FALSE_ALARM, factor: float = NIS_FACTOR, per_angle_limit: float = float("inf"),
) -> NisExcess | None:
    """The first window whose NIS sum exceeds ``factor`` × the χ² upper bound of its degrees of freedom, or
    ``per_angle_limit`` × its angle count (a calibrated tuning's :func:`calibrated_nis_limit`, on the windows that
    start after the log's first ``window`` s: the filter's initial transient, from a guessed start, is not a
    fault), whichever is lower.

    A consistent filter's NIS over M angles is χ²(M) distributed (Bar-Shalom et al., *Estimation with
    Applications to Tracking*, §5.4): its sum over a window exceeds χ²⁻¹(1 − 1e-12; M) once in 10¹²
    windows. Real logs are never that consistent (quantisation, cogging, mistuned or deliberately
    mismatched models give 10³–10⁴ times the bound on the sample logs), hence the large ``factor``:
    the check catches angles the model cannot explain at all (a counter wrap, a swapped or dead
    channel under a tight tuning), not a poor tuning. The moving window weighs an ordinary outlier sample
    against the whole window's degrees of freedom; only one beyond ~10⁵ σ trips it on its own. Under a
    calibrated tuning the NIS has a physical scale, and ``per_angle_limit`` catches angles that stay
    centimetres away from the model (swapped or frozen motors, a flipped current sign) far below the factor.
    Works on any :class:`EstimateResult` (numpy or compiled loop).
    """
    from scipy.special import chdtri  # χ² inverse survival function (scipy.stats' chi2.isf, without its import)

    t = np.asarray(t, dtype=float)
    nis = np.asarray(nis, dtype=float)
    if t.size == 0 or not np.any(np.isfinite(nis)):
        return None
    for block in windowed_blocks(t, nis, n_obs, window):
        a, S, M, lo = block
        b = a + S.size
        has = M > 0
        bound = np.full(b - a, np.inf)
        dof, inv = np.unique(M[has], return_inverse=True)  # few distinct window sizes: isf once each
        bound[has] = chdtri(dof, false_alarm)[inv]
        limit = factor * bound
        if np.isfinite(per_angle_limit):  # on whole windows only: the first `window` s is the initial transient
            whole = t[a:b] - t[0] >= window
            limit = np.where(whole, np.minimum(limit, per_angle_limit * M), limit)
        over = np.flatnonzero(S > limit)
        if over.size:
            break
    else:
        return None
    j = int(over[0])
    k, i0 = a + j, int(lo[j])
    seg = np.where(np.isfinite(nis[i0 : k + 1]), nis[i0 : k + 1], -np.inf)
    peak = i0 + int(np.argmax(seg))
    calibrated = bool(np.isfinite(per_angle_limit)) and limit[j] < factor * bound[j]
    return NisExcess(t_start=float(t[i0]), t_end=float(t[k]), t_peak=float(t[peak]), nis_mean=float(S[j] / M[j]),
                     bound=float(bound[j] / M[j]), factor=factor, false_alarm=false_alarm,
                     per_angle_limit=per_angle_limit if calibrated else float("inf"))


@dataclass(frozen=True)
class Observability:
    """Local observability of the end-effector state from a set of motor angles.

    ``rank`` — numerical rank of the observability Gramian (6 = every direction of [p; ṗ] seen);
    ``worst_std`` — the standard deviation (m or m/s) of the worst-determined direction of [p; ṗ]
    after ``window`` seconds of angles with ``noise`` rad white noise per sample (the inverse square
    root of the Gramian's smallest eigenvalue): a practical reading of how observable the state is.
    """

    rank: int
    worst_std: float
    window: float
    noise: float
    gramian: np.ndarray | None = field(default=None, compare=False)  # (6, 6) W, 1/(m² or m²/s²)

    def position_std(self, direction: np.ndarray) -> float:
        """σ (m) of the position along the unit ``direction`` (3,) after the window, velocity unknown:
        √(dᵀ (W⁻¹)_pp d) over W's numerically non-zero eigenvalues (inf where W has none along d)."""
        ev, vec = np.linalg.eigh(0.5 * (self.gramian + self.gramian.T))
        w = vec[:3].T @ np.asarray(direction, dtype=float)  # components of [d; 0] on W's eigenvectors
        null = ev <= ev[-1] * 1e-13
        if np.any(np.abs(w[null]) > 1e-6):
            return float("inf")
        return float(np.sqrt(np.sum(w[~null] ** 2 / ev[~null])))


def observability(
    robot: Robot, p: np.ndarray, pd: np.ndarray, tau: np.ndarray, sensors: tuple[int, ...],
    *, dt: float = 1e-3, window: float = 1.0, noise: float = 1e-3,
) -> Observability:
    """Observability Gramian W = Σ_k (C Φ_k)ᵀ(C Φ_k)/noise² of the linearised projection model.

    Minimal coordinates z = [p; ṗ] (the manifold Φ = 0, Φ̇ = 0), measured angles
    θ_i = (|p − a_i| − l0_i)/r_i for i in ``sensors``, exact projection-matrix dynamics with the given
    torques; A and C by central differences, Φ_k = exp(A k Δt). Two angles make the state observable
    through gravity and the known torques (paper §5.3); one angle leaves a direction determined only
    to centimetres or worse.
    """
    from cdpr_cli.core.mechanics.formulations import Projection
    from cdpr_cli.core.mechanics.model import consistent_state

    proj = Projection()
    idx = np.array(sensors, dtype=int)

    def fz(z: np.ndarray) -> np.ndarray:
        q, qd = consistent_state(robot, z[:3], z[3:])
        qdd, _ = proj.accelerations(robot, q, qd, generalized_forces(robot, qd, tau))
        return np.concatenate([z[3:], qdd[:3]])

    def gz(z: np.ndarray) -> np.ndarray:
        return inverse_kinematics(robot, z[:3])[1][idx]

    z0 = np.concatenate([p, pd])
    h = 1e-6
    A = np.column_stack([(fz(z0 + h * e) - fz(z0 - h * e)) / (2 * h) for e in np.eye(6)])
    C = np.column_stack([(gz(z0 + h * e) - gz(z0 - h * e)) / (2 * h) for e in np.eye(6)])
    W, rank, worst = gramian(A, C, dt=dt, window=window, noise=noise)
    return Observability(rank=rank, worst_std=worst, window=window, noise=noise, gramian=W)


def gramian(A: np.ndarray, C: np.ndarray, *, dt: float, window: float, noise: float) -> tuple[np.ndarray, int, float]:
    """(W, its numerical rank, 1/√λ_min(W)) of W = Σ_k (C Φ_k)ᵀ(C Φ_k)/noise², Φ_k = exp(A k Δt), over
    ``window`` s of samples ``dt`` apart: the discrete observability Gramian of ż = A z, y = C z."""
    from scipy.linalg import expm

    F = expm(A * dt)
    Phi_k = np.eye(A.shape[0])
    W = np.zeros_like(Phi_k)
    for _ in range(max(1, int(round(window / dt)))):
        O = C @ Phi_k
        W += O.T @ O
        Phi_k = F @ Phi_k
    W /= noise**2
    ev = np.linalg.eigvalsh(0.5 * (W + W.T))
    rank = int(np.sum(ev > ev[-1] * 1e-13))
    worst = float(1.0 / np.sqrt(ev[0])) if ev[0] > 0 else float("inf")
    return W, rank, worst
