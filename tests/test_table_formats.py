"""estimate.csv and estimate.parquet hold the same numbers bit for bit (NaN as an empty cell / a null), and the
CSV's comment lines are the Parquet file's metadata; an unknown format is a one-line error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest.csv_text import exact_float_kw
from cdpr_cli.jobs.estimate import EstimateConfig, run_to_dir

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def test_parquet_holds_the_csv_numbers(tmp_path):
    cfg = EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), sensors=(1, 2, 3))
    run_to_dir(cfg, tmp_path / "csv", figures=False)
    run_to_dir(cfg, tmp_path / "pq", figures=False, table_format="parquet")
    assert not (tmp_path / "pq" / "estimate.csv").exists() and not (tmp_path / "csv" / "estimate.parquet").exists()
    csv = pd.read_csv(tmp_path / "csv" / "estimate.csv", comment="#", **exact_float_kw())
    pf = pq.read_table(tmp_path / "pq" / "estimate.parquet")
    assert pf.column_names == list(csv.columns) and pf.num_rows == len(csv) == 3001
    for name in csv.columns:
        a, b = csv[name].to_numpy(dtype=float), pf.column(name).to_numpy(zero_copy_only=False)
        np.testing.assert_array_equal(a, b, err_msg=name)  # NaN (empty cell, null) in the same places
    assert np.isnan(csv["nis"]).any()  # the first sample has no correction: the NaN path is exercised
    meta = {k.decode(): json.loads(v) for k, v in pf.schema.metadata.items() if k.startswith(b"cdpr.")}
    comments = [ln[2:].split(": ", 1) for ln in (tmp_path / "csv" / "estimate.csv").read_text().splitlines()
                if ln.startswith("# ")]
    assert meta == {f"cdpr.{k}": json.loads(v) for k, v in comments}
    m_csv = json.loads((tmp_path / "csv" / "metrics.json").read_text())
    m_pq = json.loads((tmp_path / "pq" / "metrics.json").read_text())
    m_csv.pop("timing"), m_pq.pop("timing")
    assert m_csv == m_pq


def test_cli_format_option(tmp_path):
    res = CliRunner().invoke(cli, ["estimate", str(SAMPLES / "line_encoder.mcap"), "--sensors", "1,2,3", "-q",
                                   "--no-figures", "--format", "parquet", "-o", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["estimate.layout.json", "estimate.mcap",
                                                                     "estimate.parquet", "metrics.json"]
    res = CliRunner().invoke(cli, ["estimate", str(SAMPLES / "line_encoder.mcap"), "--format", "xlsx",
                                   "-o", str(tmp_path / "bad")])
    assert res.exit_code == 2 and "xlsx" in res.output


def test_unknown_table_format_is_a_config_error(tmp_path):
    cfg = EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), sensors=(1, 2, 3))
    with pytest.raises(ConfigError, match="unknown table format 'xlsx'"):
        run_to_dir(cfg, tmp_path / "x", figures=False, table_format="xlsx")
    assert not (tmp_path / "x").exists()


def test_auto_writes_the_csv_for_a_short_log_and_parquet_for_a_long_one(tmp_path, monkeypatch):
    """``--format auto`` (the default): estimate.csv below estimate.LONG_LOG samples, estimate.parquet from
    there on; the summary line names the file written."""
    from cdpr_cli.jobs import estimate

    args = ["estimate", str(SAMPLES / "line_encoder.mcap"), "--sensors", "1,2,3", "--no-figures"]
    res = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "short")])
    assert res.exit_code == 0, res.output
    assert "wrote " in res.stdout and "(estimate.csv, estimate.mcap" in res.stdout
    assert (tmp_path / "short" / "estimate.csv").is_file()
    monkeypatch.setattr(estimate, "LONG_LOG", 3001)  # the sample log's length: long from here on
    res = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "long")])
    assert res.exit_code == 0, res.output
    assert "(estimate.parquet, estimate.mcap" in res.stdout
    assert sorted(p.name for p in (tmp_path / "long").iterdir()) == ["estimate.layout.json", "estimate.mcap",
                                                                      "estimate.parquet", "metrics.json"]
    assert estimate.table_format_for("auto", 3000) == "csv" and estimate.table_format_for("csv", 10**9) == "csv"
