"""Speed of one EKF step: numpy reference vs compiled (numba) loop vs filterpy, with identical estimates.

    python benchmarks/bench_ekf.py [--samples 3001] [--ref-samples 500] [--repeat 5] [--log PATH] [--json PATH]

For EKF-P, EKF-UK, EKF-UKP with the paper's Jacobian (eq 35) and with ``jacobian="exact"``, on one log
(default the line_encoder sample, 3001 samples at 1 kHz, sensors 1,2,3; ``--log`` takes another one,
e.g. the hour-long tiled circle of ``benchmarks/long_log.py``, ``--samples`` a prefix of it), with the
filter configuration and x0 a real ``cdpr estimate`` run builds (paper tuning, calibrated angles, FK
start):

* per-step time = best-of-``repeat`` wall time of a whole run / its steps, for the numpy reference
  ``ekf.run_filter`` and filterpy's ``ExtendedKalmanFilter`` (``_filterpy_model``) on the first
  ``--ref-samples`` samples, and the compiled ``ekf_fast.run_filter_fast`` on ``--samples`` (warm: after
  one call; best of at least 20, a run of it being ~10 ms); also the median of the per-step prediction +
  correction times the loops record themselves, and the compiled loop without its per-step clock reads
  (``timed=False``);
* the estimates of the three over the compared samples: max |x − x_numpy| for compiled and filterpy,
  against 1e-8 (exit status 1 if above; see :data:`TOL` for why the exact Jacobian rows are judged
  against the reference's own measured round-off spread unless ``--strict``);
* the compiled loop's first call in a fresh process with an empty numba cache (compilation) and with
  the cache filled (cache load), in a private ``NUMBA_CACHE_DIR`` so the checkout's cache is untouched;
* the compiled step under the ``paper`` and the ``sensors`` tuning side by side (paper Jacobian, the filter
  arguments ``cdpr estimate --tuning T`` builds from the log; CPU time), the two alternating run by run: the sensors
  tuning adds its 2n constraint pseudo-measurements (and R's quantisation terms, the tensions' torque σ);
  the ratio against :data:`TUNING_GOAL` (``--no-tunings`` skips it).

``run(samples, repeat, ...)`` returns the numbers (``benchmarks/run_all.py``); ``main(argv)`` prints them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cdpr_cli.config import load_robot, load_tuning
from cdpr_cli.core.estimators import ekf_fast
from cdpr_cli.core.estimators.ekf import FilterConfig, initial_state, run_filter
from cdpr_cli.ingest import read_log
from cdpr_cli.jobs.estimate import EstimateConfig
from cdpr_cli.jobs.prepare import _initial_position, calibrated_angles, make_formulation, prepare

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import best_of, publish  # noqa: E402
from _filterpy_model import run_filterpy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "sample_logs" / "line_encoder.mcap"
SENSORS = (1, 2, 3)  # 1-based, as on the command line
FILTERS = ("ekf-p", "ekf-uk", "ekf-ukp")
JACOBIANS = ("paper", "exact")
GOAL = 30.0  # issue 6: compiled ≥ 30× faster per step than filterpy
TUNINGS = ("paper", "sensors")
TUNING_GOAL = 1.3  # issue 29: the sensors tuning's compiled step within 1.3x the paper tuning's
FAST_REPEAT_MIN = 20  # a compiled run of the sample log takes ~10 ms: more tries against a busy machine's noise

# Agreement required of the compiled loop and of filterpy with the numpy reference: max |Δx| ≤ TOL = 1e-8 over the
# compared samples, for every engine and formulation with the paper Jacobian (measured here: ≤ 1e-9 for EKF-P,
# whose penalty matrix has cond ≈ 4.5e10, ≤ 1e-10 for UK/UKP; filterpy's explicit S⁻¹ reaches it too).
# The exact Jacobian cannot meet 1e-8 against anything, not even against the reference itself: its central
# differences (h = 1e-7) through the ill-conditioned dynamics turn round-off into Jacobian errors that the
# covariance and gain carry into the state. Re-running the reference from x0 moved by one ulp per entry
# (``ref_ulp_spread``, the largest of ULP_SEEDS sign patterns) moves its estimate by ~1e-3 (EKF-P, θ̇; ~3e-5 m
# in p) and ~1e-5 (UK, UKP) over 500 steps. For those rows the bound is therefore, explicitly and printed in
# the table, ROUNDOFF_FACTOR × that measured spread (tests/test_ekf_fast.py's criterion); ``--strict`` holds
# them to 1e-8 as well (and fails).
ULP_SEEDS = 3
ROUNDOFF_FACTOR = 10.0
TOL = 1e-8



def load_case(log_path: Path = LOG, samples: int | None = None):
    """(robot, t, θ, effort, effort_kind, start position) of ``log_path`` as ``cdpr estimate`` sees them."""
    robot = load_robot()
    log = read_log(str(log_path))
    N = log.n_samples if samples is None else min(int(samples), log.n_samples)
    theta = calibrated_angles(log, robot)
    p0, _ = _initial_position(EstimateConfig(log=str(log_path)), robot, robot.cable_lengths(theta[0]), SENSORS)
    return robot, log.t[:N].copy(), theta[:N].copy(), log.effort[:N].copy(), log.effort_kind, p0


def filter_config(name: str, jacobian: str) -> FilterConfig:
    """The FilterConfig of ``cdpr estimate --filter NAME --jacobian J --sensors 1,2,3`` (paper tuning)."""
    tf = load_tuning("paper")
    form, _ = make_formulation(EstimateConfig(log="", filter=name, jacobian=jacobian), tf)
    return FilterConfig(formulation=form, tuning=tf.tuning, sensors=tuple(i - 1 for i in SENSORS), jacobian=jacobian)


def _median_step(res) -> float:
    return float(np.median(res.predict_s[1:] + res.correct_s[1:]))


def bench_row(case, name: str, jacobian: str, ref_samples: int, repeat: int, strict: bool = False) -> dict:
    robot, t, theta, effort, kind, p0 = case
    cfg = filter_config(name, jacobian)
    x0 = initial_state(robot, p0, theta[0], cfg.sensors)
    m = min(ref_samples, t.size)
    ref_args = (robot, t[:m], theta[:m], effort[:m], kind, x0, cfg)
    args = (robot, t, theta, effort, kind, x0, cfg)

    ekf_fast.run_filter_fast(*args)  # warm (compiled or loaded from the cache)
    fast_repeat = max(repeat, FAST_REPEAT_MIN)
    t_fast, fast = best_of(lambda: ekf_fast.run_filter_fast(*args), fast_repeat)
    t_untimed, _ = best_of(lambda: ekf_fast.run_filter_fast(*args, timed=False), fast_repeat)
    t_np, ref = best_of(lambda: run_filter(*ref_args), repeat)
    t_fp, fp = best_of(lambda: run_filterpy(*ref_args), repeat)

    spread = 0.0
    for seed in range(ULP_SEEDS if jacobian == "exact" else 1):
        signs = np.random.default_rng(seed).choice([-1.0, 1.0], x0.size)
        moved = run_filter(robot, t[:m], theta[:m], effort[:m], kind, x0 + np.spacing(x0) * signs, cfg)
        spread = max(spread, float(np.max(np.abs(moved.x - ref.x))))
    steps, ref_steps = t.size - 1, m - 1
    row = {
        "formulation": name.upper(), "jacobian": jacobian, "samples": int(t.size), "ref_samples": int(m),
        "numpy_us": t_np / ref_steps * 1e6, "compiled_us": t_fast / steps * 1e6,
        "compiled_untimed_us": t_untimed / steps * 1e6, "filterpy_us": t_fp / ref_steps * 1e6,
        "numpy_median_step_us": _median_step(ref) * 1e6, "compiled_median_step_us": _median_step(fast) * 1e6,
        "dev_compiled": float(np.max(np.abs(fast.x[:m] - ref.x))),
        "dev_filterpy": float(np.max(np.abs(fp.x - ref.x))),
        "ref_ulp_spread": spread,
    }
    row["bound"] = TOL if (strict or jacobian == "paper") else max(TOL, ROUNDOFF_FACTOR * spread)
    row["filterpy_over_compiled"] = row["filterpy_us"] / row["compiled_us"]
    row["numpy_over_compiled"] = row["numpy_us"] / row["compiled_us"]
    row["ok"] = bool(row["dev_compiled"] <= row["bound"] and row["dev_filterpy"] <= row["bound"])
    return row


def tuning_args(log_path: Path, name: str, tuning: str, samples: int | None) -> tuple:
    """run_filter_fast's arguments of ``cdpr estimate LOG --filter NAME --tuning TUNING --sensors 1,2,3`` (the
    first ``samples`` samples; None: all)."""
    cfg = EstimateConfig(log=str(log_path), filter=name, sensors=SENSORS, tuning=tuning)
    robot, t, theta, effort, kind, x0, fcfg = prepare(cfg).inputs().args()
    m = t.size if samples is None else min(int(samples), t.size)
    return robot, t[:m].copy(), theta[:m].copy(), effort[:m].copy(), kind, x0, fcfg


def tuning_row(log_path: Path, name: str, samples: int | None, repeat: int) -> dict:
    """One formulation's compiled step under each of :data:`TUNINGS` (timed and untimed): the process's CPU time
    of a run, the runs alternating tuning by tuning so that a busy machine's load falls on both alike; best of
    ``repeat`` each."""
    args = {tun: tuning_args(log_path, name, tun, samples) for tun in TUNINGS}
    res = {tun: ekf_fast.run_filter_fast(*a) for tun, a in args.items()}  # warm; its recorded step times
    best = {(tun, timed): float("inf") for tun in TUNINGS for timed in (True, False)}
    for _ in range(repeat):
        for tun in TUNINGS:
            for timed in (True, False):
                t0 = time.process_time()  # the loop is one thread: CPU time, which a busy machine inflates less
                ekf_fast.run_filter_fast(*args[tun], timed=timed)
                best[tun, timed] = min(best[tun, timed], time.process_time() - t0)
    steps = args["paper"][1].size - 1
    row = {"formulation": name.upper(), "samples": steps + 1}
    for tun in TUNINGS:
        row[f"{tun}_us"] = best[tun, True] / steps * 1e6
        row[f"{tun}_untimed_us"] = best[tun, False] / steps * 1e6
        row[f"{tun}_correct_median_us"] = float(np.median(res[tun].correct_s[1:])) * 1e6
    row["ratio"] = row["sensors_us"] / row["paper_us"]
    row["ratio_untimed"] = row["sensors_untimed_us"] / row["paper_untimed_us"]
    return row


_COLD = """
import json, sys, time
t0 = time.perf_counter()
sys.path.insert(0, {bench!r})
import bench_ekf as b
from cdpr_cli.core.estimators import ekf_fast
case = b.load_case(samples=200)
robot, t, theta, effort, kind, p0 = case
t1 = time.perf_counter()
ekf_fast.kernels()
t2 = time.perf_counter()
out = {{"import_s": t2 - t1, "first_s": [], "second_s": []}}
for name, jac in [(f, "paper") for f in b.FILTERS] + [("ekf-p", "exact")]:
    cfg = b.filter_config(name, jac)
    x0 = b.initial_state(robot, p0, theta[0], cfg.sensors)
    t3 = time.perf_counter()
    ekf_fast.run_filter_fast(robot, t, theta, effort, kind, x0, cfg)
    t4 = time.perf_counter()
    ekf_fast.run_filter_fast(robot, t, theta, effort, kind, x0, cfg)
    out["first_s"].append(t4 - t3)
    out["second_s"].append(time.perf_counter() - t4)
