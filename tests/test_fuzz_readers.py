"""Fuzzing of every registered reader: whatever the bytes, a reader raises a one-line CdprError or returns a valid Log.

For each name of :func:`cdpr_cli.ingest.reader_names` there is a small valid file (a few samples, so that a
mutation lands in structure rather than in bulk data); hypothesis flips, inserts, deletes and truncates its
bytes, or writes random bytes behind the format's first bytes, and reads the result through the registry,
both with the format forced and by content detection. A file that still reads must be a Log that the
formats could have produced: finite times, no infinite angle, finite efforts and truth, consistent shapes,
distinct motor names. Anything else (a numpy/zstd/mcap/pandas exception, a two-line message, a warning
from a library) is a bug.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from legacy_mcap import write_legacy_mcap
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from ros2_bags import T0_NS, write_bag_dir, write_joint_states

from cdpr_cli.errors import CdprError, CdprWarning
from cdpr_cli.ingest import ReadOptions, read_log, reader_names, write_log
from cdpr_cli.log import Log, Truth
from cdpr_cli.schemas_util import load_schema

FUZZ = settings(derandomize=True, deadline=None, max_examples=300,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
MAGIC = b"\x89MCAP0\r\n"


def _tiny_log(truth: bool) -> Log:
    t = np.array([0.0, 0.001, 0.002, 0.0035, 0.004])
    theta = np.array([[0.1, -0.2, 0.3], [0.11, np.nan, 0.31], [0.12, -0.22, 0.32], [0.13, -0.23, 0.33],
                      [0.14, -0.24, 0.34]])
    effort = np.array([[1.0, 2.0, 3.0], [1.1, 2.1, 3.1], [-0.0, 2.2, 3.2], [1.3, 2.3, 3.3], [1.4, 2.4, 3.4]])
    tr = None
    if truth:
        tr = Truth(p=np.ones((5, 3)) * 0.5, v=np.zeros((5, 3)), theta=np.full((5, 3), 0.2), omega=np.ones((5, 3)),
                   tension=np.full((5, 3), 20.0))
    return Log(t=t, theta=theta, effort=effort, effort_kind="current", t0_ns=1_700_000_000_000_000_000, truth=tr,
               motor_names=("m1", "m2", "m3"), robot_name="tiny", metadata={"note": "fuzz base"})


def _raw_mcap(path: Path) -> None:
    """A cdpr MCAP log without CRCs or compression: mutations reach the record and JSON parsers."""
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE, enable_crcs=False, enable_data_crcs=False, chunk_size=400)
        w.start(profile="", library="fuzz")
        w.add_metadata("cdpr", {"format_version": "1", "motor_names": '["a","b"]', "t0_ns": "0"})
        sid = w.register_schema("cdpr.MotorState", "jsonschema", json.dumps(load_schema("mcap_motor_state")).encode())
        cid = w.register_channel("/cdpr/motors", "json", sid)
        for i in range(4):
            ns = 10**9 + i * 10**6
            msg = {"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "theta": [0.1 * i, None], "torque": [1, 2.5]}
            w.add_message(cid, ns, json.dumps(msg).encode(), ns, sequence=i)
        w.finish()


def _without_crcs(src: Path, dst: Path) -> None:
    """``src`` rewritten record for record without CRCs or compression (mutations then reach the batch decoder)."""
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        w = Writer(out, compression=CompressionType.NONE, enable_crcs=False, enable_data_crcs=False, chunk_size=300)
        w.start(profile="", library="fuzz")
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in cids:
                cids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sids[schema.id])
            w.add_message(cids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()


@pytest.fixture(scope="module")
def bases(tmp_path_factory) -> dict[str, list[tuple[bytes, str, ReadOptions | None]]]:
    """Per reader: valid small files (bytes, file suffix, reader options)."""
    d = tmp_path_factory.mktemp("fuzz-bases")
    write_log(_tiny_log(True), d / "a.mcap")
    _raw_mcap(d / "raw.mcap")
    write_legacy_mcap(_tiny_log(True), d / "both.mcap", layout="both", batch_size=2)  # batches and samples, must agree
    _without_crcs(d / "both.mcap", d / "both_raw.mcap")
    write_log(_tiny_log(True), d / "a.csv")
    (d / "mapped.csv").write_text("time_ms;enc1;enc2;i1;i2\n0;1,5;2;0,1;0,2\n1;1,6;;0,1;0,2\n2,5;1,7;2,1;0,1;0,3\n",
                                  encoding="utf-8")
    mapped = ReadOptions(columns=(("t", "time_ms"), ("theta_1", "enc1"), ("theta_2", "enc2"), ("current_1", "i1"),
                                  ("current_2", "i2")), time_unit="ms", angle_unit="deg")
    stamps = [T0_NS + k * 1_000_000 for k in range(6)]
    theta = np.arange(18.0).reshape(6, 3) / 10
    write_joint_states(d / "b.mcap", stamps, ["j1", "j2", "j3"], theta, theta + 1, chunk_size=200)
    files = {
        "mcap": [(d / "a.mcap", None), (d / "raw.mcap", None), (d / "both.mcap", None), (d / "both_raw.mcap", None)],
        "csv": [(d / "a.csv", None), (d / "mapped.csv", mapped)],
        "ros2": [(d / "b.mcap", None)],
    }
    out = {}
    for name, items in files.items():
        out[name] = []
        for path, opts in items:
            log = read_log(path, fmt=name, options=opts)  # the bases really are valid logs
            assert log.n_samples >= 3
            out[name].append((path.read_bytes(), path.suffix, opts))
    return out


def test_every_registered_reader_has_a_base(bases):
    assert set(reader_names()) <= set(bases), "a new reader needs a fuzzing base here"


def check_valid_log(log: Log) -> None:
    """What every reader promises about a Log it returns."""
    assert isinstance(log, Log)
    N, n = log.theta.shape
    assert N >= 1 and n >= 1
    assert log.t.shape == (N,) and log.effort.shape == (N, n)
    assert np.isfinite(log.t).all()
    assert not np.isinf(log.theta).any()
    assert np.isfinite(log.effort).all()
    assert log.effort_kind in ("current", "torque")
    assert isinstance(log.t0_ns, int) and 0 <= log.t0_ns < 2**64
    assert len(log.motor_names) == n and len(set(log.motor_names)) == n
    assert all(isinstance(s, str) for s in log.motor_names) and isinstance(log.robot_name, str)
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in log.metadata.items())
    if log.truth is not None:
        for key, width in (("p", 3), ("v", 3), ("theta", n), ("omega", n), ("tension", n)):
            arr = getattr(log.truth, key)
            assert arr.shape == (N, width) and np.isfinite(arr).all(), key


def read_only_cdpr_errors(path: Path, fmt: str | None, options: ReadOptions | None) -> None:
    """Read ``path``: a CdprError with a one-line message naming the file, or a valid Log; no library warning."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            log = read_log(path, fmt=fmt, options=options)
        except CdprError as err:
            text = str(err)
            assert "\n" not in text and "\r" not in text, text
            assert str(path) in text or str(path.parent) in text, text
        else:
            check_valid_log(log)
    others = [w for w in caught if not issubclass(w.category, CdprWarning)]
    assert not others, f"{others[0].category.__name__}: {others[0].message}"


