"""The compiled EKF (cdpr_cli.core.estimators.ekf_fast) against the numpy reference
(cdpr_cli.core.estimators.ekf.run_filter).

Every field of EstimateResult is compared over the three formulations × {paper, exact} Jacobian ×
{no, Coulomb} friction compensation × {closed, open} loop, on a resting log (noise, masked angles, a
gap) and a moving one (projection-model truth from the simulator's plant, currents as input).

Tolerance: 1e-8 (state, absolute; σ, tension, NIS relative) or ten times the reference's own
round-off spread, whichever is larger. The spread is measured: the reference run again from x0 moved
by one ulp per entry. For the paper Jacobian it stays near 1e-9 (penalty, cond(M̄) ≈ 4.5e10) or
1e-11 (UK, UKP); the exact Jacobian's central differences (h = 1e-7) amplify round-off so much that
the reference moves by up to ~1e-3 (penalty) / ~1e-5 (UK, UKP) under that one-ulp change, and no
other implementation can agree with it more closely than it agrees with itself. Budget: ~35 s
including numba's first compilation (the cache makes later runs ~15 s).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("numba")

from test_ekf import PAPER, holding, static_log  # noqa: E402

from cdpr_cli.core.estimators import ekf_fast  # noqa: E402
from cdpr_cli.core.estimators.ekf import (  # noqa: E402
    BaumgarteUnstable,
    FilterConfig,
    FilterDivergence,
    _tension,
    initial_state,
    run_filter,
    tension_sigma,
)
from cdpr_cli.core.mechanics.formulations import Penalty, Projection, UdwadiaKalaba, UdwadiaKalabaPhohomsiri  # noqa: E402
from cdpr_cli.core.simulation.simulate import MotorFriction, Plant, motor_state  # noqa: E402

SENSORS = (0, 1, 3)
FORMS = [Penalty(), UdwadiaKalaba(), UdwadiaKalabaPhohomsiri()]
GRID = [(f, j, c, o) for f in FORMS for j in ("paper", "exact") for c in ("none", "coulomb") for o in (False, True)]
STEPS = {"paper": 200, "exact": 40}  # the numpy exact Jacobian costs ~2 ms per step


def _static(robot, N, rng):
    """Resting robot, noisy angles and torques, a wrong start, masked angles and a 12 ms gap."""
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(robot, p, N=N)
    theta = theta + rng.normal(0, 1e-3, theta.shape)
    effort = effort + rng.normal(0, 0.02, effort.shape)
    theta[N // 4 : N // 4 + 3, 1] = np.nan
    theta[N // 3, :] = np.nan
    t = t.copy()
    t[N // 2 :] += 0.011
    return t, theta, effort, "torque", p + 0.004


def _moving(robot, N, rng):
    """The simulator's projection-model plant under torques wobbling around a static balance; currents."""
    dt = 1e-3
    p0 = np.array([0.8, 0.9, 0.95])
    t = np.arange(N) * dt
    tau = holding(robot, p0) + 0.03 * np.sin(2 * np.pi * np.outer(t, [1.0, 1.5, 2.0, 2.5]))
    P, V = Plant(robot, MotorFriction.of(robot, coulomb=False)).integrate(p0, np.zeros(3), tau[:-1], dt, 10)
    theta, _ = motor_state(robot, P, V)
    theta = theta + rng.normal(0, 1e-3, theta.shape)
    theta[N // 2, 0] = np.nan
    return t, theta, tau / robot.torque_constant, "current", p0 - 0.003


@pytest.fixture(scope="module")
def logs(paper_robot):
    rng = np.random.default_rng(11)
    return {(kind, jac): make(paper_robot, STEPS[jac], rng)
            for kind, make in (("static", _static), ("moving", _moving)) for jac in STEPS}


def _rel(a, b):
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.max(np.abs(a[ok] - b[ok]) / np.abs(a[ok]), initial=0.0))


def _diffs(a, b):
    return {"x": float(np.max(np.abs(a.x - b.x))), "sigma": _rel(a.sigma, b.sigma),
            "tension": _rel(a.tension, b.tension), "tension_sigma": _rel(a.tension_sigma, b.tension_sigma),
            "nis": _rel(a.nis, b.nis),
            "log_det_s": float(np.nanmax(np.abs(a.log_det_s - b.log_det_s), initial=0.0))}  # log: absolute


