"""`cdpr estimate --smoother rts` against the filter alone on the hour-long log, in one run: wall time and
peak RSS of each (a fresh process each, so the peaks are their own), and the ratio.

    python benchmarks/bench_smoother.py [--hours 1] [--filter ekf-p] [--sensors 1,2,3]

Goal (issue 12): smoother ≤ 2.5× the filter's wall time, ≤ 2 GB peak RSS.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import long_log  # noqa: E402
from _bench import measure  # noqa: E402


def run(log: Path, out: Path, smoother: str, flt: str, sensors: str) -> tuple[float, float]:
    """(wall s, peak RSS GB) of one `cdpr estimate` process."""
    cmd = [sys.executable, "-m", "cdpr_cli", "estimate", str(log), "--filter", flt, "--sensors", sensors,
           "--smoother", smoother, "--no-figures", "-q", "-o", str(out)]
    res = measure(cmd)
    return res["wall_s"], res["peak_rss_mb"] / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--filter", default="ekf-p")
    ap.add_argument("--sensors", default="1,2,3")
    args = ap.parse_args()
    log = long_log.make(args.hours)
    with tempfile.TemporaryDirectory() as tmp:
        res = {sm: run(log, Path(tmp) / sm, sm, args.filter, args.sensors) for sm in ("none", "rts")}
    (wf, mf), (ws, ms) = res["none"], res["rts"]
    print(f"{args.hours:g} h, {args.filter} {{{args.sensors}}}: filter {wf:.1f} s / {mf:.2f} GB; "
          f"--smoother rts {ws:.1f} s / {ms:.2f} GB; ratio {ws / wf:.2f} (goal <= 2.5, <= 2 GB)")


if __name__ == "__main__":
    main()
