"""Ctrl-C and SIGTERM mid-run: one line, exit 128 + the signal, and nothing left behind (issue 13).

Through a real process (signals and the entry point's handling are the subject). How fast it stops is
measured by benchmarks/bench_bad_inputs.py, not asserted here.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("sig", "code", "name"), [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGINT, 130, "SIGINT")])
def test_a_signal_mid_run_leaves_nothing(tmp_path, sig, code, name):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CDPR_DEBUG", None)
    cmd = [sys.executable, "-m", "cdpr_cli", "estimate", str(ROOT / "sample_logs" / "calibration.mcap"),
           "--engine", "numpy", "-o", str(tmp_path / "out"), "-q"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)  # (a session of its own: SIGINT not ignored as in a background job)
    deadline = time.monotonic() + 120
    while not any(p.name.endswith(".tmp") for p in tmp_path.iterdir()):  # the run is writing its outputs
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert err == f"cdpr: interrupted ({name}); unfinished outputs were removed\n"
    assert out == ""
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_stops_a_batch_with_one_line_and_leaves_nothing(tmp_path):
    """`--jobs 2` over four logs: Ctrl-C (SIGINT to the process group, as a terminal sends it) stops the running
    workers and never starts the others; one line (no leaked-semaphore warning of multiprocessing's tracker
    after the fast exit), exit 130, no output directory, no temporary left."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CDPR_DEBUG", None)
    logs = tmp_path / "logs"
    logs.mkdir()
    for k in range(4):
        os.link(ROOT / "sample_logs" / "calibration.mcap", logs / f"log{k}.mcap")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cdpr_cli", "estimate", *sorted(map(str, logs.iterdir())), "--jobs", "2",
           "--engine", "numpy", "--no-figures", "-o", str(out), "-q"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    deadline = time.monotonic() + 180
    while not (out.is_dir() and any(p.name.endswith(".tmp") for p in out.iterdir())):  # a worker is writing
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    stdout, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err == "cdpr: interrupted (SIGINT); unfinished outputs were removed\n"
    assert stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logs"]