@pytest.mark.parametrize("kind", ["static", "moving"])
@pytest.mark.parametrize(("form", "jac", "fric", "open_loop"), GRID,
                         ids=lambda v: v.name if hasattr(v, "name") else str(v))
def test_same_estimates_as_the_numpy_reference(paper_robot, logs, kind, form, jac, fric, open_loop):
    r = paper_robot
    t, theta, effort, effort_kind, p0 = logs[kind, jac]
    cfg = FilterConfig(formulation=form, tuning=PAPER, sensors=SENSORS, jacobian=jac, friction_comp=fric,
                       open_loop=open_loop)
    x0 = initial_state(r, p0, theta[0], SENSORS)
    ref = run_filter(r, t, theta, effort, effort_kind, x0, cfg)
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, effort_kind, x0, cfg)
    ulp = x0 + np.spacing(x0) * np.where(np.arange(x0.size) % 2, 1.0, -1.0)
    spread = _diffs(ref, run_filter(r, t, theta, effort, effort_kind, ulp, cfg))
    for name, d in _diffs(ref, fast).items():
        assert d <= max(1e-8, 10.0 * spread[name]), (name, d, spread[name])
    np.testing.assert_array_equal(fast.t, ref.t)
    np.testing.assert_array_equal(fast.n_obs, ref.n_obs)
    np.testing.assert_array_equal(fast.gaps, ref.gaps)
    np.testing.assert_array_equal(np.isnan(fast.nis), np.isnan(ref.nis))
    np.testing.assert_array_equal(np.isnan(fast.log_det_s), np.isnan(ref.nis))
    assert not np.isnan(fast.tension).any() and not np.isnan(fast.tension_sigma).any() and fast.n == ref.n
    assert np.isnan(fast.predict_s[0]) and np.isnan(fast.correct_s[0])
    assert np.all(fast.predict_s[1:] > 0) and np.all(fast.correct_s[1:] >= 0)
    if kind == "static":
        assert fast.gaps.sum() == 1 and (open_loop or fast.n_obs.min() == 0)


def test_chunks_carry_the_state_exactly(paper_robot, logs):
    r = paper_robot
    t, theta, effort, effort_kind, p0 = logs["moving", "paper"]
    cfg = FilterConfig(formulation=UdwadiaKalabaPhohomsiri(), tuning=PAPER, sensors=SENSORS)
    x0 = initial_state(r, p0, theta[0], SENSORS)
    calls = []
    whole = ekf_fast.run_filter_fast(r, t, theta, effort, effort_kind, x0, cfg)
    parts = ekf_fast.run_filter_fast(r, t, theta, effort, effort_kind, x0, cfg, calls.append, chunk=37)
    for name in ("x", "sigma", "tension", "tension_sigma", "nis", "log_det_s", "n_obs", "gaps"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
    # one report per part, every sample once (each part holds the samples whose tension is known)
    assert calls[:-1] == [37] * (len(calls) - 1) and 1 <= calls[-1] <= 38 and sum(calls) == len(t)
    untimed = ekf_fast.run_filter_fast(r, t, theta, effort, effort_kind, x0, cfg, timed=False)
    assert np.all(np.isnan(untimed.predict_s)) and np.all(np.isnan(untimed.correct_s))
    np.testing.assert_array_equal(untimed.x, whole.x)


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
@pytest.mark.parametrize("bad", ["unit", "inf", "nan"])
def test_divergence_is_raised_at_the_same_time(paper_robot, form, bad):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p, N=300)
    effort = effort * 1e6 if bad == "unit" else effort.copy()
    if bad != "unit":
        effort[120, 1] = np.inf if bad == "inf" else np.nan
    cfg = FilterConfig(formulation=form, tuning=PAPER, sensors=(0, 1, 2))
    x0 = initial_state(r, p, theta[0], cfg.sensors)
    with pytest.raises(FilterDivergence) as ref, np.errstate(all="ignore"):
        run_filter(r, t, theta, effort, "torque", x0, cfg)
    with pytest.raises(FilterDivergence) as fast:
        ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg, chunk=100)
    assert (fast.value.what, fast.value.t) == (ref.value.what, ref.value.t)
    assert ("workspace" in ref.value.what) == (bad == "unit")


