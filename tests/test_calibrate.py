"""`cdpr calibrate` against the simulator's truth (issue 28): the log's metadata holds the true robot, which
calibrate itself never reads.

* the analytic Jacobian of the identification problem against central differences;
* self-calibration of sample_logs/calibration.mcap (four cables): the combinations the SVD calls identified
  are the truth's to 2σ, the two it cannot see are named;
* a tracker (100 Hz, 0.1 mm noise) in another frame: every exit point (after the gauge's rigid alignment) and l0
  within 0.3 mm and their stated σ; in the robot's own frame: no alignment needed;
* an 8-cable robot of two rings with a 5 mm geometry error: ≤ 0.5 mm with a tracker;
* a robot at rest is refused; the command's outputs (robot TOML cdpr reads back, metrics JSON, figure) and
  its one-line errors.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_robot, robot_from_dict, robot_to_toml
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.evaluation.reference import umeyama
from cdpr_cli.errors import CdprWarning, InputError
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.ingest.reference import ReferenceOptions
from cdpr_cli.jobs.calibrate import CalibrateConfig, run
from cdpr_cli.jobs.reference_eval import ReferenceConfig
from cdpr_cli.schemas_util import validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
CAL_LOG = SAMPLES / "calibration.mcap"
NOMINAL = SAMPLES / "robot.toml"
FRAME_W = np.array([0.1, -0.2, 0.5])  # the tracker's frame: robot = R(FRAME_W) · tracker + FRAME_T
FRAME_T = np.array([2.0, -1.0, 0.3])


@cache
def _read(log_path: Path):
    return read_log(log_path)


def true_robot(log_path: Path):
    return robot_from_dict(tomllib.loads(_read(log_path).metadata["true_robot_toml"]))


def write_tracker(log_path: Path, out: Path, *, other_frame: bool, rate: float = 100.0, noise: float = 1e-4,
                  seed: int = 7) -> Path:
    """A tracker's CSV of the log's true positions: ``rate`` Hz, ``noise`` m (1σ) per coordinate, in another
    frame (robot = R · tracker + t) or the robot's own."""
    log = _read(log_path)
    t = np.arange(log.t[0], log.t[-1], 1.0 / rate)
    p = np.column_stack([np.interp(t, log.t, log.truth.p[:, c]) for c in range(3)])
    if other_frame:
        p = (p - FRAME_T) @ cal.rotation(FRAME_W)
    p = p + np.random.default_rng(seed).normal(0.0, noise, p.shape)
    np.savetxt(out, np.column_stack([t, p]), delimiter=",", header="t,x,y,z", comments="", fmt="%.9f")
    return out


def assert_jacobian_matches_differences(lay, x: np.ndarray) -> None:  # noqa: ANN001 - a cal.Layout
    """The layout's analytic sparse Jacobian at ``x`` against central differences of its residuals."""
    J = lay.jacobian(x, 1e-5, 1e-4).toarray()
    num = np.empty_like(J)
    for j in range(lay.size):
        h = np.zeros(lay.size)
        h[j] = 1e-3 * lay.units[j]
        num[:, j] = (lay.residuals(x + h, 1e-5, 1e-4) - lay.residuals(x - h, 1e-5, 1e-4)) / (2 * h[j])
    np.testing.assert_allclose(J, num, rtol=1e-5, atol=1e-4 * np.abs(num).max())


def assert_consistent(z: np.ndarray) -> None:
    """Errors over their stated σ as a consistent estimate's are: 90 % or more within 2σ (of n normal draws,
    5 % fall outside), none beyond 3σ, mean square ≤ 2 (1 on average)."""
    z = np.abs(np.asarray(z))
    assert np.mean(z <= 2.0) >= 0.9 and z.max() <= 3.0 and np.mean(z**2) <= 2.0, np.round(z, 2)


