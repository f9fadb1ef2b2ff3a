"""The long two-resolver circle's drift and its mechanism (issue 12, docs/tuning-and-consistency.md).

    python benchmarks/long_circle_drift.py [--duration 120] [--log PATH] [--robot ROBOT.toml] [--json PATH]

Simulates ``cdpr simulate --trajectory circle --sensor resolver --rate 500 --duration 120`` into a temporary
directory (or reads ``--log``) and filters it with motors {1,3}, Coulomb compensation, `sensors` and
`experiment` tunings, EKF-P and EKF-UK, three ways: the log's input (what `cdpr estimate` does); the input
minus the truth's own friction torque (Coulomb level, sign and cogging ripple: no torque mismatch left); the
same without the ripple (only the cogging ripple left as mismatch). Prints position RMS, 2σ coverage and the
error split into the free arc the two measured cables leave (⊥ u_1, u_3) and the rest. ``--robot`` filters with
another robot file, e.g. one stating the simulator's ripple in ``[cogging]`` (ripple = 1/6, periods = 48: the
compensation then includes it at the estimated angle).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import publish  # noqa: E402

from cdpr_cli.core.estimators import ekf_fast  # noqa: E402
from cdpr_cli.core.estimators.ekf import FilterDivergence  # noqa: E402
from cdpr_cli.core.simulation.simulate import MotorFriction  # noqa: E402
from cdpr_cli.jobs import simulate as sim  # noqa: E402
from cdpr_cli.jobs.estimate import EstimateConfig  # noqa: E402
from cdpr_cli.jobs.prepare import prepare  # noqa: E402

VARIANTS = ("log input", "minus true friction", "minus true friction without ripple")


def _args(prep, variant: str):  # noqa: ANN001, ANN202
    robot, t, theta, effort, kind, x0, cfg = prep.inputs().args()
    if variant == VARIANTS[0]:
        return robot, t, theta, effort, kind, x0, cfg
    tr = prep.log.truth
    tau = effort * (robot.torque_constant if kind == "current" else 1.0)
    fr = MotorFriction.of(robot, ripple=1.0 / 6.0 if variant == VARIANTS[1] else 0.0)
    t_fr = fr.torque(tr.theta, tr.omega) - robot.viscous_friction * tr.omega  # the model has the viscous part
    return robot, t, theta, np.ascontiguousarray(tau - t_fr), "torque", x0, replace(cfg, friction_comp="none")


def one(log: Path, flt: str, tuning: str, variant: str, robot: str | None = None) -> dict:
    prep = prepare(EstimateConfig(log=str(log), robot=robot, filter=flt, sensors=(1, 3), tuning=tuning,
                                  friction_comp="coulomb"))
    try:
        res = ekf_fast.run_filter_fast(*_args(prep, variant), timed=False)
    except FilterDivergence as exc:
        return {"diverged_at_s": exc.t}
    robot, tr, s = prep.robot, prep.log.truth, prep.robot.s
    e, sig = res.p - tr.p, res.sigma[:, s:s + 3]
    d = tr.p[:, None, :] - robot.exit_points[None]
    u = d / np.linalg.norm(d, axis=2)[..., None]
    nf = np.cross(u[:, 0], u[:, 2])
    nf /= np.linalg.norm(nf, axis=1)[:, None]
    ef = np.einsum("ij,ij->i", e, nf)
    return {"rms_mm": (np.sqrt(np.mean(e**2, axis=0)) * 1e3).tolist(),
            "coverage": np.mean(np.abs(e) < 2 * sig, axis=0).tolist(),
            "free_arc_rms_mm": float(np.sqrt(np.mean(ef**2)) * 1e3),
            "across_rms_mm": float(np.sqrt(np.mean(np.sum((e - ef[:, None] * nf) ** 2, axis=1))) * 1e3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--log")
    ap.add_argument("--robot", help="robot file to filter with (default: the paper's)")
    ap.add_argument("--json")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(a.log) if a.log else Path(tmp) / "circle.mcap"
        if not a.log:
            sim.run(sim.SimulateConfig(output=str(log), trajectory="circle", sensor="resolver", rate=500.0,
                                       duration=a.duration))
        res, lines = {}, []
        for tuning in ("sensors", "experiment"):
            for flt in ("ekf-p", "ekf-uk"):
                for variant in VARIANTS:
                    r = res[f"{tuning}/{flt}/{variant}"] = one(log, flt, tuning, variant, a.robot)
                    if "diverged_at_s" in r:
                        lines.append(f"{tuning:10s} {flt:6s} {variant:36s} diverged at t = {r['diverged_at_s']:.1f} s")
                        continue
                    rms = " / ".join(f"{v:.2f}" for v in r["rms_mm"])
                    lines.append(f"{tuning:10s} {flt:6s} {variant:36s} RMS {rms}"
                                 + " mm, coverage " + " / ".join(f"{v:.2f}" for v in r["coverage"])
                                 + f", free arc {r['free_arc_rms_mm']:.2f} mm, across {r['across_rms_mm']:.2f} mm")
    publish(res, "\n".join(lines), a.json)


if __name__ == "__main__":
    main()