print(json.dumps(out))
"""


def cold_warm() -> dict:
    """First compiled call in a fresh process: empty numba cache (compile) vs filled cache (load).

    A private NUMBA_CACHE_DIR keeps the checkout's ``__pycache__`` untouched (others may be using it).
    """
    code = _COLD.format(bench=str(Path(__file__).resolve().parent))
    with tempfile.TemporaryDirectory(prefix="cdpr-numba-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        runs = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    cold, cached = runs
    # one compiled signature serves every formulation and both Jacobians: only the process's first call compiles
    return {"numba_import_s": cold["import_s"], "cold_first_call_s": cold["first_s"][0],
            "cold_later_first_calls_s": cold["first_s"][1:], "cached_first_call_s": cached["first_s"][0],
            "warm_call_s": cached["second_s"][0], "cached_import_s": cached["import_s"]}


def run(samples: int | None = None, repeat: int = 5, ref_samples: int = 500, log: str | Path = LOG,
        cold: bool = True, strict: bool = False, tunings: bool = True) -> dict:
    """Every row of the table (and the cold/warm compile figures); ``samples=None`` is the whole log."""
    case = load_case(Path(log), samples)
    rows = [bench_row(case, name, jac, ref_samples, repeat, strict) for jac in JACOBIANS for name in FILTERS]
    out = {"log": str(log), "samples": int(case[1].size), "ref_samples": min(ref_samples, int(case[1].size)),
           "repeat": repeat, "sensors": list(SENSORS), "tolerance": TOL, "strict": strict, "goal_ratio": GOAL,
           "rows": rows, "load": os.getloadavg(), "cpus": os.cpu_count()}
    if tunings:
        reps = max(repeat, FAST_REPEAT_MIN)
        out["tunings"] = [tuning_row(Path(log), name, samples, reps) for name in FILTERS]
        out["tuning_goal_met"] = all(r["ratio"] <= TUNING_GOAL for r in out["tunings"])
    if cold:
        out["compile"] = cold_warm()
    out["ok"] = all(r["ok"] for r in rows)
    out["goal_met"] = all(r["filterpy_over_compiled"] >= GOAL for r in rows)
    return out


def report(res: dict) -> str:
    lines = [
        f"EKF step, {res['log']}: compiled over {res['samples']} samples, numpy/filterpy over the first "
        f"{res['ref_samples']}, sensors {res['sensors']}, best of {res['repeat']}; load {res['load'][0]:.2f} "
        f"on {res['cpus']} CPUs",
        f"{'formulation':<11} {'jacobian':<8} {'numpy':>9} {'compiled':>9} {'(untimed)':>9} {'filterpy':>9} "
        f"{'fp/comp':>8} {'np/comp':>8} {'|dx| comp':>10} {'|dx| fp':>10} {'ref 1-ulp':>10} {'bound':>9}",
        f"{'':<20} {'µs/step':>9} {'µs/step':>9} {'µs/step':>9} {'µs/step':>9}",
    ]
    for r in res["rows"]:
        lines.append(
            f"{r['formulation']:<11} {r['jacobian']:<8} {r['numpy_us']:9.1f} {r['compiled_us']:9.2f} "
            f"{r['compiled_untimed_us']:9.2f} {r['filterpy_us']:9.1f} {r['filterpy_over_compiled']:7.1f}x "
            f"{r['numpy_over_compiled']:7.1f}x {r['dev_compiled']:10.2e} {r['dev_filterpy']:10.2e} "
            f"{r['ref_ulp_spread']:10.2e} {r['bound']:9.1e}{'' if r['ok'] else '  FAIL'}")
    lines.append("median recorded step (predict + correct), µs: " + ", ".join(
        f"{r['formulation']}/{r['jacobian']} numpy {r['numpy_median_step_us']:.1f} compiled "
        f"{r['compiled_median_step_us']:.2f}" for r in res["rows"]))
    c = res.get("compile")
    if c:
        lines.append(
            f"compiled first call, fresh process: {c['cold_first_call_s']:.2f} s with an empty numba cache (compile), "
            f"{c['cached_first_call_s']:.2f} s with the cache (load), {c['warm_call_s'] * 1e3:.1f} ms warm "
            f"(200 samples); later first calls (UK, UKP, exact) "
            f"{', '.join(f'{v * 1e3:.1f}' for v in c['cold_later_first_calls_s'])} ms; "
            f"importing the kernels module {c['numba_import_s']:.2f} s")
    worst = min(res["rows"], key=lambda r: r["filterpy_over_compiled"])
    lines.append(f"goal compiled >= {GOAL:g}x filterpy for every row: {'met' if res['goal_met'] else 'NOT met'} "
                 f"(lowest {worst['filterpy_over_compiled']:.1f}x, {worst['formulation']}/{worst['jacobian']})")
    tun = res.get("tunings")
    if tun:
        lines.append(f"compiled step by tuning (paper Jacobian, samples {tun[0]['samples']}, the tunings alternating, "
                     f"CPU time, best of {max(res['repeat'], FAST_REPEAT_MIN)}): sensors (constraint "
                     "pseudo-measurements) over paper")
        lines.append(f"{'formulation':<11} {'paper':>8} {'sensors':>8} {'ratio':>6} {'untimed':>8} {'untimed':>8} "
                     f"{'ratio':>6} {'correct':>8} {'correct':>8}")
        lines.append(f"{'':<11} {'µs/step':>8} {'µs/step':>8} {'':>6} {'paper':>8} {'sensors':>8} {'':>6} "
                     f"{'paper':>8} {'sensors':>8}")
        for r in tun:
            lines.append(f"{r['formulation']:<11} {r['paper_us']:8.2f} {r['sensors_us']:8.2f} {r['ratio']:5.2f}x "
                         f"{r['paper_untimed_us']:8.2f} {r['sensors_untimed_us']:8.2f} {r['ratio_untimed']:5.2f}x "
                         f"{r['paper_correct_median_us']:8.2f} {r['sensors_correct_median_us']:8.2f}")
        high = max(tun, key=lambda r: r["ratio"])
        lines.append(f"('correct': the median recorded correction, µs, which holds the constraint updates) goal "
                     f"sensors <= {TUNING_GOAL:g}x paper for every formulation: "
                     f"{'met' if res['tuning_goal_met'] else 'NOT met'} (highest {high['ratio']:.2f}x, "
                     f"{high['formulation']})")
    paper = all(r["dev_compiled"] <= TOL and r["dev_filterpy"] <= TOL for r in res["rows"] if r["jacobian"] == "paper")
    exact = [r for r in res["rows"] if r["jacobian"] == "exact"]
    lines.append(f"estimates within {TOL:g} of numpy, paper Jacobian: {'yes' if paper else 'NO'}")
    if exact:
        lines.append(
            f"exact Jacobian: 1e-8 unattainable (numpy against itself moves by up to "
            f"{max(r['ref_ulp_spread'] for r in exact):.1e} under a 1-ulp change of x0); "
            + ("held to 1e-8 (--strict)" if res["strict"] else f"bound {ROUNDOFF_FACTOR:g} x that spread")
            + f": {'within' if all(r['ok'] for r in exact) else 'EXCEEDED'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=None, help="prefix of the log for the compiled loop (default all)")
    ap.add_argument("--ref-samples", type=int, default=500, help="prefix for the numpy and filterpy loops")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--log", default=str(LOG))
    ap.add_argument("--no-cold", action="store_true", help="skip the fresh-process compile/cache-load timing")
    ap.add_argument("--strict", action="store_true", help="hold the exact-Jacobian rows to 1e-8 too")
    ap.add_argument("--no-tunings", action="store_true", help="skip the paper vs sensors tuning table")
    ap.add_argument("--json", metavar="PATH", help="also write the numbers as JSON")
    args = ap.parse_args(argv)
    res = run(args.samples, args.repeat, args.ref_samples, args.log, cold=not args.no_cold, strict=args.strict,
              tunings=not args.no_tunings)
    publish(res, report(res), args.json)
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