def calibrate(tmp: Path, logs, robot, *, reference: Path | None = None, align: bool = False, samples: int = 80,
              fit=("exit_points", "l0")):
    ref = None if reference is None else ReferenceConfig(path=str(reference), options=ReferenceOptions(), align=align)
    return run(CalibrateConfig(logs=tuple(str(p) for p in logs), out=str(tmp / "calibrated.toml"), robot=str(robot),
                               fit=tuple(fit), samples=samples, reference=ref, plot=False))


@cache
def _sample_run(kind: str):
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="cdpr-calibrate-"))
    if kind == "self":  # the two in-plane twists: said in one warning
        with pytest.warns(CdprWarning, match="2 of 10 parameter combinations are not identified"):
            return calibrate(tmp, [CAL_LOG], NOMINAL)
    ref = write_tracker(CAL_LOG, tmp / "tracker.csv", other_frame=kind == "tracker")
    return calibrate(tmp, [CAL_LOG], NOMINAL, reference=ref, align=kind == "tracker")


# ------------------------------------------------------------------------------------------------ the core

def test_jacobian_matches_central_differences(pentagon_robot):
    """Every group, a tracker in another frame: the analytic sparse Jacobian is the residuals' derivative."""
    r = pentagon_robot
    rng = np.random.default_rng(3)
    p = r.home + rng.normal(0, 0.2, (6, 3))
    sign = np.array([1, -1, 1, 1, -1.0])
    off = rng.normal(0, 0.5, 5)
    theta = (np.linalg.norm(p[:, None] - r.exit_points[None], axis=2) - r.l0) / r.winch_radius
    phi = sign * theta + off
    geo = cal.Geometry(r.exit_points, r.l0, r.winch_radius, off, sign)
    R0 = cal.rotation(np.array([0.3, 0.1, -0.2]))
    ref = (p - 0.1) @ R0
    prob = cal.Problem(phi=phi, p0=p + 1e-3, ref=ref, frame="fit", R0=R0, t0=np.full(3, 0.1))
    for groups in (("exit_points", "l0", "winch_radius"), ("exit_points", "winch_radius", "angle_offset")):
        g, gauge, notes = cal.resolve_fit(groups, "fit", r.n)
        lay = cal.Layout(geo, prob, cal.Fit(g, gauge, notes, cal.PRIOR_DEFAULT, 1e-5))
        x = lay.x0() + rng.normal(0, 1, lay.size) * lay.units
        x[lay.frame_slice] = [0.02, -0.01, 0.03, 1e-3, 2e-3, -1e-3]
        assert_jacobian_matches_differences(lay, x)


def test_gauge_basis_is_the_kabsch_alignment(paper_robot):
    """The exit points move only orthogonally to the rigid motions: Kabsch-aligning any geometry onto the
    nominal puts it in that basis's span (the way the tests compare to the truth)."""
    a = paper_robot.exit_points
    N = cal.gauge_basis(a, ("translation", "rotation"))
    assert N.shape == (12, 6)
    other = a @ cal.rotation(np.array([0.01, -0.02, 0.03])).T + [0.1, 0.2, -0.1]
    other = other + np.random.default_rng(1).normal(0, 2e-3, a.shape)
    d = (umeyama(other, a).apply(other) - a).ravel()
    np.testing.assert_allclose(N @ (N.T @ d), d, atol=1e-12)


def test_l0_and_offset_together_hold_the_offsets():
    groups, gauge, notes = cal.resolve_fit(("exit_points", "l0", "angle_offset"), "none", 4)
    assert groups == ("exit_points", "l0") and any("one parameter" in n for n in notes)
    assert cal.resolve_fit(("exit_points", "l0", "winch_radius"), "none", 4)[1][-1] == "scale"
    assert cal.resolve_fit(("exit_points", "l0"), "robot", 4)[1] == ()


# -------------------------------------------------------------------------------- the bundled sample log

def _truth_units(sol: cal.Solution, true) -> np.ndarray:
    """The true robot as the solution's reduced parameter vector (units), put into its gauge (Kabsch onto
    the nominal exit points, which is what the gauge's basis means)."""
    lay = sol.layout
    nom = lay.nominal
    out = []
    for g in lay.slices:
        if g == "exit_points":
            at = umeyama(true.exit_points, nom.exit_points).apply(true.exit_points)
            out.append(lay.N.T @ (at - nom.exit_points).ravel())
        else:
            out.append(getattr(true, g))
    beta = np.concatenate(out)
    return beta / lay.units[3 * lay.problem.K:][:beta.size]


