"""Observability of the chosen motors on rigid platforms, before filtering (issue 25 item 5): the Gramian's linear
model against the plant it linearises, the kinematic span and the σ through the dynamics of motor sets on the
spatial 8-cable frame and the planar 4-cable robot, the refusal of a set the dynamics cannot fix either, and the
block in metrics.json and the summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.core.checks import rigid_observability as ro
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.core.simulation.rigid import RigidPlant
from cdpr_cli.core.simulation.simulate import MotorFriction
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.rigid_observability import observability_block
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate
from cdpr_cli.rigid_config import load_any_robot
from cdpr_cli.schemas_util import validate

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"
CASES = {"spatial": (SPATIAL, "circle", slice(100, 170)), "planar": (PLANAR, "line", slice(100, 170))}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """``logs(kind)``: a 70-sample log of the kind (at rest at the start, then moving), simulated once."""
    made: dict[str, Path] = {}

    def get(kind: str) -> Path:
        if kind not in made:
            robot, traj, cut = CASES[kind]
            tmp = tmp_path_factory.mktemp(kind)
            simulate(SimulateConfig(output=str(tmp / "full.mcap"), trajectory=traj, robot=str(robot), rate=200.0,
                                    duration=0.5 if kind == "spatial" else None, friction=False))
            write_log(read_log(tmp / "full.mcap").slice(cut), tmp / f"{kind}.mcap")
            made[kind] = tmp / f"{kind}.mcap"
        return made[kind]

    return get


def _inputs(kind: str, log: Path):
    """(robot, t, all-cable FK, motor torques, Δt) of a log, as prepare_rigid makes them (the logs carry
    currents)."""
    robot = load_any_robot(CASES[kind][0])
    lg = read_log(log)
    assert lg.effort_kind == "current"
    fk = rk.solve(robot, robot.cables.cable_lengths(lg.theta))
    tau = np.asarray(robot.cables.torque_constant) * lg.effort
    return robot, lg.t, fk, tau, float(np.median(np.diff(lg.t)))


def _block(kind, logs, sensors):
    robot, t, fk, tau, dt = _inputs(kind, logs(kind))
    return robot, observability_block(robot, sensors, t, fk, tau, dt)


def _plant_state(robot, p, rot):
    """The plant's state x = [r, e, v, ω] at rest at a platform-frame pose (position, rotation coordinates)."""
    dim = robot.platform.dim
    c, pp = np.zeros(3), np.zeros(3)
    c[:dim], pp[:dim] = robot.platform.centre_of_mass, p
    e = rot if robot.kind == "spatial" else np.array([np.cos(rot[0] / 2), 0.0, 0.0, np.sin(rot[0] / 2)])
    return np.concatenate([pp + rg.rotation(e) @ c, e, np.zeros(6)]), c


@pytest.mark.parametrize("kind", ["spatial", "planar"])
def test_the_linear_model_is_the_plants(kind, logs):
    """The Gramian's (A, C): C's pose block is the closed-form length Jacobian over ρ (twist block zero), and
    exp(A T) δz matches the plant's own RK4 from the perturbed state to 2 % over 0.05 s (a 0.1 mm / 0.4 mrad
    perturbation of the pose at rest): the σ rest on the simulator's minimal-coordinate model."""
    from scipy.linalg import expm

    robot, t, fk, tau, dt = _inputs(kind, logs(kind))
    dim, dof = robot.platform.dim, robot.dof
    p0, r0 = fk.position[0], fk.rotation[0]
    A, C = ro.linearise(robot, p0, r0, np.zeros(dof), tau[0], tuple(range(robot.n)))
    J = rk.length_jacobian(robot, p0, r0) / np.asarray(robot.cables.winch_radius)[:, None]
    np.testing.assert_allclose(C, np.hstack([J, np.zeros_like(J)]), atol=1e-7 * np.abs(J).max())

    dz = np.zeros(2 * dof)
    dz[:dim], dz[dim:dof] = 1e-4, 4e-4
    r1 = rg.quat_multiply(rg.quat_exp(dz[3:6]), r0) if kind == "spatial" else r0 + dz[2]
    plant = RigidPlant(robot, MotorFriction.of(robot.cables, coulomb=False))
    (x0, c), (x1, _) = _plant_state(robot, p0, r0), _plant_state(robot, p0 + dz[:dim], r1)
    T = 0.05
    for _ in range(50):
        x0, x1 = plant.step(x0, tau[0], T / 50, 1), plant.step(x1, tau[0], T / 50, 1)

    def pose_of(x):
        e = x[3:7]
        return (x[:3] - rg.rotation(e) @ c)[:dim], (e if kind == "spatial" else np.array([2 * np.arctan2(e[3], e[0])]))

    (pa, ea), (pb, eb) = pose_of(x0), pose_of(x1)
    moved = np.concatenate([pb - pa, rg.rotation_error(eb, ea)])
    lin = (expm(A * T) @ dz)[:dof]
    assert np.abs(lin - dz[:dof]).max() > 0.2 * np.abs(dz).max()  # the dynamics move it: not a trivial match
    np.testing.assert_allclose(moved, lin, atol=0.02 * np.abs(lin).max())


# measured σ (m, rotations as m of motion at the platform's size) at the start of the logs, at rest
SETS = {
    ("spatial", (1, 2, 3, 4, 5, 6, 7, 8)): [],
    ("spatial", (1, 2, 3, 5, 6)): [8.6e-6],
    ("spatial", (1, 2, 3, 4)): [5.1e-5, 1.7e-5],
    ("planar", (1, 2, 3, 4)): [],
    ("planar", (1, 2)): [7.6e-6],
}


