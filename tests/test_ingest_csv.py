"""CSV logs: bit-exact round trips, hand-written files, and an error naming file, line and column."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_ingest_common import T0_NS, TRICKY_TOML, assert_error, assert_same_log, make_log

from cdpr_cli.errors import InputError, LogFormatError
from cdpr_cli.ingest import csv_native, read_log, write_log
from cdpr_cli.ingest.csv_log import write_csv
from cdpr_cli.ingest.csv_native import read_csv
from cdpr_cli.ingest.csv_text import columns
from cdpr_cli.log import Log, Truth
from cdpr_cli.schemas_util import load_schema

FAST = settings(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
HEADER = "t,theta_1,theta_2,current_1,current_2"


@pytest.fixture(autouse=True, scope="module", params=["one pass", "two halves"])
def reader(request):
    """Every test here twice: the rows read in one pass, and again split into two halves parsed at once (the
    path of files over csv_native._HALVES_MIN bytes), which must give the same arrays and the same errors."""
    with pytest.MonkeyPatch.context() as mp:
        if request.param == "two halves":
            mp.setattr(csv_native, "_HALVES_MIN", 1)
        yield request.param


def csv_file(tmp_path, text: str, name: str = "log.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8", newline="")
    return path


def read_error(path) -> LogFormatError:
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    return info.value


# ------------------------------------------------------------------------------------------ round trips

@pytest.mark.parametrize("n", [3, 4, 5])
@pytest.mark.parametrize("effort_kind", ["current", "torque"])
@pytest.mark.parametrize("truth", [False, True])
def test_round_trip_is_bit_exact(tmp_path, n, effort_kind, truth):
    log = make_log(n, 60, effort_kind=effort_kind, truth=truth, seed=n)
    path = tmp_path / "log.csv"
    write_log(log, path)
    back = read_log(path)
    assert_same_log(back, log)
    assert back.source == str(path)


def test_any_float_time_round_trips(tmp_path):
    """Unlike MCAP's integer ns, CSV keeps arbitrary float times, negative ones included."""
    rng = np.random.default_rng(1)
    log = Log(t=rng.uniform(-5, 5, 50), theta=rng.normal(size=(50, 3)), effort=rng.normal(size=(50, 3)))
    write_csv(log, tmp_path / "x.csv")
    assert_same_log(read_csv(tmp_path / "x.csv"), log)


def test_file_layout(tmp_path):
    log = make_log(3, 4, truth=True, nan=False)
    theta = log.theta.copy()
    theta[1, 2] = np.nan
    log = Log(t=log.t, theta=theta, effort=log.effort, effort_kind="current", truth=log.truth, t0_ns=T0_NS,
              robot_name="rig",
              metadata={"robot_toml": TRICKY_TOML})
    path = tmp_path / "x.csv"
    write_csv(log, path)
    lines = path.read_text().split("\n")
    assert lines[0] == '# format_version: "1"'
    assert lines[1] == '# robot_name: "rig"'
    assert lines[2] == '# motor_names: ["motor1", "motor2", "motor3"]'
    assert lines[3] == f"# t0_ns: {T0_NS}"
    assert json.loads(lines[4].split(": ", 1)[1])["current"] == "A"
    assert lines[5] == f"# robot_toml: {json.dumps(TRICKY_TOML)}"
    assert lines[6] == ",".join(columns(3, "current", True))
    assert lines[6].startswith("t,theta_1,theta_2,theta_3,current_1,current_2,current_3,true_x,true_y,true_z,")
    assert lines[8].split(",")[3] == "nan"
    assert lines[-1] == "" and len(lines) == 7 + 4 + 1
    assert lines[7].split(",")[0] == "0.0" and float(lines[8].split(",")[1]) == log.theta[1, 0]


def test_rows_match_the_csv_schema(tmp_path):
    """schemas/csv_log.schema.json describes the rows the writer produces (and rejects others)."""
    validator = jsonschema.Draft202012Validator(load_schema("csv_log"))
    for kind, truth in (("current", True), ("torque", False)):
        log = make_log(4, 3, effort_kind=kind, truth=truth, nan=True)
        write_csv(log, tmp_path / "x.csv")
        lines = [ln for ln in (tmp_path / "x.csv").read_text().splitlines() if not ln.startswith("#")]
        cols = lines[0].split(",")
        for line in lines[1:]:
            row = {c: (None if v == "nan" else float(v)) for c, v in zip(cols, line.split(","), strict=True)}
            validator.validate(row)
    assert not validator.is_valid({"t": 0.0, "theta_1": 0.0, "current_1": 1.0, "torque_1": 1.0})
    assert not validator.is_valid({"t": 0.0, "theta_1": 0.0, "current_1": 1.0, "speed_1": 1.0})
    assert not validator.is_valid({"t": 0.0, "theta_1": 0.0, "current_1": 1.0, "true_x": 1.0})


