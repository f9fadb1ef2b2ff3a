"""Forward kinematics and observability on any number of cables (issue 25 items 4, 5), against the truth and
closed forms: scheme names, the well-conditioned minimal schemes and the band on an 8-cable suspended robot,
the paper's band numbers unchanged, and what a motor subset fixes kinematically and through the dynamics."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.config import robot_to_toml
from cdpr_cli.core.estimators.ekf import observability
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.fk_band import FKBandConfig, run
from cdpr_cli.jobs.prepare import observability_block
from cdpr_cli.log import Log

SAMPLE_LOGS = Path(__file__).resolve().parents[1] / "sample_logs"
ENCODER_STEP = 2 * np.pi / 600  # the paper's 150 ppr encoder, 4x decoding


def _ring8() -> Robot:
    """8 exit points on two rings of 1.5 m at 2.5 m (cables 1–4) and 3.0 m (5–8), 45° off the axes: cables i and
    i + 4 leave from the same post, and posts 1 and 3 lie in one vertical plane with the home pose."""
    ang = np.deg2rad(45 + 90 * np.arange(4))
    ring = np.column_stack([1.5 * np.cos(ang), 1.5 * np.sin(ang)])
    a = np.vstack([np.r_[ring[k], h] for h in (2.5, 3.0) for k in range(4)])
    home = np.array([0.0, 0.0, 1.0])
    return Robot(name="ring8", mass=10.0, exit_points=a, winch_radius=[0.036] * 8, motor_inertia=[5.12e-4] * 8,
                 l0=np.linalg.norm(a - home, axis=1), home=home, viscous_friction=[1e-3] * 8,
                 torque_constant=[0.3] * 8)


@pytest.fixture(scope="module")
def ring8() -> Robot:
    return _ring8()


@pytest.fixture(scope="module")
def ring8_log(tmp_path_factory, ring8):
    """A 0.4 m circle about the home pose, 4 s at 1 kHz, 150 ppr encoder angles; the truth path alongside."""
    d = tmp_path_factory.mktemp("ring8")
    (d / "ring8.toml").write_text(robot_to_toml(ring8))
    t = np.arange(0.0, 4.0, 1e-3)
    w = 2 * np.pi * t / 4.0
    p = ring8.home + 0.4 * np.column_stack([np.cos(w), np.sin(w), 0.0 * w])
    theta = K.inverse_kinematics(ring8, p)[1]
    log = Log(t=t, theta=ENCODER_STEP * np.round(theta / ENCODER_STEP), effort=np.zeros_like(theta),
              motor_names=ring8.motor_names, robot_name=ring8.name)
    write_log(log, d / "circle.mcap")
    return d / "circle.mcap", d / "ring8.toml", p


def test_scheme_names_are_cable_sets(paper_robot, ring8):
    assert K.default_schemes(paper_robot) == ("FK1234", "FK123", "FK124", "FK134", "FK234")  # the paper's five
    assert K.parse_scheme(ring8, "FK{1,3,5}") == K.parse_scheme(ring8, "fk135") == (0, 2, 4)
    assert K.parse_scheme(ring8, "all") == tuple(range(8)) and K.all_cables_name(8) == "FK12345678"
    assert K.make_scheme(ring8, "all").name == "FK12345678" and K.make_scheme(ring8, "FK{5,1,3}").name == "FK135"
    with pytest.raises(ValueError, match="use at least 3 cables"):
        K.parse_scheme(ring8, "FK15")
    assert K.make_scheme(ring8, "FK1357").method == "least-squares"  # a subset of more than 3: least squares


def test_minimal_schemes_kept_by_their_condition_number(ring8):
    choice = K.choose_schemes(ring8)  # at the home pose
    jac = K.length_jacobian(ring8, ring8.home)
    # the Jacobian's rows are the unit cable directions (p − a_i)/l_i, eq 2 differentiated
    np.testing.assert_allclose(np.linalg.norm(jac, axis=1), 1.0, rtol=1e-15)
    assert choice.kept[0] == "FK12345678" and len(choice.kept) + len(choice.skipped) == 1 + math.comb(8, 3)
    for name in choice.kept[1:]:
        assert K.condition_number(jac[list(K.parse_scheme(ring8, name))]) <= K.MAX_CONDITION
    skipped = dict(choice.skipped)
    assert all(k > K.MAX_CONDITION for k in skipped.values()) and len(skipped) == 24
    # cables 1, 3, 5, 7 lie in one vertical plane with the home pose: every triplet of them loses rank there
    assert all(skipped[n] > 1e12 for n in ("FK135", "FK137", "FK157", "FK357"))
    assert 15 < skipped["FK125"] < 25  # two cables from one post and a neighbour


def test_ring8_band_within_5x_the_all_cable_error(ring8_log, ring8):
    log, robot, truth = ring8_log
    r = run(FKBandConfig(log=str(log), robot=str(robot)))
    err = np.sqrt(np.mean((r.fk["FK12345678"].p - truth) ** 2, axis=0))  # the all-cable FK's actual RMS error
    assert np.all(err < 2e-4) and r.fk.n_flagged == 0
    assert np.all(r.band.sigma <= 5 * err), (r.band.sigma, err)
    assert np.all(r.band.sigma >= 0.5 * err)  # a band, not a collapse to the all-cable scheme
    skipped = {s["scheme"] for s in r.document["conditioning"]["skipped"]}
    assert {"FK135", "FK157", "FK125"} <= skipped and not skipped & set(r.band.schemes)
    # every non-collinear triplet (the old default): the near-singular ones dominate σ and flag samples
    old = run(FKBandConfig(log=str(log), robot=str(robot), schemes=K.available_schemes(ring8)))
    assert np.all(old.band.sigma[:2] > 100 * err[:2]) and "conditioning" not in old.document


@pytest.mark.parametrize(("name", "sigma"), [
    ("line_encoder.mcap", (8.419575673821552e-05, 8.016384726060785e-05, 0.00018837459499684034)),
    ("circle_resolver.mcap", (0.0009969162274422883, 0.0009491765771140749, 0.0014601257939443198)),
])
def test_paper_band_unchanged(name, sigma):
    """σ of the sample logs as `cdpr fk-band` gave them before schemes were chosen by their conditioning."""
    log = SAMPLE_LOGS / name
    if not log.exists():
        pytest.skip(f"sample_logs/{name} not generated yet")
    r = run(FKBandConfig(log=str(log)))
    assert r.band.schemes == ("FK1234", "FK123", "FK124", "FK134", "FK234")
    assert "conditioning" not in r.document
    np.testing.assert_allclose(r.band.sigma, sigma, rtol=1e-12, atol=0)


# Motor torques (N m) at t = 0 of `cdpr simulate --robot ring8.toml --trajectory circle --duration 8`: the
# holding torques −r T (T the minimum-norm tensions, −0.5476 / −0.6196 N m) with the controller's small
# asymmetry. With exactly symmetric torques at rest at the home pose, the plane normal of {1,3,5,7} decouples
# from the measured lengths in the linearisation (the robot is symmetric about that plane) and would be refused.
SIM_TORQUES = np.array([-0.547, -0.5518, -0.5472, -0.548, -0.6224, -0.6164, -0.6203, -0.6198])


def _block(robot: Robot, sensors: tuple[int, ...], tau: np.ndarray = SIM_TORQUES, along=tuple):
    p = robot.home
    obs = observability(robot, p, np.zeros(3), tau, tuple(i - 1 for i in sensors), dt=1e-3)
    return observability_block(robot, sensors, p, p[None, :], obs, along=along)


def _symmetric(robot: Robot, p: np.ndarray) -> np.ndarray:
    """The holding torques −r T at rest at ``p`` with the minimum-norm tensions T (no asymmetry at all)."""
    from cdpr_cli.core.simulation import control

    T, ok = control.distribute_tensions(K.length_jacobian(robot, p)[None],
                                        control.required_wrench(robot, np.zeros((1, 3))), 1.0)
    assert ok.all()
    return -robot.winch_radius * T[0]


def test_a_direction_hidden_only_by_a_symmetric_start_is_looked_for_later(ring8):
    """At rest at the home pose with exactly symmetric torques the plane normal of {1,3,5,7} decouples from the
    measured lengths; a later sample of the motion (0.4 m off the plane, moving) shows it through the dynamics."""
    p1, v1 = ring8.home + [0.4, 0.0, 0.0], np.array([0.0, 0.6, 0.0])
    later = observability(ring8, p1, v1, _symmetric(ring8, p1), (0, 2, 4, 6), dt=1e-3)
    block, msg = _block(ring8, (1, 3, 5, 7), _symmetric(ring8, ring8.home), along=lambda: [(2.5, later)])
    assert block["kinematic"] == "partial" and "at t = 2.5 s (unobservable at the start)" in msg
    assert 0 < block["sigma"][0] < 1.0
    with pytest.raises(ConfigError, match="no later sample"):  # nothing later to look at: refused
        _block(ring8, (1, 3, 5, 7), _symmetric(ring8, ring8.home))


def test_coplanar_cables_warned_with_the_plane_normal(ring8):
    block, msg = _block(ring8, (1, 3, 5, 7))
    a = ring8.exit_points
    normal = np.cross(a[2] - a[0], ring8.home - a[0])  # the plane of posts 1, 3 and the home pose
    normal /= np.linalg.norm(normal)
    assert block["kinematic"] == "partial" and len(block["unobserved_directions"]) == 1
    assert abs(np.dot(block["unobserved_directions"][0], normal)) == pytest.approx(1.0, abs=1e-9)
    assert 0 < block["sigma"][0] < 1.0  # seen through the dynamics only, to centimetres
    assert "[0.707, -0.707, 0]" in msg and "friction and mass model" in msg and block["warned"]
    full, none = _block(ring8, (1, 2, 3))
    assert full["kinematic"] == "full" and full["unobserved_directions"] == [] and none is None


def test_a_direction_the_dynamics_leave_unobservable_is_refused(ring8):
    with pytest.raises(ConfigError, match=r"unobservable even through the dynamics") as exc:
        _block(ring8, (1,))
    assert exc.value.where == "--sensors" and "direction [" in str(exc.value)


def test_no_false_alarm_on_the_paper_cases(paper_robot):
    for name in ("line_encoder.mcap", "circle_resolver.mcap"):
        path = SAMPLE_LOGS / name
        if not path.exists():
            pytest.skip(f"sample_logs/{name} not generated yet")
        log = read_log(path)
        l = K.inverse_kinematics(paper_robot, log.truth.p[::400])[0]
        poses = K.forward_kinematics(paper_robot, l).p
        tau = paper_robot.torque_constant * log.effort[0]
        p0 = log.truth.p[0]
        for sensors in ((1, 2, 3), (1, 2, 3, 4)):
            obs = observability(paper_robot, p0, np.zeros(3), tau, tuple(i - 1 for i in sensors), dt=2e-3)
            block, msg = observability_block(paper_robot, sensors, p0, poses, obs)
            assert block["kinematic"] == "full" and msg is None, (name, sensors, msg)
        # {1,3}: one free direction, u1 × u3 (closed form), fixed by the dynamics to a millimetre: a note, no refusal
        obs = observability(paper_robot, p0, np.zeros(3), tau, (0, 2), dt=2e-3)
        block, msg = observability_block(paper_robot, (1, 3), p0, poses, obs)
        u = K.length_jacobian(paper_robot, p0)
        free = np.cross(u[0], u[2]) / np.linalg.norm(np.cross(u[0], u[2]))
        assert block["kinematic"] == "partial" and block["condition"] is None
        assert abs(np.dot(block["unobserved_directions"][0], free)) == pytest.approx(1.0, abs=1e-9)
        assert block["sigma"][0] < 2e-3 and "kinematically" in msg, (name, block)
        assert not block["warned"] and block["note"] == msg  # a note in the summary, not a warning


def test_figure_of_many_schemes_keeps_one_legend_entry(ring8_log):
    from cdpr_cli.report.figures_fk import fk_band_figure

    log, robot, _ = ring8_log
    r = run(FKBandConfig(log=str(log), robot=str(robot)))
    fig = fk_band_figure(r.log.t, r.fk, r.band, title="ring8", note="24 of 56 minimal schemes left out")
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    n = len(r.band.schemes) - 1
    assert labels == ["FK12345678 ± 2σ", "FK12345678", f"{n} schemes (FK123 … FK678)"]
    assert fig.get_suptitle().endswith("\n24 of 56 minimal schemes left out")


def test_estimate_refuses_a_motor_set_a_log_at_rest_cannot_observe(ring8, tmp_path):
    """`cdpr estimate --sensors 1` on a log of the 8-cable robot held at rest at its home pose with symmetric
    torques: the two directions cable 1 does not fix stay unobservable through the dynamics: refused, naming one."""
    from cdpr_cli.jobs.estimate_config import EstimateConfig
    from cdpr_cli.jobs.prepare import prepare

    (tmp_path / "ring8.toml").write_text(robot_to_toml(ring8))
    t = np.arange(0.0, 0.5, 1e-3)
    theta = np.repeat(K.inverse_kinematics(ring8, ring8.home[None])[1], t.size, axis=0)
    current = np.repeat((_symmetric(ring8, ring8.home) / ring8.torque_constant)[None], t.size, axis=0)
    write_log(Log(t=t, theta=theta, effort=current, effort_kind="current", motor_names=ring8.motor_names,
                  robot_name=ring8.name), tmp_path / "rest.mcap")
    cfg = EstimateConfig(log=str(tmp_path / "rest.mcap"), robot=str(tmp_path / "ring8.toml"), checks=False)
    with pytest.raises(ConfigError, match=r"direction \[.*\] unobservable even through the dynamics") as exc:
        prepare(replace(cfg, sensors=(1,)))
    assert exc.value.where == "--sensors"
    prep = prepare(replace(cfg, sensors=(1, 2, 3)))  # three cables in general position: fixed kinematically
    assert prep.observability["kinematic"] == "full"


def test_cli_schemes_in_set_notation(ring8_log, tmp_path):
    from click.testing import CliRunner

    from cdpr_cli.cli import cli

    log, robot, _ = ring8_log
    out = tmp_path / "band.json"
    res = CliRunner().invoke(cli, ["fk-band", str(log), "--robot", str(robot), "-o", str(out), "-q",
                                   "--schemes", "all,FK{1,2,3},fk(2,3,4), FK1-3-4"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["schemes"] == ["FK12345678", "FK123", "FK234", "FK134"]
