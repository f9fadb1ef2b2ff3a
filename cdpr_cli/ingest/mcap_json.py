"""cdpr's own log format: MCAP with one message per sample, what Foxglove plots.

Layout of a file written by :func:`write_mcap` (``format_version`` 1.2):

* profile ``""``, zstd-compressed chunks with CRCs, written by foxglove-sdk (:mod:`.mcap_writer`);
* a metadata record ``cdpr`` (``schemas/mcap_metadata.schema.json``): ``format_version``,
  ``robot_name``, ``effort_kind``, ``motor_names`` (JSON list), ``units`` (JSON object), ``t0_ns``,
  plus every entry of ``Log.metadata``;
* channel ``/cdpr/motors`` — schema ``cdpr/msg/MotorState`` (``ros2msg``, messages ROS 2 ``cdr``):
  ``float64[n] theta`` (NaN = missing value) and ``float64[n] current`` or ``torque``;
* channel ``/cdpr/truth`` — schema ``cdpr/msg/Truth``: ``p[3]``, ``v[3]``, ``theta[n]``, ``omega[n]``,
  ``tension[n]`` — only for simulated logs, one message per motor message with the same ``log_time``.

Files of earlier versions stay readable: per-sample JSON messages (1.0, schemas ``cdpr.MotorState``
and ``cdpr.Truth``, ``jsonschema``) and the **batched layout** (1.1: channels ``/cdpr/motors_batch``
and ``/cdpr/truth_batch``, message encoding ``cdpr.batch``: a one-line JSON header — ``count``,
``motors``, ``effort`` — a newline, then the little-endian arrays of ``count`` samples, times as
uint64 ns then each field row-major as float64). A file with both a per-sample and a batched stream
must hold the same samples in both, bit for bit. Records are read by the mcap library
(:mod:`.mcap_reader`); per-sample CDR payloads are decoded a block at a time by numpy.

``log_time = publish_time =`` the sample time in ns since the epoch, so times are quantised to 1 ns:
the writer rounds ``t0_ns + t * 1e9`` to the nearest integer and the reader returns
``t = (log_time - t0_ns) / 1e9`` (bit-exact for times on a 1 ns grid). ``t0_ns`` is the metadata entry
when present, else the first ``log_time``. Messages are read in **file order** (not sorted by time); a
log whose times go backwards is returned as it is.
"""

from __future__ import annotations

import gc
import json
import math
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter, methodcaller
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Metadata, Schema
from mcap.well_known import MessageEncoding, SchemaEncoding

from cdpr_cli.atomic import atomic_path
from cdpr_cli.errors import InputError, LogFormatError
from cdpr_cli.ingest import mcap_reader, mcap_writer
from cdpr_cli.ingest._common import (
    RESERVED_KEYS,
    check_format_version,
    check_writable,
    decode_json,
    parse_motor_names,
    parse_t0_ns,
    units,
)
from cdpr_cli.ingest.options import ReadOptions
from cdpr_cli.log import Log, Truth, frozen
from cdpr_cli.schemas_util import validate

MAGIC = mcap_reader.MAGIC
MOTORS_TOPIC = "/cdpr/motors"
TRUTH_TOPIC = "/cdpr/truth"
MOTOR_SCHEMA = "cdpr.MotorState"
TRUTH_SCHEMA = "cdpr.Truth"
MOTORS_BATCH_TOPIC = "/cdpr/motors_batch"
TRUTH_BATCH_TOPIC = "/cdpr/truth_batch"
MOTOR_BATCH_SCHEMA = "cdpr.MotorStateBatch"
TRUTH_BATCH_SCHEMA = "cdpr.TruthBatch"
BATCH_ENCODING = "cdpr.batch"  # message encoding: one JSON header line, then little-endian arrays
BATCH_SIZE = 4096  # samples per batch message
_BATCH_HEAD_MAX = 1024  # a batch header is ~60 bytes; a reader looks this far for its newline
BATCH_FORMAT_VERSION = "1.1"  # format_version of files with batch channels (1.0 readers know only per-sample)
CDR_FORMAT_VERSION = "1.2"  # format_version of files with per-sample CDR messages (what cdpr writes)
METADATA_NAME = "cdpr"
_SCHEMA_FILES = {MOTOR_SCHEMA: "mcap_motor_state", TRUTH_SCHEMA: "mcap_truth",
                 MOTOR_BATCH_SCHEMA: "mcap_motor_batch", TRUTH_BATCH_SCHEMA: "mcap_truth_batch"}
CDR_MOTOR_SCHEMA = "cdpr/msg/MotorState"
CDR_TRUTH_SCHEMA = "cdpr/msg/Truth"
# a rigid platform's orientation truth, beside /cdpr/truth (whose p, v are then the platform frame origin's)
PLATFORM_TRUTH_TOPIC = "/cdpr/platform_truth"
CDR_PLATFORM_TRUTH_SCHEMA = "cdpr/msg/PlatformTruth"
PLATFORM_TRUTH_FIELDS = [(f"q{c}", 0, f"orientation quaternion {c} (unit, platform to world)") for c in "wxyz"] + [
    (f"w{c}", 0, f"angular velocity {c}, world frame, rad/s") for c in "xyz"]


@dataclass(frozen=True)
class _Layout:
    """One way a topic's messages may be encoded: its schema name and encoding, its message encoding."""

    schema: str
    schema_encoding: str
    message_encoding: str


_JSON = {MOTORS_TOPIC: _Layout(MOTOR_SCHEMA, SchemaEncoding.JSONSchema, MessageEncoding.JSON),
         TRUTH_TOPIC: _Layout(TRUTH_SCHEMA, SchemaEncoding.JSONSchema, MessageEncoding.JSON)}
