"""How long `cdpr tune` takes: the sample line log alone, and four sample logs in this process and on `--jobs 2`.

    python benchmarks/bench_tune.py [--repeat 3] [--json PATH]

Each run is the whole command as a user runs it (its own process: imports and numba's cache load
included), into a fresh file; its ``--json`` summary gives the filter runs the fit took and its own time.
The two engines alternate and the median of ``--repeat`` runs is reported, with the machine's load
(/proc/loadavg) before and after: the machine may be shared, and a single run can be 20 % off.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _bench import publish

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_logs"
CASES = {
    "line_encoder.mcap, all motors": ([SAMPLES / "line_encoder.mcap"], []),
    "4 sample logs, motors 1-3": ([SAMPLES / n for n in ("line_encoder.mcap", "line_encoder.csv",
                                                         "circle_resolver.mcap", "spiral_resolver.mcap")],
                                  ["--sensors", "1,2,3"]),
}
ENGINES = {"this process": [], "--jobs 2": ["--jobs", "2"]}


def load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def _run(logs: list[Path], flags: list[str], out: Path) -> tuple[float, dict]:
    t = time.perf_counter()
    cmd = [sys.executable, "-m", "cdpr_cli", "tune", *map(str, logs), *flags, "-o", str(out), "--json"]
    res = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return time.perf_counter() - t, json.loads(res.stdout)


def measure(repeat: int) -> dict:
    out: dict = {"load_before": load()}
    with tempfile.TemporaryDirectory() as tmp:
        k = 0
        for case, (logs, flags) in CASES.items():
            runs: dict[str, list[float]] = {e: [] for e in ENGINES}
            docs: dict[str, dict] = {}
            for _ in range(repeat):
                for name, extra in ENGINES.items():
                    if name != "this process" and len(logs) == 1:
                        continue  # one log: the pool only adds its start (the runs of a step are still spread)
                    k += 1
                    wall, doc = _run(logs, flags + extra, Path(tmp) / f"t{k}.toml")
                    runs[name].append(wall)
                    docs[name] = doc
            out[case] = {name: {"wall_s": v, "median_s": statistics.median(v),
                                "filter_runs": docs[name]["filter_runs"], "fit_s": docs[name]["seconds"],
                                "samples": sum(d["corrections"] + 1 for d in docs[name]["logs"])}
                         for name, v in runs.items() if v}
    out["load_after"] = load()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    res = measure(args.repeat)
    lines = [f"load before {res['load_before']}, after {res['load_after']}; median of {args.repeat} runs",
             "| case | engine | wall [s] | filter runs | samples (all logs) | per filter run [ms] |",
             "| --- | --- | ---: | ---: | ---: | ---: |"]
    for case in CASES:
        for name, r in res[case].items():
            lines.append(f"| {case} | {name} | {r['median_s']:.1f} | {r['filter_runs']} | {r['samples']} | "
                         f"{1e3 * r['fit_s'] / r['filter_runs']:.0f} |")
    publish(res, "\n".join(lines), args.json)

if __name__ == "__main__":
    main()
