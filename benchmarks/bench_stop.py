"""How fast Ctrl-C or SIGTERM stops `cdpr estimate`, one log or a batch, on either engine (issue 13: "within a
second, on either engine"), with the machine as loaded as it is (or busier: ``--load N``).

    python benchmarks/bench_stop.py [--repeat 3] [--load 0] [--trace] [--json PATH]

Each row starts a real `cdpr estimate` on 60 s simulated logs (one log, or ``--jobs 2`` over four), waits
until it writes its outputs and 2 s more, sends the signal (to the process group, as a terminal does for
Ctrl-C) and times the exit; it also checks the exit code and that nothing is left in the output's parent.
``--load N`` runs N busy-looping processes meanwhile (the CI or a shared workstation); the machine's load
average is printed with the numbers. ``--trace`` prints, for the slowest repeat of each row, every thread's
stack every 0.1 s from the signal to the exit (faulthandler): where a slow stop spends its time.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# installed with --trace (PYTHONPATH): the first SIGINT/SIGTERM starts faulthandler's periodic dumps of every
# thread's stack to $CDPR_BENCH_TRACE, then runs cdpr's own handling
_SITE = '''
import faulthandler, os, signal
_path = os.environ.get("CDPR_BENCH_TRACE")
if _path:
    _fh = open(_path, "w")
    _orig = signal.signal
    def _wrap(handler):
        def h(signum, frame):
            faulthandler.dump_traceback_later(0.1, repeat=True, file=_fh)
            if callable(handler):
                return handler(signum, frame)
            raise KeyboardInterrupt
        return h
    def _signal(signum, handler):
        if signum in (signal.SIGINT, signal.SIGTERM) and callable(handler):
            handler = _wrap(handler)
        return _orig(signum, handler)
    signal.signal = _signal
    _orig(signal.SIGINT, _wrap(signal.default_int_handler))
'''


def _busy() -> None:
    while True:
        pass


def stop_once(logs: list[Path], out: Path, engine: str, sig: int, jobs: int, trace: Path | None) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(trace.parent) if trace else None,
                                                                      str(ROOT), os.environ.get("PYTHONPATH")]))}
    if trace:
        env["CDPR_BENCH_TRACE"] = str(trace)
    cmd = [sys.executable, "-m", "cdpr_cli", "estimate", *map(str, logs), "--engine", engine, "--jobs", str(jobs),
           "--no-figures", "-o", str(out), "-q"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
                            start_new_session=True)
    watch = out.parent if len(logs) == 1 else out
    deadline = time.monotonic() + 300
    while not (watch.exists() and any(p.name.endswith(".tmp") for p in watch.iterdir())):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            return {"exit": proc.returncode, "stop_s": None, "left": [], "stderr": proc.communicate()[1][-300:]}
        time.sleep(0.02)
    time.sleep(2.0)
    t = time.perf_counter()
    os.killpg(proc.pid, sig)
    _, err = proc.communicate()
    stop = time.perf_counter() - t
    left = sorted(p.name for p in out.parent.iterdir())
    return {"exit": proc.returncode, "stop_s": stop, "stderr": err.strip(), "left": left}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--load", type=int, default=0, help="busy-looping processes meanwhile")
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import multiprocessing as mp

    hogs = [mp.Process(target=_busy, daemon=True) for _ in range(args.load)]
    for h in hogs:
        h.start()
    doc: dict = {"load": args.load, "rows": {}}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            site = d / "site"
            site.mkdir()
            (site / "sitecustomize.py").write_text(_SITE)
            (d / "logs").mkdir()
            logs = [d / "logs" / f"long{k}.mcap" for k in range(4)]  # one 60 s log under four names
            subprocess.run([sys.executable, "-m", "cdpr_cli", "simulate", "--trajectory", "line", "--duration", "60",
                            "-o", str(logs[0]), "-q"], check=True, cwd=ROOT)
            for p in logs[1:]:
                os.link(logs[0], p)
            print(f"load average before: {open('/proc/loadavg').read().split()[:3]}, {args.load} busy processes")
            for batch in (False, True):
                for engine in ("compiled", "numpy"):
                    for sig in (signal.SIGINT, signal.SIGTERM):
                        name = f"{'batch --jobs 2' if batch else 'one log':14} {engine:8} {sig.name}"
                        runs, traces = [], []
                        for r in range(args.repeat):
                            work = d / f"w{len(doc['rows'])}-{r}"
                            work.mkdir()
                            trace = site / f"trace-{len(doc['rows'])}-{r}.txt" if args.trace else None
                            res = stop_once(logs if batch else logs[:1], work / "out", engine, sig, 2 if batch else 1,
                                            trace)
                            runs.append(res)
                            traces.append(trace)
                        times = [x["stop_s"] for x in runs if x["stop_s"] is not None]
                        doc["rows"][name] = {"runs": runs, "median_s": statistics.median(times) if times else None,
                                             "max_s": max(times) if times else None,
                                             "loadavg": open("/proc/loadavg").read().split()[:3]}
                        codes = sorted({x["exit"] for x in runs})
                        lefts = [x["left"] for x in runs if x["left"]]
                        print(f"{name}  stop median {doc['rows'][name]['median_s'] or 0:.2f} s, max "
                              f"{doc['rows'][name]['max_s'] or 0:.2f} s  exit {codes}  left {lefts or 'nothing'}  "
                              f"load {doc['rows'][name]['loadavg'][0]}", flush=True)
                        if args.trace and times:
                            slow = max(range(len(runs)), key=lambda i: runs[i]["stop_s"] or 0)
                            if traces[slow] is not None and traces[slow].exists():
                                print(traces[slow].read_text()[:6000])
    finally:
        for h in hogs:
            h.terminate()
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
