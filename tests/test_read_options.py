"""The shared reader options (--columns, units, --joints, --strict, --gap-factor) on `estimate` and `fk-band`,
and what the jobs do with an imperfect time axis (sorted, de-duplicated, gaps in metrics.json and figures)."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.ingest.csv_text import exact_float_kw
from cdpr_cli.schemas_util import load_schema

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LINE_CSV = SAMPLES / "line_encoder.csv"
LINE = SAMPLES / "line_encoder.mcap"


def invoke(*args):
    return CliRunner().invoke(cli, list(map(str, args)), catch_exceptions=False)


def _one_line_error(res, *needles):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("cdpr: error:")]
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.output
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def foreign_csv(tmp_path_factory) -> Path:
    """The line sample as a PLC scope would write it: its own column names, ms and degrees, no metadata."""
    log = read_log(LINE_CSV)
    cols = {"time_ms": log.t * 1e3}
    for i in range(4):
        cols[f"enc{i + 1}_deg"] = np.degrees(log.theta[:, i])
        cols[f"i{i + 1}"] = log.effort[:, i]
    path = tmp_path_factory.mktemp("foreign") / "scope.csv"
    pd.DataFrame(cols).to_csv(path, index=False, float_format="%.17g")
    return path


COLUMNS = ",".join(["t=time_ms"] + [f"theta_{i}=enc{i}_deg" for i in range(1, 5)]
                   + [f"current_{i}=i{i}" for i in range(1, 5)])


def _sigma(res) -> list[float]:
    return [float(ln.split()[1]) for ln in res.output.splitlines() if ln.startswith("sigma_")]


def test_fk_band_reads_a_mapped_csv_in_ms_and_degrees_like_the_original(foreign_csv, tmp_path):
    ref = invoke("fk-band", LINE_CSV, "-o", tmp_path / "ref.json")
    assert ref.exit_code == 0, ref.output
    res = invoke("fk-band", foreign_csv, "--columns", COLUMNS, "--time-unit", "ms", "--angle-unit", "deg",
                 "-o", tmp_path / "band.json")
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(_sigma(res), _sigma(ref), rtol=1e-9)
    doc = json.loads((tmp_path / "band.json").read_text())
    assert doc["n_samples"] == 3001


def test_degrees_read_as_radians_are_refused_with_the_hint(foreign_csv, tmp_path):
    res = invoke("fk-band", foreign_csv, "--columns", COLUMNS, "--time-unit", "ms", "-o", tmp_path / "b.json")
    _one_line_error(res, str(foreign_csv), "m/s", "--angle-unit deg")
    assert not (tmp_path / "b.json").exists()
    res = invoke("estimate", foreign_csv, "--columns", COLUMNS, "--time-unit", "ms", "-o", tmp_path / "run", "-q")
    _one_line_error(res, "--angle-unit deg")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("args, needles", [
    (["--topic", "/joint_states"], ["--topic does not apply to a mcap log"]),
    (["--effort", "voltage"], ["--effort", "unknown effort kind"]),
    (["--angle-unit", "counts"], ["--counts-per-rev"]),
    (["--angle-unit", "counts", "--counts-per-rev", "600,x"], ["--counts-per-rev", "600,x"]),
    (["--columns", "t"], ["--columns", "NAME=COLUMN"]),
    (["--gap-factor", "0.5"], ["--gap-factor", "above 1"]),
])
def test_bad_reader_options_are_one_line_errors(args, needles, tmp_path):
    res = invoke("estimate", LINE, *args, "-o", tmp_path / "run", "-q")
    _one_line_error(res, *needles)
    res = invoke("fk-band", LINE, *args, "-o", tmp_path / "b.json", "-q")
    _one_line_error(res, *needles)


@pytest.fixture(scope="module")
def dirty_csv(tmp_path_factory) -> Path:
    """The line sample with a 0.1 s dropout, a repeated sample and two samples swapped."""
    log = read_log(LINE_CSV)
    keep = np.r_[0:1000, 1100:3001]  # dropout between t = 0.999 and 1.1 s
    rows = list(keep)
    rows.insert(500, rows[500])  # a repeated sample (the same row twice)
    rows[2000], rows[2001] = rows[2001], rows[2000]  # one step backwards
    path = tmp_path_factory.mktemp("dirty") / "dirty.csv"
    write_log(log.slice(np.array(rows)), path)
    return path


@pytest.fixture(scope="module")
def dirty_run(dirty_csv, tmp_path_factory):
    out = tmp_path_factory.mktemp("dirty_run") / "run"
    res = invoke("estimate", dirty_csv, "--filter", "ekf-uk", "--sensors", "1,2,3", "-o", out, "-q")
    assert res.exit_code == 0, res.output
    return out, res


def test_dirty_log_is_sorted_deduplicated_and_its_gap_reported(dirty_run, dirty_csv):
    out, res = dirty_run
    warns = [ln for ln in res.stderr.splitlines() if ln.startswith("cdpr: warning:")]
    assert any("go backwards" in w and "sorted by time" in w for w in warns), warns
    assert any("repeat an earlier time" in w for w in warns), warns
    assert any("1 gap(s)" in w and "t=0.999 s" in w for w in warns), warns
    m = json.loads((out / "metrics.json").read_text())
    jsonschema.validate(m, load_schema("metrics"))
    assert m["n_samples"] == 2901 and m["n_gaps"] == 1
    tm = m["time"]
    assert tm["n_gaps"] == 1 and tm["n_duplicates"] == 1 and tm["n_backwards"] == 1
    assert tm["gaps"] == [[pytest.approx(0.999), pytest.approx(1.1)]]
    assert tm["dt_nominal"] == pytest.approx(1e-3) and tm["jitter_max"] < 1e-9
    assert len(m["warnings"]) == 3
    # the filter predicted through the gap and still tracks the truth (UK, three encoders: sub-mm)
    assert max(m["position_error"]["rms"].values()) < 1e-3
    table = pd.read_csv(out / "estimate.csv", comment="#", **exact_float_kw())
    assert np.all(np.diff(table["t"]) > 0)
    assert (out / "figures" / "positions.png").exists()


def test_strict_refuses_the_dirty_log(dirty_csv, tmp_path):
    res = invoke("estimate", dirty_csv, "--strict", "-o", tmp_path / "run", "-q")
    _one_line_error(res, str(dirty_csv), "sample 2002", "backwards", "--strict")
    assert not (tmp_path / "run").exists()
    res = invoke("fk-band", dirty_csv, "--strict", "-o", tmp_path / "b.json", "-q")
    _one_line_error(res, "backwards")


def test_gap_factor_moves_the_gap_threshold(dirty_csv, tmp_path):
    res = invoke("estimate", dirty_csv, "--sensors", "1,2,3", "--gap-factor", "200", "--no-figures", "-o",
                 tmp_path / "run", "-q")
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["time"]["n_gaps"] == 0 and m["time"]["gap_factor"] == 200 and m["n_gaps"] == 0


def test_figures_shade_the_gaps():
    from cdpr_cli.report.figures import GAP_COLOUR, estimate_figures

    t = np.arange(200) * 1e-2
    cols = {"t": t, **{a: np.sin(t) for a in "xyz"}, **{f"v{a}": np.cos(t) for a in "xyz"},
            **{f"ref_{a}": np.sin(t) for a in "xyz"}, **{f"ref_v{a}": np.cos(t) for a in "xyz"}}
    figs = estimate_figures(cols, "EKF-UK {1,2,3}", gaps=[(0.5, 0.8), (1.2, 1.3)])
    from matplotlib.colors import to_hex

    for fig in figs.values():
        for ax in fig.axes:
            spans = [p for p in ax.patches if to_hex(p.get_facecolor()) == GAP_COLOUR]  # axvspan: a Polygon < 3.9
            assert len(spans) == 2
    plain = estimate_figures(cols, "EKF-UK {1,2,3}")
    assert not any(ax.patches for fig in plain.values() for ax in fig.axes)
