"""RTS smoother and consistency: closed forms (linear-Gaussian batch least squares, Monte-Carlo NEES),
the numpy reference against the compiled backward pass, and the consistency metrics against χ² facts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_ekf import static_log

from cdpr_cli.core.estimators import ekf
from cdpr_cli.core.estimators.ekf import Block4, Constraints, FilterConfig, Prediction, Tuning
from cdpr_cli.core.evaluation import metrics
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri

# ---- a linear-Gaussian model: 1-D constant acceleration, position measured --------------------------------
DT = 0.1
A_LIN = np.array([[1.0, DT, 0.5 * DT**2], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
Q_LIN = np.diag([1e-4, 1e-3, 1e-2])
H_LIN = np.array([[1.0, 0.0, 0.0]])
R_LIN = np.array([0.05])
M0, P0_LIN = np.array([0.0, 1.0, 0.0]), np.diag([1.0, 0.5, 0.2])


def _simulate(rng, N):
    x = rng.multivariate_normal(M0, P0_LIN)
    X, Y = np.empty((N, 3)), np.empty(N)
    for k in range(N):
        if k:
            x = A_LIN @ x + rng.multivariate_normal(np.zeros(3), Q_LIN)
        X[k], Y[k] = x, x[0] + rng.normal(0, np.sqrt(R_LIN[0]))
    return X, Y


def _filter_smooth(Y):
    N = Y.size
    XF, PF = np.empty((N, 3)), np.empty((N, 3, 3))
    x, P = M0.copy(), P0_LIN.copy()
    for k in range(N):
        if k:
            x, P = A_LIN @ x, A_LIN @ P @ A_LIN.T + Q_LIN
        x, P = ekf.kalman_update(x, P, H_LIN, Y[k:k + 1] - H_LIN @ x, R_LIN)[:2]
        XF[k], PF[k] = x, P
    XS, PS = XF.copy(), PF.copy()
    for k in range(N - 2, -1, -1):
        pred = Prediction(A_LIN @ XF[k], A_LIN @ PF[k] @ A_LIN.T + Q_LIN, A_LIN)
        XS[k], PS[k] = ekf.rts_step(XF[k], PF[k], pred, XS[k + 1], PS[k + 1])[:2]
    return XF, PF, XS, PS


def _lag_one(Y):
    """The smoothed x, σ and diag Cov(x_k, x_k+1 | N) of every state entry (ekf.lag_one_diagonal, s = 3)."""
    XF, PF, XS, PS = _filter_smooth(Y)
    XC = np.zeros_like(XS)
    for k in range(Y.size - 1):
        pred = Prediction(A_LIN @ XF[k], A_LIN @ PF[k] @ A_LIN.T + Q_LIN, A_LIN)
        XC[k] = ekf.lag_one_diagonal(ekf.rts_step(XF[k], PF[k], pred, XS[k + 1], PS[k + 1])[2], PS[k + 1], 3)
    return XS, np.sqrt(np.einsum("kii->ki", PS)), XC


def _batch_least_squares(Y):
    """The MAP trajectory of the joint Gaussian: one weighted least-squares problem over all states, and
    the diagonal blocks of its inverse information matrix (the smoothed covariances)."""
    N = Y.size
    rows, rhs, w = [], [], []

    def add(coef: dict[int, np.ndarray], b: np.ndarray, cov: np.ndarray) -> None:
        L = np.linalg.cholesky(np.linalg.inv(cov))  # whitening: ‖Lᵀ(J x − b)‖²
        J = np.zeros((b.size, 3 * N))
        for k, c in coef.items():
            J[:, 3 * k: 3 * k + 3] = c
        rows.append(L.T @ J)
        rhs.append(L.T @ b)
        w.append(None)

    add({0: np.eye(3)}, M0, P0_LIN)
    for k in range(1, N):
        add({k: np.eye(3), k - 1: -A_LIN}, np.zeros(3), Q_LIN)
    for k in range(N):
        add({k: H_LIN}, Y[k:k + 1], np.diag(R_LIN))
    J, b = np.vstack(rows), np.concatenate(rhs)
    x = np.linalg.lstsq(J, b, rcond=None)[0].reshape(N, 3)
    cov = np.linalg.inv(J.T @ J)
    return x, np.array([cov[3 * k: 3 * k + 3, 3 * k: 3 * k + 3] for k in range(N)]), cov


def test_rts_equals_batch_least_squares_on_a_linear_gaussian_model():
    _, Y = _simulate(np.random.default_rng(3), 60)
    _, _, XS, PS = _filter_smooth(Y)
    xb, pb, _ = _batch_least_squares(Y)
    np.testing.assert_allclose(XS, xb, rtol=0, atol=1e-9 * max(1.0, np.abs(xb).max()))
    np.testing.assert_allclose(PS, pb, rtol=0, atol=1e-9 * max(1.0, np.abs(pb).max()))


def test_the_lag_one_cross_covariance_and_the_sample_time_sigma_are_the_joint_gaussians():
    """diag Cov(x_k, x_k+1 | N) = diag(C_k P_k+1|N) against the batch problem's inverse information matrix, and
    the σ of ekf.SampleTimeVelocity's (x_k−1 + x_k)/2 (uniform clock: w = ½) against the same joint covariance."""
    N = 40
    _, Y = _simulate(np.random.default_rng(5), N)
    XS, SS, XC = _lag_one(Y)
    _, _, cov = _batch_least_squares(Y)
    off = np.array([np.diag(cov[3 * k: 3 * k + 3, 3 * k + 3: 3 * k + 6]) for k in range(N - 1)])
    np.testing.assert_allclose(XC[:-1], off, rtol=0, atol=1e-9 * np.abs(off).max())
    t = DT * np.arange(N)
    steps = ekf.Steps(np.diff(t), np.zeros(N - 1, dtype=bool), DT)
    xm, sm = ekf.SampleTimeVelocity(t, steps, 3).part(0, XS, SS, XC)
    var = np.einsum("kii->ki", cov.reshape(N, 3, N, 3).transpose(0, 2, 1, 3).diagonal(axis1=0, axis2=1).T)
    want = 0.25 * (var[:-1] + var[1:] + 2 * off)
    np.testing.assert_allclose(xm[1:], 0.5 * (XS[:-1] + XS[1:]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(sm[1:] ** 2, want, rtol=1e-8)
    np.testing.assert_array_equal(xm[0], XS[0])


def _constant_acceleration(t, steps, a, q0):
    """Eq 33's forward Euler on one axis (state [q̇, q], the velocity first as in cdpr's), input a known, q
    measured to 1 µm: the filtered and smoothed x, σ and the lag-one cross-covariances."""
    N = t.size
    F = np.array([[1.0, 0.0], [0.0, 1.0]])
    Q, R = np.diag([1e-10, 1e-14]), np.array([1e-12])
    H = np.array([[0.0, 1.0]])
    XF, PF = np.empty((N, 2)), np.empty((N, 2, 2))
    preds = []
    x, P = np.array([0.0, q0]), np.diag([1.0, 1e-6])
    for k in range(N):
        if k:
            m, h = steps.substeps(k - 1)
            A, b = F.copy(), np.zeros(2)
            for _ in range(m):  # q += h q̇, q̇ += h a
                Ah = np.array([[1.0, 0.0], [h, 1.0]])
                A, b = Ah @ A, Ah @ b + np.array([h * a, 0.0])
            preds.append(Prediction(A @ x + b, A @ P @ A.T + m * Q, A))
            x, P = preds[-1].x, preds[-1].P
        y = q0 + 0.5 * a * t[k] ** 2
        x, P = ekf.kalman_update(x, P, H, np.array([y]) - H @ x, R)[:2]
        XF[k], PF[k] = x, P
    XS, PS, XC = XF.copy(), PF.copy(), np.zeros((N, 1))
    for k in range(N - 2, -1, -1):
        XS[k], PS[k], Ct = ekf.rts_step(XF[k], PF[k], preds[k], XS[k + 1], PS[k + 1])
        XC[k] = ekf.lag_one_diagonal(Ct, PS[k + 1], 1)
    return XS, np.sqrt(np.einsum("kii->ki", PS)), XC


def test_the_smoothed_velocity_at_the_sample_time_is_the_truth_under_constant_acceleration():
    """q = q0 + a t²/2 sampled at 500 Hz with a gap of 7 steps (sub-stepped): the q̇_k that eq 33's forward Euler
    fits is the truth half a step later (a Δt/2 = 1.3 mm/s here); the sample-time velocity is a t_k (exact for a
    constant a: the interpolation is linear in time, its error O(Δt²) ȧ)."""
    dt, a = 2e-3, 1.3
    dts = np.full(199, dt)
    dts[120] = 7 * dt
    t = np.concatenate([[0.0], np.cumsum(dts)])
    steps = ekf.Steps(dts, dts > 5 * dt, dt)
    XS, SS, XC = _constant_acceleration(t, steps, a, 0.4)
    late = slice(20, None)  # the prior's velocity (1 m/s) forgotten
    lead = steps.leads()
    np.testing.assert_allclose(XS[late, 0] - a * t[late], a * lead[late], rtol=0, atol=1e-9)  # a h/2 ahead
    assert np.min(a * lead[late]) > 1e-3
    v, sv = ekf.SampleTimeVelocity(t, steps, 1).part(0, XS, SS, XC)
    np.testing.assert_allclose(v[late, 0], a * t[late], rtol=0, atol=1e-9)
    assert np.all(sv[late, 0] <= np.maximum(SS[late, 0], SS[19:-1, 0]) * (1 + 1e-12))


def test_monte_carlo_nees_of_filter_and_smoother_is_inside_its_chi2_band():
    seeds, N = 25, 80
    nf, ns = [], []
    for seed in range(seeds):
        X, Y = _simulate(np.random.default_rng(100 + seed), N)
        XF, PF, XS, PS = _filter_smooth(Y)
        nf.append(metrics.nees(XF - X, PF))
        ns.append(metrics.nees(XS - X, PS))
    for v in (np.array(nf), np.array(ns)):  # per time step, averaged over the runs: χ²(3 × seeds)/seeds
        lo, hi = metrics.chi2_band(3 * seeds, 0.99)
        inside = np.mean((v.mean(axis=0) >= lo / seeds) & (v.mean(axis=0) <= hi / seeds))
        assert inside >= 0.95
        # the mean over time and runs: samples of one run are correlated, so count each run as one χ²(3)
        lo, hi = metrics.chi2_band(3 * seeds)
        assert lo / seeds <= v.mean() <= hi / seeds


def test_nees_is_the_solved_quadratic_form_and_nan_where_undefined():
    rng = np.random.default_rng(9)
    n = 2000
    a = rng.normal(size=(n, 3, 3)) * np.array([1e-3, 1e-2, 1.0])[:, None]  # scales of m, cm and 1
    P = a @ a.transpose(0, 2, 1) + 1e-9 * np.eye(3)
    P[: n // 2] += 1e-6 * rng.normal(size=(n // 2, 3, 3))  # not symmetric: the general inverse still
    e = rng.normal(size=(n, 3)) * 1e-3
    want = np.einsum("ij,ij->i", e, np.linalg.solve(P, e[..., None])[..., 0])
    got = metrics.nees(e, P)
    np.testing.assert_allclose(got, want, rtol=1e-9)  # round-off times cond(P) (≤ 1e5 here)
    np.testing.assert_allclose(metrics.nees(e[:1], np.diag([4.0, 1.0, 0.25])[None]),
                               [e[0, 0] ** 2 / 4 + e[0, 1] ** 2 + 4 * e[0, 2] ** 2], rtol=1e-15)
    e[0, 1], P[1, 2, 2], P[2] = np.nan, np.inf, 0.0  # a missing error, an infinite and a singular P
    assert np.isnan(metrics.nees(e[:3], P[:3])).all()
    assert np.isfinite(metrics.nees(e[3:], P[3:])).all()


def test_nis_consistency_of_chi2_samples():
    rng = np.random.default_rng(5)
    m = np.full(20000, 3)
    nis = rng.chisquare(3, m.size)
    c = metrics.nis_consistency(nis, m)
    assert c["mean_band"][0] <= c["mean"] <= c["mean_band"][1]
    assert abs(c["inside_fraction"] - 0.95) < 0.01
    c = metrics.nis_consistency(nis * 1e-3, m)  # the paper tuning's picture: far below its band
    assert c["mean"] < c["mean_band"][0] and c["inside_fraction"] < 0.01


def test_consistency_accumulator_coverage_and_nees_of_gaussian_errors():
    rng = np.random.default_rng(8)
    sig = np.array([1e-4, 2e-4, 3e-4])
    e = rng.normal(size=(30000, 3)) * sig
    acc = metrics.ConsistencyAccumulator(e.shape[0])
    cov = np.broadcast_to(np.diag(sig**2), (e.shape[0], 3, 3))
    acc.add(0, e[:10000], np.broadcast_to(sig, (10000, 3)), cov[:10000])
    acc.add(10000, e[10000:], np.broadcast_to(sig, (20000, 3)), cov[10000:])
    r = acc.result()
    for a in "xyz":
        assert abs(r["coverage_2sigma"][a] - 0.9545) < 0.01
        assert abs(r["sigma_over_rms"][a] - 1.0) < 0.02
    assert r["nees"]["mean_band"][0] <= r["nees"]["mean"] <= r["nees"]["mean_band"][1]


# ---- the cable robot: constraints and smoother, numpy against compiled ------------------------------------
SENSORS_LIKE = Tuning(q=Block4(7e-9, 6e-6, 2e-15, 1.4e-12), r=9.14e-6, p0=Block4(1e-4, 1e-1, 2.5e-5, 1e-2),
                      name="sensors-like", constraints=Constraints(1e-14, 1e-12))


def _moving(robot, N, seed=4):
    p = np.array([0.8, 0.9, 0.95])
    t, theta, effort = static_log(robot, p, N=N)
    rng = np.random.default_rng(seed)
    effort = effort + 0.02 * np.sin(np.outer(t, [3.0, 4.0, 5.0, 6.0])) + rng.normal(0, 3e-3, effort.shape)
    step = 2 * np.pi / 600
    theta = step * np.round((theta + 1e-3 * np.sin(np.outer(t, [2.0, 3.0, 4.0, 5.0]))) / step)
    return t, theta, effort, p  # a start on the manifold (see the test below)


@pytest.mark.parametrize("quant", [False, True], ids=["white-R", "repeat-R"])
@pytest.mark.parametrize("form", [Penalty(), UdwadiaKalaba(chi=500, phi=500), UdwadiaKalabaPhohomsiri(chi=500,
                                                                                                       phi=500)],
                         ids=["ekf-p", "ekf-uk", "ekf-ukp"])
def test_constrained_filter_and_smoother_numpy_equals_compiled(paper_robot, form, quant):
    """Both loops to 1e-8. The start is consistent with the angles: from a start off the manifold the first
    tight update amplifies round-off by ~H P0 Hᵀ / r_c (1e11 here), and neither loop is then reproducible
    to 1e-8 even against itself (x0 moved by one ulp moves the numpy result by 3e-9, the compiled one is 6e-8
    away)."""
    pytest.importorskip("numba")
    from cdpr_cli.core.estimators import ekf_fast

    r = paper_robot
    t, theta, effort, p0 = _moving(r, 300)
    tuning = replace(SENSORS_LIKE, quant_step=(2 * np.pi / 600,) * 4) if quant else SENSORS_LIKE
    cfg = FilterConfig(formulation=form, tuning=tuning, sensors=(0, 1, 2))
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    ref = ekf.run_filter(r, t, theta, effort, "torque", x0, cfg, record_cov=True)
    if quant:  # most readings of this slow log repeat: the repeat variance is what is compared
        white = ekf.run_filter(r, t, theta, effort, "torque", x0, replace(cfg, tuning=SENSORS_LIKE))
        assert np.mean(theta[1:, :3] == theta[:-1, :3]) > 0.5
        assert np.median(ref.sigma[:, r.s:r.s + 3] / white.sigma[:, r.s:r.s + 3]) > 1.5
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg, record_cov=True, chunk=97)
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-8)
    if quant:  # P stays wide at rest, where the tight constraint update amplifies round-off: 1e-8 of each column
        assert np.all(np.abs(fast.sigma - ref.sigma) <= 1e-8 * ref.sigma.max(axis=0))
    else:
        np.testing.assert_allclose(fast.sigma, ref.sigma, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=1e-8 * np.abs(ref.cov).max())
    # on the manifold: Φ ≈ 0, Φ_q q̇ ≈ 0, and P has no variance across it (H_c P H_cᵀ at the r_c level)
    g, H = ekf.constraint_residual(r, ref.x[-1])
    assert np.max(np.abs(g[:4])) < 1e-9 and np.max(np.abs(g[4:])) < 1e-8
    HPH = H @ ekf.unpack_upper(ref.cov[-1], 2 * r.s) @ H.T
    assert np.max(np.abs(np.diag(HPH))) < 1e-12
    sm_ref = ekf.rts_smooth(r, t, effort, "torque", cfg, ref)
    sm_fast = ekf_fast.rts_smooth_fast(r, t, effort, "torque", cfg, fast, chunk=61)
    np.testing.assert_allclose(sm_fast.x_smooth, sm_ref.x_smooth, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sm_fast.sigma_smooth, sm_ref.sigma_smooth, rtol=0, atol=1e-8 * sm_ref.sigma_smooth.max())
    # the last sample's smoothed estimate is its filtered one; earlier ones are at least as certain
    np.testing.assert_array_equal(sm_ref.x_smooth[-1, r.s:], ref.x[-1, r.s:])  # q̇: at its time (SampleTimeVelocity)
    assert np.all(sm_ref.sigma_smooth[:, r.s:r.s + 3] <= ref.sigma[:, r.s:r.s + 3] * (1 + 1e-9))


def test_unconstrained_tunings_are_unchanged_by_the_constraint_option(paper_robot):
    """The paper's filter (no [constraints]) and the same with constraints differ; without them it is eq 36–40."""
    r = paper_robot
    t, theta, effort, p0 = _moving(r, 60)
    cfg = FilterConfig(formulation=UdwadiaKalaba(), tuning=replace(SENSORS_LIKE, constraints=None), sensors=(0, 1, 2))
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    plain = ekf.run_filter(r, t, theta, effort, "torque", x0, cfg)
    cons = ekf.run_filter(r, t, theta, effort, "torque", x0, replace(cfg, tuning=SENSORS_LIKE))
    assert np.max(np.abs(ekf.phi(r, cons.x[:, r.s:]))) < 1e-3 * np.max(np.abs(ekf.phi(r, plain.x[:, r.s:])))


def test_repeat_weight_is_the_sawtooth_effective_sample_size():
    """ρ(u) = 1 − 6u(1 − u) is the rounding error's autocorrelation at a displacement of u steps (Monte Carlo
    over a uniform phase), and a repeated reading's weight is (1 − ρ)/(1 + ρ), capped at 1."""
    rng = np.random.default_rng(12)
    phase = rng.uniform(0, 1, 200_000)
    for u in (0.02, 0.1, 0.2):
        e0, e1 = np.round(phase) - phase, np.round(phase + u) - (phase + u)
        rho = np.mean(e0 * e1) / np.mean(e0 * e0)
        assert abs(rho - (1 - 6 * u * (1 - u))) < 0.01
        assert abs(ekf.repeat_weight(u) - (1 - rho) / (1 + rho)) < 0.01
    assert ekf.repeat_weight(0.0) == ekf.REPEAT_WEIGHT_MIN and ekf.repeat_weight(0.5) == 1.0
    r = np.array([1e-5, 1e-5, 2e-5])
    step = np.array([1e-2, 1e-2, 0.0])
    got = ekf.repeat_variance(r, step, np.array([True, False, True]), np.array([0.1, 0.1, 0.1]), 1e-3)
    q, u = 1e-4 / 12, 0.1 * 1e-3 / 1e-2
    w = (6 * u * (1 - u)) / (2 - 6 * u * (1 - u))
    np.testing.assert_allclose(got, [1e-5 + q * (1 / w - 1), 1e-5, 2e-5], rtol=1e-12)  # white where not repeated


def test_a_fresh_reading_carries_the_crossing_of_its_cell_boundary():
    """An angle moving u < 1 steps a sample, read rounded: where the count changed by one, the rounding error
    θ − y is uniform on the reachable part of the cell, mean −(1 − u)Δ/2 (moving up) and variance (uΔ)²/12
    (Monte Carlo over a uniform phase), which is what ekf.fresh_reading adds to ν and puts in R."""
    rng = np.random.default_rng(7)
    step = 2 * np.pi / 600
    for u in (0.1, 0.4, 0.8):
        th0 = rng.uniform(0, 50 * step, 400_000)
        th1 = th0 + u * step
        y0, y1 = step * np.round(th0 / step), step * np.round(th1 / step)
        fresh = np.isclose(y1 - y0, step)
        e = (th1 - y1)[fresh]
        assert abs(np.mean(e) - (-(1 - u) * step / 2)) < 0.01 * step
        assert abs(np.var(e) / ((u * step) ** 2 / 12) - 1) < 0.02
        r0 = step**2 / 12
        nu, r = ekf.fresh_reading(np.array([0.0, 0.0]), np.array([r0, r0]), np.array([step, step]),
                                  np.array([r0, r0]), np.array([step, -step]), np.array([u * step / 1e-3] * 2), 1e-3)
        np.testing.assert_allclose(nu, [-(1 - u) * step / 2, (1 - u) * step / 2], rtol=1e-12)
        np.testing.assert_allclose(r, [(u * step) ** 2 / 12] * 2, rtol=1e-9)
    # a repeat, a change of two steps, a fast angle (u ≥ 1) and an unquantised channel: the white reading
    nu, r = ekf.fresh_reading(np.zeros(4), np.full(4, 1e-5), np.array([step, step, step, 0.0]), np.full(4, 1e-5),
                              np.array([0.0, 2 * step, step, step]), np.array([1.0, 1.0, 20.0, 1.0]), 1e-3)
    np.testing.assert_array_equal(nu, np.zeros(4))
    np.testing.assert_array_equal(r, np.full(4, 1e-5))
    # a resolver's own noise stays: only R's rounding part shrinks (a fitted r_scale scales that part)
    nu, r = ekf.fresh_reading(np.zeros(1), np.array([r0 + 4e-6]), np.array([step]), np.array([r0]),
                              np.array([step]), np.array([0.5 * step / 1e-3]), 1e-3)
    np.testing.assert_allclose(r, [4e-6 + 0.25 * r0], rtol=1e-12)


def test_smoother_through_a_gap_numpy_equals_compiled(paper_robot):
    """A 50-sample hole in the log (a gap, predicted through in sub-steps by both passes), across a block
    boundary of the compiled backward pass: the two smoothers agree to 1e-8."""
    pytest.importorskip("numba")
    from cdpr_cli.core.estimators import ekf_fast

    r = paper_robot
    t, theta, effort, p0 = _moving(r, 360)
    keep = np.r_[0:100, 150:360]
    t, theta, effort = t[keep], theta[keep], effort[keep]
    cfg = FilterConfig(formulation=Penalty(), tuning=SENSORS_LIKE, sensors=(0, 1, 2))
    x0 = ekf.initial_state(r, p0, theta[0], cfg.sensors)
    ref = ekf.run_filter(r, t, theta, effort, "torque", x0, cfg, record_cov=True)
    assert ref.gaps.sum() == 1 and ref.gaps[100]
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg, record_cov=True, chunk=97)
    sm_ref = ekf.rts_smooth(r, t, effort, "torque", cfg, ref)
    sm_fast = ekf_fast.rts_smooth_fast(r, t, effort, "torque", cfg, fast, chunk=61)  # blocks 249…188, …, 66…5
    np.testing.assert_allclose(sm_fast.x_smooth, sm_ref.x_smooth, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sm_fast.sigma_smooth, sm_ref.sigma_smooth, rtol=0, atol=1e-8 * sm_ref.sigma_smooth.max())
    # the hole is where the smoother helps most: its σ there is below the filter's, which only predicted
    assert sm_ref.sigma_smooth[99, r.s] < ref.sigma[99, r.s] and sm_ref.sigma_smooth[100, r.s] < ref.sigma[100, r.s]
