"""Short simulated rigid-platform logs and estimates the rigid tests share (not a test module)."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
PLANAR = ROBOTS / "planar4.toml"


def planar_line(tmp: Path, cut: slice, name: str = "planar.mcap") -> Path:
    """The planar robot's turning line at 200 Hz without friction, ``cut`` of its samples written to ``tmp/name``."""
    full = tmp / "full.mcap"
    simulate(SimulateConfig(output=str(full), trajectory="line", robot=str(PLANAR), rate=200.0, friction=False))
    out = tmp / name
    write_log(read_log(full).slice(cut), out)
    return out


def estimate_metrics(log: Path, robot: Path, out: Path, *options: str) -> dict:
    """`cdpr estimate LOG --robot ROBOT OPTIONS --no-figures -o OUT` (which must succeed) and its metrics.json."""
    res = CliRunner().invoke(cli, ["estimate", str(log), "--robot", str(robot), *options, "--no-figures",
                                   "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return json.loads((out / "metrics.json").read_text())
