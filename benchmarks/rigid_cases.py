"""Rigid platforms against the simulator's truth: the EKF and the UKF (cdpr_cli.core.estimators.rigid_ekf, rigid_ukf)
with their RTS smoothers beside the all-cable forward kinematics, per formulation, on the planar 4-cable robot (a line
with a 15° turn) and the spatial 8-cable fully constrained frame (a circle with a 10° tilt), 1024-line encoders (4x
decoding) at 500 Hz (``--rate``).

Prints, per case, algorithm and axis group, the RMS error as a fraction of the all-cable FK's (position, orientation;
the velocities in mm/s and mrad/s, at the samples' times) and the 2σ coverage, and the filter's time a step.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from functools import cache
from pathlib import Path

import numpy as np

from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.evaluation import rigid_pose as rp
from cdpr_cli.core.evaluation.rigid_pose import fk_angular_velocity
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.kinematics.fk import fk_velocity
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.simulation import rigid as rs
from cdpr_cli.core.simulation.sensors import Encoder, TorqueSensor
from cdpr_cli.core.simulation.simulate import SimulationSettings
from cdpr_cli.rigid_config import load_any_robot

ROBOTS = Path(__file__).resolve().parents[1] / "tests" / "data" / "robots"
PPR, RATE = 1024, 500.0


FORMS = {"uk": lambda rate: UdwadiaKalaba(chi=rate / 2, phi=rate / 2),
         "ukp": lambda rate: UdwadiaKalabaPhohomsiri(chi=rate / 2, phi=rate / 2),
         "p": lambda rate: Penalty(xi=1.0, omega=rate / 2)}


def trajectory(robot, kind: str):
    """The case's motion: the frame's 0.2 m circle with a 10° tilt, the planar robot's 0.45 m line turning 15°."""
    h = robot.cables.home
    if kind == "spatial":
        return rs.tilted_circle(h, radius=0.2, tilt=math.radians(10), duration=1.5, approach=0.5, rest=0.1)
    return rs.rotating_line(h - [0.2, 0.1, 0.0], h + [0.2, 0.1, 0.0], rotation=math.radians(15), duration=1.0,
                            rest=0.1)


def filter_inputs(robot, sim, theta: np.ndarray, form_name: str, rate: float, angle_var: np.ndarray):
    """(formulation, tuning, x0, P0, FK solution) of the filter on the angles ``theta`` (N, n) of ``sim``'s run: one
    stabilisation for all, χ = φ = ξω = ω = rate/2 (the penalty's default ω = 10 is 25 times slower at 500 Hz),
    torque σ 0.01 N m, the all-cable FK of the angles and the start at its first pose."""
    form = FORMS[form_name](rate)
    s, d = robot.s, robot.platform.dim
    tuning = rekf.RigidTuning(angle_var=np.asarray(angle_var, float), torque_sigma=np.full(robot.n, 0.01))
    fk = rk.solve(robot, robot.cables.cable_lengths(theta))
    pos = np.zeros(3)
    pos[:d] = fk.position[0]
    q0, qd0 = rg.consistent_state(robot, rg.Pose(position=pos, orientation=fk.rotation[0]))
    P0 = np.diag(np.r_[np.full(s, 1e-4), np.full(s, 1e-6)])
    return form, tuning, np.concatenate([qd0, q0]), P0, fk


@cache
def setup(kind: str, form_name: str, rate: float = RATE):
    """(robot, simulation, formulation, tuning, x0, P0, FK solution) of one case, as :func:`case` runs it (once for
    every algorithm): 1024-line encoders, their angle variance Δ²/12."""
    robot = load_any_robot(ROBOTS / ("spatial8.toml" if kind == "spatial" else "planar4.toml"))
    sim = rs.simulate_rigid(robot, trajectory(robot, kind), Encoder(ppr=PPR), TorqueSensor(),
                            np.random.default_rng(0), SimulationSettings(rate=rate, max_substep=1e-3, friction=False))
    step = 2 * np.pi / (4 * PPR)
    return robot, sim, *filter_inputs(robot, sim, sim.theta_measured, form_name, rate, np.full(robot.n, step**2 / 12))


def truth_rotation(robot, sim) -> tuple[np.ndarray, np.ndarray]:
    """The truth's orientation (Euler parameters, or the planar φ (N, 1)) and angular velocity (N, 3) or (N, 1)."""
    if robot.kind == "spatial":
        return sim.quaternion, sim.angular_velocity
    return 2.0 * np.arctan2(sim.quaternion[:, 3:4], sim.quaternion[:, :1]), sim.angular_velocity[:, 2:]


