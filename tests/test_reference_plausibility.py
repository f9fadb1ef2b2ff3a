"""A --reference is checked before it is trusted (issue 24, item 4): its size against the robot's motion (a
tracker's mm read as m), its stamps in time order, its overlap with the log; each failing check is one line.
Run through `cdpr fk-band` (FK, no filter: fast) on the sample line log, with references made from its truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LOG = SAMPLES / "line_encoder.mcap"


@pytest.fixture(scope="module")
def truth():
    log = read_log(LOG)
    return log.t[::10].copy(), log.truth.p[::10].copy()  # a 100 Hz tracker on the log's clock


def _csv(path: Path, t, p) -> Path:
    path.write_text("t,x,y,z\n" + "".join(f"{a!r},{b!r},{c!r},{d!r}\n" for a, (b, c, d) in
                                          zip(t.tolist(), p.tolist(), strict=True)))
    return path


def _tum(path: Path, t, p) -> Path:
    path.write_text("".join(f"{a!r} {b!r} {c!r} {d!r} 0 0 0 1\n" for a, (b, c, d) in
                            zip(t.tolist(), p.tolist(), strict=True)))
    return path


def _band(tmp_path, ref, *extra):
    out = tmp_path / "band.json"
    res = CliRunner().invoke(cli, ["fk-band", str(LOG), "-o", str(out), "--reference", str(ref), *map(str, extra)])
    doc = json.loads(out.read_text()) if res.exit_code == 0 else None
    return res, doc


def _one_error(res) -> str:
    """The one line of a refusal (fk-band's progress line, "forward kinematics", aside)."""
    assert res.exit_code == 2, res.output
    said = [x for x in res.stderr.splitlines() if x.startswith("cdpr: ")]
    assert len(said) == 1 and said[0].startswith("cdpr: error: "), res.stderr
    return said[0]


def test_the_log_s_own_truth_passes_every_check(truth, tmp_path):
    res, doc = _band(tmp_path, _csv(tmp_path / "ref.csv", *truth))
    assert res.exit_code == 0 and "warning" not in res.stderr, res.output
    assert doc["reference_eval"]["ape"]["rmse"] < 1e-3 and "warning" not in doc["reference_eval"]


def test_millimetres_read_as_metres_name_the_unit(truth, tmp_path):
    t, p = truth
    ref = _csv(tmp_path / "mm.csv", t, p * 1000.0)
    err = _one_error(_band(tmp_path, ref)[0])
    assert err.startswith(f"cdpr: error: {ref}: the reference's motion spans 246.2 m (RMS about its centre, read in m),"
                          " 1000 times the robot's estimated motion (0.2462 m)")
    assert "(hint: its positions look like millimetres read as metres: --reference-length-unit mm)" in err
    res, doc = _band(tmp_path, ref, "--reference-length-unit", "mm")  # the fix
    assert res.exit_code == 0 and doc["reference_eval"]["ape"]["rmse"] < 1e-3, res.output
    # the other way round: metres read as mm
    err = _one_error(_band(tmp_path, _csv(tmp_path / "m.csv", t, p), "--reference-length-unit", "mm")[0])
    assert "0.001 times" in err and "--reference-length-unit m)" in err


@pytest.mark.parametrize("writer", [_csv, _tum])
def test_stamps_that_go_back_are_refused_at_their_line(truth, tmp_path, writer):
    t, p = truth
    t = t.copy()
    t[100:200] = t[100:200][::-1]  # 100 reversed stamps
    ref = writer(tmp_path / "rev.txt", t, p)
    line = 102 if writer is _csv else 101  # the CSV's header is line 1; the TUM file has none
    err = _one_error(_band(tmp_path, ref)[0])
    assert err.startswith(f"cdpr: error: {ref}: line {line + 1}: stamps go back in time: 1.98 s after 1.99 s "
                          f"(line {line}), 99 step(s) back in all"), err


def test_a_reference_mostly_outside_the_log_is_said(truth, tmp_path):
    t, p = truth
    res, doc = _band(tmp_path, _csv(tmp_path / "other.csv", t + 0.62 * 3.0, p), "--align")
    assert res.exit_code == 0, res.output
    lines = [x for x in res.stderr.splitlines() if "outside the log's time" in x]
    assert len(lines) == 1 and "61% of the reference's samples" in lines[0] and "is it this run's?" in lines[0]
    assert doc["reference_eval"]["warning"] in lines[0]
    # a tracker that records a little before and after the robot's log is normal: nothing said
    pad = np.arange(1, 31) * 0.01
    t2 = np.concatenate([t[0] - pad[::-1], t, t[-1] + pad])
    p2 = np.concatenate([np.repeat(p[:1], 30, axis=0), p, np.repeat(p[-1:], 30, axis=0)])
    res, doc = _band(tmp_path, _csv(tmp_path / "padded.csv", t2, p2))
    assert res.exit_code == 0 and "outside the log" not in res.stderr, res.output


def test_aligning_a_nearly_straight_motion_says_how_loosely_the_rotation_is_fixed(truth, tmp_path):
    """The line log's own truth as a tracker, --align: the FK's fit turns it by ~7° about the line (the frames are
    the same), fixed to ±5° only: said in one line and in band.json, and not said of a motion spanning a plane."""
    t, p = truth
    res, doc = _band(tmp_path, _csv(tmp_path / "line.csv", t, p), "--align")
    assert res.exit_code == 0, res.output
    lines = [x for x in res.stderr.splitlines() if "nearly a line" in x]
    assert len(lines) == 1 and str(tmp_path / "line.csv") in lines[0] and "±5" in lines[0], res.stderr
    assert doc["reference_eval"]["alignment_warning"] in lines[0]
    assert doc["reference_eval"]["alignment"]["rotation_angle_deg"] > 3.0
    circle = SAMPLES / "circle_resolver.mcap"
    log = read_log(circle)
    ref = _csv(tmp_path / "circle.csv", log.t[::10], log.truth.p[::10])
    out = tmp_path / "circle.json"
    res = CliRunner().invoke(cli, ["fk-band", str(circle), "-o", str(out), "--reference", str(ref), "--align"])
    assert res.exit_code == 0 and "nearly a line" not in res.stderr, res.output
    assert "alignment_warning" not in json.loads(out.read_text())["reference_eval"]
