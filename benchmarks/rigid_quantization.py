"""Is the rigid filter's rz on the spatial 8-cable frame limited by the encoders' quantisation (issue 25)?

The hypothesis: on a coordinate that hardly moves, the all-cable FK's error from the encoders' rounding is a slowly
varying offset rather than white noise, so no filter averages it out (its RMS stays near the FK's) and the filter's σ,
built on the angle variance Δ²/12 of white noise, is over-confident there. The experiments, on the frame's run at
``--rate`` Hz, every motor measured (the filter and its tuning as :mod:`rigid_cases`):

- ``circle`` ``enc``: the 0.2 m circle with a 10° tilt (rz hardly moves), 1024-line encoders (4x decoding): the
  baseline;
- ``white``: the same run with the angles the filter and the FK see replaced by the true angles plus white noise of
  the rounding's variance Δ²/12 (the controller still ran on the rounded ones);
- ``enc4096``, ``res16``: finer encoders (4096 lines) and 16-bit resolvers (5e-5 rad noise before the conversion);
- ``shifted``: the circle about a centre 20 mm off home, so the platform does not come to rest where every count
  is exact (the homed pose, θ = 0);
- ``turning``: a pose-waypoint motion that turns the platform ±10° about z as much as about x and y while it moves;
- ``--scales``: the angle variance inflated by a constant factor, and ``--slow-caps``: inflated per sample and motor
  where the motor is slow, Δ²/12 · clip(Δ / (|θ̇| Δt), 1, cap), the samples over which its rounding error stays put
  (θ̇ the true motor speed: what such a rule gives at best); both measurements of what an honest R would cost, the
  shipped tuning is unchanged.

Prints per case the FK's RMS, how much of it a 25-sample moving mean keeps (≈ 0.2 for white noise, ≈ 1 for an
offset), and for the filter and the smoother the per-axis ratios, twist ratios, 2σ coverage and per-block NEES; then
the ratios and NEES over the samples where every motor crosses at least one count a sample (true speeds), where the
rounding error is white.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from functools import cache

import numpy as np
import rigid_cases as rc

from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.simulation import rigid as rs
from cdpr_cli.core.simulation.sensors import Encoder, Resolver, TorqueSensor
from cdpr_cli.core.simulation.simulate import SimulationSettings
from cdpr_cli.rigid_config import load_any_robot

SENSORS = {"enc": Encoder(ppr=rc.PPR), "white": Encoder(ppr=rc.PPR), "enc4096": Encoder(ppr=4096),
           "res16": Resolver(bits=16, noise=5e-5)}
WINDOW = 25  # samples of the moving mean that tells an offset from white noise
TURN = math.radians(10.0)
SHIFT = np.array([0.02, -0.01, 0.01])  # m, the shifted circle's centre from home


def turning(robot) -> rs.PoseTrajectory:
    """Three waypoints 0.15 m from home and back, each reached rolled, pitched and yawed by ±10°, 0.5 s a segment:
    the platform turns about z as much as about x and y."""
    h = robot.cables.home
    points = h + np.array([[0.15, 0.0, 0.05], [0.0, 0.15, 0.0], [-0.15, 0.0, -0.05], [0.0, 0.0, 0.0]])
    rpy = np.array([[TURN, 0.0, TURN], [0.0, TURN, -TURN], [-TURN, -TURN, TURN], [0.0, 0.0, 0.0]])
    return rs.pose_waypoints(h, points, rpy, durations=[0.5] * 4, rest=0.1)


@cache
def simulated(motion: str, sensor: str, rate: float):
    """(robot, simulation, the filter's angles, their variance (n,)) of one motion read by one sensor."""
    robot = load_any_robot(rc.ROBOTS / "spatial8.toml")
    traj = {"circle": lambda: rc.trajectory(robot, "spatial"), "turning": lambda: turning(robot),
            "shifted": lambda: rs.tilted_circle(robot.cables.home + SHIFT, radius=0.2, tilt=math.radians(10),
                                                duration=1.5, approach=0.5, rest=0.1)}[motion]()
    dev = SENSORS[sensor]
    sim = rs.simulate_rigid(robot, traj, dev, TorqueSensor(), np.random.default_rng(0),
                            SimulationSettings(rate=rate, max_substep=1e-3, friction=False))
    var = dev.step**2 / 12 + (dev.noise**2 if isinstance(dev, Resolver) else 0.0)
    theta = sim.theta_measured
    if sensor == "white":
        theta = sim.theta + math.sqrt(var) * np.random.default_rng(1).standard_normal(sim.theta.shape)
    return robot, sim, theta, np.full(robot.n, var)


def kept_by_mean(e: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """RMS of the centred moving mean of ``window`` samples over the RMS, per column: 1/√window for white noise,
    1 for a constant."""
    k = np.ones(window) / window
    m = np.column_stack([np.convolve(c, k, mode="valid") for c in e.T])
    return np.sqrt(np.mean(m**2, axis=0)) / np.sqrt(np.mean(e[window // 2:window // 2 + m.shape[0]] ** 2, axis=0))


def slow_variance(sim, step: float, cap: float) -> np.ndarray:
    """(N, n) Δ²/12 times the samples a motor takes to cross one count, Δ / (|θ̇| Δt), between 1 and ``cap``."""
    dt = float(np.median(np.diff(sim.t)))
    return step**2 / 12 * np.clip(step / np.maximum(np.abs(sim.omega) * dt, 1e-300), 1.0, cap)


@contextmanager
def per_sample_angle_variance(var: np.ndarray):
    """Within the block, :func:`rigid_ekf.run`'s k-th angle correction (k = 1 … N − 1, every motor measured and every
    angle finite) uses R = diag(var[k]) instead of the tuning's: the filter has no per-sample R, so its Joseph
    update is wrapped for the measurement and restored after."""
    original, ks = rekf._joseph, iter(range(1, var.shape[0]))

    def joseph(x, P, H, r, R):  # noqa: ANN001, ANN202 - _joseph's own signature
        return original(x, P, H, r, np.diag(var[next(ks)]))

    rekf._joseph = joseph
    try:
        yield
    finally:
        rekf._joseph = original
    if next(ks, None) is not None:
        raise RuntimeError("the filter made fewer angle corrections than samples: the per-sample R was misaligned")


def run(motion: str, sensor: str, form_name: str, algorithm: str, rate: float, scale: float,
        slow_cap: float | None = None, quant: bool = False, engine: str = "numpy") -> dict:
    """One experiment: the filter and smoother's scores (:func:`rigid_cases.scores`) and the FK error's
    moving-mean fraction; with ``slow_cap`` the angle variance of :func:`slow_variance` (times ``scale``); with
    ``quant`` the tuning's quantisation step (the sensors tuning's rule for rounded readings,
    :func:`cdpr_cli.core.estimators.ekf.quantised_reading`; not for the ``white`` angles, which are not rounded)."""
    robot, sim, theta, var = simulated(motion, sensor, rate)
    form, tuning, x0, P0, fk = rc.filter_inputs(robot, sim, theta, form_name, rate, scale * var)
    if quant and sensor != "white":
        step = np.full(robot.n, SENSORS[sensor].step)
        tuning = replace(tuning, quant_step=step, quant_var=scale * step**2 / 12)
    per_sample = (per_sample_angle_variance(scale * slow_variance(sim, SENSORS[sensor].step, slow_cap))
                  if slow_cap is not None else nullcontext())
    t0 = time.process_time()
    with per_sample:
        est = (estimators.RIGID_COMPILED if engine == "compiled" else estimators.RIGID)[algorithm]().run(
            robot, form, tuning, sim.t, theta, sim.torque, tuple(range(robot.n)), x0, P0, smooth=True)
    cpu = time.process_time() - t0
    fk_pose, _ = rc.fk_baseline(robot, sim, fk)
    fast = np.all(np.abs(sim.omega) * float(np.median(np.diff(sim.t))) >= SENSORS[sensor].step, axis=1)
    return {"n": len(sim.t), "us": cpu / (len(sim.t) - 1) * 1e6, "kept": kept_by_mean(fk_pose),
            "fast_share": float(np.mean(fast)), "fast": rc.scores(robot, form, sim, fk, est, fast),
            **rc.scores(robot, form, sim, fk, est)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="circle:enc,circle:white,circle:enc4096,circle:res16,turning:enc",
                    help="comma-separated motion:sensor pairs (motion circle, shifted or turning; sensor enc, white, "
                         "enc4096, res16)")
    ap.add_argument("--forms", default="uk", help="comma-separated formulations: uk, ukp, p")
    ap.add_argument("--algorithms", default="ekf", help="comma-separated: ekf, ukf")
    ap.add_argument("--scales", default="1", help="comma-separated factors on the angle variance")
    ap.add_argument("--slow-caps", default="", help="comma-separated caps of the slow-motor inflation (none: off)")
    ap.add_argument("--rate", type=float, default=1000.0, help="the sensors' sample rate (Hz)")
    ap.add_argument("--quant", action="store_true", help="the tuning's quantisation step: a repeated or one-step "
                    "reading's R and mean from the sensors tuning's rule (ekf.quantised_reading)")
    ap.add_argument("--engine", default="numpy", help="numpy or compiled")
    args = ap.parse_args()
    print(f"rigid_quantization, spatial8, {args.rate:g} Hz; load {os.getloadavg()[0]:.2f}")
    f = lambda a: " / ".join(f"{v:.2f}" for v in a)  # noqa: E731
    g = lambda a: " / ".join(f"{v:.3f}" for v in a)  # noqa: E731
    for spec in args.cases.split(","):
        motion, sensor = spec.split(":")
        for form in args.forms.split(","):
            for alg in args.algorithms.split(","):
                for scale, cap in [(float(v), None) for v in args.scales.split(",")] + [
                        (1.0, float(c)) for c in args.slow_caps.split(",") if c]:
                    r = run(motion, sensor, form, alg, args.rate, scale, cap, args.quant, args.engine)
                    label = f"R×{scale:g}" if cap is None else f"R slow-motor ×≤{cap:g}"
                    label += ", quantised R" if args.quant else ""
                    print(f"{motion} {sensor} {alg.upper()}-{form.upper()} {label} ({r['n']} samples, "
                          f"{r['us']:.0f} µs a step): FK RMS (mm, mrad) {f(r['fk_rms'])}, {WINDOW}-sample mean keeps "
                          f"{f(r['kept'])}; FK-derivative twist RMS (mm/s, mrad/s) {f(r['fk_twist_rms'])}")
                    for name in ("filter", "smoother"):
                        x = r[name]
                        nees = " / ".join(f"{v:.2f}" for v in x["nees"].values())
                        print(f"  {name:8s} / FK {f(x['ratio'])}; twist / FK derivative {f(x['twist_ratio'])}; "
                              f"2σ coverage {g(x['coverage'])}; NEES p/o/v/ω {nees}")
                    for name in ("filter", "smoother"):
                        x = r["fast"][name]
                        nees = " / ".join(f"{v:.2f}" for v in x["nees"].values())
                        print(f"  {name:8s} on the {r['fast_share']:.0%} of samples where every motor crosses a count "
                              f"a sample: / FK {f(x['ratio'])}; NEES p/o/v/ω {nees}", flush=True)


if __name__ == "__main__":
    main()
