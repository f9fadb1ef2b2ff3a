"""Task functions for the engine tests: importable by worker processes (the tests directory is on their path)."""

from __future__ import annotations

import os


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
