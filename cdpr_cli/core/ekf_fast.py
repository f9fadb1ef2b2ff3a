"""Compiled whole-loop EKF: :func:`run_filter_fast`, the numpy reference :func:`cdpr_cli.core.ekf.run_filter`
step for step, about two orders of magnitude faster.

Same inputs, same :class:`~cdpr_cli.core.ekf.FilterConfig` (EKF-P / EKF-UK / EKF-UKP with their
parameters, ``jacobian`` paper|exact, Coulomb compensation, open loop, masked NaN angles, gaps
sub-stepped, Joseph form), same :class:`~cdpr_cli.core.ekf.EstimateResult` and the same exceptions:
:class:`~cdpr_cli.core.ekf.BaumgarteUnstable` from the same :func:`~cdpr_cli.core.ekf.check_stability`
before any compiled code runs, :class:`~cdpr_cli.core.ekf.FilterDivergence` with the time of the step
where the compiled loop stopped. The estimates agree with the reference to round-off (a test holds
them to 1e-8); the algorithms are the reference's (LU solves, SVD-based B⁺ and N = (BᵀB + VVᵀ)⁻¹),
written as allocation-free loops that exploit the structure: M diagonal, A_d = [[I + ΔtA_vv, 0],
[ΔtI, I]] applied by blocks, H a selector (see :mod:`cdpr_cli.core._ekf_fast_kernels`).

The log is processed in chunks (``chunk`` samples per compiled call, x and P carried between calls)
so ``progress(k)`` is called between chunks. Per-step prediction and correction times (paper Fig 8)
are measured inside the compiled loop with ``clock_gettime(CLOCK_MONOTONIC)`` (QueryPerformanceCounter
on Windows), the clock behind :func:`time.perf_counter` that the reference uses.

numba is needed only when the function runs: importing this module never imports it, and
:func:`available` tells whether it can be used.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from types import ModuleType

import numpy as np

from cdpr_cli.core.ekf import EstimateResult, FilterConfig, FilterDivergence, check_stability
from cdpr_cli.core.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.robot import Robot

CHUNK = 10_000  # samples per compiled call (between two progress reports)
_DIVERGED = {
    1: "state or covariance is no longer finite",
    2: "covariance lost positive definiteness (negative variance)",
    3: "end-effector estimate left the robot's workspace by more than 100 m",
}


def available() -> bool:
    """True when numba is installed (the compiled filter can run)."""
    return importlib.util.find_spec("numba") is not None


def supports(cfg: FilterConfig) -> bool:
    """True for the formulations the compiled loop implements (penalty, UK, UKP — not the projection model)."""
    return type(cfg.formulation) in (Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri)


def kernels() -> ModuleType:
    """The numba kernels module (compiled on first use, then loaded from numba's cache)."""
    try:
        from cdpr_cli.core import _ekf_fast_kernels
    except ImportError as exc:
        if exc.name not in ("numba", "llvmlite"):
            raise
        raise ImportError(
            "the compiled EKF (cdpr_cli.core.ekf_fast) needs numba: pip install numba "
            "(or use the numpy filter cdpr_cli.core.ekf.run_filter)"
        ) from None
    return _ekf_fast_kernels


def _form_params(cfg: FilterConfig) -> tuple[int, float, float, float]:
    """(kind, c1, c2, c3) with the coefficients computed exactly as the formulations compute them."""
    f = cfg.formulation
    if type(f) is Penalty:
        return 0, float(f.alpha), float(2.0 * f.xi * f.omega), float(f.alpha * f.omega**2)
    if type(f) in (UdwadiaKalaba, UdwadiaKalabaPhohomsiri):
        return (2 if type(f) is UdwadiaKalabaPhohomsiri else 1), float(2.0 * f.chi), float(f.phi**2), 0.0
    raise ValueError(f"the compiled filter has no formulation {f.name!r} (penalty, uk, ukp); use ekf.run_filter")


def _f64(a: np.ndarray) -> np.ndarray:
    """A private, writable, C-contiguous float64 copy (one compiled signature whatever the caller passes)."""
    return np.array(a, dtype=np.float64, order="C", copy=True)


def _model(robot: Robot) -> tuple:
    """The robot as the kernels take it: (a, r, l0, diag M, M^{-½}, c, m, g, Coulomb levels)."""
    return (_f64(robot.exit_points), _f64(robot.winch_radius), _f64(robot.l0), _f64(robot.mass_diag),
            _f64(1.0 / np.sqrt(robot.mass_diag)), _f64(robot.viscous_friction), float(robot.mass),
            float(robot.gravity), _f64(robot.coulomb_friction))


def run_filter_fast(
    robot: Robot,
    t: np.ndarray,
    theta_meas: np.ndarray,
    effort: np.ndarray,
    effort_kind: str,
    x0: np.ndarray,
    cfg: FilterConfig,
    progress: Callable[[int], None] | None = None,
    *,
    chunk: int = CHUNK,
    timed: bool = True,
) -> EstimateResult:
    """:func:`cdpr_cli.core.ekf.run_filter` (same arguments, result and exceptions), compiled.

    ``chunk`` is the number of samples per compiled call (progress is reported after each);
    ``timed=False`` skips the per-step clock reads (``predict_s``/``correct_s`` stay NaN), which the
    benchmark uses to measure the clock's overhead.
    """
    form = _form_params(cfg)
    t = np.asarray(t, dtype=float)
    N = t.shape[0]
    n, s = robot.n, robot.s
    ns = 2 * s
    dts = np.diff(t)
    if N >= 2:
        if not np.all(dts > 0):
            k = int(np.argmax(~(dts > 0))) + 1
            raise ValueError(f"sample times are not strictly increasing at sample {k} (t={t[k]:.6g} s)")
        dt_nominal = float(np.median(dts))
        is_gap = dts > cfg.gap_factor * dt_nominal
        check_stability(cfg.formulation, float(np.max(np.where(is_gap, dt_nominal, dts))))
    else:
        dt_nominal = 0.0
        is_gap = np.zeros(0, dtype=bool)
    K = kernels()
    nsub = np.where(is_gap, np.ceil(dts / dt_nominal) if N >= 2 else 1.0, 1.0).astype(np.int64)
    hsub = dts / nsub  # the reference's dt / substeps
    effort = np.asarray(effort, dtype=float)
    tau_in = _f64(robot.torque_constant * effort if effort_kind == "current" else effort)
    mdl = _model(robot)
    opts = (cfg.jacobian == "exact", cfg.friction_comp == "coulomb", float(cfg.friction_eps), bool(cfg.open_loop),
            int(K.CLOCK_ID), bool(timed))
    obs = np.array(cfg.sensors, dtype=np.int64).reshape(-1)
    Qd = _f64(cfg.tuning.q.diag(n))
    theta = _f64(theta_meas)
    centre = _f64(robot.exit_points.mean(axis=0))

    X = np.empty((N, ns))
    SIG = np.empty((N, ns))
    TEN = np.full((N, n), np.nan)
    NIS = np.full(N, np.nan)
    NOBS = np.zeros(N, dtype=np.int64)
    TP = np.full(N, np.nan)
    TC = np.full(N, np.nan)
    GAPS = np.zeros(N, dtype=bool)
    x = np.array(x0, dtype=float)
    P = np.diag(cfg.tuning.p0.diag(n))
    X[0] = x
    SIG[0] = np.sqrt(np.diag(P))

    k0 = 1
    while True:
        k1 = min(N, k0 + max(1, int(chunk)))
        status, k = K.run_chunk(k0, k1, dt_nominal, is_gap, nsub, hsub, tau_in, theta, obs, mdl, form, opts, Qd,
                                float(cfg.tuning.r), centre, x, P, X, SIG, TEN, NIS, NOBS, TP, TC, GAPS)
        if status:
            raise FilterDivergence(_DIVERGED[status], float(t[k]))
        if progress is not None and k1 > k0:
            progress(k1 - k0)
        if k1 >= N:
            break
        k0 = k1
    TP[1:] *= K.TICK_S
    TC[1:] *= K.TICK_S
    return EstimateResult(t=t, x=X, sigma=SIG, tension=TEN, nis=NIS, n_obs=NOBS.astype(int), predict_s=TP,
                          correct_s=TC, gaps=GAPS, n=n, meta={"engine": "numba", "clock": K.CLOCK_NAME})
