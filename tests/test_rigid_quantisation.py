"""Rounded readings in the rigid EKF (issues 25/26): with the tuning's quantisation step a reading equal to the previous
sample's, or one step from it, gets the point-mass filter's ν and R (ekf.quantised_reading: ekf.repeat_variance,
ekf.fresh_reading), on both engines; without it, or on any other reading, R stays the white Δ²/12 (+ noise²)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_rigid_ekf import PPR, _inputs

from cdpr_cli.core.estimators import ekf
from cdpr_cli.core.estimators import rigid_ekf as rekf

STEP = 2 * np.pi / (4 * PPR)  # the encoders' count (rad)


def _quantised(tuning: rekf.RigidTuning) -> rekf.RigidTuning:
    return replace(tuning, quant_step=np.full(tuning.angle_var.size, STEP))


def _corrections(monkeypatch, tuning, robot, form, sim, x0, P0) -> list:  # noqa: ANN001
    """Each angle correction's (prediction x, P, ν, R) of rigid_ekf.run, every motor measured."""
    seen, original = [], rekf._joseph

    def joseph(x, P, H, r, R):  # noqa: ANN001, ANN202 - _joseph's own signature
        seen.append((x.copy(), P.copy(), r.copy(), np.diag(R).copy()))
        return original(x, P, H, r, R)

    monkeypatch.setattr(rekf, "_joseph", joseph)
    rekf.run(robot, form, tuning, sim.t, sim.theta_measured, sim.torque, tuple(range(robot.n)), x0, P0)
    return seen


def test_R_changes_only_on_repeated_or_one_step_readings_as_the_point_mass_rule(monkeypatch):
    """On the frame's encoder log (50 samples from rest): every correction's ν and R against ekf.repeat_variance and
    ekf.fresh_reading at its own prediction's RMS motor speed; the white ones elsewhere and at sample 1."""
    robot, sim, form, tun, x0, P0, _ = _inputs("spatial", "uk", 1.5, 50)
    s, n = robot.s, robot.n
    seen = _corrections(monkeypatch, _quantised(tun), robot, form, sim, x0, P0)
    assert len(seen) == sim.t.size - 1
    th, white = sim.theta_measured, np.asarray(tun.angle_var)
    counts = {"repeat": 0, "fresh": 0, "white": 0}  # repeats R raised, one-step readings R lowered, R white
    for k, (x, P, nu, r) in enumerate(seen, start=1):
        nu0 = th[k] - x[2 * s - n:2 * s]
        if k == 1:
            np.testing.assert_array_equal(r, white)
            np.testing.assert_array_equal(nu, nu0)
            continue
        w = np.arange(s - n, s)
        speed = np.sqrt(x[w] ** 2 + P[w, w])
        dt = sim.t[k] - sim.t[k - 1]
        step = np.full(n, STEP)
        r_rep = ekf.repeat_variance(white, step, th[k] == th[k - 1], speed, dt)
        nu_f, r_f = ekf.fresh_reading(nu0, r_rep, step, step**2 / 12, th[k] - th[k - 1], speed, dt)
        np.testing.assert_allclose(r, r_f, rtol=1e-15, atol=0)
        np.testing.assert_allclose(nu, nu_f, rtol=0, atol=1e-15)
        rep = th[k] == th[k - 1]
        fresh = ~rep & (r != white)
        counts["repeat"] += int((r > white).sum())
        counts["fresh"] += int(fresh.sum())
        counts["white"] += int((r == white).sum())
        assert np.all(r[rep] >= white[rep]) and np.all(r[~rep] <= white[~rep])  # only a repeat loses weight
        assert np.all(r[fresh] < white[fresh]) and np.all(nu[fresh] != nu0[fresh])  # the crossing's narrower cell
        assert np.all((r == white) | rep | (np.abs(np.abs(th[k] - th[k - 1]) - STEP) <= 1e-6 * STEP))
    assert min(counts.values()) > 20, counts  # the log exercises every branch
    # without the step every R is the white one
    for _, _, _, r in _corrections(monkeypatch, tun, robot, form, sim, x0, P0):
        np.testing.assert_array_equal(r, white)


def test_the_compiled_rule_is_the_numpy_rule():
    """_quant_kernels.quantised_reading (both compiled filters') on one reading against ekf.quantised_reading's
    functions: repeats, one-step changes either way, two steps, below and above one step a sample."""
    pytest.importorskip("numba")
    from cdpr_cli.core.estimators import _quant_kernels as qk

    assert (qk.REPEAT_WEIGHT_MIN, qk.FRESH_TOL) == (ekf.REPEAT_WEIGHT_MIN, ekf.FRESH_TOL)
    st, r, qv, dt, prev = STEP, STEP**2 / 12 + 1e-9, 0.9 * STEP**2 / 12, 1e-3, 0.25
    for u in (0.0, 0.05, 0.21, 0.5, 0.9, 0.999, 1.0, 3.0):
        speed = u * st / dt
        for change in (0.0, st, -st, 2 * st, 0.5 * st):
            nu, rr = qk.quantised_reading(1e-4, r, prev + change, prev, st, qv, speed, dt)
            r_ref = ekf.repeat_variance(np.array([r]), np.array([st]), np.array([change == 0.0]), np.array([speed]),
                                        dt)
            nu_ref, r_ref = ekf.fresh_reading(np.array([1e-4]), r_ref, np.array([st]), np.array([qv]),
                                              np.array([(prev + change) - prev]), np.array([speed]), dt)
            assert nu == pytest.approx(nu_ref[0], rel=1e-14, abs=1e-18), (u, change)
            assert rr == pytest.approx(r_ref[0], rel=1e-14), (u, change)