@pytest.mark.parametrize("kind, sensors", list(SETS), ids=lambda v: v if isinstance(v, str) else "-".join(map(str, v)))
def test_directions_the_cables_leave_and_their_sigma(kind, sensors, logs):
    """All motors: kinematic full, no note. Fewer cables than degrees of freedom: the null directions of their
    Jacobian rows named, each fixed by the dynamics to its measured σ (within 30 %), a note (not a warning: all
    below 1 cm)."""
    robot, (block, msg) = _block(kind, logs, sensors)
    want = SETS[(kind, sensors)]
    assert block["kinematic"] == ("full" if not want else "partial")
    assert len(block["sigma"]) == len(want) == len(block["unobserved_directions"]) == len(block["directions"])
    np.testing.assert_allclose(sorted(block["sigma"]), sorted(want), rtol=0.3)
    if not want:
        assert msg is None and block["note"] is None and not block["warned"]
        return
    assert not block["warned"] and block["condition"] is None and msg == block["note"]
    assert "this rests on the robot file's friction and mass model" in msg
    J = rk.scaled_jacobian(robot, np.asarray(block["pose"]["position"])[None],
                           np.asarray(block["pose"]["rotation"])[None])[0][[i - 1 for i in sensors]]
    for d, words in zip(block["unobserved_directions"], block["directions"], strict=True):
        assert np.linalg.norm(J @ d) < 1e-9 and abs(np.linalg.norm(d) - 1) < 1e-12  # a null direction, unit
        assert words == rk.describe_direction(robot, np.asarray(d)) and words in msg


def test_a_set_the_dynamics_cannot_fix_either_is_refused_with_the_direction(logs):
    """One motor on the spatial frame: the Gramian has no information along five directions, at the start or
    later in the motion: refused on --sensors, the direction in words."""
    robot, t, fk, tau, dt = _inputs("spatial", logs("spatial"))
    with pytest.raises(ConfigError, match=r"--sensors: motors \{1\} leave the pose direction position \[.*\], "
                                          r"rotation \[.*\] unobservable even through the dynamics"):
        observability_block(robot, (1,), t, fk, tau, dt)
    o = ro.observability(robot, fk.position[0], fk.rotation[0], np.zeros(6), tau[0], (0,), dt=dt)
    assert o.rank == 10 and o.worst_std > 50.0  # m: measured 341, the frame is 5.6 m across


def test_the_cli_refuses_in_one_line_and_writes_the_block(logs, tmp_path):
    """Through `cdpr estimate`: {1} refused in one line before filtering, nothing written; {1,2} on the planar
    robot runs, its metrics.json carries the block (valid against the schema) and the summary the note."""
    res = CliRunner().invoke(cli, ["estimate", str(logs("spatial")), "--robot", str(SPATIAL), "--sensors", "1",
                                   "-o", str(tmp_path / "o1")])
    assert res.exit_code != 0 and res.output.count("\n") == 1, res.output
    assert "unobservable even through the dynamics" in res.output and not (tmp_path / "o1").exists()
    res = CliRunner().invoke(cli, ["estimate", str(logs("planar")), "--robot", str(PLANAR), "--sensors", "1,2",
                                   "-o", str(tmp_path / "o2")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "o2" / "metrics.json").read_text())
    validate(m, "metrics", path=tmp_path / "o2" / "metrics.json")
    obs = m["observability"]
    assert obs["kinematic"] == "partial" and len(obs["sigma"]) == 1 and 0 < obs["sigma"][0] < 1e-4
    assert f"observability: {obs['note']}" in res.output


def test_twist_between_two_poses_is_the_closed_form():
    """v = Δp/Δt and ω = the rotation vector between the two orientations over Δt (spatial: a turn of 0.02 rad
    about [0, 0.6, 0.8]; planar: Δφ), what the later samples' Gramians are linearised about."""
    spatial, planar = load_any_robot(SPATIAL), load_any_robot(PLANAR)
    axis = np.array([0.0, 0.6, 0.8])
    e0 = rg.quat_exp(np.array([0.1, -0.2, 0.05]))
    e1 = rg.quat_multiply(rg.quat_exp(0.02 * axis), e0)
    tw = ro.twist_between(spatial, np.array([[1.0, 2.0, 1.0], [1.001, 2.0, 0.998]]), np.stack([e0, e1]), 0.01)
    np.testing.assert_allclose(tw, np.r_[0.1, 0.0, -0.2, 2.0 * axis], atol=1e-12)
    tw = ro.twist_between(planar, np.array([[1.0, 1.0], [1.0, 1.002]]), np.array([[0.3], [0.29]]), 0.01)
    np.testing.assert_allclose(tw, [0.0, 0.2, -1.0], atol=1e-12)


def test_a_sigma_above_the_limit_is_a_warning(logs, monkeypatch):
    """The same block is a warning, not a note, when a direction's σ exceeds the limit (here lowered below the
    measured 7.6 µm of planar {1,2})."""
    import cdpr_cli.jobs.rigid_observability as job

    monkeypatch.setattr(job, "OBSERVABILITY_LIMIT", 5e-6)
    _, (block, msg) = _block("planar", logs, (1, 2))
    assert block["warned"] and msg == block["note"]
    monkeypatch.setattr(job, "OBSERVABILITY_LIMIT", 1e-5)
    assert not _block("planar", logs, (1, 2))[1][0]["warned"]
