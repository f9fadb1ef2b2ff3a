"""Ctrl-C and SIGTERM at every phase of a run: one line, exit 128 + the signal, nothing left behind.

Through a real process (signals and the entry point's handling are the subject), interrupted at a chosen phase
by cdpr's test hook (:func:`cdpr_cli.interrupts.phase`: ``CDPR_TEST_SIGNAL=SIGTERM@writing``), which sends the
signal when the run gets there and waits for it: no sleep, no race with the run's own pace, and the barrier
file proves the phase was reached. How fast it stops is measured by benchmarks/bench_bad_inputs.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from sweep_tasks import make_logs

ROOT = Path(__file__).resolve().parents[1]
CODES = {"SIGINT": 130, "SIGTERM": 143}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return make_logs(tmp_path_factory.mktemp("logs"), n=2)


def _terminal_sigint() -> None:
    """The child starts with SIGINT at its default, as a terminal's foreground job (pytest may run as a
    background job of a script, whose children inherit an ignored SIGINT, which cdpr keeps ignoring)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def cdpr(tmp_path: Path, *args, at: str | None = None, group: bool = False) -> subprocess.CompletedProcess:
    """Run cdpr in a session of its own; with ``at="SIGTERM@writing"`` the hook signals it at that phase."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for k in ("CDPR_DEBUG", "CDPR_MAIN_PID", "CDPR_TEST_SIGNAL", "CDPR_TEST_BARRIER"):
        env.pop(k, None)
    if at is not None:
        env["CDPR_TEST_SIGNAL"] = at + ("@group" if group else "")
        env["CDPR_TEST_BARRIER"] = str(tmp_path / "barrier")
    return subprocess.run([sys.executable, "-m", "cdpr_cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=300, start_new_session=True, preexec_fn=_terminal_sigint)


def leftovers(root: Path) -> list[Path]:
    """Temporary outputs (``.NAME.cdpr-HOST-PID-X.tmp``/``.old``) and attempt ledgers anywhere under ``root``."""
    return [p for p in root.rglob("*") if ".cdpr-" in p.name]


def assert_interrupted(res: subprocess.CompletedProcess, tmp_path: Path, name: str, line: str | None = None) -> None:
    assert (tmp_path / "barrier").exists(), res.stderr  # the phase was reached and the signal sent there
    assert res.returncode == CODES[name], res.stderr
    lines = [k for k in res.stderr.splitlines() if not k.startswith("cdpr: warning: ")]  # (a finished run's)
    assert len(lines) == 1, res.stderr
    if line is None:
        assert lines[0] == f"cdpr: interrupted ({name}); unfinished outputs were removed"
    else:
        assert lines[0].startswith(line), lines[0]
    assert res.stdout == ""
    assert leftovers(tmp_path) == []


ESTIMATE_PHASES = [("startup", "SIGINT"), ("startup", "SIGTERM"), ("reading", "SIGINT"), ("filtering", "SIGTERM"),
                   ("writing", "SIGINT"), ("writing", "SIGTERM"), ("teardown", "SIGINT"), ("teardown", "SIGTERM"),
                   ("exit", "SIGTERM")]


@pytest.mark.parametrize(("phase", "name"), ESTIMATE_PHASES)
def test_a_signal_at_any_phase_of_an_estimate_leaves_nothing(tmp_path, logs, phase, name):
    out = tmp_path / "out"
    res = cdpr(tmp_path, "estimate", logs[0], "--engine", "numpy", "--no-figures", "-o", out, "-q",
               at=f"{name}@{phase}")
    assert_interrupted(res, tmp_path, name)
    if phase in ("teardown", "exit"):  # after the run: its outputs are whole
        assert sorted(p.name for p in out.iterdir()) == ["estimate.csv", "estimate.layout.json", "estimate.mcap",
                                                         "metrics.json"]
    else:
        assert not out.exists()


def test_ctrl_c_stops_a_batch_with_one_line_and_leaves_nothing(tmp_path, logs):
    """`--jobs 2` over three logs, Ctrl-C (SIGINT to the process group, as a terminal sends it) while a worker
    writes: the running workers stop and clean up, the others never start; one line (no leaked-semaphore
    warning of multiprocessing's tracker after the fast exit), exit 130, no output directory, no temporary."""
    batch = tmp_path / "logs"
    batch.mkdir()
    for k in range(3):
        os.link(logs[k % 2], batch / f"log{k}.mcap")
    out = tmp_path / "out"
    res = cdpr(tmp_path, "estimate", *sorted(batch.iterdir()), "--jobs", "2", "--engine", "numpy", "--no-figures",
               "-o", out, "-q", at="SIGINT@writing", group=True)
    assert_interrupted(res, tmp_path, "SIGINT")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["barrier", "logs"]


def _spec(tmp_path: Path, logs) -> Path:
    spec = tmp_path / "spec.toml"
    names = ", ".join(f'"{p}"' for p in logs)
    spec.write_text(f'logs = [{names}]\nengine = "numpy"\n[grid]\nsensors = ["1,2,3,4", "1,2,3"]\n', encoding="utf-8")
    return spec


def test_ctrl_c_keeps_every_finished_cell_and_a_rerun_resumes(tmp_path, logs):
    spec = _spec(tmp_path, logs[:1])
    out = tmp_path / "sweep"
    res = cdpr(tmp_path, "sweep", spec, "-o", out, at="SIGINT@journal")  # as the first cell is recorded
    assert_interrupted(res, tmp_path, "SIGINT", f"cdpr: error: {out}: interrupted: 1 of 2 cells to run finished")
    assert len((out / "cells.jsonl").read_text().splitlines()) == 1
    assert len(pd.read_csv(out / "results.csv")) == 1
    res = cdpr(tmp_path, "sweep", spec, "-o", out)
    assert res.returncode == 0, res.stderr
    assert "2 cells (1 run, 1 already done), 0 failed" in res.stdout
    assert len(pd.read_parquet(out / "results.parquet")) == 2
    assert leftovers(tmp_path) == []


def test_sigterm_on_a_parallel_sweep_stops_its_workers_and_leaves_nothing(tmp_path, logs):
    """`sweep -j 2`, SIGTERM to cdpr while a worker reads its log: the pool is stopped (it once failed there
    with exit 70, an AttributeError of the stopped pool), exit 143, and the directory it made is gone."""
    spec = _spec(tmp_path, logs)
    res = cdpr(tmp_path, "sweep", spec, "-o", tmp_path / "sweep", "-j", "2", at="SIGTERM@reading")
    assert_interrupted(res, tmp_path, "SIGTERM", f"cdpr: error: {tmp_path / 'sweep'}: interrupted before a cell")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["barrier", "spec.toml"]


def test_a_signal_as_a_parallel_sweep_exits_is_still_its_line_and_code(tmp_path, logs):
    """SIGTERM once `sweep -j 2` is done, as the process exits: the interpreter's finalisation put the default
    handler back, and a signal there (seconds after a pool, on a loaded machine) killed cdpr with no line
    (-15); the exit steps now run under cdpr's handler, and the finished sweep stays whole."""
    spec = _spec(tmp_path, logs)
    out = tmp_path / "sweep"
    res = cdpr(tmp_path, "sweep", spec, "-o", out, "-j", "2", "-q", at="SIGTERM@exit")
    assert_interrupted(res, tmp_path, "SIGTERM")
    assert len(pd.read_parquet(out / "results.parquet")) == 4


@pytest.mark.parametrize("at", ["listing", "prepared"])
def test_a_signal_while_a_sweep_lists_its_cells_leaves_nothing(tmp_path, logs, at):
    """As it lists its cells, or once they are listed and the kernels built, before the first cell: the directory
    it made is gone (after the listing, it was left empty)."""
    spec = _spec(tmp_path, logs)
    res = cdpr(tmp_path, "sweep", spec, "-o", tmp_path / "sweep", at=f"SIGTERM@{at}")
    assert_interrupted(res, tmp_path, "SIGTERM", f"cdpr: error: {tmp_path / 'sweep'}: interrupted before a cell")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["barrier", "spec.toml"]


def test_ctrl_c_while_a_sweep_writes_its_table_still_writes_it_whole(tmp_path, logs):
    spec = _spec(tmp_path, logs[:1])
    out = tmp_path / "sweep"
    res = cdpr(tmp_path, "sweep", spec, "-o", out, at="SIGINT@results")
    assert_interrupted(res, tmp_path, "SIGINT", f"cdpr: error: {out}: interrupted: 2 of 2 cells to run finished")
    assert len(pd.read_parquet(out / "results.parquet")) == len(pd.read_csv(out / "results.csv")) == 2


# ------------------------------------------------------------------------- the handler's rules, in this process

@pytest.fixture
def handlers():
    """cdpr's handlers installed in this process for one test, then the old ones and a clean state back."""
    from cdpr_cli import interrupts

    state = dict(interrupts._state)
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    environ = os.environ.get("CDPR_MAIN_PID")
    # as a terminal starts it: a test run that is itself a background job of a script inherits SIGINT ignored,
    # which install() rightly keeps ignored (the children of the other tests get the same default)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupts.install()
    yield interrupts
    for s, h in old.items():
        signal.signal(s, h)
    interrupts._state.clear()
    interrupts._state.update(state)
    if environ is None:
        os.environ.pop("CDPR_MAIN_PID", None)


def test_a_signal_inside_a_critical_block_is_raised_as_it_ends(handlers):
    steps = []
    with pytest.raises(handlers.Terminated):
        with handlers.critical():
            os.kill(os.getpid(), signal.SIGTERM)  # (Python runs the handler before the next line)
            steps.append("after the signal")
        steps.append("after the block")
    assert steps == ["after the signal"]
    assert handlers.exit_code() == 143


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # (the swallowed interrupt)
def test_a_signal_swallowed_in_a_finaliser_still_ends_the_run_with_its_code(handlers):
    """Python prints "Exception ignored in ..." for an exception raised in ``__del__`` and carries on: the
    entry point then asks :func:`pending` and still exits 130 with the one line."""
    import gc

    class Finaliser:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)

    obj = Finaliser()
    del obj
    gc.collect()
    assert handlers.pending() == signal.SIGINT
    handlers.reported()
    assert handlers.pending() == 0 and handlers.exit_code() == 130


def test_a_foreign_handler_holds_its_signal_in_a_critical_block(handlers):
    """A batch worker's SIGTERM handler asks held(): a temporary output being made is known before it unwinds."""
    assert not handlers.held(signal.SIGTERM)
    with pytest.raises(handlers.Terminated):
        with handlers.critical():
            assert handlers.held(signal.SIGTERM)


def test_a_second_signal_lets_the_cleanup_finish(handlers):
    """Ctrl-C twice: the second comes while the first unwinds; the cleanup is not cut short (a third would end
    the process at once)."""
    steps = []
    with pytest.raises(KeyboardInterrupt):
        try:
            os.kill(os.getpid(), signal.SIGINT)
        finally:
            with handlers.critical():  # (a cleanup's own critical block does not raise it at its end either)
                os.kill(os.getpid(), signal.SIGTERM)
            steps.append("cleaned up")
    assert steps == ["cleaned up"]