def test_self_calibration_identified_combinations_are_the_truths():
    res = _sample_run("self")
    sol, idf = res.solution, res.solution.ident
    lay = sol.layout
    beta = sol.x[3 * lay.problem.K:] / lay.units[3 * lay.problem.K:]
    err = idf.vectors.T @ (beta - _truth_units(sol, true_robot(CAL_LOG)))
    sigma = 1.0 / idf.singular_values
    # 4 coplanar exit points: the four lengths obey one linear relation in l² (an affine dependence), which
    # fixes 8 of the 10 geometry parameters left by the gauge (measured σ 0.1 µm to 0.04 mm)
    assert idf.n_identified == 8, sigma
    assert np.all(np.abs(err[idf.identified]) <= 2 * sigma[idf.identified]), (err, sigma)
    assert np.all(sigma[idf.identified] < 0.1)  # mm units: every identified combination to 0.1 mm
    unseen = [c["description"] for c in res.document["combinations"] if not c["identified"]]
    assert len(unseen) == 2 and all(".z" not in d and "l0" not in d for d in unseen), unseen  # in-plane twists
    r = res.document["residuals"]
    assert max(r["after_rms"]) < 3e-6 < 3e-4 < min(r["before_rms"])  # 2 µm sensors; 0.56 mm at the nominal
    assert 1e-6 < sol.sigma_length < 3e-6  # the resolvers' 16 bits and 5e-5 rad on a 36 mm winch: 2.0 µm
    # l0 alone: each within 2σ and 0.1 mm of the truth
    true = true_robot(CAL_LOG)
    sig = sol.parameter_sigma()["l0"]
    assert np.all(np.abs(sol.geometry.l0 - true.l0) <= np.minimum(2 * sig, 1e-4)), (sol.geometry.l0 - true.l0, sig)


def test_two_logs_of_one_robot_calibrate_together(tmp_path):
    """The circle and the spiral (one true robot, each its own noise): their samples are chosen over both."""
    logs = [SAMPLES / "circle_resolver.mcap", SAMPLES / "spiral_resolver.mcap"]
    with pytest.warns(CdprWarning, match="not identified"):
        res = calibrate(tmp_path, logs, NOMINAL, samples=80)
    assert res.document["samples"]["candidates"] == 10002 and res.document["logs"] == [str(p) for p in logs]
    sol = res.solution
    z = (sol.geometry.l0 - true_robot(logs[0]).l0) / sol.parameter_sigma()["l0"]
    assert sol.ident.n_identified == 8 and np.all(np.abs(z) <= 2.0), z  # measured ≤ 1.2σ (σ 0.06 mm)


@pytest.mark.parametrize("kind", ["tracker", "robot_frame"])
def test_tracker_recovers_every_exit_point_and_l0(kind):
    res = _sample_run(kind)
    sol, true = res.solution, true_robot(CAL_LOG)
    assert res.solution.ident.identified.all()
    a = true.exit_points
    if kind == "tracker":  # the gauge leaves a rigid motion free: compare after it
        a = umeyama(a, sol.geometry.exit_points).apply(a)
        R = sol.R
        assert np.degrees(np.arccos((np.trace(R.T @ cal.rotation(FRAME_W)) - 1) / 2)) < 0.05
    sig = sol.parameter_sigma()
    e_a = np.abs(sol.geometry.exit_points - a)
    e_l = np.abs(sol.geometry.l0 - true.l0)
    assert e_a.max() < 3e-4 and e_l.max() < 3e-4, (e_a, e_l)  # measured ≤ 0.06 mm
    z = np.concatenate([(e_a / sig["exit_points"]).ravel(), e_l / sig["l0"]])
    assert np.all(z <= 2.0), z
    assert 0.08e-3 < sol.sigma_ref < 0.12e-3  # the tracker's 0.1 mm, re-estimated from the residuals