def test_hand_written_file(tmp_path):
    """Free column order, CRLF, a BOM, free comments, raw (non-JSON) values, empty theta cells, blank tail."""
    text = ("\ufeff# exported by hand\r\n# robot_name: my rig\r\n#\r\n# operator: Ada\r\n"
            "# motor_names: [\"a\", \"b\"]\r\n"
            "current_2,t, theta_2 ,theta_1,current_1\r\n"
            "0.5,0,,1.25,-1\r\n"
            "0.75,0.01,2.5,nan,-2e-3\r\n\r\n\r\n")
    log = read_log(csv_file(tmp_path, text))
    assert log.robot_name == "my rig" and log.motor_names == ("a", "b") and log.metadata == {"operator": "Ada"}
    assert log.t0_ns == 0 and log.effort_kind == "current"
    assert np.array_equal(log.t, [0, 0.01])
    assert np.array_equal(log.theta, [[1.25, np.nan], [np.nan, 2.5]], equal_nan=True)
    assert np.array_equal(log.effort, [[-1, 0.5], [-2e-3, 0.75]])


def test_minimal_file_without_comments(tmp_path):
    log = read_log(csv_file(tmp_path, "t,theta_1,torque_1\n0,1,2"))
    assert log.effort_kind == "torque" and log.motor_names == ("motor1",) and log.metadata == {}


def test_times_going_backwards_are_kept_in_file_order(tmp_path):
    log = read_csv(csv_file(tmp_path, f"{HEADER}\n0,1,1,0,0\n2,2,2,0,0\n1,3,3,0,0\n"))
    assert np.array_equal(log.t, [0, 2, 1]) and np.array_equal(log.theta[:, 0], [1, 2, 3])


@settings(FAST, max_examples=40)
@given(data=st.data())
def test_round_trip_property(tmp_path, data):
    n = data.draw(st.integers(1, 6))
    N = data.draw(st.integers(1, 25))
    finite = st.floats(allow_nan=False, allow_infinity=False)

    def arr(w, nan=False):
        cell = st.one_of(finite, st.just(np.nan)) if nan else finite
        rows = st.lists(st.lists(cell, min_size=w, max_size=w), min_size=N, max_size=N)
        return np.array(data.draw(rows), dtype=float).reshape(N, w)

    truth = None
    if data.draw(st.booleans()):
        truth = Truth(p=arr(3), v=arr(3), theta=arr(n), omega=arr(n), tension=arr(n))
    keys = st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,12}", fullmatch=True).filter(
        lambda k: k not in {"format_version", "robot_name", "effort_kind", "motor_names", "units", "t0_ns"})
    log = Log(t=arr(1)[:, 0], theta=arr(n, nan=True), effort=arr(n),
              effort_kind=data.draw(st.sampled_from(["current", "torque"])),
              t0_ns=data.draw(st.integers(0, 2**64 - 1)), truth=truth,
              motor_names=tuple(data.draw(st.lists(st.text(max_size=8), min_size=n, max_size=n, unique=True))),
              robot_name=data.draw(st.text(max_size=10)),
              metadata=data.draw(st.dictionaries(keys, st.text(max_size=30), max_size=4)))
    path = tmp_path / "p.csv"
    write_csv(log, path)
    assert_same_log(read_csv(path), log)


# ------------------------------------------------------------------------------------------ bad files

@pytest.mark.parametrize("text, what", [
    ("", "file is empty"),
    ("  \n\n", "file is empty"),
    ("# a: 1\n# b: 2\n", "no header line: the file has only comments"),
    (f"# a: 1\n{HEADER}\n", r"line 2 \(header\): no data rows"),
])
def test_empty_files(tmp_path, text, what):
    path = csv_file(tmp_path, text)
    assert_error(read_error(path), path, what)


@pytest.mark.parametrize("header, what", [
    ("time,theta_1,current_1", "no 't' column"),
    ("t,current_1,current_2", "no theta_1 ... theta_n columns"),
    ("t,theta_1,theta_2", "no current_1 ... or torque_1 ... columns"),
    ("t,theta_1,current_1,torque_1", "not both"),
    ("t,theta_1,theta_3,current_1,current_2", "missing column 'theta_2'"),
    ("t,theta_1,theta_2,current_1", "missing column 'current_2'"),
    ("t,theta_1,current_1,speed_1", "unknown column 'speed_1'"),
    ("t,theta_1,theta_1,current_1", "duplicate column 'theta_1'"),
    # a partial truth is fine (issue 15), a partial field is not
    ("t,theta_1,current_1,true_x,true_y", "missing column 'true_z'"),
])
def test_bad_header(tmp_path, header, what):
    path = csv_file(tmp_path, f"# robot_name: \"x\"\n{header}\n" + ",".join(["0"] * len(header.split(","))) + "\n")
    assert_error(read_error(path), path, r"line 2 \(header\)", what)


