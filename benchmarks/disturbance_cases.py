"""Disturbance torques as states (issue 26): accuracy and σ honesty with and without them, on simulated logs of the
paper's robot, an 8-cable suspended robot and the 8-cable frame of the tests, against their truth.

Each case runs the `sensors` tuning twice through the Python API (the CLI's numbers): as shipped, and with the
disturbance off (``disturbance_fraction = 0``) or forced on (``disturbance_torque``) where the default does not
carry it. Prints position/velocity RMS, 2σ coverage, NEES and the verdict; with all motors of a cdpr simulation,
also how far the smoothed disturbance is from the simulator's friction torque. ``--long`` adds the 120 s
two-resolver circle of issue 26 ({1,3}, numpy: a few minutes a run). Results: benchmarks/RESULTS.md.

    PYTHONPATH=. python benchmarks/disturbance_cases.py [--long] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import cdpr
from cdpr_cli.config import load_robot
from cdpr_cli.core.simulate import MotorFriction
from cdpr_cli.jobs import simulate as simulate_job
from cdpr_cli.jobs.simulate import SimulateConfig

ROOT = Path(__file__).resolve().parents[1]
SENSORS = (ROOT / "cdpr_cli" / "tunings" / "sensors.toml").read_text()


def _tuning(tmp: Path, name: str, old: str, new: str) -> str:
    path = tmp / f"{name}.toml"
    path.write_text(SENSORS.replace(old, new))
    return str(path)


def _ring8(tmp: Path) -> Path:
    from cdpr_cli.config import robot_to_toml
    from cdpr_cli.core.robot import Robot

    ang = np.deg2rad(45 + 90 * np.arange(4))
    ring = np.column_stack([1.5 * np.cos(ang), 1.5 * np.sin(ang)])
    a = np.vstack([np.r_[ring[k], h] for h in (2.5, 3.0) for k in range(4)])
    home = np.array([0.0, 0.0, 1.0])
    robot = Robot(name="ring8", mass=10.0, exit_points=a, winch_radius=[0.036] * 8, motor_inertia=[5.12e-4] * 8,
                  l0=np.linalg.norm(a - home, axis=1), home=home, viscous_friction=[1e-3] * 8,
                  torque_constant=[0.3] * 8, coulomb_friction=[0.18] * 8)
    path = tmp / "ring8.toml"
    path.write_text(robot_to_toml(robot))
    return path


def _simulate(tmp: Path, name: str, **kw: object) -> Path:
    out = tmp / f"{name}.mcap"
    simulate_job.run(SimulateConfig(output=str(out), **kw))  # type: ignore[arg-type]
    return out


def friction_gap(log, table, comp: str) -> list[float] | None:  # noqa: ANN001
    """RMS of (smoothed d − the friction the model misses) over that torque's RMS, per motor, after the first
    tenth; None for a log that is not a cdpr simulation with friction."""
    import os

    settings = json.loads(log.metadata.get("simulate_settings", "{}") or "{}").get("friction")
    if not settings or not settings.get("coulomb") or "smoothed_disturbance_1" not in table:
        return None
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as fh:
        fh.write(log.metadata["true_robot_toml"])
    robot = load_robot(fh.name)
    os.unlink(fh.name)
    fr = MotorFriction.of(robot, True, ripple=settings["ripple"], cogging=settings["cogging_periods_per_rev"],
                          epsilon=settings["epsilon_rad_s"])
    th, om = log.truth.theta, log.truth.omega
    missed = -(fr.torque(th, om) - fr.viscous * om)
    out = []
    for i in range(robot.n):
        target = missed[:, i]
        if comp == "coulomb":
            target = target + robot.coulomb_friction[i] * np.tanh(table[f"omega_{i + 1}"].to_numpy() / 0.05)
        k = slice(len(target) // 10, None)
        d = table[f"smoothed_disturbance_{i + 1}"].to_numpy()
        out.append(float(np.sqrt(np.mean((d[k] - target[k]) ** 2)) / np.sqrt(np.mean(target[k] ** 2))))
    return out


def row(name: str, log_path: Path, robot: str, sensors: tuple[int, ...], comp: str, tuning: str) -> dict:
    log = cdpr.read_log(log_path)
    est = cdpr.estimate(log, robot=robot, filter="ekf-uk", sensors=sensors, tuning=tuning, friction_comp=comp,
                        smoother="rts")
    m = est.metrics
    c = m["consistency"]
    out = {"case": name, "tuning": Path(tuning).stem, "engine": m["timing"]["engine"],
           "disturbance": any(n.startswith("disturbance torques as states") for n in m["tuning_notes"]),
           "pos_rms_mm": [m["position_error"]["rms"][a] * 1e3 for a in "xyz"],
           "vel_rms_mm_s": [m["velocity_error"]["rms"][a] * 1e3 for a in "xyz"],
           "pos_cov": [c["position"]["coverage_2sigma"][a] for a in "xyz"],
           "vel_cov": [c["velocity"]["coverage_2sigma"][a] for a in "xyz"],
           "nees": [c["position"]["nees"]["mean"], c["velocity"]["nees"]["mean"]],
           "smoothed_vel_cov": [m["smoothed"]["consistency"]["velocity"]["coverage_2sigma"][a] for a in "xyz"],
           "verdict": m["verdict"]["text"]}
    if len(sensors) == log.n_motors:
        out["friction_gap"] = friction_gap(log, est.table, comp)
    return out


def _fmt(r: dict) -> str:
    def v(xs: list[float], f: str) -> str:
        return "/".join(format(x, f) for x in xs)

    gap = r.get("friction_gap")
    return (f"{r['case']:<34} {r['tuning']:<8} d={'on ' if r['disturbance'] else 'off'} "
            f"pos {v(r['pos_rms_mm'], '.3f')} mm  vel {v(r['vel_rms_mm_s'], '.2f')} mm/s  "
            f"cov p {v(r['pos_cov'], '.2f')} v {v(r['vel_cov'], '.2f')} (smoothed v {v(r['smoothed_vel_cov'], '.2f')})"
            f"  NEES {r['nees'][0]:.3g}/{r['nees'][1]:.3g}" + (f"  d−friction {v(gap, '.0%')}" if gap else "")
            + f"  | {r['verdict'][:44]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--long", action="store_true", help="also the 120 s two-resolver circle ({1,3})")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        off = _tuning(tmp, "off", "disturbance_fraction = 1.0", "disturbance_fraction = 0.0")
        forced = _tuning(tmp, "forced", "disturbance_fraction = 1.0", "disturbance_torque = 0.18")
        ring8 = _ring8(tmp)
        box8 = ROOT / "tests" / "data" / "robots" / "box8.toml"
        paper = str(ROOT / "sample_logs" / "robot.toml")
        cases = [
            ("ring8, resolvers, all 8, 8 s", _simulate(tmp, "ring8", robot=str(ring8), trajectory="circle",
                                                        sensor="resolver", rate=500.0, duration=8.0),
             str(ring8), tuple(range(1, 9)), "none", (off, "sensors")),
            ("circle_resolver, all 4", ROOT / "sample_logs" / "circle_resolver.mcap", paper, (1, 2, 3, 4), "none",
             (off, "sensors")),
            ("circle_resolver, all 4, coulomb", ROOT / "sample_logs" / "circle_resolver.mcap", paper, (1, 2, 3, 4),
             "coulomb", (off, "sensors")),
            ("box8, resolvers, all 8, coulomb", _simulate(tmp, "box_res", robot=str(box8), trajectory="circle",
                                                           sensor="resolver", rate=500.0, duration=2.0, seed=3),
             str(box8), tuple(range(1, 9)), "coulomb", (off, "sensors")),
            ("box8, encoders, all 8, coulomb", _simulate(tmp, "box_enc", robot=str(box8), trajectory="circle",
                                                          rate=500.0, duration=2.0, seed=3),
             str(box8), tuple(range(1, 9)), "coulomb", ("sensors", forced)),
            ("line_encoder {1,2,3}", ROOT / "sample_logs" / "line_encoder.mcap", paper, (1, 2, 3), "none",
             ("sensors", forced)),
        ]
        if args.long:
            cases.append(("circle 120 s, resolvers, {1,3}, coulomb",
                          _simulate(tmp, "circle120", trajectory="circle", sensor="resolver", rate=500.0,
                                    duration=120.0), paper, (1, 3), "coulomb", ("sensors", forced)))
        for name, log, robot, sensors, comp, tunings in cases:
            for tuning in tunings:
                r = row(name, log, robot, sensors, comp, tuning)
                rows.append(r)
                print(_fmt(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
