"""`cdpr calibrate --plan` on rigid-platform robot files (issue 25): poses with orientation chosen by the rigid
identification's information (cable lengths of the pose, the attachments rotated; each pose's 6 or 3 coordinates
eliminated).

* the plan's per-pose rows are the rigid problem's reduced information (Σ Z_kᵀZ_k, each Z_k orthogonal to its own
  pose's columns);
* planar4 and spatial8: the waypoint file carries each pose's roll, pitch, yaw and reproduces the plan's worst σ
  when read back; the planned poses beat the best level-only poses and random candidates of the same number;
* the planar plan simulated and self-calibrated: what the plan calls identified is, with σ near the plan's;
* what the plan does not model on a rigid platform, and too many poses asked for, are one line.
"""

from __future__ import annotations

import json
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.calibration import plan as plan
from cdpr_cli.core.simulation import rigid as rigid_sim
from cdpr_cli.jobs.calibrate import _geometry, _priors
from cdpr_cli.jobs.simulate import read_waypoints
from cdpr_cli.rigid_config import load_any_robot
from cdpr_cli.schemas_util import validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"
FIT = ("exit_points", "attachment", "l0")
SIGMA_MM = 0.002  # the resolvers' length 1σ (2 µm), stated to the plan
POSES = {PLANAR: 16, SPATIAL: 12}


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@cache
def _plan(robot: Path) -> tuple[dict, Path]:
    import tempfile

    out = Path(tempfile.mkdtemp(prefix="cdpr-rplan-")) / "plan.toml"
    res = invoke("calibrate", "--plan", "--robot", robot, "--fit", ",".join(FIT), "--poses", POSES[robot],
                 "--length-sigma", SIGMA_MM, "-q", "-o", out)
    assert res.exit_code == 0 and ("at most" in res.output) == (robot == SPATIAL), res.output
    return json.loads(out.with_suffix(".metrics.json").read_text()), out


def _setup(robot_path: Path):
    """The plan's pieces for a robot file: its geometry, fit, candidates, their rows Z and the prior."""
    rigid = load_any_robot(robot_path)
    robot = rigid.cables
    geo = _geometry(robot, rigid)
    g, gauge, notes = cal.resolve_fit(FIT, "none", robot.n, rigid.kind)
    fit = cal.Fit(g, gauge, notes, _priors(robot), SIGMA_MM * 1e-3)
    cands = plan.candidate_rigid_poses(rigid)
    lay = cal.Layout(geo, plan.rigid_problem(geo, cands), fit)
    Z = plan.pose_rows(lay, lay.x0(), fit.sigma_length, fit.sigma_ref)
    return rigid, geo, fit, cands, lay, Z, cal._prior_information(lay)


def _information(Z: np.ndarray, idx) -> np.ndarray:  # noqa: ANN001 - indices
    return np.einsum("kmp,kmq->pq", Z[idx], Z[idx])