_CDR = {MOTORS_TOPIC: _Layout(CDR_MOTOR_SCHEMA, SchemaEncoding.ROS2, MessageEncoding.CDR),
        TRUTH_TOPIC: _Layout(CDR_TRUTH_SCHEMA, SchemaEncoding.ROS2, MessageEncoding.CDR)}
# topic -> the layouts a reader accepts (the first is named in errors)
_TOPICS = {MOTORS_TOPIC: (_CDR[MOTORS_TOPIC], _JSON[MOTORS_TOPIC]),
           TRUTH_TOPIC: (_CDR[TRUTH_TOPIC], _JSON[TRUTH_TOPIC]),
           MOTORS_BATCH_TOPIC: (_Layout(MOTOR_BATCH_SCHEMA, SchemaEncoding.JSONSchema, BATCH_ENCODING),),
           TRUTH_BATCH_TOPIC: (_Layout(TRUTH_BATCH_SCHEMA, SchemaEncoding.JSONSchema, BATCH_ENCODING),),
           PLATFORM_TRUTH_TOPIC: (_Layout(CDR_PLATFORM_TRUTH_SCHEMA, SchemaEncoding.ROS2, MessageEncoding.CDR),)}
_MAX_SEC = 2**32  # Foxglove time: sec is a uint32


# --------------------------------------------------------------------------------------------- sniff

class McapJsonReader:
    """Reader of cdpr's MCAP logs; ROS profiles are left to the ROS readers."""

    def sniff(self, head: bytes, path: Path) -> bool:
        return head.startswith(MAGIC) and mcap_reader.profile(head) not in ("ros1", "ros2")

    def read(self, path: Path) -> Log:
        return read_mcap(path)

    def read_with(self, path: Path, options: ReadOptions) -> Log:
        return read_mcap(path, max_memory=options.max_memory)  # the only option of every format

    def describe(self, path: Path, options: ReadOptions) -> dict:
        return {"channels": mcap_reader.channels([path], options.max_memory)}


# --------------------------------------------------------------------------------------------- read

class _Collector:
    """Schemas, channels, metadata and the message payloads of our topics, in file order, from the
    records :func:`cdpr_cli.ingest.mcap_reader.records` yields.

    Per-sample JSON payloads are kept as bytes (decoded at the end); batch and CDR payloads are
    decoded as they come into preallocated arrays (``counts``: the summary's message count of each
    channel, the capacity), so a chunk's records are released as soon as they have been taken.
    """

    def __init__(self, path: Path, counts: dict[int, int]) -> None:
        self.path = path
        self.counts = counts
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, str] | None = None
        self.times: dict[str, list[int]] = {topic: [] for topic in _TOPICS}
        self.payloads: dict[str, list[bytes]] = {topic: [] for topic in _TOPICS}
        self.batches: dict[str, _BatchStream] = {}
        self.cdr: dict[str, _CdrStream] = {}
        # channel id -> what takes (log_time, payload), or None for somebody else's topic (ignored)
        self._route: dict[int, Callable[[int, bytes], None] | None] = {}

    def schema(self, rec: Schema) -> None:
        self.schemas[rec.id] = rec

    def channel(self, rec: Channel) -> None:
        where = f"channel id {rec.id}"
        if rec.id in self.channels:
            if self.channels[rec.id] != rec:
                raise LogFormatError(f"channel id {rec.id} is declared twice, differently", path=self.path,
                                     where=where)
            return  # the same declaration again (MCAP allows it)
        self.channels[rec.id] = rec
        if rec.topic not in _TOPICS:
            self._route[rec.id] = None
            return
        schema = self.schemas.get(rec.schema_id)
        if schema is None:
            raise LogFormatError(f"channel {rec.topic} has no schema (id {rec.schema_id})", path=self.path,
                                 where=where)
        if rec.topic in self.batches or rec.topic in self.cdr or any(
                c.topic == rec.topic for i, c in self.channels.items() if i != rec.id):
            raise LogFormatError(f"two channels named {rec.topic}", path=self.path, where=where)
        layouts = _TOPICS[rec.topic]
        layout = (next((lay for lay in layouts if lay.schema == schema.name), None)
                  or next((lay for lay in layouts if lay.message_encoding == rec.message_encoding), layouts[0]))
        problems = []
        if schema.name != layout.schema:
            problems.append(f"schema {schema.name!r} instead of {layout.schema!r}")
        if schema.encoding != layout.schema_encoding:
            problems.append(f"schema encoding {schema.encoding!r} instead of {layout.schema_encoding!r}")
        if rec.message_encoding != layout.message_encoding:
            problems.append(f"message encoding {rec.message_encoding!r} instead of {layout.message_encoding!r}")
        if problems:
            raise LogFormatError(f"channel {rec.topic} has " + ", ".join(problems), path=self.path, where=where)
        capacity = self.counts.get(rec.id, 0)
        if layout.message_encoding == BATCH_ENCODING:
            stream = self.batches[rec.topic] = _BatchStream(self, rec.topic, self.times[rec.topic], capacity)
            self._route[rec.id] = stream.add
        elif layout.message_encoding == MessageEncoding.CDR:
            stream = self.cdr[rec.topic] = _CdrStream(self.path, rec.topic, schema, capacity)
            self._route[rec.id] = stream.add
        else:
            times, payloads = self.times[rec.topic].append, self.payloads[rec.topic].append

            def take(log_time: int, data: bytes) -> None:
                times(log_time)
                payloads(data)

            self._route[rec.id] = take

    def meta(self, rec: Metadata) -> None:
        if rec.name != METADATA_NAME:
            return
        if self.metadata is not None:
            raise LogFormatError(f"two metadata records named {METADATA_NAME!r}", path=self.path,
                                 where="data section")
        self.metadata = dict(rec.metadata)

    def take(self, records: Iterator[Any]) -> None:
        """Route every record; the hot loop is one dict lookup and one call per message."""
        routes = self._route
        for rec in records:
            if type(rec) is Message:
                route = routes.get(rec.channel_id, False)
                if route is False:
                    raise LogFormatError(f"message on undeclared channel id {rec.channel_id}", path=self.path,
                                         where=f"message at log_time {rec.log_time}")
                if route is not None:
                    route(rec.log_time, rec.data)
            elif isinstance(rec, Schema):
                self.schema(rec)
            elif isinstance(rec, Channel):
                self.channel(rec)
            elif isinstance(rec, Metadata):
                self.meta(rec)


