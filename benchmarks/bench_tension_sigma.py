"""What the tensions' σ (``sigma_tension_i``) costs the numpy engine's filter step, side by side in one process.

    PYTHONPATH=$PWD python benchmarks/bench_tension_sigma.py [--log PATH] [--repeat 3] [--json PATH]

The numpy reference (``ekf.run_filter``, EKF-P, motors 1–4, the ``sensors`` tuning) over ``--log`` (default the
line sample): its median filter step (prediction + correction, from the run's own per-step times) beside the
cost of one ``ekf.tension_sigma`` call (J = ∂T/∂x and ∂T/∂τ, J P Jᵀ and the stated input torque's part) and of one
``ekf._tension`` call, each timed over the run's own posteriors (process CPU time, best of ``--repeat``). The
compiled step before and after is ``bench_kernel.py``'s (this checkout against the merge-base).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import ROOT, publish  # noqa: E402

SAMPLE = ROOT / "sample_logs" / "line_encoder.mcap"


def _per_call(fn, args: list[tuple], repeat: int) -> float:  # noqa: ANN001
    best = float("inf")
    for _ in range(repeat):
        c = time.process_time()
        for a in args:
            fn(*a)
        best = min(best, (time.process_time() - c) / len(args))
    return best


def run(log: Path, repeat: int) -> dict:
    from cdpr_cli.core.estimators import ekf
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.jobs.prepare import prepare

    inp = prepare(est.EstimateConfig(log=str(log), filter="ekf-p", sensors=(1, 2, 3, 4), engine="numpy")).inputs()
    res = ekf.run_filter(*inp.args())
    robot, cfg, s = inp.robot, inp.cfg, inp.robot.s
    ts = np.asarray(cfg.tuning.torque_sigma, dtype=float)
    rows = np.arange(0, res.t.size - 1, max(1, res.t.size // 2000))
    p0 = np.diag(cfg.tuning.p0.diag(robot.n))  # a full P: the cost does not depend on its values
    calls = [(robot, res.x[k], ekf.input_torques(robot, inp.effort[k], inp.effort_kind, res.x[k, 3:s], cfg,
                                                 res.x[k, s + 3:]), p0, ts) for k in rows]
    step = float(np.nanmedian(res.predict_s + res.correct_s))
    sigma = _per_call(ekf.tension_sigma, calls, repeat)
    tension = _per_call(ekf._tension, [c[:3] for c in calls], repeat)
    return {"log": str(log), "samples": int(res.t.size), "step_us": step * 1e6, "tension_sigma_us": sigma * 1e6,
            "tension_us": tension * 1e6, "calls": len(calls)}


def report(res: dict) -> str:
    return (f"numpy engine, {res['log']} ({res['samples']} samples), EKF-P, motors 1–4, sensors tuning:\n"
            f"  median filter step {res['step_us']:.1f} µs; one tension_sigma {res['tension_sigma_us']:.1f} µs "
            f"({res['tension_sigma_us'] / res['step_us']:.1%} of the step); one _tension {res['tension_us']:.1f} µs")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=SAMPLE)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(args.log, args.repeat)
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
