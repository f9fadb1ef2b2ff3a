"""Time axes of real logs: order, duplicates, gaps, jitter (core) and the jobs' policy on them (ingest)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from cdpr_cli.config import load_robot
from cdpr_cli.core.checks.timeline import analyse, gap_mask, order, typical_peak_speed
from cdpr_cli.errors import CdprWarning, ConfigError, InputError
from cdpr_cli.ingest.timeline import check_cable_speeds, regularise
from cdpr_cli.log import Log


def _log(t, theta=None, source="dirty.csv") -> Log:
    t = np.asarray(t, dtype=float)
    if theta is None:
        theta = np.column_stack([np.arange(t.size) * 1e-3 + i for i in range(4)])
    return Log(t=t, theta=theta, effort=np.zeros_like(theta), source=source)


# ------------------------------------------------------------------------------------------------ core

def test_order_sorts_stably_and_keeps_the_first_of_each_time():
    t = np.array([0.0, 0.001, 0.003, 0.002, 0.003, 0.004, 0.004])
    od = order(t)
    np.testing.assert_array_equal(od.keep, [0, 1, 3, 2, 5])
    assert (od.n_backwards, od.first_backwards) == (1, 3)
    assert (od.n_duplicates, od.first_duplicate) == (2, 4)
    assert not od.is_identity
    assert np.all(np.diff(t[od.keep]) > 0)


def test_order_of_a_clean_axis_is_the_identity():
    t = np.arange(10) * 1e-3
    od = order(t)
    assert od.is_identity and od.first_backwards is None and od.first_duplicate is None
    np.testing.assert_array_equal(od.keep, np.arange(10))


def test_analyse_nominal_period_jitter_and_gaps():
    rng = np.random.default_rng(1)
    dt = 2e-3
    steps = dt + rng.uniform(-1e-4, 1e-4, 999)
    steps[400] = 20 * dt  # one gap of 20 periods
    t = np.concatenate([[0.0], np.cumsum(steps)])
    ax = analyse(t, gap_factor=5.0)
    assert ax.n_samples == 1000 and ax.duration == pytest.approx(t[-1] - t[0])
    assert ax.dt_nominal == pytest.approx(dt, rel=0.05)
    assert ax.rate_hz == pytest.approx(500.0, rel=0.05)
    assert ax.n_gaps == 1
    g = ax.gaps[0]
    assert g.index == 401 and g.t_start == t[400] and g.t_end == t[401]
    assert g.periods == pytest.approx(20.0, rel=0.05) and g.duration == pytest.approx(20 * dt)
    # jitter excludes the gap: uniform ±0.1 ms has RMS 0.1/√3 ms
    assert ax.jitter_rms == pytest.approx(1e-4 / np.sqrt(3), rel=0.15)
    assert 0.9e-4 < ax.jitter_max <= 2.1e-4
    assert ax.dt_max == pytest.approx(20 * dt) and ax.dt_min >= dt - 1e-4
    np.testing.assert_array_equal(np.flatnonzero(gap_mask(t, 5.0)), [400])
    assert analyse(t, gap_factor=25.0).n_gaps == 0


def test_analyse_degenerate_axes():
    one = analyse(np.array([1.0]))
    assert one.n_samples == 1 and one.n_gaps == 0 and np.isnan(one.dt_nominal) and np.isnan(one.rate_hz)
    assert gap_mask(np.array([0.0])).shape == (0,)


def test_typical_peak_speed_ignores_one_glitch_and_missing_values():
    t = np.arange(1001) * 1e-3
    v = np.column_stack([t * 2.0, t * 2.0, np.full(t.size, np.nan)])
    v[500, 1] += 1.0  # one encoder glitch: 1000 units/s for two steps
    v[300, 0] = np.nan
    sp = typical_peak_speed(t, v)
    assert sp[0] == pytest.approx(2.0) and sp[1] == pytest.approx(2.0) and np.isnan(sp[2])


# ---------------------------------------------------------------------------------------------- policy

def test_regularise_sorts_and_drops_with_warnings():
    t = [0.0, 0.001, 0.003, 0.002, 0.003, 0.004]
    log = _log(t)
    with pytest.warns(CdprWarning) as rec:
        reg = regularise(log)
    msgs = [str(w.message) for w in rec]
    assert len(msgs) == 2
    assert "dirty.csv" in msgs[0] and "backwards" in msgs[0] and "sample 4" in msgs[0] and "sorted" in msgs[0]
    assert "1 sample(s) repeat" in msgs[1] and "sample 5" in msgs[1]
    np.testing.assert_array_equal(reg.log.t, [0.0, 0.001, 0.002, 0.003, 0.004])
    # the rows travel with their times (theta of file row 3 is now row 2)
    np.testing.assert_array_equal(reg.log.theta[2], log.theta[3])
    assert reg.warnings == tuple(msgs)
    assert log.t[3] == 0.002  # the input log is not modified


def test_regularise_strict_refuses_backwards_time():
    with pytest.raises(InputError) as ei:
        regularise(_log([0.0, 0.002, 0.001]), strict=True)
    msg = str(ei.value)
    assert msg.startswith("dirty.csv: sample 3: sample time goes backwards") and "--strict" in msg


def test_regularise_strict_still_only_warns_about_duplicates():
    with pytest.warns(CdprWarning, match="repeat an earlier time"):
        reg = regularise(_log([0.0, 0.001, 0.001, 0.002]), strict=True)
    assert reg.log.n_samples == 3


def test_regularise_clean_log_is_untouched_and_silent():
    log = _log(np.arange(50) * 1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reg = regularise(log, warn_gaps=True)
    assert reg.log is log and reg.warnings == () and reg.axis.n_gaps == 0


def test_regularise_gap_warning_and_collect_only():
    t = np.concatenate([np.arange(100) * 1e-3, 0.5 + np.arange(100) * 1e-3])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reg = regularise(_log(t), warn_gaps=True, emit=False)
    assert reg.axis.n_gaps == 1
    (msg,) = reg.warnings
    assert "1 gap(s) longer than 5 nominal periods" in msg and "t=0.099 s" in msg and "without corrections" in msg


@pytest.mark.parametrize("factor", [1.0, 0.5, float("nan"), float("inf")])
def test_gap_factor_must_be_above_one(factor):
    with pytest.raises(ConfigError, match="--gap-factor"):
        regularise(_log([0.0, 0.001]), gap_factor=factor)


def test_cable_speeds_detect_degrees_read_as_radians():
    robot = load_robot(None)
    t = np.arange(2001) * 1e-3
    # the circle sample's speeds: up to 25 rad/s, 0.9 m/s of cable
    rad = np.column_stack([4.0 * np.sin(2 * np.pi * t + i) for i in range(4)])
    log = _log(t, rad)
    speeds = check_cable_speeds(log, robot, rad)
    assert np.all(speeds < 2.0)
    deg = np.degrees(rad)
    with pytest.raises(InputError) as ei:
        check_cable_speeds(_log(t, deg), robot, deg)
    msg = str(ei.value)
    assert msg.startswith("dirty.csv: sample ") and "m/s" in msg and "--angle-unit deg" in msg
    # a hundred times too fast is not degrees: the hint says so
    with pytest.raises(InputError, match="check the angle unit"):
        check_cable_speeds(_log(t, rad * 1000), robot, rad * 1000)
