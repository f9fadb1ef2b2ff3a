"""The robot's stated geometry uncertainty as a consider covariance (Schmidt 1966; Bierman, *Factorization
Methods for Discrete Sequential Estimation*, 1977, ch. VIII).

The geometry g = [a_1x, a_1y, a_1z, …, a_nz, l0_1 … l0_n] (exit points, cable lengths at θ = 0) is not
estimated; the robot file states its 1σ (:class:`cdpr_cli.core.mechanics.robot.Calibration`). A wrong g moves the
constraint manifold Φ(q; g) = 0 the filter pulls its state onto, so the estimate carries a slowly varying
error that no process noise describes. The filter keeps the sensitivity D = ∂e/∂g (2s × 4n) of its error
e = x − x̂ to g:

* prediction: D ← A D + ∂f/∂g, with A the transition Jacobian including the constraint stiffness
  (:func:`cdpr_cli.core.estimators.ekf.constraint_stiffness`: the filter's state really is pulled back onto the
  manifold,
  whatever Jacobian its P uses) and ∂f/∂g = [Δt ∂q̈/∂g; 0] the same stiffness's pull towards the shifted
  manifold (:func:`accel_g`);
* a sensor correction (H selects angles, ∂h/∂g = 0): D ← (I − K H) D;
* the constraint pseudo-measurement [Φ; Φ_q q̇] = 0: D ← (I − K H_c) D − K ∂[Φ; Φ_q q̇]/∂g.

The gain is left alone (Bierman's consider covariance), so the estimate is the same bits; the reported
covariance is P + D Σ_g Dᵀ. The initial unobserved angles come from inverse kinematics with the stated g,
so they start with their sensitivity (:func:`initial_sensitivity`).
"""

from __future__ import annotations

import numpy as np

from cdpr_cli.core.mechanics.formulations import Formulation
from cdpr_cli.core.mechanics.model import cable_geometry, phi_q, pulley_geometry
from cdpr_cli.core.mechanics.robot import Robot


def phi_g(robot: Robot, q: np.ndarray) -> np.ndarray:
    """∂Φ/∂g of eq 4 (n × 4n): ∂Φ_i/∂a_ik = −2 (p_k − a_ik), ∂Φ_i/∂l0_i = −2 (l0_i + r_i θ_i); with pulleys
    p − a_i is l_i u_i (the length depends on p − a_i only)."""
    n = robot.n
    out = np.zeros((n, 4 * n))
    if robot.pulleys is not None:
        lg, u = cable_geometry(robot, q[:3])
        d = lg[:, None] * u
    else:
        d = q[:3] - robot.exit_points
    for i in range(n):
        out[i, 3 * i:3 * i + 3] = -2.0 * d[i]
    out[np.arange(n), 3 * n + np.arange(n)] = -2.0 * (robot.l0 + robot.winch_radius * q[3:])
    return _torque_columns(robot, out)


def _torque_columns(robot: Robot, a: np.ndarray) -> np.ndarray:
    """``a`` with n zero columns appended for the torque biases when the robot states a ripple (they enter only
    through the dynamics, :func:`accel_tau`)."""
    return np.hstack([a, np.zeros((a.shape[0], robot.n))]) if robot.has_ripple else a


