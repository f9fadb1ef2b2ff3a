"""MCAP-JSON logs: bit-exact round trips, what the file holds, and a clear error for every bad input."""

from __future__ import annotations

import io
import json

import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from legacy_mcap import write_legacy_mcap
from mcap.reader import make_reader
from mcap.records import Footer
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from test_ingest_common import T0_NS, assert_error, assert_same_log, make_log

from cdpr_cli.errors import InputError, LogFormatError
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.ingest.mcap_json import read_mcap, write_mcap
from cdpr_cli.log import Log, Truth
from cdpr_cli.schemas_util import load_schema

FAST = settings(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def motor_msg(ns: int, theta=(0.1, 0.2, 0.3), effort=(1.0, 2.0, 3.0), key: str = "current", **extra) -> bytes:
    doc = {"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "theta": list(theta), key: list(effort)}
    doc.update(extra)
    return json.dumps(doc).encode()


def truth_msg(ns: int, n: int = 3, **override) -> bytes:
    doc = {"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "p": [0.0, 0.1, 0.2], "v": [0.0, 0.0, 0.0],
           "theta": [0.5] * n, "omega": [0.0] * n, "tension": [10.0] * n}
    doc.update(override)
    return json.dumps(doc).encode()


def craft(path, motors=None, truth=None, *, metadata=None, motor_schema="cdpr.MotorState",
          schema_encoding=SchemaEncoding.JSONSchema, message_encoding=MessageEncoding.JSON, other_topic=False,
          compression=CompressionType.ZSTD, crcs=True, n_msgs=5):
    """Write an MCAP file by hand (mcap's own writer), to build the bad files our writer never makes."""
    if motors is None:
        motors = [(T0_NS + i * 10**6, motor_msg(T0_NS + i * 10**6)) for i in range(n_msgs)]
    with open(path, "wb") as fh:
        w = Writer(fh, compression=compression, enable_crcs=crcs, enable_data_crcs=crcs)
        w.start()
        if metadata is not None:
            w.add_metadata("cdpr", metadata)
        if other_topic:
            sid = w.register_schema("foo.Bar", SchemaEncoding.JSONSchema, b"{}")
            cid = w.register_channel("/other", MessageEncoding.JSON, sid)
            w.add_message(cid, T0_NS, b"{}", T0_NS)
        if motors != "no channel":
            sid = w.register_schema(motor_schema, schema_encoding,
                                    json.dumps(load_schema("mcap_motor_state")).encode())
            cid = w.register_channel("/cdpr/motors", message_encoding, sid)
            for ns, data in motors:
                w.add_message(cid, ns, data, ns)
        if truth is not None:
            sid = w.register_schema("cdpr.Truth", SchemaEncoding.JSONSchema, json.dumps(load_schema("mcap_truth"))
                                    .encode())
            cid = w.register_channel("/cdpr/truth", MessageEncoding.JSON, sid)
            for ns, data in truth:
                w.add_message(cid, ns, data, ns)
        w.finish()
    return path


# ------------------------------------------------------------------------------------------ round trips

@pytest.mark.parametrize("n", [3, 4, 5])
@pytest.mark.parametrize("effort_kind", ["current", "torque"])
@pytest.mark.parametrize("truth", [False, True])
def test_round_trip_is_bit_exact(tmp_path, n, effort_kind, truth):
    log = make_log(n, 60, effort_kind=effort_kind, truth=truth, seed=n)
    path = tmp_path / "log.mcap"
    write_log(log, path)
    back = read_log(path)
    assert_same_log(back, log)
    assert back.source == str(path)


def test_file_is_standard_foxglove_cdr_mcap(tmp_path):
    """Any MCAP tool can read it: ros2msg schemas, CDR messages the library's decoder reads, CRCs and LZ4 on."""
    from mcap_ros2.decoder import DecoderFactory

    log = make_log(4, 30, truth=True)
    path = tmp_path / "log.mcap"
    write_mcap(log, path)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == ""
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {"lz4"}
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {"cdpr/msg/MotorState", "cdpr/msg/Truth"}
        assert {s.encoding for s in schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        (meta,) = [m for m in reader.iter_metadata() if m.name == "cdpr"]
        count = {"/cdpr/motors": 0, "/cdpr/truth": 0}
        for _, channel, msg, dec in reader.iter_decoded_messages(log_time_order=False):
            k = count[channel.topic]
            count[channel.topic] += 1
            assert msg.log_time == msg.publish_time == T0_NS + round(log.t[k] * 1e9)
            if channel.topic == "/cdpr/motors":
                np.testing.assert_array_equal(np.array(dec.theta), log.theta[k])
                np.testing.assert_array_equal(np.array(dec.current), log.effort[k])
            else:
                np.testing.assert_array_equal(np.array(dec.tension), log.truth.tension[k])
        assert count == {"/cdpr/motors": 30, "/cdpr/truth": 30}
    jsonschema.Draft202012Validator(load_schema("mcap_metadata")).validate(meta.metadata)
    assert meta.metadata["format_version"] == "1.2"
    assert json.loads(meta.metadata["motor_names"]) == list(log.motor_names)
    assert json.loads(meta.metadata["units"])["current"] == "A"
    assert meta.metadata["robot_toml"] == log.metadata["robot_toml"]


def test_nan_theta_is_written_as_json_null_and_read_back(tmp_path):
    log = make_log(3, 5, nan=False)
    theta = log.theta.copy()
    theta[2, 1] = np.nan
    path = tmp_path / "x.mcap"
    write_legacy_mcap(Log(t=log.t, theta=theta, effort=log.effort), path, layout="samples")  # format 1.0
    with open(path, "rb") as fh:
        docs = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages()]
    assert docs[2]["theta"][1] is None and None not in docs[1]["theta"]
    back = read_mcap(path)
    assert np.isnan(back.theta[2, 1]) and np.isnan(back.theta).sum() == 1


def test_times_are_quantised_to_the_nanosecond(tmp_path):
    """Times off the 1 ns grid come back within 0.5 ns; t[0] != 0 and t0_ns survive (metadata t0_ns)."""
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(-2.0, 50.0, 200))
    log = Log(t=t, theta=rng.normal(size=(200, 3)), effort=rng.normal(size=(200, 3)), t0_ns=T0_NS)
    path = tmp_path / "x.mcap"
    write_mcap(log, path)
    back = read_mcap(path)
    assert back.t0_ns == T0_NS
    assert np.max(np.abs(back.t - t)) <= 0.5e-9 + 4 * np.spacing(50.0)
    assert np.array_equal(back.theta, log.theta)


def test_without_cdpr_metadata_t0_is_the_first_log_time(tmp_path):
    """A file from another tool: no 'cdpr' record → default names, t0_ns = first log_time, t[0] = 0."""
    path = craft(tmp_path / "foreign.mcap", other_topic=True)
    log = read_mcap(path)
    assert log.t0_ns == T0_NS and log.t[0] == 0.0 and log.t[-1] == 4e-3
    assert log.motor_names == ("motor1", "motor2", "motor3") and log.robot_name == "" and log.metadata == {}
    assert log.effort_kind == "current" and not log.has_truth


def test_unchunked_uncompressed_files_are_read(tmp_path):
    path = tmp_path / "plain.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("cdpr.MotorState", "jsonschema", b"{}")
        cid = w.register_channel("/cdpr/motors", "json", sid)
        for i in range(3):
            w.add_message(cid, 10 + i, motor_msg(10 + i, key="torque"), 10 + i)
        w.finish()
    log = read_mcap(path)
    assert log.effort_kind == "torque" and log.n_samples == 3 and np.allclose(log.t, [0, 1e-9, 2e-9])


def test_times_going_backwards_are_kept_in_file_order(tmp_path):
    stamps = [T0_NS + k for k in (0, 5, 3, 9)]
    path = craft(tmp_path / "x.mcap", [(ns, motor_msg(ns, theta=(i, i, i))) for i, ns in enumerate(stamps)])
    log = read_mcap(path)
    assert np.array_equal(log.t * 1e9, [0, 5, 3, 9])
    assert np.array_equal(log.theta[:, 0], [0, 1, 2, 3])


@settings(FAST, max_examples=40)
@given(data=st.data())
def test_round_trip_property(tmp_path, data):
    n = data.draw(st.integers(1, 6))
    N = data.draw(st.integers(1, 25))
    finite = st.floats(allow_nan=False, allow_infinity=False)
    arr = lambda w, nan=False: np.array(data.draw(st.lists(st.lists(  # noqa: E731
        st.one_of(finite, st.just(np.nan)) if nan else finite, min_size=w, max_size=w), min_size=N, max_size=N)),
        dtype=float).reshape(N, w)
    steps = data.draw(st.lists(st.integers(0, 10**12), min_size=N, max_size=N))
    ns = np.cumsum(steps) - steps[0]
    truth = None
    if data.draw(st.booleans()):
        truth = Truth(p=arr(3), v=arr(3), theta=arr(n), omega=arr(n), tension=arr(n))
    keys = st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,12}", fullmatch=True).filter(
        lambda k: k not in {"format_version", "robot_name", "effort_kind", "motor_names", "units", "t0_ns"})
    log = Log(t=ns / 1e9, theta=arr(n, nan=True), effort=arr(n),
              effort_kind=data.draw(st.sampled_from(["current", "torque"])),
              t0_ns=data.draw(st.integers(0, 2**32 * 10**9 - 1 - int(ns[-1]))), truth=truth,  # MCAP's time range
              motor_names=tuple(data.draw(st.lists(st.text(max_size=8), min_size=n, max_size=n, unique=True))),
              robot_name=data.draw(st.text(max_size=10)),
              metadata=data.draw(st.dictionaries(keys, st.text(max_size=30), max_size=4)))
    path = tmp_path / "p.mcap"
    write_mcap(log, path)
    assert_same_log(read_mcap(path), log)