def _collect(path: Path, max_memory: int | None = None) -> _Collector:
    """One pass over the data section in file order through the mcap library (:mod:`.mcap_reader`)."""
    fh = mcap_reader.open_file(path)
    with fh:
        try:
            if not fh.read(1):
                raise LogFormatError("file is empty", path=path)
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
        fh.seek(0)
        summ = mcap_reader.summary(fh, path, max_memory)
        stats = summ.statistics if summ is not None else None
        col = _Collector(path, dict(stats.channel_message_counts) if stats is not None else {})
        try:
            with closing(mcap_reader.records(fh, path, max_memory)) as recs:  # (its read-ahead thread ends on
                col.take(recs)  # an error of ours too)
            if summ is not None:  # channels declared only in the summary (a log without messages)
                for sch in summ.schemas.values():
                    col.schemas.setdefault(sch.id, sch)
                seen = {c.topic for c in col.channels.values()}
                for ch in summ.channels.values():
                    if ch.id not in col.channels and ch.topic not in seen:
                        col.channel(ch)
        except (LogFormatError, InputError):
            raise
        except Exception as exc:  # noqa: BLE001 - a malformed record's fields (the CRCs passed)
            raise mcap_reader.corrupt(exc, path) from None
    return col


@dataclass(frozen=True)
class _Array:
    """One array field of a message: ``width`` numbers (None = the motor count), ``null`` allowed or not."""

    name: str
    width: int | None
    nullable: bool = False


def _parse_constant(token: str) -> None:
    raise ValueError(f"non-standard JSON constant {token}")


_DECODER = json.JSONDecoder(parse_constant=_parse_constant)
_DECODE, _RAW_DECODE = _DECODER.decode, _DECODER.raw_decode
_utf8 = methodcaller("decode", "utf-8")