def test_eight_cable_robot_with_a_5mm_error(tmp_path):
    """Two rings of four exit points over the workspace; the nominal file 5 mm (1σ) off in every exit-point
    coordinate and l0: the tracker recovers all of it to 0.5 mm, the self-calibration its identified part."""
    ang = np.pi / 4 * np.arange(8)
    up = np.arange(8) % 2 == 0
    a = np.column_stack([np.where(up, 1.5, 1.3) * np.cos(ang), np.where(up, 1.5, 1.3) * np.sin(ang),
                         np.where(up, 2.0, 1.8)])
    paper = load_robot()
    true = replace(paper, name="ring8", exit_points=a, home=np.array([0.0, 0.0, 1.0]),
                   l0=np.linalg.norm(a - [0.0, 0.0, 1.0], axis=1), winch_radius=np.full(8, 0.036),
                   motor_inertia=np.full(8, 5.12e-4), torque_constant=np.full(8, 0.3),
                   coulomb_friction=np.zeros(8), viscous_friction=np.full(8, 1e-3), motor_names=(),
                   angle_sign=None, angle_offset=None, coulomb_ripple=None, cogging_periods=None, cogging_phase=None)
    (tmp_path / "true.toml").write_text(robot_to_toml(true))
    rng = np.random.default_rng(11)
    nominal = true.with_geometry(a + rng.normal(0, 5e-3, a.shape), true.l0 + rng.normal(0, 5e-3, 8))
    (tmp_path / "nominal.toml").write_text(robot_to_toml(nominal))
    pts = [(0.3, 0, 1.0), (0, 0.3, 1.1), (-0.3, 0, 0.9), (0, -0.3, 1.2), (0.2, 0.2, 0.8), (-0.2, 0.2, 1.2),
           (-0.2, -0.2, 0.8), (0.2, -0.2, 1.1), (0, 0, 1.0)]
    (tmp_path / "wp.toml").write_text("rest = 0.2\n" + "".join(
        f"[[waypoint]]\np = [{x}, {y}, {z}]\nduration = 1.0\ndwell = 0.1\n" for x, y, z in pts))
    log = tmp_path / "ring8.mcap"
    out = CliRunner().invoke(cli, ["simulate", "--robot", str(tmp_path / "true.toml"), "--trajectory", "waypoints",
                                   "--waypoints", str(tmp_path / "wp.toml"), "--sensor", "resolver", "--rate", "200",
                                   "--no-friction", "--seed", "3", "-q", "-o", str(log)])
    assert out.exit_code == 0, out.output
    ref = write_tracker(log, tmp_path / "tracker.csv", other_frame=True)
    res = calibrate(tmp_path, [log], tmp_path / "nominal.toml", reference=ref, align=True, samples=60)
    sol = res.solution
    at = umeyama(a, sol.geometry.exit_points).apply(a)
    assert np.abs(sol.geometry.exit_points - at).max() < 5e-4  # measured 0.05 mm
    assert np.abs(sol.geometry.l0 - true.l0).max() < 5e-4  # measured 0.08 mm
    assert np.abs(nominal.l0 - true.l0).max() > 5e-3  # the error was there to recover
    # without the tracker: the identified combinations are the truth's to 2σ
    res = calibrate(tmp_path, [log], tmp_path / "nominal.toml", samples=60)
    sol, idf = res.solution, res.solution.ident
    lay = sol.layout
    beta = sol.x[3 * lay.problem.K:] / lay.units[3 * lay.problem.K:]
    err = idf.vectors.T @ (beta - _truth_units(sol, true))
    sigma = 1.0 / idf.singular_values
    assert idf.n_identified >= 20, sigma
    assert_consistent(err[idf.identified] / sigma[idf.identified])  # measured: 25 of 26 within 2σ, one at 2.13σ