# ------------------------------------------------------------------------------------------ bad files

def test_empty_file(tmp_path):
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    assert_error(info.value, path, "file is empty")


@pytest.fixture(scope="module")
def small_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / "small.mcap"
    write_mcap(make_log(3, 4, truth=True, metadata={"k": "v"}), path)
    return path.read_bytes()


def test_truncated_file_at_any_length(tmp_path, small_file):
    path = tmp_path / "cut.mcap"
    for cut in [*range(1, len(small_file) - 64, 7), *range(len(small_file) - 64, len(small_file))]:
        path.write_bytes(small_file[:cut])
        with pytest.raises(LogFormatError) as info:
            read_mcap(path)
        assert_error(info.value, path, "truncated|bad magic|corrupt|CRC")


def test_every_flipped_byte_is_detected(tmp_path, small_file):
    """Every byte of the data section is covered by a CRC (chunks, DataEnd) or the magic: one flipped bit there
    is reported, never decoded. The summary section is only an index, which the mcap library does not
    CRC-check and cdpr does not read values from: a flip there is an error or reads back the same log."""
    path = tmp_path / "flip.mcap"
    path.write_bytes(small_file)
    good = read_mcap(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary_start = next(r for r in StreamReader(io.BytesIO(small_file[-37:]), skip_magic=True).records
                             if isinstance(r, Footer)).summary_start
        assert reader.get_summary() is not None and summary_start > 0
    for pos in range(len(small_file)):
        bad = bytearray(small_file)
        bad[pos] ^= 0x10
        path.write_bytes(bytes(bad))
        if pos < summary_start or pos >= len(small_file) - 8:
            with pytest.raises(LogFormatError) as info:
                read_mcap(path)
            assert_error(info.value, path, "CRC mismatch|magic|truncated|corrupt")
            continue
        try:
            log = read_mcap(path)
        except LogFormatError as exc:
            assert_error(exc, path, "truncated|corrupt|chunk|summary")
        else:
            assert_same_log(log, good)


def test_flipped_byte_names_the_crc(tmp_path, small_file):
    bad = bytearray(small_file)
    bad[small_file.index(b"lz4") + 40] ^= 0xFF  # inside the compressed chunk: lz4's own checksum finds it
    path = tmp_path / "x.mcap"
    path.write_bytes(bytes(bad))
    with pytest.raises(LogFormatError) as info:
        read_mcap(path)
    assert_error(info.value, path, "chunk CRC mismatch: the file is corrupt|lz4 data cannot be decompressed",
                 "chunk 1")


def test_missing_motor_channel(tmp_path):
    path = craft(tmp_path / "x.mcap", "no channel", other_topic=True)
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    assert_error(info.value, path, "no /cdpr/motors channel")


def test_channel_without_messages(tmp_path):
    path = craft(tmp_path / "x.mcap", [])
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    assert_error(info.value, path, "no messages on /cdpr/motors")


@pytest.mark.parametrize("kw, what", [
    ({"motor_schema": "foo.Motor"}, "schema 'foo.Motor' instead of 'cdpr.MotorState'"),
    ({"schema_encoding": "protobuf"}, "schema encoding 'protobuf' instead of 'jsonschema'"),
    ({"message_encoding": "cdr"}, "message encoding 'cdr' instead of 'json'"),
])
def test_wrong_schema_or_encoding(tmp_path, kw, what):
    path = craft(tmp_path / "x.mcap", **kw)
    with pytest.raises(LogFormatError) as info:
        read_mcap(path)
    assert_error(info.value, path, "channel /cdpr/motors has " + what)


NS2 = T0_NS + 2 * 10**6


@pytest.mark.parametrize("index, payload, what", [
    # the first message is validated with jsonschema ...
    (0, motor_msg(T0_NS, theta=("a", 0, 0)), r"theta\[0\]: 'a' is not of type"),
    (0, motor_msg(T0_NS, extra_key=1), "unknown key 'extra_key'"),
    (0, json.dumps({"timestamp": {"sec": 1, "nsec": 0}, "theta": [1.0]}).encode(), "exactly one of"),
    (0, motor_msg(T0_NS, torque=[1, 2, 3]), "exactly one of"),
    # ... the others with the structural checks, which name the message too
    (2, motor_msg(NS2, theta=(0, "x", 0)), r"theta\[1\] = \"x\" is not a number"),
    (2, motor_msg(NS2, theta=(0, True, 0)), r"theta\[1\] = true is not a number"),
    (2, motor_msg(NS2, effort=(0, None, 0)), r"current\[1\] = null is not a number"),
    (2, motor_msg(NS2, theta=(0, 0, 0, 0)), "theta has 4 values, expected 3"),
    (2, motor_msg(NS2, effort=(0, 0)), "current has 2 values, expected 3"),
    (2, motor_msg(NS2, key="torque"), "missing key 'current'"),
    (2, motor_msg(NS2, extra=[1]), "unexpected key 'extra'"),
    (2, b'{"timestamp":{"sec":0,"nsec":0},"theta":[1e400,0,0],"current":[0,0,0]}', r"theta\[0\] = inf is not finite"),
    (2, b'{"timestamp":{"sec":0,"nsec":0},"theta":[0,0,0],"current":[0,1' + b"0" * 400 + b',0]}',
     r"current\[1\] = .* is not finite"),
    (2, b'{"timestamp":{"sec":0,"nsec":0},"theta":[NaN,0,0],"current":[0,0,0]}', "non-standard JSON constant NaN"),
    (2, b'{"timestamp":{"sec":0,"nsec":-1},"theta":[0,0,0],"current":[0,0,0]}', r"timestamp\.nsec = -1"),
    (2, b'{"timestamp":{"sec":0},"theta":[0,0,0],"current":[0,0,0]}', "timestamp is not an object"),
    (2, b'{"timestamp":1,"theta":[0,0,0],"current":[0,0,0]}', "timestamp is not an object"),
    (2, b"[1, 2]", "message is a JSON list, not an object"),
    (2, b'{"timestamp": ', "message is not valid JSON"),
    (2, b'{"theta": "\xff"}', "message is not valid JSON"),
    (2, b"[" * 100000, "message is not valid JSON"),
])
def test_bad_message_names_message_and_log_time(tmp_path, index, payload, what):
    motors = [(T0_NS + i * 10**6, motor_msg(T0_NS + i * 10**6)) for i in range(5)]
    motors[index] = (motors[index][0], payload)
    path = craft(tmp_path / "x.mcap", motors)
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    assert_error(info.value, path, rf"/cdpr/motors message {index + 1} \(log_time {motors[index][0]}\)", what)


def test_messages_with_whitespace_are_accepted(tmp_path):
    motors = [(T0_NS + i, b"  " + motor_msg(T0_NS + i) + b"\n") for i in range(3)]
    assert read_mcap(craft(tmp_path / "x.mcap", motors)).n_samples == 3


def _truth_case(tmp_path, truth):
    path = craft(tmp_path / "x.mcap", truth=truth)
    with pytest.raises(LogFormatError) as info:
        read_mcap(path)
    return info.value, path


def test_truth_messages_must_pair_with_motor_messages(tmp_path):
    stamps = [T0_NS + i * 10**6 for i in range(5)]
    err, path = _truth_case(tmp_path, [(ns, truth_msg(ns)) for ns in stamps[:4]])
    assert_error(err, path, "4 /cdpr/truth messages for 5 /cdpr/motors messages")
    shifted = [*stamps[:3], stamps[3] + 1, stamps[4]]
    err, path = _truth_case(tmp_path, [(ns, truth_msg(ns)) for ns in shifted])
    assert_error(err, path, rf"/cdpr/truth message 4 \(log_time {stamps[3] + 1}\)", "differs")
    err, path = _truth_case(tmp_path, [(ns, truth_msg(ns, n=4 if i == 1 else 3)) for i, ns in enumerate(stamps)])
    assert_error(err, path, r"/cdpr/truth message 2 \(log_time", "theta has 4 values, expected 3")
    err, path = _truth_case(tmp_path, [(ns, truth_msg(ns, n=2)) for ns in stamps])
    assert_error(err, path, r"/cdpr/truth message 1 ", "theta has 2 values, expected 3")
    err, path = _truth_case(tmp_path, [(ns, truth_msg(ns, p=[0, 0])) for ns in stamps])
    assert_error(err, path, r"/cdpr/truth message 1 .*key p", "too short")


@pytest.mark.parametrize("meta, what", [
    ({"robot_name": "x"}, "'format_version' is missing"),
    ({"format_version": "2"}, "key format_version"),
    ({"format_version": "1", "effort_kind": "torque"}, "effort_kind is 'torque' but /cdpr/motors messages carry"),
    ({"format_version": "1", "motor_names": '["a", "b"]'}, "2 motor names for 3 motors"),
    ({"format_version": "1", "motor_names": "[a, b"}, "key motor_names: value is not valid JSON"),
    ({"format_version": "1", "motor_names": '["a", "a", "b"]'}, "duplicates"),
    ({"format_version": "1", "t0_ns": "soon"}, "key t0_ns"),
])
def test_bad_metadata_record(tmp_path, meta, what):
    path = craft(tmp_path / "x.mcap", metadata=meta)
    with pytest.raises(LogFormatError) as info:
        read_mcap(path)
    assert_error(info.value, path, "metadata record 'cdpr'", what)


def test_unsupported_format_version_has_a_hint(tmp_path):
    path = craft(tmp_path / "x.mcap", metadata={"format_version": "2.0"})
    with pytest.raises(LogFormatError, match="unsupported format_version '2.0'.*upgrade cdpr"):
        read_mcap(path)


def test_writer_refuses_times_mcap_cannot_hold(tmp_path):
    log = make_log(3, 5, t0_ns=0)
    shifted = Log(t=log.t - 1.0, theta=log.theta, effort=log.effort, t0_ns=0)
    path = tmp_path / "x.mcap"
    with pytest.raises(InputError) as info:
        write_mcap(shifted, path)
    assert_error(info.value, path, "outside", "sample 1")
    assert not path.exists()


# ------------------------------------------------------------------------------------------ fuzzing

def _only_input_errors(path, blob):
    path.write_bytes(blob)
    try:
        read_log(path)
    except InputError:
        pass


@settings(FAST, max_examples=100)
@given(blob=st.binary(max_size=600))
def test_random_bytes_with_mcap_magic(tmp_path, blob):
    _only_input_errors(tmp_path / "r.mcap", b"\x89MCAP0\r\n" + blob)


@pytest.fixture(scope="module")
def unprotected_file(tmp_path_factory):
    """No CRCs, no compression: mutations reach the record and message parsers instead of the CRC check."""
    stamps = [T0_NS + i * 10**6 for i in range(4)]
    path = tmp_path_factory.mktemp("raw") / "raw.mcap"
    craft(path, [(ns, motor_msg(ns)) for ns in stamps], [(ns, truth_msg(ns)) for ns in stamps],
          metadata={"format_version": "1", "motor_names": '["a","b","c"]'}, compression=CompressionType.NONE,
          crcs=False)
    return path.read_bytes()


@settings(FAST, max_examples=100)
@given(data=st.data())
def test_mutated_files_only_raise_input_errors(tmp_path, data, small_file, unprotected_file):
    blob = bytearray(data.draw(st.sampled_from([small_file, unprotected_file])))
    for _ in range(data.draw(st.integers(1, 4))):
        if not blob:
            break
        pos = data.draw(st.integers(0, len(blob) - 1))
        op = data.draw(st.sampled_from(["set", "insert", "delete", "truncate"]))
        if op == "set":
            blob[pos] = data.draw(st.integers(0, 255))
        elif op == "insert":
            blob[pos:pos] = data.draw(st.binary(min_size=1, max_size=9))
        elif op == "delete":
            del blob[pos:pos + data.draw(st.integers(1, 9))]
        else:
            del blob[pos:]
    _only_input_errors(tmp_path / "m.mcap", bytes(blob))


def test_unprotected_file_is_valid(tmp_path, unprotected_file):
    """The fuzzing base really is a readable log (else the fuzz test would test nothing)."""
    path = tmp_path / "raw.mcap"
    path.write_bytes(unprotected_file)
    log = read_mcap(path)
    assert log.motor_names == ("a", "b", "c") and log.has_truth and log.n_samples == 4


def test_reads_a_large_log_in_file_order(tmp_path, monkeypatch):
    from cdpr_cli.ingest import mcap_writer

    monkeypatch.setattr(mcap_writer, "CHUNK_SIZE", 256 << 10)
    log = make_log(4, 20000, seed=9)
    path = tmp_path / "big.mcap"
    write_mcap(log, path)
    with open(path, "rb") as fh:
        assert len(make_reader(fh).get_summary().chunk_indexes) > 1  # several chunks
    assert_same_log(read_mcap(path), log)


def test_reader_leaves_gc_state_alone(tmp_path, small_file):
    import gc

    path = tmp_path / "x.mcap"
    path.write_bytes(small_file)
    assert gc.isenabled()
    read_mcap(path)
    assert gc.isenabled()
    gc.disable()
    try:
        read_mcap(path)
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_lz4_chunks_from_other_writers(tmp_path):
    pytest.importorskip("lz4")
    path = craft(tmp_path / "lz4.mcap", compression=CompressionType.LZ4)
    log = read_mcap(path)
    assert log.n_samples == 5 and np.array_equal(log.effort[0], [1.0, 2.0, 3.0])


def _chunked(path, n_chunks: int, second_channel_at: int | None = None):
    """A file of at least ``n_chunks`` zstd chunks of JSON messages, log times T0_NS + i (mcap's own writer);
    from message ``second_channel_at`` on, on a second /cdpr/motors channel."""
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=4 * len(motor_msg(T0_NS)))
        w.start()
        sid = w.register_schema("cdpr.MotorState", "jsonschema", b"{}")
        cid = w.register_channel("/cdpr/motors", "json", sid)
        for i in range(5 * n_chunks):
            if i == second_channel_at:
                cid = w.register_channel("/cdpr/motors", "json", sid)
            w.add_message(cid, T0_NS + i, motor_msg(T0_NS + i), T0_NS + i)
        w.finish()
    return path


