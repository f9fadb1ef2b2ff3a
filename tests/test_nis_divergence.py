"""Innovation NIS far beyond its χ² bound stops `cdpr estimate` with the time; the sample logs never trip it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.stats import chi2

from cdpr_cli.cli import cli
from cdpr_cli.core.ekf import NIS_FACTOR, NIS_FALSE_ALARM, nis_divergence, windowed_nis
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
    # the acceptance case furthest from its bound (measured 904 times it, 1/200 of the threshold)
    ("spiral_resolver.mcap", {"sensors": (1, 3), "tuning": "experiment"}, 100),
    # the default sensors tuning on a log with uncompensated Coulomb friction (0.18 N m, far above the stated
    # 0.01 N m model uncertainty): measured 6.8e4 times the bound, 1/2.9 of the threshold
    ("calibration.mcap", {}, 2),
])
def test_sample_logs_stay_far_below_the_threshold(log, kw, margin):
    r = run(EstimateConfig(log=str(SAMPLES / log), filter="ekf-p", **kw)).result
    S, M, _ = windowed_nis(r.t, r.nis, r.n_obs)
    has = M > 0
    assert np.max(S[has] / chi2.isf(NIS_FALSE_ALARM, M[has])) < NIS_FACTOR / margin


@pytest.mark.parametrize("block", [1, 7, 1000, 1 << 18])
def test_the_first_excess_does_not_depend_on_the_block_of_windows_tested(monkeypatch, block):
    import cdpr_cli.core.ekf as ekf

    t, nis, n_obs = _consistent(N=3000)
    nis[1700:1720] = 1e12  # a burst the model cannot explain
    nis[2500:2510] = 1e12  # and a later one: the first must be reported
    whole = nis_divergence(t, nis, n_obs)
    monkeypatch.setattr(ekf, "NIS_BLOCK", block)
    assert whole is not None and nis_divergence(t, nis, n_obs) == whole
    assert t[1700] - 0.2 <= whole.t_end <= t[1720] and whole.t_peak <= t[1720]