def test_winch_radii_and_angle_offsets_against_a_tracker(tmp_path):
    """A nominal file with every winch radius 0.5 % large and l0 left as it is: fitting radii and angle offsets
    (l0 held) recovers the true radius and the offsets that carry the l0 error, o = s (l0_nominal − l0_true)/r."""
    nominal = load_robot(NOMINAL)
    (tmp_path / "r.toml").write_text(robot_to_toml(replace(nominal, winch_radius=nominal.winch_radius * 1.005)))
    ref = write_tracker(CAL_LOG, tmp_path / "tracker.csv", other_frame=False)
    sol = calibrate(tmp_path, [CAL_LOG], tmp_path / "r.toml", reference=ref, samples=60,
                    fit=("exit_points", "winch_radius", "angle_offset")).solution
    true = true_robot(CAL_LOG)
    sig = sol.parameter_sigma()
    e_r = sol.geometry.winch_radius - true.winch_radius
    e_o = sol.geometry.angle_offset - (nominal.l0 - true.l0) / true.winch_radius
    # a radius to 20 µm of 36 mm; an offset to 0.3 mm of cable (measured ≤ 3.5 µm, 5.4 mrad = 0.2 mm)
    assert np.abs(e_r).max() < 2e-5 and np.abs(e_o * true.winch_radius).max() < 3e-4, (e_r, e_o)
    assert_consistent(np.concatenate([e_r / sig["winch_radius"], e_o / sig["angle_offset"]]))


# ------------------------------------------------------------------------------------ refusals and outputs

def test_robot_at_rest_is_refused(tmp_path):
    log = _read(CAL_LOG)
    rest = log.slice(slice(0, int(np.searchsorted(log.t, 0.45))))
    write_log(rest, tmp_path / "rest.mcap")
    with pytest.raises(InputError, match=r"barely moves.*one pose.*rank \d+ of 10 \(condition"):
        calibrate(tmp_path, [tmp_path / "rest.mcap"], NOMINAL)


def test_tracker_in_another_frame_without_align_is_refused(tmp_path):
    ref = write_tracker(CAL_LOG, tmp_path / "tracker.csv", other_frame=True)
    with pytest.raises(InputError, match="another frame.*--align"):
        calibrate(tmp_path, [CAL_LOG], NOMINAL, reference=ref)


def test_command_writes_a_robot_file_metrics_and_figure(tmp_path):
    out = tmp_path / "cal.toml"
    res = CliRunner().invoke(cli, ["calibrate", str(CAL_LOG), "--robot", str(NOMINAL), "-o", str(out),
                                   "--samples", "40"])
    assert res.exit_code == 0, res.output
    assert "identified 8 of 10 combinations" in res.output and "NOT identified" in res.output
    text = out.read_text()
    # the command as typed again, from what click parsed (not the test runner's argv)
    assert text.startswith("# Calibrated by cdpr") and text.splitlines()[1].startswith("#   cdpr calibrate ")
    robot = load_robot(out)
    assert robot.calibration is not None and 0 < robot.calibration.l0 < 1e-4
    doc = json.loads((tmp_path / "cal.metrics.json").read_text())
    assert doc["format"] == "cdpr.calibration/1" and doc["n_identified"] == 8
    validate(doc, "calibration", path="cal.metrics.json")
    assert (tmp_path / "cal.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("args, expect", [
    (["--fit", "exit_points,nonsense"], "--fit: unknown parameter group 'nonsense'"),
    (["--samples", "3"], "--samples: must be 10 to 2000"),
    (["--reference", "nope.csv", "--sync", "auto", str(CAL_LOG)], "with one --reference"),
    (["--reference", "nope.csv", "--align", "--correct-scale"], "--correct-scale: calibrate fits the tracker's"),
])
def test_bad_options_are_one_line_errors(tmp_path, args, expect):
    res = CliRunner().invoke(cli, ["calibrate", str(CAL_LOG), "--robot", str(NOMINAL), "-o",
                                   str(tmp_path / "c.toml"), *args])
    assert res.exit_code == 2 and expect in res.output and len(res.output.strip().splitlines()) == 1, res.output


