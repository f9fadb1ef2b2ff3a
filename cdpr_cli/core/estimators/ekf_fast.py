"""Compiled whole-loop EKF: :func:`run_filter_fast`, the numpy reference :func:`cdpr_cli.core.estimators.ekf.run_filter`
step for step, about two orders of magnitude faster.

Same inputs, same :class:`~cdpr_cli.core.estimators.ekf.FilterConfig` (EKF-P / EKF-UK / EKF-UKP with their
parameters, ``jacobian`` paper|stiffness|exact, Coulomb compensation, open loop, masked NaN angles, gaps
sub-stepped, Joseph form, the disturbance torques of :class:`~cdpr_cli.core.estimators.ekf.Disturbance` as states), same
:class:`~cdpr_cli.core.estimators.ekf.EstimateResult` and the same exceptions:
:class:`~cdpr_cli.core.estimators.ekf.BaumgarteUnstable` from the same
:func:`~cdpr_cli.core.estimators.ekf.check_stability`
before any compiled code runs, :class:`~cdpr_cli.core.estimators.ekf.FilterDivergence` with the time of the step
where the compiled loop stopped. The estimates agree with the reference to round-off (a test holds
them to 1e-8); the equations are the reference's (B⁺ and N = (BᵀB + VVᵀ)⁻¹ by LU solves, the SVD
where B is ill-conditioned), written as allocation-free loops that exploit the structure: M diagonal,
A_d = [[I + ΔtA_vv, 0], [ΔtI, I]] applied by blocks (with the disturbance's column block Δt ∂q̈/∂d and its
decay), H a selector, H_c's rows over their non-zeros (see :mod:`cdpr_cli.core.estimators._ekf_fast_kernels`). With or
without disturbance states the kernels take the same argument types (only array lengths change), so one numba
build serves both.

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
from dataclasses import replace
from types import ModuleType

import numpy as np

from cdpr_cli.core.estimators import consider
from cdpr_cli.core.estimators.ekf import (
    EstimateResult,
    FilterConfig,
    FilterDivergence,
    SampleTimeVelocity,
    posterior_sigma,
    smoother_config,
    steps_of,
)
from cdpr_cli.core.mechanics.robot import Robot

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
    """True for the formulations the compiled loop implements (penalty, UK, UKP — not the projection model), with
    or without disturbance states (:class:`~cdpr_cli.core.estimators.ekf.Disturbance`)."""
    return getattr(cfg.formulation, "kernel", None) is not None


def on_disk(dispatcher) -> bool:  # noqa: ANN001 - a numba dispatcher
    """Whether numba's cache holds a build of ``dispatcher`` for this machine. numba has no public call for it:
    its index, read as numba reads it (stale source → empty), keys each build by (signature, target, …)."""
    try:
        index = dispatcher._cache._cache_file._load_index()
        target = dispatcher.targetctx.codegen().magic_tuple()
    except Exception:  # noqa: BLE001 - another numba's internals: treat as not built
        return False
    return any(key[1] == target for key in index)


def compiled_for(smoother: bool) -> bool:
    """Whether every kernel a run calls (the filter's, and the backward pass's when it smooths) is already built
    for this machine, so that nothing compiles (a first build takes long: benchmarks/RESULTS.md measures it)."""
    K = kernels()
    entry = (K.constrain_state, K.run_chunk) + ((K.smooth_chunk,) if smoother else ())
    return all(on_disk(f) for f in entry)


def build(smoother: bool) -> None:
    """Build (or load) the kernels a run calls by running them once on a few samples of a robot of four cables:
    their argument types are those of every run, so the build is the one later runs find in numba's cache."""
    from cdpr_cli.core.estimators.ekf import Block4, Constraints, Tuning
    from cdpr_cli.core.mechanics.formulations import UdwadiaKalaba
    from cdpr_cli.core.mechanics.robot import Robot

    a = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0], [1.0, 1.0, 2.0], [0.0, 1.0, 2.0]])
    robot = Robot(name="build", mass=1.0, exit_points=a, winch_radius=[0.03] * 4, motor_inertia=[1e-4] * 4,
                  l0=[1.5] * 4, home=[0.5, 0.5, 1.0])
    p0 = np.array([0.5, 0.5, 1.0])
    theta0 = (np.linalg.norm(p0 - a, axis=1) - robot.l0) / robot.winch_radius
    t = np.arange(8) * 1e-3
    tuning = Tuning(q=Block4(1e-8, 1e-6, 1e-10, 1e-8), r=1e-8, p0=Block4(1e-6, 1e-6, 1e-8, 1e-8),
                    constraints=Constraints(1e-14, 1e-12))
    cfg = FilterConfig(formulation=UdwadiaKalaba(chi=500.0, phi=500.0), tuning=tuning, sensors=(0, 1, 2, 3))
    x0 = np.concatenate([np.zeros(robot.s), p0, theta0])
    effort = np.full((t.size, 4), -0.1)
    theta = np.tile(theta0, (t.size, 1))
    res = run_filter_fast(robot, t, theta, effort, "torque", x0, cfg, record_cov=smoother)
    if smoother:
        rts_smooth_fast(robot, t, effort, "torque", cfg, res)


