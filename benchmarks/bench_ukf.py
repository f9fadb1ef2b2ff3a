"""cdpr's unscented filter against filterpy's UnscentedKalmanFilter on the same model, side by side in one run.

    PYTHONPATH=. python benchmarks/bench_ukf.py [--samples 300] [--repeat 3] [--json PATH]

Both filters take cdpr's discrete transition (eq 33) as the process model, the selector of the observed angles
as the measurement, the same scaled sigma points (α, β, κ of :data:`cdpr_cli.core.estimators.ukf.SIGMA_POINTS`) and the
experiment tuning (§5.3), which has neither constraint pseudo-measurements nor quantised readings (cdpr's own
additions to the update): where the models coincide the estimates must agree to 1e-6 relative (exit status 1
if not). The time per step of each is the best of ``--repeat`` runs over the first ``--samples`` samples of the
line log. (The paper tuning's Q = 0.1 and P0 = 0.2 put sigma points metres off the robot: both diverge.)
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from cdpr_cli.core.estimators import ukf
from cdpr_cli.core.estimators.registry import UkfNumpy
from cdpr_cli.jobs.estimate import EstimateConfig
from cdpr_cli.jobs.prepare import prepare

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import best_of, publish  # noqa: E402
from _filterpy_model import run_filterpy_ukf  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "sample_logs" / "line_encoder.mcap"
FILTERS = ("ukf-p", "ukf-uk", "ukf-ukp")
TOL = 1e-6


def run(samples: int, repeat: int) -> dict:
    """Per filter: cdpr's and filterpy's µs a step and the largest relative difference of their estimates."""
    out: dict = {"samples": samples, "sigma_points": vars(ukf.SIGMA_POINTS), "filters": {}}
    sp = ukf.SIGMA_POINTS
    for name in FILTERS:
        prep = prepare(EstimateConfig(log=str(LOG), filter=name, sensors=(1, 2, 3), tuning="experiment"))
        inp = prep.inputs()
        inp = replace(inp, t=inp.t[:samples], theta=inp.theta[:samples], effort=inp.effort[:samples])
        t_cdpr, res = best_of(lambda inp=inp: UkfNumpy().run(inp), repeat)
        t_fp, X = best_of(lambda inp=inp: run_filterpy_ukf(*inp.args(), sp.alpha, sp.beta, sp.kappa), repeat)
        scale = np.maximum(np.abs(X), 1e-3)  # relative, with velocities near 0 judged at 1e-3 m/s (rad/s)
        out["filters"][name] = {"cdpr_us": 1e6 * t_cdpr / (samples - 1), "filterpy_us": 1e6 * t_fp / (samples - 1),
                                "max_rel_diff": float(np.max(np.abs(res.x - X) / scale))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    res = run(a.samples, a.repeat)
    lines = [f"UKF, {a.samples} samples of {LOG.name}, experiment tuning, sigma points {res['sigma_points']}",
             "| filter | cdpr µs/step | filterpy µs/step | filterpy / cdpr | max rel. difference |",
             "|:---|---:|---:|---:|---:|"]
    for name, r in res["filters"].items():
        lines.append(f"| {name} | {r['cdpr_us']:.0f} | {r['filterpy_us']:.0f} | {r['filterpy_us'] / r['cdpr_us']:.2f} "
                     f"| {r['max_rel_diff']:.2e} |")
    publish(res, "\n".join(lines), a.json)
    return 0 if all(r["max_rel_diff"] <= TOL for r in res["filters"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
