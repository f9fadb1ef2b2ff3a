"""`cdpr calibrate` on rigid-platform robot files (issue 28): the poses (position and orientation) solved per sample,
the exit points, attachment points and l0 fitted, against the simulator's truth (the log's metadata holds the true
robot, which calibrate never reads).

* the analytic Jacobian of the rigid identification problem (spatial and planar) against central differences;
* the platform frame's gauge: the attachments' basis is orthogonal to their rigid motions;
* spatial8 with a 0.5 mm error on exit points, attachments and l0, self-calibrated from a short circle and line (two
  logs of one true robot): the identified combinations are the truth's (chi-square style), the residuals fall to
  the sensors' quantisation, and FK with the calibrated file beats the nominal file's; the calibrated file is a
  rigid robot file cdpr reads back;
* planar4 likewise (one redundant cable, a 0.2 mm error);
* a log at rest and the options rigid calibration does not model are refused in one line.
"""

from __future__ import annotations

import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_calibrate import assert_consistent, assert_jacobian_matches_differences

from cdpr_cli.cli import cli
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.evaluation.reference import umeyama
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.errors import CdprWarning, InputError
from cdpr_cli.ingest import write_log
from cdpr_cli.jobs.calibrate import CalibrateConfig, run
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate
from cdpr_cli.rigid_config import load_any_robot, rigid_robot_from_dict
from cdpr_cli.schemas_util import validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"
FIT = ("exit_points", "attachment", "l0")
# mm of geometry error: at 2 mm (spatial8), 0.5 mm (planar4) the combinations the logs cannot see, held at the
# nominal, bias the finest ones they see by more than their σ (the tests' docstrings)
ERROR_MM = {SPATIAL: 0.5, PLANAR: 0.2}


@cache
def _logs(robot: Path) -> tuple[tuple[str, ...], tuple]:
    """A short circle and line of one true robot (:data:`ERROR_MM` on exit points, attachments and l0), each its
    own noise;
    their paths and simulations (the orientation truth)."""
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="cdpr-rcal-"))
    paths, sims = [], []
    for seed, traj in enumerate(("circle", "line")):
        out = tmp / f"{traj}.mcap"
        res = simulate(SimulateConfig(output=str(out), trajectory=traj, robot=str(robot), duration=1.0, rate=100.0,
                                      friction=False, sensor="resolver", seed=seed,
                                      calibration_error_mm=ERROR_MM[robot],
                                      calibration_seed=11))
        paths.append(str(out))
        sims.append(res)
    return tuple(paths), tuple(sims)


def true_robot(res) -> rg.RigidRobot:  # noqa: ANN001 - a SimulateResult
    return rigid_robot_from_dict(tomllib.loads(res.log.metadata["true_robot_toml"]))


@cache
def _calibrated(robot: Path, samples: int = 40):
    import tempfile

    paths, _ = _logs(robot)
    tmp = Path(tempfile.mkdtemp(prefix="cdpr-rcal-"))
    with pytest.warns(CdprWarning, match="parameter combinations are not identified"):
        return run(CalibrateConfig(logs=paths, out=str(tmp / "calibrated.toml"), robot=str(robot), fit=FIT,
                                   samples=samples, plot=False))


# ------------------------------------------------------------------------------------------------ the core

@pytest.mark.parametrize("path", [SPATIAL, PLANAR])
def test_simulated_calibration_error_moves_exits_attachments_and_l0(path):
    """The true rigid robot of --calibration-error: every exit point, attachment and l0 off by N(0, σ²) per
    coordinate (planar: the exit points stay in the plane), the same draws whatever σ (the stream after them
    does not depend on it), and σ = 0 the nominal itself."""
    from cdpr_cli.core.simulation.rigid import perturb_rigid_geometry

    robot = load_any_robot(path)
    errs = []
    for seed in range(40):
        true = perturb_rigid_geometry(robot, 1e-3, np.random.default_rng(seed))
        errs.append(np.concatenate([(true.exits - robot.exits).ravel(), true.cables.l0 - robot.cables.l0,
                                    (true.platform.attachments - robot.platform.attachments).ravel()]))
        np.testing.assert_array_equal(true.cables.exit_points[:, robot.platform.dim:],
                                      robot.cables.exit_points[:, robot.platform.dim:])
    assert 0.9e-3 < np.std(errs) < 1.1e-3
    assert perturb_rigid_geometry(robot, 0.0, np.random.default_rng(0)) is robot
    a, b = np.random.default_rng(1), np.random.default_rng(1)
    perturb_rigid_geometry(robot, 0.0, a), perturb_rigid_geometry(robot, 2e-3, b)
    assert a.standard_normal() == b.standard_normal()


