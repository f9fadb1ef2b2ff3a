"""The text of a CSV log, shared by its two readers (:mod:`cdpr_cli.ingest.csv_native`,
:mod:`cdpr_cli.ingest.csv_mapped`): the file's bytes within a budget, its lines, the ``# key: value``
comments ahead of the header and the log fields they give, cdpr's column names, the row length bound and
numbers parsed correctly rounded. The layout is described in :mod:`cdpr_cli.ingest.csv_log`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np

from cdpr_cli.errors import InputError, LogFormatError
from cdpr_cli.ingest._common import METADATA_KEY, RESERVED_KEYS, check_format_version, parse_motor_names, parse_t0_ns
from cdpr_cli.inputs import open_input
from cdpr_cli.limits import MAX_CABLES, MAX_COMMENT_BYTES, MAX_HEADER_BYTES, MEMORY_HINT, max_memory, max_row_bytes
from cdpr_cli.log import TRUTH_FIELDS

TRUTH_P = ("true_x", "true_y", "true_z")
TRUTH_V = ("true_vx", "true_vy", "true_vz")
NA_CELLS = ("", "nan", "NaN")  # the only spellings of a missing value
_COMMENT = re.compile(r"#\s*(" + METADATA_KEY.pattern + r")\s*:\s?(.*)")
NUMBER = re.compile(r"\s*(?:[+-]?(?:\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?|inf|infinity)"
                    r"|nan|NaN)?\s*", re.IGNORECASE)


def lazy_pandas():  # noqa: ANN202 - the pandas module
    """pandas, imported when a CSV is parsed (a run that reads MCAP neither imports it nor holds its memory)."""
    import pandas as pd

    return pd


def exact_floats(text: np.ndarray, approx: np.ndarray) -> np.ndarray:
    """The cells ``approx`` could parse, parsed again correctly rounded (the rest stay NaN)."""
    good = ~np.isnan(approx)
    out = approx.copy()
    try:
        out[good] = np.asarray(text[good], dtype=str).astype(np.float64)
    except ValueError:  # a spelling pandas reads and numpy does not: keep pandas' value
        return approx
    return out


def exact_float_kw() -> dict:
    """pandas < 3.1 needs "round_trip" for correctly rounded floats; 3.1 made it the only (deprecated) mode."""
    version = tuple(int(x) for x in re.findall(r"\d+", lazy_pandas().__version__)[:2])
    return {"float_precision": "round_trip"} if version < (3, 1) else {}
BOM = b"\xef\xbb\xbf"
UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")  # UTF-16 LE/BE; UTF-32 LE starts with the first one too


def columns(n: int, effort_kind: str, truth: bool | tuple[str, ...]) -> list[str]:
    """Column names of a log with ``n`` motors, in the order the writer uses; ``truth`` is True (every
    truth field), False, or the truth fields present (``Truth.present``: a partial truth)."""
    cols = ["t", *(f"theta_{i}" for i in range(1, n + 1)), *(f"{effort_kind}_{i}" for i in range(1, n + 1))]
    fields_ = TRUTH_FIELDS if truth is True else (truth or ())
    return cols + [c for f in fields_ for c in truth_columns(f, n)]


def truth_columns(field_: str, n: int) -> list[str]:
    """The columns of one truth field (``Truth`` attribute name) of an ``n``-motor log."""
    if field_ == "p":
        return list(TRUTH_P)
    if field_ == "v":
        return list(TRUTH_V)
    return [f"true_{field_}_{i}" for i in range(1, n + 1)]


def truth_fields(cols, n: int) -> tuple[str, ...]:
    """The truth fields that ``cols`` (column names) carry any column of, in TRUTH_FIELDS order."""
    have = set(cols)
    return tuple(f for f in TRUTH_FIELDS if have & set(truth_columns(f, n)))


# how far a comment or header line is measured: twice the longest comment, so a line past a limit is told with its
# length, and a multi-GiB file with no newline is not read to its end to say so (a sparse 10 GiB CSV took 37 s)
PREAMBLE_SCAN = 2 * MAX_COMMENT_BYTES

def line_spans(data: bytes, limit: int | None = None) -> Iterator[tuple[int, int, int]]:
    """(line number from 1, start offset, end offset without the newline) of each line of ``data``; with ``limit``, a
    line is looked for no further than that many bytes, and one longer ends the lines there (its end ``start +
    limit``: a 10 GiB file without a newline is not read to its end to say so)."""
    pos, number = 0, 1
    while pos < len(data):
        stop = len(data) if limit is None else min(len(data), pos + limit)
        end = data.find(b"\n", pos, stop)
        if end < 0:
            yield number, pos, stop
            if stop < len(data):
                return
            end = stop
        else:
            yield number, pos, end
        pos, number = end + 1, number + 1


def _length(a: int, b: int) -> str:
    """A preamble line's length in words: its bytes, or more than :data:`PREAMBLE_SCAN` when it was cut there."""
    return f"over {PREAMBLE_SCAN}" if b - a >= PREAMBLE_SCAN else f"{b - a}"


