"""`cdpr calibrate --reference` on rigid-platform robot files (issue 25): a tracker's poses with orientation (a TUM
file) fix each sample's pose, and the exit points, attachment points and l0 are fitted against them; checked against
the simulator's truth (the log's metadata holds the true robot, which calibrate never reads).

* the analytic Jacobian of the tracker's position and rotation rows (spatial and planar, in the robot's frame and in
  another) against central differences;
* spatial8, 3 mm (1σ) on every exit point, attachment and l0, a pose-waypoint motion, a tracker of the true poses
  (0.2 mm, 1 mrad) in the robot's frame: every parameter within its stated σ of the truth, all to well under the
  error, better than the self-calibration of the same log (whose exit points are not in any measured frame);
* planar4 likewise with the tracker in a tilted, shifted frame (--align): the frame and the geometry recovered;
* a reference without orientations and a reference that leaves too few orientations are refused in one line.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_calibrate import assert_jacobian_matches_differences
from test_calibrate_rigid import _problem

from cdpr_cli.cli import cli
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.evaluation.reference import umeyama
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.errors import CdprWarning, InputError
from cdpr_cli.ingest.reference import ReferenceOptions
from cdpr_cli.jobs.calibrate import CalibrateConfig, run
from cdpr_cli.jobs.reference_eval import ReferenceConfig
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate
from cdpr_cli.report.tum import write_tum
from cdpr_cli.rigid_config import load_any_robot, rigid_robot_from_dict
from cdpr_cli.schemas_util import validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"
FIT = ("exit_points", "attachment", "l0")
ERROR_MM = 3.0  # 1σ per coordinate of the true robot's exit points, attachments and l0 about the robot file's
NOISE = (2e-4, 1e-3)  # the tracker's 1σ: m per coordinate, rad about each axis
FRAME_W = np.array([0.02, -0.03, 0.6])  # the tracker's frame for --align: robot = R(FRAME_W) · tracker + FRAME_T
FRAME_T = np.array([1.5, -0.5, 0.2])
# rest-to-rest pose waypoints over each robot's wrench-feasible workspace (position m; roll, pitch, yaw deg)
WAYPOINTS = {
    SPATIAL: [((2.6, 1.9, 1.5), (10, -8, 20)), ((1.4, 1.1, 1.0), (-12, 10, -15)), ((2.5, 1.0, 0.9), (8, 12, 5)),
              ((1.5, 2.0, 1.6), (-6, -12, 18)), ((2.0, 1.5, 1.25), (14, 4, -22)), ((2.7, 1.3, 1.1), (-10, -5, 10)),
              ((1.3, 1.7, 1.4), (5, 14, -8)), ((2.2, 1.9, 1.0), (-10, 6, -15))],
    PLANAR: [((1.3, 1.3), 6), ((0.7, 0.8), -7), ((1.3, 0.7), 4), ((0.7, 1.3), -5), ((1.0, 1.0), 8), ((1.35, 1.0), -8),
             ((0.65, 1.05), 3), ((1.0, 0.65), -6)],
}


def _waypoint_file(robot: Path, out: Path) -> Path:
    lines = ["rest = 0.2"]
    for p, rpy in WAYPOINTS[robot]:
        p, rpy = (p, rpy) if robot == SPATIAL else ((*p, 0.0), (0, 0, rpy))
        lines += ["[[waypoint]]", f"p = {list(p)}", f"rpy = {list(rpy)}", "duration = 0.6", "dwell = 0.05"]
    out.write_text("\n".join(lines) + "\n")
    return out


@cache
def _log(robot: Path, other_frame: bool):
    """The pose-waypoint log of the true robot and a TUM file of its true poses with the tracker's noise, in the
    robot's frame or (``other_frame``) the tracker's own; their paths, the simulation and the true robot."""
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="cdpr-rcal-ref-"))
    log = tmp / "log.mcap"
    res = simulate(SimulateConfig(output=str(log), trajectory="waypoints", waypoints=str(_waypoint_file(
        robot, tmp / "wp.toml")), robot=str(robot), rate=100.0, friction=False, sensor="resolver", seed=0,
        calibration_error_mm=ERROR_MM, calibration_seed=11))
    sim, rng = res.simulation, np.random.default_rng(1)
    p = sim.position + rng.normal(0.0, NOISE[0], sim.position.shape)
    q = rg.quat_multiply(rg.quat_exp(rng.normal(0.0, NOISE[1], (len(p), 3))), sim.quaternion)
    if other_frame:  # tracker = Rᵀ (robot − t), its rotations Rᵀ Q
        R = cal.rotation(FRAME_W)
        p = (p - FRAME_T) @ R
        q = rg.quat_multiply(np.broadcast_to(rg.quaternion_of(R.T), q.shape), q)
    ref = tmp / "tracker.tum"
    write_tum(ref, res.log.t, p, q)
    return log, ref, sim, rigid_robot_from_dict(tomllib.loads(res.log.metadata["true_robot_toml"]))


def _calibrate(robot: Path, other_frame: bool, reference: bool = True):
    import tempfile

    log, ref, _, _ = _log(robot, other_frame)
    cfg = None if not reference else ReferenceConfig(path=str(ref), options=ReferenceOptions(), align=other_frame)
    out = Path(tempfile.mkdtemp(prefix="cdpr-rcal-ref-")) / "calibrated.toml"
    return run(CalibrateConfig(logs=(str(log),), out=str(out), robot=str(robot), fit=FIT, samples=200,
                               reference=cfg, plot=False))


def _rms_mm(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)) * 1e3)


def _errors(robot: rg.RigidRobot, true: rg.RigidRobot, aligned: bool = False) -> tuple[float, float, float]:
    """RMS errors (mm) of exit points, l0 and attachments against the truth; ``aligned``: the points after the
    rigid motion that best maps the true ones onto them (what a self-calibration's gauge leaves free)."""
    def pad(p: np.ndarray) -> np.ndarray:
        return np.column_stack([p, np.zeros(len(p))]) if p.shape[1] == 2 else p

    out = []
    for fitted, t in ((robot.exits, true.exits), (robot.platform.attachments, true.platform.attachments)):
        t3 = umeyama(pad(t), pad(fitted)).apply(pad(t)) if aligned else pad(t)
        out.append(_rms_mm(pad(fitted) - t3))
    return out[0], _rms_mm(robot.cables.l0 - true.cables.l0), out[1]


# ------------------------------------------------------------------------------------------------ the core

@pytest.mark.parametrize("path", [SPATIAL, PLANAR])
@pytest.mark.parametrize("frame", ["robot", "fit"])
def test_tracker_rows_jacobian_matches_central_differences(path, frame):
    """The tracker's position and rotation rows (poses away from the tracker's, a transform away from its first
    guess, so J_l(r)⁻¹ and J_l(ω) matter) with exit points, attachments, l0 and radii."""
    robot = load_any_robot(path)
    rng = np.random.default_rng(3)
    geo, prob = _problem(robot, 4, rng)
    lay0 = cal.Layout(geo, prob, cal.Fit((), (), (), cal.PRIOR_DEFAULT, 1e-5))
    pos = lay0.positions(lay0.x0())
    pos = pos if pos.shape[1] == 3 else np.column_stack([pos, np.zeros(len(pos))])
    prob = replace(prob, ref=pos, ref_rot=lay0.rotations3(lay0.x0()), frame=frame)
    g, gauge, notes = cal.resolve_fit(("exit_points", "attachment", "l0", "winch_radius"), frame, robot.n, robot.kind)
    assert cal.PLATFORM_GAUGE not in gauge  # the tracker measures the platform frame
    lay = cal.Layout(geo, prob, cal.Fit(g, gauge, notes, cal.PRIOR_DEFAULT, 1e-5))
    assert lay.n_ref_rows == 6 * 4
    assert np.abs(lay.residuals(lay.x0(), 1e-5, 1e-4, prior=False)).max() < 1e-6  # the tracker's own poses
    x = lay.x0() + rng.normal(0, 30, lay.size) * lay.units
    assert_jacobian_matches_differences(lay, x)


# ------------------------------------------------------------------------------------------------ spatial8

def _z_scores(sol: cal.Solution, true: rg.RigidRobot) -> np.ndarray:
    """(fitted − true)/σ of every exit point, l0 and attachment; with the tracker in another frame the true exit
    points are first put in the fit's gauge (Kabsch-aligned onto the nominal ones, as the fit is)."""
    g, sig, nom = sol.geometry, sol.parameter_sigma(), sol.layout.nominal
    a = true.exits
    if sol.layout.problem.frame == "fit":
        pad = np.column_stack([a, np.zeros(len(a))]) if a.shape[1] == 2 else a
        nom3 = np.column_stack([nom.exit_points, np.zeros(len(a))]) if a.shape[1] == 2 else nom.exit_points
        a = umeyama(pad, nom3).apply(pad)[:, :a.shape[1]]
    return np.concatenate([((g.exit_points - a) / sig["exit_points"]).ravel(), (g.l0 - true.cables.l0) / sig["l0"],
                           ((g.attachments - true.platform.attachments) / sig["attachment"]).ravel()])


def test_spatial_tracker_recovers_the_geometry():
    """spatial8, 3 mm on every exit point, attachment and l0; the tracker in the robot's frame. Measured: exit
    points 0.28 mm RMS from the truth, l0 0.14 mm, attachments 0.12 mm (the robot file: 2.5, 3.2, 2.5 mm); 55 of 56
    combinations (the one left, σ 1 mm: l0 of cables 4 and 6 with attachment 4's x); the tracker's 0.2 mm and 1 mrad
    re-estimated. The self-calibration of the same log: 42 of 44, its exit points 1.27 mm, l0 0.59 mm and
    attachments 1.30 mm off (its gauge leaves the frame and the platform frame free: 0.60 and 0.05 mm after them)."""
    with pytest.warns(CdprWarning, match="1 of 56 parameter combinations are not identified"):
        res = _calibrate(SPATIAL, False)
    _, _, _, true = _log(SPATIAL, False)
    doc, sol = res.document, res.solution
    validate(doc, "calibration", path="calibrated.metrics.json")
    assert doc["frame"] == "robot" and doc["platform"] == "spatial" and doc["gauge"] == []
    assert doc["n_identified"] >= 54  # measured 55 of 56
    nominal = _errors(load_any_robot(SPATIAL), true)
    assert min(nominal) > 2.0, nominal
    e = _errors(res.robot, true)
    assert e[0] < 0.5 and e[1] < 0.3 and e[2] < 0.25, e  # mm; measured 0.28, 0.14, 0.12
    z = _z_scores(sol, true)  # every fitted value within 3σ of the truth, 90 % within 2σ (measured max 2.2σ)
    assert np.abs(z).max() < 3.0 and np.mean(np.abs(z) < 2.0) >= 0.9 and np.mean(z**2) < 2.0, np.round(z, 2)
    assert 0.8 * NOISE[0] < sol.sigma_ref < 1.2 * NOISE[0] and 0.8 * NOISE[1] < sol.sigma_rot < 1.2 * NOISE[1]
    r = doc["residuals"]
    assert max(r["after_rms"]) < 5e-6 < 1e-4 < min(r["before_rms"]), r  # the resolvers' 2 µm; mm at the nominal
    assert max(r["reference_rotation_after_rms"]) < 1.5 * NOISE[1] and doc["sigma_reference_rotation"] > 0
    with pytest.warns(CdprWarning, match="not identified"):
        own = _calibrate(SPATIAL, False, reference=False)
    e_own = _errors(own.robot, true)
    assert e[0] < 0.5 * e_own[0] and e[1] < 0.5 * e_own[1] and e[2] < 0.5 * e_own[2], (e, e_own)


# ------------------------------------------------------------------------------------------------ planar4

def test_planar_tracker_in_its_own_frame():
    """planar4, 3 mm; the tracker tilted and shifted (--align): its frame recovered (0.003°, 0.14 mm off), every one
    of the 23 combinations identified (5 exit-point after the gauge, 8 attachment, 4 l0, the frame's 6) where the
    self-calibration leaves one at σ 42 mm; each value within its σ of the truth (measured 0.26, 0.21, 0.24 mm RMS
    from the robot file's 3 mm, σ 0.2-0.3 mm: the ±8° of this motion)."""
    res = _calibrate(PLANAR, True)
    _, _, _, true = _log(PLANAR, True)
    sol, doc = res.solution, res.document
    assert doc["frame"] == "fit" and sol.ident.identified.all() and doc["n_parameters"] == 23
    # the fit's frame is the truth's moved by the gauge (the true exit points Kabsch-aligned onto the nominal ones)
    pad = lambda p: np.column_stack([p, np.zeros(len(p))])  # noqa: E731
    U = umeyama(pad(true.exits), pad(sol.layout.nominal.exit_points))
    R_true, t_true = U.R @ cal.rotation(FRAME_W), U.R @ FRAME_T + U.t
    angle = np.degrees(np.arccos(np.clip((np.trace(sol.R.T @ R_true) - 1) / 2, -1, 1)))
    sig_t = sol.parameter_sigma()["frame"][3:]
    assert angle < 0.01 and np.all(np.abs(sol.t - t_true) < 3 * sig_t), (angle, sol.t - t_true, sig_t)
    assert sig_t.max() < 3e-4  # m: the frame to a fraction of a millimetre (measured 0.14 mm off)
    e = _errors(res.robot, true, aligned=True)
    assert max(e) < 0.5 and min(_errors(load_any_robot(PLANAR), true, aligned=True)) > 1.0, e
    z = _z_scores(sol, true)  # of 20 values, 3 beyond 2σ (measured: max 2.45σ, mean square 1.66)
    assert np.abs(z).max() < 3.0 and np.mean(z**2) < 2.0, np.round(z, 2)
    assert np.abs(res.robot.cables.exit_points[:, 2] - load_any_robot(PLANAR).cables.exit_points[:, 2]).max() == 0
    with pytest.warns(CdprWarning, match="1 of 14 parameter combinations are not identified"):
        _calibrate(PLANAR, True, reference=False)


# ------------------------------------------------------------------------------------------------ refusals

def test_reference_without_orientation_is_one_line(tmp_path):
    log, _, sim, _ = _log(PLANAR, False)
    csv = tmp_path / "points.csv"
    np.savetxt(csv, np.column_stack([np.arange(len(sim.position)) * 0.01, sim.position]), delimiter=",",
               header="t,x,y,z", comments="")
    res = CliRunner().invoke(cli, ["calibrate", str(log), "--robot", str(PLANAR), "--reference", str(csv), "-o",
                                   str(tmp_path / "c.toml")])
    assert res.exit_code != 0 and "needs orientations" in res.output and res.output.count("\n") == 1, res.output


def test_reference_with_too_few_orientations_is_refused(tmp_path):
    log, ref, _, _ = _log(PLANAR, False)
    rows = np.loadtxt(ref)
    rows[8:, 4:] = 0.0  # all but the first 8 quaternions zero: no orientation
    bad = tmp_path / "bad.tum"
    np.savetxt(bad, rows, fmt="%.9f")
    with pytest.raises(InputError, match=r"8 of the \d+ reference samples on the log have an orientation"):
        run(CalibrateConfig(logs=(str(log),), out=str(tmp_path / "c.toml"), robot=str(PLANAR), fit=FIT,
                            reference=ReferenceConfig(path=str(bad), options=ReferenceOptions()), plot=False))
