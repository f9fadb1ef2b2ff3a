"""The same sample estimate N times in a loop: not one internal error (issue 13).

    python benchmarks/bench_repeat.py [--runs 200] [--parallel 2] [--json PATH]

Runs ``cdpr estimate sample_logs/line_encoder.mcap --filter ekf-ukp --sensors 1,2,3 -o DIR -q``, each
in its own process as a user runs it, ``--parallel`` at a time, and counts the exit codes. The
command once exited 70 in ~25 runs ("partially initialized module 'pandas'": the CSV thread's
first import of pandas racing the main thread's); an intermittent crash is only seen by repetition,
so this is a loop and not a test. Prints the exit-code counts, the wall time per run and every
distinct stderr line of a failed run; exits 1 when any run failed.
"""

from __future__ import annotations

import argparse
import collections
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "sample_logs" / "line_encoder.mcap"


def one(k: int, tmp: Path) -> tuple[int, float, str]:
    cmd = [sys.executable, "-m", "cdpr_cli", "estimate", str(LOG), "--filter", "ekf-ukp", "--sensors", "1,2,3",
           "-o", str(tmp / f"run{k}"), "-q", "--no-figures"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    return proc.returncode, time.perf_counter() - t, proc.stderr.strip()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    codes: collections.Counter = collections.Counter()
    errors: collections.Counter = collections.Counter()
    walls = []
    with tempfile.TemporaryDirectory() as d, ThreadPoolExecutor(args.parallel) as pool:
        for code, wall, err in pool.map(lambda k: one(k, Path(d)), range(args.runs)):
            codes[code] += 1
            walls.append(wall)
            if code != 0:
                errors[err] += 1
            done = sum(codes.values())
            if done % 10 == 0:
                print(f"{done}/{args.runs} runs, exit codes {dict(codes)}", file=sys.stderr, flush=True)
    walls.sort()
    doc = {"runs": args.runs, "exit_codes": dict(codes), "failures": dict(errors),
           "wall_median_s": walls[len(walls) // 2], "wall_max_s": walls[-1]}
    print(f"{args.runs} runs: exit codes {dict(codes)}; wall per run median {doc['wall_median_s']:.2f} s, "
          f"max {doc['wall_max_s']:.2f} s")
    for err, n in errors.items():
        print(f"  {n}x {err}")
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    return 0 if codes.keys() <= {0} else 1


if __name__ == "__main__":
    sys.exit(main())
