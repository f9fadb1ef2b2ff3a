"""End to end: `cdpr estimate` on 3.6 M-sample logs, a CSV and an MCAP side by side: wall time and peak RSS.

    python benchmarks/bench_e2e.py [--format both|auto|csv|parquet] [--no-figures] [--no-phases] [--cdr]
                                   [--yardstick [REV]] [--rounds N] [--json PATH]

Goal (issue 14): each log ≤ 30 s with peak RSS ≤ 1.5 GB, judged on the command as a user types it (no
``--format``: the default ``auto`` writes estimate.parquet for a log this long); each log's ``--format csv``
run is printed beside it (``both``, the default, runs the two).
The logs are the tiled circle of ``long_log.py`` (built once into ``benchmarks/.cache``):

* CSV: the circle at 500 Hz tiled to two hours, truth columns (1.6 GB), through
  ``cdpr estimate --filter ekf-p --sensors 1,3 --friction-comp coulomb --tuning experiment``;
* MCAP: the hour at 1 kHz in the batched layout cdpr wrote before format 1.2 (old files stay readable),
  through ``cdpr estimate --sensors 1,2,3,4``;
* with ``--cdr`` also that hour as cdpr writes it now (one CDR message per sample, read by the mcap
  library's Python record reader).

The 30 s were set on the machine where the tree issue 14 was filed against (``YARDSTICK``) ran the batched
MCAP hour in 30.2 s. ``--yardstick`` runs that tree's own command on the same log (extracted by ``git
archive``, its kernels compiled first, outside the timing) alternating with this checkout's, ``--rounds``
times, best of each, and prints the goal in this machine's seconds (30 s × its wall here / 30.2 s) and each
run's ratio to it, so the goal can be judged on a machine slower or faster than that one.

Each command runs as a user runs it, in its own process; its peak RSS is the child's ``ru_maxrss``. A
second, in-process run of the MCAP case does the same work one component after another (reading,
filter, metrics, each output file, both table formats, figures) so the table shows where the CPU goes.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import extract, measure, publish  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


CASES = {  # name -> (long_log.make arguments, cdpr estimate options)
    "csv": ({"hours": 2.0, "rate": 500.0, "layout": "csv"},
            ["--filter", "ekf-p", "--sensors", "1,3", "--friction-comp", "coulomb", "--tuning", "experiment"]),
    "mcap": ({"hours": 1.0, "rate": 1000.0, "layout": "batched"}, ["--filter", "ekf-p", "--sensors", "1,2,3,4"]),
    "mcap (per-sample CDR)": ({"hours": 1.0, "rate": 1000.0, "layout": "cdr"},
                              ["--filter", "ekf-p", "--sensors", "1,2,3,4"]),
}


YARDSTICK = "f4f4eff"  # the tree issue 14 describes: its batched MCAP hour took 30.2 s where the goal was set
YARDSTICK_S = 30.2
GOAL_S, GOAL_MB = 30.0, 1500.0


def _cli(log: Path, options: list[str], figures: bool, table_format: str | None, tree: Path | None = None) -> dict:
    """One ``cdpr estimate`` in its own process; ``tree``: another checkout's code (its own options, no --format)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "cdpr_cli", "estimate", str(log), *options,
               *(["--format", table_format] if table_format and table_format != "auto" else []),
               "-o", str(Path(tmp) / "out"), "-q"] + ([] if figures else ["--no-figures"])
        env = None if tree is None else dict(os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR=str(tree / ".numba"))
        res = measure(cmd, env=env, cwd=tree)
        sizes = {p.name: p.stat().st_size for p in (Path(tmp) / "out").iterdir() if p.is_file()}
    return {**res, "outputs_mb": {k: v / 1e6 for k, v in sizes.items()}}


