"""Task functions for the engine tests: importable by worker processes (the tests directory is on their path)."""

from __future__ import annotations

import os

import numpy as np
import pytest


def double_or_crash(x: int) -> int:
    """``2 x``; for a negative ``x`` the worker process dies on the spot, as a segfault or the OOM killer would."""
    if x < 0:
        os._exit(3)
    return 2 * x


def make_logs(directory, n: int = 3) -> list:
    """``n`` short simulated logs (line trajectory, 1 kHz, 2.0–2.4 s, different seeds) in ``directory``."""
    from pathlib import Path

    from click.testing import CliRunner

    from cdpr_cli.cli import cli

    out = []
    for k in range(n):
        path = Path(directory) / f"log{k + 1}.mcap"
        res = CliRunner().invoke(cli, ["simulate", "--trajectory", "line", "--duration", f"{1.0 + 0.2 * k:g}",
                                       "--seed", str(k + 1), "-q", "-o", str(path)])
        assert res.exit_code == 0, res.output
        out.append(path)
    return out


METRIC_KEYS = [("position_error", "pos"), ("velocity_error", "vel")]


def assert_row_equals_metrics(row, m: dict) -> None:  # noqa: ANN001 - a pandas row
    """Every error statistic of the row is the single run's, to the last bit (same parts, same sums)."""
    for block, name in METRIC_KEYS:
        for stat in ("rms", "max"):
            for a in "xyz":
                assert row[f"{name}_{stat}_{a}"] == m[block][stat][a], (name, stat, a)
        assert row[f"{name}_rms"] == pytest.approx(np.sqrt(sum(m[block]["rms"][a] ** 2 for a in "xyz")),
                                                   rel=1e-15)
    assert row["nis_mean"] == m["nis_mean"]
    assert row["constraint_max"] == m["constraint_violation"]["max"]


def worker_pid(i: int) -> int:
    """The process that ran the task (the engine-session test: the same workers from round to round)."""
    return os.getpid()
