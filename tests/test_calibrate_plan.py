"""`cdpr calibrate --plan` (choosing poses) and `--homing` (initial-pose self-calibration), issue 28 items 5 and 1c,
against the simulator's truth (the log's metadata; calibrate never reads it).

* the planned waypoints, simulated, then calibrated: every combination the plan calls identifiable is identified,
  with σ within a factor 2 of the plan's; K planned poses give a smaller worst σ than K poses of a circle;
* a log judged: informative (exit 0) or not (one line, exit 2, the poses to add written);
* a power-on at an unknown pose (angles 0 there): the offsets and the start pose recovered within 2σ, and estimate
  with the output file as good as with the true offsets; a 3-cable robot refused with its reason.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_robot, robot_from_dict, robot_to_toml
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.calibration import plan as plan
from cdpr_cli.core.simulation import trajectories
from cdpr_cli.ingest import read_log
from cdpr_cli.jobs.calibrate import _geometry, _priors, choose_samples, farthest_points, rest_samples
from cdpr_cli.jobs.calibrate_homing import first_motion, parse_homing
from cdpr_cli.jobs.simulate import read_waypoints
from cdpr_cli.schemas_util import validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
NOMINAL = SAMPLES / "robot.toml"
SIGMA_MM = 0.002  # the resolvers' length 1σ (16 bits, 5e-5 rad on a 36 mm winch: 2 µm), stated to the plan


def invoke(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args])


def simulate(tmp: Path, waypoints: Path, out: str, robot: Path = NOMINAL, *extra: str) -> Path:
    log = tmp / out
    res = invoke("simulate", "--robot", robot, "--trajectory", "waypoints", "--waypoints", waypoints, "--sensor",
                 "resolver", "--rate", "100", "--no-friction", "-q", "-o", log, *extra)
    assert res.exit_code == 0, res.output
    return log


def write_three_cable_robot(paper, path: Path) -> None:
    """The paper robot with its first three cables only: no more cables than the position's coordinates."""
    three = replace(paper, name="three", exit_points=paper.exit_points[:3], winch_radius=[0.036] * 3,
                    motor_inertia=[5e-4] * 3, l0=paper.l0[:3], motor_names=(), torque_constant=None,
                    coulomb_friction=None, viscous_friction=None, angle_sign=None, angle_offset=None,
                    coulomb_ripple=None, cogging_periods=None, cogging_phase=None)
    path.write_text(robot_to_toml(three))


# ----------------------------------------------------------------------------------------------- --plan

@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plan")
    out = tmp / "plan.toml"
    res = invoke("calibrate", "--plan", "--robot", NOMINAL, "--poses", "10", "--length-sigma", SIGMA_MM, "-o", out)
    assert res.exit_code == 0, res.output
    return out, json.loads(out.with_suffix(".metrics.json").read_text()), res


def test_planned_waypoints_simulated_and_calibrated_identify_what_the_plan_said(planned, tmp_path):
    """The acceptance test: the plan (10 poses, exit points and l0 of the paper robot) runs in `cdpr simulate` as
    it is; calibrating its log (1 mm geometry error, 20 samples: the log's 10 stops at the planned poses, which
    calibrate keeps where farthest points alone could miss one inside the others' hull, and 10 farthest points)
    identifies the 8 combinations the plan calls identifiable with σ from 0.3 to 2 times the plan's for its 10
    poses, every one to 80 µm of cable,
    and the two in-plane twists of four coplanar exit points are named as never identifiable. From 10 samples,
    the 10 planned poses exactly, their 10 redundant lengths leave the length σ's estimate 2 degrees of freedom
    for 8 combinations (measured 0.14 of the plan's σ): too few to test σ against."""
    out, doc, res = planned
    assert "identifiable from poses in the workspace" in res.output and "written:" in res.output
    assert res.stderr.startswith("cdpr: ") and "combinations" not in res.stderr  # progress on stderr only
    w = read_waypoints(out, np.zeros(3))
    assert len(w.points) == 10 and np.allclose(w.start, load_robot(NOMINAL).home) and w.rpy is None
    pl = doc["plan"]
    assert doc["n_identifiable"] == 8 and pl["n_identified"] == 8
    validate(doc, "calibration_plan", path=out.with_suffix(".metrics.json"))
    log = simulate(tmp_path, out, "planned.mcap", NOMINAL, "--calibration-error", "1")
    with pytest.warns(UserWarning, match="2 of 10 parameter combinations are not identified"):
        from cdpr_cli.jobs.calibrate import CalibrateConfig, run

        got = run(CalibrateConfig(logs=(str(log),), out=str(tmp_path / "cal.toml"), robot=str(NOMINAL),
                                  samples=20, plot=False)).document
    assert got["n_identified"] == 8
    planned = sorted(c["sigma_units"] for c in pl["combinations"] if c["identified"])
    fitted = sorted(c["sigma_units"] for c in got["combinations"] if c["identified"])
    ratio = np.array(fitted) / np.array(planned)
    assert np.all((ratio > 0.3) & (ratio < 2.0)), ratio
    assert max(fitted) < 0.08, fitted  # units: mm of cable


