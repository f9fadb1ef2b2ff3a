"""Where the filter thread of `cdpr estimate` spends its wall time, this checkout beside an earlier commit.

    python benchmarks/bench_stream.py [--log PATH] [--rounds 2] [--base REV] [--json PATH] [-- OPTIONS...]

``cdpr estimate`` (default: the batched MCAP hour of ``long_log.py``, ``--filter ekf-p --sensors 1,2,3,4
--format parquet --no-figures``) runs in a fresh process for each variant, the two alternating ``--rounds``
times, with the compiled call and the part queue timed from outside. For the filter thread (the critical
path: the writers wait for it) it prints its wall time split by the kernel's scheduler statistics
(``/proc/thread-self/schedstat``, Linux) into CPU time, run-queue wait (runnable, no free core: other
threads or processes) and asleep (waiting for the GIL or for room in the queue), the part of that spent
waiting on the full queue, the kernel's CPU µs a step and the Python between two compiled calls.
Only the asleep share is the filter thread's own doing; the run-queue wait and the CPU µs a step grow
with the machine's load, so compare the variants within one run. The earlier commit (``--base``,
default ``main``) is extracted into ``$TMPDIR/cdpr-bench-stream-<sha>`` once; its kernels compile there
in its first round, so take ``--rounds`` ≥ 2 (the best round is kept).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import publish  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HOUR = ROOT / "benchmarks" / ".cache" / "circle_1h_1000hz_batched.mcap"
OPTIONS = ["--filter", "ekf-p", "--sensors", "1,2,3,4", "--format", "parquet", "--no-figures"]

_WORKER = r"""
import atexit, json, queue, shutil, sys, tempfile, threading, time
root = sys.argv[1]
sys.path.insert(0, root)
import cdpr_cli
assert cdpr_cli.__file__.startswith(root), cdpr_cli.__file__
from cdpr_cli.core.estimators import _ekf_fast_kernels as K
from cdpr_cli.jobs import stream

def sched():
    v = [int(x) for x in open("/proc/thread-self/schedstat").read().split()]
    return v[0] * 1e-9, v[1] * 1e-9

ev = {"calls": [], "put": 0.0, "get": 0.0}
run_chunk = K.run_chunk
def timed_chunk(*a):
    w0, c0 = time.perf_counter(), time.thread_time()
    r = run_chunk(*a)
    ev["calls"].append((w0, time.perf_counter(), c0, time.thread_time(), a[1] - a[0]))
    return r
K.run_chunk = timed_chunk

class Timed(queue.Queue):
    def put(self, item, block=True, timeout=None):
        t = time.perf_counter()
        try:
            return super().put(item, block, timeout)
        finally:
            ev["put"] += time.perf_counter() - t
    def get(self, block=True, timeout=None):
        t = time.perf_counter()
        try:
            return super().get(block, timeout)
        finally:
            ev["get"] += time.perf_counter() - t
class _Q:
    Queue, Full = Timed, queue.Full
stream.queue = _Q

parts = stream.parts
def watched(*a, **k):
    c0, r0 = sched(); w0 = time.perf_counter()
    yield from parts(*a, **k)
    c1, r1 = sched(); w = time.perf_counter() - w0
    ev["filter"] = {"wall": w, "cpu": c1 - c0, "runqueue": r1 - r0, "asleep": w - (c1 - c0) - (r1 - r0)}
stream.parts = watched

from cdpr_cli.cli import main
tmp = tempfile.mkdtemp()
t0, c0 = time.perf_counter(), time.process_time()


def report():  # run by the exit functions cdpr's main runs before it ends the process (os._exit)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    shutil.rmtree(tmp, ignore_errors=True)
    calls = ev["calls"]
    steps = sum(c[4] for c in calls)
    between = [(calls[i + 1][0] - calls[i][1], calls[i + 1][2] - calls[i][3]) for i in range(len(calls) - 1)]
    print(json.dumps({"wall": wall, "cpu": cpu, **{f"filter_{k}": v for k, v in ev["filter"].items()},
                      "queue_full": ev["put"], "writers_waiting": ev["get"], "parts": len(calls),
                      "kernel_us": sum(c[3] - c[2] for c in calls) / steps * 1e6,
                      "between_wall": sum(b[0] for b in between), "between_cpu": sum(b[1] for b in between)}),
          flush=True)


atexit.register(report)
main(["estimate", sys.argv[2], *sys.argv[3:], "-o", tmp + "/out", "-q"])
"""


def _extract(rev: str) -> Path:
    """``cdpr_cli/`` and ``schemas/`` of commit ``rev`` in a temporary folder (kept: its compiled kernels too)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", rev], capture_output=True, text=True,
                         check=True).stdout.strip()
    where = Path(tempfile.gettempdir()) / f"cdpr-bench-stream-{sha[:12]}"
    if not (where / "cdpr_cli").exists():
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", sha, "cdpr_cli", "schemas"], capture_output=True,
                             check=True).stdout
        with tarfile.open(fileobj=BytesIO(tar)) as tf:
            if hasattr(tarfile, "data_filter"):
                tf.extractall(where, filter="data")
            else:
                tf.extractall(where)  # noqa: S202 - our own repository's archive
    return where


def _once(code: Path, log: Path, options: list[str]) -> dict:
    out = subprocess.run([sys.executable, "-c", _WORKER, str(code), str(log), *options], capture_output=True,
                         text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def run(log: Path, rounds: int, base: str, options: list[str]) -> dict:
    variants = {"base": _extract(base), "this": ROOT}
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    load0 = os.getloadavg()
    for _ in range(rounds):
        for v, code in variants.items():
            runs[v].append(_once(code, log, options))
    best = {v: min(r, key=lambda x: x["wall"]) for v, r in runs.items()}
    return {"log": str(log), "options": options, "base": base, "rounds": rounds, "runs": runs, "best": best,
            "load_before": load0, "load_after": os.getloadavg()}


ROWS = (("wall", "run wall, s"), ("cpu", "run CPU, s"), ("filter_wall", "filter thread wall, s"),
        ("filter_cpu", "  CPU, s"), ("filter_runqueue", "  run-queue wait, s"), ("filter_asleep", "  asleep, s"),
        ("queue_full", "    of which on a full queue, s"), ("between_wall", "  between two compiled calls, s"),
        ("kernel_us", "kernel CPU a step, µs"), ("writers_waiting", "writers waiting for a part, s"))


def report(res: dict) -> str:
    b, t = res["best"]["base"], res["best"]["this"]
    lines = [f"cdpr estimate {Path(res['log']).name} {' '.join(res['options'])}: {res['base']} (base) vs this "
             f"checkout, the best wall of {res['rounds']} alternating rounds; load {res['load_before'][0]:.1f} -> "
             f"{res['load_after'][0]:.1f}", f"  {'':36}{'base':>9}{'this':>9}{'ratio':>8}"]
    for key, label in ROWS:
        lines.append(f"  {label:36}{b[key]:9.2f}{t[key]:9.2f}{b[key] / t[key] if t[key] else float('nan'):8.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default=str(HOUR))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--base", default="main", help="the commit to compare with (default: main)")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("options", nargs="*", help="cdpr estimate's options (after --)")
    args = ap.parse_args(argv)
    res = run(Path(args.log), args.rounds, args.base, args.options or OPTIONS)
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
