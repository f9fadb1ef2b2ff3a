"""CSV from other tools: --columns mapping, angle and time units, delimiters, one-line errors, fuzzing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_ingest_common import assert_error

from cdpr_cli.errors import ConfigError, InputError, LogFormatError
from cdpr_cli.ingest import ReadOptions, read_log
from cdpr_cli.ingest.options import parse_columns

FAST = settings(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
MAP4 = "t=time,theta_1=enc1,theta_2=enc2,theta_3=enc3,theta_4=enc4,current_1=i1,current_2=i2,current_3=i3,current_4=i4"


def opts(columns: str | None = MAP4, **kw) -> ReadOptions:
    return ReadOptions(columns=None if columns is None else parse_columns(columns), **kw)


def test_twincat_style_semicolons_decimal_comma_counts_and_ms(tmp_path):
    """A scope export: quoted header, ';' and decimal commas, an extra column, encoder counts, ms."""
    counts = np.array([[0, 100, -200, 4096], [10, 110, -190, 4100], [21, 121, -181, 4111]])
    amps = np.array([[0.5, -0.25, 1.0, 0.0], [0.75, -0.5, 1.25, 0.125], [1.0, -0.75, 1.5, 0.25]])
    lines = ['"time";"enc1";"enc2";"enc3";"enc4";"i1";"i2";"i3";"i4";"status"']
    for k in range(3):
        cells = [f"{k * 2},5"] + [str(c) for c in counts[k]] + [f"{a}".replace(".", ",") for a in amps[k]] + ["OK"]
        lines.append(";".join(cells))
    path = tmp_path / "scope.csv"
    path.write_text("\n".join(lines) + "\n")
    log = read_log(path, options=opts(angle_unit="counts", counts_per_rev=(4096.0,), time_unit="ms"))
    np.testing.assert_allclose(log.t, [0.0005, 0.0025, 0.0045], rtol=0, atol=1e-15)
    np.testing.assert_allclose(log.theta, counts * 2 * np.pi / 4096, rtol=1e-15)
    np.testing.assert_array_equal(log.effort, amps)
    assert log.effort_kind == "current" and log.n_motors == 4 and log.t0_ns == 0
    assert '"theta_1": "enc1"' in log.metadata["csv.columns"]


def test_degrees_epoch_ns_and_cdpr_names_used_as_they_are(tmp_path):
    """Only the foreign columns need mapping; epoch nanoseconds set t0_ns exactly."""
    t0 = 1_712_000_000_123_456_789
    rows = [f"{t0 + k * 1_000_123},{10 * k},{-20 * k},{30 * k},{0.1 * k},{0.2 * k},{0.3 * k}" for k in range(4)]
    path = tmp_path / "plc.txt"  # neither a .csv nor a header with a t column: --columns makes it CSV
    path.write_text("stamp_ns,theta_1,theta_2,theta_3,tq1,tq2,tq3\n" + "\n".join(rows) + "\n")
    log = read_log(path, options=opts("t=stamp_ns,torque_1=tq1,torque_2=tq2,torque_3=tq3", angle_unit="deg",
                                      time_unit="epoch_ns"))
    assert log.t0_ns == t0
    np.testing.assert_array_equal(log.t, np.arange(4) * 1_000_123 * 1e-9)
    np.testing.assert_allclose(log.theta[:, 1], np.deg2rad(-20 * np.arange(4)), rtol=1e-15)
    assert log.effort_kind == "torque"


def test_epoch_seconds_and_microseconds(tmp_path):
    path = tmp_path / "e.csv"
    path.write_text("ts\ttheta_1\ttheta_2\ttheta_3\tcurrent_1\tcurrent_2\tcurrent_3\n"
                    "1712000000.5\t1\t2\t3\t0\t0\t0\n1712000000.502\t1\t2\t3\t0\t0\t0\n")
    log = read_log(path, options=opts("t=ts", time_unit="epoch"))
    assert log.t0_ns == 1_712_000_000_500_000_000
    assert log.t[1] == pytest.approx(0.002, abs=1e-6)
    path.write_text("t,theta_1,theta_2,theta_3,current_1,current_2,current_3\n0,1,2,3,0,0,0\n1500,,2,3,0,0,0\n")
    log = read_log(path, options=opts(None, time_unit="µs"))
    np.testing.assert_array_equal(log.t, [0.0, 0.0015])
    assert np.isnan(log.theta[1, 0])


@pytest.mark.parametrize("text, columns, where, what", [
    ("time,enc1\n0,1\n", "t=time,theta_1=enc1,current_1=i1", r"line 1 \(header\)", "column 'i1' .mapped to current_1. "
     "is not in the header"),
    ("time,enc1,enc2,i1\n0,1,2,3\n", "t=time,theta_1=enc1,theta_2=enc2,current_1=i1", r"header", "no column for "
     "current_2"),
    ("time,enc1\n0,1\n", "t=time,theta_1=enc1", "header", "no torque or current column"),
    ("a,enc1,i1\n0,1,2\n", "theta_1=enc1,current_1=i1", "header", "no time column"),
    ("time,enc1,i1\n0,1,2\n1,x1,2\n", "t=time,theta_1=enc1,current_1=i1", r"line 3, column enc1 \(theta_1\)",
     "'x1' is not a number"),
    ("time,enc1,i1\n0,1,2\n1,1,inf\n", "t=time,theta_1=enc1,current_1=i1", r"line 3, column i1 \(current_1\)",
     "i1 is infinite"),
    ("time,enc1,i1\n0,1,2\n1,1,\n", "t=time,theta_1=enc1,current_1=i1", r"line 3, column i1", "i1 is missing"),
    ("time,enc1,i1\n", "t=time,theta_1=enc1,current_1=i1", "header", "no data rows"),
    ("time,enc1,enc1,i1\n0,1,1,2\n", "t=time,theta_1=enc1,current_1=i1", "header", "duplicate column 'enc1'"),
])
def test_mapping_errors_name_file_line_and_both_column_names(tmp_path, text, columns, where, what):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(LogFormatError) as info:
        read_log(path, options=opts(columns))
    assert_error(info.value, path, where, what)


@pytest.mark.parametrize("make, what", [
    (lambda: opts(angle_unit="counts"), "--counts-per-rev"),
    (lambda: opts(counts_per_rev=(100.0,)), "only applies with --angle-unit counts"),
    (lambda: opts(angle_unit="grad"), "unknown angle unit"),
    (lambda: opts(time_unit="fortnights"), "unknown time unit"),
    (lambda: opts("t=a,theta_1=b,t=c"), "t is mapped twice"),
    (lambda: opts("speed_1=x"), "'speed_1' is not a cdpr column"),
    (lambda: opts("t:time"), "is not NAME=COLUMN"),
    (lambda: opts(" , "), "empty column mapping"),
    (lambda: ReadOptions(joints=("a", "a")), "distinct joint names"),
    (lambda: ReadOptions(effort="voltage"), "unknown effort kind"),
])
def test_bad_option_values_are_config_errors(make, what):
    with pytest.raises(ConfigError, match=what):
        make()


def test_counts_per_rev_per_motor(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("t,theta_1,theta_2,theta_3,current_1,current_2,current_3\n0,100,100,100,0,0,0\n")
    log = read_log(path, options=opts(None, angle_unit="counts", counts_per_rev=(100.0, 200.0, 400.0)))
    np.testing.assert_allclose(log.theta[0], [2 * np.pi, np.pi, np.pi / 2], rtol=1e-15)
    with pytest.raises(ConfigError, match="2 values for 3 motors"):
        read_log(path, options=opts(None, angle_unit="counts", counts_per_rev=(100.0, 200.0)))


@pytest.fixture(scope="module")
def foreign_csv() -> bytes:
    rows = [f"{k * 0.5:.1f};{k};{-k};{2 * k};0,{k};1,5;2;x" for k in range(8)]
    return ("time;enc1;enc2;enc3;i1;i2;i3;note\n" + "\n".join(rows) + "\n").encode()


@FAST
@given(data=st.data())
def test_mutated_foreign_files_only_raise_input_errors(tmp_path, foreign_csv, data):
    blob = bytearray(foreign_csv)
    for _ in range(data.draw(st.integers(1, 4))):
        k = data.draw(st.integers(0, len(blob) - 1))
        op = data.draw(st.sampled_from(["replace", "delete", "insert"]))
        if op == "replace":
            blob[k] = data.draw(st.integers(0, 255))
        elif op == "delete":
            del blob[k:k + data.draw(st.integers(1, 10))]
        else:
            blob[k:k] = data.draw(st.sampled_from([b";", b"\n", b",", b"\"", b"nan", b"inf", b"\xff", b"e9"]))
    path = tmp_path / "f.csv"
    path.write_bytes(bytes(blob))
    o = opts("t=time,theta_1=enc1,theta_2=enc2,theta_3=enc3,current_1=i1,current_2=i2,current_3=i3",
             time_unit="ms")
    try:
        log = read_log(path, options=o)
    except InputError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
    else:
        assert np.isfinite(log.t).all() and np.isfinite(log.effort).all()