@pytest.mark.parametrize("groups", [("exit_points", "l0"), ("angle_offset",)])
def test_planned_poses_beat_a_circle_of_the_same_length(groups):
    """K = 10 planned poses against K poses of the paper's circle (the same duration, chosen as calibrate chooses
    samples): the plan's worst σ of the identifiable combinations is the smaller, by far (measured: exit points and
    l0 0.034 mm against 10 mm, the prior's, the circle leaving heights unseen; offsets 8 µm against 0.10 mm)."""
    r = load_robot(NOMINAL)
    geo = _geometry(r)
    g, gauge, notes = cal.resolve_fit(groups, "none", r.n)
    fit = cal.Fit(g, gauge, notes, _priors(r), SIGMA_MM * 1e-3)
    cands = plan.candidate_poses(r)
    lay = cal.Layout(geo, cal.Problem(phi=plan.angles_at(geo, cands), p0=cands), fit)
    Z = plan.pose_rows(lay, lay.x0(), fit.sigma_length, fit.sigma_ref)
    tgt = plan.target(Z, 10)
    prior = cal._prior_information(lay)
    picked = plan.greedy_d_optimal(Z, 10, prior, tgt.basis)
    worst_plan = plan.worst_sigma(np.einsum("kmp,kmq->pq", Z[picked], Z[picked]), prior, tgt.basis)
    duration = float(plan.segment_durations(r.home, cands[picked]).sum())
    circle = trajectories.circle(r.home, duration=max(duration - 3.0, 1.0))
    p, _, _ = circle.evaluate(np.linspace(0.0, circle.duration, 2000))
    p = p[farthest_points(np.linalg.norm(p[:, None] - r.exit_points[None], axis=2), 10)]
    lay_c = cal.Layout(geo, cal.Problem(phi=plan.angles_at(geo, p), p0=p), fit)
    Zc = plan.pose_rows(lay_c, lay_c.x0(), fit.sigma_length, fit.sigma_ref)
    worst_circle = plan.worst_sigma(np.einsum("kmp,kmq->pq", Zc, Zc), prior, tgt.basis)
    assert worst_plan < 0.2 * worst_circle, (worst_plan, worst_circle)
    assert worst_plan < 0.05  # units: 50 µm of cable


def test_an_informative_log_passes_and_an_uninformative_one_is_refused_with_poses_to_add(tmp_path):
    """calibration.mcap identifies every combination the workspace allows (exit 0, nothing but the document
    written); the circle alone leaves the heights unseen: one line, exit 2, and the poses to add, a waypoint file."""
    out = tmp_path / "add.toml"
    res = invoke("calibrate", SAMPLES / "calibration.mcap", "--plan", "--robot", NOMINAL, "--samples", "40",
                 "-q", "-o", out)
    assert res.exit_code == 0 and res.stdout == "", res.output
    doc = json.loads(out.with_suffix(".metrics.json").read_text())
    assert doc["log"]["informative"] and doc["log"]["n_identified"] == 8 and not out.exists()
    res = invoke("calibrate", SAMPLES / "circle_resolver.mcap", "--plan", "--robot", NOMINAL, "--samples", "40",
                 "--poses", "5", "-q", "-o", out)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and "not informative enough for exit_points, l0" in lines[0], lines
    assert "5 poses to add written to" in lines[0]
    pts = read_waypoints(out, np.zeros(3)).points
    doc = json.loads(out.with_suffix(".metrics.json").read_text())
    assert len(pts) == 5 and not doc["log"]["informative"] and doc["plan"]["worst_sigma_units"] < 1.0
    validate(doc, "calibration_plan", path=out.with_suffix(".metrics.json"))


