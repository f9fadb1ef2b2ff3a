"""The EKF and RTS smoother on rigid platforms (issue 25 item 2, core), against the rigid simulator's truth: every
formulation on the planar robot, EKF-UK on the spatial 8-cable frame; pose and twist with their σ (orientation in
the tangent space) against the truth, beside the all-cable forward kinematics."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.evaluation import rigid_pose as RP
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.simulation import rigid as rs
from cdpr_cli.core.simulation.sensors import Encoder, TorqueSensor
from cdpr_cli.core.simulation.simulate import SimulationSettings
from cdpr_cli.rigid_config import load_any_robot

ROBOTS = Path(__file__).parent / "data" / "robots"
PPR = 1024  # a 1024-line encoder, 4x decoding
RATE = 500.0  # Hz (at 200 Hz forward Euler on the turning planar platform left its angle at 1.8× the FK error)
SKIP = 25  # samples left out of the statistics: the first 50 ms, while the filter leaves its initial guess


@cache
def _simulated(kind: str, duration: float):
    """(robot, simulation) of a case, simulated once for every formulation, algorithm and length run on it."""
    robot = load_any_robot(ROBOTS / ("spatial8.toml" if kind == "spatial" else "planar4.toml"))
    h = robot.cables.home
    if kind == "spatial":
        traj = rs.tilted_circle(h, radius=0.2, tilt=math.radians(10), duration=duration, approach=0.5, rest=0.05)
    else:
        traj = rs.rotating_line(h - [0.2, 0.1, 0.0], h + [0.2, 0.1, 0.0], rotation=math.radians(15), duration=duration,
                                rest=0.1)
    sim = rs.simulate_rigid(robot, traj, Encoder(ppr=PPR), TorqueSensor(), np.random.default_rng(0),
                            SimulationSettings(rate=RATE, max_substep=1e-3, friction=False))
    return robot, sim


@cache
def _inputs(kind: str, form_name: str, duration: float, samples: int | None = None):
    """(robot, simulation, formulation, tuning, x0, P0, fk) of a case."""
    rate = RATE
    robot, sim = _simulated(kind, duration)
    if samples is not None:
        sim = _first(sim, samples)
    # every formulation with one stabilisation, χ = ξω = φ = ω = rate/2 (the penalty's default ω = 10 closes a
    # constraint error over ~50 samples: its posteriors' cables then sat 85 µm RMS off the platform, docs/your-robot.md)
    form = {"uk": UdwadiaKalaba(chi=rate / 2, phi=rate / 2), "ukp": UdwadiaKalabaPhohomsiri(chi=rate / 2, phi=rate / 2),
            "p": Penalty(xi=1.0, omega=rate / 2)}[form_name]
    n, s = robot.n, robot.s
    step = 2 * np.pi / (4 * PPR)
    tuning = rekf.RigidTuning(angle_var=np.full(n, step**2 / 12), torque_sigma=np.full(n, 0.01))
    fk = rk.solve(robot, robot.cables.cable_lengths(sim.theta_measured))
    pos = np.zeros(3)
    pos[: robot.platform.dim] = fk.position[0]
    q0, qd0 = rg.consistent_state(robot, rg.Pose(position=pos, orientation=fk.rotation[0]))
    P0 = np.diag(np.r_[np.full(s, 1e-4), np.full(s, 1e-6)])
    return robot, sim, form, tuning, np.concatenate([qd0, q0]), P0, fk


@cache
def _run(kind: str, form_name: str, duration: float, samples: int | None = None, algorithm: str = "ekf"):
    """(robot, {filter, smoother: _errors and the mean NEES per block, nis, smoothed_min_variance, fk: RMS}) of one
    case, run by the registry's rigid estimator of ``algorithm``."""
    robot, sim, form, tuning, x0, P0, fk = _inputs(kind, form_name, duration, samples)
    est = estimators.RIGID[algorithm]().run(robot, form, tuning, sim.t, sim.theta_measured, sim.torque,
                                             tuple(range(robot.n)), x0, P0, smooth=True)
    out = {"nis": est.nis}
    for name, X, P in (("filter", est.x, est.P), ("smoother", est.x_smooth, est.P_smooth)):
        X = rekf.at_sample_times(robot, form, sim.t, X, sim.torque)
        out[name] = _errors(robot, sim, X, P)
        out[f"{name}_nees"] = _nees(robot, sim, X, P)
    out["smoothed_min_variance"] = float(np.diagonal(est.P_smooth, axis1=1, axis2=2).min())
    d = robot.platform.dim
    out["fk"] = (np.sqrt(np.mean((fk.position - sim.position[:, :d])[SKIP:] ** 2, axis=0)),
                 np.sqrt(np.mean(rg.rotation_error(fk.rotation, _truth_rot(robot, sim))[SKIP:] ** 2, axis=0)))
    return robot, out