@pytest.mark.parametrize("row, where, what", [
    ("0,1,1,abc,0", "line 5, column current_1", "'abc' is not a number"),
    ("0,1,1,0x10,0", "line 5, column current_1", "'0x10' is not a number"),
    ("0,1,1,0,0,0", "line 5", "6 fields, expected 5"),
    ("0,1,1,0", "line 5", "4 fields, expected 5"),
    ("", "line 5", "empty line inside the data"),
    ("0,1,1,inf,0", "line 5, column current_1", "current_1 is infinite"),
    ("0,1,1,0,-1e999", "line 5, column current_2", "current_2 is infinite"),
    ("0,1,1,,0", "line 5, column current_1", r"current_1 is missing \(empty or nan\)"),
    ("0,1,1,nan,0", "line 5, column current_1", "current_1 is missing"),
    ("nan,1,1,0,0", "line 5, column t", "t is missing"),
    (",1,1,0,0", "line 5, column t", "t is missing"),
    ("0,-inf,1,0,0", "line 5, column theta_1", "theta_1 is infinite"),
    ('"0",1,1,0,0', "line 5, column t", "'\"0\"' is not a number"),
    ("0,1,1,0,0 # note", "line 5, column current_2", "is not a number"),
])
def test_bad_cell_names_line_and_column(tmp_path, row, where, what):
    """Lines are counted from 1 in the file, header and comment lines included."""
    path = csv_file(tmp_path, f"# robot_name: \"x\"\n{HEADER}\n0,1,1,0,0\n1,1,1,0,0\n{row}\n3,1,1,0,0\n")
    assert_error(read_error(path), path, where, what)


def test_bad_truth_cell(tmp_path):
    log = make_log(2, 3, truth=True, nan=False, metadata={})
    write_csv(log, tmp_path / "x.csv")
    lines = (tmp_path / "x.csv").read_text().splitlines()
    cells = lines[-2].split(",")
    cells[columns(2, "current", True).index("true_tension_2")] = "nan"
    lines[-2] = ",".join(cells)
    path = csv_file(tmp_path, "\n".join(lines) + "\n", "bad.csv")
    assert_error(read_error(path), path, f"line {len(lines) - 1}, column true_tension_2", "is missing")


@pytest.mark.parametrize("comment, what", [
    ("# motor_names: [\"a\"]", "line 1, key motor_names: 1 motor names for 2 motors"),
    ("# motor_names: a, b", "line 1, key motor_names: motor_names is not a JSON list of strings"),
    ("# t0_ns: -5", "line 1, key t0_ns"),
    ("# t0_ns: 1.5", "line 1, key t0_ns"),
    ("# format_version: \"3\"", "line 1, key format_version: unsupported format_version '3'"),
    ("# format_version: one", "line 1, key format_version: format_version 'one' is not a version number"),
    ("# effort_kind: \"torque\"", "line 1, key effort_kind: effort_kind 'torque' but the columns are current_i"),
])
def test_bad_metadata_comment(tmp_path, comment, what):
    path = csv_file(tmp_path, f"{comment}\n{HEADER}\n0,1,1,0,0\n")
    assert_error(read_error(path), path, what)


def test_duplicate_metadata_key(tmp_path):
    path = csv_file(tmp_path, f"# seed: \"1\"\n# other: \"x\"\n# seed: \"2\"\n{HEADER}\n0,1,1,0,0\n")
    assert_error(read_error(path), path, "line 3", "'seed' given twice \\(first on line 1\\)")


def test_comment_that_is_not_utf8(tmp_path):
    path = tmp_path / "x.csv"
    path.write_bytes(b"# note: caf\xe9\n" + HEADER.encode() + b"\n0,1,1,0,0\n")
    assert_error(read_error(path), path, "line 1", "not UTF-8")


# ------------------------------------------------------------------------------------------ fuzzing

@pytest.fixture(scope="module")
def small_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("csv") / "small.csv"
    write_csv(make_log(2, 4, truth=True, metadata={"k": "v\nw"}), path)
    return path.read_bytes()


@settings(FAST, max_examples=100)
@given(data=st.data())
def test_mutated_files_only_raise_input_errors(tmp_path, data, small_csv):
    blob = bytearray(small_csv)
    alphabet = st.sampled_from(list(b'0123456789.,-+eE\n\r #:"[]{}nafit_') + [0, 0xFF, 0xC3])
    for _ in range(data.draw(st.integers(1, 5))):
        if not blob:
            break
        pos = data.draw(st.integers(0, len(blob) - 1))
        op = data.draw(st.sampled_from(["set", "insert", "delete", "truncate"]))
        if op == "set":
            blob[pos] = data.draw(alphabet)
        elif op == "insert":
            blob[pos:pos] = bytes(data.draw(st.lists(alphabet, min_size=1, max_size=6)))
        elif op == "delete":
            del blob[pos:pos + data.draw(st.integers(1, 9))]
        else:
            del blob[pos:]
    path = tmp_path / "m.csv"
    path.write_bytes(bytes(blob))
    try:
        log = read_log(path)
    except InputError:
        return
    assert np.isfinite(log.t).all() and np.isfinite(log.effort).all() and not np.isinf(log.theta).any()