@pytest.mark.parametrize("kind", ["planar", "spatial"])
def test_both_engines_apply_the_rule_alike(kind, monkeypatch):
    """The compiled filter on a quantised tuning within test_rigid_fast's band of the numpy reference (x0 ± one ulp),
    NIS included; the rule moved both far beyond that band (against the white R)."""
    pytest.importorskip("numba")
    import test_rigid_fast as rigid_fast_tests
    from test_rigid_fast import BAND, SAMPLES, _assert_in_band, _matrix_diff

    from cdpr_cli.core.estimators import rigid_fast

    robot, sim, form, tun, x0, P0, _ = _inputs(kind, "uk", 1.0 if kind == "planar" else 1.5, SAMPLES[kind])
    args = (robot, form, _quantised(tun), sim.t, sim.theta_measured, sim.torque, tuple(range(robot.n)))
    ref = rekf.run(*args, x0, P0, smooth=True)
    fast = rigid_fast.run(*args, x0, P0, smooth=True)
    ulp = [rekf.run(*args, x0 * (1 + e), P0, smooth=True) for e in (-1e-16, 2.2e-16)]
    # twice test_rigid_fast's BAND, its caps unchanged: on the frame's log (30 samples at rest, then the first counts)
    # the compiled velocities sat 10.6 times the reference's one-ulp band off (1.8e-6 of their largest), where the
    # first fresh readings' shifts ±(1 − u)Δ/2 act on a posterior that leaned on the dynamics through the rest
    monkeypatch.setattr(rigid_fast_tests, "BAND", 2 * BAND)
    _assert_in_band(robot, fast, ref, ulp)
    ok = np.isfinite(ref.nis)
    np.testing.assert_allclose(fast.nis[ok], ref.nis[ok], rtol=0,
                               atol=max(1e-8, BAND * max(float(np.max(np.abs(u.nis[ok] - ref.nis[ok]))) for u in ulp)))
    white = rekf.run(robot, form, tun, *args[3:], x0, P0)
    assert _matrix_diff(white.P, ref.P, robot.s) > 1e-2  # the rule acted (the band is ~1e-7)


def test_the_rule_makes_the_frames_orientation_sigma_honest_on_a_1khz_encoder_log():
    """The frame at 1 kHz with 1024-line encoders moving 10 mm and 1° about each axis in 0.2 s, then resting off home
    (401 samples, on each some motor under one count a sample): its rounding errors are held offsets. With the white
    R the filter's orientation NEES was 5.4 (3 dof), position 2.7; with the rule 1.8 and 1.9."""
    from test_rigid_ekf import ROBOTS, _nees

    from cdpr_cli.core.kinematics import rigid as rk
    from cdpr_cli.core.mechanics import rigid as rg
    from cdpr_cli.core.mechanics.formulations import UdwadiaKalaba
    from cdpr_cli.core.simulation import rigid as rs
    from cdpr_cli.core.simulation.sensors import Encoder, TorqueSensor
    from cdpr_cli.core.simulation.simulate import SimulationSettings
    from cdpr_cli.rigid_config import load_any_robot

    robot = load_any_robot(ROBOTS / "spatial8.toml")
    h, turn = robot.cables.home, np.radians(1.0)
    traj = rs.pose_waypoints(h, h + np.array([[0.01, 0.005, -0.005]]), np.array([[turn, -turn, turn]]),
                             durations=[0.2], rest=0.1)
    sim = rs.simulate_rigid(robot, traj, Encoder(ppr=PPR), TorqueSensor(), np.random.default_rng(0),
                            SimulationSettings(rate=1000.0, max_substep=1e-3, friction=False))
    assert np.all(np.any(np.abs(sim.omega) * 1e-3 < STEP, axis=1))
    form = UdwadiaKalaba(chi=500.0, phi=500.0)
    white = rekf.RigidTuning(angle_var=np.full(robot.n, STEP**2 / 12), torque_sigma=np.full(robot.n, 0.01))
    fk = rk.solve(robot, robot.cables.cable_lengths(sim.theta_measured[:1]))
    q0, qd0 = rg.consistent_state(robot, rg.Pose(position=fk.position[0], orientation=fk.rotation[0]))
    x0, P0 = np.concatenate([qd0, q0]), np.diag(np.r_[np.full(robot.s, 1e-4), np.full(robot.s, 1e-6)])
    nees = {}
    for name, tun in (("white", white), ("rule", _quantised(white))):
        est = rekf.run(robot, form, tun, sim.t, sim.theta_measured, sim.torque, tuple(range(robot.n)), x0, P0)
        nees[name] = _nees(robot, sim, rekf.at_sample_times(robot, form, sim.t, est.x, sim.torque), est.P)
    assert nees["white"]["orientation"] > 4.5, nees  # over-confident: the offsets taken as white noise
    assert 1.2 < nees["rule"]["orientation"] < 2.5, nees
    assert nees["rule"]["position"] < nees["white"]["position"] and nees["rule"]["position"] > 1.2, nees