def mutate(data, blob: bytes) -> bytes:
    out = bytearray(blob)
    for _ in range(data.draw(st.integers(1, 4), label="mutations")):
        if not out:
            break
        k = data.draw(st.integers(0, len(out) - 1), label="at")
        op = data.draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "zero"]), label="op")
        if op == "flip":
            out[k] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "set":
            out[k] = data.draw(st.sampled_from([0, 0x0A, 0x2C, 0x3B, 0x2E, 0x22, 0x30, 0x39, 0x65, 0x6E, 0x7F, 0xFF]))
        elif op == "insert":
            out[k:k] = data.draw(st.binary(min_size=1, max_size=12))
        elif op == "delete":
            del out[k:k + data.draw(st.integers(1, 16))]
        elif op == "truncate":
            del out[k:]
        else:
            out[k:k + 8] = b"\xff" * 8 if data.draw(st.booleans()) else b"\0" * 8
    return bytes(out)


@pytest.mark.parametrize("name", reader_names())
@FUZZ
@given(data=st.data())
def test_mutated_valid_files(tmp_path, bases, name, data):
    blob, suffix, options = bases[name][data.draw(st.integers(0, len(bases[name]) - 1), label="base")]
    path = tmp_path / f"m{suffix}"
    path.write_bytes(mutate(data, blob))
    read_only_cdpr_errors(path, name, options)
    read_only_cdpr_errors(path, None, options)  # by content (the mutation may make it look like another format)


_PREFIXES = {"mcap": [MAGIC, b""], "csv": [b"t,theta_1,current_1\n", b"# t0_ns: 5\nt,theta_1,torque_1\n0,"],
             "ros2": [MAGIC + b"\x01\x12\x00\x00\x00\x00\x00\x00\x00\x04\x00\x00\x00ros2\x00\x00\x00\x00", b""]}


@pytest.mark.parametrize("name", reader_names())
@FUZZ
@given(data=st.data())
def test_random_bytes(tmp_path, name, data):
    prefix = data.draw(st.sampled_from(_PREFIXES.get(name, [b""])), label="prefix")
    tail = data.draw(st.one_of(st.binary(max_size=400),
                               st.text(alphabet="0123456789.,;-+eE\n naitf#:\"", max_size=200).map(str.encode)))
    path = tmp_path / f"r.{'csv' if name == 'csv' else 'mcap'}"
    path.write_bytes(prefix + tail)
    read_only_cdpr_errors(path, name, None)
    read_only_cdpr_errors(path, None, None)