def _loads(payloads: Sequence[bytes], where: Any, path: Path) -> list[Any]:
    """json-decode every payload, with C-level loops and the GC paused (its passes over many small dicts).

    The fast path needs each payload to be exactly one JSON value without surrounding whitespace (what
    our writer produces); anything else goes through the per-message loop, which is lenient about
    whitespace and names the first bad message.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        try:
            texts = list(map(_utf8, payloads))
            pairs = list(map(_RAW_DECODE, texts))
            if list(map(itemgetter(1), pairs)) == list(map(len, texts)):
                return list(map(itemgetter(0), pairs))
        except (ValueError, RecursionError):
            pass
        out: list[Any] = []
        for i, p in enumerate(payloads):
            try:
                out.append(_DECODE(p.decode("utf-8")))
            except (ValueError, RecursionError) as exc:  # UnicodeDecodeError, JSONDecodeError are ValueErrors
                raise LogFormatError(f"message is not valid JSON ({exc})", path=path, where=where(i)) from None
        return out
    finally:
        if was_enabled:
            gc.enable()


def _check_one(msg: Any, fields: Sequence[_Array], n: int, path: Path, where: str) -> None:
    """The exact per-message check (used to find and name the message the fast checks rejected)."""
    def fail(what: str) -> None:
        raise LogFormatError(what, path=path, where=where)

    if not isinstance(msg, dict):
        fail(f"message is a JSON {type(msg).__name__}, not an object")
    expected = {"timestamp", *(f.name for f in fields)}
    if missing := sorted(expected - msg.keys()):
        fail("missing key " + ", ".join(map(repr, missing)))
    if extra := sorted(msg.keys() - expected):
        fail("unexpected key " + ", ".join(map(repr, extra)))
    ts = msg["timestamp"]
    if not isinstance(ts, dict) or sorted(ts) != ["nsec", "sec"]:
        fail("timestamp is not an object {sec, nsec}")
    for key, top in (("sec", _MAX_SEC), ("nsec", 10**9)):
        v = ts[key]
        if type(v) is not int or not 0 <= v < top:
            fail(f"timestamp.{key} = {v!r} is not an integer in [0, {top})")
    for f in fields:
        arr, width = msg[f.name], f.width or n
        if not isinstance(arr, list):
            fail(f"{f.name} is not an array")
        if len(arr) != width:
            fail(f"{f.name} has {len(arr)} values, expected {width}")
        for j, v in enumerate(arr):
            if v is None and f.nullable:
                continue
            if type(v) not in (int, float):
                fail(f"{f.name}[{j}] = {json.dumps(v)[:40]} is not a number")
            try:
                finite = math.isfinite(float(v))
            except OverflowError:
                finite = False
            if not finite:
                fail(f"{f.name}[{j}] = {v!r} is not finite")


def _fast_arrays(msgs: list[Any], fields: Sequence[_Array], n: int) -> dict[str, np.ndarray] | None:
    """Check and convert all messages with C-level loops (map/set/chain); None if anything is off.

    Equivalent to running :func:`_check_one` on every message, at a fraction of the cost.
    """
    try:
        if set(map(type, msgs)) != {dict} or set(map(len, msgs)) != {1 + len(fields)}:
            return None
        ts = list(map(itemgetter("timestamp"), msgs))
        if set(map(type, ts)) != {dict} or set(map(len, ts)) != {2}:
            return None
        for key, top in (("sec", _MAX_SEC), ("nsec", 10**9)):
            vals = list(map(itemgetter(key), ts))
            if set(map(type, vals)) != {int} or min(vals) < 0 or max(vals) >= top:
                return None
        out = {}
        for f in fields:
            width = f.width or n
            lists = list(map(itemgetter(f.name), msgs))
            if set(map(type, lists)) != {list} or set(map(len, lists)) != {width}:
                return None
            flat = list(chain.from_iterable(lists))
            types = set(map(type, flat))
            if not types <= {int, float, type(None)} or (type(None) in types and not f.nullable):
                return None
            if type(None) in types:
                flat = [math.nan if v is None else v for v in flat]
            arr = np.array(flat, dtype=np.float64).reshape(len(msgs), width)
            if not (~np.isinf(arr) if f.nullable else np.isfinite(arr)).all():
                return None
            out[f.name] = arr
        return out
    except (KeyError, TypeError, OverflowError, ValueError):
        return None


_TRUTH_FIELDS = (_Array("p", 3), _Array("v", 3), _Array("theta", None), _Array("omega", None), _Array("tension", None))


def _motor_fields(effort_kind: str) -> tuple[_Array, ...]:
    return _Array("theta", None, nullable=True), _Array(effort_kind, None)


@dataclass(frozen=True)
class _Samples:
    """The decoded samples of one topic: uint64 times, (N, width) arrays, and how to name sample ``i``."""

    topic: str
    times: np.ndarray
    arrays: dict[str, np.ndarray]
    n: int
    locate: Callable[[int], str]  # sample index -> "topic message k (log_time ...)[, sample j ...]"
    unit: str  # what a count of this topic counts: "messages" (one per sample) or "samples" (batches)


def _validate_first(doc: Any, schema_name: str, path: Path, where: str) -> None:
    """Full JSON-Schema validation of one decoded message (or batch header), naming message and key."""
    try:
        validate(doc, _SCHEMA_FILES[schema_name], path=path, error=LogFormatError)
    except LogFormatError as exc:
        raise LogFormatError(exc.what, path=path, where=f"{where}, key {exc.where}" if exc.where else where,
                             hint=exc.hint) from None


def _decode_topic(col: _Collector, topic: str, fields: Sequence[_Array] | None, n: int | None) -> _Samples:
    """Decode, validate and convert the per-sample messages of one topic (``fields`` None: motors)."""
    path, times = col.path, col.times[topic]

    def where(i: int) -> str:
        return f"{topic} message {i + 1} (log_time {times[i]})"

    msgs = _loads(col.payloads[topic], where, path)
    if fields is None and isinstance(msgs[0], dict) and ("current" in msgs[0]) == ("torque" in msgs[0]):
        raise LogFormatError("a motor message needs exactly one of 'current' and 'torque'", path=path,
                             where=where(0))
    # Full JSON-Schema validation of the first message only: jsonschema per message would cost more than
    # reading the message itself (bench_ingest.py reads these files). All other messages get the structural
    # checks of _fast_arrays (types, lengths, finiteness, key sets), which enforce everything the schema
    # says plus what it cannot (equal lengths across fields and messages).
    _validate_first(msgs[0], _JSON[topic].schema, path, where(0))
    if fields is None:  # motors: the effort key of the first message decides for the whole log
        fields = _motor_fields("current" if "current" in msgs[0] else "torque")
    if n is None:
        n = len(msgs[0]["theta"])
    arrays = _fast_arrays(msgs, fields, n)
    if arrays is None:
        for i, msg in enumerate(msgs):
            _check_one(msg, fields, n, path, where(i))
        raise LogFormatError(f"malformed {topic} messages", path=path)  # pragma: no cover - checks agree
    return _Samples(topic, np.array(times, dtype=np.uint64), arrays, n, where, "messages")


def _batch_header(payload: bytes, i: int, topic: str, path: Path, where: str) -> tuple[dict[str, Any], int]:
    """The JSON header of batch message ``i`` and the offset of its binary body, structurally checked."""
    def fail(what: str) -> None:
        raise LogFormatError(what, path=path, where=where)

    cut = bytes(payload[:_BATCH_HEAD_MAX]).find(b"\n")
    if cut < 0:
        fail(f"batch message has no newline after its JSON header (within {_BATCH_HEAD_MAX} bytes)")
    try:
        head = _DECODE(str(payload[:cut], "utf-8"))
    except (ValueError, RecursionError) as exc:
        raise LogFormatError(f"batch header is not valid JSON ({exc})", path=path, where=where) from None
    if i == 0:
        _validate_first(head, _TOPICS[topic][0].schema, path, where)
    if not isinstance(head, dict):
        fail(f"batch header is a JSON {type(head).__name__}, not an object")
    expected = {"count", "motors", "effort"} if topic == MOTORS_BATCH_TOPIC else {"count", "motors"}
    if missing := sorted(expected - head.keys()):
        fail("missing key " + ", ".join(map(repr, missing)))
    if extra := sorted(head.keys() - expected):
        fail("unexpected key " + ", ".join(map(repr, extra)))
    for key in ("count", "motors"):
        if type(head[key]) is not int or head[key] < 1:
            fail(f"{key} = {json.dumps(head[key])[:40]} is not a positive integer")
    if "effort" in head and head["effort"] not in ("current", "torque"):
        fail(f"effort = {json.dumps(head['effort'])[:40]} is not 'current' or 'torque'")
    return head, cut + 1


class _Rows:
    """Rows appended to one preallocated array, handed out slot by slot (no list of parts, no concatenation).

    ``capacity`` is the summary's count (an upper bound for batches): pages of an ``np.empty`` block that
    are never written are never resident, so the bound costs address space, not memory. Without a
    summary, or should a writer beat the bound, the array grows by ``ndarray.resize`` (realloc).
    """

    def __init__(self, capacity: int, width: int | None, dtype: str) -> None:
        self.a = np.empty((max(capacity, 1),) if width is None else (max(capacity, 1), width), dtype=dtype)
        self.n = 0

    def slot(self, count: int) -> np.ndarray:
        need = self.n + count
        if need > self.a.shape[0]:
            self.a.resize((max(need, self.a.shape[0] * 3 // 2), *self.a.shape[1:]), refcheck=False)
        out = self.a[self.n: need]
        self.n = need
        return out

    def done(self) -> np.ndarray:
        self.a.resize((self.n, *self.a.shape[1:]), refcheck=False)  # realloc: the unused tail is given back
        return self.a


def _finish(topic: str, times: np.ndarray, counts: list[int] | None, fields: Sequence[_Array],
            rows: Sequence[_Rows], n: int, where: Callable[[int], str], path: Path) -> _Samples:
    """The decoded samples of a batch or CDR stream, checked: finite values (theta may be NaN: missing).

    ``counts``: samples per message (batches), None for one message per sample.
    """
    ends = np.cumsum(counts) if counts is not None else None

    def locate(k: int) -> str:
        if ends is None:
            return where(k)
        i = int(np.searchsorted(ends, k, side="right"))
        return f"{where(i)}, sample {k - (int(ends[i - 1]) if i else 0) + 1} (time {int(times[k])})"

    arrays = {}
    for f, r in zip(fields, rows, strict=True):
        arr = r.done().astype(np.float64, copy=False)  # native byte order (a copy only on big-endian)
        bad = np.isinf(arr) if f.nullable else ~np.isfinite(arr)
        if bad.any():
            at = tuple(int(x) for x in np.argwhere(bad)[0])  # (k, j), or (k,) of a scalar field
            k, j = at[0], at[-1]
            raise LogFormatError(f"{f.name}[{j}] = {float(arr[at])!r} is not finite", path=path,
                                 where=locate(k), hint=None if f.nullable else "only theta may be NaN")
        if f.nullable and (nan := np.isnan(arr)).any():
            arr[nan] = np.nan  # one NaN, the one the per-sample layout's null gives
        arrays[f.name] = arr
    return _Samples(topic, times, arrays, n, locate, "samples" if counts is not None else "messages")


class _BatchStream:
    """The batch messages (``cdpr.batch``, format 1.1) of one topic, decoded as they come (one copy per
    array straight into the final arrays). Every header is checked (the first one against its JSON
    Schema), every body length is exact; values are checked for finiteness at the end."""

    def __init__(self, col: _Collector, topic: str, log_times: list[int], capacity: int) -> None:
        self.col, self.topic, self.log_times, self.capacity = col, topic, log_times, capacity
        self.first: dict[str, Any] | None = None
        self.counts: list[int] = []

    def where(self, i: int) -> str:
        return f"{self.topic} message {i + 1} (log_time {self.log_times[i]})"

    def add(self, log_time: int, payload: bytes) -> None:
        path, topic, i = self.col.path, self.topic, len(self.counts)
        self.log_times.append(log_time)
        head, at = _batch_header(payload, i, topic, path, self.where(i))
        if self.first is None:
            self.first = first = head
            self.n = n = head["motors"]
            self.fields = _motor_fields(head["effort"]) if topic == MOTORS_BATCH_TOPIC else _TRUTH_FIELDS
            self.widths = [f.width or n for f in self.fields]
            cap = min(self.capacity * head["count"], 1 << 31)  # messages (the summary's count) x the first's samples
            self.rows = [_Rows(cap, None, "<u8"), *(_Rows(cap, w, "<f8") for w in self.widths)]
        else:
            first, n = self.first, self.n
            for key, value in first.items():
                if key != "count" and head[key] != value:
                    raise LogFormatError(f"{key} = {head[key]!r} but {value!r} in message 1", path=path,
                                         where=self.where(i))
        count = head["count"]
        size = 8 * count * (1 + sum(self.widths))
        if len(payload) - at != size:
            raise LogFormatError(f"binary body has {len(payload) - at} bytes, expected {size} for {count} "
                                 f"samples of {n} motors", path=path, where=self.where(i))
        stamps = np.frombuffer(payload, "<u8", count, at)
        if int(stamps[0]) != log_time:
            raise LogFormatError(f"first sample time {int(stamps[0])} is not the message log_time", path=path,
                                 where=self.where(i))
        self.rows[0].slot(count)[:] = stamps
        at += 8 * count
        for rows, width in zip(self.rows[1:], self.widths, strict=True):
            rows.slot(count)[:] = np.frombuffer(payload, "<f8", count * width, at).reshape(count, width)
            at += 8 * count * width
        self.counts.append(count)

    def samples(self, n: int | None) -> _Samples:
        """The decoded samples; ``n``: the motor count they must have (the motor samples'), if known."""
        if n is not None and self.n != n:
            raise LogFormatError(f"motors = {self.n} but the motor samples have {n} motors", path=self.col.path,
                                 where=self.where(0))
        return _finish(self.topic, self.rows[0].done(), self.counts, self.fields, self.rows[1:], self.n,
                       self.where, self.col.path)


def cdr_fields(topic: str, n: int, effort_kind: str = "current") -> list[tuple[str, int, str]]:
    """The fields of cdpr's CDR messages on ``topic`` for ``n`` motors."""
    if topic == MOTORS_TOPIC:
        unit = "A" if effort_kind == "current" else "N m"
        return [("theta", n, "motor angle, rad (NaN: missing)"), (effort_kind, n, f"motor {effort_kind}, {unit}")]
    return [("p", 3, "position, m"), ("v", 3, "velocity, m/s"), ("theta", n, "motor angle, rad"),
            ("omega", n, "motor speed, rad/s"), ("tension", n, "cable tension, N")]


CDR_HEADER = mcap_writer.CDR_HEADER
_CDR_FLUSH = 1 << 15  # CDR payloads joined and decoded this many at a time


class _CdrStream:
    """The per-sample CDR messages of one topic (format 1.2), decoded a block at a time with one
    ``np.frombuffer`` over the joined payloads: every payload must be exactly the schema's fixed size
    and start with the little-endian CDR header (the library's own decoder reads the same values:
    tests decode every message with ``mcap_ros2``)."""

    def __init__(self, path: Path, topic: str, schema: Schema, capacity: int) -> None:
        self.path, self.topic = path, topic
        where = f"schema of {topic}"
        try:
            text = schema.data.decode("utf-8")
        except UnicodeDecodeError:
            raise LogFormatError("schema text is not UTF-8", path=path, where=where) from None
        m = re.search(r"float64\[([0-9]{1,4})\] theta ", text)
        self.n = int(m.group(1)) if m else 0
        platform = topic == PLATFORM_TRUTH_TOPIC  # scalars, no motors
        candidates = ([PLATFORM_TRUTH_FIELDS] if platform else
                      [cdr_fields(topic, self.n, kind) for kind in ("current", "torque")])
        self.spec = next((f for f in candidates if mcap_writer.definition(f) == text), None)
        if self.spec is None or (self.n < 1 and not platform):
            raise LogFormatError(f"schema {schema.name} is not cdpr's (fixed-size float64 arrays of one motor "
                                 "count)", path=path, where=where,
                                 hint="a cdpr log's schemas are written by cdpr; convert other logs to CSV")
        self.fields = (_motor_fields(self.spec[1][0]) if topic == MOTORS_TOPIC else
                       tuple(_Array(name, 0) for name, _, _ in self.spec) if platform else _TRUTH_FIELDS)
        self.dtype = mcap_writer.dtype(self.spec)
        self.times = _Rows(capacity, None, "<u8")
        self.rows = [_Rows(capacity, width or None, "<f8") for _, width, _ in self.spec]
        self.pending_t: list[int] = []
        self.pending: list[bytes] = []
        self.done = 0

    def where(self, i: int) -> str:
        return f"{self.topic} message {i + 1} (log_time {int(self.times.a[i]) if i < self.times.n else '?'})"

    def add(self, log_time: int, payload: bytes) -> None:
        self.pending_t.append(log_time)
        self.pending.append(payload)
        if len(self.pending) >= _CDR_FLUSH:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        size, count = self.dtype.itemsize, len(self.pending)
        self.times.slot(count)[:] = self.pending_t
        if set(map(len, self.pending)) != {size}:
            k = next(i for i, p in enumerate(self.pending) if len(p) != size)
            raise LogFormatError(f"message has {len(self.pending[k])} bytes, expected {size} for "
                                 f"{self.n} motors", path=self.path, where=self.where(self.done + k))
        rec = np.frombuffer(b"".join(self.pending), self.dtype)
        if (bad := rec["cdr"] != np.void(CDR_HEADER)).any():
            k = int(np.argmax(bad))
            raise LogFormatError("message is not little-endian plain CDR (encapsulation header "
                                 f"{bytes(rec['cdr'][k]).hex()})", path=self.path, where=self.where(self.done + k))
        for (name, _, _), r in zip(self.spec, self.rows, strict=True):
            r.slot(count)[:] = rec[name]
        self.done += count
        self.pending_t, self.pending = [], []

    def samples(self, n: int | None) -> _Samples:
        self.flush()
        if n is not None and self.n != n and self.topic != PLATFORM_TRUTH_TOPIC:
            raise LogFormatError(f"{self.n} motors in the schema but the motor samples have {n} motors",
                                 path=self.path, where=f"schema of {self.topic}")
        return _finish(self.topic, self.times.done(), None, self.fields, self.rows, self.n, self.where, self.path)


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def _check_duplicates(single: _Samples, batch: _Samples, path: Path) -> None:
    """A file with both layouts of one stream must hold the same samples in both, bit for bit."""
    def fail(what: str, where: str | None = None) -> None:
        raise LogFormatError(f"inconsistent duplicates: {what}", path=path, where=where,
                             hint=f"{single.topic} and {batch.topic} must hold the same samples")

    if single.times.shape != batch.times.shape:
        fail(f"{single.times.size} {single.topic} messages but {batch.times.size} {batch.topic} samples")
    if single.arrays.keys() != batch.arrays.keys() or single.n != batch.n:
        fail(f"{single.topic} has {single.n} motors with {', '.join(single.arrays)}; {batch.topic} has "
             f"{batch.n} with {', '.join(batch.arrays)}")
    if (diff := single.times != batch.times).any():
        k = int(np.argmax(diff))
        fail(f"log_time differs from the one of {batch.locate(k)}", single.locate(k))
    for key, a in single.arrays.items():
        b = batch.arrays[key]
        if (diff := _bits(a) != _bits(b)).any():
            k, j = (int(x) for x in np.argwhere(diff)[0])
            fail(f"{key}[{j}] = {float(a[k, j])!r} but {float(b[k, j])!r} in {batch.locate(k)}", single.locate(k))


def _samples(col: _Collector, topic: str, batch_topic: str, n: int | None) -> _Samples | None:
    """The samples of one stream (motors or truth) from whichever layout the file has; both must agree."""
    single = batch = None
    if topic in col.cdr and (col.cdr[topic].pending or col.cdr[topic].done):
        single = col.cdr[topic].samples(n)
    elif col.times[topic]:
        single = _decode_topic(col, topic, None if topic == MOTORS_TOPIC else _TRUTH_FIELDS, n)
    if col.times[batch_topic]:
        batch = col.batches[batch_topic].samples(n)
    if single is not None and batch is not None:
        _check_duplicates(single, batch, col.path)
    return single if batch is None else batch


def _metadata(col: _Collector, motors: _Samples, effort_kind: str) -> dict[str, Any]:
    """The ``cdpr`` metadata record, checked against its schema and the messages."""
    path, md = col.path, col.metadata
    where = f"metadata record {METADATA_NAME!r}"
    if md is None:
        return {"robot_name": "", "motor_names": (), "t0_ns": None, "metadata": {}}
    if isinstance(md.get("format_version"), str):  # first, for its hint about newer versions
        check_format_version(md["format_version"], path=path, where=f"{where}, key format_version")
    try:
        validate(md, "mcap_metadata", path=path, error=LogFormatError)
    except LogFormatError as exc:
        raise LogFormatError(exc.what, path=path, where=f"{where}, key {exc.where}" if exc.where else where,
                             hint=exc.hint) from None
    if "effort_kind" in md and md["effort_kind"] != effort_kind:
        raise LogFormatError(f"effort_kind is {md['effort_kind']!r} but {motors.topic} messages carry "
                             f"{effort_kind!r}", path=path, where=f"{where}, key effort_kind")
    names: tuple[str, ...] = ()
    if "motor_names" in md:
        kw = {"path": path, "where": f"{where}, key motor_names"}
        names = parse_motor_names(decode_json(md["motor_names"], **kw), motors.n, **kw)
    t0 = parse_t0_ns(md["t0_ns"], path=path, where=f"{where}, key t0_ns") if "t0_ns" in md else None
    return {"robot_name": md.get("robot_name", ""), "motor_names": names, "t0_ns": t0,
            "metadata": {k: v for k, v in md.items() if k not in RESERVED_KEYS}}


def _platform_truth(col: _Collector, truth: _Samples) -> dict[str, np.ndarray]:
    """A rigid platform's orientation truth (:data:`PLATFORM_TRUTH_TOPIC`): ``quaternion`` (N, 4) qw qx qy qz and
    ``angular_velocity`` (N, 3), one message per truth sample, at its times; {} when the log has none."""
    stream = col.cdr.get(PLATFORM_TRUTH_TOPIC)
    if stream is None or not (stream.pending or stream.done):
        return {}
    ps = stream.samples(None)
    if ps.times.shape != truth.times.shape or (ps.times != truth.times).any():
        raise LogFormatError(f"{ps.times.size} {PLATFORM_TRUTH_TOPIC} messages do not match the {truth.times.size} "
                             f"{truth.topic} {truth.unit} one for one", path=col.path,
                             hint="one platform truth message per truth sample, at its log_time")
    a = ps.arrays
    return {"quaternion": frozen(np.column_stack([a[f"q{c}"] for c in "wxyz"])),
            "angular_velocity": frozen(np.column_stack([a[f"w{c}"] for c in "xyz"]))}


def read_mcap(path: str | Path, *, max_memory: int | None = None) -> Log:
    """Read a cdpr MCAP log (see the module docstring); every problem is a LogFormatError naming ``path``.
    ``max_memory``: ``--max-memory``, the bound of what its chunks decompress (:mod:`cdpr_cli.limits`)."""
    path = Path(path)
    col = _collect(path, max_memory)
    topics = {c.topic for c in col.channels.values()}
    if MOTORS_TOPIC not in topics and MOTORS_BATCH_TOPIC not in topics:
        raise LogFormatError(f"no {MOTORS_TOPIC} channel: not a cdpr log", path=path,
                             hint=f"a cdpr MCAP log has {MOTORS_TOPIC} ({CDR_MOTOR_SCHEMA} or {MOTOR_SCHEMA}) or "
                                  f"{MOTORS_BATCH_TOPIC} ({MOTOR_BATCH_SCHEMA}) messages")
    motors = _samples(col, MOTORS_TOPIC, MOTORS_BATCH_TOPIC, None)
    if motors is None:
        raise LogFormatError(f"no messages on {MOTORS_TOPIC if MOTORS_TOPIC in topics else MOTORS_BATCH_TOPIC}",
                             path=path)
    effort_kind = "current" if "current" in motors.arrays else "torque"
    times = motors.times
    truth = None
    if (tr := _samples(col, TRUTH_TOPIC, TRUTH_BATCH_TOPIC, motors.n)) is not None:
        if tr.times.shape != times.shape:
            raise LogFormatError(f"{tr.times.size} {tr.topic} {tr.unit} for {times.size} {motors.topic} "
                                 f"{motors.unit}", path=path, hint=f"one truth {tr.unit[:-1]} per sample")
        if (diff := tr.times != times).any():
            i = int(np.argmax(diff))
            raise LogFormatError(f"log_time differs from the one of {motors.locate(i)}", path=path,
                                 where=tr.locate(i))
        truth = Truth(**{k: frozen(v) for k, v in tr.arrays.items()}, **_platform_truth(col, tr))
    md = _metadata(col, motors, effort_kind)
    t0 = int(times[0]) if md["t0_ns"] is None else md["t0_ns"]
    # uint64 difference, reinterpreted as int64: exact for |t| < 292 years, then one rounding to seconds.
    t = (times - np.uint64(t0)).view(np.int64) / 1e9
    return Log(t=frozen(t), theta=frozen(motors.arrays["theta"]), effort=frozen(motors.arrays[effort_kind]),
               effort_kind=effort_kind,
               t0_ns=t0, truth=truth, motor_names=md["motor_names"], robot_name=md["robot_name"],
               source=str(path), metadata=md["metadata"])


# -------------------------------------------------------------------------------------------- write

def _sample_times_ns(log: Log, path: Path) -> np.ndarray:
    """Absolute sample times ``t0_ns + round(t * 1e9)`` (uint64), each in [0, 2**32 s) (Foxglove's uint32 sec)."""
    offsets = np.rint(log.t * 1e9)
    limit = _MAX_SEC * 10**9
    if not (np.abs(offsets) < float(limit)).all():
        i = int(np.argmax(np.abs(offsets) >= float(limit)))
        raise InputError(f"t = {float(log.t[i])!r} s at sample {i + 1} is out of the range of MCAP times", path=path)
    offsets = offsets.astype(np.int64)
    for i in (int(np.argmin(offsets)), int(np.argmax(offsets))):  # exact Python ints: t0_ns may be near 2**64
        if not 0 <= log.t0_ns + int(offsets[i]) < limit:
            raise InputError(f"absolute time t0_ns + t = {log.t0_ns + int(offsets[i])} ns at sample {i + 1} is "
                             f"outside [0, 2**32 s)", path=path,
                             hint="MCAP times are ns since the epoch: give the log a t0_ns that makes them positive")
    # All sums are in [0, 2**32 s), so t0_ns < 2 * 2**32 s fits an int64 and nothing overflows.
    return (np.int64(log.t0_ns) + offsets).astype(np.uint64)


def _fields(log: Log) -> tuple[list, dict[str, np.ndarray], list | None, dict[str, np.ndarray] | None]:
    motors = cdr_fields(MOTORS_TOPIC, log.n_motors, log.effort_kind)
    mcols = {"theta": log.theta, log.effort_kind: log.effort}
    tr = log.truth
    if tr is None:
        return motors, mcols, None, None
    return motors, mcols, cdr_fields(TRUTH_TOPIC, log.n_motors), {
        "p": tr.p, "v": tr.v, "theta": tr.theta, "omega": tr.omega, "tension": tr.tension}


def _platform_columns(log: Log) -> dict[str, np.ndarray] | None:
    """The columns of :data:`PLATFORM_TRUTH_FIELDS` (qw … qz, wx … wz) of a rigid platform's truth, else None."""
    tr = log.truth
    if tr is None or tr.quaternion is None:
        return None
    if tr.angular_velocity is None:
        raise ValueError("a platform truth needs its angular velocity with its quaternion")
    return {**{f"q{c}": tr.quaternion[:, j] for j, c in enumerate("wxyz")},
            **{f"w{c}": tr.angular_velocity[:, j] for j, c in enumerate("xyz")}}


WRITE_BLOCK = 1 << 16  # samples encoded at a time


def write_mcap(log: Log, path: str | Path) -> None:
    """Write ``log`` atomically as a cdpr MCAP file (format 1.2): one CDR message per sample on
    ``/cdpr/motors`` (and ``/cdpr/truth``), what Foxglove plots, through :mod:`.mcap_writer`."""
    path = Path(path)
    check_writable(log, path)
    ns = _sample_times_ns(log, path)
    tr = log.truth
    if tr is not None and not tr.complete:
        raise InputError(f"the log's truth has no {', '.join(tr.missing)}: the MCAP layout carries complete truth "
                         "only", path=path, hint="write a .csv log (it carries partial truth)")
    motors, mcols, truth, tcols = _fields(log)
    meta = {
        "format_version": CDR_FORMAT_VERSION, "robot_name": log.robot_name,
        "effort_kind": log.effort_kind, "motor_names": json.dumps(list(log.motor_names)),
        "units": json.dumps(units(log.effort_kind, truth is not None)), "t0_ns": str(log.t0_ns), **log.metadata,
    }
    with atomic_path(path) as tmp:
        w = mcap_writer.CdrMcapWriter(tmp)
        w.channel(MOTORS_TOPIC, CDR_MOTOR_SCHEMA, motors)
        if truth is not None:
            w.channel(TRUTH_TOPIC, CDR_TRUTH_SCHEMA, truth)
        pcols = _platform_columns(log)
        if pcols is not None:
            w.channel(PLATFORM_TRUTH_TOPIC, CDR_PLATFORM_TRUTH_SCHEMA, PLATFORM_TRUTH_FIELDS)
        for s in range(0, ns.size, WRITE_BLOCK):
            part = slice(s, s + WRITE_BLOCK)
            blocks = [{k: v[part] for k, v in mcols.items()}]
            if tcols is not None:
                blocks.append({k: v[part] for k, v in tcols.items()})
            if pcols is not None:
                blocks.append({k: v[part] for k, v in pcols.items()})
            w.add(ns[part], blocks)
        w.close(meta)
