"""`cdpr simulate` on rigid-platform robot files (an MCAP log with the orientation truth, read back), and `cdpr
estimate` refusing such a log with a point-mass robot file in one line. Budget: a few seconds (200 Hz, no Coulomb
friction, short main motions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cdpr_cli.cli import cli
from cdpr_cli.config import loads_toml
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.ingest import read_log
from cdpr_cli.jobs.simulate import SimulateConfig, run
from cdpr_cli.rigid_config import load_any_robot, rigid_robot_from_dict, rigid_robot_to_toml

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"
FAST = dict(rate=200.0, friction=False, sensor="resolver")


def _decode(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(msg)
    return out


@pytest.fixture(scope="module")
def spatial_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("rigid") / "s8.mcap"
    return path, run(SimulateConfig(output=str(path), trajectory="circle", robot=str(SPATIAL), duration=0.5, **FAST))


def test_spatial_log_carries_the_orientation_truth(spatial_run):
    path, res = spatial_run
    sim = res.simulation
    msgs = _decode(path)
    assert set(msgs) == {"/cdpr/motors", "/cdpr/truth", "/cdpr/platform_truth"}
    q = np.array([[m.qw, m.qx, m.qy, m.qz] for m in msgs["/cdpr/platform_truth"]])
    w = np.array([[m.wx, m.wy, m.wz] for m in msgs["/cdpr/platform_truth"]])
    np.testing.assert_array_equal(q, sim.quaternion)
    np.testing.assert_array_equal(w, sim.angular_velocity)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.degrees(2 * np.arccos(q[:, 0].min())) > 9.0  # the 10° tilt of the circle
    log = read_log(path)  # p, v of the platform origin, and the orientation truth of /cdpr/platform_truth
    np.testing.assert_array_equal(log.truth.p, sim.position)
    np.testing.assert_array_equal(log.truth.quaternion, sim.quaternion)
    np.testing.assert_array_equal(log.truth.angular_velocity, sim.angular_velocity)
    assert res.summary["platform"] == "spatial" and res.summary["orientation_tracking_max_deg"] < 0.5
    assert res.summary["tracking_max_m"] < 1e-3 and res.summary["max_abs_phi_m2"] < 1e-12
    robot = rigid_robot_from_dict(loads_toml(log.metadata["nominal_robot_toml"]))
    np.testing.assert_array_equal(robot.platform.attachments, load_any_robot(SPATIAL).platform.attachments)


def test_rigid_robot_toml_round_trips():
    for src in (SPATIAL, PLANAR):
        a = load_any_robot(src)
        b = rigid_robot_from_dict(loads_toml(rigid_robot_to_toml(a)))
        assert isinstance(b, RigidRobot) and b.kind == a.kind
        for x, y in ((a.platform.attachments, b.platform.attachments), (a.platform.inertia, b.platform.inertia),
                     (a.platform.centre_of_mass, b.platform.centre_of_mass), (a.cables.l0, b.cables.l0),
                     (a.cables.exit_points, b.cables.exit_points)):
            np.testing.assert_array_equal(x, y)


def test_planar_simulate_prints_the_orientation_error(tmp_path):
    out = tmp_path / "p4.mcap"
    res = CliRunner().invoke(cli, ["simulate", "--robot", str(PLANAR), "--trajectory", "line", "--rate", "200",
                                   "--no-friction", "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "orientation_error_max_deg:" in res.output and out.is_file()
    yaw = [2 * np.arctan2(m.qz, m.qw) for m in _decode(out)["/cdpr/platform_truth"]]
    assert abs(np.degrees(yaw[-1]) - 15.0) < 0.2


def test_point_mass_log_has_no_platform_channel(tmp_path):
    out = tmp_path / "pm.mcap"
    run(SimulateConfig(output=str(out), trajectory="line", duration=0.8, rate=200.0, friction=False))
    assert set(_decode(out)) == {"/cdpr/motors", "/cdpr/truth"}
    assert read_log(out).truth.quaternion is None


@pytest.mark.parametrize("args, expect", [
    (["--trajectory", "spiral"], "--trajectory: 'spiral' is not available for a spatial rigid platform"),
    (["-o", "x.csv"], "--output: the CSV layout does not carry the orientation truth"),
])
def test_rigid_simulate_refuses_what_it_does_not_model(tmp_path, args, expect):
    args = [str(tmp_path / a) if a == "x.csv" else a for a in args]
    argv = ["simulate", "--robot", str(SPATIAL), *args]
    if "-o" not in args:
        argv += ["-o", str(tmp_path / "x.mcap")]
    res = CliRunner().invoke(cli, argv)
    assert res.exit_code != 0 and expect in res.output and res.output.count("\n") == 1, res.output


def test_estimate_refuses_a_rigid_log_with_a_point_mass_robot_in_one_line(spatial_run, tmp_path):
    """(With its rigid robot file the log is estimated: tests/test_estimate_rigid.py.)"""
    path, _ = spatial_run
    res = CliRunner().invoke(cli, ["estimate", str(path), "-o", str(tmp_path / "est")])
    assert res.exit_code != 0 and res.output.count("\n") == 1, res.output
    assert "rigid platform" in res.output and "orientation" in res.output and "--robot" in res.output