def test_refusals_are_the_reference_ones(paper_robot):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p, N=50, dt=2e-3)
    cfg = FilterConfig(formulation=UdwadiaKalaba(chi=1e3, phi=1e3), tuning=PAPER, sensors=(0, 1, 2))
    x0 = initial_state(r, p, theta[0], cfg.sensors)
    with pytest.raises(BaumgarteUnstable) as ref:
        run_filter(r, t, theta, effort, "torque", x0, cfg)
    with pytest.raises(BaumgarteUnstable) as fast:
        ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg)
    assert str(fast.value) == str(ref.value) and "chi=1000" in str(fast.value)
    t_bad = t.copy()
    t_bad[10] = t_bad[9]
    with pytest.raises(ValueError, match=r"not strictly increasing at sample 10 \(t=0\.018 s\)"):
        ekf_fast.run_filter_fast(r, t_bad, theta, effort, "torque", x0, cfg)
    proj = FilterConfig(formulation=Projection(), tuning=PAPER, sensors=(0, 1, 2))
    assert not ekf_fast.supports(proj) and ekf_fast.supports(cfg)
    with pytest.raises(ValueError, match="no formulation 'projection'"):
        ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, proj)


def test_single_sample_log(paper_robot):
    r = paper_robot
    p = np.array([0.7, 1.0, 0.9])
    t, theta, effort = static_log(r, p, N=1)
    cfg = FilterConfig(formulation=Penalty(), tuning=PAPER, sensors=(0, 1, 2))
    x0 = initial_state(r, p, theta[0], cfg.sensors)
    ref = run_filter(r, t, theta, effort, "torque", x0, cfg)
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, "torque", x0, cfg)
    np.testing.assert_array_equal(fast.x, ref.x)
    np.testing.assert_allclose(fast.tension, ref.tension, rtol=1e-12)


