"""Pose-waypoint files for the rigid-platform simulator (issue 25 item 3): roll–pitch–yaw through the trajectory's
tilt angles, the platform reaching each waypoint's pose at rest, and one-line refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.core.mechanics.rigid import quat_to_matrix
from cdpr_cli.core.simulation.rigid import PoseTrajectory, pose_waypoints, rpy_matrix, tilt_angles
from cdpr_cli.jobs.simulate import SimulateConfig, run

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_rpy_matrix_is_rz_ry_rx():
    r, p, y = 0.3, -0.2, 1.1
    ry = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    np.testing.assert_allclose(rpy_matrix([r, p, y])[0], _rz(y) @ ry @ _rx(r), atol=1e-15)


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (0.0, 0.0, 2.5), (0.1, -0.2, 0.3), (-0.4, 0.05, -3.0),
                                 (np.pi - 0.01, 0.0, 0.0)])
def test_tilt_angles_rebuild_the_rotation(rpy):
    R = rpy_matrix(rpy)[0]
    psi, beta, gamma = tilt_angles(R, previous=(0.5, 0.0, 0.0))
    np.testing.assert_allclose(_rz(psi) @ _rx(beta) @ _rz(gamma - psi), R, atol=1e-12)
    assert 0.0 <= beta <= np.pi


def test_tilt_angles_turn_the_short_way_and_hold_psi_when_untilted():
    psi, beta, gamma = tilt_angles(rpy_matrix([0.0, 0.0, -3.0])[0], previous=(1.0, 0.0, 3.0))
    assert beta == 0.0 and psi == 1.0  # no tilt: ψ is free, kept
    assert gamma == pytest.approx(2 * np.pi - 3.0)  # -3 rad is 0.28 rad past π from 3 rad: the short way


def test_pose_waypoints_reach_each_pose_at_rest():
    home = np.array([2.0, 1.5, 1.25])
    pts = np.array([[2.1, 1.5, 1.3], [2.0, 1.4, 1.25]])
    rpy = np.radians([[5.0, -3.0, 10.0], [0.0, 0.0, -8.0]])
    traj = pose_waypoints(home, pts, rpy, [0.4, 0.5], dwell=[0.2, 0.0], rest=0.3)
    assert isinstance(traj, PoseTrajectory) and traj.duration == pytest.approx(0.3 + 0.4 + 0.2 + 0.5 + 0.3)
    t = np.array([0.0, 0.7, 0.8, 1.4, 1.7])
    p, v, _, R, w, _ = traj.evaluate(t)
    np.testing.assert_allclose(p, [home, pts[0], pts[0], pts[1], pts[1]], atol=1e-12)
    for k, want in zip(range(5), [np.eye(3), *rpy_matrix(rpy[[0, 0, 1, 1]])], strict=True):
        np.testing.assert_allclose(R[k], want, atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    np.testing.assert_allclose(w, 0.0, atol=1e-12)


def test_simulate_runs_a_pose_waypoint_file_on_the_spatial_frame(tmp_path):
    path = tmp_path / "poses.toml"
    path.write_text("rest = 0.2\n[[waypoint]]\np = [2.1, 1.5, 1.3]\nrpy = [5.0, -3.0, 10.0]\nduration = 0.4\n"
                    "dwell = 0.2\n[[waypoint]]\np = [2.0, 1.4, 1.25]\nrpy = [0.0, 0.0, -8.0]\nduration = 0.4\n")
    res = run(SimulateConfig(output=str(tmp_path / "w.mcap"), trajectory="waypoints", waypoints=str(path),
                             robot=str(SPATIAL), rate=200.0, friction=False, sensor="resolver"))
    sim = res.simulation
    k = int(np.argmin(np.abs(sim.t - 0.75)))  # inside the dwell at the first waypoint
    np.testing.assert_allclose(sim.position[k], [2.1, 1.5, 1.3], atol=1e-3)
    R = quat_to_matrix(sim.quaternion[k])
    angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ rpy_matrix(np.radians([5.0, -3.0, 10.0]))[0]) - 1) / 2,
                                         -1, 1)))
    assert angle < 0.2, angle
    assert res.summary["orientation_tracking_max_deg"] < 0.5


@pytest.mark.parametrize("robot, text, expect", [
    (None, "x,y,z,duration,roll,pitch,yaw\n1.0,1.0,1.0,0.5,0,0,10\n",
     "gives an orientation (roll, pitch, yaw), which a point-mass end effector does not have"),
    (PLANAR, "x,y,z,duration,roll,pitch,yaw\n1.1,1.0,0.0,0.5,5,0,10\n",
     "a planar platform moves in z = 0 and turns about z only"),
    (SPATIAL, "x,y,z,duration,roll,pitch\n2.1,1.5,1.3,0.5,5,0\n", "is not x,y,z,duration[,dwell][,roll,pitch,yaw]"),
    (SPATIAL, "x,y,z,duration,roll,pitch,yaw\n3.9,1.5,1.25,0.5,0,0,10\n",
     "leaves the wrench-feasible workspace: cable "),  # 5 or 8: they tie at this pose (numpy's argmin decides)
])
def test_pose_waypoints_refused_in_one_line(tmp_path, robot, text, expect):
    path = tmp_path / "w.csv"
    path.write_text(text)
    argv = ["simulate", "--trajectory", "waypoints", "--waypoints", str(path), "-o", str(tmp_path / "x.mcap")]
    res = CliRunner().invoke(cli, argv + ([] if robot is None else ["--robot", str(robot)]))
    assert res.exit_code != 0 and expect in res.output and res.output.count("\n") == 1, res.output
    assert str(path) in res.output
