"""What the benchmark scripts share: best-of-N timing and printing a result (plus its JSON when asked)."""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile
import time
from collections.abc import Callable
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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


_PROBE = ("import json, os, subprocess, sys, time; t = time.perf_counter(); p = subprocess.Popen(sys.argv[1:]); "
          "_, st, u = os.wait4(p.pid, 0); print(json.dumps({'code': os.waitstatus_to_exitcode(st), "
          "'wall_s': time.perf_counter() - t, 'cpu_s': u.ru_utime + u.ru_stime, 'peak_rss_mb': u.ru_maxrss / 1024}))")


def measure(cmd: list[str], env: dict | None = None, cwd: Path | None = None) -> dict:
    """Run ``cmd`` (in ``env``, from ``cwd``); its wall time, CPU time and peak RSS, from ``os.wait4`` in a small
    probe python.

    ``getrusage(RUSAGE_CHILDREN)`` is the maximum over every child ever waited for, and Linux's ``ru_maxrss``
    of an exec'd child includes the high-water RSS of the process it was forked from: forked from this
    (possibly large) benchmark, a 14 MB command could report this process's size. The probe is ~10 MB.
    """
    out = subprocess.run([sys.executable, "-c", _PROBE, *cmd], stdout=subprocess.PIPE, text=True, check=True,
                         env=env, cwd=cwd).stdout
    res = json.loads(out.strip().splitlines()[-1])
    if res.pop("code"):
        raise SystemExit(f"failed: {' '.join(cmd)}")
    return res


def extract(rev: str, where: Path, paths: tuple[str, ...] = ("cdpr_cli", "schemas")) -> str:
    """``paths`` of commit ``rev`` (default ``cdpr_cli/`` and the ``schemas/`` it links to) into ``where``; the
    commit's hash. The benchmarks that time an earlier commit beside this checkout run that tree."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", rev], capture_output=True, text=True,
                         check=True).stdout.strip()
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", sha, *paths], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as tf:
        if hasattr(tarfile, "data_filter"):  # Python ≥ 3.10.12 / 3.11.4
            tf.extractall(where, filter="data")
        else:
            tf.extractall(where)  # noqa: S202 - our own repository's archive
    return sha
