"""Dask's overhead: the same many-log run on a 2-worker LocalCluster and on `--jobs 2` (a process pool).

    python benchmarks/bench_sweep.py [--logs 64] [--repeat 3] [--json PATH]

Goal (issue 16): `--scheduler local --jobs 2` within 15 % of `--jobs 2` on 64 short logs. The logs are
simulated once into ``benchmarks/.cache/sweep`` (line trajectory, 0.8 s motion, 1.8 s at 1 kHz, one
seed each, so no two have the same bytes and no cell is skipped as a duplicate). Each run is the whole
command as a user runs it, in its own process and into a fresh output directory: `cdpr sweep` on a
spec of the 64 logs × EKF-UK, and `cdpr estimate LOG... --no-figures`. The engines alternate, and
the median of ``--repeat`` runs is compared (the machine is shared: a single run can be 20 % off).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
CACHE = HERE / ".cache" / "sweep"
ENGINES = {"--jobs 2": ["--jobs", "2"], "--scheduler local --jobs 2": ["--scheduler", "local", "--jobs", "2"]}


def _simulate(path: Path, seed: int) -> None:
    subprocess.run([sys.executable, "-m", "cdpr_cli", "simulate", "--trajectory", "line", "--duration", "0.8",
                    "--seed", str(seed), "-q", "-o", str(path)], check=True)


def short_logs(n: int) -> list[Path]:
    CACHE.mkdir(parents=True, exist_ok=True)
    paths = [CACHE / f"log{k:03d}.mcap" for k in range(n)]
    todo = [(p, k + 1) for k, p in enumerate(paths) if not p.exists()]
    with ProcessPoolExecutor(2) as pool:
        list(pool.map(_simulate, *zip(*todo, strict=True))) if todo else None
    return paths


def _run(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def measure(logs: list[Path], repeat: int, commands: tuple[str, ...] = ("sweep", "estimate")) -> dict:
    times: dict[str, dict[str, list[float]]] = {c: {e: [] for e in ENGINES} for c in commands}
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "spec.toml"
        spec.write_text(f"logs = {json.dumps([str(p) for p in logs])}\nfilter = \"ekf-uk\"\nsensors = [1, 2, 3]\n")
        k = 0
        for _ in range(repeat):
            for name, flags in ENGINES.items():
                k += 1
                out = Path(tmp) / f"out{k}"
                if "sweep" in times:
                    times["sweep"][name].append(_run([sys.executable, "-m", "cdpr_cli", "sweep", str(spec), "-o",
                                                      str(out), "-q", *flags]))
                if "estimate" in times:
                    times["estimate"][name].append(_run([sys.executable, "-m", "cdpr_cli", "estimate",
                                                         *map(str, logs), "--filter", "ekf-uk", "--sensors", "1,2,3",
                                                         "--no-figures", "-q", "-o", str(out / "est"), *flags]))
    result = {}
    for command, by_engine in times.items():
        med = {e: statistics.median(v) for e, v in by_engine.items()}
        pool, dask = med["--jobs 2"], med["--scheduler local --jobs 2"]
        result[command] = {"runs_s": by_engine, "median_s": med, "overhead": dask / pool - 1.0}
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--command", choices=("sweep", "estimate", "both"), default="both")
    args = ap.parse_args()
    logs = short_logs(args.logs)
    res = measure(logs, args.repeat, ("sweep", "estimate") if args.command == "both" else (args.command,))
    print(f"{args.logs} logs of 1.8 s at 1 kHz, EKF-UK on motors 1-3, median of {args.repeat} runs each:")
    print("| command | --jobs 2 [s] | --scheduler local --jobs 2 [s] | Dask overhead |")
    print("| --- | ---: | ---: | ---: |")
    for command, r in res.items():
        m = r["median_s"]
        print(f"| cdpr {command} | {m['--jobs 2']:.2f} | {m['--scheduler local --jobs 2']:.2f} | "
              f"{100 * r['overhead']:+.1f} % |")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
