"""The MCAP layouts cdpr wrote before format 1.2 (per-sample JSON, ``cdpr.batch`` batches, both), for the
tests and benchmarks that check old files stay readable. cdpr itself writes per-sample CDR only."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from cdpr_cli.atomic import atomic_file
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest._common import FORMAT_VERSION, check_writable, units
from cdpr_cli.ingest.mcap_json import (
    _SCHEMA_FILES,
    BATCH_ENCODING,
    BATCH_FORMAT_VERSION,
    BATCH_SIZE,
    METADATA_NAME,
    MOTOR_BATCH_SCHEMA,
    MOTOR_SCHEMA,
    MOTORS_BATCH_TOPIC,
    MOTORS_TOPIC,
    TRUTH_BATCH_SCHEMA,
    TRUTH_BATCH_TOPIC,
    TRUTH_SCHEMA,
    TRUTH_TOPIC,
    _sample_times_ns,
)
from cdpr_cli.log import Log
from cdpr_cli.schemas_util import load_schema

AUTO_BATCH_SAMPLES = 50_000  # layout "auto": per-sample messages up to this many samples, batches above
LAYOUTS = ("auto", "samples", "batched", "both")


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


def batch_payloads(ns: np.ndarray, head: dict[str, Any], arrays: Sequence[np.ndarray],
                   size: int) -> Iterator[bytes]:
    """Batch messages (message encoding ``cdpr.batch``) of ``size`` samples, one at a time: a compact JSON
    header line (``count`` and ``head``), then the uint64 times and each array's rows, little-endian.

    The layout of the batched log channels and of estimate.mcap's ``/cdpr/estimate_batch`` (1-D arrays).
    """
    blocks = [ns.astype("<u8"), *(np.ascontiguousarray(a, dtype="<f8") for a in arrays)]
    for s in range(0, ns.size, size):
        e = min(s + size, ns.size)
        header = json.dumps({"count": e - s, **head}, separators=(",", ":")).encode("ascii")
        yield b"".join([header, b"\n", *(b[s:e].tobytes() for b in blocks)])


def _schema_bytes(name: str) -> bytes:
    return json.dumps(load_schema(_SCHEMA_FILES[name]), indent=2).encode("utf-8")


def write_legacy_mcap(log: Log, path: str | Path, *, layout: str = "auto", batch_size: int = BATCH_SIZE) -> None:
    """Write ``log`` atomically as a cdpr MCAP file (see the module docstring for the layouts).

    ``layout``: ``"samples"`` (one message per sample, what Foxglove plots), ``"batched"`` (``batch_size``
    samples per message, fast), ``"both"``, or ``"auto"``: samples up to :data:`AUTO_BATCH_SAMPLES`
    samples, batched above.
    """
    path = Path(path)
    if layout not in LAYOUTS:
        raise ConfigError(f"unknown MCAP layout {layout!r}", path=path, hint="one of " + ", ".join(LAYOUTS))
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch size {batch_size!r} is not a positive integer", path=path)
    check_writable(log, path)
    ns = _sample_times_ns(log, path)
    if layout == "auto":
        layout = "batched" if log.n_samples > AUTO_BATCH_SAMPLES else "samples"
    tr = log.truth
    theta = np.where(np.isnan(log.theta), np.nan, log.theta)  # one NaN bit pattern, as JSON null reads back
    single: list[tuple[str, str, list[bytes]]] = []
    batch: list[tuple[str, str, Iterator[bytes]]] = []
    if layout in ("samples", "both"):
        ns_list = ns.tolist()
        single.append((MOTORS_TOPIC, MOTOR_SCHEMA, _payloads(ns_list, [("theta", theta),
                                                                       (log.effort_kind, log.effort)])))
        if tr is not None:
            single.append((TRUTH_TOPIC, TRUTH_SCHEMA, _payloads(ns_list, [
                ("p", tr.p), ("v", tr.v), ("theta", tr.theta), ("omega", tr.omega), ("tension", tr.tension)])))
    if layout in ("batched", "both"):
        head = {"motors": log.n_motors}
        batch.append((MOTORS_BATCH_TOPIC, MOTOR_BATCH_SCHEMA, iter(batch_payloads(
            ns, {**head, "effort": log.effort_kind}, [theta, log.effort], batch_size))))
        if tr is not None:
            batch.append((TRUTH_BATCH_TOPIC, TRUTH_BATCH_SCHEMA, iter(batch_payloads(
                ns, head, [tr.p, tr.v, tr.theta, tr.omega, tr.tension], batch_size))))
    meta = {
        "format_version": BATCH_FORMAT_VERSION if batch else FORMAT_VERSION, "robot_name": log.robot_name,
        "effort_kind": log.effort_kind, "motor_names": json.dumps(list(log.motor_names)),
        "units": json.dumps(units(log.effort_kind, tr is not None)), "t0_ns": str(log.t0_ns), **log.metadata,
    }
    with atomic_file(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        writer.start(profile="", library="cdpr (legacy layouts)")
        writer.add_metadata(METADATA_NAME, meta)
        channels: dict[str, list] = {"single": [], "batch": []}
        for kind, streams in (("batch", batch), ("single", single)):
            for topic, schema, payloads in streams:
                sid = writer.register_schema(schema, SchemaEncoding.JSONSchema, _schema_bytes(schema))
                encoding = BATCH_ENCODING if kind == "batch" else MessageEncoding.JSON
                cid = writer.register_channel(topic, encoding, sid)
                channels[kind].append((cid, payloads))
        add, stamps = writer.add_message, ns.tolist()
        step = batch_size if batch else len(stamps)
        for b, start in enumerate(range(0, len(stamps), step)):
            for cid, payloads in channels["batch"]:  # a batch, then (layout "both") its samples one by one
                add(cid, stamps[start], next(payloads), stamps[start], sequence=b & 0xFFFFFFFF)
            for i in range(start, min(start + step, len(stamps))):
                for cid, payloads in channels["single"]:
                    add(cid, stamps[i], payloads[i], stamps[i], sequence=i & 0xFFFFFFFF)
        writer.finish()
