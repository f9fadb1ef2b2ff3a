"""Speed of reading logs: samples/s per format (goal ≥ 1 M samples/s), a sample = one time with all motors.

    python benchmarks/bench_ingest.py [--samples 1000000] [--json-samples 200000] [--repeat 3] [--json PATH]

Formats: cdpr MCAP as cdpr writes it now (format 1.2, one CDR message per sample, what Foxglove plots),
the older per-sample JSON (1.0) and batched (1.1) layouts (written by tests/legacy_mcap.py), and CSV (as
read: a file's two halves parsed at once in two threads; and in one pass, as a file of under 64 MB is);
each with and without ground truth. The per-sample MCAP files have ``--json-samples`` samples (their
reading goes message by message through the mcap library). The data are the tiled circle of
``long_log.py`` (real motion and noise, so compression behaves as on real logs). Every read runs in a
fresh process; the time is the best of ``--repeat`` reads inside that process.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

_CHILD = r"""
import sys, time, json
from cdpr_cli.ingest import csv_native, read_log
if sys.argv[2] == "one pass":
    csv_native._HALVES_MIN = 1 << 62
best = float("inf")
for _ in range(int(sys.argv[3])):
    t = time.perf_counter()
    log = read_log(sys.argv[1])
    best = min(best, time.perf_counter() - t)
    n = log.n_samples
    del log
print(json.dumps({"seconds": best, "samples": n}))
"""


def _files(tmp: Path, samples: int, json_samples: int) -> list[tuple[str, bool, Path]]:
    from long_log import tile

    from cdpr_cli.ingest import read_log, write_log
    from cdpr_cli.jobs import simulate as sim

    sys.path.insert(0, str(HERE.parent / "tests"))
    from legacy_mcap import write_legacy_mcap

    sim.run(sim.SimulateConfig(output=str(tmp / "cycle.mcap"), trajectory="circle", seed=1))
    cycle = read_log(tmp / "cycle.mcap")
    out = []
    for truth in (False, True):
        big, small = tile(cycle, samples), tile(cycle, json_samples)
        if not truth:
            big, small = (
                type(lg)(t=lg.t, theta=lg.theta, effort=lg.effort, effort_kind=lg.effort_kind, t0_ns=lg.t0_ns,
                         motor_names=lg.motor_names, robot_name=lg.robot_name) for lg in (big, small))
        tag = "truth" if truth else "motors"
        write_legacy_mcap(big, tmp / f"batched_{tag}.mcap", layout="batched")
        write_legacy_mcap(small, tmp / f"samples_{tag}.mcap", layout="samples")
        write_log(small, tmp / f"cdr_{tag}.mcap")
        write_log(big, tmp / f"{tag}.csv")
        out += [("mcap, batched (1.1)", truth, tmp / f"batched_{tag}.mcap"),
                ("mcap, per-sample JSON (1.0)", truth, tmp / f"samples_{tag}.mcap"),
                ("mcap, per-sample CDR (1.2)", truth, tmp / f"cdr_{tag}.mcap"),
                ("csv", truth, tmp / f"{tag}.csv"), ("csv, one pass", truth, tmp / f"{tag}.csv")]
    return out


def _read(path: Path, repeat: int, mode: str) -> dict:
    res = subprocess.run([sys.executable, "-c", _CHILD, str(path), mode, str(repeat)], capture_output=True,
                         text=True, check=True)
    return json.loads(res.stdout)


def run(samples: int = 1_000_000, json_samples: int = 200_000, repeat: int = 3) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, truth, path in _files(Path(tmp), samples, json_samples):
            row = {"format": fmt, "truth": truth, "bytes": path.stat().st_size}
            r = _read(path, repeat, "one pass" if fmt.endswith("one pass") else "")
            row["samples"] = r["samples"]
            row["samples_per_s"] = r["samples"] / r["seconds"]
            rows.append(row)
    return rows


def report(rows: list[dict]) -> str:
    lines = [f"{'format':30}{'truth':>7}{'samples':>10}{'MB':>8}{'M samples/s':>13}"]
    for r in rows:
        lines.append(f"{r['format']:30}{'yes' if r['truth'] else 'no':>7}{r['samples']:>10}"
                     f"{r['bytes'] / 1e6:>8.1f}{r['samples_per_s'] / 1e6:>13.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000, help="samples of the batched MCAP and CSV files")
    ap.add_argument("--json-samples", type=int, default=200_000, help="samples of the per-sample JSON MCAP files")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    rows = run(args.samples, args.json_samples, args.repeat)
    print(report(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