def _damage_chunk(path, k: int) -> None:
    """Flip a byte inside chunk ``k``'s compressed data (1-based), found through the library's chunk index."""
    with open(path, "rb") as fh:
        index = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[k - 1]
    data = bytearray(path.read_bytes())
    data[index.chunk_start_offset + index.chunk_length - 8] ^= 0xFF
    path.write_bytes(bytes(data))


def test_read_ahead_raises_a_damaged_chunk_after_the_records_before_it(tmp_path):
    """The next chunk is opened in a thread while this one's records are taken: its error still comes in
    file order, after every record of the chunks before it, naming it."""
    from mcap.records import Message

    from cdpr_cli.ingest import mcap_reader

    path = _chunked(tmp_path / "x.mcap", 5)
    with open(path, "rb") as fh:
        per_chunk = [c.message_end_time - c.message_start_time + 1
                     for c in sorted(make_reader(fh).get_summary().chunk_indexes,
                                     key=lambda c: c.chunk_start_offset)]
    assert len(per_chunk) >= 4
    _damage_chunk(path, 3)
    seen = 0
    with open(path, "rb") as fh, pytest.raises(LogFormatError) as info:
        for rec in mcap_reader.records(fh, path):
            seen += isinstance(rec, Message)
    assert seen == sum(per_chunk[:2])
    assert_error(info.value, path, "chunk CRC mismatch|zstd data cannot be decompressed", "chunk 3 ")