@pytest.mark.parametrize("path", [PLANAR, SPATIAL])
def test_pose_rows_are_the_rigid_reduced_information(path):
    """Σ_k Z_kᵀZ_k over 30 candidates is the Schur complement of their poses in JᵀJ (closed form), and each Z_k
    has no component along its own pose's columns (A_kᵀZ_k = 0: the pose, with its orientation, eliminated)."""
    rigid, geo, fit, cands, _, _, _ = _setup(path)
    sub = cands.take(np.arange(0, len(cands.position), max(1, len(cands.position) // 30))[:30])
    lay = cal.Layout(geo, plan.rigid_problem(geo, sub), fit)
    x = lay.x0()
    Z = plan.pose_rows(lay, x, fit.sigma_length, fit.sigma_ref)
    F = cal.reduced_information(lay, x, fit.sigma_length, fit.sigma_ref)
    np.testing.assert_allclose(np.einsum("kmp,kmq->pq", Z, Z), F, rtol=1e-9, atol=1e-9 * np.abs(F).max())
    A, _ = cal._pose_blocks(lay, x, fit.sigma_length, fit.sigma_ref)
    assert A.shape[2] == rigid.dof
    assert np.abs(np.einsum("kmi,kmp->kip", A, Z)).max() < 1e-8 * np.abs(A).max() * np.abs(Z).max()
    assert np.abs(lay.residuals(x, fit.sigma_length, fit.sigma_ref, prior=False)).max() < 1e-6  # its own angles


@pytest.mark.parametrize("path", [PLANAR, SPATIAL])
def test_plan_writes_poses_with_orientation_that_beat_level_and_random_ones(path):
    """The waypoint file: a pose-waypoint file simulate reads, every planned pose with its roll, pitch, yaw from the
    candidates' grid, some tilted; read back, its poses give the plan's information (log det, to the file's
    rounding). Each pose adds n − dof independent rows (the cables less the pose's coordinates), so K poses identify
    at most K (n − dof) combinations: the plan reaches that bound (planar 13 of 13 identifiable with 16 poses;
    spatial 24 with 12 poses, of the 44 it would need 22 for), where the greedy choice among level poses alone
    stays at 8 and 15 (the combinations only a turn shows); its log det beats every one of 20 random draws of as many
    candidates (and, planar, its worst 1σ, 0.05 mm of cable, the level poses' 10 mm, the prior's)."""
    doc, out = _plan(path)
    validate(doc, "calibration_plan", path=str(out))
    rigid, geo, fit, cands, _, Z, prior = _setup(path)
    K = POSES[path]
    assert doc["platform"] == rigid.kind and doc["plan"]["poses"] == K
    w = read_waypoints(out, np.asarray(rigid.cables.home, float))
    assert w.rpy is not None and len(w.points) == len(doc["plan"]["waypoints"])
    planned = [k for k, wp in enumerate(doc["plan"]["waypoints"]) if not wp.get("via")]
    rpy = np.degrees(w.rpy[planned])
    grid = np.array(plan.TILTS_DEG[rigid.kind])
    assert np.all(np.min(np.abs(rpy[..., None] - grid), axis=-1) < 1e-6), rpy
    assert np.abs(rpy).max() > 1.0  # tilted poses among them
    tgt = plan.target(Z, K)
    Q = tgt.basis

    def logdet(F: np.ndarray) -> float:
        return float(np.linalg.slogdet(Q.T @ (F + np.diag(prior)) @ Q)[1])

    # the written poses (with their orientations) carry the plan's information
    back = plan.RigidCandidates(w.points[planned], w.rpy[planned], rigid_sim.rpy_matrix(w.rpy[planned]))
    lay_b = cal.Layout(geo, plan.rigid_problem(geo, back), fit)
    Zb = plan.pose_rows(lay_b, lay_b.x0(), fit.sigma_length, fit.sigma_ref)
    picked = plan.greedy_d_optimal(Z, K, prior, Q)
    assert abs(logdet(np.einsum("kmp,kmq->pq", Zb, Zb)) - logdet(_information(Z, picked))) < 0.05
    per_pose = rigid.n - rigid.dof
    assert doc["plan"]["n_identified"] == min(K * per_pose, doc["n_identifiable"]), doc["plan"]["n_identified"]
    level = np.flatnonzero(np.all(cands.rpy == 0, axis=1))
    flat = level[plan.greedy_d_optimal(Z[level], K, prior, Q)]
    cov = np.linalg.inv(Q.T @ (_information(Z, flat) + np.diag(prior)) @ Q)
    n_level = int(np.sum(np.linalg.eigvalsh(cov) <= cal.IDENTIFIED_SIGMA ** 2))
    assert n_level <= doc["plan"]["n_identified"] - 5, (n_level, doc["plan"]["n_identified"])
    rng = np.random.default_rng(0)
    assert all(logdet(_information(Z, picked)) > logdet(_information(Z, rng.choice(len(Z), K, replace=False)))
               for _ in range(20))
    if path == PLANAR:
        worst, worst_level = doc["plan"]["worst_sigma_units"], plan.worst_sigma(_information(Z, flat), prior, Q)
        assert worst < 0.1 and worst < 0.01 * worst_level, (worst, worst_level)


def test_too_few_poses_for_the_rigid_platform_are_warned(tmp_path):
    """planar4's 13 identifiable combinations need 13 poses (one redundant length each): 5 are warned, with the
    number (and the plan still written)."""
    res = invoke("calibrate", "--plan", "--robot", PLANAR, "--fit", ",".join(FIT), "--poses", "5", "--length-sigma",
                 SIGMA_MM, "-q", "-o", tmp_path / "p.toml")
    assert res.exit_code == 0 and "5 poses give at most 5 of the 13 combinations" in res.output, res.output
    assert "plan at least 13 (--poses)" in res.output


def test_planned_planar_log_calibrates_as_planned(tmp_path):
    """planar4's plan simulated with resolvers and a 1 mm geometry error, then self-calibrated: every combination
    the plan identifies is identified, each with σ within a factor 0.3-2 of the plan's."""
    doc, out = _plan(PLANAR)
    log = tmp_path / "planned.mcap"
    res = invoke("simulate", "--robot", PLANAR, "--trajectory", "waypoints", "--waypoints", out, "--sensor",
                 "resolver", "--rate", "100", "--no-friction", "--calibration-error", "1", "-q", "-o", log)
    assert res.exit_code == 0, res.output
    res = invoke("calibrate", log, "--robot", PLANAR, "--fit", ",".join(FIT), "--samples", "40", "--no-plot", "-q",
                 "-o", tmp_path / "cal.toml")
    assert res.exit_code == 0, res.output
    got = json.loads((tmp_path / "cal.metrics.json").read_text())
    assert got["n_identified"] >= doc["plan"]["n_identified"], (got["n_identified"], doc["plan"]["n_identified"])
    planned = sorted(c["sigma_units"] for c in doc["plan"]["combinations"] if c["identified"])
    fitted = sorted(c["sigma_units"] for c in got["combinations"] if c["identified"])[:len(planned)]
    ratio = np.array(fitted) / np.array(planned)
    assert np.all((ratio > 0.3) & (ratio < 2.0)), ratio
    cal_robot = load_any_robot(tmp_path / "cal.toml")
    true = tomllib.loads(read_log_metadata(log)["true_robot_toml"])
    assert cal_robot.platform.kind == "planar" and true["platform"]["kind"] == "planar"


def read_log_metadata(path: Path) -> dict:
    from cdpr_cli.ingest import read_log

    return read_log(path).metadata


@pytest.mark.parametrize("args, expect", [
    (["--fit", "l0,pulley_radius"], "--fit: pulley_radius: pulleys are not modelled on a planar rigid"),
    (["--poses", "500"], "--poses: the workspace about home holds"),
])
def test_what_the_rigid_plan_refuses_is_one_line(tmp_path, args, expect):
    res = invoke("calibrate", "--plan", "--robot", PLANAR, *args, "-o", tmp_path / "p.toml")
    assert res.exit_code != 0 and expect in res.output and res.output.count("\n") == 1, res.output


def test_a_suspended_platforms_candidates_spread_in_height_without_copies(tmp_path):
    """Home below every exit point (all at one height): the candidates' heights spread about home by the region's
    fraction of home's distance to the exit height, and no position is listed twice (a zero-height box gave four
    copies of one layer)."""
    from test_rigid import _suspended_toml

    path = tmp_path / "suspended8.toml"
    path.write_text(_suspended_toml(), encoding="utf-8")
    rigid = load_any_robot(path)
    home, top = np.asarray(rigid.cables.home), float(rigid.cables.exit_points[0, 2])
    cands = plan.candidate_rigid_poses(rigid, t_min=1.0)
    z = np.unique(np.round(cands.position[:, 2], 9))
    half = plan.RIGID_REGION_FRACTION * (top - home[2])
    assert z.size == plan.RIGID_GRID["spatial"] and np.allclose([z[0], z[-1]], home[2] + np.array([-half, half]))
    poses = np.column_stack([cands.position, cands.rpy])
    assert np.unique(np.round(poses, 9), axis=0).shape[0] == poses.shape[0]
