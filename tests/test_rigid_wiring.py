"""The wiring checks on rigid platforms (issue 25 item 2): a short simulated log of the planar and the spatial robot
with one motor's angle sign flipped, two motors swapped, a whole-turn offset, a frozen encoder or an upper cable's
current sign flipped is named, and the estimate refuses it in one line (``--no-checks`` lets it through); the clean
log raises nothing."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.checks import calibrated_angles, suspicions
from cdpr_cli.jobs.estimate import rigid_robot
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
# (robot file, trajectory, duration, samples kept: a stretch of the motion in which the cables move decimetres)
CASES = {"planar": (ROBOTS / "planar4.toml", "line", None, slice(100, 300)),
         "spatial": (ROBOTS / "spatial8.toml", "circle", 0.5, slice(100, 250))}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request, tmp_path_factory):
    """(kind, robot file, the clean log)."""
    kind = request.param
    robot, traj, duration, cut = CASES[kind]
    tmp = tmp_path_factory.mktemp(f"wiring-{kind}")
    simulate(SimulateConfig(output=str(tmp / "full.mcap"), trajectory=traj, robot=str(robot), duration=duration,
                            rate=200.0, friction=False))
    return kind, robot, read_log(tmp / "full.mcap").slice(cut)


def _miswired(log, how: str):  # noqa: ANN001, ANN202 - a Log
    th = np.array(log.theta, dtype=float)
    if how == "sign":
        th[:, 1] = -th[:, 1]
    elif how == "swap":
        th[:, [0, 1]] = th[:, [1, 0]]
    elif how == "turns":
        th[:, 3] += 2.0 * np.pi
    elif how == "frozen":
        th[60:, 2] = th[60, 2]
    elif how == "effort":
        eff = np.array(log.effort, dtype=float)
        eff[:, 0] = -eff[:, 0]
        return replace(log, effort=eff)
    return replace(log, theta=th)


def _found(robot_file: Path, log) -> list[str]:  # noqa: ANN001 - a Log
    robot = rigid_robot(str(robot_file))
    return suspicions(log, robot, calibrated_angles(log, robot.cables))


def test_clean_log_raises_nothing(case):
    _, robot, log = case
    assert _found(robot, log) == []


@pytest.mark.parametrize(("how", "words"), [
    ("sign", "motor 2 (motor2) looks sign-flipped"),
    ("swap", "motors 1 and 2 (motor1, motor2)"),
    ("turns", "motor 4 (motor4) looks offset by +1 whole turn(s)"),
    ("frozen", "motor 3 (motor3)'s encoder looks frozen"),
    ("effort", "motor 1 (motor1)'s current looks sign-flipped"),  # (an upper cable: a slack one's can pass unseen)
])
def test_miswired_motor_named(case, how, words):
    """The first suspicion names the motor(s) and the fix (the planar frame's swap of 1, 2 mirrors 3, 4: both
    named)."""
    _, robot, log = case
    found = _found(robot, _miswired(log, how))
    assert found and words in found[0], found
    if how == "sign":
        assert "angle_sign = -1" in found[0]


def test_estimate_refuses_then_no_checks(case, tmp_path):
    """`cdpr estimate` refuses the sign-flipped log in one line naming the motor and --no-checks; with --no-checks
    the wiring is not judged (the run goes on past it, to the first sample's FK)."""
    kind, robot, log = case
    bad = tmp_path / "bad.mcap"
    write_log(_miswired(log, "sign"), bad)
    res = CliRunner().invoke(cli, ["estimate", str(bad), "--robot", str(robot), "--no-figures", "-o",
                                   str(tmp_path / "out")])
    assert res.exit_code != 0
    line = [x for x in res.output.splitlines() if "error" in x]
    assert len(line) == 1 and "motor 2 (motor2) looks sign-flipped" in line[0] and "--no-checks" in line[0], res.output
    assert not (tmp_path / "out").exists()
    if kind == "planar":  # (a spatial run costs seconds more)
        res = CliRunner().invoke(cli, ["estimate", str(bad), "--robot", str(robot), "--no-checks", "--no-figures",
                                       "-o", str(tmp_path / "out")])
        # past the wiring check, the next guard finds the flipped angle's lengths fit no pose: its own one line
        line = [x for x in res.output.splitlines() if "error" in x]
        assert res.exit_code == 2 and len(line) == 1 and "looks sign-flipped" not in res.output, res.output
        assert "forward kinematics finds no pose at the first sample" in line[0]


def test_inspect_lists_them(case, tmp_path):
    """`cdpr inspect LOG --robot RIGID.toml` shows the suspicion (and none on the clean log)."""
    _, robot, log = case
    write_log(log, tmp_path / "clean.mcap")
    write_log(_miswired(log, "swap"), tmp_path / "bad.mcap")
    clean = CliRunner().invoke(cli, ["inspect", str(tmp_path / "clean.mcap"), "--robot", str(robot)])
    assert clean.exit_code == 0 and "suspect" not in clean.output, clean.output
    bad = CliRunner().invoke(cli, ["inspect", str(tmp_path / "bad.mcap"), "--robot", str(robot)])
    assert bad.exit_code == 0 and "suspect: motors 1 and 2 (motor1, motor2)" in bad.output, bad.output
