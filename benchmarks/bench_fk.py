"""Speed of forward kinematics: the paper's five schemes over 1 M samples (goal ≥ 5 M samples/s).

    python benchmarks/bench_fk.py [--samples 1000000] [--repeat 5]

Prints the best-of-``repeat`` wall time for all five schemes of the paper robot together (one pass, the
way ``cdpr fk-band`` runs them), each scheme alone, the σ band, and the all-cable least-squares scheme of
a five-cable robot (Gauss–Newton, the general-geometry path) for comparison.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cdpr_cli.config import load_robot
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.mechanics.robot import Robot

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import best_of  # noqa: E402


def _poses(robot: Robot, n: int, rng: np.random.Generator) -> np.ndarray:
    a = robot.exit_points
    c = a[:, :2].mean(axis=0)
    xy = c + 0.5 * (rng.dirichlet(np.ones(robot.n), size=n) @ a[:, :2] - c)
    return np.column_stack([xy, a[:, 2].min() - 0.3 - rng.random(n)])



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    N = args.samples
    rng = np.random.default_rng(0)

    robot = load_robot()
    l = K.inverse_kinematics(robot, _poses(robot, N, rng))[0] + rng.normal(0, 1e-3, (N, robot.n))
    names = K.default_schemes(robot)
    rows = []
    t = best_of(lambda: K.forward_kinematics_all(robot, l, names), args.repeat)[0]
    rows.append((f"{len(names)} schemes together ({', '.join(names)})", t))
    for name in names:
        sch = K.make_scheme(robot, name)
        rows.append((f"{name} alone ({sch.method})", best_of(lambda sch=sch: sch.solve(l), args.repeat)[0]))
    fk = K.forward_kinematics_all(robot, l, names)
    rows.append(("sigma band from the five", best_of(lambda: K.sigma_band(fk), args.repeat)[0]))

    ang = np.deg2rad([0, 70, 150, 215, 290])
    a = np.column_stack([1.2 * np.cos(ang), 1.1 * np.sin(ang), [2.0, 2.1, 1.9, 2.05, 2.0]])
    five = Robot(name="pentagon", mass=2.2, exit_points=a, winch_radius=0.03, motor_inertia=4e-4, l0=1.8,
                 home=[0.0, 0.0, 0.8])
    l5 = K.inverse_kinematics(five, _poses(five, N, rng))[0] + rng.normal(0, 1e-3, (N, five.n))
    sch5 = K.make_scheme(five, "FK12345")
    rows.append(("FK12345, 5-cable robot (least-squares + Gauss-Newton)",
                 best_of(lambda: sch5.solve(l5), args.repeat)[0]))

    print(f"forward kinematics, {N:,} samples, best of {args.repeat}")
    print(f"{'what':<62} {'time (ms)':>10} {'samples/s':>12}")
    for what, t in rows:
        print(f"{what:<62} {t * 1e3:10.1f} {N / t / 1e6:10.2f} M")


if __name__ == "__main__":
    main()
