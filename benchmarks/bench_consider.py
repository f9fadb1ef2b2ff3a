"""Cost of a stated ``[calibration]`` (the consider covariance, cdpr_cli.core.estimators.consider) in the compiled
filter.

    python benchmarks/bench_consider.py [--repeat 5] [--json PATH]

The compiled loop over ``sample_logs/circle_resolver.mcap``, motors {1,3}, Coulomb compensation, `sensors`
and `experiment` tunings, each filter, with ``sample_logs/robot.toml`` and with ``robot_calibrated.toml``
(the same robot and a 1 mm ``[calibration]``), alternating, best of ``--repeat``: the ratio of the two is
the consider covariance's cost (D is 14 × 16 for four cables: its prediction re-evaluates the transition).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import best_of, publish  # noqa: E402

from cdpr_cli.core.estimators import ekf_fast  # noqa: E402
from cdpr_cli.jobs.estimate import EstimateConfig  # noqa: E402
from cdpr_cli.jobs.prepare import prepare  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "sample_logs" / "circle_resolver.mcap"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json")
    a = ap.parse_args()
    res, lines = {}, ["tuning      filter    plain (ms)  [calibration] (ms)  ratio"]
    for tuning in ("sensors", "experiment"):
        for flt in ("ekf-p", "ekf-uk", "ekf-ukp"):
            args = {}
            for robot in ("robot.toml", "robot_calibrated.toml"):
                prep = prepare(EstimateConfig(log=str(LOG), robot=str(ROOT / "sample_logs" / robot), filter=flt,
                                              sensors=(1, 3), tuning=tuning, friction_comp="coulomb"))
                args[robot] = prep.inputs().args()
                ekf_fast.run_filter_fast(*args[robot], timed=False)  # compiled and warm
            best = {r: float("inf") for r in args}
            for _ in range(a.repeat):  # alternating: both variants see the same load
                for r, fa in args.items():
                    best[r] = min(best[r], best_of(lambda fa=fa: ekf_fast.run_filter_fast(*fa, timed=False), 1)[0])
            ratio = best["robot_calibrated.toml"] / best["robot.toml"]
            res[f"{tuning}/{flt}"] = {"plain_s": best["robot.toml"], "calibrated_s": best["robot_calibrated.toml"],
                                      "ratio": ratio}
            lines.append(f"{tuning:11s} {flt:8s} {best['robot.toml'] * 1e3:10.1f}  "
                         f"{best['robot_calibrated.toml'] * 1e3:18.1f}  {ratio:5.2f}")
    publish(res, "\n".join(lines), a.json)


if __name__ == "__main__":
    main()