def _problem(robot: rg.RigidRobot, K: int, rng: np.random.Generator):
    d = robot.platform.dim
    pos = robot.cables.home[:d] + rng.normal(0, 0.1, (K, d))
    if d == 3:
        rot = rg.quat_exp(rng.normal(0, 0.1, (K, 3)))
        p0, R0 = np.column_stack([pos, np.zeros((K, 3))]), rg.quat_to_matrix(rot)
    else:
        rot = rng.normal(0, 0.1, (K, 1))
        p0, R0 = np.column_stack([pos, rot]), None
    c = robot.cables
    sign = np.where(np.arange(robot.n) % 2, -1.0, 1.0)
    off = rng.normal(0, 0.5, robot.n)
    phi = sign * (rk.lengths(robot, pos, rot) - c.l0) / c.winch_radius + off
    geo = cal.Geometry(robot.exits, c.l0, c.winch_radius, off, sign, attachments=robot.platform.attachments)
    return geo, cal.Problem(phi=phi, p0=p0, rot0=R0)


@pytest.mark.parametrize("path", [SPATIAL, PLANAR])
def test_rigid_jacobian_matches_central_differences(path):
    """Poses (rotation vectors away from zero, so J_l(w) matters), exit points, attachments, l0, radii, offsets."""
    robot = load_any_robot(path)
    rng = np.random.default_rng(3)
    geo, prob = _problem(robot, 4, rng)
    for groups in (("exit_points", "attachment", "l0", "winch_radius"), ("attachment", "angle_offset")):
        g, gauge, notes = cal.resolve_fit(groups, "none", robot.n, robot.kind)
        lay = cal.Layout(geo, prob, cal.Fit(g, gauge, notes, cal.PRIOR_DEFAULT, 1e-5))
        assert np.abs(lay.residuals(lay.x0(), 1e-5, 1e-4, prior=False)).max() < 1e-6  # the poses' own lengths
        x = lay.x0() + rng.normal(0, 30, lay.size) * lay.units
        assert_jacobian_matches_differences(lay, x)


@pytest.mark.parametrize("path", [SPATIAL, PLANAR])
def test_platform_frame_gauge_is_explicit(path):
    """With attachments fitted the platform frame's 6 (planar 3) motions are a gauge, named and removed from the
    attachments' basis: moving the frame on the platform (b → R0ᵀ(b − c), the poses compensating) leaves every
    length as it was, and the basis has no component along it."""
    robot = load_any_robot(path)
    geo, prob = _problem(robot, 4, np.random.default_rng(5))
    g, gauge, notes = cal.resolve_fit(FIT, "none", robot.n, robot.kind)
    assert gauge[-1] == cal.PLATFORM_GAUGE and any("platform frame" in n for n in notes)
    lay = cal.Layout(geo, prob, cal.Fit(g, gauge, notes, cal.PRIOR_DEFAULT, 1e-5))
    d, n = robot.platform.dim, robot.n
    assert lay.bases["attachment"].shape == (d * n, d * n - robot.dof)
    b = robot.platform.attachments
    motions = [np.tile(e, n) for e in np.eye(d)]
    motions += ([np.cross(e, b - b.mean(axis=0)).ravel() for e in np.eye(3)] if d == 3 else
                [np.column_stack([-(b - b.mean(0))[:, 1], (b - b.mean(0))[:, 0]]).ravel()])
    assert np.abs(lay.bases["attachment"].T @ np.column_stack(motions)).max() < 1e-12


# ------------------------------------------------------------------------------------------------ spatial8

def _truth_units(sol: cal.Solution, true: rg.RigidRobot) -> np.ndarray:
    """The true robot as the solution's reduced parameter vector (units), in its gauges: exit points Kabsch-aligned
    onto the nominal ones, attachments likewise in the platform frame."""
    lay = sol.layout
    nom = lay.nominal
    out = []
    for g in lay.slices:
        if g in cal.POINT_GROUPS:
            t, n = (true.exits, nom.exit_points) if g == "exit_points" else (true.platform.attachments,
                                                                               nom.attachments)
            pad = lambda p: np.column_stack([p, np.zeros(len(p))]) if p.shape[1] == 2 else p  # noqa: E731
            at = umeyama(pad(t), pad(n)).apply(pad(t))[:, :t.shape[1]]
            out.append(lay.bases[g].T @ (at - n).ravel())
        else:
            out.append(getattr(true.cables, g))
    beta = np.concatenate(out)
    return beta / lay.units[lay.P0:][:beta.size]


def _check_truth(res, true: rg.RigidRobot, min_identified: int) -> None:
    sol, idf = res.solution, res.solution.ident
    lay = sol.layout
    beta = sol.x[lay.P0:] / lay.units[lay.P0:]
    err = idf.vectors.T @ (beta - _truth_units(sol, true))
    sigma = 1.0 / idf.singular_values
    assert idf.n_identified >= min_identified, sigma
    assert_consistent(err[idf.identified] / sigma[idf.identified])


