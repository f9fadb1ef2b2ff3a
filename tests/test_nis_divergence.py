"""Innovation NIS far beyond its χ² bound stops `cdpr estimate` with the time; the sample logs never trip it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.stats import chi2

from cdpr_cli.cli import cli
from cdpr_cli.core.estimators.ekf import (
    CABLE_MISMATCH_M,
    NIS_FACTOR,
    NIS_FALSE_ALARM,
    calibrated_nis_limit,
    nis_divergence,
    windowed_nis,
)
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.estimate import EstimateConfig, run
from cdpr_cli.log import Log

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
WRAP = 16 * 2 * np.pi  # a 16-bit counter of a 4096 count/rev encoder wrapping: 16 turns


def _consistent(N=5000, m=3, dt=1e-3, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(N) * dt
    nis = rng.chisquare(m, N)
    nis[0] = np.nan  # row 0 is the initial state, no correction
    n_obs = np.full(N, m)
    n_obs[0] = 0
    return t, nis, n_obs


def test_windowed_sums_match_a_direct_loop():
    t, nis, n_obs = _consistent(N=400)
    t = t + np.random.default_rng(1).uniform(0, 3e-4, t.size).cumsum()  # uneven steps
    nis[100:110] = np.nan
    n_obs[100:110] = 0
    S, M, lo = windowed_nis(t, nis, n_obs, window=0.05)
    for k in (0, 5, 99, 105, 250, 399):
        inside = (t > t[k] - 0.05) & (t <= t[k])
        assert S[k] == pytest.approx(np.nansum(nis[inside]))
        assert M[k] == n_obs[inside].sum() and lo[k] == np.flatnonzero(inside)[0]


def test_a_consistent_filter_never_trips_even_without_the_margin():
    t, nis, n_obs = _consistent()
    assert nis_divergence(t, nis, n_obs) is None
    assert nis_divergence(t, nis, n_obs, factor=1.0) is None  # false-alarm 1e-12 per window
    assert nis_divergence(t, nis, n_obs, factor=1.0, false_alarm=0.5) is not None  # the bound is really used


def test_far_beyond_the_bound_is_reported_with_its_window_and_peak():
    t, nis, n_obs = _consistent()
    slow = nis.copy()
    slow[3000:] *= 3 * NIS_FACTOR  # from t = 3 s on: caught once the excess fills a third of the window
    ex = nis_divergence(t, slow, n_obs)
    assert ex is not None and 3.1 < ex.t_end < 3.3
    nis[3000:] *= 100 * NIS_FACTOR  # from t = 3 s on, innovations ~5000 σ: caught within a few samples
    ex = nis_divergence(t, nis, n_obs)
    assert ex is not None
    assert 3.0 <= ex.t_end < 3.01 and ex.t_start == pytest.approx(ex.t_end - 0.499) and 3.0 <= ex.t_peak <= ex.t_end
    assert ex.ratio > NIS_FACTOR and ex.bound == pytest.approx(chi2.isf(NIS_FALSE_ALARM, 1500) / 1500, rel=0.01)
    # the same excess on a single sample is weighed against the window's degrees of freedom
    t, nis, n_obs = _consistent()
    nis[3000] = 1e3
    assert nis_divergence(t, nis, n_obs) is None


def test_no_corrections_no_verdict():
    t, nis, n_obs = _consistent()
    assert nis_divergence(t, np.full_like(nis, np.nan), np.zeros_like(n_obs)) is None  # --open-loop
    assert nis_divergence(t[:0], nis[:0], n_obs[:0]) is None


@pytest.fixture(scope="module")
def wrapped_log(tmp_path_factory) -> Path:
    """The line sample with motor 1's angle jumping 16 turns at t = 1.5 s (an encoder counter wrap).

    One step in 3000 leaves the cable-speed check (99th percentile) silent: only the innovations see it.
    """
    log = read_log(SAMPLES / "line_encoder.mcap")
    theta = log.theta.copy()
    theta[log.t >= 1.5, 0] += WRAP
    path = tmp_path_factory.mktemp("wrap") / "wrapped.csv"
    write_log(Log(t=log.t, theta=theta, effort=log.effort, effort_kind=log.effort_kind, truth=log.truth,
                  motor_names=log.motor_names, robot_name=log.robot_name), path)
    return path


def test_cli_stops_on_the_wrapped_angle_with_its_time(wrapped_log, tmp_path):
    res = CliRunner().invoke(cli, ["estimate", str(wrapped_log), "--filter", "ekf-uk", "--tuning", "experiment",
                                   "-o", str(tmp_path / "run"), "-q"], catch_exceptions=False)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    line = lines[0]
    assert line.startswith(f"cdpr: error: {wrapped_log}: t=1.5 s: filter diverged: innovation NIS ")
    assert "χ² bound" in line and "hint:" in line and "Traceback" not in res.output
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("log, kw, margin", [
    ("calibration.mcap", {"tuning": "paper"}, 100),
    # the default sensors tuning on the encoder log (exact geometry): 0.98 per angle at most, 1/8600 of its
    # calibrated limit (8440); on the resolver logs that limit (2e7) is above the factor's
    ("line_encoder.mcap", {}, 100),
    ("circle_resolver.mcap", {}, 2),
    ("spiral_resolver.mcap", {}, 2),
    # the acceptance case furthest from its bound (measured 904 times it, 1/200 of the threshold)
    ("spiral_resolver.mcap", {"sensors": (1, 3), "tuning": "experiment"}, 100),
    # the default sensors tuning on a log with uncompensated Coulomb friction (0.18 N m, far above the stated
    # 0.01 N m model uncertainty): measured 6.8e4 times the bound, 1/2.9 of the threshold
    ("calibration.mcap", {}, 2),
])
def test_sample_logs_stay_far_below_the_threshold(log, kw, margin):
    from cdpr_cli.jobs import estimate

    cfg = EstimateConfig(log=str(SAMPLES / log), filter="ekf-p", **kw)
    r = run(cfg).result
    S, M, _ = windowed_nis(r.t, r.nis, r.n_obs)
    has = M > 0
    assert np.max(S[has] / chi2.isf(NIS_FALSE_ALARM, M[has])) < NIS_FACTOR / margin
    limit = estimate.prepare(cfg).nis_limit  # the calibrated limit: inf for the paper and experiment tunings
    assert np.isfinite(limit) == ("tuning" not in kw)
    assert np.max(S[has] / M[has]) < limit / margin


@pytest.mark.parametrize("block", [1, 7, 1000, 1 << 18])
def test_the_first_excess_does_not_depend_on_the_block_of_windows_tested(monkeypatch, block):
    import cdpr_cli.core.estimators.ekf as ekf

    t, nis, n_obs = _consistent(N=3000)
    nis[1700:1720] = 1e12  # a burst the model cannot explain
    nis[2500:2510] = 1e12  # and a later one: the first must be reported
    whole = nis_divergence(t, nis, n_obs)
    monkeypatch.setattr(ekf, "NIS_BLOCK", block)
    assert whole is not None and nis_divergence(t, nis, n_obs) == whole
    assert t[1700] - 0.2 <= whole.t_end <= t[1720] and whole.t_peak <= t[1720]


@pytest.mark.parametrize("block", [1, 7, 1000, 1 << 18])
def test_the_windows_a_block_at_a_time_are_the_whole_logs_to_the_bit(monkeypatch, block):
    """windowed_blocks builds the running sums a block at a time, carrying each into the next: every window's sums
    and first sample are windowed_nis's over the whole log, bit for bit (uncorrected and NaN samples included)."""
    import cdpr_cli.core.estimators.ekf as ekf

    t, nis, n_obs = _consistent(N=3000)
    rng = np.random.default_rng(5)
    nis = nis * rng.lognormal(0.0, 3.0, nis.size)  # sums whose round-off depends on the order of the additions
    nis[rng.integers(0, nis.size, 50)] = np.nan
    n_obs = n_obs.copy()
    n_obs[rng.integers(0, nis.size, 50)] = 0
    S, M, lo = windowed_nis(t, nis, n_obs)
    monkeypatch.setattr(ekf, "NIS_BLOCK", block)
    got = list(ekf.windowed_blocks(t, nis, n_obs))
    assert [a for a, *_ in got] == list(range(0, t.size, block))
    for i, arr in enumerate((S, M, lo)):
        assert np.array_equal(np.concatenate([g[1 + i] for g in got]), arr)