@pytest.fixture(scope="module")
def bag_metadata(tmp_path_factory) -> tuple[bytes, bytes]:
    """metadata.yaml and the data file of a valid rosbag2 directory."""
    stamps = [T0_NS + k * 1_000_000 for k in range(5)]
    theta = np.arange(15.0).reshape(5, 3) / 10
    bag = write_bag_dir(tmp_path_factory.mktemp("bag") / "bag", stamps, ["j1", "j2", "j3"], theta, theta + 1)
    assert read_log(bag).n_samples == 5
    return (bag / "metadata.yaml").read_bytes(), (bag / "bag_0.mcap").read_bytes()


@FUZZ
@given(data=st.data())
def test_mutated_rosbag2_metadata(tmp_path, bag_metadata, data):
    """A rosbag2 directory whose metadata.yaml is damaged (YAML structure, file names, storage, compression)."""
    yaml_bytes, mcap_bytes = bag_metadata
    bag = tmp_path / "bag"
    bag.mkdir(exist_ok=True)
    (bag / "bag_0.mcap").write_bytes(mcap_bytes)
    (bag / "metadata.yaml").write_bytes(mutate(data, yaml_bytes))
    read_only_cdpr_errors(bag, None, None)
    read_only_cdpr_errors(bag / "metadata.yaml", "ros2", None)


# ------------------------------------------------------------------ regressions found by wider fuzzing runs

def _zeroed(blob: bytes, at: int, n: int = 8) -> bytes:
    return blob[:at] + b"\0" * n + blob[at + n:]


def test_ros2_damaged_zstd_frame_header(tmp_path, bases):
    """zstandard.frame_content_size raised ZstdError (a traceback) on a chunk whose frame header was zeroed."""
    blob = bases["ros2"][0][0]
    at = blob.index(b"(\xb5/\xfd")  # the first zstd frame
    path = tmp_path / "z.mcap"
    path.write_bytes(_zeroed(blob, at))
    with pytest.raises(CdprError, match="zstd frame header is damaged"):
        read_log(path, fmt="ros2")


def test_mapped_csv_header_with_a_bare_carriage_return(tmp_path, bases):
    """csv.reader raised _csv.Error ('new-line character seen in unquoted field'): a traceback."""
    blob, _, options = bases["csv"][1]
    path = tmp_path / "cr.csv"
    path.write_bytes(b"\r" + blob)
    with pytest.raises(CdprError, match=r"line 1 \(header\): cannot parse the header"):
        read_log(path, options=options)


def test_ros2_corruption_is_named_without_python_exception_names(tmp_path, bases):
    """'corrupt MCAP file (UnicodeDecodeError: 'utf-8' codec can't decode byte 0xff ...)' said nothing to a user."""
    blob = bytearray(bases["ros2"][0][0])
    path = tmp_path / "c.mcap"
    bad = bytearray(blob)
    bad[blob.rindex(b"/joint_states") + 3] = 0xFF  # the topic name of the summary's channel record
    path.write_bytes(bytes(bad))
    with pytest.raises(CdprError, match=r"c\.mcap: corrupt MCAP file: a record's text .* is not UTF-8$"):
        read_log(path, fmt="ros2")
    bad = bytearray(blob)
    bad[blob.index(b"(\xb5/\xfd") + 12] ^= 0x55  # inside the first zstd frame
    path.write_bytes(bytes(bad))
    with pytest.raises(CdprError, match=r"c\.mcap: chunk 1 \(log_time .*\): corrupt MCAP chunk: its zstd "
                       r"data cannot be decompressed"):
        read_log(path, fmt="ros2")


@pytest.mark.parametrize(("body", "expect"), [
    (b'0;1,5;2;",1;0,2\n1;1,6;;0,1;0,2\n', r"line 2: cannot split the line \(.*an unclosed quote"),
    (b"0;1,5;2;0,1\n1;1,6;2;0,1\n", r"line 2: 4 fields, the header has 5$"),
    (b"0;1,5;2;0,1;0,2\n1;1,6;\xff;0,1;0,2\n", r"line 3: line is not UTF-8 text$"),
])
def test_mapped_csv_rows_pandas_refuses_are_named_by_line(tmp_path, bases, body, expect):
    """These were 'cannot parse the rows (Error tokenizing data. C error: EOF inside string ...)', no line."""
    _, _, options = bases["csv"][1]
    path = tmp_path / "rows.csv"
    path.write_bytes(b"time_ms;enc1;enc2;i1;i2\n" + body)
    with pytest.raises(CdprError, match=expect):
        read_log(path, options=options)


