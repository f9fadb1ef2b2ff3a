"""filterpy's ExtendedKalmanFilter and UnscentedKalmanFilter driven with cdpr's model: the third column of
bench_ekf's table and the reference of bench_ukf's.

filterpy does the generic dense EKF algebra (F P Fᵀ + Q, S⁻¹ by ``linalg.inv``, Joseph update); cdpr
supplies the model through filterpy's hooks: :meth:`CdprEKF.predict_x` applies our discrete
transition (eqs 33–34) and ``F`` is our A_d (eq 35, or the exact central-difference Jacobian), both
from :mod:`cdpr_cli.core.estimators.ekf`'s numpy functions; H is the selector of the observed motor angles (Hx,
HJacobian). Every angle present, no gaps (the benchmark's logs have neither).
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from cdpr_cli.core.estimators.ekf import (
    EstimateResult,
    FilterConfig,
    _tension,
    input_torques,
    transition,
    transition_jacobian,
)
from cdpr_cli.core.mechanics.robot import Robot


class CdprEKF(ExtendedKalmanFilter):
    """ExtendedKalmanFilter whose state propagation is cdpr's transition (set by :meth:`step`)."""

    def __init__(self, robot: Robot, cfg: FilterConfig, x0: np.ndarray) -> None:
        n, s = robot.n, robot.s
        idx = s + 3 + np.asarray(cfg.sensors, dtype=int)
        super().__init__(dim_x=2 * s, dim_z=idx.size)
        self.robot, self.cfg, self.idx = robot, cfg, idx
        self.x = np.array(x0, dtype=float)
        self.P = np.diag(cfg.tuning.p0.diag(n))
        self.Q = np.diag(cfg.tuning.q.diag(n))
        self.R = cfg.tuning.r * np.eye(idx.size)
        self._H = np.zeros((idx.size, 2 * s))
        self._H[np.arange(idx.size), idx] = 1.0
        self._x_next = self.x

    def predict_x(self, u=0) -> None:
        self.x = self._x_next

    def HJacobian(self, x: np.ndarray) -> np.ndarray:  # noqa: N802 (filterpy's name)
        return self._H

    def Hx(self, x: np.ndarray) -> np.ndarray:  # noqa: N802
        return x[self.idx]

    def step(self, tau: np.ndarray, dt: float, z: np.ndarray | None) -> None:
        """One EKF step k−1 → k: F = A_d and the transition at the posterior, filterpy predict (+ update)."""
        x_new, dyn = transition(self.robot, self.cfg.formulation, self.x, tau, dt)
        self.F = transition_jacobian(self.robot, self.cfg.formulation, self.x, tau, dt, dyn.A_vv, self.cfg.jacobian)
        self._x_next = x_new
        self.predict(u=tau)
        if z is not None:
            self.update(z, self.HJacobian, self.Hx)


def run_filterpy(
    robot: Robot, t: np.ndarray, theta_meas: np.ndarray, effort: np.ndarray, effort_kind: str, x0: np.ndarray,
    cfg: FilterConfig,
) -> EstimateResult:
    """The cdpr EKF run through filterpy (the same ZOH inputs and posteriors as ``ekf.run_filter``).

    Only for logs without missing angles or gaps (the reference masks the one and sub-steps the other, which
    this driver does not): such a log is refused rather than estimated differently. NIS and per-step times
    are not recorded (NaN).
    """
    N = t.shape[0]
    n, s = robot.n, robot.s
    obs, dts = np.asarray(cfg.sensors, dtype=int), np.diff(t)
    _check_log(t, theta_meas, cfg)
    ekf = CdprEKF(robot, cfg, x0)
    X = np.empty((N, 2 * s))
    SIG = np.empty((N, 2 * s))
    TEN = np.full((N, n), np.nan)
    X[0], SIG[0] = ekf.x, np.sqrt(np.diag(ekf.P))
    for k in range(1, N):
        tau = input_torques(robot, effort[k - 1], effort_kind, ekf.x[3:s], cfg, ekf.x[s + 3:])
        TEN[k - 1] = _tension(robot, ekf.x, tau)
        ekf.step(tau, float(dts[k - 1]), None if cfg.open_loop else theta_meas[k, obs])
        X[k], SIG[k] = ekf.x, np.sqrt(np.diag(ekf.P))
    tau_last = input_torques(robot, effort[N - 1], effort_kind, ekf.x[3:s], cfg, ekf.x[s + 3:])
    TEN[N - 1] = _tension(robot, ekf.x, tau_last)
    nan = np.full(N, np.nan)
    return EstimateResult(t=t, x=X, sigma=SIG, tension=TEN, nis=nan, n_obs=np.zeros(N, dtype=int), predict_s=nan,
                          correct_s=nan, gaps=np.zeros(N, dtype=bool), n=n, meta={"engine": "filterpy"})