def kernels() -> ModuleType:
    """The numba kernels module (compiled on first use, then loaded from numba's cache)."""
    try:
        from cdpr_cli.core.estimators import _ekf_fast_kernels
    except ImportError as exc:
        if exc.name not in ("numba", "llvmlite"):
            raise
        raise ImportError(
            "the compiled EKF (cdpr_cli.core.estimators.ekf_fast) needs numba: pip install numba "
            "(or use the numpy filter cdpr_cli.core.estimators.ekf.run_filter)"
        ) from None
    return _ekf_fast_kernels


def _form(K: ModuleType, cfg: FilterConfig):  # noqa: ANN202 - a kernels.Form
    if not supports(cfg):
        raise ValueError(f"the compiled filter has no formulation {cfg.formulation.name!r} (penalty, uk, ukp); "
                         "use ekf.run_filter")
    return K.Form(cfg.formulation.kernel, *cfg.formulation.coefficients())


def _c64(a: np.ndarray) -> np.ndarray:
    """``a`` as a read-only C-contiguous float64 view, without a copy when it already is one (the kernels only read
    it). Always read-only: numba types a read-only array apart from a writable one, and a log's arrays are
    read-only while a computed one is not, so each kernel would be built twice; one type, one build."""
    v = np.ascontiguousarray(a, dtype=np.float64).view()
    v.setflags(write=False)
    return v


def _f64(a: np.ndarray) -> np.ndarray:
    """A private, writable, C-contiguous float64 copy (one compiled signature whatever the caller passes)."""
    return np.array(a, dtype=np.float64, order="C", copy=True)


def _coulomb_law(robot: Robot) -> np.ndarray:
    """The kernels' Coulomb law (4, n): F̄_C, and ρ, N, φ of its cogging ripple (ρ all 0 when the robot states
    none, or has no Coulomb friction: ekf.input_torques then takes the constant level)."""
    rip = robot.coulomb_ripple if robot.has_ripple else np.zeros(robot.n)
    return _f64(np.vstack([robot.coulomb_friction, rip, robot.cogging_periods, robot.cogging_phase]))


def _model(K: ModuleType, robot: Robot, effort_kind: str):  # noqa: ANN202 - a kernels.Model
    kt = robot.torque_constant if effort_kind == "current" else np.ones(robot.n)
    return K.Model(_f64(robot.exit_points), _f64(robot.winch_radius), _f64(robot.l0), _f64(1.0 / robot.mass_diag),
                   _f64(1.0 / np.sqrt(robot.mass_diag)), _f64(robot.viscous_friction), float(robot.mass),
                   float(robot.gravity), _coulomb_law(robot), _f64(kt))


def _process(K: ModuleType, cfg: FilterConfig, n: int):  # noqa: ANN202 - a kernels.Process
    """Q's diagonal and the disturbance's σ² per motor and τ_c (no entries and an unused 1.0 without one: the
    same argument types either way, so one build serves both)."""
    dist = cfg.disturbance
    dvar = np.zeros(0) if dist is None else dist.variance()
    return K.Process(_f64(cfg.tuning.q.diag(n)), _f64(dvar), 1.0 if dist is None else float(dist.tau_c))


