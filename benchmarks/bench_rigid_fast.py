"""The rigid-platform EKF's step, compiled, beside filterpy's ExtendedKalmanFilter on the same model, in one run.

    PYTHONPATH=$PWD OPENBLAS_NUM_THREADS=1 python benchmarks/bench_rigid_fast.py [--case spatial:uk] [--repeat 3]

On one of rigid_cases.py's logs (default: the 8-cable spatial frame, EKF-UK, 1024-line encoders at 500 Hz, every
motor measured), CPU µs a step (process_time, the best of ``--repeat``) of the forward pass:

* filterpy: ``filterpy.kalman.ExtendedKalmanFilter`` with cdpr's numpy model through its hooks, as
  benchmarks/_filterpy_model.py drives it for the point mass: ``predict_x`` applies
  :func:`rigid_ekf.linearised_step`'s x_{k+1}, ``F`` its A, ``Q`` = Γ Σ_τ Γᵀ; ``update`` with H the selector of the
  angles (filterpy's Joseph form, S⁻¹ by ``inv``);
* the numpy engine (:func:`rigid_ekf.run`);
* the compiled engine (:func:`rigid_fast.run`), after one run that builds or loads its kernels.

and the ratios, with how far filterpy's and the compiled engine's posteriors are from the numpy engine's (the largest
difference over each component's largest value). ``--samples`` caps the samples filterpy and numpy run (the
compiled engine runs them all).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rigid_cases  # noqa: E402
from bench_rigid import best, cpu_name, rel  # noqa: E402

from cdpr_cli.core.estimators import rigid_ekf as rekf  # noqa: E402
from cdpr_cli.core.estimators import rigid_fast  # noqa: E402


class RigidFilterpy(ExtendedKalmanFilter):
    """ExtendedKalmanFilter whose propagation and Jacobian are cdpr's rigid model (set by :meth:`step`)."""

    def __init__(self, robot, form, tuning: rekf.RigidTuning, x0: np.ndarray, P0: np.ndarray) -> None:  # noqa: ANN001
        s, n = robot.s, robot.n
        self.idx = 2 * s - n + np.arange(n)
        super().__init__(dim_x=2 * s, dim_z=n)
        self.robot, self.form = robot, form
        self.x, self.P = np.array(x0, float), np.array(P0, float)
        self.R = np.diag(np.asarray(tuning.angle_var, float))
        self.St = np.diag(np.asarray(tuning.torque_sigma, float) ** 2)
        self._H = np.zeros((n, 2 * s))
        self._H[np.arange(n), self.idx] = 1.0
        self._x_next = self.x

    def predict_x(self, u=0) -> None:  # noqa: ANN001 - filterpy's signature
        self.x = self._x_next

    def HJacobian(self, x: np.ndarray) -> np.ndarray:  # noqa: N802 (filterpy's name)
        return self._H

    def Hx(self, x: np.ndarray) -> np.ndarray:  # noqa: N802
        return x[self.idx]

    def step(self, tau: np.ndarray, dt: float, z: np.ndarray) -> None:
        """One step k−1 → k: our x_{k+1}, A and Γ (numpy), filterpy's predict and update."""
        x1, A, G = rekf.linearised_step(self.robot, self.form, self.x, tau, dt)
        self.F, self.Q, self._x_next = A, G @ self.St @ G.T, x1
        self.predict()
        self.update(z, self.HJacobian, self.Hx)


def run_filterpy(robot, form, tuning, t, theta, tau, x0, P0) -> np.ndarray:  # noqa: ANN001
    """The posteriors (N, 2s) of filterpy's EKF over the log (every angle present)."""
    f = RigidFilterpy(robot, form, tuning, x0, P0)
    X = np.empty((t.size, 2 * robot.s))
    X[0] = f.x
    for k in range(1, t.size):
        f.step(tau[k - 1], float(t[k] - t[k - 1]), theta[k])
        X[k] = f.x
    return X


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="spatial:uk", help="kind:formulation as rigid_cases.py")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--samples", type=int, default=400, help="samples filterpy and the numpy engine run")
    args = ap.parse_args()
    kind, form_name = args.case.split(":")
    robot, sim, form, tuning, x0, P0, _ = rigid_cases.setup(kind, form_name)
    N = sim.t.size
    M = min(N, args.samples)
    sensors = tuple(range(robot.n))
    if not np.isfinite(sim.theta_measured).all():
        raise SystemExit("the log has missing angles, which this filterpy driver does not mask")
    print(f"bench_rigid_fast {args.case}: s = {robot.s}, state {2 * robot.s}, {N} samples at {rigid_cases.RATE:g} Hz; "
          f"{cpu_name()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")

    def compiled(n: int):
        return rigid_fast.run(robot, form, tuning, sim.t[:n], sim.theta_measured[:n], sim.torque[:n], sensors, x0,
                              P0)

    compiled(3)  # builds or loads the kernels
    t_fast, fast = best(lambda: compiled(N), args.repeat)
    t_np, ref = best(lambda: rekf.run(robot, form, tuning, sim.t[:M], sim.theta_measured[:M], sim.torque[:M],
                                      sensors, x0, P0), args.repeat)
    t_fp, Xfp = best(lambda: run_filterpy(robot, form, tuning, sim.t[:M], sim.theta_measured[:M], sim.torque[:M],
                                          x0, P0), args.repeat)
    us = {"filterpy": t_fp / (M - 1) * 1e6, "numpy": t_np / (M - 1) * 1e6, "compiled": t_fast / (N - 1) * 1e6}
    print(f"  CPU µs a step: filterpy EKF {us['filterpy']:.0f} ({M} samples), numpy engine {us['numpy']:.0f} "
          f"({M}), compiled {us['compiled']:.1f} ({N})")
    print(f"  compiled / filterpy: {us['filterpy'] / us['compiled']:.1f}x faster; / numpy engine: "
          f"{us['numpy'] / us['compiled']:.1f}x")
    print(f"  posteriors against the numpy engine's (first {M} samples): filterpy {rel(Xfp, ref.x):.1e}, compiled "
          f"x {rel(fast.x[:M], ref.x):.1e}, P {rel(fast.P[:M], ref.P):.1e} of each component's largest")


if __name__ == "__main__":
    main()
