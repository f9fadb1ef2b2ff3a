"""End to end: `cdpr estimate` on an hour-long 1 kHz 4-motor log (3.6 M samples), wall time and peak RSS.

    python benchmarks/bench_e2e.py [--hours 1] [--filter ekf-p] [--no-figures] [--json PATH]

Goal (issue 6): estimate, metrics and figures in ≤ 30 s with peak RSS ≤ 1.5 GB. The log is the tiled
circle of ``long_log.py`` (built once into ``benchmarks/.cache``, batched MCAP). The command runs as
a user runs it, in its own process (``python -m cdpr_cli estimate LOG --sensors 1,2,3,4 -o DIR -q``);
its peak RSS is the child's ``ru_maxrss``. A second, in-process run splits the time into phases
(reading, filter, metrics, each output file) so the table shows where it goes.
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

import numpy as np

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
    from cdpr_cli._alloc import tune_allocator

    tune_allocator()
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.report import export

    out: dict[str, float] = {}
    t = time.perf_counter()
    from cdpr_cli.ingest import read_log

    read_log(log)
    out["read log"] = time.perf_counter() - t
    t = time.perf_counter()
    r = est.run(est.EstimateConfig(log=str(log), filter=flt, sensors=(1, 2, 3, 4)))
    out["estimate job (read + filter + metrics)"] = time.perf_counter() - t
    out["  of which the filter loop (per-step times)"] = float(np.nansum(r.result.predict_s)
                                                              + np.nansum(r.result.correct_s))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        export.write_table_csv(r.table, tmp / "estimate.csv")
        out["estimate.csv"] = time.perf_counter() - t
        t = time.perf_counter()
        export.write_estimate_mcap(r.table, r.result.n, r.log.t0_ns, tmp / "estimate.mcap", {})
        out["estimate.mcap"] = time.perf_counter() - t
        if figures:
            from cdpr_cli.report.figures import write_estimate_figures

            t = time.perf_counter()
            write_estimate_figures(r.table, tmp / "figures", label=r.label, band=None)
            out["figures"] = time.perf_counter() - t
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
