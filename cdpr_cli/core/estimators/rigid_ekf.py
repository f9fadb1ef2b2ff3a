"""The extended Kalman filter and RTS smoother on a rigid platform's redundant coordinates (issue 25 item 2), numpy.

State x = [q̇; q] (2s), q = [r; e; θ] (spatial) or [x; y; φ; θ] (planar), r the centre of mass
(:mod:`cdpr_cli.core.mechanics.rigid`), and with a disturbance n more: x = [q̇; q; d], the point-mass filter's
first-order Gauss–Markov torque per motor (:class:`cdpr_cli.core.estimators.ekf.Disturbance`, issue 26): the motors get
τ + d, d decays by φ = exp(−Δt/τ_c) and gains σ²(1 − φ²) of variance a step. Each step is the point-mass filter's
(:mod:`cdpr_cli.core.estimators.ekf`, the ``sensors`` tuning) on the platform's model:

* prediction, eq 33's forward Euler with the formulation's q̈ (:func:`cdpr_cli.core.mechanics.rigid.dynamics`) under
  held torques, the exact Jacobian of that step and Q = Γ Σ_τ Γᵀ with Γ = ∂x_{k+1}/∂τ = [Δt ∂q̈/∂τ; 0]
  (:func:`linearised_step`, one batched evaluation of the dynamics): the motors' torque uncertainty through the
  dynamics, so it moves the platform only as the cables let it;
* with a disturbance, A = [[A_x, Γ], [0, φ I]] and Q gains diag(σ²(1 − φ²)) on d (:func:`predict`); H has zero d
  columns;
* correction by the measured motors' angles (H selects θ_i), Joseph form. The constraints are kept by the
  formulation's own stabilisation, not by pseudo-measurements: the point-mass filter's tight Φ(q) = 0 rows made
  this one diverge within 0.5 s on the planar robot (NIS 10⁴), a linearised Φ of a turning platform being too
  crude at 1e-14 m⁴;
* the RTS smoother on the stored predictions (Rauch, Tung & Striebel 1965), the point-mass filter's step
  (:func:`cdpr_cli.core.estimators.ekf.rts_step`) with the pseudo-inverse of P⁻.

The pose of the platform frame and its σ come from :func:`pose_of_state` and its Jacobian: orientation σ in the
tangent space (a world rotation vector, 3 dof; planar: φ).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cdpr_cli.core.estimators import ekf
from cdpr_cli.core.mechanics import rigid as rg

JACOBIAN_STEP = 1e-7  # the differences' relative step: ~1e-7 of A, far below what the covariance needs
BATCH = 4096  # states a batched call takes at most (:func:`at_sample_times`, the smoother's pseudo-inverses)
REPORT_EVERY = 256  # steps between two calls of run()'s ``report``: a few a second even on the 8-cable frame
GAIN_RCOND = 1e-9  # the smoother's pseudo-inverse of P⁻: eigenvalues below this fraction of the largest are zero


@dataclass(frozen=True)
class RigidTuning:
    """The filter's noise: angle variances (n,) rad² and torque 1σ per motor held over a step (n,) N m; the unknown
    torques carried as states (None: x = [q̇; q]); with ``quant_step`` Δ per motor (rad; 0: not quantised) the angles
    are rounded readings whose R holds the rounding variance ``quant_var`` (n,) (None: min(Δ²/12, angle_var)), as the
    point-mass tuning's (:class:`cdpr_cli.core.estimators.ekf.Tuning`): a repeated or one-step reading gets
    :func:`cdpr_cli.core.estimators.ekf.quantised_reading`'s ν and R (None: R white)."""

    angle_var: np.ndarray
    torque_sigma: np.ndarray
    disturbance: ekf.Disturbance | None = None
    quant_step: np.ndarray | None = None
    quant_var: np.ndarray | None = None

    def quant_table(self) -> np.ndarray:
        """(2, n) each motor's Δ and R's rounding part (zeros without ``quant_step``: every reading white)."""
        var = np.asarray(self.angle_var, float)
        if self.quant_step is None:
            return np.zeros((2, var.size))
        step = np.asarray(self.quant_step, float)
        qv = np.minimum(step**2 / 12.0, var) if self.quant_var is None else np.asarray(self.quant_var, float)
        return np.stack([step, qv])

    def state_size(self, s: int, n: int) -> int:
        """Entries of the state: 2s for x = [q̇; q], n more for the disturbance torques d."""
        return 2 * s + (n if self.disturbance is not None else 0)