def _options(K: ModuleType, cfg: FilterConfig, timed: bool):  # noqa: ANN202 - a kernels.Options
    c = cfg.tuning.constraints
    return K.Options(cfg.jacobian == "exact", cfg.jacobian == "stiffness", cfg.friction_comp == "coulomb",
                     float(cfg.friction_eps), bool(cfg.open_loop), int(K.CLOCK_ID), bool(timed), c is not None,
                     float(c.phi) if c else 0.0, float(c.phi_dot) if c else 0.0)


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
    record_cov: bool = False,
) -> EstimateResult:
    """:func:`cdpr_cli.core.estimators.ekf.run_filter` (same arguments, result and exceptions), compiled.

    ``chunk`` is the number of samples per compiled call (progress is reported after each);
    ``timed=False`` skips the per-step clock reads (``predict_s``/``correct_s`` stay NaN), which the
    benchmark uses to measure the clock's overhead.
    """
    N = np.shape(t)[0]
    n = robot.n
    ns = cfg.tuning.state_size(robot.s, n)
    full = EstimateResult(t=np.asarray(t, dtype=float), x=np.empty((N, ns)), sigma=np.empty((N, ns)),
                          tension=np.empty((N, n)), tension_sigma=np.empty((N, n)), nis=np.empty(N),
                          log_det_s=np.empty(N),
                          n_obs=np.empty(N, dtype=int),
                          predict_s=np.empty(N), correct_s=np.empty(N), gaps=np.empty(N, dtype=bool), n=n,
                          cov=np.empty((N, ns * (ns + 1) // 2)) if record_cov else None,
                          cov_consider=(np.empty((N, ns * (ns + 1) // 2))
                                        if record_cov and robot.consider_sigma() is not None else None))
    names = ("x", "sigma", "tension", "tension_sigma", "nis", "log_det_s", "n_obs", "predict_s", "correct_s",
             "gaps") + \
        (("cov",) if record_cov else ()) + (("cov_consider",) if full.cov_consider is not None else ())
    for start, part in iter_filter_fast(robot, t, theta_meas, effort, effort_kind, x0, cfg, chunk=chunk,
                                        timed=timed, record_cov=record_cov):
        full.meta.update(part.meta)
        end = start + part.t.shape[0]
        for name in names:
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
    record_cov: bool = False,
) -> Iterator[tuple[int, EstimateResult]]:
    """The compiled filter as a stream: ``(start, part)`` pairs, ``part`` the :class:`EstimateResult` of
    samples ``start …`` in fresh arrays (the caller may keep them), the parts in order and covering
    the log once. x and P are carried from one compiled call to the next, so the estimates are the
    same bits whatever ``chunk`` is; an hour-long log needs the outputs of one chunk at a time.
    ``record_cov`` fills each part's ``cov`` (the packed posterior P the smoother needs).

    A sample's tension is computed with the next step (its input is the one held over that step), so
    each part ends one sample before the samples filtered so far, except the last.
    """
    K = kernels()
    form = _form(K, cfg)
    t = np.asarray(t, dtype=float)
    N = t.shape[0]
    n, s = robot.n, robot.s
    ns = cfg.tuning.state_size(s, n)  # x = [q̇; q] or [q̇; q; d]
    nc = ns * (ns + 1) // 2
    steps = steps_of(t, cfg)
    # the efforts are scaled to torques in the kernel: no converted copy of an hour-long log
    inp = K.LogInputs(_c64(effort), _c64(theta_meas), np.array(cfg.sensors, dtype=np.int64).reshape(-1))
    mdl = _model(K, robot, effort_kind)
    opts = _options(K, cfg, timed)
    qstep = np.stack([cfg.tuning.quant_step if cfg.tuning.quant_step is not None else np.zeros(n),
                      cfg.tuning.quant_var_diag(n)])  # Δ and R's rounding part per motor
    ts = cfg.tuning.torque_sigma  # the input torque's stated 1σ, for the tensions' σ (none: no entries)
    noise = K.Noise(_process(K, cfg, n), _f64(cfg.tuning.r_diag(n)), _f64(qstep),
                    _f64(np.zeros(0) if ts is None else ts))
    centre = _f64(robot.exit_points.mean(axis=0))
    meta = {"engine": "numba", "clock": K.CLOCK_NAME}

    x = np.concatenate([np.asarray(x0, dtype=float), np.zeros(ns - np.size(x0))])  # d starts at 0 (ekf.run_filter)
    P = np.diag(cfg.tuning.p0_diag(n))
    # the stated geometry uncertainty, carried as a consider covariance (cdpr_cli.core.estimators.consider); none: no
    # columns
    sig_g = robot.consider_sigma()
    D = np.zeros((ns, 0)) if sig_g is None else _f64(consider.initial_sensitivity(robot, x, cfg.sensors))
    sig_g = np.zeros(0) if sig_g is None else _f64(sig_g)
    rec_c = record_cov and sig_g.size > 0
    cons = K.Consider(D, sig_g)
    if opts.constrained and not cfg.open_loop:
        K.constrain_state(x, P, mdl, opts, D)
    # sample 0 is the prior: no step before it (no NIS, no timing); later parts start with the carried sample
    carry = (x.copy(), posterior_sigma(P, D if sig_g.size else None, sig_g), np.nan, 0, False, np.nan, np.nan,
             np.nan, _pack(P) if record_cov else None,
             _pack(consider.consider_cov(D, sig_g)) if rec_c else None)
    step = max(1, int(chunk))
    k0 = 1
    while True:
        k1 = min(N, k0 + step)
        rows = k1 - k0 + 1  # samples k0 − 1 … k1 − 1
        # empty (zeroed: NOBS, GAPS), every row filled by the kernel: no numpy loop here, which would hand the
        # GIL to a writer and wait for it back (benchmarks/bench_stream.py)
        X, SIG, TEN, TSIG = np.empty((rows, ns)), np.empty((rows, ns)), np.empty((rows, n)), np.empty((rows, n))
        NIS, LDS, TP, TC = np.empty(rows), np.empty(rows), np.empty(rows), np.empty(rows)
        NOBS, GAPS = np.zeros(rows, dtype=np.int64), np.zeros(rows, dtype=bool)
        COV = np.empty((rows if record_cov else 0, nc))
        COVC = np.empty((rows if rec_c else 0, nc))
        X[0], SIG[0], NIS[0], NOBS[0], GAPS[0], TP[0], TC[0], LDS[0] = carry[:8]
        if record_cov:
            COV[0] = carry[8]
        if rec_c:
            COVC[0] = carry[9]
        # the chunk's steps (k0 − 1 → k0 … k1 − 2 → k1 − 1), sub-stepped in the kernel
        gap, dts = steps.is_gap[k0 - 1:k1 - 1], steps.dts[k0 - 1:k1 - 1]
        status, k = K.run_chunk(k0, k1, N, k0 - 1, K.Steps(gap, dts, float(steps.dt_nominal)), inp, mdl, form, opts,
                                noise, centre, x, P, K.Outputs(X, SIG, TEN, TSIG, NIS, LDS, NOBS, TP, TC, GAPS, COV,
                                                                            COVC), cons)
        if status:
            raise FilterDivergence(_DIVERGED[status], float(t[k]))
        last = k1 >= N
        m = rows if last else rows - 1  # the newest sample waits for its tension (the next step's)
        if not last:
            carry = (X[m].copy(), SIG[m].copy(), NIS[m], NOBS[m], GAPS[m], TP[m], TC[m], LDS[m],
                     COV[m].copy() if record_cov else None, COVC[m].copy() if rec_c else None)
        yield k0 - 1, EstimateResult(t=t[k0 - 1: k0 - 1 + m], x=X[:m], sigma=SIG[:m], tension=TEN[:m],
                                     tension_sigma=TSIG[:m], nis=NIS[:m],
                                     log_det_s=LDS[:m], n_obs=NOBS[:m].astype(int, copy=False), predict_s=TP[:m],
                                     correct_s=TC[:m],
                                     gaps=GAPS[:m], n=n, meta=dict(meta), cov=COV[:m] if record_cov else None,
                                     cov_consider=COVC[:m] if rec_c else None)
        if last:
            break
        k0 = k1


def _pack(P: np.ndarray) -> np.ndarray:
    return P[np.triu_indices(P.shape[0])]


class Smoother:
    """The compiled RTS backward pass over a log, one block of samples at a time in reverse
    (:func:`cdpr_cli.core.estimators.ekf.rts_smooth`, same bits as its steps to round-off).

    ``block(a, b, x_f, cov_f)`` takes the filtered x and packed P of samples a … b − 1 and returns their
    smoothed (x, σ) and the velocities' lag-one cross-covariances (as :class:`~cdpr_cli.core.estimators.ekf.RtsBlocks`);
    blocks must come in reverse order, b of each the a of the one before, the first ending at the last sample.
    """

    def __init__(self, robot: Robot, t: np.ndarray, effort: np.ndarray, effort_kind: str, cfg: FilterConfig) -> None:
        self.K = K = kernels()
        self.form = _form(K, cfg)
        self.steps = steps_of(np.asarray(t, dtype=float), cfg)
        self.N = np.shape(t)[0]
        self.tau_in = _c64(effort)
        self.mdl = _model(K, robot, effort_kind)
        self.opts = _options(K, smoother_config(cfg), False)  # see ekf.rts_smooth
        self.proc = _process(K, cfg, robot.n)
        self.s, self.ns = robot.s, cfg.tuning.state_size(robot.s, robot.n)
        self.xs: np.ndarray | None = None
        self.Ps: np.ndarray | None = None
        self.next = self.N

    def block(self, a: int, b: int, x_f: np.ndarray,
              cov_f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Smoothed (x, σ, lag-one cross) of samples a … b − 1 from their filtered x (b − a, 2s, or 2s + n with
        disturbance states) and packed P."""
        if b != self.next:
            raise ValueError(f"smoother block ends at sample {b}, expected {self.next}")
        ns = self.ns
        XS, SS, XC = np.empty((b - a, ns)), np.empty((b - a, ns)), np.zeros((b - a, self.s))
        x_f, cov_f = _c64(x_f), _c64(cov_f)
        hi = b
        if self.xs is None:  # the last sample: smoothed = filtered
            self.xs = x_f[-1].copy()
            P = np.zeros((ns, ns))
            iu = np.triu_indices(ns)
            P[iu] = cov_f[-1]
            P.T[iu] = cov_f[-1]
            self.Ps = P
            XS[-1], SS[-1] = self.xs, np.sqrt(np.maximum(np.diag(P), 0.0))
            hi = b - 1
        # steps a … hi − 1 (step k → k + 1 for sample k), sub-stepped in the kernel
        gap, dts = self.steps.is_gap[a:hi], self.steps.dts[a:hi]
        self.K.smooth_chunk(hi, a, a, self.K.Steps(gap, dts, float(self.steps.dt_nominal)), self.tau_in, self.mdl,
                            self.form, self.opts, self.proc, self.K.Filtered(x_f, cov_f), self.xs, self.Ps, XS, SS,
                            XC)
        self.next = a
        return XS, SS, XC


def rts_smooth_fast(robot: Robot, t: np.ndarray, effort: np.ndarray, effort_kind: str, cfg: FilterConfig,
                    res: EstimateResult, *, chunk: int = CHUNK) -> EstimateResult:
    """:func:`cdpr_cli.core.estimators.ekf.rts_smooth` compiled (``res`` recorded with ``record_cov``)."""
    sm = Smoother(robot, t, effort, effort_kind, cfg)
    N = res.x.shape[0]
    XS, SS, XC = np.empty_like(res.x), np.empty_like(res.x), np.empty((N, robot.s))
    b = N
    while b > 0:
        a = max(0, b - chunk)
        XS[a:b], SS[a:b], XC[a:b] = sm.block(a, b, res.x[a:b], res.cov[a:b])
        b = a
    XS, SS = SampleTimeVelocity(t, sm.steps, robot.s).part(0, XS, SS, XC)
    return replace(res, x_smooth=XS, sigma_smooth=SS)
