"""Reference trajectories measured beside the robot (a laser tracker, motion capture): ``--reference FILE``.

Three formats, recognised by content:

* **ROS 2** (an MCAP file with the ``ros2`` profile, or a rosbag2 directory — the JointState log's own bag
  is fine): one topic of ``geometry_msgs/msg/PointStamped``, ``PoseStamped`` or ``TransformStamped``
  (``--reference-topic``, or the only such topic), times from ``header.stamp`` (``log_time`` when every
  stamp is zero), read with the MCAP/CDR machinery of :mod:`cdpr_cli.ingest.ros2`; a pose's or transform's
  orientation is kept (``Reference.q``, for a rigid platform's evaluation);
* **TUM** (``t x y z qx qy qz qw`` per line, whitespace-separated, ``#`` comments): what evo reads and
  writes; stamps of 10⁹ s and more are taken as absolute (since 1970); the orientation is kept as ``q``;
* **CSV** (``t,x,y,z[,vx,vy,vz]``): a header line, ``,``/``;``/tab delimiters, the column mapping and
  time units of the log CSV reader (``--reference-columns t=time_s,x=X,...``, ``--reference-time-unit``)
  and ``--reference-length-unit m|mm`` for positions (and velocities per second).

Rows with a missing or non-finite value are skipped and counted (``n_skipped``), never evaluated; text
that is not a number is an error naming the line. Stamps that go back in time are refused naming the line
or message; a repeated stamp keeps its first row, counted in ``n_skipped``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_cli import limits
from cdpr_cli.errors import ConfigError, InputError, LogFormatError, warn
from cdpr_cli.ingest.options import _TIME_ALIASES, TIME_UNITS
from cdpr_cli.inputs import open_input, read_input

POINT_TYPES = {
    "geometry_msgs/msg/PointStamped": ("point",),
    "geometry_msgs/msg/PoseStamped": ("pose", "position"),
    "geometry_msgs/msg/TransformStamped": ("transform", "translation"),
}
# where each type's orientation (geometry_msgs/Quaternion x y z w) is: a point has none
ORIENTATION_OF = {"geometry_msgs/msg/PoseStamped": ("pose", "orientation"),
                  "geometry_msgs/msg/TransformStamped": ("transform", "rotation")}
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}
_CANON = ("t", "x", "y", "z", "vx", "vy", "vz")
_ABSOLUTE_S = 1e9  # a TUM stamp of this many seconds or more is a time since 1970 (2001 onwards)


@dataclass(frozen=True)
class ReferenceOptions:
    """How to read ``--reference``: the ROS 2 topic, a CSV column mapping, time and length units, and the
    memory budget (``--max-memory``; None: :func:`cdpr_cli.limits.max_memory`'s)."""

    topic: str | None = None
    columns: tuple[tuple[str, str], ...] | None = None
    time_unit: str | None = None
    length_unit: str = "m"
    max_memory: int | None = None

    def __post_init__(self) -> None:
        if self.length_unit not in LENGTH_UNITS:
            raise ConfigError(f"unknown length unit {self.length_unit!r}", where="--reference-length-unit",
                              hint=", ".join(LENGTH_UNITS))
        if self.time_unit is not None:
            unit = _TIME_ALIASES.get(self.time_unit, self.time_unit)
            if unit not in TIME_UNITS:
                raise ConfigError(f"unknown time unit {self.time_unit!r}", where="--reference-time-unit",
                                  hint=", ".join(TIME_UNITS))
            object.__setattr__(self, "time_unit", unit)
        for key, col in self.columns or ():
            if key not in _CANON:
                raise ConfigError(f"{key!r} is not a reference column", where="--reference-columns",
                                  hint="map " + ", ".join(_CANON))
            if not col:
                raise ConfigError(f"no file column given for {key}", where="--reference-columns")


@dataclass(frozen=True, eq=False)
class Reference:
    """A measured trajectory on its own clock: ``t`` (M,) s since ``t0_ns`` (0 = a relative clock),
    strictly increasing; ``p`` (M, 3) m; ``v`` (M, 3) m/s when the file carries velocities;
    ``stamps`` (M,) the file's own times in seconds (what a TUM export of the pairs writes); ``q`` (M, 4) the
    orientations as the file gives them, quaternions qw qx qy qz (not normalised; None: a file of points)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray | None
    t0_ns: int
    stamps: np.ndarray
    source: str
    kind: str
    n_rows: int  # rows/messages in the file
    n_skipped: int  # of them: non-finite or a repeated stamp
    q: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])


def _finish(t: np.ndarray, p: np.ndarray, v: np.ndarray | None, t0_ns: int, stamps: np.ndarray, path: Path,
            kind: str, rows: np.ndarray | None = None, row: str = "line", q: np.ndarray | None = None) -> Reference:
    """Drop non-finite rows, sort by time, drop repeated stamps; refuse a reference with under 2 samples, and
    one whose samples go back in time (``rows``: each sample's number in the file, a ``row`` — line or message).
    The orientations ``q`` follow the rows kept (a non-finite one does not drop its row: the positions stand)."""
    n_rows = int(t.shape[0])
    ok = np.isfinite(t) & np.isfinite(p).all(axis=1)
    if v is not None:
        ok &= np.isfinite(v).all(axis=1)
    if rows is not None:
        check_time_order(t[ok], np.asarray(rows)[ok], path, row)
    t, p, stamps = t[ok], p[ok], stamps[ok]
    v = None if v is None else v[ok]
    q = None if q is None else q[ok]
    order = np.argsort(t, kind="stable")
    keep = order[np.concatenate([[True], np.diff(t[order]) > 0])] if t.size else order
    t, p, stamps = t[keep], p[keep], stamps[keep]
    v = None if v is None else v[keep]
    q = None if q is None else q[keep]
    skipped = n_rows - int(t.shape[0])
    if t.shape[0] < 2:
        raise InputError(f"{t.shape[0]} usable sample(s) of {n_rows} ({skipped} skipped: non-finite or repeated "
                         "times); at least 2 are needed", path=path)
    return Reference(t=t, p=p, v=v, t0_ns=int(t0_ns), stamps=stamps, source=str(path), kind=kind, n_rows=n_rows,
                     n_skipped=skipped, q=q)


def check_time_order(t: np.ndarray, rows: np.ndarray, path: Path, row: str = "line") -> None:
    """Refuse stamps that go back in time (``rows``: the samples' line or message numbers in the file): a tracker
    writes its samples in time order, so a step back is a damaged or concatenated file, whose sorted samples
    would pair positions with the wrong times (100 reversed stamps: an APE of 3.66 mm for a true 0.067 mm)."""
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0])
        raise InputError(f"stamps go back in time: {t[i + 1]:.9g} s after {t[i]:.9g} s ({row} {rows[i]}), "
                         f"{back.size} step(s) back in all", path=path, where=f"{row} {rows[i + 1]}",
                         hint="a reference's samples must be in time order: sort the file by time if only its "
                              "order is wrong")


def read_reference(path: str | Path, options: ReferenceOptions | None = None) -> Reference:
    """Read a reference trajectory file of any of the three formats (see the module docstring)."""
    from cdpr_cli.ingest import ros2

    path = Path(path)
    options = options or ReferenceOptions()
    if not path.exists():
        raise InputError("no such file", path=path, where="--reference")
    try:
        if path.is_dir():
            head = b""
        else:
            with open_input(path, where="--reference") as fh:  # (a FIFO or a device: refused)
                head = fh.read(4096)
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
    is_bag = path.is_dir() or head.startswith(ros2.MAGIC) or path.name.endswith((".yaml", ".yml"))
    if options.topic is not None and not is_bag:
        raise ConfigError("only applies to a ROS 2 bag reference", where="--reference-topic", path=path)
    if is_bag:
        if options.columns is not None or options.time_unit is not None or options.length_unit != "m":
            raise ConfigError("--reference-columns/-time-unit/-length-unit apply to a CSV reference, not a ROS 2 "
                              "bag", path=path)
        return read_ros2_reference(path, options.topic, options.max_memory)
    if not head.strip():
        raise LogFormatError("file is empty", path=path)
    if _looks_tum(head):
        if options.columns is not None or options.time_unit is not None:
            raise ConfigError("--reference-columns/-time-unit apply to a CSV reference, not a TUM file", path=path)
        return read_tum(path, LENGTH_UNITS[options.length_unit], options.max_memory)
    return read_reference_csv(path, options)


# ------------------------------------------------------------------------------------------------- TUM

def _looks_tum(head: bytes) -> bool:
    for line in head.decode("utf-8", errors="replace").splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            return False
        try:
            [float(x) for x in parts]
        except ValueError:
            return False
        return True
    return False


def read_tum(path: Path, length_scale: float = 1.0, max_memory: int | None = None) -> Reference:
    """A TUM trajectory file: ``timestamp x y z qx qy qz qw`` per line (the orientation kept as qw qx qy qz); at most
    bytes and lines that fit the memory budget (``max_memory``, :data:`cdpr_cli.limits.TUM_PARSE_COST`)."""
    cost, budget = limits.TUM_PARSE_COST, limits.max_memory(max_memory)
    data = read_input(path, limits.text_budget(max_memory, cost), hint=limits.MEMORY_HINT,
                      what=f"a text reference may be with a {budget}-byte memory budget")
    limits.check_parse_cost(len(data), data.count(b"\n") + 1, cost, max_memory, path=path, items="lines")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise LogFormatError("not UTF-8 text", path=path) from None
    del data
    lines = text.splitlines()
    del text  # (the lines hold it)
    arr, n = np.empty((len(lines), 8)), 0  # rows in an array, not a list of lists: ~5x less memory
    numbers = np.empty(len(lines), dtype=np.int64)  # each row's line in the file, for the stamps' order check
    for number, line in enumerate(lines, start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            raise LogFormatError(f"{len(parts)} fields, a TUM line has 8 (t x y z qx qy qz qw)", path=path,
                                 where=f"line {number}")
        try:
            arr[n] = [float(x) for x in parts]
        except ValueError:
            bad = next(x for x in parts if not _is_float(x))
            raise LogFormatError(f"{bad[:40]!r} is not a number", path=path, where=f"line {number}") from None
        numbers[n] = number
        n += 1
    if not n:
        raise LogFormatError("no trajectory lines", path=path)
    del lines
    arr = arr[:n]
    stamps = arr[:, 0]
    finite = stamps[np.isfinite(stamps)]
    t0_ns, t = 0, stamps.copy()
    if finite.size and finite.min() >= _ABSOLUTE_S:
        first = float(finite.min())
        t0_ns, t = round(first * 1e9), stamps - first
    return _finish(t, arr[:, 1:4] * length_scale, None, t0_ns, stamps, path, "tum", rows=numbers[:n],
                   q=arr[:, [7, 4, 5, 6]])


def _is_float(x: str) -> bool:
    try:
        float(x)
    except ValueError:
        return False
    return True


# ------------------------------------------------------------------------------------------------- CSV

def read_reference_csv(path: Path, options: ReferenceOptions) -> Reference:
    """A CSV reference: ``t,x,y,z[,vx,vy,vz]`` (or mapped columns), times in ``time_unit`` (default s)."""
    from cdpr_cli.ingest.csv_mapped import parse_numbers, read_header, read_rows

    head = read_header(path, options.max_memory, "a text reference")
    header, where = list(head.columns), head.where
    mapping = dict(options.columns or ())
    for key, col in mapping.items():
        if col not in header:
            raise LogFormatError(f"column {col!r} (mapped to {key}) is not in the header", path=path, where=where,
                                 hint="columns: " + ", ".join(header[:12]))
    for key in _CANON:
        if key not in mapping and key in header and key not in mapping.values():
            mapping[key] = key
    if missing := [k for k in ("t", "x", "y", "z") if k not in mapping]:
        raise LogFormatError(f"no column for {', '.join(missing)}", path=path, where=where,
                             hint="a reference CSV has t,x,y,z[,vx,vy,vz]; map other names with "
                                  "--reference-columns t=TIME,x=X,...")
    vel = [k for k in ("vx", "vy", "vz") if k in mapping]
    if vel and len(vel) != 3:
        raise LogFormatError(f"velocity columns {', '.join(vel)} without the others", path=path, where=where,
                             hint="give vx, vy and vz, or none (then the velocity is differentiated)")
    rows = read_rows(path, head, list(dict.fromkeys(mapping.values())))
    frame, first = rows.frame, rows.first

    def column(key: str) -> np.ndarray:
        cells = frame[mapping[key]].str.strip()
        vals = parse_numbers(cells, rows.decimal)
        bad = np.isnan(vals) & ~cells.str.lower().isin(("", "nan")).to_numpy()
        if bad.any():
            i = int(np.argmax(bad))
            raise LogFormatError(f"{cells.iloc[i][:40]!r} is not a number", path=path,
                                 where=f"line {first + i}, column {mapping[key]} ({key})")
        return vals

    t_raw = column("t")
    scale, epoch = TIME_UNITS[options.time_unit or "s"]
    t0_ns = 0
    t = t_raw * scale
    if epoch:
        fin = t_raw[np.isfinite(t_raw)]
        if fin.size:
            t0_ns = round(float(fin.min()) * scale * 1e9)
            t = (t_raw - fin.min()) * scale
    ls = LENGTH_UNITS[options.length_unit]
    p = np.column_stack([column(k) for k in ("x", "y", "z")]) * ls
    v = np.column_stack([column(k) for k in ("vx", "vy", "vz")]) * ls if vel else None
    stamps = t + t0_ns * 1e-9
    return _finish(t, p, v, t0_ns, stamps, path, "csv", rows=first + np.arange(t.shape[0]))


# ----------------------------------------------------------------------------------------------- ROS 2

def read_ros2_reference(path: Path, topic: str | None = None, max_memory: int | None = None) -> Reference:
    """The point/pose/transform messages of one topic of a ROS 2 bag (see the module docstring)."""
    from mcap.well_known import MessageEncoding, SchemaEncoding

    from cdpr_cli.ingest import ros2

    try:
        files, compression = ros2.bag_files(path)
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
    if not files:
        raise LogFormatError("no .mcap file in the bag directory", path=path)
    col = ros2._collect(files, compression, max_memory)

    def listing() -> str:
        return ", ".join(f"{t} ({v[0] or '?'})" for t, v in sorted(col.topics.items())) or "none"

    kinds = ", ".join(k.rsplit("/", 1)[1] for k in POINT_TYPES)
    if topic is not None:
        if topic not in col.topics:
            raise LogFormatError(f"no topic {topic!r} in the bag", path=path, where="--reference-topic",
                                 hint=f"topics: {listing()}")
        if col.topics[topic][0] not in POINT_TYPES:
            raise LogFormatError(f"topic {topic} carries {col.topics[topic][0] or 'no schema'}, not a "
                                 f"geometry_msgs {kinds}", path=path, where="--reference-topic",
                                 hint=f"topics: {listing()}")
    else:
        cands = sorted(t for t, v in col.topics.items() if v[0] in POINT_TYPES)
        if not cands:
            raise LogFormatError(f"no geometry_msgs {kinds} topic in the bag", path=path,
                                 hint=f"topics: {listing()}")
        if len(cands) > 1:
            raise LogFormatError(f"{len(cands)} reference topics: {', '.join(cands)}", path=path,
                                 hint="choose one with --reference-topic")
        topic = cands[0]
    typ, schema_enc, msg_enc = col.topics[topic]
    if schema_enc != SchemaEncoding.ROS2 or msg_enc != MessageEncoding.CDR:
        raise LogFormatError(f"topic {topic} has schema encoding {schema_enc!r} and message encoding {msg_enc!r}",
                             path=path, hint="cdpr decodes ros2msg schemas with CDR messages")
    raw = col.messages.get(topic) or []
    if not raw:
        raise LogFormatError(f"no messages on {topic}", path=path)
    decode = ros2._decoder(col.schema_of[topic], path, topic)
    attrs, rot_attrs = POINT_TYPES[typ], ORIENTATION_OF.get(typ)
    M = len(raw)
    stamps = np.zeros(M, dtype=np.int64)
    p = np.empty((M, 3))
    q = None if rot_attrs is None else np.empty((M, 4))
    for i, (_, payload) in enumerate(raw):
        try:
            msg = decode(payload)
            sec, nsec = int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)
            obj = msg
            for a in attrs:
                obj = getattr(obj, a)
            p[i] = (float(obj.x), float(obj.y), float(obj.z))
            if q is not None:
                r = getattr(getattr(msg, rot_attrs[0]), rot_attrs[1])
                q[i] = (float(r.w), float(r.x), float(r.y), float(r.z))
        except Exception as exc:  # noqa: BLE001 - the CDR decoder raises many types on damaged bytes
            raise LogFormatError(f"message cannot be decoded as {typ} ({type(exc).__name__}: {str(exc)[:80]})",
                                 path=path, where=f"{topic} message {i + 1}") from None
        if sec < 0 or nsec >= 1_000_000_000:
            raise LogFormatError(f"header.stamp is not a time since 1970 (sec = {sec}, nanosec = {nsec})",
                                 path=path, where=f"{topic} message {i + 1}")
        stamps[i] = sec * 1_000_000_000 + nsec
    if not stamps.any():
        warn(f"{path}: header.stamp is zero in every {topic} message; using the bag's receive time (log_time)")
        stamps = np.array([lt for lt, _ in raw], dtype=np.uint64).astype(np.int64)
    t0 = int(stamps.min())
    t = (stamps - t0) / 1e9
    return _finish(t, p, None, t0, t + t0 * 1e-9, path, f"ros2 {typ.rsplit('/', 1)[1]} {topic}",
                   rows=np.arange(1, M + 1), row=f"{topic} message", q=q)