def _first(sim: rs.RigidSimulation, k: int) -> rs.RigidSimulation:
    """The first ``k`` samples of a simulation (its per-sample arrays cut)."""
    from dataclasses import fields, replace

    cut = {f.name: getattr(sim, f.name)[:k] for f in fields(sim)
           if isinstance(getattr(sim, f.name), np.ndarray) and getattr(sim, f.name).shape[:1] == sim.t.shape}
    return replace(sim, **cut)


def _truth_rot(robot, sim) -> np.ndarray:
    q = sim.quaternion
    return q if robot.kind == "spatial" else 2.0 * np.arctan2(q[:, 3:4], q[:, :1])


def _nees(robot, sim, X, P) -> dict[str, float]:
    """The mean NEES of each block of [p; δφ; v; ω] against the truth past the first samples."""
    tr = RP.track(robot, X[SKIP:], P[SKIP:])
    w = sim.angular_velocity if robot.kind == "spatial" else sim.angular_velocity[:, 2:]
    truth = RP.PoseTrack(sim.position[SKIP:, :robot.platform.dim], _truth_rot(robot, sim)[SKIP:],
                         sim.velocity[SKIP:, :robot.platform.dim], w[SKIP:])
    err, sl = RP.errors(tr, truth), RP.block_slices(robot)
    return {b: float(np.nanmean(RP.nees(err[:, sl[b]], tr.cov[:, sl[b], sl[b]]))) for b in RP.BLOCKS}


def _errors(robot, sim, X, P):
    """RMS of [p; δφ; v; ω] − truth past the first samples, the fraction inside ±2σ, and the sizes of p and δφ."""
    d = robot.platform.dim
    w = sim.angular_velocity if robot.kind == "spatial" else sim.angular_velocity[:, 2:]
    E, S = rekf.pose_errors(robot, X, P, sim.position[:, :d], _truth_rot(robot, sim), sim.velocity[:, :d], w)
    E, S = E[SKIP:], S[SKIP:]
    return np.sqrt(np.mean(E**2, axis=0)), np.mean(np.abs(E) <= 2 * S, axis=0), d, 3 if robot.kind == "spatial" else 1


@pytest.mark.parametrize("form", ["uk", "ukp", "p"])
def test_planar_platform_pose_is_estimated_with_honest_sigma(form):
    """A 1R2T platform on four cables, 1024-line encoders at 500 Hz: position and angle below the all-cable FK's
    error, velocities at their samples' times; σ covering 0.7-0.999 of the errors (the filter's velocity σ is
    conservative: up to 1.0), the smoother better than the filter on every axis, no smoothed variance negative (the
    smoother's pseudo-inverse of P⁻ cut at 1e-12 of its largest eigenvalue left round-off ones)."""
    robot, out = _run("planar", form, 1.0)
    rms, cov, d, r = out["filter"]
    fk_p, fk_r = out["fk"]
    assert np.all(rms[:d] <= 0.8 * fk_p) and np.all(rms[d:d + r] <= 0.8 * fk_r), (rms, fk_p, fk_r)
    assert np.all((cov[:d + r] >= 0.7) & (cov[:d + r] <= 0.999)), cov  # position and orientation
    assert np.all(cov[d + r:] >= 0.7), cov
    srms, scov, _, _ = out["smoother"]
    assert np.all(srms < rms), (srms, rms)
    assert np.all(scov >= 0.7), scov
    assert out["smoothed_min_variance"] >= 0.0, out["smoothed_min_variance"]


def test_spatial_frame_pose_and_twist_against_the_truth():
    """The 8-cable fully constrained frame, EKF-UK, 1024-line encoders at 500 Hz, the first 0.8 s of a tilted
    circle: position and orientation below the all-cable FK's error, the smoother's at 0.7 of it or less; every σ
    covering ≥ 0.7 of the errors. (Over the whole circle: benchmarks/rigid_cases.py.)"""
    robot, out = _run("spatial", "uk", 1.5, samples=400)
    fk_p, fk_r = out["fk"]
    rms, cov, d, r = out["filter"]
    assert np.all(rms[:d] <= fk_p) and np.all(rms[d:d + r] <= fk_r), (rms, fk_p, fk_r)
    srms, scov, _, _ = out["smoother"]
    assert np.all(srms[:d] <= 0.7 * fk_p) and np.all(srms[d:d + r] <= 0.7 * fk_r), (srms, fk_p, fk_r)
    assert np.all(cov >= 0.7) and np.all(scov >= 0.7), (cov, scov)


