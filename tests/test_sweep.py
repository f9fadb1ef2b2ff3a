"""`cdpr sweep SPEC -o DIR`: a grid of logs × options into one resumable table, and `cdpr report DIR` on it."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from sweep_tasks import assert_row_equals_metrics, double_or_crash, make_logs

from cdpr_cli.cli import cli
from cdpr_cli.ingest.csv_text import exact_float_kw
from cdpr_cli.jobs.engine import MAX_CRASHES, Engine, ledger_dir, run_tasks


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return make_logs(tmp_path_factory.mktemp("logs"))


def write_spec(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def spec_text(logs, grid: str, extra: str = "") -> str:
    names = ", ".join(json.dumps(str(p)) for p in logs)
    return f"logs = [{names}]\n{extra}\n[grid]\n{grid}\n"


def error_line(res) -> str:
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2, res.output
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("body, key, what", [
    ('logs = ["{d}/log1.mcap"]\nnonesuch = 1\n', "nonesuch", "unknown option 'nonesuch'"),
    ('logs = ["{d}/log1.mcap"]\n[grid]\nfliter = ["ekf-p"]\n', "grid.fliter", "unknown option 'fliter'"),
    ('logs = ["{d}/log1.mcap"]\n[grid]\nfilter = []\n', "grid.filter", "the grid is empty"),
    ('logs = ["{d}/nothing*.mcap"]\n', "logs[1]", "no file matches"),
    ('logs = ["{d}/log1.mcap"]\n[grid]\nfilter = ["ekf-p", "ekf-x"]\n', "grid.filter[2]", "expected one of"),
    ('logs = ["{d}/log1.mcap"]\n[grid]\nalpha = [1e7, "big"]\n', "grid.alpha[2]", "finite number"),
    ('logs = ["{d}/log1.mcap"]\n[grid]\nmass_scale = [1.2, 1e300]\n', "grid.mass_scale[2]",
     "must be a number from 0.01 to 100, got 1e+300"),
    ('logs = ["{d}/log1.mcap"]\ngap_factor = 1e300\n', "gap_factor", "must be a number above 1 and at most 1e+06"),
    ('logs = ["{d}/log1.mcap"]\nfilter = "ekf-p"\n[grid]\nfilter = ["ekf-uk"]\n', "filter", "both"),
    ('[grid]\nfilter = ["ekf-p"]\n', "logs", "'logs' is missing"),
    ('logs = ["{d}/log1.mcap"]\n[grid]\ntuning = [{{R = {{theta = 1e-3}}}}]\n', "grid.tuning[1]", "is missing"),
])
def test_spec_mistakes_are_one_line_naming_the_key(tmp_path, logs, body, key, what):
    spec = write_spec(tmp_path / "spec.toml", body.format(d=logs[0].parent.as_posix()))
    line = error_line(invoke("sweep", spec, "-o", tmp_path / "out"))
    assert line.startswith(f"cdpr: error: {spec}: {key}: "), line
    assert what in line
    assert not (tmp_path / "out").exists()  # nothing written for a bad spec


def estimate_metrics(tmp_path: Path, log: Path, *args) -> dict:
    out = tmp_path / f"single-{len(list(tmp_path.iterdir()))}"
    res = invoke("estimate", log, *args, "--no-figures", "-q", "-o", out)
    assert res.exit_code == 0, res.output
    return json.loads((out / "metrics.json").read_text())


def test_sweep_table_resume_and_retry(tmp_path, logs):
    spec = write_spec(tmp_path / "spec.toml", spec_text(logs, 'filter = ["ekf-uk", "ekf-ukp"]\nsensors = ["1,2,3"]'))
    out = tmp_path / "sweep"
    res = invoke("sweep", spec, "-o", out)
    assert res.exit_code == 0, res.output
    assert "6 cells (6 run, 0 already done), 0 failed" in res.stdout
    table = pd.read_parquet(out / "results.parquet")
    csv = pd.read_csv(out / "results.csv", **exact_float_kw())
    assert len(table) == len(csv) == 6 and table["cell"].is_unique
    assert list(table.columns[:4]) == ["cell", "log", "filter", "sensors"]
    assert (table["status"] == "ok").all()
    np.testing.assert_array_equal(csv["pos_rms_x"].to_numpy(), table["pos_rms_x"].to_numpy())  # CSV: full precision
    # a cell's numbers are those of `cdpr estimate` on it
    row = table[(table["log"] == str(logs[1])) & (table["filter"] == "ekf-ukp")].iloc[0]
    assert_row_equals_metrics(row, estimate_metrics(tmp_path, logs[1], "--filter", "ekf-ukp", "--sensors", "1,2,3"))

    # resume: nothing reruns; a grown grid runs only its new cells
    res = invoke("sweep", spec, "-o", out)
    assert "6 cells (0 run, 6 already done)" in res.stdout
    write_spec(spec, spec_text(logs, 'filter = ["ekf-uk", "ekf-ukp"]\nsensors = ["1,2,3", "1,5"]'))
    res = invoke("sweep", spec, "-o", out)
    assert res.exit_code == 2, res.output  # failed cells fail the sweep (the good ones are in the table)
    assert "12 cells (6 run, 6 already done), 6 failed" in res.stdout
    lines = res.stderr.strip().splitlines()
    assert lines[:3] == [f"cdpr: error: {p}: --sensors: motor 5 does not exist (the robot has motors 1..4)"
                         for p in logs]
    assert lines[3] == (f"cdpr: error: 6 of 12 cells failed, of 3 logs: {', '.join(map(str, logs))}; the table "
                        "holds the 6 good ones (errors in its error column)")
    table = pd.read_parquet(out / "results.parquet")
    bad = table[table["sensors"] == "1,5"]
    assert len(table) == 12 and (bad["status"] == "failed").all()
    assert bad["error"].str.contains("--sensors: motor 5 does not exist").all()
    journal = (out / "cells.jsonl").read_text().splitlines()
    assert len(journal) == 12
    # failures stay failed until asked; --retry-failed reruns those only, still one row per cell
    assert "0 run" in invoke("sweep", spec, "-o", out).stdout
    res = invoke("sweep", spec, "-o", out, "--retry-failed")
    assert "12 cells (6 run, 6 already done), 6 failed" in res.stdout
    assert len(pd.read_parquet(out / "results.parquet")) == 12
    assert len((out / "cells.jsonl").read_text().splitlines()) == 18


def test_inline_tuning_and_numeric_options(tmp_path, logs):
    tuning = ('{tuning = {name = "loose"}, Q = {pd = 1.0, thetad = 1.0, p = 1.0, theta = 1.0}, R = {theta = 1e-3}, '
              'P0 = {pd = 0.2, thetad = 0.2, p = 0.2, theta = 0.2}}')
    grid = f'tuning = ["paper", {tuning}]\nmass_scale = [1.0, 1.2]'
    spec = write_spec(tmp_path / "spec.toml", spec_text(logs[:1], grid, 'filter = "ekf-uk"\nsensors = [1, 2, 3]'))
    out = tmp_path / "sweep"
    res = invoke("sweep", spec, "-o", out)
    assert res.exit_code == 0, res.output
    table = pd.read_parquet(out / "results.parquet")
    assert table["mass_scale"].dtype.kind == "f" and (table["status"] == "ok").all()
    assert sorted(table["tuning"].unique()) == ["loose", "paper"]
    assert len(list((out / "tunings").glob("loose-*.toml"))) == 1
    row = table[(table["tuning"] == "loose") & (table["mass_scale"] == 1.2)].iloc[0]
    m = estimate_metrics(tmp_path, logs[0], "--filter", "ekf-uk", "--sensors", "1,2,3", "--mass-scale", "1.2",
                         "--tuning", next((out / "tunings").glob("loose-*.toml")))
    assert_row_equals_metrics(row, m)
    assert table["cell"].is_unique  # the tuning's content is in the hash


def test_report_on_a_sweep(tmp_path, logs):
    grid = 'filter = ["ekf-p", "ekf-uk"]\nsensors = ["1,2,3", "1,3"]'
    spec = write_spec(tmp_path / "spec.toml", spec_text(logs, grid))
    out = tmp_path / "sweep"
    assert invoke("sweep", spec, "-o", out, "-q").exit_code == 0
    table = pd.read_parquet(out / "results.parquet")
    res = invoke("report", out, "--format", "json", "--figures", tmp_path / "fig")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    best = {t["key"]: t for t in doc["tables"]}["best_per_log"]
    assert best["header"] == ["log", "filter", "sensors", "pos_rms", "cell"]
    for log, flt, sensors, value, cell in best["rows"]:
        sub = table[table["log"] == log]
        i = sub["pos_rms"].idxmin()
        assert (flt, sensors, value, cell) == (sub.at[i, "filter"], sub.at[i, "sensors"], sub.at[i, "pos_rms"],
                                               sub.at[i, "cell"])
    overall = {t["key"]: t for t in doc["tables"]}["best_overall"]["rows"][0]
    means = table.groupby(["filter", "sensors"])["pos_rms"].mean()
    assert tuple(overall[:2]) == means.idxmin() and overall[2] == pytest.approx(means.min(), rel=1e-12)
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == ["sensitivity_filter.png",
                                                                    "sensitivity_sensors.png"]
    md = invoke("report", out, "--format", "md").stdout  # padded columns, pos_rms scaled to one unit
    assert re.search(r"^\| log +\| filter +\| sensors +\| cell +\| pos_rms \[(mm|µm)\] +\|$", md, flags=re.M)
    assert re.search(r"^## Every cell: log × filter, sensors$", md, flags=re.M)  # the whole grid beside the best
    for fmt, marker in (("latex", r"\toprule"), ("csv", "table,log,filter,sensors,pos_rms,cell")):
        assert marker in invoke("report", out, "--format", fmt).stdout
    res = invoke("report", out, "--metric", "vel_max_z", "--format", "json")
    rows = {t["key"]: t for t in json.loads(res.stdout)["tables"]}["best_per_log"]["rows"]
    assert all(r[3] == table[table["log"] == r[0]]["vel_max_z"].min() for r in rows)
    line = error_line(invoke("report", out, "--metric", "nonesuch"))
    assert "--metric: no metric 'nonesuch'" in line


def test_a_task_that_kills_its_worker_twice_fails_and_the_others_finish(tmp_path):
    got: dict[int, list] = {}
    with ledger_dir(tmp_path) as ledger:
        run_tasks(double_or_crash, [(1,), (-1,), (3,), (4,)], Engine(jobs=2), ledger=ledger,
                  on_done=lambda i, o: got.setdefault(i, []).append(o))
    assert sorted(got) == [0, 1, 2, 3] and all(len(v) == 1 for v in got.values())  # each exactly once
    assert [got[i][0].value for i in (0, 2, 3)] == [2, 6, 8]
    assert got[1][0].error.startswith(f"crashed its worker {MAX_CRASHES} times")
    assert not any(tmp_path.iterdir())  # the ledger is gone


def test_documented_spec_example_is_a_valid_spec(tmp_path, logs):
    """docs/sweeps-and-dask.md's sweep.toml, with its files in place, loads: every key is an option, every value
    valid."""
    import shutil

    from docs_pages import fenced, page

    from cdpr_cli.jobs.sweep import cells, load_spec

    (example,) = [b + "\n" for b in fenced(page("docs/sweeps-and-dask.md"), "toml") if b.startswith("# sweep.toml")]
    (tmp_path / "logs").mkdir()
    (tmp_path / "extra").mkdir()
    for p in logs[:2]:
        shutil.copyfile(p, tmp_path / "logs" / p.name)
    assert invoke("simulate", "--duration", "1", "-q", "-o", tmp_path / "extra" / "line.csv").exit_code == 0
    shutil.copyfile(Path(__file__).resolve().parents[1] / "sample_logs" / "robot.toml", tmp_path / "robot.toml")
    shutil.copyfile(Path(__file__).resolve().parents[1] / "cdpr_cli" / "tunings" / "experiment.toml",
                    tmp_path / "my_tuning.toml")
    spec = load_spec(write_spec(tmp_path / "sweep.toml", example), inline_dir=tmp_path / "out")
    assert len(cells(spec)) == 3 * 3 * 3 * 4 * 2 == spec.n_cells


def test_a_bad_reader_option_names_the_spec_key(tmp_path, logs):
    spec = write_spec(tmp_path / "spec.toml", spec_text(logs[:1], 'effort = ["torque"]', 'angle_unit = "furlong"'))
    line = error_line(invoke("sweep", spec, "-o", tmp_path / "out"))
    assert line.startswith(f"cdpr: error: {spec}: angle_unit: "), line


# ------------------------------------------------------------------------------------- hardening (issue 24)

FLOATS = ("alpha", "xi", "omega", "chi", "phi", "mass_scale", "gap_factor", "fk_cutoff")


def test_a_huge_grid_is_refused_before_a_cell_is_listed(tmp_path, logs, monkeypatch):
    """32⁸ ≈ 1.1·10¹² cells: one line with the count and the option that raises the cap; no cell listed (the
    listing is what once took gigabytes), nothing written."""
    from cdpr_cli.jobs import sweep

    monkeypatch.setattr(sweep, "cells", lambda spec: pytest.fail("the cells were listed"))
    grid = "\n".join(f"{k} = [{', '.join(str(1.0 + (i + 1) / 64) for i in range(32))}]" for k in FLOATS)
    spec = write_spec(tmp_path / "spec.toml", spec_text(logs[:1], grid))
    line = error_line(invoke("sweep", spec, "-o", tmp_path / "out"))
    sizes = " x ".join(f"32 {k}" for k in FLOATS)
    assert line == (f"cdpr: error: {spec}: grid: the grid has 1,099,511,627,776 cells ({sizes}), more than "
                    "--max-cells 10,000 (hint: sweep fewer values, or raise --max-cells if you mean it)")
    spec_path = write_spec(tmp_path / "s2.toml", spec_text(logs, "xi = [1.0, 2.0]"))
    line = error_line(invoke("sweep", spec_path, "-o", tmp_path / "out", "--max-cells", "5"))
    assert line.startswith(f"cdpr: error: {spec_path}: grid: the grid has 6 cells (3 logs x 2 xi), more than "
                           "--max-cells 5 ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s2.toml", "spec.toml"]


def _not_logs(tmp_path: Path) -> list[Path]:
    text = tmp_path / "passwd"
    text.write_text("root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n")
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    return [text, empty]


def test_a_sweep_whose_cells_all_fail_fails_and_names_every_log(tmp_path):
    bad = _not_logs(tmp_path)
    spec = write_spec(tmp_path / "spec.toml", spec_text(bad, 'filter = ["ekf-p"]'))
    out = tmp_path / "out"
    res = invoke("sweep", spec, "-o", out)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith(f"cdpr: error: {p}") for line, p in zip(lines, bad, strict=False))
    assert lines[2] == f"cdpr: error: 2 of 2 cells failed, of 2 logs: {bad[0]}, {bad[1]} (errors in its error column)"
    table = pd.read_csv(out / "results.csv")
    assert list(table["status"]) == ["failed", "failed"] and list(table["log"]) == list(map(str, bad))


def test_a_sweep_with_a_failed_cell_fails_and_keeps_the_good_ones(tmp_path, logs):
    bad = _not_logs(tmp_path)[0]
    spec = write_spec(tmp_path / "spec.toml", spec_text([logs[0], bad], 'filter = ["ekf-p"]'))
    out = tmp_path / "out"
    res = invoke("sweep", spec, "-o", out)
    assert res.exit_code == 2, res.output
    assert "2 cells (2 run, 0 already done), 1 failed" in res.stdout
    lines = res.stderr.strip().splitlines()
    assert lines[-2].startswith(f"cdpr: error: {bad}")
    assert lines[-1] == (f"cdpr: error: 1 of 2 cells failed, of 1 logs: {bad}; the table holds the 1 good ones "
                         "(errors in its error column)")
    table = pd.read_parquet(out / "results.parquet")
    assert list(table["status"]) == ["ok", "failed"]
    assert table["pos_rms"].iloc[0] > 0 and pd.isna(table["pos_rms"].iloc[1])


@pytest.mark.parametrize("pattern, out", [("*", "out"), ("**/*.csv", "runs/sweep"), ("sweep*", "sweep-2")])
def test_an_output_its_own_logs_glob_would_list_is_refused(tmp_path, logs, pattern, out):
    import shutil

    shutil.copyfile(logs[0], tmp_path / "a.csv" if pattern.endswith(".csv") else tmp_path / "sweep-log.mcap")
    (tmp_path / "sweep-log.mcap").touch()
    spec = write_spec(tmp_path / "spec.toml", f'logs = ["{pattern}"]\n[grid]\nfilter = ["ekf-p"]\n')
    before = sorted(p.name for p in tmp_path.iterdir())
    stamp = tmp_path.stat().st_mtime_ns
    line = error_line(invoke("sweep", spec, "-o", tmp_path / out))
    assert line.startswith(f"cdpr: error: {tmp_path / out}: -o: the output ")
    assert f"would be listed by logs[1] ({tmp_path / pattern}): the next run would estimate the sweep's own " in line
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert tmp_path.stat().st_mtime_ns == stamp  # not even a probe file made and removed in the logs' directory


def test_a_log_that_is_not_a_file_is_refused_naming_it(tmp_path, logs):
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    spec = write_spec(tmp_path / "spec.toml", spec_text([logs[0], fifo], 'filter = ["ekf-p"]'))
    line = error_line(invoke("sweep", spec, "-o", tmp_path / "out"))
    assert line.startswith(f"cdpr: error: {spec}: logs[2]: {fifo} is not a regular file or a directory")
    assert not (tmp_path / "out").exists()


@pytest.fixture
def http_server():
    """A plain HTTP server on a free loopback port (`python -m http.server`'s class): not a Dask scheduler."""
    import http.server
    import threading

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):  # noqa: ANN002
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"tcp://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


@pytest.mark.parametrize("command", ["sweep", "estimate"])
def test_a_scheduler_that_is_not_dask_is_refused_in_its_handshake_leaving_nothing(tmp_path, logs, http_server,
                                                                                  monkeypatch, command):
    from cdpr_cli.jobs import engine

    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 0.5)
    spec = write_spec(tmp_path / "spec.toml", spec_text(logs[:1], 'filter = ["ekf-p"]'))
    args = [spec] if command == "sweep" else [logs[0], "--no-figures"]
    line = error_line(invoke(command, *args, "-o", tmp_path / "out" / "run", "--scheduler", http_server))
    assert line == (f"cdpr: error: --scheduler: no Dask scheduler answered at {http_server} within 0.5 s (is "
                    "something else listening there?) (hint: start one with `dask scheduler` and `dask worker "
                    "ADDRESS`, or use --scheduler local)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.toml"]  # no directory, no empty cells.jsonl
