"""`cdpr simulate` end to end (CliRunner) and the simulate job: files, metadata, reproducibility, errors.

Budget: about 15 s (short motions: --duration 0.8 on the line, rests of 0.5 s).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_robot, robot_from_dict, robot_to_toml, tomllib
from cdpr_cli.ingest import read_log
from cdpr_cli.jobs.simulate import SimulateConfig, read_waypoints, run

FAST = ["--duration", "0.8"]


def _invoke(*args: str):
    return CliRunner().invoke(cli, ["simulate", *args], catch_exceptions=False)


@pytest.fixture(scope="module")
def line_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    out = {}
    for ext in ("mcap", "csv"):
        path = d / f"line.{ext}"
        res = _invoke("--trajectory", "line", *FAST, "--no-friction", "-o", str(path))
        assert res.exit_code == 0, res.output
        out[ext] = (path, res)
    return out


@pytest.mark.parametrize("ext", ["mcap", "csv"])
def test_line_log_reads_back_with_truth(line_files, ext):
    path, res = line_files[ext]
    log = read_log(path)
    assert log.has_truth and log.n_motors == 4 and log.effort_kind == "current"
    assert log.n_samples == 1801  # 0.5 s + 0.8 s + 0.5 s at 1 kHz, both ends included
    np.testing.assert_allclose(np.diff(log.t), 1e-3, atol=1e-12)
    np.testing.assert_allclose(log.truth.p[0], [0.89, 0.84, 0.95], atol=1e-12)
    np.testing.assert_allclose(log.truth.p[-1], [1.0, 1.0, 1.5], atol=2e-3)
    assert log.truth.tension.min() > 0
    step = 2 * np.pi / 600
    np.testing.assert_allclose(log.theta / step, np.round(log.theta / step), atol=1e-6)
    # stdout: the summary, machine-readable "key: value" lines
    summary = dict(line.split(": ", 1) for line in res.stdout.strip().splitlines())
    assert summary["samples"] == "1801" and summary["trajectory"] == "line"
    assert float(summary["max_abs_phi_m2"]) <= 1e-9
    assert float(summary["min_tension_n"].split()[0]) == pytest.approx(log.truth.tension.min(), rel=1e-3)


def test_mcap_and_csv_carry_the_same_log(line_files):
    a, b = read_log(line_files["mcap"][0]), read_log(line_files["csv"][0])
    for key in ("t", "theta", "effort"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    for key in ("p", "v", "theta", "omega", "tension"):
        assert np.array_equal(getattr(a.truth, key), getattr(b.truth, key)), key
    assert a.metadata == b.metadata


def test_metadata_records_true_robot_and_settings(line_files, paper_robot):
    log = read_log(line_files["mcap"][0])
    true = robot_from_dict(tomllib.loads(log.metadata["true_robot_toml"]))
    np.testing.assert_array_equal(true.exit_points, paper_robot.exit_points)  # no calibration error asked
    settings = json.loads(log.metadata["simulate_settings"])
    assert settings["options"]["trajectory"] == "line" and settings["options"]["friction"] is False
    assert settings["integration"]["substeps"] == 10
    assert settings["angle_sensor"] == {"kind": "encoder", "ppr": 150, "counts_per_rev": 600,
                                        "step_rad": 2 * np.pi / 600}
    assert "output" not in settings["options"]  # the file does not depend on where it was written


def test_same_seed_gives_the_same_file_other_seed_other_noise(tmp_path):
    files = []
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        path = tmp_path / f"{name}.mcap"
        assert _invoke("--sensor", "resolver", *FAST, "--seed", seed, "-q", "-o", str(path)).exit_code == 0
        files.append(path)
    assert files[0].read_bytes() == files[1].read_bytes()
    a, c = read_log(files[0]), read_log(files[2])
    assert not np.array_equal(a.theta, c.theta) and not np.array_equal(a.effort, c.effort)


def test_calibration_error_changes_the_true_geometry(tmp_path, paper_robot):
    res = run(SimulateConfig(output=str(tmp_path / "cal.mcap"), sensor="resolver", duration=0.8,
                             calibration_error_mm=2.0, seed=1))
    log = read_log(tmp_path / "cal.mcap")
    true = robot_from_dict(tomllib.loads(log.metadata["true_robot_toml"]))
    d = np.concatenate([(true.exit_points - paper_robot.exit_points).ravel(), true.l0 - paper_robot.l0])
    assert 1e-3 < np.sqrt(np.mean(d**2)) < 3e-3  # 16 draws of N(0, (2 mm)^2)
    nominal = robot_from_dict(tomllib.loads(log.metadata["nominal_robot_toml"]))
    np.testing.assert_array_equal(nominal.l0, paper_robot.l0)
    # the truth is the true robot's: its angles are consistent with the true l0, not the nominal one
    l_true = np.linalg.norm(log.truth.p[:, None, :] - true.exit_points, axis=-1)
    np.testing.assert_allclose(true.l0 + true.winch_radius * log.truth.theta, l_true, atol=1e-12)
    assert res.summary["max_abs_phi_m2"] <= 1e-9


def test_quiet_prints_nothing(tmp_path):
    res = _invoke(*FAST, "--no-friction", "-q", "-o", str(tmp_path / "q.mcap"))
    assert res.exit_code == 0 and res.stdout == "" and res.stderr == ""


WAYPOINTS_TOML = """
start = [0.845, 0.8875, 0.95]
rest = 0.2
[[waypoint]]
p = [1.0, 1.0, 1.1]
duration = 0.8
dwell = 0.1
[[waypoint]]
p = [0.7, 0.8, 1.0]
duration = 0.8
"""


def test_waypoints_from_toml_and_csv_agree(tmp_path):
    toml_path = tmp_path / "w.toml"
    toml_path.write_text(WAYPOINTS_TOML)
    csv_path = tmp_path / "w.csv"
    csv_path.write_text("# two points\nx,y,z,duration,dwell\n1.0,1.0,1.1,0.8,0.1\n0.7,0.8,1.0,0.8,0\n")
    home = load_robot().home
    a, b = read_waypoints(toml_path, home), read_waypoints(csv_path, home)
    for key in ("start", "points", "durations", "dwell"):
        np.testing.assert_allclose(getattr(a, key), getattr(b, key))
    assert a.rest == 0.2 and b.rest == 0.5 and a.rpy is None and b.rpy is None
    out = tmp_path / "w.mcap"
    res = _invoke("--trajectory", "waypoints", "--waypoints", str(toml_path), "-q", "-o", str(out))
    assert res.exit_code == 0, res.output
    log = read_log(out)
    assert log.duration == pytest.approx(0.2 + 0.8 + 0.1 + 0.8 + 0.2)
    np.testing.assert_allclose(log.truth.p[-1], [0.7, 0.8, 1.0], atol=2e-3)


def _error(res) -> str:
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cdpr: error: "), res.stderr
    return lines[0]


def test_waypoint_above_the_exit_points_is_refused(tmp_path):
    wp = tmp_path / "high.csv"
    wp.write_text("x,y,z,duration\n0.8,0.9,2.0,2\n")
    out = tmp_path / "high.mcap"
    msg = _error(_invoke("--trajectory", "waypoints", "--waypoints", str(wp), "-o", str(out)))
    assert str(wp) in msg and "leaves the workspace" in msg and "t = " in msg
    assert not out.exists() and not list(tmp_path.glob(".high.mcap*"))


def test_absurd_acceleration_is_refused_naming_time_and_cable(tmp_path):
    msg = _error(_invoke("--duration", "0.1", "-o", str(tmp_path / "x.mcap")))
    assert "t = " in msg and "cable " in msg and "minimum tension 5 N" in msg and "--duration" in msg
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("args, expect", [
    (["--rate", "0"], "--rate: must be a positive number"),
    (["--ppr", "0"], "--ppr"),
    (["--duration", "-1"], "--duration: must be a positive"),
    (["--current-noise", "-0.1"], "--current-noise"),
    (["--calibration-error", "-1"], "--calibration-error"),
    (["--min-tension", "0"], "--min-tension"),
    (["--trajectory", "waypoints"], "--waypoints: --trajectory waypoints needs a file"),
    (["--waypoints", "w.toml"], "--waypoints: given with --trajectory line"),
    (["--robot", "no_such_robot.toml"], "no_such_robot.toml: no such file"),
])
def test_bad_options_are_one_line_errors(tmp_path, args, expect):
    msg = _error(_invoke(*args, "-o", str(tmp_path / "x.mcap")))
    assert expect in msg


def test_bad_output_paths(tmp_path):
    assert "extension '.txt'" in _error(_invoke("-o", str(tmp_path / "x.txt")))
    assert "output directory does not exist" in _error(_invoke("-o", str(tmp_path / "no" / "x.mcap")))


@pytest.mark.parametrize("text, expect", [
    ("x,y,duration\n1,1,1\n", "is not x,y,z,duration"),
    ("x,y,z,duration\n1,1,1\n", "line 2: 3 values"),
    ("x,y,z,duration\n1,1,a,1\n", "line 2: z 'a' is not a number"),
    ("x,y,z,duration\n1,1,1,0\n", "line 2: duration must be positive"),
    ("x,y,z,duration\n", "no waypoint after the header"),
])
def test_bad_waypoint_csv(tmp_path, text, expect):
    wp = tmp_path / "w.csv"
    wp.write_text(text)
    msg = _error(_invoke("--trajectory", "waypoints", "--waypoints", str(wp), "-o", str(tmp_path / "x.mcap")))
    assert expect in msg and str(wp) in msg


def test_bad_waypoint_toml(tmp_path):
    wp = tmp_path / "w.toml"
    wp.write_text("[[waypoint]]\np = [1.0, 1.0]\nduration = 1.0\n")
    msg = _error(_invoke("--trajectory", "waypoints", "--waypoints", str(wp), "-o", str(tmp_path / "x.mcap")))
    assert str(wp) in msg and "waypoint[1].p" in msg


def test_robot_without_torque_constant_logs_torques(tmp_path, paper_robot):
    text = "\n".join(line for line in robot_to_toml(paper_robot).splitlines() if "torque_constant" not in line)
    robot_file = tmp_path / "r.toml"
    robot_file.write_text(text)
    out = tmp_path / "t.csv"
    assert _invoke("--robot", str(robot_file), *FAST, "--no-friction", "-q", "-o", str(out)).exit_code == 0
    log = read_log(out)
    assert log.effort_kind == "torque"
    assert -1.5 < log.effort.mean() < 0  # holding torques are negative (J θ̈ = τ + r T)


def test_calibration_seed_shares_the_true_robot_across_logs(tmp_path):
    logs = []
    for name, seed in (("a", "1"), ("b", "2")):
        out = tmp_path / f"{name}.mcap"
        args = ("--sensor", "resolver", *FAST, "--calibration-error", "1", "--calibration-seed", "9", "--seed", seed)
        assert _invoke(*args, "-q", "-o", str(out)).exit_code == 0
        logs.append(read_log(out))
    assert logs[0].metadata["true_robot_toml"] == logs[1].metadata["true_robot_toml"]
    assert logs[0].metadata["true_robot_toml"] != logs[0].metadata["nominal_robot_toml"]
    assert not np.array_equal(logs[0].theta, logs[1].theta)


def test_friction_ripple_period_and_size_are_options(tmp_path):
    """--cogging-periods / --friction-ripple reach the true motors' friction and the recorded settings."""
    base = ["--trajectory", "line", "--duration", "1.5", "--rate", "500", "-q"]
    logs = {}
    for name, extra in (("default", []), ("geared", ["--cogging-periods", "240"]),
                        ("smooth", ["--friction-ripple", "0"])):
        res = _invoke(*base, *extra, "-o", str(tmp_path / f"{name}.mcap"))
        assert res.exit_code == 0, res.output
        logs[name] = read_log(tmp_path / f"{name}.mcap")
    friction = {k: json.loads(v.metadata["simulate_settings"])["friction"] for k, v in logs.items()}
    assert friction["default"]["cogging_periods_per_rev"] == 48 and friction["geared"]["cogging_periods_per_rev"] == 240
    assert friction["smooth"]["ripple"] == 0
    # the ripple changes the motion (through the true motors' friction), so the truth differs
    assert not np.array_equal(logs["default"].truth.p, logs["geared"].truth.p)
    assert not np.array_equal(logs["default"].truth.p, logs["smooth"].truth.p)
    for bad, where in ((["--friction-ripple", "1.5"], "--friction-ripple"), (["--cogging-periods", "0"],
                                                                              "--cogging-periods")):
        res = CliRunner().invoke(cli, ["simulate", *base, *bad, "-o", str(tmp_path / "bad.mcap")])
        assert res.exit_code == 2 and where in res.stderr
        assert not (tmp_path / "bad.mcap").exists()
