"""The unscented time update (Julier & Uhlmann, *Proc. IEEE* 92(3), 2004) of cdpr's filters.

The state's scaled sigma points (Wan & van der Merwe 2000; filterpy's ``MerweScaledSigmaPoints``, the same
points and weights) are pushed through the formulation's discrete transition
(:func:`cdpr_cli.core.estimators.ekf.transition`,
eq 33), so the prediction carries the model's curvature that eq 35's Jacobian drops. The measurement is a
selector of the state (ERRATA 9): its unscented update is the Kalman update exactly, so the UKF corrects, and
applies the constraints, as the EKF does (:func:`cdpr_cli.core.estimators.ekf.correct`,
:func:`~cdpr_cli.core.estimators.ekf.constrain`).
The prediction also returns the cross-covariance Cov(x_k+1|k, x_k|k), from which the unscented RTS smoother
(Särkkä, *IEEE TAC* 53(3), 2008, eq 15) takes its gain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_cli.core.estimators.ekf import FilterConfig, Prediction, Tuning, transition
from cdpr_cli.core.mechanics.robot import Robot


@dataclass(frozen=True)
class SigmaPoints:
    """Scaled symmetric sigma points: 2L + 1 of them for an L-dimensional state.

    λ = α²(L + κ) − L; χ_0 = x, χ_±i = x ± [√((L + λ) P)]_i (the columns of the lower Cholesky factor);
    W_m,0 = λ/(L + λ), W_c,0 = W_m,0 + 1 − α² + β, W_i = 1/(2(L + λ)) (β = 2 is optimal for a Gaussian).
    """

    # α = 1, κ = 0: λ = 0, every weight ≥ 0 (W_m,0 = 0, W_c,0 = 2), points at ±√L σ. A small α's weights sum
    # ±1/α² and amplify the transition's round-off by as much (EKF-UKP's solves: 1e-12 → 1e-6 at α = 1e-3)
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0

    def _lambda(self, L: int) -> float:
        return self.alpha**2 * (L + self.kappa) - L

    def weights(self, L: int) -> tuple[np.ndarray, np.ndarray]:
        """(W_m, W_c), each (2L + 1,)."""
        lam = self._lambda(L)
        wm = np.full(2 * L + 1, 0.5 / (L + lam))
        wc = wm.copy()
        wm[0] = lam / (L + lam)
        wc[0] = wm[0] + 1.0 - self.alpha**2 + self.beta
        return wm, wc

    def points(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        """The sigma points of (x, P), (2L + 1, L)."""
        L = x.size
        S = matrix_sqrt((L + self._lambda(L)) * P)
        return np.vstack([x, x + S.T, x - S.T])


def matrix_sqrt(P: np.ndarray) -> np.ndarray:
    """A square root S with S Sᵀ = P: the lower Cholesky factor, or, where P is only semi-definite (the
    constraint pseudo-measurements leave no variance across the manifold), V √max(D, 0) of its eigenpairs."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        d, V = np.linalg.eigh(0.5 * (P + P.T))
        return V * np.sqrt(np.maximum(d, 0.0))


SIGMA_POINTS = SigmaPoints()
MAX_SPREAD = 0.1  # the largest sigma-point spread in cable length, as a fraction of the shortest cable


def cable_spread(robot: Robot, tuning: Tuning, points: SigmaPoints = SIGMA_POINTS) -> float:
    """How far (m of cable length) the sigma points of P0, or of one step's Q, reach from their mean: √(L + λ)
    times the largest σ of a position or of a cable's θ (× its winch radius)."""
    L = 2 * robot.s
    width = np.sqrt(L + points._lambda(L))
    n = robot.n
    worst = 0.0
    for block in (tuning.p0, tuning.q):
        d = block.diag(n)
        worst = max(worst, float(np.sqrt(d[robot.s:robot.s + 3].max())),
                    float(np.max(np.sqrt(d[robot.s + 3:]) * robot.winch_radius)))
    return float(width * worst)


def unscented_transform(Y: np.ndarray, X: np.ndarray, x: np.ndarray, points: SigmaPoints):  # noqa: ANN201
    """Mean, covariance and cross-covariance Cov(y, x) of the transformed points ``Y`` of the points ``X`` of x.

    ȳ = Σ W_m,i Y_i, P_y = Σ W_c,i (Y_i − ȳ)(Y_i − ȳ)ᵀ, C = Σ W_c,i (Y_i − ȳ)(X_i − x)ᵀ; the mean as
    Y_0 + Σ_{i>0} W_m,i (Y_i − Y_0) (Σ W_m = 1), which a small α's W_m,0 ≈ −1/α² does not cancel away.
    """
    wm, wc = points.weights(x.size)
    y = Y[0] + wm[1:] @ (Y[1:] - Y[0])
    dY = Y - y
    Py = (dY.T * wc) @ dY
    C = (dY.T * wc) @ (X - x)
    return y, 0.5 * (Py + Py.T), C


def predict(robot: Robot, cfg: FilterConfig, x: np.ndarray, P: np.ndarray, tau: np.ndarray, dt: float,
            substeps: int = 1, points: SigmaPoints = SIGMA_POINTS) -> Prediction:
    """The unscented prediction over one sample step of ``substeps`` × ``dt``, input held (the EKF's
    :func:`cdpr_cli.core.estimators.ekf.predict` with the sigma points for eq 37's A P Aᵀ).

    P⁻ = P_y + Q per sub-step; across a gap the points are carried through every sub-step and the sub-steps'
    Q added once each, so the cross-covariance spans the whole step.

    Parameters
    ----------
    robot, cfg : the filter's model and configuration.
    x, P : posterior of the previous sample.
    tau : motor torques held over the step.
    dt : sub-step length (s).
    substeps : number of sub-steps.
    points : the sigma points' scaling.
    """
    X = points.points(x, P)
    Y = X
    for _ in range(substeps):
        Y = np.stack([transition(robot, cfg.formulation, xi, tau, dt, cfg.disturbance)[0] for xi in Y])
    y, Py, C = unscented_transform(Y, X, x, points)
    return Prediction(y, Py + substeps * np.diag(cfg.tuning.q_diag(robot.n, dt)), None, C)
