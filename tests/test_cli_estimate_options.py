"""Every command refuses nonsensical numeric options in one line; `cdpr estimate` writes logs with negative
times."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from cdpr_cli.cli import all_commands, cli
from cdpr_cli.cli._options import Bounded
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.log import Log

LINE = Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.mcap"


@pytest.mark.parametrize(("args", "message"), [
    (["--omega", "nan"], "Invalid value for '--omega': must be a number from 0 to 1e+12, got nan"),
    (["--xi", "-1"], "Invalid value for '--xi': must be a number from 0 to 1e+12, got -1"),
    (["--alpha", "-1"], "Invalid value for '--alpha': must be a number above 0 and at most 1e+12, got -1"),
    (["--alpha", "0"], "Invalid value for '--alpha': must be a number above 0 and at most 1e+12, got 0"),
    (["--filter", "ekf-uk", "--chi", "nan"], "Invalid value for '--chi': must be a number from 0 to 1e+12, got nan"),
    (["--filter", "ekf-ukp", "--phi", "inf"], "Invalid value for '--phi': must be a number from 0 to 1e+12, got inf"),
    (["--initial", "nan,0,0"], "--initial: must be finite x,y,z in metres"),
    (["--fk-cutoff", "0"], "Invalid value for '--fk-cutoff': must be a number from 0.01 to 100000, got 0"),
    (["--fk-cutoff", "nan"], "Invalid value for '--fk-cutoff': must be a number from 0.01 to 100000, got nan"),
    (["--mass-scale", "1e-300"], "Invalid value for '--mass-scale': must be a number from 0.01 to 100, got 1e-300"),
    (["--gap-factor", "1e300"], "Invalid value for '--gap-factor': must be a number above 1 and at most 1e+06, got "
                                "1e+300"),
])
def test_bad_numbers_are_one_line_errors(tmp_path, args, message):
    res = CliRunner().invoke(cli, ["estimate", str(LINE), *args, "-o", str(tmp_path / "out")])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cdpr: error: {message}"), lines
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("name", "value"), [("alpha", "-1.0"), ("xi", "nan"), ("omega", "1e300")])
def test_a_tuning_files_gains_are_checked_too(tmp_path, name, value):
    """The command line's bounds hold for a tuning file's penalty gains, where no click option sees them."""
    text = (Path(__file__).resolve().parents[1] / "cdpr_cli" / "tunings" / "paper.toml").read_text()
    tuning = tmp_path / "t.toml"
    tuning.write_text(re.sub(rf"(?m)^{name} = .*$", f"{name} = {value}", text))
    res = CliRunner().invoke(cli, ["estimate", str(LINE), "--tuning", str(tuning), "-o", str(tmp_path / "out"), "-q"])
    assert res.exit_code == 2, res.output
    assert len(res.stderr.splitlines()) == 1, res.stderr
    where = rf"cdpr: error: (tuning paper|{re.escape(str(tuning))}): (penalty\.)?{name}"
    assert re.match(where, res.stderr), res.stderr
    assert not (tmp_path / "out").exists()


def _numeric_options():
    """(command, flag, click type) of every numeric option of every command."""
    for name, cmd in sorted(all_commands().items()):
        for p in cmd.params:
            if isinstance(p, click.Option) and isinstance(p.type, click.types.FloatParamType | click.types.IntParamType
                                                           | Bounded):
                yield name, p.opts[-1] if p.opts[-1].startswith("--") else p.opts[0], p.type


ABSURD = ["nan", "inf", "-inf", "1e300", "-1e300"]
_FIRST = {"estimate": [str(LINE)], "fk-band": [str(LINE)], "tune": [str(LINE)], "calibrate": [str(LINE)],
          "inspect": [str(LINE)], "sweep": ["SPEC"], "report": [str(LINE.parent)], "simulate": [],
          "reproduce-paper": ["--fresh"]}


@pytest.mark.parametrize(("command", "flag"), [(c, f) for c, f, _ in _numeric_options()])
def test_every_numeric_option_of_every_command_refuses_absurd_values_before_any_work(command, flag, tmp_path):
    """nan, ±inf and ±1e300 (as a whole number for an integer option) in any numeric option of any command:
    exit 2 with one line naming the option, nothing written. The float options are refused as they are parsed,
    with their range; simulate's by its checks before it simulates."""
    kind = next(t for c, f, t in _numeric_options() if (c, f) == (command, flag))
    values = ABSURD if not isinstance(kind, click.types.IntParamType) else ["1" + "0" * 300, "-1" + "0" * 300]
    out = tmp_path / "out"
    ext = {"simulate": ".mcap", "tune": ".toml", "calibrate": ".toml", "fk-band": ".json"}.get(command, "")
    for value in values:
        first = [a if a != "SPEC" else str(_spec(tmp_path)) for a in _FIRST[command]]
        extra = ["--reference", str(_spec(tmp_path))] if flag in ("--t-offset", "--sync-window", "--t-max-diff",
                                                                  "--delta") else []
        output = [] if command in ("inspect", "report") else ["-o", f"{out}{ext}", "-q"]
        res = CliRunner().invoke(cli, [command, *first, *extra, flag, value, *output])
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1, (value, res.output, res.exception)
        assert flag in lines[0] or flag.lstrip("-") in lines[0], (value, lines)
        if isinstance(kind, Bounded):
            assert f"Invalid value for '{flag}': must be a number " in lines[0], lines
        assert not os.path.exists(f"{out}{ext}")


def _spec(d: Path) -> Path:
    spec = d / "spec.toml"
    spec.write_text(f'logs = ["{LINE.as_posix()}"]\n[grid]\nfilter = ["ekf-p"]\n')
    return spec


def test_every_float_option_of_the_estimate_commands_is_bounded():
    """Every float option declared in cdpr_cli.options has a range (a new one without is caught here)."""
    from cdpr_cli.options import OPTIONS

    assert [k for k, o in OPTIONS.items() if o.kind == "float" and o.maximum is None] == []


def test_negative_log_times_are_shifted_in_estimate_mcap(tmp_path):
    src = read_log(LINE)
    log = Log(t=src.t - 1.0, theta=src.theta, effort=src.effort, effort_kind=src.effort_kind, t0_ns=0)
    write_log(log, tmp_path / "neg.csv")  # a CSV may start before 0 and carry no epoch
    res = CliRunner().invoke(cli, ["estimate", str(tmp_path / "neg.csv"), "--sensors", "1,2,3", "--no-figures",
                                   "-q", "-o", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    with open(tmp_path / "out" / "estimate.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        meta = next(reader.iter_metadata()).metadata
        times = [m.log_time for _, _, m in reader.iter_messages()]
    assert meta["log_time_offset_ns"] == "1000000000"
    assert times[0] == 0 and times[-1] == 3_000_000_000
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert np.isfinite(m["position_error"]["rms"]["x"])