def test_plan_refuses_what_it_cannot_plan(tmp_path, paper_robot):
    write_three_cable_robot(paper_robot, tmp_path / "three.toml")
    for args, expect in ((["--robot", tmp_path / "three.toml"], "has 3: no poses make its geometry"),
                         (["--robot", NOMINAL, "--poses", "2"], "--poses: must be 3 to 500"),
                         (["--robot", NOMINAL, "--homing", "0:1"], "--homing: is not a planning option"),
                         (["--robot", NOMINAL, "--fit", "l0,pulley_radius"], "--fit: pulley_radius: the plan"),
                         (["--robot", NOMINAL, "-o", tmp_path / "p.csv"], "-o: the plan is a TOML waypoint file")):
        res = invoke("calibrate", "--plan", "-o", tmp_path / "p.toml", *args)
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and expect in lines[0], lines


# ---------------------------------------------------------------------------------------------- --homing

POWER_ON = np.array([0.95, 0.80, 1.05])  # where the robot stands when the encoders start counting: not home


@pytest.fixture(scope="module")
def homed(tmp_path_factory):
    """The paper robot powered on at POWER_ON (its angles read 0 there: the true offsets o = −s θ(POWER_ON)),
    homing along the plan for angle offsets (5 poses), then the calibrated file."""
    tmp = tmp_path_factory.mktemp("homing")
    r = load_robot(NOMINAL)
    theta = (np.linalg.norm(POWER_ON - r.exit_points, axis=1) - r.l0) / r.winch_radius
    (tmp / "true.toml").write_text(robot_to_toml(replace(r, angle_offset=-r.angle_sign * theta)))
    wp = tmp / "homing.toml"
    res = invoke("calibrate", "--plan", "--fit", "angle_offset", "--robot", NOMINAL, "--poses", "5",
                 "--length-sigma", SIGMA_MM, "-q", "-o", wp)
    assert res.exit_code == 0, res.output
    text = wp.read_text()
    wp.write_text(text.replace("start = [0.845, 0.8875, 0.95]", "start = [0.95, 0.8, 1.05]"))
    log = simulate(tmp, wp, "homing.mcap", tmp / "true.toml")
    res = invoke("calibrate", log, "--robot", NOMINAL, "--homing", "auto", "--no-plot", "--samples", "30",
                 "-o", tmp / "homed.toml")
    assert res.exit_code == 0, res.output
    return log, json.loads((tmp / "homed.metrics.json").read_text()), res, tmp


def test_homing_recovers_the_offsets_and_the_start_pose(homed):
    log, doc, res, tmp = homed
    assert doc["fit"] == ["angle_offset"] and "start pose (t = 0 s)" in res.output
    true = robot_from_dict(tomllib.loads(read_log(log).metadata["true_robot_toml"]))
    for i in range(4):
        p = doc["parameters"][f"offset{i + 1}"]
        assert abs(p["fitted"] - true.angle_offset[i]) <= 2 * p["sigma"], (i, p, true.angle_offset[i])
        assert abs(true.angle_offset[i]) > 1.0  # radians off: the start pose was 0.15 m from home
    h = doc["homing"]
    err = np.abs(np.array(h["start_pose"]) - POWER_ON)
    assert np.all(err <= 2 * np.array(h["start_pose_sigma"])) and err.max() < 5e-4, (err, h["start_pose_sigma"])
    validate(doc, "calibration", path="homed.metrics.json")
    assert "# homing window 0 to " in (tmp / "homed.toml").read_text()
    robot = load_robot(tmp / "homed.toml")
    assert np.allclose(robot.angle_offset, [doc["parameters"][f"offset{i + 1}"]["fitted"] for i in range(4)])