def test_the_calibrated_limit_is_the_nis_of_a_cable_length_mismatch():
    r, R = np.array([0.036, 0.02, 0.05]), np.array([9e-6, 4e-6, 1e-8])
    lim = calibrated_nis_limit(r, R)
    # per cable 8573, 62500 and 4e6 (a floor-like R): the median cable's
    assert CABLE_MISMATCH_M == 10e-3
    assert lim == pytest.approx((CABLE_MISMATCH_M / 0.02) ** 2 / 4e-6, rel=1e-15) == pytest.approx(62500, rel=1e-12)
    assert calibrated_nis_limit(r[:2], R[:2], mismatch=1e-3) == pytest.approx(
        0.5 * ((1e-3 / 0.036) ** 2 / 9e-6 + (1e-3 / 0.02) ** 2 / 4e-6), rel=1e-15)


def test_a_steady_excess_below_the_factor_is_caught_by_the_calibrated_limit_only():
    t, nis, n_obs = _consistent()
    steady = nis * 800  # innovations ~28 sigma throughout: far outside the band, 1/300 of the factor
    assert nis_divergence(t, steady, n_obs) is None
    ex = nis_divergence(t, steady, n_obs, per_angle_limit=500.0)
    assert ex is not None and ex.per_angle_limit == 500.0 and ex.nis_mean > 500.0
    assert nis_divergence(t, nis, n_obs, per_angle_limit=500.0) is None  # a consistent run never trips it
    assert ex.t_end >= 0.5  # not before a whole window (the initial transient)
    start = nis.copy()
    start[:100] *= 800  # a start far from the truth, converged within 0.1 s: no fault
    assert nis_divergence(t, start, n_obs, per_angle_limit=500.0) is None
    wrap = nis.copy()
    wrap[3000:] *= 100 * NIS_FACTOR  # the factor's own excess: reported as such, not as the calibrated limit
    ex = nis_divergence(t, wrap, n_obs, per_angle_limit=1e12)
    assert ex is not None and ex.per_angle_limit == float("inf")


