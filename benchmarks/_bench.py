"""What the benchmark scripts share: best-of-N timing and printing a result (plus its JSON when asked)."""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path


def best_of(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    """The shortest wall time (s) of ``repeat`` calls of ``fn``, and what its last call returned."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def publish(res: dict, text: str, json_path: str | Path | None) -> None:
    """Print ``text`` (the table) and, with ``json_path``, write ``res`` there as JSON."""
    print(text)
    if json_path:
        Path(json_path).write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")


def measure(cmd: list[str]) -> dict:
    """Run ``cmd`` and return its wall time, CPU time and peak RSS — its own, from ``os.wait4`` (a
    ``getrusage(RUSAGE_CHILDREN)`` peak is the maximum over every child this process ever had)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code:
        raise SystemExit(f"exit {code}: {' '.join(cmd)}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_rss_mb": usage.ru_maxrss / 1024}
