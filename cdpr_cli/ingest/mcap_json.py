"""cdpr's own log format: MCAP with JSON messages (Foxglove-compatible).

Layout of a file written by :func:`write_mcap`:

* profile ``""``, zstd-compressed chunks, chunk CRCs, data-section CRC and summary CRC all on;
* a metadata record ``cdpr`` (``schemas/mcap_metadata.schema.json``): ``format_version``,
  ``robot_name``, ``effort_kind``, ``motor_names`` (JSON list), ``units`` (JSON object), ``t0_ns``,
  plus every entry of ``Log.metadata``;
* channel ``/cdpr/motors`` — schema ``cdpr.MotorState`` (``schemas/mcap_motor_state.schema.json``,
  encoding ``jsonschema``, messages ``json``): ``timestamp`` (Foxglove time), ``theta`` (``null`` =
  missing value) and either ``current`` or ``torque``;
* channel ``/cdpr/truth`` — schema ``cdpr.Truth`` — only for simulated logs, one message per motor
  message with the same ``log_time``.

``log_time = publish_time =`` the sample time in ns since the epoch, so times are quantised to 1 ns:
the writer rounds ``t0_ns + t * 1e9`` to the nearest integer and the reader returns
``t = (log_time - t0_ns) / 1e9`` (bit-exact for times on a 1 ns grid). ``t0_ns`` is the metadata entry
when present, else the first ``log_time``. Messages are read in **file order** (not sorted by time); a
log whose times go backwards is returned as it is.
"""

from __future__ import annotations

import gc
import io
import json
import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter, methodcaller
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Metadata, Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_file
from cdpr_cli.errors import InputError, LogFormatError
from cdpr_cli.ingest._common import (
    FORMAT_VERSION,
    RESERVED_KEYS,
    check_format_version,
    check_writable,
    decode_json,
    parse_motor_names,
    parse_t0_ns,
    units,
)
from cdpr_cli.log import Log, Truth
from cdpr_cli.schemas_util import load_schema, validate

MAGIC = b"\x89MCAP0\r\n"
MOTORS_TOPIC = "/cdpr/motors"
TRUTH_TOPIC = "/cdpr/truth"
MOTOR_SCHEMA = "cdpr.MotorState"
TRUTH_SCHEMA = "cdpr.Truth"
METADATA_NAME = "cdpr"
_SCHEMA_FILES = {MOTOR_SCHEMA: "mcap_motor_state", TRUTH_SCHEMA: "mcap_truth"}
_MAX_SEC = 2**32  # Foxglove time: sec is a uint32
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA, _OP_DATA_END = (
    0x02, 0x03, 0x04, 0x05, 0x06, 0x0C, 0x0F)
_FOOTER_LEN = 1 + 8 + 20  # opcode, record length, summary_start, summary_offset_start, summary_crc
_DATA_END_LEN = 1 + 8 + 4


# --------------------------------------------------------------------------------------------- sniff

def _profile(head: bytes) -> str | None:
    """The header record's profile (``""`` for JSON files, ``"ros2"`` for ROS 2 bags), if readable."""
    try:
        opcode, _length, size = struct.unpack_from("<BQI", head, len(MAGIC))
        if opcode != 0x01:
            return None
        return head[len(MAGIC) + 13: len(MAGIC) + 13 + size].decode("utf-8")
    except (struct.error, UnicodeDecodeError):
        return None


class McapJsonReader:
    """Reader of MCAP files with JSON messages; ROS profiles are left to the ROS readers."""

    def sniff(self, head: bytes, path: Path) -> bool:
        return head.startswith(MAGIC) and _profile(head) not in ("ros1", "ros2")

    def read(self, path: Path) -> Log:
        return read_mcap(path)


# --------------------------------------------------------------------------------------------- read

