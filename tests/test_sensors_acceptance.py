"""The sensors tuning and the RTS smoother on the sample line log against the simulator's truth (issue 12).

What these hold is what is reached (README "Calibrated uncertainty"): the sensors tuning against the paper
tuning's RMS, the NIS in its band, the smoother against the filter, and the honest σ of the velocities.
The position σ is still overconfident (coverage 0.57–0.66, σ/RMS 0.12–0.25): a quantised encoder at rest
repeats one rounding error, which a white-noise R cannot express; the test states the measured level so a
change either way is seen.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import pytest

from cdpr_cli.jobs.estimate import EstimateConfig, run

LINE = str(Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.mcap")
FILTERS = ("ekf-p", "ekf-uk", "ekf-ukp")
AXES = "xyz"


@cache
def metrics(flt: str, tuning: str, smoother: str = "none") -> dict:
    return run(EstimateConfig(log=LINE, filter=flt, sensors=(1, 2, 3), tuning=tuning, smoother=smoother)).metrics


def _ratio(a: dict, b: dict, key: str) -> dict[str, float]:
    return {ax: a[key]["rms"][ax] / b[key]["rms"][ax] for ax in AXES}


@pytest.mark.parametrize("flt", FILTERS)
def test_sensors_tuning_beats_the_paper_tuning(flt):
    s, p = metrics(flt, "sensors", "rts"), metrics(flt, "paper")
    vel = _ratio(s, p, "velocity_error")
    pos = _ratio(s, p, "position_error")
    assert all(v <= 0.65 for v in vel.values()), vel  # measured 0.34–0.62
    # EKF-P 0.39 / 0.40 / 0.60; EKF-UK/UKP 0.63 / 0.70 / 0.84 (the paper tuning's UK is the better one)
    assert all(v <= (0.62 if flt == "ekf-p" else 0.86) for v in pos.values()), pos


@pytest.mark.parametrize("flt", FILTERS)
def test_innovations_are_consistent(flt):
    m = metrics(flt, "sensors", "rts")
    nis = m["nis"]
    assert 0.3 * 3 <= nis["mean"] <= 2 * 3  # measured 2.50 (the paper tuning: 2.7e-4)
    assert nis["inside_fraction"] > 0.8
    assert metrics(flt, "paper")["nis"]["mean"] < metrics(flt, "paper")["nis"]["mean_band"][0]


@pytest.mark.parametrize("flt", FILTERS)
def test_sigma_is_honest_for_velocities_and_measured_for_positions(flt):
    c = metrics(flt, "sensors", "rts")["consistency"]
    for ax in AXES:
        assert 0.68 <= c["velocity"]["coverage_2sigma"][ax] <= 0.995  # measured 0.70–0.75
        assert 0.5 <= c["position"]["coverage_2sigma"][ax] <= 0.995  # measured 0.57–0.66 (goal 0.7)
        assert 0.25 <= c["velocity"]["sigma_over_rms"][ax] <= 2.5  # measured 0.30–0.48
        assert c["position"]["sigma_over_rms"][ax] >= 0.1  # measured 0.12–0.25 (goal 0.4)
    paper = metrics(flt, "paper")["consistency"]["position"]["sigma_over_rms"]
    assert all(v > 1e3 for v in paper.values())  # the paper tuning's σ: thousands of times the error


@pytest.mark.parametrize("flt", FILTERS)
def test_smoother_improves_on_the_filter(flt):
    m = metrics(flt, "sensors", "rts")
    pos = _ratio(m["smoothed"], m, "position_error")
    vel = _ratio(m["smoothed"], m, "velocity_error")
    assert sum(pos.values()) / 3 <= 0.8 and sum(vel.values()) / 3 <= 0.7, (pos, vel)  # 0.68 and 0.69
    assert max(pos.values()) < 1 and max(vel.values()) < 1
