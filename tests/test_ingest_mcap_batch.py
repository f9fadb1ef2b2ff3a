"""Old batched MCAP files (format 1.1: /cdpr/motors_batch, /cdpr/truth_batch, written here by the legacy writer
of tests/legacy_mcap.py) stay readable: lossless, equal to the per-sample layout, and every malformed batch a
one-line error naming the message and sample."""

from __future__ import annotations

import json

import jsonschema
import legacy_mcap
import numpy as np
import pytest
from legacy_mcap import write_legacy_mcap as write_mcap
from mcap.reader import make_reader
from test_ingest_common import assert_error, assert_same_log, make_log

from cdpr_cli.errors import ConfigError, LogFormatError
from cdpr_cli.ingest import mcap_json
from cdpr_cli.ingest.mcap_json import read_mcap
from cdpr_cli.schemas_util import load_schema


def _topics(path) -> dict[str, int]:
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = summary.statistics.channel_message_counts
    return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}


@pytest.mark.parametrize("layout", ["batched", "both"])
@pytest.mark.parametrize("truth", [False, True])
@pytest.mark.parametrize("effort_kind", ["current", "torque"])
def test_batched_round_trip_is_bit_exact(tmp_path, layout, truth, effort_kind):
    log = make_log(4, 1000, effort_kind=effort_kind, truth=truth, seed=3)
    path = tmp_path / "b.mcap"
    write_mcap(log, path, layout=layout, batch_size=97)  # 97 does not divide 1000: a short last batch
    assert_same_log(read_mcap(path), log)
    topics = _topics(path)
    assert topics["/cdpr/motors_batch"] == 11  # ceil(1000 / 97)
    assert ("/cdpr/motors" in topics) == (layout == "both")
    assert ("/cdpr/truth_batch" in topics) == truth


def test_batched_equals_per_sample(tmp_path):
    log = make_log(3, 500, truth=True, seed=5)
    write_mcap(log, tmp_path / "s.mcap", layout="samples")
    write_mcap(log, tmp_path / "b.mcap", layout="batched", batch_size=64)
    assert_same_log(read_mcap(tmp_path / "b.mcap"), read_mcap(tmp_path / "s.mcap"))


def test_auto_layout_keeps_short_logs_plottable(tmp_path, monkeypatch):
    monkeypatch.setattr(legacy_mcap, "AUTO_BATCH_SAMPLES", 300)
    write_mcap(make_log(4, 300), tmp_path / "short.mcap")
    write_mcap(make_log(4, 301), tmp_path / "long.mcap")
    assert set(_topics(tmp_path / "short.mcap")) == {"/cdpr/motors"}
    assert set(_topics(tmp_path / "long.mcap")) == {"/cdpr/motors_batch"}
    with open(tmp_path / "long.mcap", "rb") as fh:
        meta = next(make_reader(fh).iter_metadata())
    assert meta.metadata["format_version"] == "1.1"


def test_headers_follow_their_schema(tmp_path):
    log = make_log(4, 10, truth=True)
    write_mcap(log, tmp_path / "b.mcap", layout="batched")
    with open(tmp_path / "b.mcap", "rb") as fh:
        msgs = list(make_reader(fh).iter_messages())
    assert len(msgs) == 2
    for schema, channel, msg in msgs:
        assert channel.message_encoding == "cdpr.batch" and schema.encoding == "jsonschema"
        assert json.loads(schema.data) == load_schema(mcap_json._SCHEMA_FILES[schema.name])
        cut = msg.data.index(b"\n")
        head = json.loads(msg.data[:cut])
        jsonschema.validate(head, json.loads(schema.data))
        assert head["count"] == 10 and head["motors"] == 4
        width = 1 + (2 * 4 if channel.topic == "/cdpr/motors_batch" else 3 + 3 + 3 * 4)
        assert len(msg.data) - cut - 1 == 8 * 10 * width
        stamps = np.frombuffer(msg.data, "<u8", 10, cut + 1)
        assert int(stamps[0]) == msg.log_time == msg.publish_time


def test_writer_refuses_bad_layouts(tmp_path):
    with pytest.raises(ConfigError, match="unknown MCAP layout"):
        write_mcap(make_log(), tmp_path / "x.mcap", layout="columnar")
    with pytest.raises(ConfigError, match="batch size"):
        write_mcap(make_log(), tmp_path / "x.mcap", layout="batched", batch_size=0)
    assert not (tmp_path / "x.mcap").exists()


def _patched(monkeypatch, tmp_path, fn, *, truth=False, layout="batched"):
    """Write a log whose batch payloads went through ``fn(payloads) -> payloads``."""
    orig = legacy_mcap.batch_payloads

    def bad(ns, head, arrays, size):
        return fn(list(orig(ns, head, arrays, size))) if "effort" in head else orig(ns, head, arrays, size)

    monkeypatch.setattr(legacy_mcap, "batch_payloads", bad)
    path = tmp_path / "bad.mcap"
    write_mcap(make_log(4, 50, truth=truth), path, layout=layout, batch_size=20)
    monkeypatch.setattr(legacy_mcap, "batch_payloads", orig)
    return path


def _edit_header(payload: bytes, **changes) -> bytes:
    cut = payload.index(b"\n")
    head = json.loads(payload[:cut])
    head.update(changes)
    return json.dumps(head).encode() + payload[cut:]


@pytest.mark.parametrize(("fn", "what", "where"), [
    (lambda p: [p[0], p[1][:-8], p[2]], "binary body has", "/cdpr/motors_batch message 2"),
    (lambda p: [p[0], p[1], p[2].replace(b"\n", b" ", 1)], "batch header is not valid JSON", "message 3"),
    (lambda p: [p[0], p[1], b'{"count":1'], "no newline after its JSON header", "message 3"),
    (lambda p: [_edit_header(p[0], count=21), *p[1:]], "binary body has", "message 1"),
    (lambda p: [p[0], _edit_header(p[1], effort="torque"), p[2]], "effort = 'torque' but 'current' in message 1",
     "message 2"),
    (lambda p: [_edit_header(p[0], extra=1), *p[1:]], "extra", "message 1"),
    (lambda p: [p[0], b"[1,2]\n" + p[1][p[1].index(b"\n") + 1:], p[2]], "not an object", "message 2"),
])
def test_malformed_batches(monkeypatch, tmp_path, fn, what, where):
    msg = _error(_patched(monkeypatch, tmp_path, fn))
    assert what in msg and where in msg


def _error(path) -> str:
    with pytest.raises(LogFormatError) as exc:
        read_mcap(path)
    assert_error(exc.value, path)
    return exc.value.message


def _poke(payload: bytes, sample: int, motor: int, value: float, count: int = 20) -> bytes:
    """Set effort[sample, motor] of a motor batch of ``count`` samples with 4 motors."""
    body = bytearray(payload)
    at = payload.index(b"\n") + 1 + 8 * count + 8 * count * 4 + 8 * (sample * 4 + motor)
    body[at: at + 8] = np.float64(value).tobytes()
    return bytes(body)


def test_non_finite_value_names_the_sample(monkeypatch, tmp_path):
    path = _patched(monkeypatch, tmp_path, lambda p: [p[0], _poke(p[1], 4, 2, np.inf), p[2]])
    msg = _error(path)
    assert "current[2] = inf is not finite" in msg and "message 2" in msg and "sample 5" in msg


def test_inconsistent_duplicate_layouts(monkeypatch, tmp_path):
    path = _patched(monkeypatch, tmp_path, lambda p: [p[0], _poke(p[1], 0, 0, 123.0), p[2]], layout="both")
    assert "inconsistent duplicates" in _error(path)