def _check_integrity(data: bytes, path: Path) -> tuple[int, int, int]:
    """Magic at both ends, the footer, and the summary and data-section CRCs, before parsing anything.

    Checking the CRCs first means a flipped byte is reported as corruption, not as whatever the
    damaged record would have decoded to (and no corrupted length is ever trusted). Returns the
    offsets of the DataEnd record, of the summary section (or the footer if there is none) and of
    the footer.
    """
    if not data:
        raise LogFormatError("file is empty", path=path)
    if not data.startswith(MAGIC):
        raise LogFormatError("not an MCAP file (bad magic bytes)", path=path)
    if len(data) < 2 * len(MAGIC) + _FOOTER_LEN + _DATA_END_LEN or not data.endswith(MAGIC):
        raise LogFormatError("truncated MCAP file: no footer at the end", path=path,
                             hint="the recording was probably cut off; the file cannot be trusted")
    footer_at = len(data) - len(MAGIC) - _FOOTER_LEN
    opcode, length, summary_start, _, summary_crc = struct.unpack_from("<BQQQI", data, footer_at)
    if opcode != _OP_FOOTER or length != 20 or summary_start > footer_at or 0 < summary_start < len(MAGIC):
        raise LogFormatError("corrupt MCAP footer", path=path, where=f"byte {footer_at}")
    section_end = summary_start or footer_at
    if summary_crc and zlib.crc32(memoryview(data)[section_end:len(data) - len(MAGIC) - 4]) != summary_crc:
        raise LogFormatError("summary CRC mismatch: the file is corrupt", path=path,
                             where=f"bytes {section_end}..{footer_at}")
    # The data section ends with a DataEnd record right before the summary (or the footer).
    data_end = section_end - _DATA_END_LEN
    op, size, crc = struct.unpack_from("<BQI", data, max(data_end, 0))
    if data_end < len(MAGIC) or op != _OP_DATA_END or size != 4:
        raise LogFormatError("corrupt MCAP file: no DataEnd record before the summary", path=path,
                             where=f"byte {data_end}")
    if crc and zlib.crc32(memoryview(data)[:data_end]) != crc:
        raise LogFormatError("data CRC mismatch: the file is corrupt", path=path, where=f"bytes 0..{data_end}")
    return data_end, section_end, footer_at


def _chunk_buffer(chunk: Chunk, path: Path, where: str) -> bytes:
    """Decompress a chunk and check its CRC."""
    if chunk.compression == "zstd":
        # The frame's own content size decides the allocation: refuse one that disagrees with the chunk.
        if zstandard.frame_content_size(chunk.data) not in (-1, chunk.uncompressed_size):
            raise LogFormatError("corrupt chunk: sizes disagree", path=path, where=where)
        buf = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise InputError("lz4-compressed MCAP chunk but lz4 is not installed", path=path,
                             where=where, hint="pip install lz4") from None
        buf = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        buf = chunk.data
    else:
        raise LogFormatError(f"unsupported chunk compression {chunk.compression!r}", path=path, where=where)
    if len(buf) != chunk.uncompressed_size:
        raise LogFormatError("corrupt chunk: wrong uncompressed size", path=path, where=where)
    if chunk.uncompressed_crc and zlib.crc32(buf) != chunk.uncompressed_crc:
        raise LogFormatError("chunk CRC mismatch: the file is corrupt", path=path, where=where)
    return buf


_RECORD = struct.Struct("<BQ").unpack_from  # opcode, record length
_MESSAGE = struct.Struct("<BQH4xQ").unpack_from  # ... + channel id, (sequence), log_time


def _stream(raw: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(raw))