def _phases(log: Path, flt: str, figures: bool) -> dict:
    """The work of each component, in seconds, measured one after another in this process (the CLI
    overlaps the filter, the CSV thread and the rest, so its wall time is less than their sum)."""
    from cdpr_cli.ingest import read_log
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.jobs import measure, prepare, stream
    from cdpr_cli.report import decimate, export

    out: dict[str, float] = {}
    t = time.perf_counter()
    read_log(log)
    out["  of which reading the log"] = time.perf_counter() - t
    cfg = est.EstimateConfig(log=str(log), filter=flt, sensors=(1, 2, 3, 4))
    t = time.perf_counter()
    prep = prepare.prepare(cfg)
    out = {"read + checks (serial)": time.perf_counter() - t, **out}
    meas = measure.Measure(prep)
    names = None
    timers = dict.fromkeys(("filter (compiled loop)", "metrics, FK1234 baseline", "estimate.csv",
                            "estimate.parquet", "estimate.mcap", "figure rows"), 0.0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        parts = stream.parts(prep, est.STREAM_CHUNK)
        dec = decimate.Decimator(prep.log.n_samples)
        csv = pq = mcap = None
        while True:
            t = time.perf_counter()
            item = next(parts, None)
            timers["filter (compiled loop)"] += time.perf_counter() - t
            if item is None:
                break
            start, part = item
            t = time.perf_counter()
            cols = meas.add(start, part)
            timers["metrics, FK1234 baseline"] += time.perf_counter() - t
            if names is None:
                names = list(cols)
                csv = export.CsvWriter(tmp / "estimate.csv", names)
                pq = export.ParquetWriter(tmp / "estimate.parquet", names)
                mcap = export.McapEstimateWriter(tmp / "estimate.mcap", prep.log.t, prep.log.t0_ns, 4, names)
            for key, fn, args in (("estimate.csv", csv.add, (cols,)), ("estimate.parquet", pq.add, (cols,)),
                                  ("estimate.mcap", mcap.add, (start, cols)), ("figure rows", dec.add, (start, cols))):
                t = time.perf_counter()
                fn(*args)
                timers[key] += time.perf_counter() - t
        for key, close in (("estimate.csv", csv.close), ("estimate.parquet", pq.close),
                           ("estimate.mcap", lambda: mcap.close({}))):
            t = time.perf_counter()
            close()
            timers[key] += time.perf_counter() - t
        out.update(timers)
        t = time.perf_counter()
        meas.check()
        m = meas.metrics()
        out["NIS test, metrics.json"] = time.perf_counter() - t
        if figures:
            from cdpr_cli.report.figures import write_estimate_figures

            t = time.perf_counter()
            write_estimate_figures(dec.table(), tmp / "figures", label="EKF-P", metrics=m)
            out["figures (serial)"] = time.perf_counter() - t
    return out


def _best(a: dict | None, b: dict) -> dict:
    return b if a is None or b["wall_s"] < a["wall_s"] else a


def _yardstick_tree(rev: str, where: Path) -> str:
    """The yardstick's code in ``where``, its kernels compiled (on its own sample log) before any timing."""
    sha = extract(rev, where, ("cdpr_cli", "schemas", "sample_logs/line_encoder.mcap"))
    env = dict(os.environ, PYTHONPATH=str(where), NUMBA_CACHE_DIR=str(where / ".numba"))
    subprocess.run([sys.executable, "-m", "cdpr_cli", "estimate", "sample_logs/line_encoder.mcap", "--sensors",
                    "1,2,3,4", "-o", str(where / "warm"), "-q", "--no-figures"], env=env, cwd=where, check=True)
    return sha


def run(figures: bool = True, phases: bool = True, formats: tuple[str, ...] = ("auto", "csv"), cdr: bool = False,
        scale: float = 1.0, yardstick: str | None = None, rounds: int = 1) -> dict:
    from long_log import make

    res: dict = {"figures": figures, "formats": list(formats), "scale": scale, "cases": {},
                 "load": os.getloadavg()[0], "rounds": rounds}
    logs = {name: make(**{**log_args, "hours": log_args["hours"] * scale})
            for name, (log_args, _) in CASES.items() if cdr or not name.endswith("CDR)")}
    for name, log in logs.items():
        res["cases"][name] = {"log": str(log), "log_mb": log.stat().st_size / 1e6, "options": CASES[name][1],
                              "runs": dict.fromkeys(formats)}
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "yardstick"
        if yardstick:
            res["yardstick"] = {"rev": _yardstick_tree(yardstick, tree), "run": None}
        for _ in range(rounds):  # alternating, so a change of load slows every command alike
            if yardstick:
                res["yardstick"]["run"] = _best(res["yardstick"]["run"], _cli(
                    logs["mcap"], ["--sensors", "1,2,3,4"], figures, None, tree))
            for name, log in logs.items():
                runs = res["cases"][name]["runs"]
                for fmt in formats:
                    runs[fmt] = _best(runs[fmt], _cli(log, CASES[name][1], figures, fmt))
    if phases:
        log = make(**{**CASES["mcap"][0], "hours": scale})
        res["phases_s"] = _phases(log, "ekf-p", figures)
    res["load_end"] = os.getloadavg()[0]
    return res


def report(res: dict) -> str:
    judged = "auto" if "auto" in res["formats"] else res["formats"][0]
    yard = res.get("yardstick")
    goal = GOAL_S if yard is None else GOAL_S * yard["run"]["wall_s"] / YARDSTICK_S
    y = {} if yard is None else yard["run"]
    lines = [f"cdpr estimate on {3.6 * res['scale']:g} M samples ({'figures' if res['figures'] else 'no figures'}; "
             f"best of {res['rounds']}; load {res['load']:.1f}-{res['load_end']:.1f}); goal: each log "
             f"{goal:.1f} s, {GOAL_MB:.0f} MB with --format {judged}"
             + ("" if yard is None else f" (30 s where the yardstick {yard['rev'][:7]} took 30.2 s; here "
                f"{y['wall_s']:.1f} s, {y['cpu_s']:.1f} s of CPU, {y['peak_rss_mb']:.0f} MB)")
             + ":",
             f"  {'log':24}{'size':>9}  {'--format':10}{'wall':>9}{'CPU':>9}{'peak RSS':>11}  table"
             + ("" if yard is None else "  wall / goal")]
    for name, c in res["cases"].items():
        for fmt, r in c["runs"].items():
            table = next((v for k, v in r["outputs_mb"].items() if k in ("estimate.csv", "estimate.parquet")),
                         float("nan"))
            ratio = "" if yard is None else f"  {r['wall_s'] / goal:5.2f}"
            lines.append(f"  {name:24}{c['log_mb']:7.0f} MB  {fmt:10}{r['wall_s']:7.1f} s{r['cpu_s']:7.1f} s"
                         f"{r['peak_rss_mb']:8.0f} MB  {table:.0f} MB{ratio}{'  (judged)' if fmt == judged else ''}")
    for name, c in res["cases"].items():
        r = next(iter(c["runs"].values()))
        lines.append(f"  {name} outputs: " + ", ".join(f"{k} {v:.0f} MB" for k, v in r["outputs_mb"].items()))
    if "phases_s" in res:
        lines.append("  the MCAP case one component after another, in one process:")
    for k, v in res.get("phases_s", {}).items():
        lines.append(f"    {k:40}{v:8.1f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--format", default="both", choices=["both", "auto", "csv", "parquet"])
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--no-phases", action="store_true", help="skip the in-process run that splits the time")
    ap.add_argument("--cdr", action="store_true", help="also the hour as cdpr writes it now (slow to read)")
    ap.add_argument("--hours", type=float, default=1.0, help="scale: the MCAP log's hours (the CSV's are twice)")
    ap.add_argument("--yardstick", nargs="?", const=YARDSTICK, default=None, metavar="REV",
                    help=f"also time the tree the 30 s goal was set on (default {YARDSTICK}) and scale the goal by it")
    ap.add_argument("--rounds", type=int, default=1, help="alternating rounds, the best of each command kept")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    formats = ("auto", "csv") if args.format == "both" else (args.format,)
    res = run(not args.no_figures, not args.no_phases, formats, args.cdr, args.hours, args.yardstick, args.rounds)
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