def _chunk_threads() -> set:
    import threading

    return {t for t in threading.enumerate() if t.name.startswith("cdpr-mcap-chunk")}


def _threads_end(before: set, timeout: float = 30.0) -> bool:
    """Whether the read-ahead threads started since ``before`` end (a closed reader does not wait for its
    thread, which ends after the chunk it may be decompressing)."""
    for t in _chunk_threads() - before:
        t.join(timeout)
    return not _chunk_threads() - before


def test_read_ahead_thread_ends_with_the_reader(tmp_path):
    from cdpr_cli.ingest import mcap_reader

    before = _chunk_threads()  # (another test's reader, not yet collected, may still hold its thread)
    path = _chunked(tmp_path / "x.mcap", 6)
    with open(path, "rb") as fh:
        gen = mcap_reader.records(fh, path)
        next(gen)
        assert _chunk_threads() - before
        gen.close()
    assert _threads_end(before)
    with open(path, "rb") as fh:
        assert sum(1 for _ in mcap_reader.records(fh, path)) > 6 * 5
    assert _threads_end(before)


def test_read_ahead_thread_ends_when_the_log_is_refused(tmp_path):
    """A reader that refuses a record half-way through the file (here a second /cdpr/motors channel in a
    later chunk) leaves no thread behind it."""
    before = _chunk_threads()
    path = _chunked(tmp_path / "x.mcap", 8, second_channel_at=20)
    with pytest.raises(LogFormatError) as info:
        read_mcap(path)
    assert_error(info.value, path, "two channels named /cdpr/motors")
    assert _threads_end(before, timeout=5.0)


def test_a_reader_dropped_unfinished_is_closed_without_waiting(tmp_path):
    """The garbage collector closes a reader dropped half-way, and it may do so inside a thread that is
    starting, holding threading's shutdown lock: closing must not join the read-ahead thread there
    (which deadlocks on that lock)."""
    import threading

    from cdpr_cli.ingest import mcap_reader

    lock = getattr(threading, "_shutdown_locks_lock", None)
    if lock is None:
        pytest.skip("this Python's threading has no _shutdown_locks_lock")
    before = _chunk_threads()
    path = _chunked(tmp_path / "x.mcap", 6)
    with open(path, "rb") as fh:
        gen = mcap_reader.records(fh, path)
        next(gen)
        done = threading.Event()

        def collect() -> None:
            with lock:  # where the collector may run a generator's finally
                gen.close()
            done.set()

        threading.Thread(target=collect, daemon=True).start()
        assert done.wait(20)
    assert _threads_end(before)
