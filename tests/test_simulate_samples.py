"""The committed sample_logs/: consistent truth, the documented settings, and up to date with the simulator.

Budget: about 5 s (reads the five logs, re-simulates the 3 s line).
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from approx import assert_close

from cdpr_cli.config import load_robot, robot_from_dict, tomllib
from cdpr_cli.core.simulation.simulate import phi_of
from cdpr_cli.ingest import read_log
from cdpr_cli.jobs.simulate import SimulateConfig, run

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LOGS = ("line_encoder.mcap", "line_encoder.csv", "circle_resolver.mcap", "spiral_resolver.mcap", "calibration.mcap")


@pytest.fixture(scope="module")
def logs():
    return {name: read_log(SAMPLES / name) for name in LOGS}


def _true_robot(log):
    return robot_from_dict(tomllib.loads(log.metadata["true_robot_toml"]))


def test_sample_logs_are_small_and_the_robot_is_the_papers():
    assert sum(p.stat().st_size for p in SAMPLES.iterdir()) < 20e6
    assert (SAMPLES / "robot.toml").read_bytes() == (SAMPLES.parent / "cdpr_cli/robots/paper.toml").read_bytes()


@pytest.mark.parametrize("name", LOGS)
def test_sample_truth_is_consistent_and_taut(logs, name):
    log = logs[name]
    true = _true_robot(log)
    assert np.abs(phi_of(true, log.truth.p, log.truth.theta)).max() <= 1e-9
    assert log.truth.tension.min() > 0
    assert np.all(log.truth.p[:, 2] < true.exit_points[:, 2].min())


def test_sample_settings_are_the_documented_ones(logs, paper_robot):
    opts = {k: json.loads(v.metadata["simulate_settings"])["options"] for k, v in logs.items()}
    line = opts["line_encoder.mcap"]
    assert (line["trajectory"], line["sensor"], line["ppr"], line["rate"], line["friction"]) == \
        ("line", "encoder", 150, 1000.0, False)
    assert line["calibration_error_mm"] == 0.0
    for name, traj in (("circle_resolver.mcap", "circle"), ("spiral_resolver.mcap", "spiral"),
                       ("calibration.mcap", "waypoints")):
        o = opts[name]
        assert (o["trajectory"], o["sensor"], o["rate"], o["friction"], o["calibration_error_mm"]) == \
            (traj, "resolver", 500.0, True, 1.0)
    # the three §5 logs are of one true robot, off the nominal one by about 1 mm
    trues = {logs[n].metadata["true_robot_toml"] for n in ("circle_resolver.mcap", "spiral_resolver.mcap",
                                                           "calibration.mcap")}
    assert len(trues) == 1
    true = _true_robot(logs["calibration.mcap"])
    d = np.concatenate([(true.exit_points - paper_robot.exit_points).ravel(), true.l0 - paper_robot.l0])
    assert 0.3e-3 < np.sqrt(np.mean(d**2)) < 3e-3
    nominal = robot_from_dict(tomllib.loads(logs["circle_resolver.mcap"].metadata["nominal_robot_toml"]))
    np.testing.assert_array_equal(nominal.exit_points, load_robot(SAMPLES / "robot.toml").exit_points)


def test_csv_twin_equals_the_mcap(logs):
    a, b = logs["line_encoder.mcap"], logs["line_encoder.csv"]
    for key in ("t", "theta", "effort"):
        assert np.array_equal(getattr(a, key), getattr(b, key))
    for key in ("p", "v", "theta", "omega", "tension"):
        assert np.array_equal(getattr(a.truth, key), getattr(b.truth, key))


def test_line_sample_is_reproduced_from_its_recorded_options(logs, tmp_path):
    """Re-simulating with the options stored in the log gives the same log, to round-off."""
    log = logs["line_encoder.mcap"]
    options = json.loads(log.metadata["simulate_settings"])["options"]
    assert set(options) == {f.name for f in fields(SimulateConfig)} - {"output"}
    again = run(SimulateConfig(output=str(tmp_path / "again.mcap"), **options)).log
    hint = " (a change of the simulator? then run bash sample_logs/regenerate.sh)"
    # cdpr's own: the time axis, and the encoders' quantised counts (600 a turn: a count flips only if a true
    # angle lies within round-off of a count boundary, about 1e-13 a sample)
    assert np.array_equal(again.t, log.t), "t" + hint
    assert np.array_equal(again.theta, log.theta), "theta (quantised counts)" + hint
    # computed floats: equal to round-off (numpy, scipy and BLAS releases order their sums differently)
    assert_close(again.effort, log.effort, what="effort" + hint)
    for key in ("p", "v", "theta", "omega", "tension"):
        assert_close(getattr(again.truth, key), getattr(log.truth, key), what=f"truth.{key}" + hint)
    assert again.metadata == log.metadata
