"""A wiring diagnosis that a symmetry of the frame makes ambiguous names every candidate and says it cannot tell
(issue 24, item 3): on the paper's rectangle the x-mirror maps cables 1↔2 and 3↔4, so a log whose motors 1 and 2
are exchanged (angles and efforts: the motor order) is exactly as consistent as one whose 3 and 4 are."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_robot
from cdpr_cli.core.checks import wiring
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.log import Log

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
SAMPLE_LOGS = ["line_encoder.mcap", "circle_resolver.mcap", "spiral_resolver.mcap", "calibration.mcap"]


def _exchanged(log: Log, i: int, j: int, *, efforts: bool) -> Log:
    cols = list(range(log.n_motors))
    cols[i], cols[j] = cols[j], cols[i]
    return Log(t=log.t, theta=log.theta[:, cols], effort=log.effort[:, cols] if efforts else log.effort,
               effort_kind=log.effort_kind, t0_ns=log.t0_ns, motor_names=log.motor_names, robot_name=log.robot_name)


@pytest.mark.parametrize("name", SAMPLE_LOGS)
def test_a_mirror_pair_is_named_with_its_twin(name):
    robot = load_robot(SAMPLES / "robot.toml")
    bad = _exchanged(read_log(SAMPLES / name), 0, 1, efforts=True)
    found = wiring.suspicions(robot, bad.t, bad.theta, bad.effort, bad.effort_kind)
    assert [(s.kind, s.candidates) for s in found] == [("ambiguous", (("swap", (1, 2)), ("swap", (3, 4))))], \
        [s.detail for s in found]
    assert found[0].detail.startswith("motors 1 and 2 (motor1, motor2) or motors 3 and 4 (motor3, motor4) look "
                                      "swapped: ")
    assert "the log cannot tell which" in found[0].detail and found[0].after_m < wiring.RESIDUAL_FLOOR_M


@pytest.mark.parametrize("name", SAMPLE_LOGS)
def test_angles_alone_exchanged_are_still_told_apart(name):
    """Only the angles exchanged: the efforts are the real motors', and the held tensions pick the real pair."""
    robot = load_robot(SAMPLES / "robot.toml")
    bad = _exchanged(read_log(SAMPLES / name), 2, 3, efforts=False)
    found = wiring.suspicions(robot, bad.t, bad.theta, bad.effort, bad.effort_kind)
    assert [(s.kind, s.motors) for s in found] == [("swap", (3, 4))], [s.detail for s in found]


def test_estimate_refuses_the_mirror_pair_in_one_line_naming_both(tmp_path):
    bad = tmp_path / "swapped.mcap"
    write_log(_exchanged(read_log(SAMPLES / "line_encoder.mcap"), 0, 1, efforts=True), bad)
    res = CliRunner().invoke(cli, ["estimate", str(bad), "--robot", str(SAMPLES / "robot.toml"), "-o",
                                   str(tmp_path / "o"), "-q"])
    assert res.exit_code == 2
    assert res.stderr.count("\n") == 1 and res.stderr.startswith(
        f"cdpr: error: {bad}: motors 1 and 2 (motor1, motor2) or motors 3 and 4 (motor3, motor4) look swapped")
    assert "cannot tell which" in res.stderr and not (tmp_path / "o").exists()