def _moving_planar_state():
    robot = load_any_robot(ROBOTS / "planar4.toml")
    q, qd = rg.consistent_state(robot, rg.Pose(position=np.r_[robot.cables.home[:2] + 0.05, 0.0],
                                               orientation=np.array([0.1]), velocity=np.array([0.1, -0.05, 0.0])))
    return robot, np.concatenate([qd, q]), np.array([-0.6, -0.5, -0.2, -0.4]), 2e-3


def test_the_torque_gain_is_the_derivative_of_the_step():
    """Γ = ∂x_{k+1}/∂τ against central differences of the step, at a state under non-zero torques."""
    robot, x, tau, dt = _moving_planar_state()
    form = UdwadiaKalaba(chi=250.0, phi=250.0)
    G = rekf.linearised_step(robot, form, x, tau, dt)[2]
    h = 1e-4
    for i in range(robot.n):
        e = np.zeros(robot.n)
        e[i] = h
        step = [rekf.transition(robot, form, x, tau + sgn * e, dt)[0] for sgn in (1.0, -1.0)]
        fd = (step[0] - step[1]) / (2 * h)
        np.testing.assert_allclose(G[:, i], fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


@pytest.mark.parametrize("form", [UdwadiaKalaba(chi=250.0, phi=250.0), UdwadiaKalabaPhohomsiri(chi=250.0, phi=250.0),
                                  Penalty()])
def test_the_batched_step_is_the_step_and_its_jacobian(form):
    """The one batched evaluation of the dynamics gives the single-state step and, column by column, A = ∂x_{k+1}/∂x_k
    against central differences of single-state steps (step 1e-6: truncation ~1e-12, round-off ~1e-10 of A)."""
    robot, x, tau, dt = _moving_planar_state()
    xn, A, _ = rekf.linearised_step(robot, form, x, tau, dt)
    np.testing.assert_allclose(xn, rekf.transition(robot, form, x, tau, dt)[0], rtol=1e-14, atol=1e-15)
    for j in range(x.size):
        h = 1e-6 * max(1.0, abs(x[j]))
        e = np.zeros(x.size)
        e[j] = h
        hi, lo = (rekf.transition(robot, form, x + sgn * e, tau, dt)[0] for sgn in (1.0, -1.0))
        fd = (hi - lo) / (2 * h)
        np.testing.assert_allclose(A[:, j], fd, rtol=1e-4, atol=1e-6 * np.abs(A).max(), err_msg=f"column {j}")


@pytest.mark.parametrize("smooth", [False, True])
def test_progress_is_reported_through_both_passes_and_changes_nothing(smooth):
    """``report`` hears of every sample once a pass, a part at a time (a bar that moves through a long log), and
    the estimates are the same bits as without it."""
    robot, sim, form, tuning, x0, P0, _ = _inputs("planar", "uk", 1.0, 600)
    heard: list[int] = []
    args = (robot, form, tuning, sim.t, sim.theta_measured, sim.torque, (0, 2, 3), x0, P0)
    est = rekf.run(*args, smooth=smooth, report=heard.append)
    quiet = rekf.run(*args, smooth=smooth)
    n = sim.t.shape[0]
    assert sum(heard) == n * (2 if smooth else 1) and max(heard) <= rekf.REPORT_EVERY
    assert len(heard) >= (2 if smooth else 1) * (n // rekf.REPORT_EVERY)
    for a, b in ((est.x, quiet.x), (est.P, quiet.P), (est.x_smooth, quiet.x_smooth)):
        assert (a is None and b is None) or np.array_equal(a, b)


def test_held_bytes_is_what_a_run_holds():
    """held_bytes, on which the memory refusal rests, is the peak a run allocates (tracemalloc, numpy's arrays
    included), filter and smoother, within 10 %."""
    import tracemalloc

    robot, sim, form, tuning, x0, P0, _ = _inputs("planar", "uk", 1.0, 600)
    for smooth in (False, True):
        tracemalloc.start()
        try:
            est = rekf.run(robot, form, tuning, sim.t, sim.theta_measured, sim.torque, (0, 1, 2, 3), x0, P0,
                           smooth=smooth)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        del est
        assert rekf.held_bytes(2 * robot.s, sim.t.shape[0], smooth) == pytest.approx(peak, rel=0.1), smooth