def phi_dot_g(robot: Robot, qd: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
    """∂(Φ_q q̇)/∂g (n × 4n): ∂/∂a_ik = −2 ṗ_k, ∂/∂l0_i = −2 r_i θ̇_i; with pulleys (position ``q`` needed)
    ∂/∂a_i = −2 (u_i (u_i·ṗ) + l_i ∇²l_i ṗ)."""
    n = robot.n
    out = np.zeros((n, 4 * n))
    if robot.pulleys is not None:
        st = pulley_geometry(robot, q[:3])
        rows = st.u * (st.u @ qd[:3])[:, None] + st.l[:, None] * st.hessian_dot(qd[:3])
    else:
        rows = np.broadcast_to(qd[:3], (n, 3))
    for i in range(n):
        out[i, 3 * i:3 * i + 3] = -2.0 * rows[i]
    out[np.arange(n), 3 * n + np.arange(n)] = -2.0 * robot.winch_radius * qd[3:]
    return _torque_columns(robot, out)


def accel_g(robot: Robot, form: Formulation, q: np.ndarray) -> np.ndarray:
    """∂q̈/∂g (s × 4n) in the approximation of :func:`cdpr_cli.core.estimators.ekf.constraint_stiffness`: the
    stabilisation's pull with Φ_q replaced by Φ_g — penalty (eq 10) −M̄⁻¹ αω² Φ_qᵀΦ_g, Udwadia–Kalaba
    (eq 18) and UKP −φ² M^{−½} B⁺ Φ_g."""
    Pq = phi_q(robot, q)
    Pg = phi_g(robot, q)[:, :4 * robot.n]
    w = 1.0 / np.sqrt(robot.mass_diag)
    Bp = form.gen_inverse(Pq * w)  # the penalty's W: −M̄⁻¹ αω² Φ_qᵀΦ_g = −ω² M^{−½} W Φ_g (formulations.Penalty)
    k = form.stiffness()
    out = -k * (w[:, None] * (Bp @ Pg))
    return np.hstack([out, accel_tau(robot, Pq, w, Bp)]) if robot.has_ripple else out


def accel_tau(robot: Robot, Pq: np.ndarray, w: np.ndarray, Bp: np.ndarray) -> np.ndarray:
    """∂q̈/∂τ (s × n) of a torque bias on each motor: q̈ is linear in f, ∂q̈/∂f = M^{−½} (I − W B) M^{−½} with
    B = Φ_q M^{−½} and W as :func:`accel_g` (penalty: M̄⁻¹ = M^{−½}(I + αBᵀB)⁻¹M^{−½} = M^{−½}(I − W B)M^{−½}; UK/UKP
    the null-space projector I − B⁺B of eq 18), on the θ rows of f; Φ_q's θ block is diagonal."""
    n = robot.n
    wt = w[3:]
    e = np.zeros((3 + n, n))
    e[3 + np.arange(n), np.arange(n)] = 1.0
    return w[:, None] * (e - Bp * (np.diag(Pq[:, 3:]) * wt)) * wt


def initial_sensitivity(robot: Robot, x0: np.ndarray, sensors: tuple[int, ...]) -> np.ndarray:
    """D at the initial state (2s × 4n; a row more per disturbance torque, which starts unaffected): an unobserved
    motor's θ_i = (|p0 − a_i| − l0_i)/r_i from inverse kinematics with the stated g errs by −(u_iᵀ δa_i + δl0_i)/r_i;
    measured angles and p0 start at 0."""
    n, s = robot.n, robot.s
    D = np.zeros((x0.size, 4 * n + (n if robot.has_ripple else 0)))  # a torque bias starts with no effect
    if robot.pulleys is not None:
        u = cable_geometry(robot, x0[s:s + 3])[1]
    else:
        d = x0[s:s + 3] - robot.exit_points
        u = d / np.linalg.norm(d, axis=1)[:, None]
    for i in range(n):
        if i in sensors:
            continue
        D[s + 3 + i, 3 * i:3 * i + 3] = -u[i] / robot.winch_radius[i]
        D[s + 3 + i, 3 * n + i] = -1.0 / robot.winch_radius[i]
    return D


def predict_sensitivity(D: np.ndarray, A: np.ndarray, dt: float, qdd_g: np.ndarray) -> np.ndarray:
    """D ← A D + ∂f/∂g over one (sub)step, ∂f/∂g = [Δt ∂q̈/∂g; 0].

    Parameters
    ----------
    D : sensitivity of the posterior (2s × 4n).
    A : the (sub)step's transition Jacobian with the constraint stiffness (2s × 2s).
    dt : (sub)step length (s).
    qdd_g : :func:`accel_g` at the (sub)step's start (s × 4n).
    """
    out = A @ D
    out[:qdd_g.shape[0]] += dt * qdd_g
    return out


def correct_sensitivity(D: np.ndarray, K: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """D ← (I − K H) D for a correction whose H selects the state entries ``idx`` (∂h/∂g = 0).

    Parameters
    ----------
    D : sensitivity of the prediction (2s × 4n).
    K : the correction's gain (2s × m).
    idx : the state entries the m measurements read.
    """
    return D - K @ D[idx]


def constrain_sensitivity(D: np.ndarray, K: np.ndarray, H: np.ndarray, h_g: np.ndarray) -> np.ndarray:
    """D ← (I − K H_c) D − K ∂h_c/∂g for the constraint pseudo-measurement h_c = [Φ; Φ_q q̇] = 0.

    Parameters
    ----------
    D : sensitivity before the constraint update (2s × 4n).
    K : its gain (2s × 2n); H : its Jacobian H_c (2n × 2s), both at the state before the update.
    h_g : [Φ_g; ∂(Φ_q q̇)/∂g] at that state (2n × 4n).
    """
    return D - K @ (H @ D + h_g)


def consider_cov(D: np.ndarray, sigma_g: np.ndarray) -> np.ndarray:
    """The consider part of the covariance, D Σ_g Dᵀ (Σ_g = diag(σ_g²))."""
    Ds = D * sigma_g
    return Ds @ Ds.T