def header_cells(text: str) -> list[str]:
    return [c.strip() for c in text.split(",")]


def read_preamble(data: bytes, path: Path) -> tuple[dict[str, tuple[int, object, str]], int, int]:
    """Parse the comment lines; returns ({key: (line, decoded, raw)}, header line number, header offset)."""
    meta: dict[str, tuple[int, object, str]] = {}
    for number, a, b in line_spans(data, PREAMBLE_SCAN):
        head = data[a:min(b, a + 64)].lstrip()  # (not the whole line: it may be 500 MB)
        if head and not head.startswith(b"#"):
            if b - a > MAX_HEADER_BYTES:
                raise LogFormatError(f"header line is {_length(a, b)} bytes, more than the {MAX_HEADER_BYTES} a header "
                                     "may be", path=path, where=f"line {number}",
                                     hint=f"a log has at most {MAX_CABLES} motors; is this a CSV log?")
            return meta, number, a
        if b - a > MAX_COMMENT_BYTES:
            raise LogFormatError(f"comment line is {_length(a, b)} bytes, more than the {MAX_COMMENT_BYTES} a comment "
                                 "may be", path=path, where=f"line {number}")
        raw = data[a:b].rstrip(b"\r")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise LogFormatError("comment line is not UTF-8 text", path=path, where=f"line {number}") from None
        m = _COMMENT.fullmatch(text.strip())
        if m is None:
            continue  # a free comment or a blank line
        key, value_text = m.group(1), m.group(2).strip()
        if key in meta:
            raise LogFormatError(f"metadata key {key!r} given twice (first on line {meta[key][0]})",
                                 path=path, where=f"line {number}")
        try:
            value: object = json.loads(value_text)
        except (ValueError, RecursionError):
            value = value_text
        meta[key] = (number, value, value_text)
    raise LogFormatError("no header line: the file has only comments", path=path,
                         hint="the first non-comment line must name the columns: t,theta_1,...")


def duplicates(names: list[str]) -> list[str]:
    seen: set[str] = set()
    return sorted({c for c in names if c in seen or seen.add(c)})


def row_too_long(size: int, width: int, path: Path, where: str, *, at_least: bool = False) -> LogFormatError:
    size_text = f"at least {size}" if at_least else str(size)
    return LogFormatError(f"line is {size_text} bytes, more than the {max_row_bytes(width)} a row of {width} columns "
                          "may be", path=path, where=where,
                          hint="a row holds one sample: is a line break missing?")


def check_row_lengths(data: bytes, start: int, end: int, width: int, first_line: int, path: Path) -> None:
    """Refuse the first line of ``data[start:end]`` longer than a row of ``width`` columns can be
    (:func:`cdpr_cli.limits.max_row_bytes`), before any parser holds it: scanned in blocks, so a
    250 MB row costs no more memory than the file."""
    limit = max_row_bytes(width)
    block = 1 << 24
    line_start, line_no = start, 0
    for a in range(start, end, block):
        b = min(end, a + block)
        nl = np.flatnonzero(np.frombuffer(data, dtype=np.uint8, count=b - a, offset=a) == 10) + a
        if nl.size:
            lens = np.diff(nl, prepend=line_start - 1) - 1  # (line_start - 1: where the newline before would be)
            k = int(np.argmax(lens))
            if lens[k] > limit:
                raise row_too_long(int(lens[k]), width, path, f"line {first_line + line_no + k}")
            line_start, line_no = int(nl[-1]) + 1, line_no + nl.size
        if b - line_start > limit:  # a line still going on at the block's end
            raise row_too_long(b - line_start, width, path, f"line {first_line + line_no}", at_least=b < end)