def test_tension_of_a_rank_deficient_constraint_jacobian_is_the_minimum_norm_one(paper_robot):
    """A zero-length cable (end-effector on its exit point) zeroes a row of Φ_q: lstsq's branch."""
    r = paper_robot
    K = ekf_fast.kernels()
    n, s = r.n, r.s
    x = np.zeros(2 * s)
    x[:3] = [0.1, -0.2, 0.05]
    x[s : s + 3] = r.exit_points[0]
    x[s + 3 :] = (np.linalg.norm(r.exit_points[0] - r.exit_points, axis=1) - r.l0) / r.winch_radius
    tau = holding(r, np.array([0.7, 1.0, 0.9]))
    mdl = ekf_fast._model(K, r, "torque")  # as iter_filter_fast builds it (torque inputs)
    ten, tsig = np.full((1, n), np.nan), np.zeros((1, n))
    K._tension(x, tau, np.eye(2 * s), np.zeros(0), mdl, K.tension_work(n, 0), ten, tsig, 0)
    ref = _tension(r, x, tau)
    assert ref[0] == 0.0 and ten[0, 0] == 0.0
    np.testing.assert_allclose(ten[0], ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    # λ is then a least-squares solution: no derivative, in both engines
    assert np.all(np.isnan(tsig)) and np.all(np.isnan(tension_sigma(r, x, tau, np.eye(2 * s))))


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.name)
@pytest.mark.parametrize("where", ["inside", "on-an-exit-point"])
def test_generalised_inverse_is_the_formulations_own(paper_robot, form, where):
    """W of each formulation (penalty Bᵀ(I/α + BBᵀ)⁻¹, UK pinv, UKP N Bᵀ) as the kernels build it: from BBᵀ's
    solve when B is well conditioned, from the SVD path when a zero-length cable zeroes a row of Φ_q."""
    from cdpr_cli.core.mechanics.model import phi_q

    r = paper_robot
    K = ekf_fast.kernels()
    n, s = r.n, r.s
    x = np.zeros(2 * s)
    p = np.array([0.7, 1.0, 0.9]) if where == "inside" else r.exit_points[0]
    x[s : s + 3] = p
    x[s + 3 :] = (np.linalg.norm(p - r.exit_points, axis=1) - r.l0) / r.winch_radius
    ws = K.transition_work(n)
    K._geometry(x, s, r.exit_points, r.winch_radius, r.l0, ws.Pq3, ws.pqm, ws.ph)
    w = 1.0 / np.sqrt(r.mass_diag)
    c1, c2, c3 = form.coefficients()
    if form.name == "penalty":
        K._damped_pinv(ws.Pq3, ws.pqm, w, 1.0 / c3, ws.Vn, ws.piv, ws.Ms, ws.Bp)
    else:
        K._uk_q(ws.Pq3, ws.pqm, w, form.name == "ukp", ws.G, ws.Vn, ws.sig, ws.Bp, ws.Ms, ws.piv)
    ref = form.gen_inverse(phi_q(r, x[s:]) * w)
    if where != "inside":  # Φ_q's zero row: BBᵀ singular; pinv's column for it vanishes
        assert np.abs(ref[:, 0]).max() <= 1e-12 * np.abs(ref).max()
    np.testing.assert_allclose(ws.Bp, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_importing_needs_no_numba_and_a_missing_numba_is_a_clear_error():
    code = (
        "import sys\n"
        "import cdpr_cli.core.estimators.ekf_fast as f\n"
        "assert 'numba' not in sys.modules\n"
        "sys.modules['numba'] = None\n"
        "try:\n"
        "    f.kernels()\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "needs numba: pip install numba" in out


@pytest.mark.parametrize("chunk", [1, 2, 1000, 10**9])
def test_stream_parts_tile_the_log_with_the_same_bits(paper_robot, logs, chunk):
    r = paper_robot
    t, theta, effort, effort_kind, p0 = logs["moving", "paper"]
    t, theta, effort = t[:301], theta[:301], effort[:301]
    cfg = FilterConfig(formulation=Penalty(), tuning=PAPER, sensors=SENSORS, friction_comp="coulomb")
    x0 = initial_state(r, p0, theta[0], SENSORS)
    whole = ekf_fast.run_filter_fast(r, t, theta, effort, effort_kind, x0, cfg, chunk=10**9)
    parts = list(ekf_fast.iter_filter_fast(r, t, theta, effort, effort_kind, x0, cfg, chunk=chunk))
    starts = [s for s, _ in parts]
    ends = [s + p.t.shape[0] for s, p in parts]
    assert starts[0] == 0 and ends[-1] == len(t) and starts[1:] == ends[:-1]
    for name in ("t", "x", "sigma", "tension", "nis", "log_det_s", "n_obs", "gaps"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for _, p in parts]), getattr(whole, name))
    tp = np.concatenate([p.predict_s for _, p in parts])
    assert np.isnan(tp[0]) and np.all(np.isfinite(tp[1:])) and np.all(tp[1:] < 0.1)  # seconds, not ticks


def test_tension_sigma_with_the_input_torque_sigma_is_the_numpy_one(paper_robot, logs):
    """σ_T with a tuning that states the input torque's σ (the sensors' tuning does): both terms, both engines."""
    from dataclasses import replace

    r = paper_robot
    t, theta, effort, effort_kind, p0 = logs["moving", "paper"]
    tuning = replace(PAPER, torque_sigma=(0.01, 0.02, 0.015, 0.01))
    cfg = FilterConfig(formulation=UdwadiaKalabaPhohomsiri(), tuning=tuning, sensors=SENSORS)
    x0 = initial_state(r, p0, theta[0], SENSORS)
    ref = run_filter(r, t, theta, effort, effort_kind, x0, cfg)
    fast = ekf_fast.run_filter_fast(r, t, theta, effort, effort_kind, x0, cfg)
    bare = run_filter(r, t, theta, effort, effort_kind, x0, replace(cfg, tuning=PAPER))
    np.testing.assert_allclose(fast.tension_sigma, ref.tension_sigma, rtol=1e-9)
    assert np.all(ref.tension_sigma > bare.tension_sigma)  # the input's part adds to the state's
