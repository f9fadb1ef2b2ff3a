"""The compiled filter step of this checkout against an earlier commit's, side by side on one log.

    python benchmarks/bench_kernel.py [--log PATH] [--samples 100000] [--rounds 3] [--base REV] [--json PATH]

What ``cdpr estimate`` runs on a long log (``sensors`` tuning, motors 1–4, the posterior covariance recorded
as for a log with truth): per formulation, ``ekf_fast.run_filter_fast`` over the first ``--samples`` samples
of ``--log`` (default the batched MCAP hour of ``long_log.py`` when it is cached, else the line sample),
timed in a fresh process for each variant, the two variants alternating ``--rounds`` times (best of
two calls each time; the best over rounds is kept). The time is the process's CPU time (the loop is one
thread), which a busy machine inflates far less than the wall time; it slows both alike: per-step µs, the
ratio, and the largest |Δx| between the two estimates (the formulation's change, round-off apart). The
earlier commit (``--base``, default the merge-base with ``main``) is extracted with ``git archive`` into a
temporary directory, its kernels compiled there (once, ~30 s).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import extract, publish  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HOUR = ROOT / "benchmarks" / ".cache" / "circle_1h_1000hz_batched.mcap"
SAMPLE = ROOT / "sample_logs" / "line_encoder.mcap"
FILTERS = ("ekf-p", "ekf-uk", "ekf-ukp")
SENSORS = (1, 2, 3, 4)

_WORKER = """
import json, pickle, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
import cdpr_cli
from cdpr_cli.core.estimators import ekf_fast
assert cdpr_cli.__file__.startswith(sys.argv[1]), cdpr_cli.__file__
args = pickle.load(open(sys.argv[2], "rb"))
robot, t, theta, effort, kind, x0, cfg = args
ekf_fast.run_filter_fast(robot, t[:50], theta[:50], effort[:50], kind, x0, cfg, record_cov=True)  # compile/load
best = float("inf")
for _ in range(2):
    t0 = time.process_time()
    res = ekf_fast.run_filter_fast(*args, record_cov=True)
    best = min(best, time.process_time() - t0)
np.save(sys.argv[3], res.x)
print(json.dumps({"s": best, "steps": int(t.size - 1)}))
"""


def _prepare(log: Path, flt: str, samples: int, out: Path) -> int:
    """The filter arguments of ``cdpr estimate LOG --filter FLT --sensors 1,2,3,4`` (a prefix), pickled."""
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.jobs import prepare

    prep = prepare.prepare(est.EstimateConfig(log=str(log), filter=flt, sensors=SENSORS))
    robot, t, theta, effort, kind, x0, cfg = prep.inputs().args()
    n = min(samples, t.size)
    with open(out, "wb") as fh:
        pickle.dump((robot, t[:n].copy(), theta[:n].copy(), effort[:n].copy(), kind, x0, cfg), fh)
    return n


def _time(code_root: Path, args: Path, x_out: Path, cache: Path) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    out = subprocess.run([sys.executable, "-c", _WORKER, str(code_root), str(args), str(x_out)], env=env,
                         capture_output=True, text=True, check=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    return r["s"] / r["steps"] * 1e6


def run(log: Path, samples: int, rounds: int, base: str) -> dict:
    rows = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="cdpr-bench-kernel-") as tmp:
        tmp = Path(tmp)
        sha = extract(base, tmp / "base")
        variants = {"base": (tmp / "base", tmp / "cache-base"), "this": (ROOT, tmp / "cache-this")}
        for flt in FILTERS:
            args = tmp / f"{flt}.pkl"
            n = _prepare(log, flt, samples, args)
            best = {v: float("inf") for v in variants}
            for _ in range(rounds):
                for v, (code, cache) in variants.items():
                    best[v] = min(best[v], _time(code, args, tmp / f"{v}.npy", cache))
            xb, xt = np.load(tmp / "base.npy"), np.load(tmp / "this.npy")
            dx = float(np.max(np.abs(xt - xb) / np.maximum(1.0, np.abs(xb))))
            rows.append({"filter": flt, "samples": n, "base_us": best["base"], "this_us": best["this"],
                         "ratio": best["base"] / best["this"], "dx": dx})
    return {"log": str(log), "base": sha, "head": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"],
            capture_output=True, text=True).stdout.strip(), "rounds": rounds, "sensors": list(SENSORS),
            "rows": rows, "load_before": load0, "load_after": os.getloadavg(), "cpus": os.cpu_count()}


def report(res: dict) -> str:
    lines = [f"compiled filter step, {res['log']}, motors {res['sensors']}, sensors tuning, P recorded; "
             f"{res['base'][:10]} (base) vs this checkout, CPU time, best over {res['rounds']} alternating rounds; "
             f"load {res['load_before'][0]:.2f} -> {res['load_after'][0]:.2f} on {res['cpus']} CPUs",
             f"{'filter':<8} {'samples':>8} {'base µs':>8} {'this µs':>8} {'ratio':>6} {'max |dx|':>9}"]
    for r in res["rows"]:
        lines.append(f"{r['filter']:<8} {r['samples']:>8} {r['base_us']:8.2f} {r['this_us']:8.2f} "
                     f"{r['ratio']:5.2f}x {r['dx']:9.1e}")
    lines.append("max |dx|: relative to max(1, |x|), between the two estimates")
    return "\n".join(lines)


def _merge_base() -> str:
    return subprocess.run(["git", "-C", str(ROOT), "merge-base", "HEAD", "main"], capture_output=True, text=True,
                          check=True).stdout.strip()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default=str(HOUR if HOUR.exists() else SAMPLE))
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--base", default=None, help="the commit to compare with (default: merge-base with main)")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(Path(args.log), args.samples, args.rounds, args.base or _merge_base())
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