def _wired_wrong(path: Path, kind: str) -> Path:
    log = read_log(SAMPLES / "line_encoder.mcap")
    theta, effort = log.theta.copy(), log.effort.copy()
    if kind == "angle sign of motor 2":
        theta[:, 1] *= -1
    elif kind == "motor 1 frozen":
        theta[:, 0] = theta[0, 0]
    elif kind == "current sign of motor 3":
        effort[:, 2] *= -1
    write_log(Log(t=log.t, theta=theta, effort=effort, effort_kind=log.effort_kind, truth=log.truth,
                  motor_names=log.motor_names, robot_name=log.robot_name), path)
    return path


@pytest.mark.parametrize("kind", ["angle sign of motor 2", "motor 1 frozen", "current sign of motor 3"])
def test_wiring_mistakes_past_no_checks_are_caught_under_the_calibrated_tuning(tmp_path, kind):
    """The confident wrong answers of issue 13 with the wiring checks off: the default sensors tuning's NIS says
    the angles stay more than 10 mm of cable from the model (22 and 25 mm for the frozen encoder and the current
    sign); the paper tuning's hand-set R (1e-3 rad², 0.0004-0.009 mean NIS) cannot tell, so its run of the frozen
    encoder passes."""
    bad = _wired_wrong(tmp_path / "bad.mcap", kind)
    res = CliRunner().invoke(cli, ["estimate", str(bad), "--no-checks", "--no-figures", "-q", "-o",
                                   str(tmp_path / "run")], catch_exceptions=False)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert lines[0].startswith(f"cdpr: error: {bad}: t=") and "filter diverged: innovation NIS " in lines[0]
    assert not (tmp_path / "run").exists()
    if kind != "angle sign of motor 2":  # (that one trips the χ² factor first, at t = 0.067 s)
        assert "innovations of more than 10 mm of cable length under the calibrated tuning" in lines[0]
    if kind == "motor 1 frozen":
        paper = CliRunner().invoke(cli, ["estimate", str(bad), "--no-checks", "--no-figures", "-q", "--tuning",
                                         "paper", "-o", str(tmp_path / "paper")], catch_exceptions=False)
        assert paper.exit_code == 0, paper.output