class _Collector:
    """Schemas, channels, metadata and the raw message payloads of our two topics, in file order.

    Records are walked here, not with mcap's StreamReader: that one also decodes every MessageIndex
    entry (a third of the reading time) which a full read in file order never needs. The records we
    use are parsed by mcap's own record classes; CRCs are checked by :func:`_check_integrity` and
    :func:`_chunk_buffer`.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, str] | None = None
        self.times: dict[str, list[int]] = {MOTORS_TOPIC: [], TRUTH_TOPIC: []}
        self.payloads: dict[str, list[bytes]] = {MOTORS_TOPIC: [], TRUTH_TOPIC: []}
        # channel id -> (times, payloads) of its topic, or None for somebody else's topic (ignored)
        self._route: dict[int, tuple[list[int], list[bytes]] | None] = {}

    def schema(self, rec: Schema) -> None:
        self.schemas[rec.id] = rec

    def channel(self, rec: Channel, where: str) -> None:
        self.channels[rec.id] = rec
        if rec.topic not in self.times:
            self._route[rec.id] = None
            return
        expected = MOTOR_SCHEMA if rec.topic == MOTORS_TOPIC else TRUTH_SCHEMA
        schema = self.schemas.get(rec.schema_id)
        if schema is None:
            raise LogFormatError(f"channel {rec.topic} has no schema (id {rec.schema_id})",
                                 path=self.path, where=where)
        problems = []
        if schema.name != expected:
            problems.append(f"schema {schema.name!r} instead of {expected!r}")
        if schema.encoding != SchemaEncoding.JSONSchema:
            problems.append(f"schema encoding {schema.encoding!r} instead of 'jsonschema'")
        if rec.message_encoding != MessageEncoding.JSON:
            problems.append(f"message encoding {rec.message_encoding!r} instead of 'json'")
        if problems:
            raise LogFormatError(f"channel {rec.topic} has " + ", ".join(problems), path=self.path, where=where)
        self._route[rec.id] = (self.times[rec.topic], self.payloads[rec.topic])

    def meta(self, rec: Metadata, where: str) -> None:
        if rec.name != METADATA_NAME:
            return
        if self.metadata is not None:
            raise LogFormatError(f"two metadata records named {METADATA_NAME!r}", path=self.path, where=where)
        self.metadata = dict(rec.metadata)

    def walk(self, buf: bytes, start: int, end: int, where: str, *, top: bool) -> None:
        """Handle the records in ``buf[start:end]`` (the file's data section, or a decompressed chunk).

        The hot loop: one struct call per message record, payloads sliced straight into the lists.
        """
        routes, off = self._route, start
        while off < end:
            try:
                opcode, length, channel_id, log_time = _MESSAGE(buf, off)
            except struct.error:  # a record shorter than a message header, at the very end
                (opcode, length), channel_id, log_time = _RECORD(buf, off), -1, 0
            body, off = off + 9, off + 9 + length
            if off > end:
                raise LogFormatError("corrupt MCAP: a record runs past the end of its section", path=self.path,
                                     where=f"{where}, record at byte {body - 9}")
            if opcode == _OP_MESSAGE:
                if length < 22:
                    raise LogFormatError("corrupt MCAP: message record too short", path=self.path,
                                         where=f"{where}, record at byte {body - 9}")
                route = routes.get(channel_id, False)
                if route is False:
                    raise LogFormatError(f"message on undeclared channel id {channel_id}", path=self.path,
                                         where=f"{where}, record at byte {body - 9}")
                if route is not None:
                    route[0].append(log_time)
                    route[1].append(buf[body + 22: off])
            elif opcode == _OP_SCHEMA:
                self.schema(Schema.read(_stream(buf[body:off])))
            elif opcode == _OP_CHANNEL:
                self.channel(Channel.read(_stream(buf[body:off])), f"{where}, record at byte {body - 9}")
            elif top and opcode == _OP_CHUNK:
                at = f"chunk at byte {body - 9}"
                inner = _chunk_buffer(Chunk.read(_stream(buf[body:off])), self.path, at)
                self.walk(inner, 0, len(inner), at, top=False)
            elif top and opcode == _OP_METADATA:
                self.meta(Metadata.read(_stream(buf[body:off])), f"record at byte {body - 9}")


def _collect(data: bytes, path: Path) -> _Collector:
    """One pass over the data section in file order, then the summary (for channels without messages)."""
    data_end, summary_start, footer_at = _check_integrity(data, path)
    col = _Collector(path)
    try:
        col.walk(data, len(MAGIC), data_end, "data section", top=True)
        col.walk(data, summary_start, footer_at, "summary section", top=False)
    except (McapError, ValueError, struct.error, zstandard.ZstdError, RuntimeError, OverflowError,
            MemoryError, IndexError, KeyError, EOFError) as exc:
        raise LogFormatError(f"corrupt MCAP file ({type(exc).__name__}: {exc})", path=path) from None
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
    """json-decode every payload, with C-level loops and the GC paused (it costs ~50% on many small dicts).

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


def _decode_topic(col: _Collector, topic: str, schema_name: str, fields: list[_Array] | None,
                  n: int | None) -> tuple[dict[str, np.ndarray], int]:
    """Decode, validate and convert the messages of one topic; returns (arrays, motor count)."""
    path, times = col.path, col.times[topic]

    def where(i: int) -> str:
        return f"{topic} message {i + 1} (log_time {times[i]})"

    msgs = _loads(col.payloads[topic], where, path)
    if fields is None and isinstance(msgs[0], dict) and ("current" in msgs[0]) == ("torque" in msgs[0]):
        raise LogFormatError("a motor message needs exactly one of 'current' and 'torque'", path=path,
                             where=where(0))
    # Full JSON-Schema validation of the first message only: jsonschema takes ~90 us per motor message
    # (measured here), which would cap reading at ~11k samples/s. All other messages get the structural
    # checks of _fast_arrays (types, lengths, finiteness, key sets), which enforce everything the schema
    # says plus what it cannot (equal lengths across fields and messages).
    try:
        validate(msgs[0], _SCHEMA_FILES[schema_name], path=path, error=LogFormatError)
    except LogFormatError as exc:
        raise LogFormatError(exc.what, path=path, where=f"{where(0)}, key {exc.where}" if exc.where
                             else where(0), hint=exc.hint) from None
    if fields is None:  # motors: the effort key of the first message decides for the whole log
        effort_key = "current" if "current" in msgs[0] else "torque"
        fields = [_Array("theta", None, nullable=True), _Array(effort_key, None)]
    if n is None:
        n = len(msgs[0]["theta"])
    arrays = _fast_arrays(msgs, fields, n)
    if arrays is None:
        for i, msg in enumerate(msgs):
            _check_one(msg, fields, n, path, where(i))
        raise LogFormatError(f"malformed {topic} messages", path=path)  # pragma: no cover - checks agree
    return arrays, n


def _metadata(col: _Collector, n: int, effort_kind: str) -> dict[str, Any]:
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
        raise LogFormatError(f"effort_kind is {md['effort_kind']!r} but {MOTORS_TOPIC} messages carry "
                             f"{effort_kind!r}", path=path, where=f"{where}, key effort_kind")
    names: tuple[str, ...] = ()
    if "motor_names" in md:
        kw = {"path": path, "where": f"{where}, key motor_names"}
        names = parse_motor_names(decode_json(md["motor_names"], **kw), n, **kw)
    t0 = parse_t0_ns(md["t0_ns"], path=path, where=f"{where}, key t0_ns") if "t0_ns" in md else None
    return {"robot_name": md.get("robot_name", ""), "motor_names": names, "t0_ns": t0,
            "metadata": {k: v for k, v in md.items() if k not in RESERVED_KEYS}}


def read_mcap(path: str | Path) -> Log:
    """Read a cdpr MCAP log (see the module docstring); every problem is a LogFormatError naming ``path``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
    col = _collect(data, path)
    if not any(c.topic == MOTORS_TOPIC for c in col.channels.values()):
        raise LogFormatError(f"no {MOTORS_TOPIC} channel: not a cdpr log", path=path,
                             hint=f"a cdpr MCAP log has {MOTORS_TOPIC} ({MOTOR_SCHEMA}) messages")
    if not col.times[MOTORS_TOPIC]:
        raise LogFormatError(f"no messages on {MOTORS_TOPIC}", path=path)
    motors, n = _decode_topic(col, MOTORS_TOPIC, MOTOR_SCHEMA, None, None)
    effort_kind = "current" if "current" in motors else "torque"
    times = np.array(col.times[MOTORS_TOPIC], dtype=np.uint64)
    truth = None
    if col.times[TRUTH_TOPIC]:
        arrays, _ = _decode_topic(col, TRUTH_TOPIC, TRUTH_SCHEMA, [
            _Array("p", 3), _Array("v", 3), _Array("theta", None), _Array("omega", None),
            _Array("tension", None)], n)
        truth_times = np.array(col.times[TRUTH_TOPIC], dtype=np.uint64)
        if truth_times.shape != times.shape:
            raise LogFormatError(f"{truth_times.size} {TRUTH_TOPIC} messages for {times.size} "
                                 f"{MOTORS_TOPIC} messages", path=path, hint="one truth message per sample")
        if not np.array_equal(truth_times, times):
            i = int(np.argmax(truth_times != times))
            raise LogFormatError(f"log_time differs from the one of {MOTORS_TOPIC} message {i + 1} "
                                 f"({times[i]})", path=path,
                                 where=f"{TRUTH_TOPIC} message {i + 1} (log_time {truth_times[i]})")
        truth = Truth(**arrays)
    md = _metadata(col, n, effort_kind)
    t0 = int(times[0]) if md["t0_ns"] is None else md["t0_ns"]
    # uint64 difference, reinterpreted as int64: exact for |t| < 292 years, then one rounding to seconds.
    t = (times - np.uint64(t0)).view(np.int64) / 1e9
    return Log(t=t, theta=motors["theta"], effort=motors[effort_kind], effort_kind=effort_kind, t0_ns=t0,
               truth=truth, motor_names=md["motor_names"], robot_name=md["robot_name"], source=str(path),
               metadata=md["metadata"])


# -------------------------------------------------------------------------------------------- write

def _sample_times_ns(log: Log, path: Path) -> list[int]:
    """Absolute sample times ``t0_ns + round(t * 1e9)``, each in [0, 2**32 s) (Foxglove's uint32 sec)."""
    offsets = np.rint(log.t * 1e9)
    limit = float(_MAX_SEC * 10**9)
    if not (np.abs(offsets) < limit).all():
        i = int(np.argmax(np.abs(offsets) >= limit))
        raise InputError(f"t = {float(log.t[i])!r} s at sample {i + 1} is out of the range of MCAP times", path=path)
    ns = [log.t0_ns + o for o in offsets.astype(np.int64).tolist()]
    lo, hi = min(ns), max(ns)
    if lo < 0 or hi >= _MAX_SEC * 10**9:
        i = ns.index(lo if lo < 0 else hi)
        raise InputError(f"absolute time t0_ns + t = {ns[i]} ns at sample {i + 1} is outside "
                         f"[0, 2**32 s)", path=path,
                         hint="MCAP times are ns since the epoch: give the log a t0_ns that makes them positive")
    return ns


def _payloads(ns: list[int], arrays: list[tuple[str, np.ndarray]]) -> list[bytes]:
    """JSON messages, formatted with one ``%`` per message (float repr = shortest round-trip text)."""
    parts = ['{"timestamp":{"sec":%d,"nsec":%d}']
    columns: list[list[Any]] = [[v // 10**9 for v in ns], [v % 10**9 for v in ns]]
    nan = False
    for name, arr in arrays:
        parts.append(f'"{name}":[' + ",".join(["%r"] * arr.shape[1]) + "]")
        columns.extend(arr.T.tolist())
        nan = nan or bool(np.isnan(arr).any())
    template = ",".join(parts) + "}"
    texts = [template % row for row in zip(*columns, strict=True)]
    if nan:  # only theta may hold NaN (check_writable), written as JSON null
        texts = [s.replace("nan", "null") for s in texts]
    return [s.encode("ascii") for s in texts]


def _schema_bytes(name: str) -> bytes:
    return json.dumps(load_schema(_SCHEMA_FILES[name]), indent=2).encode("utf-8")


def write_mcap(log: Log, path: str | Path) -> None:
    """Write ``log`` atomically as a cdpr MCAP file (see the module docstring for the layout)."""
    path = Path(path)
    check_writable(log, path)
    ns = _sample_times_ns(log, path)
    motors = _payloads(ns, [("theta", log.theta), (log.effort_kind, log.effort)])
    truth = None if log.truth is None else _payloads(ns, [
        ("p", log.truth.p), ("v", log.truth.v), ("theta", log.truth.theta), ("omega", log.truth.omega),
        ("tension", log.truth.tension)])
    meta = {
        "format_version": FORMAT_VERSION, "robot_name": log.robot_name, "effort_kind": log.effort_kind,
        "motor_names": json.dumps(list(log.motor_names)),
        "units": json.dumps(units(log.effort_kind, truth is not None)), "t0_ns": str(log.t0_ns),
        **log.metadata,
    }
    with atomic_file(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        writer.start(profile="", library=f"cdpr {__version__}")
        writer.add_metadata(METADATA_NAME, meta)
        channels = []
        for topic, schema, payloads in ((MOTORS_TOPIC, MOTOR_SCHEMA, motors), (TRUTH_TOPIC, TRUTH_SCHEMA, truth)):
            if payloads is not None:
                sid = writer.register_schema(schema, SchemaEncoding.JSONSchema, _schema_bytes(schema))
                channels.append((writer.register_channel(topic, MessageEncoding.JSON, sid), payloads))
        add = writer.add_message
        for i, stamp in enumerate(ns):
            for cid, payloads in channels:
                add(cid, stamp, payloads[i], stamp, sequence=i & 0xFFFFFFFF)
        writer.finish()