def _open(path: Path, limit: int | None = None, what: str = "") -> IO[bytes]:
    """The CSV file opened for reading (refused past ``limit`` bytes read, ``what``'s limit); a missing,
    unreadable or directory path, a FIFO or a device is one InputError line."""
    try:
        return open_input(path, limit=limit, what=what, hint=MEMORY_HINT)
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except IsADirectoryError:
        raise InputError("is a directory, not a CSV file", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None


def file_bytes(path: Path, limit: int | None = None, what: str = "bytes a CSV log read whole may be") -> bytes:
    """The whole file, refused past ``limit`` bytes (default :func:`cdpr_cli.limits.max_memory`; ``what`` says
    whose limit it is), BOM stripped, Mac CR lines made LF; an empty or UTF-16 file is refused."""
    with _open(path, max_memory() if limit is None else limit, what) as fh:
        try:
            data = fh.read()
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
    data = data.removeprefix(BOM)
    if data.startswith(UTF16_BOMS):
        raise LogFormatError("the file is UTF-16 or UTF-32 text (it starts with that byte-order mark)", path=path,
                             hint="save it as UTF-8 (e.g. iconv -f UTF-16 -t UTF-8 IN > OUT)")
    if not data or data.isspace():  # (not data.strip(): that copies the whole file)
        raise LogFormatError("file is empty", path=path)
    if b"\n" not in data and b"\r" in data.rstrip(b"\r"):  # classic Mac OS line endings: one CR per line
        data = data.replace(b"\r", b"\n")
    return data


def _rest_of_line(fh: IO[bytes], limit: int) -> int | None:
    """Bytes up to and including the next newline (or the end), read in blocks and not kept; None past ``limit``."""
    n = 0
    while n <= limit and (block := fh.read(1 << 24)):
        i = block.find(b"\n")
        if i >= 0:
            return n + i + 1
        n += len(block)
    return n if n <= limit else None


def read_head(path: Path) -> tuple[bytes, int]:
    """The file's bytes up to and including its header line (comments can be long: read line by line, each
    at most :data:`MAX_COMMENT_BYTES`: a longer one is refused as read_preamble would, without holding it),
    and the offset where the rows start."""
    with _open(path) as fh:
        try:
            lines = []
            while line := fh.readline(MAX_COMMENT_BYTES + 1):
                lines.append(line)
                stripped = line.removeprefix(BOM) if len(lines) == 1 else line
                if len(line) > MAX_COMMENT_BYTES and not line.endswith(b"\n"):
                    rest = _rest_of_line(fh, PREAMBLE_SCAN)
                    # without its newline and a BOM, as read_preamble counts; a longer one as _length words it
                    size = f"over {PREAMBLE_SCAN}" if rest is None else len(stripped) + rest - 1
                    if stripped.lstrip().startswith(b"#"):
                        raise LogFormatError(f"comment line is {size} bytes, more than the {MAX_COMMENT_BYTES} a "
                                             "comment may be", path=path, where=f"line {len(lines)}")
                    raise LogFormatError(f"header line is {size} bytes, more than the {MAX_HEADER_BYTES} a header "
                                         "may be", path=path, where=f"line {len(lines)}",
                                         hint=f"a log has at most {MAX_CABLES} motors; is this a CSV log?")
                if stripped.strip() and not stripped.lstrip().startswith(b"#"):
                    break
            return b"".join(lines), fh.tell()
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None


def header_fields(meta: dict[str, tuple[int, object, str]], n: int, kind: str, path: Path) -> dict:
    """Log fields from the comment metadata (reserved keys checked, the rest as ``metadata``)."""
    out: dict = {"metadata": {}}
    for key, (line, value, raw) in meta.items():
        where = f"line {line}, key {key}"
        if key == "format_version":
            check_format_version(value, path=path, where=where)
        elif key == "robot_name":
            out["robot_name"] = value if isinstance(value, str) else raw
        elif key == "motor_names":
            out["motor_names"] = parse_motor_names(value, n, path=path, where=where)
        elif key == "t0_ns":
            out["t0_ns"] = parse_t0_ns(value, path=path, where=where)
        elif key == "effort_kind":
            if value != kind:
                raise LogFormatError(f"effort_kind {value!r} but the columns are {kind}_i", path=path, where=where)
        elif key not in RESERVED_KEYS:  # units: informational only
            out["metadata"][key] = value if isinstance(value, str) else raw
    return out


def is_numbers_row(cells) -> bool:  # noqa: ANN001 - header cells
    """True when every cell of a "header" is a number: the file has no header row, its first line is data."""
    return bool(cells) and all(c.strip() and NUMBER.fullmatch(c) for c in cells)