@dataclass(frozen=True, eq=False)
class RigidEstimate:
    """Filter output, one row per sample: posterior x (N, m) and P (N, m, m) (m = 2s, or 2s + n with the disturbance
    torques), NIS of the angle correction and
    log det S of its innovation covariance (NaN where no angle corrected; the innovations' log-likelihood of
    :mod:`cdpr_cli.core.estimators.ml_fit` from the two), the motor torques held over the step after each sample
    (N, n: the input less the compensated Coulomb friction); with the smoother, x_smooth and P_smooth."""

    t: np.ndarray
    x: np.ndarray
    P: np.ndarray
    nis: np.ndarray
    tau: np.ndarray
    x_smooth: np.ndarray | None = None
    P_smooth: np.ndarray | None = None
    log_det_s: np.ndarray | None = None
    engine: str = "numpy"  # the forward pass's: "numpy" (run) or "compiled" (rigid_fast.run)

    def disturbance(self, robot: rg.RigidRobot, smoothed: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
        """(N, n) the estimated disturbance torques d (N m) and their 1σ, filtered or smoothed; None without them
        (or without the smoother, when ``smoothed``)."""
        m = 2 * robot.s
        X, P = (self.x_smooth, self.P_smooth) if smoothed else (self.x, self.P)
        if X is None or X.shape[1] == m:
            return None
        return X[:, m:], np.sqrt(np.maximum(np.diagonal(P, axis1=1, axis2=2)[:, m:], 0.0))


def _forces(robot: rg.RigidRobot, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q̇, q and the generalized forces at states x (..., 2s) or (..., 2s + n): the motors get τ, plus d when x
    carries it."""
    s = robot.s
    qd, q = x[..., :s], x[..., s:2 * s]
    if x.shape[-1] > 2 * s:
        tau = tau + x[..., 2 * s:]
    return qd, q, rg.generalized_forces(robot, q, qd, tau)


def transition(robot: rg.RigidRobot, form, x: np.ndarray, tau: np.ndarray, dt: float):
    """Eq 33: x → [q̇ + Δt q̈; q + Δt q̇] under held torques ``tau``, and the formulation's Dynamics at x (states
    (..., 2s): a batch in one call; a disturbance's d is the caller's, :func:`augmented`)."""
    qd, q, f = _forces(robot, x, tau)
    dyn = rg.dynamics(form, robot, q, qd, f)
    return np.concatenate([qd + dt * dyn.qdd, q + dt * qd], axis=-1), dyn


def linearised_step(robot: rg.RigidRobot, form, x: np.ndarray, tau: np.ndarray, dt: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`transition`'s x_{k+1} at x, its Jacobian A = ∂x_{k+1}/∂x_k and Γ = ∂x_{k+1}/∂τ (2s × n), from one
    batched evaluation of the dynamics at x, at x + h_j e_j (every coordinate j) and under f + e_i (every motor i).

    A = [[I + Δt ∂q̈/∂q̇, Δt ∂q̈/∂q], [Δt I, I]] with ∂q̈/∂x by forward differences, h_j = 1e-7 max(1, |x_j|)
    (:data:`JACOBIAN_STEP`). It carries ∂q̈/∂q (the constraints' stabilisation, gravity through the geometry),
    through which the angles inform the platform's coordinates; eq 35's A_vv alone leaves P of r and e at its prior.
    Γ = [Δt ∂q̈/∂τ; 0]: q̈ is affine in the forces, so one unit difference a motor is exact."""
    s, n, ns = robot.s, robot.n, x.size
    h = JACOBIAN_STEP * np.maximum(1.0, np.abs(x))
    X = np.repeat(x[None], 1 + ns + n, axis=0)
    j = np.arange(ns)
    X[1 + j, j] += h
    qd, q, f = _forces(robot, X, tau)
    i = np.arange(n)
    f[1 + ns + i, s - n + i] += 1.0
    qdd = rg.dynamics(form, robot, q, qd, f).qdd
    vel = qd[:1 + ns] + dt * qdd[:1 + ns]
    A = np.zeros((ns, ns))
    A[:s] = ((vel[1:] - vel[0]) / h[:, None]).T
    A[s:, :s] = dt * np.eye(s)
    A[s:, s:] = np.eye(s)
    G = np.zeros((ns, n))
    G[:s] = (dt * (qdd[1 + ns:] - qdd[0])).T
    return np.concatenate([vel[0], q[0] + dt * qd[0]]), A, G


def augmented(x1: np.ndarray, A: np.ndarray, G: np.ndarray, d: np.ndarray, dist: ekf.Disturbance, dt: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The step of x = [q̇; q; d] from the mechanical one's (x1, A, Γ) under τ + d: x⁺ = [x1; φ d],
    A = [[A, Γ], [0, φ I]], Γ padded with zero d rows, and Q's d diagonal σ²(1 − φ²)
    (:meth:`~cdpr_cli.core.estimators.ekf.Disturbance.q_diag`): ∂x_{k+1}/∂d = ∂x_{k+1}/∂τ, the motors get τ + d."""
    m, n = x1.size, d.size
    phi = dist.decay(dt)
    Aa = np.zeros((m + n, m + n))
    Aa[:m, :m], Aa[:m, m:], Aa[m:, m:] = A, G, phi * np.eye(n)
    return np.concatenate([x1, phi * d]), Aa, np.vstack([G, np.zeros((n, n))]), dist.q_diag(dt)


def predict(robot: rg.RigidRobot, form, x: np.ndarray, P: np.ndarray, tau: np.ndarray, dt: float,
            torque_cov: np.ndarray, dist: ekf.Disturbance | None = None) -> ekf.Prediction:
    """The EKF's time update: x⁻ by :func:`transition`, P⁻ = A P Aᵀ + Γ Σ_τ Γᵀ (:func:`linearised_step`), ``A`` for
    the smoother's gain; with a disturbance ``dist`` on x = [q̇; q; d] (:func:`augmented`) + diag(σ²(1 − φ²)) on d.
    :func:`cdpr_cli.core.estimators.rigid_ukf.predict` is the unscented one."""
    if dist is None:
        x1, A, G = linearised_step(robot, form, x, tau, dt)
        return ekf.Prediction(x1, A @ P @ A.T + G @ torque_cov @ G.T, A)
    m = 2 * robot.s
    x1, A, G, qd = augmented(*linearised_step(robot, form, x[:m], tau + x[m:], dt), x[m:], dist, dt)
    return ekf.Prediction(x1, A @ P @ A.T + G @ torque_cov @ G.T + np.diag(np.r_[np.zeros(m), qd]), A)


def _joseph(x: np.ndarray, P: np.ndarray, H: np.ndarray, r: np.ndarray, R: np.ndarray):
    """x⁺ = x + K r, P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ with K = P Hᵀ S⁻¹, S = H P Hᵀ + R; r S⁻¹ r and log det S."""
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    IKH = np.eye(P.shape[0]) - K @ H
    return x + K @ r, IKH @ P @ IKH.T + K @ R @ K.T, float(r @ np.linalg.solve(S, r)), float(np.linalg.slogdet(S)[1])


def _gain_pinv(P: np.ndarray) -> np.ndarray:
    """(P⁻)⁺ of each predicted covariance (..., 2s, 2s) for the smoother's gain: the constraints' stabilisation leaves
    P⁻ singular along Φ's gradients. Eigenvalues below :data:`GAIN_RCOND` of the largest are taken as zero: P⁻'s
    spectrum runs from ~1e-3 down to round-off, and directions kept at 1e-12 of the largest were round-off (a change
    of x0 by one ulp moved the smoothed σ by 25–50 % at the 99th percentile and left negative variances in 0.3–0.6 %
    of the entries; at 1e-9 by 4e-5, none, the estimates' errors the same, benchmarks/RESULTS.md)."""
    return np.linalg.pinv(P, rcond=GAIN_RCOND, hermitian=True)


def held_bytes(ns: int, n_samples: int, smooth: bool) -> int:
    """Bytes of the per-sample matrices :func:`run` holds for ``n_samples`` states of size ``ns`` (2s, or 2s + n with
    the disturbance torques: :meth:`RigidTuning.state_size`): P, and with the smoother the predictions' P⁻ and
    cross-covariances and the smoothed P (the states and NIS beside them, ~1/ns of that), and the pseudo-inverses of
    a block of at most :data:`BATCH` P⁻ with LAPACK's workspace (~4 such blocks)."""
    per_sample = 8 * n_samples * (ns * ns + 2 * ns + 1) * (4 if smooth else 1)
    return per_sample + (4 * 8 * min(n_samples, BATCH) * ns * ns if smooth else 0)


def held_torques(robot: rg.RigidRobot, x: np.ndarray, tau: np.ndarray, coulomb: bool) -> np.ndarray:
    """The motor torques the model holds from state(s) x (..., 2s or 2s + n; d is added by the dynamics): the input
    ``tau`` less, with ``coulomb``, eq 48's estimated Coulomb friction at the state's motor speeds and angles (the
    point-mass filter's :func:`cdpr_cli.core.estimators.ekf.coulomb_torque`; the viscous part is the model's, in
    :func:`~cdpr_cli.core.mechanics.rigid.generalized_forces`). Held over the step as the point-mass filter holds
    it: the friction's dependence on θ̇ is not in the Jacobian."""
    if not coulomb:
        return tau
    s, n = robot.s, robot.n
    return tau - ekf.coulomb_torque(robot.cables, x[..., s - n:s], ekf.FRICTION_EPS, x[..., 2 * s - n:2 * s])


def run(robot: rg.RigidRobot, form, tuning: RigidTuning, t: np.ndarray, theta: np.ndarray, tau: np.ndarray,
        sensors: tuple[int, ...], x0: np.ndarray, P0: np.ndarray, smooth: bool = False,
        report: Callable[[int], None] | None = None, predictor=predict,  # noqa: ANN001 - predict's signature
        coulomb: bool = False) -> RigidEstimate:
    """The filter over a log: angles ``theta`` (N, n) of which the (0-based) ``sensors`` are measured, torques
    ``tau`` (N, n) held over each step, from (x0, P0) at t[0]; the RTS smoother too when ``smooth``, its gain from
    each prediction's cross-covariance Cov(x⁻, x) (A P for the EKF; the sigma points' for the UKF, Särkkä 2008).
    ``predictor``: the time update (:func:`predict`, or the unscented one), as the registry chooses it. With
    ``coulomb`` the estimated Coulomb friction at each posterior is subtracted from the next step's torques
    (:func:`held_torques`, ``--friction-comp coulomb``). ``report(k)`` is told every :data:`REPORT_EVERY` steps of
    each pass how many more are done (a progress bar's advance). With ``tuning.disturbance`` the state is
    [q̇; q; d] and (x0, P0) have its n more entries. With ``tuning.quant_step`` a reading equal to the previous
    sample's, or one step from it, gets :func:`cdpr_cli.core.estimators.ekf.quantised_reading`'s ν and R at the
    prediction's RMS motor speed (a slow motor's rounding error is a held offset, not white noise)."""
    report = report or (lambda k: None)
    s, n, N = robot.s, robot.n, t.shape[0]
    ns = tuning.state_size(s, n)
    extra = {} if tuning.disturbance is None else {"dist": tuning.disturbance}
    sel = np.asarray(sensors, dtype=int)
    Hz = np.zeros((sel.size, ns))
    Hz[np.arange(sel.size), s + (s - n) + sel] = 1.0
    rz = np.asarray(tuning.angle_var, float)[sel]
    quant = tuning.quant_table()[:, sel]
    St = np.diag(np.asarray(tuning.torque_sigma, float) ** 2)
    X, PP, nis, lds = np.empty((N, ns)), np.empty((N, ns, ns)), np.full(N, np.nan), np.full(N, np.nan)
    Xp, Pp, Cr = (np.empty((N, ns)), np.empty((N, ns, ns)), np.empty((N, ns, ns))) if smooth else (None, None, None)
    x, P = np.asarray(x0, float), np.asarray(P0, float)
    X[0], PP[0] = x, P
    for k in range(1, N):
        dt = float(t[k] - t[k - 1])
        pred = predictor(robot, form, x, P, held_torques(robot, x, tau[k - 1], coulomb), dt, St, **extra)
        if smooth:
            Xp[k], Pp[k], Cr[k] = pred.x, pred.P, pred.cross_covariance(P)
        x, P = pred.x, pred.P
        z = theta[k, sel]
        ok = np.isfinite(z)
        if ok.any():
            nu, r = z[ok] - x[s + (s - n) + sel[ok]], rz[ok]
            if tuning.quant_step is not None and k >= 2:  # from k = 2, as the point-mass filter (sample 0 gave x0)
                nu, r = ekf.quantised_reading(nu, r, quant[0, ok], quant[1, ok], z[ok], theta[k - 1, sel][ok], x, P,
                                              (s - n) + sel[ok], dt)
            x, P, nis[k], lds[k] = _joseph(x, P, Hz[ok], nu, np.diag(r))
        P = 0.5 * (P + P.T)
        X[k], PP[k] = x, P
        if k % REPORT_EVERY == 0:
            report(REPORT_EVERY)
    report(N - REPORT_EVERY * ((N - 1) // REPORT_EVERY))  # the pass's rest: N in all
    held = held_torques(robot, X, tau, coulomb)  # each step's, as the loop held them
    if not smooth:
        return RigidEstimate(t, X, PP, nis, held, log_det_s=lds)
    return RigidEstimate(t, X, PP, nis, held, *smooth_pass(X, PP, Xp, Pp, Cr, report), log_det_s=lds)


def smooth_pass(X: np.ndarray, PP: np.ndarray, Xp: np.ndarray, Pp: np.ndarray, Cr: np.ndarray,
                report: Callable[[int], None]) -> tuple[np.ndarray, np.ndarray]:
    """The RTS backward pass (:func:`cdpr_cli.core.estimators.ekf.rts_step`) over the filter's posteriors (X, PP)
    and each step's prediction (Xp, Pp) and cross-covariance Cr = Cov(x⁻, x) (rows 1 … N − 1), the gain through
    (P⁻)⁺ (:func:`_gain_pinv`, a block of :data:`BATCH` at a time): the smoothed (x, P), ``report`` told as
    :func:`run`'s."""
    N = X.shape[0]
    Xs, Ps = X.copy(), PP.copy()
    for hi in range(N - 1, 0, -BATCH):  # the predictions lo … hi, their (P⁻)⁺ in one call
        lo = max(1, hi - BATCH + 1)
        pinv = _gain_pinv(Pp[lo:hi + 1])
        for k in range(hi, lo - 1, -1):
            pred = ekf.Prediction(Xp[k], Pp[k], None, Cr[k], P_pinv=pinv[k - lo])
            Xs[k - 1], Ps[k - 1], _ = ekf.rts_step(X[k - 1], PP[k - 1], pred, Xs[k], Ps[k])
            if (hi - k + 1) % REPORT_EVERY == 0:
                report(REPORT_EVERY)
        report((hi - lo + 1) % REPORT_EVERY)
    report(1)  # the last sample, which the backward pass starts from
    return Xs, Ps


def unmoving_torques(robot: rg.RigidRobot, form, X: np.ndarray, tau: np.ndarray, rcond: float = 1e-6  # noqa: ANN001
                     ) -> np.ndarray:
    """(N, n, n) the orthogonal projector onto the motor torques that do not accelerate the platform at each state of
    X (N, 2s or 2s + n) under held torques ``tau`` (N, n): the left null space of ∂q̈/∂τ (n × s; singular values below
    ``rcond`` of the largest are zero). With more cables than degrees of freedom such a torque only changes the
    cables' internal tension, so the angles cannot tell a disturbance d along it (on the planar 4-cable robot one
    direction, all motors pulling together). Batched as :func:`linearised_step`'s Γ: q̈ is affine in the forces."""
    s, n, N = robot.s, robot.n, X.shape[0]
    out = np.empty((N, n, n))
    i = np.arange(n)
    for a in range(0, N, BATCH // (1 + n)):
        b = min(N, a + BATCH // (1 + n))
        qd, q, f = _forces(robot, np.repeat(X[a:b], 1 + n, axis=0), np.repeat(tau[a:b], 1 + n, axis=0))
        f = f.reshape(b - a, 1 + n, s)
        f[:, 1 + i, s - n + i] += 1.0
        qdd = rg.dynamics(form, robot, q, qd, f.reshape(-1, s)).qdd.reshape(b - a, 1 + n, s)
        U, S, _ = np.linalg.svd(qdd[:, 1:] - qdd[:, :1])
        keep = np.zeros((b - a, n))
        keep[:, :S.shape[1]] = S > rcond * S[:, :1]
        null = U * (1.0 - keep)[:, None, :]
        out[a:b] = null @ np.swapaxes(U, 1, 2)
    return out


def pose_of_state(robot: rg.RigidRobot, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(position, orientation (4,) or [φ], velocity, angular velocity) of the platform frame at state x (states
    (..., 2s) or (..., 2s + n): each with the leading axes)."""
    s = robot.s
    pose = rg.pose_of(robot, x[..., s:2 * s], x[..., :s])
    e = np.asarray(pose.orientation, float)
    if robot.kind == "spatial":
        e = e / np.linalg.norm(e, axis=-1, keepdims=True)
    w = np.asarray(pose.angular_velocity, float)
    return pose.position, e, pose.velocity, w.reshape(-1) if w.ndim == 0 else w


def _tangent(robot: rg.RigidRobot, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """[p; δφ; v; ω] at states x (..., 2s), δφ the rotation from ``ref`` to x's orientation (world rotation vector,
    or Δφ)."""
    p, e, v, w = pose_of_state(robot, x)
    if robot.kind == "spatial":
        d = rg.quat_log(rg.quat_multiply(e, ref * np.array([1.0, -1.0, -1.0, -1.0])))
    else:
        d = e - ref
        w = w[..., -1:]
    return np.concatenate([p, d, v, w], axis=-1)


def pose_sigma(robot: rg.RigidRobot, x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The platform pose and twist ``[p; δφ (0 here); v; ω]`` at x and their covariance J P Jᵀ (J by central
    differences of :func:`_tangent`, every perturbed state in one batch): orientation uncertainty in the tangent
    space. A disturbance's entries of x do not move the pose: only the mechanical block [q̇; q] of (x, P) is used."""
    m = 2 * robot.s
    x, P = x[:m], P[:m, :m]
    ref = pose_of_state(robot, x)[1]
    y0 = _tangent(robot, x, ref)
    h = 1e-7 * np.maximum(1.0, np.abs(x))
    Y = _tangent(robot, np.concatenate([x + np.diag(h), x - np.diag(h)]), ref)
    J = ((Y[:x.size] - Y[x.size:]) / (2 * h)[:, None]).T
    return y0, J @ P @ J.T


def at_sample_times(robot: rg.RigidRobot, form, t: np.ndarray, X: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """States (N, 2s) or (N, 2s + n) with each velocity at its sample's time: eq 33's forward Euler moves q by Δt q̇_k
    over the step after t_k, so q̇_k is the velocity at t_k + Δt/2 (docs/tuning-and-consistency.md);
    v(t_k) = q̇_k − (Δt_k/2) q̈(x_k) with the model's q̈ under the step's torque, the last sample taking the step before
    it."""
    s = robot.s
    dts = np.diff(t)
    h = np.append(dts, dts[-1:]) if dts.size else np.zeros(1)
    out = X.copy()
    for a in range(0, X.shape[0], BATCH):  # a batch's dynamics hold (BATCH, s, s) arrays: a long log in blocks
        qd, q, f = _forces(robot, X[a:a + BATCH], tau[a:a + BATCH])
        out[a:a + BATCH, :s] = qd - 0.5 * h[a:a + BATCH, None] * rg.dynamics(form, robot, q, qd, f).qdd
    return out


def pose_errors(robot: rg.RigidRobot, X: np.ndarray, P: np.ndarray, position: np.ndarray, rotation: np.ndarray,
                velocity: np.ndarray, angular_velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, [p; δφ; v; ω] of the states X (N, 2s) less a truth, and their 1σ from P (N, 2s, 2s): δφ the rotation
    from the true orientation (Euler parameters (N, 4), or φ (N, 1)) to the estimate's, a tangent-space vector;
    positions and velocities (N, dim); angular velocities (N, 3) world (planar: (N, 1))."""
    d = robot.platform.dim
    E, S = [], []
    for k in range(X.shape[0]):
        y, C = pose_sigma(robot, X[k], P[k])
        dphi = rg.rotation_error(pose_of_state(robot, X[k])[1], rotation[k])
        r = dphi.size
        E.append(np.concatenate([y[:d] - position[k], dphi, y[d + r:2 * d + r] - velocity[k],
                                 y[2 * d + r:] - angular_velocity[k]]))
        S.append(np.sqrt(np.maximum(np.diag(C), 0.0)))
    return np.array(E), np.array(S)
