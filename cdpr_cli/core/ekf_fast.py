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
from collections.abc import Callable, Iterator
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


def _c64(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float64 array, without a copy when it already is one (the kernels only read it)."""
    return np.ascontiguousarray(a, dtype=np.float64)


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
    N = np.shape(t)[0]
    n, ns = robot.n, 2 * robot.s
    full = EstimateResult(t=np.asarray(t, dtype=float), x=np.empty((N, ns)), sigma=np.empty((N, ns)),
                          tension=np.empty((N, n)), nis=np.empty(N), n_obs=np.empty(N, dtype=int),
                          predict_s=np.empty(N), correct_s=np.empty(N), gaps=np.empty(N, dtype=bool), n=n)
    for start, part in iter_filter_fast(robot, t, theta_meas, effort, effort_kind, x0, cfg, chunk=chunk,
                                        timed=timed):
        full.meta.update(part.meta)
        end = start + part.t.shape[0]
        for name in ("x", "sigma", "tension", "nis", "n_obs", "predict_s", "correct_s", "gaps"):
            getattr(full, name)[start:end] = getattr(part, name)
        if progress is not None and end > start:
            progress(end - start)
    return full


def iter_filter_fast(
    robot: Robot,
    t: np.ndarray,
    theta_meas: np.ndarray,
    effort: np.ndarray,
    effort_kind: str,
    x0: np.ndarray,
    cfg: FilterConfig,
    *,
    chunk: int = CHUNK,
    timed: bool = True,
) -> Iterator[tuple[int, EstimateResult]]:
    """The compiled filter as a stream: ``(start, part)`` pairs, ``part`` the :class:`EstimateResult` of
    samples ``start …`` in fresh arrays (the caller may keep them), the parts in order and covering
    the log once. x and P are carried from one compiled call to the next, so the estimates are the
    same bits whatever ``chunk`` is; an hour-long log needs the outputs of one chunk at a time.

    A sample's tension is computed with the next step (its input is the one held over that step), so
    each part ends one sample before the samples filtered so far, except the last.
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
    tau_in = _c64(effort)  # scaled to torques in the kernel: no converted copy of an hour-long log
    kt = _f64(robot.torque_constant if effort_kind == "current" else np.ones(n))
    mdl = (*_model(robot), kt)
    opts = (cfg.jacobian == "exact", cfg.friction_comp == "coulomb", float(cfg.friction_eps), bool(cfg.open_loop),
            int(K.CLOCK_ID), bool(timed))
    obs = np.array(cfg.sensors, dtype=np.int64).reshape(-1)
    Qd = _f64(cfg.tuning.q.diag(n))
    theta = _c64(theta_meas)
    centre = _f64(robot.exit_points.mean(axis=0))
    meta = {"engine": "numba", "clock": K.CLOCK_NAME}

    x = np.array(x0, dtype=float)
    P = np.diag(cfg.tuning.p0.diag(n))
    # sample 0 is the prior: no step before it (no NIS, no timing); later parts start with the carried sample
    carry = (x.copy(), np.sqrt(np.diag(P)), np.nan, 0, False, np.nan, np.nan)
    step = max(1, int(chunk))
    k0 = 1
    while True:
        k1 = min(N, k0 + step)
        rows = k1 - k0 + 1  # samples k0 − 1 … k1 − 1
        X, SIG = np.empty((rows, ns)), np.empty((rows, ns))
        TEN = np.full((rows, n), np.nan)
        NIS, TP, TC = np.full(rows, np.nan), np.full(rows, np.nan), np.full(rows, np.nan)
        NOBS, GAPS = np.zeros(rows, dtype=np.int64), np.zeros(rows, dtype=bool)
        X[0], SIG[0], NIS[0], NOBS[0], GAPS[0], TP[0], TC[0] = carry
        # the chunk's steps (k0 − 1 → k0 … k1 − 2 → k1 − 1): a gap is sub-stepped at the nominal period
        # (the reference's dt / substeps); per chunk, so an hour-long log needs no such arrays whole
        gap, step_dt = is_gap[k0 - 1: k1 - 1], dts[k0 - 1: k1 - 1]
        nsub = np.where(gap, np.ceil(step_dt / dt_nominal), 1.0).astype(np.int64)  # no steps when N < 2
        hsub = step_dt / nsub
        status, k = K.run_chunk(k0, k1, N, k0 - 1, dt_nominal, gap, nsub, hsub, tau_in, theta, obs, mdl, form,
                                opts, Qd, float(cfg.tuning.r), centre, x, P, X, SIG, TEN, NIS, NOBS, TP, TC, GAPS)
        if status:
            raise FilterDivergence(_DIVERGED[status], float(t[k]))
        TP[1:] *= K.TICK_S  # clock ticks → s
        TC[1:] *= K.TICK_S
        last = k1 >= N
        m = rows if last else rows - 1  # the newest sample waits for its tension (the next step's)
        if not last:
            carry = (X[m].copy(), SIG[m].copy(), NIS[m], NOBS[m], GAPS[m], TP[m], TC[m])
        yield k0 - 1, EstimateResult(t=t[k0 - 1: k0 - 1 + m], x=X[:m], sigma=SIG[:m], tension=TEN[:m], nis=NIS[:m],
                                     n_obs=NOBS[:m].astype(int), predict_s=TP[:m], correct_s=TC[:m],
                                     gaps=GAPS[:m], n=n, meta=dict(meta))
        if last:
            break
        k0 = k1