def _fk_errors(robot: rg.RigidRobot, res, true: rg.RigidRobot) -> np.ndarray:
    """RMS position error (m) of the rigid FK of the log's lengths with ``robot`` against the truth, put into the
    calibration's frame (the true exit points Kabsch-aligned onto the nominal ones)."""
    log, sim = res.log, res.simulation
    c = robot.cables
    lengths = c.l0 + c.winch_radius * (log.theta - c.angle_offset) / c.angle_sign
    fk = rk.solve(robot, lengths)
    frame = umeyama(true.exits, load_any_robot(SPATIAL).exits)
    return np.sqrt(np.mean((fk.position - frame.apply(sim.position)) ** 2))


def test_spatial_self_calibration_identifies_what_it_says():
    """spatial8, 0.5 mm on every exit point, attachment and l0, a 1 s circle and a 1 s line (40 samples): the
    combinations the reduced information calls identified (21 of 44) are the truth's to their σ (chi-square style),
    the residuals fall from the geometry error's 0.11-0.58 mm to below the resolvers' 2 µm, and the calibrated
    file's FK is nearer the truth than the nominal's.

    At 2 mm the same logs identify the same 21, but the finest (σ 0.2-5 µm) come out 4-20 µm off (up to 23σ):
    the 23 combinations these two motions cannot see keep the nominal's 2 mm error, whose second-order effect
    the identified ones absorb (at 0.5 mm, 16× less: within 2σ)."""
    res = _calibrated(SPATIAL)
    paths, sims = _logs(SPATIAL)
    true = true_robot(sims[0])
    _check_truth(res, true, 20)  # measured 21 of 44
    r = res.document["residuals"]
    assert max(r["after_rms"]) < 2.5e-6 and min(r["before_rms"]) > 8e-5, r  # measured 0.8 µm; 0.11-0.58 mm
    assert 1e-6 < res.solution.sigma_length < 4e-6  # the resolvers' 16 bits on a 36 mm winch and their noise
    doc = res.document
    assert doc["platform"] == "spatial" and cal.PLATFORM_GAUGE in doc["gauge"] and "b8.z" in doc["parameters"]
    validate(doc, "calibration", path="calibrated.metrics.json")
    # the calibrated robot file is a rigid robot file cdpr reads, with the fitted attachments
    written = rigid_robot_from_dict(tomllib.loads(Path(res.written[0]).read_text()))
    np.testing.assert_allclose(written.platform.attachments, res.solution.geometry.attachments, rtol=0, atol=1e-12)
    assert written.cables.calibration is not None and 0 < written.cables.calibration.l0 < 0.01
    for sim in sims:
        e_cal, e_nom = _fk_errors(written, sim, true), _fk_errors(load_any_robot(SPATIAL), sim, true)
        assert e_cal < 0.5 * e_nom, (e_cal, e_nom)


def test_planar_self_calibration():
    """planar4 with 0.2 mm, its one redundant cable: 11 of its 14 combinations identified, each within its σ of the
    truth (at 0.5 mm their errors come out 1.3-1.6× their σ on average, beyond the check: the three unseen
    combinations' second-order effect, larger on its small 0.2 × 0.1 m platform), the residuals to the sensors'."""
    res = _calibrated(PLANAR)
    _, sims = _logs(PLANAR)
    _check_truth(res, true_robot(sims[0]), 10)  # measured 11 of 14
    r = res.document["residuals"]
    assert max(r["after_rms"]) < 2.5e-6 and min(r["before_rms"]) > 1e-5, r  # measured 0.9 µm; 18-35 µm
    assert res.document["platform"] == "planar" and "b4.y" in res.document["parameters"]
    assert "b4.z" not in res.document["parameters"]


# ------------------------------------------------------------------------------------------------ refusals

def test_rigid_log_at_rest_is_refused(tmp_path):
    paths, sims = _logs(SPATIAL)
    rest = sims[0].log.slice(slice(0, 40))  # the first 0.4 s: the simulator's rest before the motion
    write_log(rest, tmp_path / "rest.mcap")
    with pytest.raises(InputError, match=r"barely moves.*one pose.*rank \d+ of 44 \(condition"):
        run(CalibrateConfig(logs=(str(tmp_path / "rest.mcap"),), out=str(tmp_path / "c.toml"), robot=str(SPATIAL),
                            fit=FIT, samples=10, plot=False))


@pytest.mark.parametrize("robot, args, expect", [
    (SPATIAL, ["--homing", "auto"], "--homing: initial-pose self-calibration is not modelled for a spatial rigid"),
    (PLANAR, ["--fit", "l0,pulley_radius"], "--fit: pulley_radius: pulleys are not modelled on a planar rigid"),
    (Path(__file__).resolve().parents[1] / "sample_logs" / "robot.toml", ["--fit", "exit_points,attachment"],
     "--fit: attachment: robot"),
])
def test_what_rigid_calibration_does_not_model_is_one_line(tmp_path, robot, args, expect):
    paths, _ = _logs(SPATIAL)
    res = CliRunner().invoke(cli, ["calibrate", paths[0], "--robot", str(robot), "-o", str(tmp_path / "c.toml"),
                                   *args])
    assert res.exit_code != 0 and expect in res.output and res.output.count("\n") == 1, res.output
