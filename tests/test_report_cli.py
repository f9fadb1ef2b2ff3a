"""`cdpr report` as a command: bad run directories, schema failures, warnings, output files, labels."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.errors import InputError

DATA = Path(__file__).resolve().parent / "data" / "report"
RUNS = ("ekf_p", "ekf_uk_dm_open")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture()
def runs(tmp_path: Path) -> Path:
    """A writable copy of the two golden run directories."""
    for name in RUNS:
        shutil.copytree(DATA / name, tmp_path / name)
    return tmp_path


def _invoke(cwd: Path, monkeypatch, *args: str):
    monkeypatch.chdir(cwd)
    return CliRunner().invoke(cli, ["report", *args])


def _edit_metrics(path: Path, change) -> None:
    doc = json.loads(path.read_text(encoding="utf-8"))
    change(doc)
    path.write_text(json.dumps(doc), encoding="utf-8")


def _one_error_line(res, *fragments: str) -> str:
    assert res.exit_code == 2, res.output
    assert res.stdout == ""
    lines = res.stderr.splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("cdpr: error: ")
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


def test_directory_without_metrics_is_rejected(runs, monkeypatch):
    (runs / "empty").mkdir()
    _one_error_line(_invoke(runs, monkeypatch, "ekf_p", "empty"), "empty: ", "no metrics.json")
    _one_error_line(_invoke(runs, monkeypatch, "missing_dir"), "missing_dir: no such directory")
    (runs / "afile").write_text("x", encoding="utf-8")
    _one_error_line(_invoke(runs, monkeypatch, "afile"), "afile: not a directory")


@pytest.mark.parametrize(("change", "where"), [
    (lambda d: d["position_error"]["rms"].__setitem__("y", "small"), "position_error.rms.y: 'small' is not"),
    (lambda d: d.pop("timing"), "'timing' is missing"),
    (lambda d: d.__setitem__("format", "cdpr.metrics/0"), "format: 'cdpr.metrics/1' was expected"),
    (lambda d: d.__setitem__("sensors", [0]), "sensors[0]: 0 is less than the minimum of 1"),
])
def test_schema_failure_names_the_file_and_the_json_path(runs, monkeypatch, change, where):
    _edit_metrics(runs / "ekf_uk_dm_open" / "metrics.json", change)
    line = _one_error_line(_invoke(runs, monkeypatch, *RUNS), where)
    assert line.startswith("cdpr: error: ekf_uk_dm_open/metrics.json: ")


def test_invalid_json_names_the_line(runs, monkeypatch):
    (runs / "ekf_p" / "metrics.json").write_text('{"format":\n  "cdpr.metrics/1",\n  oops}\n', encoding="utf-8")
    _one_error_line(_invoke(runs, monkeypatch, *RUNS), "ekf_p/metrics.json: line 3: not valid JSON")


def test_different_logs_warn_once_and_label_the_document(runs, monkeypatch):
    _edit_metrics(runs / "ekf_uk_dm_open" / "metrics.json", lambda d: d.__setitem__("log", "other.mcap"))
    res = _invoke(runs, monkeypatch, *RUNS)
    assert res.exit_code == 0, res.output
    warn = res.stderr.splitlines()
    assert len(warn) == 1 and warn[0].startswith("cdpr: warning: runs use different logs")
    assert "sim.mcap" in warn[0] and "other.mcap" in warn[0]
    assert "Comparison: 2 runs on different logs" in res.stdout
    assert json.loads(_invoke(runs, monkeypatch, *RUNS, "--format", "json").stdout)["different_logs"] is True
    quiet = _invoke(runs, monkeypatch, *RUNS, "--quiet")
    assert quiet.exit_code == 0 and quiet.stderr == "" and "different logs" in quiet.stdout


def test_same_log_is_not_a_warning(runs, monkeypatch):
    _edit_metrics(runs / "ekf_uk_dm_open" / "metrics.json", lambda d: d.__setitem__("log", "./sim.mcap"))
    res = _invoke(runs, monkeypatch, *RUNS)
    assert res.exit_code == 0 and res.stderr == ""
    assert "Comparison: 2 runs on one log: sim.mcap." in res.stdout


def test_output_file_and_figures(runs, monkeypatch):
    res = _invoke(runs, monkeypatch, *RUNS, "-o", "report.md", "--figures", "figs")
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[0] == "wrote report.md (6 tables, 2 runs)"
    text = (runs / "report.md").read_text(encoding="utf-8")
    assert text == (DATA / "expected" / "two_runs.md").read_text(encoding="utf-8")
    names = sorted(p.name for p in (runs / "figs").iterdir())
    assert names == ["errors_position.png", "errors_velocity.png", "rms.png", "timing.png"]
    for n in names:
        data = (runs / "figs" / n).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000
    assert not [p for p in runs.iterdir() if p.name.startswith(".")]  # no temp files left behind
    quiet = _invoke(runs, monkeypatch, *RUNS, "-o", "report.md", "-q")
    assert quiet.exit_code == 0 and quiet.stdout == "" and quiet.stderr == ""


def test_failure_writes_nothing(runs, monkeypatch):
    """A bad run among good ones: no output file and no figures directory."""
    (runs / "empty").mkdir()
    res = _invoke(runs, monkeypatch, *RUNS, "empty", "-o", "report.md", "--figures", "figs")
    assert res.exit_code == 2
    assert not (runs / "report.md").exists() and not (runs / "figs").exists()
    (runs / "ekf_p" / "estimate.csv").unlink()  # figures need the table: refused before writing
    res = _invoke(runs, monkeypatch, *RUNS, "-o", "report.md", "--figures", "figs")
    _one_error_line(res, "ekf_p/estimate.csv: no estimate.csv")
    assert not (runs / "report.md").exists() and not (runs / "figs").exists()
    _one_error_line(_invoke(runs, monkeypatch, *RUNS, "-o", "nodir/report.md"), "nodir: -o: directory does not exist")


def test_labels_override_and_add_runs(runs, monkeypatch):
    res = _invoke(runs, monkeypatch, "ekf_p", "--label", "nominal=ekf_p", "--label", "ΔM-UK=ekf_uk_dm_open/",
                  "--format", "csv")
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[0] == "table,metric,axis,nominal,ΔM-UK"
    _one_error_line(_invoke(runs, monkeypatch, "ekf_p", "--label", "nominal"), "--label: expected NAME=RUN_DIR")
    _one_error_line(_invoke(runs, monkeypatch, *RUNS, "--label", "A=ekf_p", "--label", "A=ekf_uk_dm_open"),
                    "label 'A' is given to two runs")


def test_no_runs_and_bad_format(runs, monkeypatch):
    _one_error_line(_invoke(runs, monkeypatch), "no run to report")
    res = _invoke(runs, monkeypatch, *RUNS, "--format", "xlsx")
    assert res.exit_code == 2 and res.stdout == ""


def test_a_run_with_estimate_parquet_reports_as_its_csv(runs, monkeypatch):
    """`cdpr estimate` writes estimate.parquet instead of the CSV for a long log (`--format auto`) or when asked:
    `cdpr report --figures` reads it, with the same tables and figure data."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from cdpr_cli.report.runs import load_estimate_table, table_file

    csv = load_estimate_table(runs / "ekf_p" / "estimate.csv")
    res = _invoke(runs, monkeypatch, *RUNS, "-o", "csv.md", "--figures", "figs_csv")
    assert res.exit_code == 0, res.output
    pq.write_table(pa.table(csv), runs / "ekf_p" / "estimate.parquet")
    (runs / "ekf_p" / "estimate.csv").unlink()
    assert table_file(runs / "ekf_p").name == "estimate.parquet"
    got = load_estimate_table(runs / "ekf_p" / "estimate.parquet")
    assert list(got) == list(csv)
    for name in csv:
        np.testing.assert_array_equal(got[name], csv[name], err_msg=name)
    res = _invoke(runs, monkeypatch, *RUNS, "-o", "pq.md", "--figures", "figs_pq")
    assert res.exit_code == 0, res.output
    assert (runs / "pq.md").read_text() == (runs / "csv.md").read_text()
    assert sorted(p.name for p in (runs / "figs_pq").iterdir()) == sorted(p.name for p in (runs / "figs_csv").iterdir())
    with pytest.raises(InputError, match="estimate.parquet: column 'nope' is missing"):
        load_estimate_table(runs / "ekf_p" / "estimate.parquet", ["t", "nope"])
