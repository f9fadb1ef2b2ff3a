"""Forward kinematics of rigid platforms (issue 25 item 4), against poses whose lengths are known in closed form."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.rigid_config import load_any_robot

ROBOTS = Path(__file__).parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"


def _motion(robot: rg.RigidRobot, n: int = 4000, seconds: float = 8.0):
    """A pose trajectory about home: a 0.3–0.4 m Lissajous path turning by up to 0.3 rad (0.2 rad in the plane)."""
    t = np.linspace(0.0, seconds, n)
    p0, _ = rk.home_pose(robot)
    if robot.kind == "spatial":
        p = p0 + np.column_stack([0.4 * np.cos(t), 0.3 * np.sin(t), 0.2 * np.sin(0.5 * t)])
        w = np.column_stack([0.2 * np.sin(t), 0.15 * np.cos(0.7 * t), 0.3 * np.sin(0.3 * t)])
        return p, rg.quat_exp(w)
    return p0 + np.column_stack([0.3 * np.cos(t), 0.2 * np.sin(t)]), (0.2 * np.sin(t))[:, None]


@pytest.fixture(scope="module", params=[SPATIAL, PLANAR], ids=["spatial8", "planar4"])
def robot(request):
    return load_any_robot(request.param)


def test_exact_lengths_give_the_pose_back_along_a_log(robot):
    p, e = _motion(robot)
    sol = rk.solve(robot, rk.lengths(robot, p, e))
    assert not sol.flagged.any()
    assert np.max(np.abs(sol.position - p)) < 1e-9
    assert np.max(np.abs(rg.rotation_error(sol.rotation, e))) < 1e-9
    for cables in rk.choose_schemes(robot).kept[1:5]:  # minimal schemes too: warm starts stay on the log's branch
        s = rk.solve(robot, rk.lengths(robot, p[::20], e[::20]), cables)
        assert not s.flagged.any() and np.max(np.abs(s.position - p[::20])) < 1e-9, s.name


def test_the_length_jacobian_is_the_derivative_of_the_lengths(robot):
    p, e = _motion(robot, n=7)
    p, e = p[3], e[3]
    J = rk.length_jacobian(robot, p, e)
    h = 1e-6
    for j in range(robot.dof):
        step = np.zeros(robot.dof)
        step[j] = h
        plus = rk.lengths(robot, *rk._retract(robot, p, e, step))
        minus = rk.lengths(robot, *rk._retract(robot, p, e, -step))
        np.testing.assert_allclose((plus - minus) / (2 * h), J[:, j], rtol=0, atol=1e-8)


def test_rotation_helpers_agree_with_the_model():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(50, 3))
    e = rg.quat_exp(w)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-15)
    for k in range(5):
        np.testing.assert_allclose(rg.quat_to_matrix(e[k]), rg.rotation(e[k]), atol=1e-14)
    short = w * np.where(np.linalg.norm(w, axis=1) > np.pi, 0.0, 1.0)[:, None]  # log is the shorter way round
    np.testing.assert_allclose(rg.quat_log(rg.quat_exp(short)), short, atol=1e-12)
    np.testing.assert_allclose(rg.quat_to_matrix(rg.quat_multiply(e[0], e[1])),
                               rg.quat_to_matrix(e[0]) @ rg.quat_to_matrix(e[1]), atol=1e-14)


def test_the_band_is_the_size_of_the_all_cable_error(robot):
    """Issue 25: the band per position *and rotation* axis within 5× of the all-cable FK's actual RMS error (and
    not below a fifth of it), 0.1 mm (1σ) of noise on every length; the all-cable solution beats the minimal ones."""
    p, e = _motion(robot, n=1500)
    rng = np.random.default_rng(7)
    l = rk.lengths(robot, p, e) + rng.normal(0.0, 1e-4, (p.shape[0], robot.n))
    schemes = rk.choose_schemes(robot)
    first = rk.solve(robot, l, schemes.kept[0])
    sols = [first] + [rk.solve(robot, l, c, near=first) for c in schemes.kept[1:]]
    band = rk.pose_band(robot, sols)
    assert band.schemes[0] == schemes.names[0] and band.used.mean() > 0.99
    allc = sols[0]
    rms_p = np.sqrt(np.mean((allc.position - p) ** 2, axis=0))
    rms_r = np.sqrt(np.mean(rg.rotation_error(allc.rotation, e) ** 2, axis=0))
    for sigma, rms in ((band.sigma_position, rms_p), (band.sigma_rotation, rms_r)):
        assert np.all(sigma <= 5 * rms) and np.all(sigma >= rms / 5), (sigma, rms)
    minimal = [np.sqrt(np.mean((s.position[~s.flagged] - p[~s.flagged]) ** 2)) for s in sols[1:]]
    assert np.sqrt(np.mean(rms_p**2)) < np.median(minimal)


def test_ill_conditioned_subsets_are_skipped_and_named():
    robot = load_any_robot(SPATIAL)
    ch = rk.choose_schemes(robot)
    assert ch.names[0] == "FK12345678" and len(ch.kept) + len(ch.skipped) == 1 + 28
    assert ch.skipped and all(k > rk.MAX_CONDITION for _, k in ch.skipped)
    assert all(ch.condition[n] <= rk.MAX_CONDITION for n in ch.names[1:])
    with pytest.raises(ValueError, match="5 cables cannot fix the 6 degrees of freedom"):
        rk.solve(robot, np.ones((2, 8)), (0, 1, 2, 3, 4))


def test_a_missing_length_is_flagged_not_solved():
    robot = load_any_robot(PLANAR)
    p, e = _motion(robot, n=300)
    l = rk.lengths(robot, p, e)
    l[100, 2] = np.nan
    sol = rk.solve(robot, l)
    assert sol.flagged[100] and np.count_nonzero(sol.flagged) == 1
    assert np.max(np.abs(sol.position[~sol.flagged] - p[~sol.flagged])) < 1e-9


def test_the_measured_cables_span_is_told_direction_by_direction():
    """All eight cables fix the spatial frame's pose; five leave one direction free, named; the planar robot's
    three of four fix its three DOF."""
    robot = load_any_robot(SPATIAL)
    p, e = _motion(robot, n=50)
    assert rk.kinematic_span(robot, tuple(range(8)), p, e).full
    span = rk.kinematic_span(robot, (0, 1, 2, 3, 4), p, e)
    assert span.directions.shape == (1, 6) and span.condition == np.inf
    J = rk.scaled_jacobian(robot, p[span.pose], e[span.pose])[[0, 1, 2, 3, 4]]
    np.testing.assert_allclose(J @ span.directions[0], 0.0, atol=1e-12)  # the free direction moves no cable
    assert rk.describe_direction(robot, span.directions[0]).startswith("position [")
    planar = load_any_robot(PLANAR)
    pp, ep = _motion(planar, n=50)
    assert rk.kinematic_span(planar, (0, 1, 2), pp, ep).full


@pytest.mark.parametrize("path", [SPATIAL, PLANAR], ids=["spatial8", "planar4"])
def test_fk_band_of_a_rigid_platform_end_to_end(path, tmp_path):
    """`cdpr fk-band` on a rigid platform's encoder log: σ per position and rotation axis on stdout and in a
    band.json that validates, within 5× of the all-cable FK's error against the truth; the figure is written."""
    import json

    import jsonschema
    from click.testing import CliRunner

    from cdpr_cli.cli import cli
    from cdpr_cli.ingest import write_log
    from cdpr_cli.log import Log
    from cdpr_cli.schemas_util import load_schema

    robot = load_any_robot(path)
    p, e = _motion(robot, n=1000, seconds=4.0)
    t = np.linspace(0.0, 4.0, p.shape[0])
    cab = robot.cables
    theta = (rk.lengths(robot, p, e) - cab.l0) / cab.winch_radius
    step = 2 * np.pi / 4096  # a 1024-line encoder, 4x decoding: 55 µm of cable
    logged = step * np.round(theta / step)
    write_log(Log(t=t, theta=logged, effort=np.zeros_like(logged), motor_names=cab.motor_names,
                  robot_name=robot.name), tmp_path / "log.mcap")
    out = tmp_path / "band.json"
    res = CliRunner().invoke(cli, ["fk-band", str(tmp_path / "log.mcap"), "--robot", str(path), "-o", str(out),
                                   "--plot", str(tmp_path / "fig")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    jsonschema.validate(doc, load_schema("band"))
    axes = ("x", "y", "z") if robot.kind == "spatial" else ("x", "y")
    rot_axes = ("rx", "ry", "rz") if robot.kind == "spatial" else ("phi",)
    assert doc["platform"] == robot.kind and tuple(doc["sigma"]) == axes and tuple(doc["sigma_rotation"]) == rot_axes
    assert [ln.split()[0] for ln in res.stdout.splitlines()] == [f"sigma_{a}" for a in axes + rot_axes]
    assert (tmp_path / "fig" / "fk_band.png").stat().st_size > 10_000
    sol = rk.solve(robot, cab.cable_lengths(logged))
    rms_p = np.sqrt(np.mean((sol.position - p) ** 2, axis=0))
    rms_r = np.sqrt(np.mean(rg.rotation_error(sol.rotation, e) ** 2, axis=0))
    for sig, rms in ((np.array([doc["sigma"][a] for a in axes]), rms_p),
                     (np.array([doc["sigma_rotation"][a] for a in rot_axes]), rms_r)):
        assert np.all(sig <= 5 * rms) and np.all(sig >= rms / 5), (sig, rms)
