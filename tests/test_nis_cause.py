"""A NIS warning names a cause the log supports (issue 24, item 3): swaps a symmetry of the frame hides from the
wiring checks are flagged from a few times the band; Coulomb friction is blamed only when the efforts show it;
otherwise the geometry and the tuning. The paper's correct logs stay clean."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_robot
from cdpr_cli.core.checks import wiring
from cdpr_cli.errors import CdprWarning
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.checks import NIS_WARN_FACTOR, SWAP_NIS_FACTOR, warn_inconsistent
from cdpr_cli.log import Log

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
SAMPLE_LOGS = ["line_encoder.mcap", "circle_resolver.mcap", "spiral_resolver.mcap", "calibration.mcap"]
BAND = (3.9, 4.1)  # the χ² band of the mean NIS of 4 angles over a 3 s log at 1 kHz


def _exchanged(log: Log, i: int, j: int) -> Log:
    """Motors i and j (0-based) exchanged in the log, angles with efforts: the log's motor order is wrong (the
    same as their exit points exchanged in the robot file)."""
    cols = list(range(log.n_motors))
    cols[i], cols[j] = cols[j], cols[i]
    return Log(t=log.t, theta=log.theta[:, cols], effort=log.effort[:, cols], effort_kind=log.effort_kind,
               t0_ns=log.t0_ns, truth=log.truth, motor_names=log.motor_names, robot_name=log.robot_name,
               source=log.source, metadata=log.metadata)


def _warned(log: Log, robot, factor: float, friction_comp: str = "none") -> str | None:
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        msg = warn_inconsistent(log, robot, {"mean": factor * BAND[1], "mean_band": BAND}, friction_comp)
    assert [str(w.message) for w in seen if issubclass(w.category, CdprWarning)] == ([] if msg is None else [msg])
    return msg


@pytest.mark.parametrize("name", ["line_encoder.mcap", "circle_resolver.mcap"])
def test_a_diagonal_pair_exchanged_with_its_efforts_is_named_with_its_twin(name):
    robot = load_robot(SAMPLES / "robot.toml")
    log = read_log(SAMPLES / name)
    bad = _exchanged(log, 0, 2)
    th = bad.theta
    assert wiring.suspicions(robot, bad.t, th, bad.effort, bad.effort_kind) == []  # the wiring checks cannot see it
    s = wiring.symmetric_swaps(robot, bad.t, th, bad.effort, bad.effort_kind)
    assert s is not None and s.candidates == (("swap", (1, 3)), ("swap", (2, 4)))
    msg = _warned(bad, robot, 4.4)  # as measured on the line log: NIS 18.2 for a band topping at 4.1
    assert msg is not None and "motors 1 and 3 (motor1, motor3) or motors 2 and 4 (motor2, motor4) may be exchanged" \
        in msg and "the log cannot tell which pair" in msg and "friction" not in msg
    assert _warned(bad, robot, 0.9 * SWAP_NIS_FACTOR) is None  # innovations that fit: nothing to suspect


@pytest.mark.parametrize("name", SAMPLE_LOGS)
def test_no_symmetric_swap_is_suspected_on_a_correct_log(name):
    robot = load_robot(SAMPLES / "robot.toml")
    log = read_log(SAMPLES / name)
    assert wiring.symmetric_swaps(robot, log.t, log.theta, log.effort, log.effort_kind) is None


def test_friction_is_blamed_only_where_the_efforts_show_it(tmp_path):
    robot = load_robot(SAMPLES / "robot.toml")
    line = read_log(SAMPLES / "line_encoder.mcap")  # simulated without friction
    circle = read_log(SAMPLES / "circle_resolver.mcap")  # with the robot file's friction and its ripple
    assert wiring.friction_seen(robot, line.t, line.theta, line.effort, line.effort_kind) is False
    assert wiring.friction_seen(robot, circle.t, circle.theta, circle.effort, circle.effort_kind) is True
    high = 2 * NIS_WARN_FACTOR
    msg = _warned(circle, robot, high)
    assert "the efforts show the Coulomb friction the robot file states (up to 0.18 N m)" in msg
    assert "--friction-comp coulomb subtracts it" in msg
    # a geometry error on a log without friction (a 2 % winch radius): geometry and tuning, no friction
    wrong = tmp_path / "winch.toml"
    wrong.write_text((SAMPLES / "robot.toml").read_text().replace("winch_radius = 0.036", "winch_radius = 0.03672"))
    msg = _warned(line, load_robot(wrong), high)
    assert msg.endswith("; check the robot file's geometry (exit points, l0, winch radii), its mass, the effort units "
                        "and the tuning"), msg
    msg = _warned(line, robot, high, "coulomb")  # compensating friction the log does not have
    assert "the efforts fit better without the robot file's Coulomb friction (0.18 N m) than with it" in msg
    assert _warned(line, robot, 0.9 * NIS_WARN_FACTOR) is None


def _estimate(log: Path, out: Path, *options: str):
    res = CliRunner().invoke(cli, ["estimate", str(log), "--no-figures", "-q", "-o", str(out), *options])
    assert res.exit_code == 0, res.output
    return res.stderr, json.loads((out / "metrics.json").read_text())


@pytest.mark.parametrize("sensors", ["1,2,3,4", "1,2,3", "1,3"])
def test_the_correct_line_log_stays_clean_and_its_swap_is_flagged(tmp_path, sensors):
    err, m = _estimate(SAMPLES / "line_encoder.mcap", tmp_path / "ok", "--sensors", sensors)
    assert err == "" and m["warnings"] == [], (err, m["warnings"])
    if sensors == "1,3":  # two angles: the swap raises NIS to 1.8 times its band only, not flagged
        return
    bad = tmp_path / "swapped.mcap"
    write_log(_exchanged(read_log(SAMPLES / "line_encoder.mcap"), 0, 2), bad)
    err, m = _estimate(bad, tmp_path / "bad", "--sensors", sensors)
    assert m["position_error"]["rms"]["x"] > 0.1  # 178 mm: a confident wrong answer ...
    lines = [w for w in m["warnings"] if "mean NIS" in w]
    assert len(lines) == 1 and "motors 1 and 3 (motor1, motor3) or motors 2 and 4" in lines[0], m["warnings"]
    assert err.count("\n") == 1  # ... now said, in one line


def test_angles_alone_exchanged_are_named_as_one_pair():
    """The wiring checks refuse this one by the force balance (0.31 of the weight, just above their 0.3 floor); the
    NIS check names it too, as one pair: the efforts are the real motors' and pick it."""
    robot = load_robot(SAMPLES / "robot.toml")
    log = read_log(SAMPLES / "line_encoder.mcap")
    th = log.theta[:, [2, 1, 0, 3]]
    s = wiring.symmetric_swaps(robot, log.t, th, log.effort, log.effort_kind)
    assert (s.kind, s.motors) == ("swap", (1, 3)) and "(their angles: the encoder wiring)" in s.detail, s.detail