@settings(FAST, max_examples=100)
@given(text=st.text(alphabet=st.sampled_from(list("t,theta_1current_2# :\n0123456789.e-nai\"")), max_size=200))
def test_random_text_only_raises_input_errors(tmp_path, text):
    path = tmp_path / "r.csv"
    path.write_text(text, encoding="utf-8")
    try:
        read_log(path)
    except InputError:
        pass


def test_a_row_longer_than_a_parse_block_is_refused_as_it_is_read(tmp_path):
    """A 10 MB row (the parser reads 4 MB blocks) is refused from the bytes streaming past, before pyarrow holds
    it (pyarrow 15 crashed the process on a 250 MB row): one line naming its line number, the size known so far."""
    from pathlib import Path

    from cdpr_cli.limits import max_row_bytes

    src = (Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.csv").read_bytes()
    i = src.index(b"\nt,") + 1
    j = src.index(b"\n", i) + 1
    rows = src[j:].split(b"\n")
    header_line = src[:j].count(b"\n")
    path = tmp_path / "long_row.csv"
    path.write_bytes(src[:j] + b"\n".join(rows[:1000]) + b"\n" + b"1," * 5_000_000 + b"1\n" + b"\n".join(rows[1000:]))
    with pytest.raises(LogFormatError) as err:
        read_log(path)
    width = src[i:j].count(b",") + 1
    msg = str(err.value)
    assert msg.startswith(f"{path}: line {header_line + 1001}: line is at least "), msg
    assert f"bytes, more than the {max_row_bytes(width)} a row of {width} columns may be" in msg and "\n" not in msg


# ------------------------------------------------------------------------------------------ two halves at once
def _spy_halves(monkeypatch) -> list:
    """The results of csv_native._read_halves during the test (None: it gave up, the one-pass read followed)."""
    seen: list = []
    real = csv_native._read_halves

    def spy(*args):
        seen.append(real(*args))
        return seen[-1]

    monkeypatch.setattr(csv_native, "_HALVES_MIN", 1)
    monkeypatch.setattr(csv_native, "_read_halves", spy)
    return seen


def test_two_halves_give_the_one_pass_arrays(tmp_path, monkeypatch):
    log = make_log(n=4, N=5000, truth=True, seed=3)
    path = tmp_path / "log.csv"
    write_csv(log, path)
    one = read_csv(path)
    seen = _spy_halves(monkeypatch)
    two = read_csv(path)
    assert len(seen) == 1 and seen[0] is not None  # the halves were read, not the one-pass fallback
    assert_same_log(two, one)


@pytest.mark.parametrize("damage, where, what, fallback", [  # fallback: pyarrow refuses the half, one pass follows
    (lambda rows: rows[:-2] + [rows[-2].replace(",", ",x", 1)] + rows[-1:], "line 410, column theta_1",
     "is not a number", True),
    (lambda rows: rows[:-3] + [""] + rows[-3:], "line 409", "empty line inside the data", False),
])
def test_a_bad_row_in_the_second_half_is_reported_as_in_one_pass(tmp_path, monkeypatch, damage, where, what,
                                                                  fallback):
    log = make_log(n=2, N=400, seed=4)
    path = tmp_path / "log.csv"
    write_csv(log, path)
    text = path.read_text(encoding="utf-8")
    head, _, body = text.partition("\nt,")
    rows = ("t," + body).split("\n")
    path.write_text(head + "\n" + "\n".join(damage(rows)), encoding="utf-8", newline="")
    one = read_error(path)
    seen = _spy_halves(monkeypatch)
    two = read_error(path)
    assert len(seen) == 1 and (seen[0] is None) == fallback and str(two) == str(one)
    assert what in str(two) and where in str(two)


def test_a_lone_carriage_return_falls_back_to_one_pass(tmp_path, monkeypatch):
    """pyarrow ends a line at a lone CR too: the first half then has more rows than newlines, so the second
    half's place is wrong, and the halves are dropped for the one-pass read."""
    path = csv_file(tmp_path, HEADER + "\n" + "0.0,1,2,3,4\r0.5,1,2,3,4\n" + "".join(
        f"{k},1,2,3,4\n" for k in range(1, 40)))
    one = read_csv(path)
    seen = _spy_halves(monkeypatch)
    two = read_csv(path)
    assert seen == [None]
    assert_same_log(two, one)
