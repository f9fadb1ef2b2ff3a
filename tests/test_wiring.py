"""Wiring checks (cdpr_cli.core.checks.wiring): each mistake of issue 13 on the sample logs and on a 5-cable robot,
named with the right motor, and no suspicion on any correct log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_robot, robot_to_toml
from cdpr_cli.core.checks import wiring
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate
from cdpr_cli.log import Log

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_logs"
SAMPLE_LOGS = ["line_encoder.mcap", "circle_resolver.mcap", "spiral_resolver.mcap", "calibration.mcap"]


def _pentagon() -> Robot:
    ang = np.deg2rad([0, 70, 150, 215, 290])
    a = np.column_stack([1.2 * np.cos(ang), 1.1 * np.sin(ang), [2.0, 2.1, 1.9, 2.05, 2.0]])
    return Robot(name="pentagon", mass=2.2, exit_points=a, winch_radius=[0.03, 0.035, 0.04, 0.03, 0.032],
                 motor_inertia=[4e-4, 5e-4, 6e-4, 4.5e-4, 5.5e-4], l0=[1.8, 1.7, 1.9, 1.75, 1.85],
                 home=[0.0, 0.0, 1.0], viscous_friction=[1e-3] * 5, torque_constant=[0.1] * 5)


@pytest.fixture(scope="module")
def pentagon_log(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("pentagon")
    robot = d / "pentagon.toml"
    robot.write_text(robot_to_toml(_pentagon()))
    log = d / "circle.mcap"
    simulate(SimulateConfig(output=str(log), trajectory="circle", robot=str(robot), duration=4.0, min_tension=2.0))
    return log, robot


def _cases(robot: Robot, log: Log) -> dict[str, tuple[np.ndarray, np.ndarray, str, tuple[int, ...]]]:
    """name -> (angles, efforts, expected kind, expected motors), each one mistake made on a correct log."""
    th = (log.theta - robot.angle_offset) / robot.angle_sign
    e = log.effort
    out = {}
    a = th.copy()
    a[:, 1] *= -1
    out["angle sign of motor 2"] = (a, e, "angle_sign", (2,))
    a = th.copy()
    a[:, [0, 1]] = a[:, [1, 0]]
    out["motors 1 and 2 swapped"] = (a, e, "swap", (1, 2))
    a = th.copy()
    a[:, 0] += 3 * 2 * np.pi
    out["motor 1 three turns off"] = (a, e, "turns", (1,))
    a = th.copy()
    a[:, 0] = a[0, 0]
    out["motor 1 frozen"] = (a, e, "frozen", (1,))
    a = th.copy()
    a[th.shape[0] // 2:, 3] = a[th.shape[0] // 2, 3]
    out["motor 4 frozen half way"] = (a, e, "frozen", (4,))
    f = e.copy()
    f[:, 2] *= -1
    out["current sign of motor 3"] = (th, f, "effort_sign", (3,))
    return out


@pytest.mark.parametrize("name", SAMPLE_LOGS)
def test_no_suspicion_on_the_sample_logs(name):
    robot = load_robot(SAMPLES / "robot.toml")
    log = read_log(SAMPLES / name)
    th = (log.theta - robot.angle_offset) / robot.angle_sign
    assert wiring.suspicions(robot, log.t, th, log.effort, log.effort_kind) == []


@pytest.mark.parametrize("name", SAMPLE_LOGS)
def test_each_mistake_on_the_sample_logs_names_its_motor(name):
    robot = load_robot(SAMPLES / "robot.toml")
    log = read_log(SAMPLES / name)
    for case, (th, e, kind, motors) in _cases(robot, log).items():
        found = wiring.suspicions(robot, log.t, th, e, log.effort_kind)
        assert [(s.kind, s.motors) for s in found] == [(kind, motors)], (case, [s.detail for s in found])
        if found[0].after_m is not None:  # the fix brings the residual back to the clean log's
            assert found[0].after_m < wiring.RESIDUAL_FLOOR_M < found[0].before_m


@pytest.mark.parametrize("name", SAMPLE_LOGS)
def test_a_diagonal_swap_on_the_rectangle_is_seen_by_the_force_balance(name):
    """l₁² + l₃² = l₂² + l₄² on a rectangle: the FK residual is blind to it, the force balance is not (quasi-static
    on the slow encoder log, with the accelerations on the resolver logs)."""
    robot = load_robot(SAMPLES / "robot.toml")
    log = read_log(SAMPLES / name)
    th = log.theta.copy()
    th[:, [0, 2]] = th[:, [2, 0]]
    rows = wiring.sample_rows(th.shape[0])
    assert wiring.fk_residual(robot, robot.cable_lengths(th[rows])) < wiring.RESIDUAL_FLOOR_M
    found = wiring.suspicions(robot, log.t, th, log.effort, log.effort_kind)
    assert [(s.kind, s.motors) for s in found] == [("swap", (1, 3))], [s.detail for s in found]


def test_savitzky_golay_derivatives_of_a_cubic_are_exact():
    t = np.linspace(0.0, 2.0, 201)
    y = np.column_stack([t**3 - 2 * t, 0.5 * t**2])
    d1, d2 = wiring._savgol(y, 21, 1, t[1] - t[0]), wiring._savgol(y, 21, 2, t[1] - t[0])
    inner = slice(10, -10)
    np.testing.assert_allclose(d1[inner], np.column_stack([3 * t**2 - 2, t])[inner], rtol=0, atol=1e-9)
    np.testing.assert_allclose(d2[inner], np.column_stack([6 * t, np.ones_like(t)])[inner], rtol=0, atol=1e-7)
    assert np.isnan(d1[:10]).all() and np.isnan(d2[-10:]).all()


def test_each_mistake_on_a_five_cable_robot_names_its_motor(pentagon_log):
    log_path, robot_path = pentagon_log
    robot = load_robot(robot_path)
    log = read_log(log_path)
    th = (log.theta - robot.angle_offset) / robot.angle_sign
    assert wiring.suspicions(robot, log.t, th, log.effort, log.effort_kind) == []
    cases = _cases(robot, log)
    a = th.copy()
    a[:, [0, 2]] = a[:, [2, 0]]
    cases["motors 1 and 3 swapped"] = (a, log.effort, "swap", (1, 3))
    for case, (th_bad, e, kind, motors) in cases.items():
        found = wiring.suspicions(robot, log.t, th_bad, e, log.effort_kind)
        assert [(s.kind, s.motors) for s in found] == [(kind, motors)], (case, [s.detail for s in found])


def test_estimate_refuses_with_the_fix_and_inspect_lists_it(tmp_path):
    log = read_log(SAMPLES / "line_encoder.mcap")
    theta = log.theta.copy()
    theta[:, 1] *= -1
    bad = tmp_path / "flipped.mcap"
    write_log(Log(t=log.t, theta=theta, effort=log.effort, effort_kind=log.effort_kind, motor_names=log.motor_names,
                  robot_name=log.robot_name, t0_ns=log.t0_ns), bad)
    robot = str(SAMPLES / "robot.toml")
    res = CliRunner().invoke(cli, ["estimate", str(bad), "--robot", robot, "-o", str(tmp_path / "o"), "-q"])
    assert res.exit_code == 2
    assert res.stderr.startswith(f"cdpr: error: {bad}: motor 2 (motor2) looks sign-flipped: residual 0.309 m → ")
    assert res.stderr.endswith("mm with angle_sign = -1 in the robot file (cable[2]) (hint: fix it, or estimate "
                               "anyway with --no-checks)\n")
    assert not (tmp_path / "o").exists()
    res = CliRunner().invoke(cli, ["inspect", str(bad), "--robot", robot])
    assert res.exit_code == 0
    assert [x for x in res.stdout.splitlines() if x.startswith("suspect:")] == [
        f"suspect: {s}" for s in wiring.suspicions(load_robot(robot), log.t, theta, log.effort, log.effort_kind)
        for s in [s.detail]]
    res = CliRunner().invoke(cli, ["estimate", str(bad), "--robot", robot, "-o", str(tmp_path / "o"), "-q",
                                   "--no-checks", "--tuning", "paper", "--no-figures"])
    assert res.exit_code == 0, res.stderr


def test_negative_tension_stretches_are_measured_across_parts():
    acc = wiring.NegativeTensions(2)
    t = np.arange(0, 10, 0.5)  # 20 samples
    ten = np.ones((20, 2))
    ten[4:15, 1] = -1.0  # t = 2.0 .. 7.0 s
    ten[18:, 0] = -1.0  # t = 9.0 .. 9.5 s, still going at the end
    for a in range(0, 20, 6):  # parts of 6 samples: the stretch crosses two part boundaries
        acc.add(t[a:a + 6], ten[a:a + 6])
    np.testing.assert_allclose(acc.longest, [0.5, 5.0])
    np.testing.assert_allclose(acc.where, [9.0, 2.0])