def _check_log(t: np.ndarray, theta_meas: np.ndarray, cfg: FilterConfig) -> None:
    """Refuse what these drivers do not do as cdpr does: masked angles and sub-stepped gaps."""
    obs = np.asarray(cfg.sensors, dtype=int)
    dts = np.diff(t)
    if not np.all(np.isfinite(theta_meas[:, obs])):
        raise ValueError("the log has missing angles (NaN), which this driver does not mask")
    if t.shape[0] >= 2 and not (np.all(dts > 0) and np.all(dts <= cfg.gap_factor * np.median(dts))):
        raise ValueError("the log has a gap or non-increasing times, which this driver does not handle")


def _check_plain(t: np.ndarray, theta_meas: np.ndarray, cfg: FilterConfig) -> None:
    _check_log(t, theta_meas, cfg)
    if cfg.tuning.constraints is not None or cfg.tuning.quant_step is not None:
        raise ValueError("a tuning with constraint pseudo-measurements or quantised readings is cdpr's own update")


def run_filterpy_ukf(
    robot: Robot, t: np.ndarray, theta_meas: np.ndarray, effort: np.ndarray, effort_kind: str, x0: np.ndarray,
    cfg: FilterConfig, alpha: float, beta: float, kappa: float,
) -> np.ndarray:
    """The posterior states (N, 2s) of filterpy's UnscentedKalmanFilter with cdpr's transition as ``fx``, the
    angle selector as ``hx`` and the same scaled sigma points; for a plain tuning (no constraints, white R)."""
    _check_plain(t, theta_meas, cfg)
    n, s = robot.n, robot.s
    obs = np.asarray(cfg.sensors, dtype=int)
    idx = s + 3 + obs

    def fx(x: np.ndarray, dt: float, tau: np.ndarray) -> np.ndarray:
        return transition(robot, cfg.formulation, x, tau, dt)[0]

    ukf = UnscentedKalmanFilter(dim_x=2 * s, dim_z=idx.size, dt=1e-3, hx=lambda x: x[idx], fx=fx,
                                points=MerweScaledSigmaPoints(2 * s, alpha=alpha, beta=beta, kappa=kappa))
    ukf.x, ukf.P = np.array(x0, dtype=float), np.diag(cfg.tuning.p0.diag(n))
    ukf.Q, ukf.R = np.diag(cfg.tuning.q.diag(n)), np.diag(cfg.tuning.r_diag(n)[obs])
    X = np.empty((t.shape[0], 2 * s))
    X[0] = ukf.x
    for k in range(1, t.shape[0]):
        tau = input_torques(robot, effort[k - 1], effort_kind, ukf.x[3:s], cfg, ukf.x[s + 3:])
        ukf.predict(dt=float(t[k] - t[k - 1]), tau=tau)
        if not cfg.open_loop:
            ukf.update(theta_meas[k, obs])
        X[k] = ukf.x
    return X