def test_estimate_with_the_homed_file_is_as_good_as_with_the_true_offsets(homed):
    """All four resolvers: the homed file's position RMS within 2σ of the start pose of the true offsets' (measured
    2.9/2.2/4.9 µm against 1.7/1.5/3.2 µm); the nominal file (offsets 0: started at home) diverges."""
    from cdpr_cli.jobs.estimate import EstimateConfig
    from cdpr_cli.jobs.estimate import run as estimate

    log, doc, _, tmp = homed
    sig = np.array(doc["homing"]["start_pose_sigma"])
    rms = {}
    for name in ("homed", "true"):
        m = estimate(EstimateConfig(log=str(log), robot=str(tmp / f"{name}.toml"))).metrics
        rms[name] = np.array([m["position_error"]["rms"][ax] for ax in "xyz"])
    assert np.all(rms["homed"] <= rms["true"] + 2 * sig) and rms["homed"].max() < 1e-5, rms


def test_homing_refusals_are_one_line(tmp_path, paper_robot):
    write_three_cable_robot(paper_robot, tmp_path / "three.toml")
    cal_log = SAMPLES / "calibration.mcap"
    cases = ((["--robot", tmp_path / "three.toml", "--homing", "auto"],
              "initial-pose self-calibration needs more measured cables"),
             (["--robot", NOMINAL, "--homing", "0:1", cal_log], "2 logs with --homing"),
             (["--robot", NOMINAL, "--homing", "3:1"], "--homing: needs 0 ≤ T0 < T1"),
             (["--robot", NOMINAL, "--homing", "0:1", "--fit", "exit_points"], "--fit: --homing finds the angle"),
             (["--robot", NOMINAL, "--homing", "100:200"], "homing window 100 to 200 s holds 0 sample"))
    for args, expect in cases:
        res = invoke("calibrate", cal_log, *args, "--no-plot", "-o", tmp_path / "h.toml")
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and expect in lines[0], (args, lines)


def test_first_motion_ends_at_the_first_rest_after_moving():
    t = np.arange(0.0, 10.0, 0.01)
    x = np.interp(t, [0, 2, 3, 6, 7, 10], [0, 0, 0.1, 0.1, 0.2, 0.2])
    assert first_motion(t, x[:, None]) == pytest.approx(3.0, abs=0.02)  # rests 2 s at 0.1 from t = 3 s
    assert first_motion(t, np.zeros((t.size, 1))) == t[-1]
    assert parse_homing(":5") == (0.0, 5.0) and parse_homing("auto") == "auto" and parse_homing(None) is None


def test_calibrate_keeps_the_rests_farthest_points_miss():
    """A log holding still at the centre of a square, then running through its four corners without stopping and
    back to the centre: farthest points alone pick the corners; calibrate's choice keeps the centre (once, though
    the log holds there twice) and fills with corners."""
    t = np.arange(0.0, 7.0, 0.01)
    knots = [0, 1, 2, 3, 4, 5, 6, 7]
    x = np.interp(t, knots, [0, 0, 1, 1, -1, -1, 0, 0])
    y = np.interp(t, knots, [0, 0, 1, -1, -1, 1, 0, 0])
    lengths = np.column_stack([1.0 + 0.2 * x, 1.5 - 0.2 * y, np.full(t.size, 1.2)])  # a square in lengths too
    part = np.zeros(t.size, dtype=int)
    rests, opening = rest_samples(t, lengths, part)
    assert rests.size == 1 and t[rests[0]] < 1.0 and opening.tolist() == [True], t[rests]
    corner = lambda i: np.abs(x[i]) + np.abs(y[i]) > 1.9  # noqa: E731
    assert np.all(corner(farthest_points(lengths, 4)))
    chosen = choose_samples(t, lengths, part, 4)
    assert chosen.size == 4 and rests[0] in chosen and np.sum(corner(chosen)) == 3
    two = np.concatenate([part, np.ones(t.size, dtype=int)])  # two logs: each its own rests, one pose counted once
    both, opening = rest_samples(np.concatenate([t, t]), np.concatenate([lengths, lengths + [0.01, 0, 0]]), two)
    assert both.size == 2 and both[1] >= t.size and opening.all()
    # parked at 0, then holds at two other poses: with K = 2 the parked start yields to them
    x2 = np.interp(t, [0, 1, 2, 3, 4, 5], [0, 0, 1, 1, 2, 2])
    l2 = np.column_stack([1.0 + 0.2 * x2, 1.5 - 0.1 * x2, np.full(t.size, 1.2)])
    rests, opening = rest_samples(t, l2, part)
    assert opening.tolist() == [True, False, False]
    assert np.allclose(x2[choose_samples(t, l2, part, 2)], [1, 2])
