"""End to end: `cdpr estimate` on an hour-long 1 kHz 4-motor log (3.6 M samples), wall time and peak RSS.

    python benchmarks/bench_e2e.py [--hours 1] [--filter ekf-p] [--no-figures] [--json PATH]

Goal (issue 6): estimate, metrics and figures in ≤ 30 s with peak RSS ≤ 1.5 GB. The log is the tiled
circle of ``long_log.py`` (built once into ``benchmarks/.cache``, batched MCAP). The command runs as
a user runs it, in its own process (``python -m cdpr_cli estimate LOG --sensors 1,2,3,4 -o DIR -q``);
its peak RSS is the child's ``ru_maxrss``. A second, in-process run does the same work one component
after another (reading, filter, metrics, each output file, figures) so the table shows where the CPU
goes; the command overlaps the filter thread, the CSV thread and the rest on two cores.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _cli(log: Path, flt: str, figures: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "cdpr_cli", "estimate", str(log), "--filter", flt, "--sensors", "1,2,3,4",
               "-o", str(Path(tmp) / "out"), "-q"] + ([] if figures else ["--no-figures"])
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        t = time.perf_counter()
        subprocess.run(cmd, check=True)
        wall = time.perf_counter() - t
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        sizes = {p.name: p.stat().st_size for p in (Path(tmp) / "out").iterdir() if p.is_file()}
    if rss <= before:  # ru_maxrss of children is the max over all of them: only trust a new maximum
        rss = float("nan")
    return {"wall_s": wall, "peak_rss_mb": rss / 1024, "outputs_mb": {k: v / 1e6 for k, v in sizes.items()}}


def _phases(log: Path, flt: str, figures: bool) -> dict:
    """The work of each component, in seconds, measured one after another in this process (the CLI
    overlaps the filter, the CSV thread and the rest, so its wall time is less than their sum)."""
    from cdpr_cli._alloc import tune_allocator

    tune_allocator()
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.report import decimate, export

    out: dict[str, float] = {}
    cfg = est.EstimateConfig(log=str(log), filter=flt, sensors=(1, 2, 3, 4))
    t = time.perf_counter()
    prep = est._prepare(cfg)
    out["read + checks (serial)"] = time.perf_counter() - t
    meas = est._Measure(prep)
    names = None
    timers = dict.fromkeys(("filter (compiled loop)", "metrics, FK1234 baseline", "estimate.csv (1 thread)",
                            "estimate.mcap", "figure rows"), 0.0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        parts = est._parts(prep, est.STREAM_CHUNK)
        dec = decimate.Decimator(prep.log.n_samples)
        csv = mcap = None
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
                mcap = export.McapEstimateWriter(tmp / "estimate.mcap", prep.log.t, prep.log.t0_ns, 4, names)
            for key, fn, args in (("estimate.csv (1 thread)", csv.add, (cols,)),
                                  ("estimate.mcap", mcap.add, (start, cols)), ("figure rows", dec.add, (start, cols))):
                t = time.perf_counter()
                fn(*args)
                timers[key] += time.perf_counter() - t
        t = time.perf_counter()
        csv.close()
        mcap.close({})
        timers["estimate.csv (1 thread)"] += time.perf_counter() - t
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


def run(hours: float = 1.0, flt: str = "ekf-p", figures: bool = True, phases: bool = True) -> dict:
    from long_log import make

    log = make(hours)
    res = {"log": str(log), "hours": hours, "filter": flt, "figures": figures, **_cli(log, flt, figures)}
    if phases:
        res["phases_s"] = _phases(log, flt, figures)
    return res


def report(res: dict) -> str:
    lines = [f"cdpr estimate, {res['hours']:g} h at 1 kHz ({res['filter']}, 4 motors"
             f"{', figures' if res['figures'] else ''}): {res['wall_s']:.1f} s wall, peak RSS "
             f"{res['peak_rss_mb']:.0f} MB (goal: 30 s, 1500 MB)"]
    lines.append("  outputs: " + ", ".join(f"{k} {v:.0f} MB" for k, v in res["outputs_mb"].items()))
    for k, v in res.get("phases_s", {}).items():
        lines.append(f"  {k:42}{v:8.1f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--filter", default="ekf-p", choices=["ekf-p", "ekf-uk", "ekf-ukp"])
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--no-phases", action="store_true", help="skip the in-process run that splits the time")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(args.hours, args.filter, not args.no_figures, not args.no_phases)
    print(report(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
