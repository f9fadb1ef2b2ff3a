"""The unscented time update on a rigid platform's redundant coordinates (issue 25 item 2), numpy.

The point-mass UKF's (:mod:`cdpr_cli.core.estimators.ukf`) on the rigid filter of
:mod:`cdpr_cli.core.estimators.rigid_ekf`: the scaled sigma points of (x, P) on the whole redundant state x = [q̇; q]
(the Euler parameters included, as the EKF's P is on x) are pushed through the same forward Euler step
(:func:`cdpr_cli.core.estimators.rigid_ekf.transition`, eq 33) in one batched evaluation of the dynamics, so the
prediction keeps the curvature of the constraints' stabilisation and of the turning platform that the EKF's Jacobian
drops. The torque noise enters as the EKF's, Q = Γ Σ_τ Γᵀ with Γ = ∂x_{k+1}/∂τ at the mean (the dynamics are affine
in the forces: one unit difference a motor, in the same batch). The measurement selects the motors' angles, so its
unscented update is the Kalman update exactly and :func:`cdpr_cli.core.estimators.rigid_ekf.run` corrects as for the
EKF; the prediction's cross-covariance Cov(x⁻, x) gives the unscented RTS smoother's gain (Särkkä, *IEEE TAC* 53(3),
2008, eq 15) through :func:`cdpr_cli.core.estimators.ekf.rts_step`.
"""

from __future__ import annotations

import numpy as np

from cdpr_cli.core.estimators import ekf, ukf
from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.mechanics import rigid as rg


def propagate(robot: rg.RigidRobot, form, X: np.ndarray, tau: np.ndarray, dt: float  # noqa: ANN001 - a Formulation
              ) -> tuple[np.ndarray, np.ndarray]:
    """The mechanical step x_{k+1} = [q̇; q]_{k+1} of every state X (m, 2s), or (m, 2s + n) whose motors get τ + d,
    under held torques ``tau``, and Γ = ∂x_{k+1}/∂τ (2s × n) at X[0] (= [Δt ∂q̈/∂τ; 0], exact: q̈ is affine in the
    forces), from one batched evaluation of the dynamics at X and at X[0] under f + e_i for every motor i."""
    s, n, m = robot.s, robot.n, X.shape[0]
    qd, q, f = rekf._forces(robot, np.concatenate([X, np.repeat(X[:1], n, axis=0)]), tau)
    i = np.arange(n)
    f[m + i, s - n + i] += 1.0
    qdd = rg.dynamics(form, robot, q, qd, f).qdd
    G = np.zeros((2 * s, n))
    G[:s] = (dt * (qdd[m:] - qdd[0])).T
    return np.concatenate([qd[:m] + dt * qdd[:m], q[:m] + dt * qd[:m]], axis=-1), G


def predict(robot: rg.RigidRobot, form, x: np.ndarray, P: np.ndarray, tau: np.ndarray, dt: float,  # noqa: ANN001
            torque_cov: np.ndarray, dist: ekf.Disturbance | None = None,
            points: ukf.SigmaPoints = ukf.SIGMA_POINTS) -> ekf.Prediction:
    """The unscented prediction over one sample step (the EKF's :func:`cdpr_cli.core.estimators.rigid_ekf.predict`
    with the sigma points for A P Aᵀ): x⁻, P⁻ = P_y + Γ Σ_τ Γᵀ and the cross-covariance Cov(x⁻, x)
    (:func:`cdpr_cli.core.estimators.ukf.unscented_transform`). With a disturbance ``dist`` the sigma points span
    x = [q̇; q; d]: each moves under τ + its d, its d decays by φ, and Q gains σ²(1 − φ²) on d."""
    X = points.points(x, P)
    Y, G = propagate(robot, form, X, tau, dt)
    Q = G @ torque_cov @ G.T
    if dist is not None:
        m, n = 2 * robot.s, robot.n
        Y = np.concatenate([Y, dist.decay(dt) * X[:, m:]], axis=1)
        Q = np.block([[Q, np.zeros((m, n))], [np.zeros((n, m)), np.diag(dist.q_diag(dt))]])
    y, Py, C = ukf.unscented_transform(Y, X, x, points)
    return ekf.Prediction(y, Py + Q, None, C)