_CELL = st.one_of(st.integers(-(2**70), 2**70).map(str), st.floats(allow_nan=False, allow_infinity=False).map(repr),
                  st.sampled_from(["0", "1e308", "-1e308", "9223372036854775807", "18446744073709551615", "1e-320"]))


@FUZZ
@given(data=st.data())
def test_mapped_csv_any_units_and_magnitudes(tmp_path, data):
    """Every time and angle unit on extreme cells: a Log with finite t, no infinite angle and t0_ns in [0, 2**64),
    or a one-line error (an epoch tick beyond int64 gave OverflowError, 1e30 s since the epoch a t0_ns of 1e39,
    a tiny --counts-per-rev infinite angles)."""
    from cdpr_cli.ingest.options import TIME_UNITS

    rows = data.draw(st.lists(st.tuples(_CELL, _CELL, _CELL), min_size=1, max_size=4))
    unit = data.draw(st.sampled_from(sorted(TIME_UNITS)))
    angle = data.draw(st.sampled_from(["rad", "deg", "counts"]))
    cpr = (data.draw(st.sampled_from([1.0, 600.0, float(1 << 32)])),) if angle == "counts" else None
    path = tmp_path / "u.csv"
    path.write_text("time,a,i\n" + "".join(f"{t},{a},{i}\n" for t, a, i in rows), encoding="utf-8")
    options = ReadOptions(columns=(("t", "time"), ("theta_1", "a"), ("current_1", "i")), time_unit=unit,
                          angle_unit=angle, counts_per_rev=cpr)
    read_only_cdpr_errors(path, None, options)


@pytest.mark.parametrize("cpr", [1e-320, 0.5, 0.0, -600.0, 1e300, 2.0**32 + 1, math.nan, math.inf])
def test_counts_per_rev_out_of_its_range_is_refused_with_the_range(cpr):
    """1e-320 made 2π/c infinite; 1e300 made every angle 0 and an estimate of nothing (exit 0)."""
    expect = f"--counts-per-rev: must be numbers from 1 to 4.29497e+09 (counts per motor revolution), got {cpr:g}"
    with pytest.raises(CdprError, match=f"^{re.escape(expect)}$"):
        ReadOptions(angle_unit="counts", counts_per_rev=(600.0, cpr))


@pytest.mark.parametrize(("unit", "cells", "angle", "expect"), [
    ("epoch_ns", ["99999999999999999999", "1"], "rad", r"line 2, column time \(t\): epoch time '99999999999999999999' "
                                                       r"is beyond the range of 64-bit ticks"),
    ("epoch", ["1e30", "1e30"], "rad", r"line 2, column time \(t\): epoch time '1e30' is after 2554"),
    ("epoch", ["5", "-1"], "rad", r"line 3, column time \(t\): epoch time '-1' is before 1970"),
    ("s", ["0", "1"], "counts", r"line 2, column a \(theta_1\): a = 1e\+308 counts is beyond the range of a float"),
])
def test_mapped_csv_out_of_range_times_and_angles(tmp_path, unit, cells, angle, expect):
    path = tmp_path / "r.csv"
    path.write_text("time,a,i\n" + "".join(f"{t},1e308,0\n" for t in cells), encoding="utf-8")
    options = ReadOptions(columns=(("t", "time"), ("theta_1", "a"), ("current_1", "i")), time_unit=unit,
                          angle_unit=angle, counts_per_rev=(1.0,) if angle == "counts" else None)
    with pytest.raises(CdprError, match=expect):
        read_log(path, options=options)


def test_ros2_log_time_fallback_beyond_int64(tmp_path):
    """Zero stamps fall back to log_time; one at or past 2**63 ns became a negative t0_ns through the int64 view."""
    theta = np.arange(9.0).reshape(3, 3)
    path = write_joint_states(tmp_path / "late.mcap", [0, 0, 0], ["a", "b", "c"], theta, theta,
                              log_times=[2**63 + 5, 2**63 + 6, 2**63 + 7])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CdprWarning)
        with pytest.raises(CdprError, match=r"/joint_states message 1: log_time 9223372036854775813 ns is after 2262"):
            read_log(path)


def test_ros2_message_without_joints(tmp_path):
    """An empty name[] gave a Log with 0 motors, which no writer accepts (estimate then blamed the robot file)."""
    path = write_joint_states(tmp_path / "none.mcap", [T0_NS + k * 10**6 for k in range(3)], [], np.zeros((3, 0)),
                              np.zeros((3, 0)), other_topics=())
    with pytest.raises(CdprError, match=r"/joint_states message 1 \(stamp .*\): the message names no joints"):
        read_log(path)