# ------------------------------------------------------------------------ estimate with the calibrated file

@cache
def _estimate(log: str, robot: str, sensors: tuple[int, ...] | None = (1, 3), tuning: str = "experiment") -> dict:
    from cdpr_cli.jobs.estimate import EstimateConfig
    from cdpr_cli.jobs.estimate import run as estimate

    return estimate(EstimateConfig(log=str(SAMPLES / log), robot=robot, filter="ekf-p", sensors=sensors,
                                   tuning=tuning, friction_comp="coulomb")).metrics


@pytest.mark.parametrize("log", ["circle_resolver.mcap", "spiral_resolver.mcap"])
def test_estimate_with_the_calibrated_file_is_the_true_geometrys(log, tmp_path):
    """Two resolvers {1,3}: with the file calibrated against the tracker (in the robot's frame) the estimate is
    the one the true geometry gives, and σ is honest (2σ coverage ≥ 0.7 per axis) with the fitted [calibration]
    alone. The position RMS is not 0.7× the nominal robot's: the geometry's 1 mm is not what limits it here
    (true robot against nominal, mm: circle 2.64/2.85/1.84 vs 2.67/2.65/2.22; spiral 4.03/5.12/2.27 vs
    3.99/5.02/2.67: the rest is the free arc's cogging drift, README "Geometry uncertainty")."""
    calibrated = str(_sample_run("robot_frame").written[0])
    (tmp_path / "true.toml").write_text(_read(SAMPLES / log).metadata["true_robot_toml"])
    m, t = _estimate(log, calibrated), _estimate(log, str(tmp_path / "true.toml"))
    for ax in "xyz":
        rms, rms_true = m["position_error"]["rms"][ax], t["position_error"]["rms"][ax]
        assert abs(rms - rms_true) <= 0.01 * rms_true + 2e-5, (ax, rms, rms_true)  # measured ≤ 0.015 mm apart
        assert m["consistency"]["position"]["coverage_2sigma"][ax] >= 0.7
    nominal = _estimate(log, str(NOMINAL))
    assert m["position_error"]["rms"]["z"] < 0.9 * nominal["position_error"]["rms"]["z"]  # the geometry's part


@pytest.mark.filterwarnings("ignore:.*mean NIS:cdpr_cli.errors.CdprWarning")  # the nominal's, as it should
def test_estimate_with_all_four_resolvers_loses_the_geometry_error():
    """Where the geometry is what limits the estimate (all four resolvers, the sensors tuning: nominal RMS
    0.20 / 0.40 / 0.10 mm, 2σ coverage ≤ 0.01, mean NIS 3e5), the calibrated file (80 samples) takes it to
    0.027 / 0.012 / 0.020 mm (the true robot: 0.003) with σ that covers it."""
    calibrated = str(_sample_run("robot_frame").written[0])
    m = _estimate("circle_resolver.mcap", calibrated, None, "sensors")
    nominal = _estimate("circle_resolver.mcap", str(NOMINAL), None, "sensors")
    for ax in "xyz":
        assert m["position_error"]["rms"][ax] < min(0.2 * nominal["position_error"]["rms"][ax], 5e-5), ax
        assert m["consistency"]["position"]["coverage_2sigma"][ax] >= 0.7
        assert nominal["consistency"]["position"]["coverage_2sigma"][ax] < 0.1


def test_figure_draws_the_residuals_and_combinations_on_passed_axes():
    from matplotlib.figure import Figure

    from cdpr_cli.report.figures_calibrate import plot_combinations, plot_residuals

    doc = _sample_run("tracker").document
    a, b = Figure().subplots(1, 2)
    plot_residuals(a, doc)
    plot_combinations(b, doc)
    heights = [p.get_height() for p in a.patches]
    assert len(heights) == 2 * 7  # four cables and the tracker's x, y, z, before and after
    assert heights[:4] == pytest.approx(np.array(doc["residuals"]["before_rms"]) * 1e6)
    assert len(b.patches) == doc["n_parameters"] and [t.get_text() for t in b.get_legend().texts] == ["identified"]
