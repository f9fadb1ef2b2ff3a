"""`cdpr estimate` refuses nonsensical numeric options in one line, and writes logs with negative times."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.log import Log

LINE = Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.mcap"


@pytest.mark.parametrize(("args", "message"), [
    (["--omega", "nan"], "--omega: omega = nan must be a finite number of 0 or more"),
    (["--xi", "-1"], "--xi: xi = -1 must be a finite number of 0 or more"),
    (["--alpha", "-1"], "--alpha: alpha = -1 must be a finite number above 0"),
    (["--alpha", "0"], "--alpha: alpha = 0 must be a finite number above 0"),
    (["--filter", "ekf-uk", "--chi", "nan"], "--chi: chi = nan must be a finite number of 0 or more"),
    (["--filter", "ekf-ukp", "--phi", "inf"], "--phi: phi = inf must be a finite number of 0 or more"),
    (["--initial", "nan,0,0"], "--initial: must be finite x,y,z in metres"),
    (["--fk-cutoff", "0"], "--fk-cutoff: must be a positive frequency in Hz, got 0"),
    (["--fk-cutoff", "nan"], "--fk-cutoff: must be a positive frequency in Hz, got nan"),
])
def test_bad_numbers_are_one_line_errors(tmp_path, args, message):
    res = CliRunner().invoke(cli, ["estimate", str(LINE), *args, "-o", str(tmp_path / "out")])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cdpr: error: {message}")
    assert not (tmp_path / "out").exists()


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