def fk_baseline(robot, sim, fk) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the all-cable FK's pose error [p; δφ] and its derivative's twist error [v; ω] against the truth."""
    d = robot.platform.dim
    rot, w = truth_rotation(robot, sim)
    pose = np.column_stack([fk.position - sim.position[:, :d], rg.rotation_error(fk.rotation, rot)])
    fk_twist = np.column_stack([fk_velocity(sim.t, fk.position), fk_angular_velocity(sim.t, fk.rotation)])
    return pose, fk_twist - np.column_stack([sim.velocity[:, :d], w])


def scores(robot, form, sim, fk, est, where: np.ndarray | None = None) -> dict:
    """Per axis, the filter's and the smoother's RMS as a fraction of the all-cable FK's (pose) and of the FK
    derivative's (twist), the twist RMS (mm/s, mrad/s), the 2σ coverage and each block's mean NEES
    (:data:`cdpr_cli.core.evaluation.rigid_pose.BLOCKS`), over the samples ``where`` (N,) is true (all by default)."""
    where = np.ones(len(sim.t), bool) if where is None else where
    fk_pose, fk_twist = (e[where] for e in fk_baseline(robot, sim, fk))
    fk_rms, fk_twist_rms = np.sqrt(np.mean(fk_pose**2, axis=0)), np.sqrt(np.mean(fk_twist**2, axis=0))
    out = {"fk_rms": fk_rms * 1e3, "fk_twist_rms": fk_twist_rms * 1e3}
    truth = rp.truth_track(robot, sim.position, sim.quaternion, sim.velocity, sim.angular_velocity)
    for name, X, P in (("filter", est.x, est.P), ("smoother", est.x_smooth, est.P_smooth)):
        tr = rp.track(robot, rekf.at_sample_times(robot, form, sim.t, X, sim.torque), P)
        E, S, cov = rp.errors(tr, truth)[where], tr.sigma()[where], tr.cov[where]
        rms = np.sqrt(np.mean(E**2, axis=0))
        k = fk_rms.size
        out[name] = {"ratio": rms[:k] / fk_rms, "twist_rms": rms[k:] * 1e3, "twist_ratio": rms[k:] / fk_twist_rms,
                     "coverage": np.mean(np.abs(E) <= 2 * S, axis=0),
                     "nees": {b: float(np.nanmean(rp.nees(E[:, sl], cov[:, sl, sl])))
                              for b, sl in rp.block_slices(robot).items()}}
    return out


def case(kind: str, form_name: str, algorithm: str = "ekf", rate: float = RATE) -> dict:
    """One case run by the registry's rigid estimator of ``algorithm`` (``ekf`` or ``ukf``) at ``rate`` Hz."""
    robot, sim, form, tuning, x0, P0, fk = setup(kind, form_name, rate)
    t0 = time.process_time()
    est = estimators.RIGID[algorithm]().run(robot, form, tuning, sim.t, sim.theta_measured, sim.torque,
                                             tuple(range(robot.n)), x0, P0, smooth=True)
    cpu = time.process_time() - t0
    return {"kind": kind, "form": form_name, "n": len(sim.t), "us_per_step": cpu / (len(sim.t) - 1) * 1e6,
            **scores(robot, form, sim, fk, est)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="planar:uk,planar:ukp,planar:p,spatial:uk,spatial:ukp,spatial:p",
                    help="comma-separated kind:formulation pairs")
    ap.add_argument("--algorithms", default="ekf,ukf", help="comma-separated: ekf, ukf")
    ap.add_argument("--rate", type=float, default=RATE, help="the encoders' sample rate (Hz)")
    args = ap.parse_args()
    print(f"rigid_cases, {args.rate:g} Hz, {PPR}-line encoders; load {os.getloadavg()[0]:.2f}")
    f = lambda a: " / ".join(f"{v:.2f}" for v in a)  # noqa: E731
    for spec in args.cases.split(","):
        kind, form = spec.split(":")
        for alg in args.algorithms.split(","):
            r = case(kind, form, alg, args.rate)
            print(f"{kind} {alg.upper()}-{form.upper()} ({r['n']} samples, {r['us_per_step']:.0f} µs a step): FK RMS "
                  f"(mm, mrad) {f(r['fk_rms'])}; FK-derivative twist RMS (mm/s, mrad/s) {f(r['fk_twist_rms'])}")
            for name in ("filter", "smoother"):
                x = r[name]
                print(f"  {name:8s} RMS / FK's {f(x['ratio'])}; twist RMS (mm/s, mrad/s) {f(x['twist_rms'])}, / the "
                      f"FK derivative's {f(x['twist_ratio'])}; 2σ coverage {f(x['coverage'])}")


if __name__ == "__main__":
    main()
