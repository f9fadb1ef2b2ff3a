"""CSV logs: one row per sample, SI units, metadata in leading ``# key: value`` comment lines.

Layout (``schemas/csv_log.schema.json`` describes one row and these conventions)::

    # format_version: "1"
    # robot_name: "paper"
    # motor_names: ["motor1", "motor2", "motor3", "motor4"]
    # t0_ns: 1700000000000000000
    # units: {"t": "s", "theta": "rad", "current": "A"}
    # robot_toml: "[robot]\\nname = \\"paper\\"\\n..."
    t,theta_1,...,theta_n,current_1,...,current_n[,true_x,true_y,true_z,true_vx,true_vy,true_vz,
      true_theta_1..n,true_omega_1..n,true_tension_1..n]

* Comment values are JSON (so multi-line text survives as one line); a value that is not valid JSON
  is taken as the raw text. Keys other than the reserved ones (``cdpr_cli.ingest._common.RESERVED_KEYS``)
  are ``Log.metadata``. Comment lines that are not ``# key: value`` are free comments and ignored.
* ``t`` is seconds relative to ``t0_ns`` (ns since the epoch, default 0); ``current_i`` (A) or
  ``torque_i`` (N m); an empty or ``nan`` theta cell is a missing value (NaN); every other cell must be
  a finite number. Column order is free; unknown columns are an error.
* Numbers are written as Python's shortest round-trip ``repr`` (17 significant digits at most), so a
  write → read round trip is bit-exact. Rows stay in file order (times going backwards are kept).

**CSV from other tools** (a PLC, a TwinCAT scope): any of the reader options ``columns``,
``angle_unit``, ``counts_per_rev``, ``time_unit`` (:class:`~cdpr_cli.ingest.options.ReadOptions`)
switches to the *mapped* layout: ``--columns t=time_s,theta_1=enc1,current_1=i1,...`` names the file
column of each cdpr column (a cdpr column not mapped is looked up under its own name); other columns
are ignored. The delimiter is ``,``, ``;`` or tab (the one of the header line), cells may be quoted,
and a ``;`` file whose numbers use a decimal comma is read as such. Angles (``theta_i``,
``true_theta_i``, ``true_omega_i`` per second) are converted from ``rad``/``deg``/``counts`` (with
counts per revolution) to rad; time from ``s``/``ms``/``us``/``ns``, or ``epoch*`` (absolute time since
1970, which sets ``t0_ns`` to the first sample and makes ``t`` relative to it). Errors name the file
column (and the cdpr column it stands for).
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO

import numpy as np

from cdpr_cli.atomic import atomic_file
from cdpr_cli.errors import ConfigError, InputError, LogFormatError
from cdpr_cli.ingest._common import (
    FORMAT_VERSION,
    HEAD_SIZE,
    METADATA_KEY,
    RESERVED_KEYS,
    check_format_version,
    check_writable,
    parse_motor_names,
    parse_t0_ns,
    units,
)
from cdpr_cli.ingest.options import CSV_OPTIONS, TIME_UNITS, ReadOptions
from cdpr_cli.inputs import open_input
from cdpr_cli.limits import (
    CSV_PARSE_COST,
    MAX_CABLES,
    MAX_COMMENT_BYTES,
    MAX_HEADER_BYTES,
    MEMORY_HINT,
    check_parse_cost,
    max_memory,
    max_row_bytes,
    text_budget,
)
from cdpr_cli.log import TRUTH_FIELDS, Log, Truth, frozen

TRUTH_P = ("true_x", "true_y", "true_z")
TRUTH_V = ("true_vx", "true_vy", "true_vz")
_NA = ("", "nan", "NaN")  # the only spellings of a missing value
_COMMENT = re.compile(r"#\s*(" + METADATA_KEY.pattern + r")\s*:\s?(.*)")
_NUMBER = re.compile(r"\s*(?:[+-]?(?:\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?|inf|infinity)"
                     r"|nan|NaN)?\s*", re.IGNORECASE)


def _pandas():  # noqa: ANN202 - the pandas module
    """pandas, imported when a CSV is parsed (a run that reads MCAP neither imports it nor holds its memory)."""
    import pandas as pd

    return pd


def _exact_floats(text: np.ndarray, approx: np.ndarray) -> np.ndarray:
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
    version = tuple(int(x) for x in re.findall(r"\d+", _pandas().__version__)[:2])
    return {"float_precision": "round_trip"} if version < (3, 1) else {}
_BOM = b"\xef\xbb\xbf"
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")  # UTF-16 LE/BE; UTF-32 LE starts with the first one too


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

def _lines(data: bytes, limit: int | None = None) -> Iterator[tuple[int, int, int]]:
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


def _header_line(text: str) -> list[str]:
    return [c.strip() for c in text.split(",")]


def _has_t_column(line: bytes) -> bool:
    return "t" in _header_line(line.decode("utf-8", errors="replace"))


class CsvReader:
    """Reader of CSV logs (text whose first non-comment line is a header with a ``t`` column)."""

    accepts = CSV_OPTIONS

    def describe(self, path: Path, options: ReadOptions) -> dict:
        return describe(path, options)

    def sniff(self, head: bytes, path: Path) -> bool:
        head = head.removeprefix(_BOM)
        if b"\0" in head:
            return False
        if b"\n" not in head and b"\r" in head:  # classic Mac OS line endings, as read_csv takes them
            head = head.replace(b"\r", b"\n")
        for _, a, b in _lines(head):
            line = head[a:b].strip()
            if not line or line.startswith(b"#"):
                continue
            if b == len(head) and len(head) >= HEAD_SIZE - len(_BOM):
                break  # the header line is cut off by the end of the head: look at the file itself
            return _has_t_column(line)
        else:
            if len(head) < HEAD_SIZE - len(_BOM):
                return False
        try:  # only comments in the head (e.g. a long embedded robot description): read on
            with open(path, "rb") as fh:
                while raw := fh.readline(MAX_COMMENT_BYTES + 1):  # (bounded: a 500 MB line is not read whole)
                    if len(raw) > MAX_COMMENT_BYTES:  # longer than any comment or header: the reader says so
                        return raw.lstrip().startswith(b"#")
                    line = raw.strip()
                    if line and not line.startswith(b"#"):
                        return _has_t_column(line)
        except OSError:
            return False
        return False

    def read(self, path: Path) -> Log:
        return read_csv(path)

    def read_with(self, path: Path, options: ReadOptions) -> Log:
        return read_csv(path, options)


# --------------------------------------------------------------------------------------------- read

def _preamble(data: bytes, path: Path) -> tuple[dict[str, tuple[int, object, str]], int, int]:
    """Parse the comment lines; returns ({key: (line, decoded, raw)}, header line number, header offset)."""
    meta: dict[str, tuple[int, object, str]] = {}
    for number, a, b in _lines(data, PREAMBLE_SCAN):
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


def _layout(cols: list[str], path: Path, where: str) -> tuple[int, str, tuple[str, ...]]:
    """Check the header's columns; returns (n motors, effort kind, the truth fields present). Linear in the
    columns."""
    if dup := _duplicates(cols):
        raise LogFormatError("duplicate column " + ", ".join(map(repr, dup)), path=path, where=where)
    if "t" not in cols:
        if _is_numbers_row(cols):
            raise LogFormatError("the first line is numbers: the file has no header row", path=path, where=where,
                                 hint="map its columns by index (from 0), e.g. --columns t=0,theta_1=1,...,"
                                      "current_1=...")
        line = ",".join(cols)
        sep = next((d for d in (";", "\t") if "t" in (c.strip() for c in line.split(d))), None)
        if sep is not None or '"t"' in cols:
            what = (f"the header is {'tab' if sep == chr(9) else repr(sep)}-separated" if sep is not None
                    else "the column names are quoted")
            raise LogFormatError(f"{what}; cdpr's own CSV layout has unquoted names separated by ','", path=path,
                                 where=where, hint="read it with a column mapping, e.g. --columns t=t (a mapping "
                                                   "reads ';' and tab delimiters, quotes and decimal commas)")
        raise LogFormatError("no 't' column", path=path, where=where,
                             hint="the time column is named t; for a CSV from another tool map its columns: "
                                  "--columns t=TIME,theta_1=...,current_1=...")
    n = sum(1 for c in cols if re.fullmatch(r"theta_[0-9]+", c))
    if n == 0:
        raise LogFormatError("no theta_1 ... theta_n columns", path=path, where=where)
    if n > MAX_CABLES:
        raise LogFormatError(f"{n} theta columns, more than the {MAX_CABLES} motors cdpr reads", path=path,
                             where=where)
    present = set(cols)
    kinds = [k for k in ("current", "torque") if f"{k}_1" in present]
    if len(kinds) != 1:
        raise LogFormatError("needs current_1 ... current_n or torque_1 ... torque_n columns (not both)"
                             if kinds else "no current_1 ... or torque_1 ... columns", path=path, where=where)
    kind = kinds[0]
    truth = truth_fields(cols, n)  # a field is all its columns or none (partial truth: some fields)
    expected = columns(n, kind, truth)
    wanted = set(expected)
    if missing := [c for c in expected if c not in present]:
        raise LogFormatError("missing column " + ", ".join(map(repr, missing[:4])) +
                             (" ..." if len(missing) > 4 else ""), path=path, where=where)
    if "" in present:
        raise LogFormatError(f"column {cols.index('') + 1} has no name" +
                             (" (a trailing ',' at the end of the header?)" if cols[-1] == "" else ""),
                             path=path, where=where)
    if unknown := [c for c in cols if c not in wanted]:
        raise LogFormatError("unknown column " + ", ".join(map(repr, unknown[:4])), path=path, where=where,
                             hint=f"columns of a {n}-motor log: t, theta_i, {kind}_i, optional true_*")
    return n, kind, truth


def _duplicates(names: list[str]) -> list[str]:
    seen: set[str] = set()
    return sorted({c for c in names if c in seen or seen.add(c)})


def _row_too_long(size: int, width: int, path: Path, where: str, *, at_least: bool = False) -> LogFormatError:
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
                raise _row_too_long(int(lens[k]), width, path, f"line {first_line + line_no + k}")
            line_start, line_no = int(nl[-1]) + 1, line_no + nl.size
        if b - line_start > limit:  # a line still going on at the block's end
            raise _row_too_long(b - line_start, width, path, f"line {first_line + line_no}", at_least=b < end)


def _locate_bad_row(body: bytes, cols: list[str], first_line: int, path: Path) -> None:
    """Find and report the first row with a wrong field count or a cell that is not a number."""
    limit = max_row_bytes(len(cols))
    for number, a, b in _lines(body):
        where = f"line {first_line + number - 1}"
        if b - a > limit:  # (not split: a 250 MB line is millions of cells)
            raise _row_too_long(b - a, len(cols), path, where)
        line = body[a:b].rstrip(b"\r")
        if not line.strip():
            raise LogFormatError("empty line inside the data", path=path, where=where)
        cells = line.split(b",")
        if len(cells) != len(cols):
            raise LogFormatError(f"{len(cells)} fields, expected {len(cols)}", path=path, where=where)
        for j, cell in enumerate(cells):
            text = cell.decode("utf-8", errors="replace")
            if not _NUMBER.fullmatch(text):
                raise LogFormatError(f"{text.strip()[:40]!r} is not a number", path=path,
                                     where=f"{where}, column {cols[j]}")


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


def _file_bytes(path: Path, limit: int | None = None, what: str = "bytes a CSV log read whole may be") -> bytes:
    """The whole file, refused past ``limit`` bytes (default :func:`cdpr_cli.limits.max_memory`; ``what`` says
    whose limit it is), BOM stripped, Mac CR lines made LF; an empty or UTF-16 file is refused."""
    with _open(path, max_memory() if limit is None else limit, what) as fh:
        try:
            data = fh.read()
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
    data = data.removeprefix(_BOM)
    if data.startswith(_UTF16_BOMS):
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


def _head(path: Path) -> tuple[bytes, int]:
    """The file's bytes up to and including its header line (comments can be long: read line by line, each
    at most :data:`MAX_COMMENT_BYTES`: a longer one is refused as _preamble would, without holding it),
    and the offset where the rows start."""
    with _open(path) as fh:
        try:
            lines = []
            while line := fh.readline(MAX_COMMENT_BYTES + 1):
                lines.append(line)
                stripped = line.removeprefix(_BOM) if len(lines) == 1 else line
                if len(line) > MAX_COMMENT_BYTES and not line.endswith(b"\n"):
                    rest = _rest_of_line(fh, PREAMBLE_SCAN)
                    # without its newline and a BOM, as _preamble counts; a longer one as _length words it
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


_BLOCK = 4 << 20  # bytes of CSV text pyarrow parses at a time


class _RowGuard(io.RawIOBase):
    """The file as pyarrow reads it, each block scanned for a line longer than a row of ``width`` columns may
    be (:func:`cdpr_cli.limits.max_row_bytes`): refused before any parser holds it (pyarrow 15 crashed on a
    250 MB row; newer ones make the search for the bad row read the whole file). ``error`` is the refusal."""

    def __init__(self, fh: IO[bytes], width: int, first_line: int, path: Path, end: int | None = None) -> None:
        self.fh, self.width, self.path = fh, width, path
        self.left = end - fh.tell() if end is not None else None  # bytes to read (None: to the end of the file)
        self.limit = max_row_bytes(width)
        self.line, self.run = first_line, 0  # the current line's number, and its bytes so far
        self.error: LogFormatError | None = None
        self._mask = np.empty(0, dtype=bool)

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        self.fh.close()
        super().close()

    def read(self, size: int = -1):  # noqa: ANN201 - a pyarrow.Buffer (bytes when asked for everything)
        """The next block, in a buffer of pyarrow's pool (bytes read by pyarrow's threads would stay in their
        malloc arenas after the read, adding to the run's peak), checked before pyarrow parses it."""
        if self.left is not None:
            size = self.left if size is None or size < 0 else min(size, self.left)
        if size is None or size < 0:
            data = self.fh.read()
        else:
            import pyarrow as pa

            data = pa.allocate_buffer(size, resizable=True)
            data.resize(self.fh.readinto(data))
        a = np.frombuffer(data, dtype=np.uint8)
        if self.left is not None:
            self.left -= a.size
        if self._mask.size < a.size:  # (one buffer for every block: a fresh 4 MB temporary costs its page faults)
            self._mask = np.empty(a.size, dtype=bool)
        mask = np.equal(a, 10, out=self._mask[: a.size])
        if self._short_lines(mask):
            return data
        nl = np.flatnonzero(mask)
        if nl.size:
            lens = np.diff(nl, prepend=-1) - 1
            lens[0] += self.run
            k = int(np.argmax(lens))
            if lens[k] > self.limit:
                self._fail(int(lens[k]), self.line + k, at_least=False)
            self.line, self.run = self.line + nl.size, a.size - int(nl[-1]) - 1
        else:
            self.run += a.size
        if self.run > self.limit:
            self._fail(self.run, self.line, at_least=bool(a.size))
        return data

    def _short_lines(self, mask: np.ndarray) -> bool:
        """The quick test of a block's newline ``mask`` (one compare; the exact one below walks the lines): when every
        window of half the limit holds a newline, no line of the block is longer than the limit; the count,
        first and last newline carry the line number and the run on. False (nothing counted yet): the
        exact test decides."""
        half = self.limit // 2
        whole = mask.size // half * half
        first = int(mask.argmax()) if mask.size else 0
        if not mask.size or not mask[first] or self.run + first > self.limit:
            return False
        if not mask[:whole].reshape(-1, half).any(axis=1).all():
            return False
        self.line += int(np.count_nonzero(mask))
        self.run = int(mask[::-1].argmax())  # bytes after the last newline
        if self.run > self.limit:  # the last line runs on past the block's end
            self._fail(self.run, self.line, at_least=True)
        return True

    def readinto(self, buf) -> int:  # noqa: ANN001 - a writable buffer
        out = memoryview(buf).cast("B")
        data = memoryview(self.read(len(out))).cast("B")
        out[: len(data)] = data
        return len(data)

    def _fail(self, size: int, line: int, *, at_least: bool) -> None:
        self.error = _row_too_long(size, self.width, self.path, f"line {line}", at_least=at_least)
        raise self.error


def _arrow_batches(src: IO[bytes], names: list[str], threads: bool = True):  # noqa: ANN202 - a CSVStreamingReader
    """The rows of ``src`` from its position on, parsed block by block by pyarrow's CSV reader (into float64
    columns; empty, ``nan`` and ``NaN`` cells are null, every line a row so that rows keep their line numbers)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    return pacsv.open_csv(
        src, read_options=pacsv.ReadOptions(column_names=names, block_size=_BLOCK, use_threads=threads),
        parse_options=pacsv.ParseOptions(quote_char=False, ignore_empty_lines=False),
        convert_options=pacsv.ConvertOptions(column_types=dict.fromkeys(names, pa.float64()),
                                             null_values=list(_NA), strings_can_be_null=False))


class _Blocks:
    """The log's arrays, filled batch by batch straight from pyarrow's columns (no table of the whole file
    next to them): ``groups`` name the CSV columns of each array; the row capacity is estimated from the
    file's size and the first batch, grown if a file beats it, and cut to the rows read at the end."""

    def __init__(self, groups: dict[str, list[str]], cols: list[str]) -> None:
        self.groups, self.rows, self.arrays = groups, 0, {}
        self.where = {c: (g, j) for g, names in groups.items() for j, c in enumerate(names)}
        self.index = {c: i for i, c in enumerate(cols)}

    def allocate(self, cap: int) -> None:
        self.arrays = {g: np.empty((cap, len(names))) for g, names in self.groups.items()}

    def add(self, batch, remaining: int) -> None:  # noqa: ANN001 - a pyarrow.RecordBatch
        m = batch.num_rows
        if not self.arrays:  # the first batch: ~_BLOCK bytes of text (or the whole file)
            self.allocate(m if remaining <= 0 else m + int(remaining * m / _BLOCK * 1.25) + 16)
        cap = next(iter(self.arrays.values())).shape[0]
        if self.rows + m > cap:
            for a in self.arrays.values():
                a.resize((max(self.rows + m, cap * 3 // 2), a.shape[1]), refcheck=False)
        self.put(batch, self.rows)
        self.rows += m

    def put(self, batch, row: int) -> bool:  # noqa: ANN001 - a pyarrow.RecordBatch
        """The batch's rows at ``row`` on; False (nothing written) when they do not fit."""
        m = batch.num_rows
        if row + m > next(iter(self.arrays.values())).shape[0]:
            return False
        for c, (g, j) in self.where.items():
            self.arrays[g][row: row + m, j] = batch.column(self.index[c]).to_numpy(zero_copy_only=False)
        return True

    def done(self, rows: int) -> dict[str, np.ndarray]:
        for a in self.arrays.values():
            a.resize((rows, a.shape[1]), refcheck=False)  # realloc: the unused tail is given back
        return self.arrays


def _valid_rows(batch) -> np.ndarray:  # noqa: ANN001 - a pyarrow.RecordBatch
    """The batch's rows with any cell (a blank line is a row of nulls)."""
    if not sum(c.null_count for c in batch.columns):
        return np.ones(batch.num_rows, dtype=bool)
    mask = np.zeros(batch.num_rows, dtype=bool)
    for c in batch.columns:
        mask |= c.is_valid().to_numpy(zero_copy_only=False)
    return mask


_HALVES_MIN = 64 << 20  # bytes of rows from which two threads parse the file's two halves at once


def _newlines(path: Path, a: int, b: int) -> int:
    """The number of newlines in bytes a … b − 1 of the file."""
    buf, mask, n = np.empty(_BLOCK, dtype=np.uint8), np.empty(_BLOCK, dtype=bool), 0
    with open(path, "rb", buffering=0) as fh:
        fh.seek(a)
        while a < b and (k := fh.readinto(memoryview(buf)[: min(_BLOCK, b - a)])):
            n += int(np.count_nonzero(np.equal(buf[:k], 10, out=mask[:k])))
            a += k
    return n


def _split(path: Path, start: int, end: int, width: int) -> int | None:
    """The offset just after the first newline past the middle of the rows (bytes start … end − 1), or None
    when they are too short to be worth two threads, one core is all there is, or no line ends there."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if end - start < _HALVES_MIN or cores < 2:
        return None
    with open(path, "rb") as fh:
        fh.seek((start + end) // 2)
        line = fh.readline(max_row_bytes(width) + 1)
        mid = fh.tell()
    return mid if line.endswith(b"\n") and mid < end else None


def _read_halves(path: Path, start: int, end: int, cols: list[str], blocks: _Blocks) -> list[np.ndarray] | None:
    """The rows (bytes start … end − 1) parsed by two pyarrow readers at once, one a thread, into ``blocks``:
    the second half's rows land after the first's, whose newlines a count in the second thread gives first.
    Returns the per-batch masks of :func:`_valid_rows`, or None when this plan fails for any reason (a bad
    row, a line pyarrow splits, rows longer than the first block's) — nothing is kept then, and the caller
    reads the file in one pass, which finds and reports whatever it was. (pyarrow's streaming reader parses
    on one core; its table reader on all, but holds the whole table beside the log's arrays.)"""
    import threading

    mid = _split(path, start, end, len(cols))
    if mid is None:
        return None
    head = min(end, start + _BLOCK)  # the capacity, from the first block's rows a byte
    blocks.allocate(int((end - start) * _newlines(path, start, head) / (head - start) * 1.25) + 16)
    out: list = [None, None]  # per half: (its first row, the row after its last, its masks), None if it failed

    def half(i: int, a: int, b: int) -> None:
        try:
            first = row = 0 if i == 0 else _newlines(path, start, mid)  # one row a line (ignore_empty_lines=False)
            masks: list[np.ndarray] = []
            fh = open(path, "rb")  # noqa: SIM115 - closed by the guard
            fh.seek(a)
            with _RowGuard(fh, len(cols), 0, path, end=b) as src:
                for batch in _arrow_batches(src, cols, threads=False):
                    if not blocks.put(batch, row):
                        return
                    row += batch.num_rows
                    masks.append(_valid_rows(batch))
            out[i] = (first, row, masks)
        except Exception:  # noqa: BLE001 - any failure: the one-pass read finds and reports it
            return

    second = threading.Thread(target=half, args=(1, mid, end), name="cdpr-csv", daemon=True)
    second.start()
    half(0, start, mid)
    second.join()
    if out[0] is None or out[1] is None or out[0][1] != out[1][0]:  # (a lone CR is a line end to pyarrow)
        blocks.arrays = {}
        return None
    blocks.rows = out[1][1]
    return out[0][2] + out[1][2]


def read_csv(path: str | Path, options: ReadOptions | None = None) -> Log:
    """Read a CSV log (see the module docstring); every problem is a LogFormatError naming file and line.

    With any CSV reader option set in ``options`` the file is read in the mapped layout. The rows are
    parsed by pyarrow straight from the file (no copy of its text in memory); the checks of the rows
    run on the columns, and a file pyarrow refuses is searched line by line for the first bad row.
    """
    path = Path(path)
    if options is not None and any(getattr(options, k) is not None for k in CSV_OPTIONS):
        return _read_mapped(path, options)
    head, _ = _head(path)
    whole = head.startswith(_UTF16_BOMS) or (b"\n" not in head and b"\r" in head.rstrip(b"\r"))
    data = _file_bytes(path, max_memory(None if options is None else options.max_memory)) if whole else \
        head.removeprefix(_BOM)  # UTF-16 (refused there), or Mac CR lines
    bom = 0 if whole else len(head) - len(data)
    if not data or data.isspace():
        raise LogFormatError("file is empty", path=path)
    meta, header_no, header_at = _preamble(data, path)
    header_end = data.find(b"\n", header_at)
    header_end = len(data) if header_end < 0 else header_end
    header_where = f"line {header_no} (header)"
    try:
        cols = _header_line(data[header_at:header_end].rstrip(b"\r").decode("utf-8"))
    except UnicodeDecodeError:
        raise LogFormatError("header is not UTF-8 text", path=path, where=header_where) from None
    n, kind, has_truth = _layout(cols, path, header_where)
    first = header_no + 1
    offset = header_end + 1  # where the rows start (in the text without its BOM)

    def bad_row(exc: Exception | None = None) -> LogFormatError:
        body = _file_bytes(path, max_memory(None if options is None else options.max_memory))[offset:].rstrip(
            b" \t\r\n")
        if not body:
            return LogFormatError("no data rows after the header", path=path, where=header_where)
        _locate_bad_row(body, cols, first, path)
        return LogFormatError(f"cannot parse the numbers ({str(exc or '').strip()[:120]})", path=path)

    import pyarrow as pa

    groups = {"t": ["t"], "theta": [f"theta_{i}" for i in range(1, n + 1)],
              "effort": [f"{kind}_{i}" for i in range(1, n + 1)]}
    groups.update({f"true_{f}": truth_columns(f, n) for f in has_truth})  # the truth fields present
    blocks = _Blocks(groups, cols)
    valid: list[np.ndarray] = []  # per batch: rows with any cell (blank lines are all-null rows)
    try:
        if whole:
            src = fh = io.BytesIO(data)
            fh.seek(offset)
            size = len(data)
        else:
            fh = open(path, "rb")  # noqa: SIM115 - closed below
            fh.seek(offset + bom)
            size = os.fstat(fh.fileno()).st_size
            src = _RowGuard(fh, len(cols), first, path)
        halves = None if whole else _read_halves(path, offset + bom, size, cols, blocks)
        if halves is not None:
            src.close()
            valid = halves
        else:
            with src:
                for batch in _arrow_batches(src, cols):
                    blocks.add(batch, size - fh.tell())
                    valid.append(_valid_rows(batch))
    except LogFormatError:
        raise
    except (pa.ArrowInvalid, ValueError) as exc:
        if getattr(src, "error", None) is not None:  # the guard's refusal, as pyarrow handed it on
            raise src.error from None
        raise bad_row(exc) from None
    except OSError as exc:
        if getattr(src, "error", None) is not None:
            raise src.error from None
        raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
    finally:  # the parsed blocks are copied out: give pyarrow's pool back to the system, not beside the log
        pa.default_memory_pool().release_unused()
    # blank lines at the end are null rows here (ignore_empty_lines=False keeps one row a line): cut them
    ok = np.concatenate(valid) if valid else np.zeros(0, dtype=bool)
    rows = int(np.flatnonzero(ok)[-1]) + 1 if ok.any() else 0
    if not ok[:rows].all():
        raise LogFormatError("empty line inside the data", path=path, where=f"line {first + int(np.argmin(ok))}")
    if rows == 0:
        raise LogFormatError("no data rows after the header", path=path, where=header_where)
    arrays = blocks.done(rows)

    def take(group: str, *, nan_ok: bool = False) -> np.ndarray:
        block, names = arrays[group], groups[group]
        bad = np.isinf(block) if nan_ok else ~np.isfinite(block)
        if bad.any():
            i, j = (int(k) for k in np.argwhere(bad)[0])
            what = "is infinite" if np.isinf(block[i, j]) else "is missing (empty or nan)"
            raise LogFormatError(f"{names[j]} {what}", path=path, where=f"line {first + i}, column {names[j]}",
                                 hint=None if nan_ok else "only theta cells may be missing")
        return frozen(block)  # fresh and ours: Log adopts it without another copy

    t = take("t")[:, 0]
    theta = take("theta", nan_ok=True)
    effort = take("effort")
    truth = Truth(**{f: take(f"true_{f}") for f in has_truth}) if has_truth else None
    return Log(t=t, theta=theta, effort=effort, effort_kind=kind, truth=truth, source=str(path),
               **_header_fields(meta, n, kind, path))


def _header_fields(meta: dict[str, tuple[int, object, str]], n: int, kind: str, path: Path) -> dict:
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


# ------------------------------------------------------------------------------ mapped (foreign) CSV

_DELIMITERS = (",", ";", "\t")


def _mapped_columns(header: list[str], options: ReadOptions, path: Path, where: str) -> dict[str, str]:
    """cdpr column → file column, checked: theta_1..n, one effort kind for 1..n, all truth or none."""
    mapping = dict(options.columns or ())
    present = set(header)
    mapped_to = set(mapping.values())
    for key, col in mapping.items():
        if col not in present:
            raise LogFormatError(f"column {col!r} (mapped to {key}) is not in the header", path=path, where=where,
                                 hint="columns: " + ", ".join(header[:12]) + (" ..." if len(header) > 12 else ""))
    for col in header:  # cdpr names used as they are, unless that file column is mapped to something else
        if col not in mapping and col not in mapped_to and re.fullmatch(r"t|theta_\d+|current_\d+|torque_\d+"
                                                                              r"|true_\w+", col):
            mapping[col] = col
    if "t" not in mapping:
        raise LogFormatError("no time column", path=path, where=where, hint="map it: --columns t=<time column>")
    n = max((int(k[6:]) for k in mapping if re.fullmatch(r"theta_\d+", k)), default=0)
    if n == 0:
        raise LogFormatError("no angle column", path=path, where=where,
                             hint="map them: --columns theta_1=<column>,theta_2=...")
    if n > MAX_CABLES:
        raise LogFormatError(f"angle columns up to theta_{n}, more than the {MAX_CABLES} motors cdpr reads",
                             path=path, where=where)
    kinds = sorted({k.split("_")[0] for k in mapping if re.fullmatch(r"(current|torque)_\d+", k)})
    if len(kinds) != 1:
        raise LogFormatError("needs current_i or torque_i columns (not both)" if kinds else
                             "no torque or current column", path=path, where=where,
                             hint="map them: --columns current_1=<column>,... (or torque_1=...)")
    truth = truth_fields(mapping, n)
    expected = columns(n, kinds[0], truth)
    if missing := [c for c in expected if c not in mapping]:
        raise LogFormatError(f"no column for {', '.join(missing[:4])}" + (" ..." if len(missing) > 4 else ""),
                             path=path, where=where, hint=f"a {n}-motor log needs t, theta_1..{n}, "
                             f"{kinds[0]}_1..{n}; map them with --columns")
    expected_set = set(expected)
    if extra := [k for k in mapping if k not in expected_set]:
        raise LogFormatError(f"{extra[0]} is beyond the {n} motors of theta_1..{n}", path=path, where=where)
    return {c: mapping[c] for c in expected}


def _locate_bad_mapped_row(body: bytes, sep: str, width: int, first_line: int, path: Path) -> None:
    """Name the first data line that pandas could not take: not UTF-8, not splittable (an unclosed quote), too
    many fields; else the first with fewer fields than the header (one short row is read, all short is not)."""
    short = None
    limit = max_row_bytes(width)
    for number, a, b in _lines(body):
        where = f"line {first_line + number - 1}"
        if b - a > limit:
            raise _row_too_long(b - a, width, path, where)
        try:
            text = body[a:b].rstrip(b"\r").decode("utf-8")
        except UnicodeDecodeError:
            raise LogFormatError("line is not UTF-8 text", path=path, where=where) from None
        try:
            cells = next(csv.reader([text], delimiter=sep, strict=True), [])
        except csv.Error as exc:
            raise LogFormatError(f"cannot split the line ({exc}; an unclosed quote?)", path=path,
                                 where=where) from None
        if len(cells) > width:
            raise LogFormatError(f"{len(cells)} fields, the header has {width}", path=path, where=where)
        if len(cells) < width and short is None:
            short = LogFormatError(f"{len(cells)} fields, the header has {width}", path=path, where=where)
    if short is not None:
        raise short


def _angle_scale(options: ReadOptions, n: int) -> np.ndarray:
    if options.angle_unit == "deg":
        return np.full(n, np.pi / 180.0)
    if options.angle_unit == "counts":
        cpr = np.array(options.counts_per_rev, dtype=float)
        if cpr.size not in (1, n):
            raise ConfigError(f"{cpr.size} values for {n} motors", where="--counts-per-rev",
                              hint="give one resolution for all motors or one per motor")
        return np.broadcast_to(2 * np.pi / cpr, (n,)).copy()  # finite: ReadOptions refuses tinier counts
    return np.ones(n)


@dataclass(frozen=True)
class CsvHeader:
    """A CSV's bytes, its metadata comments, its header's cells and delimiter, and where the header is."""

    data: bytes
    meta: dict
    columns: tuple[str, ...]
    sep: str
    line: int  # the header's line number (the line before the first row)
    end: int  # offset of the newline that ends the header (before the first row: -1 at the file's start)
    headerless: bool = False  # no header row: columns are named by their index (:func:`by_index`)

    @property
    def where(self) -> str:
        return f"line {self.line + 1} (the first row; the file has no header)" if self.headerless else \
            f"line {self.line} (header)"


@dataclass(frozen=True)
class MappedRows:
    """The text cells of a CSV's wanted columns ("" where a short row has none) and how to read them."""

    frame: object  # pandas.DataFrame of str cells
    decimal: str  # "," for a semicolon-separated file with decimal commas
    first: int  # line number of the first data row


def read_header(path: Path, budget: int | None = None, kind: str = "a mapped CSV log") -> CsvHeader:
    """The header of a CSV whose columns are mapped by name (a log or a reference: ``kind``), duplicates
    refused. The file is read whole, its cells become strings: its bytes and cells must fit the memory
    ``budget`` (``--max-memory``; None: the default), :func:`cdpr_cli.limits.check_parse_cost`."""
    whole = max_memory(budget)
    data = _file_bytes(path, text_budget(budget), f"{kind} may be with a {whole}-byte memory budget")
    meta, line, header_at = _preamble(data, path)
    end = data.find(b"\n", header_at)
    end = len(data) if end < 0 else end
    where = f"line {line} (header)"
    try:
        text = data[header_at:end].decode("utf-8").rstrip("\r")
    except UnicodeDecodeError:
        raise LogFormatError("header is not UTF-8 text", path=path, where=where) from None
    sep = max(_DELIMITERS, key=text.count)
    check_parse_cost(len(data), data.count(sep.encode()) + data.count(b"\n") + 1, CSV_PARSE_COST, budget, path=path)
    try:
        cells = [c.strip().strip('"').strip() for c in next(csv.reader([text], delimiter=sep))]
    except csv.Error as exc:  # e.g. a bare carriage return inside the header line
        raise LogFormatError(f"cannot parse the header ({exc})", path=path, where=where) from None
    if dup := [c for c in _duplicates(cells) if c]:
        raise LogFormatError("duplicate column " + ", ".join(map(repr, dup)), path=path, where=where)
    return CsvHeader(data, meta, tuple(cells), sep, line, end)


def read_rows(path: Path, head: CsvHeader, wanted: list[str]) -> MappedRows:
    """The cells of the ``wanted`` columns below ``head``, every row within the length limit."""
    data, width = head.data, len(head.columns)
    check_row_lengths(data, head.end + 1, len(data), width, head.line + 1, path)
    body = data[head.end + 1:].rstrip(b" \t\r\n")
    if not body:
        raise LogFormatError("no data rows after the header", path=path, where=head.where)
    first_row = body.split(b"\n", 1)[0].decode("utf-8", errors="replace")
    decimal = "," if head.sep == ";" and re.search(r"(^|;)\s*\"?[-+]?\d+,\d", first_row) else "."
    pd = _pandas()
    try:
        frame = pd.read_csv(io.BytesIO(body), header=None, names=list(head.columns), usecols=wanted, sep=head.sep,
                            decimal=decimal, dtype=str, keep_default_na=False, skip_blank_lines=False, engine="c")
    except (ValueError, pd.errors.ParserError) as exc:
        _locate_bad_mapped_row(body, head.sep, width, head.line + 1, path)
        raise LogFormatError(f"cannot parse the rows ({str(exc).strip()[:120]})", path=path) from None
    return MappedRows(frame.fillna(""), decimal, head.line + 1)


def parse_numbers(cells, decimal: str) -> np.ndarray:  # noqa: ANN001 - a pandas Series of stripped str cells
    """Float64 of text cells, correctly rounded; NaN where a cell is not a number (the caller says which)."""
    text = cells.str.replace(",", ".") if decimal == "," else cells
    vals = _pandas().to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
    if exact_float_kw():  # pandas < 3.1's to_numeric is up to 1 ulp off; numpy's parse is correctly rounded
        vals = _exact_floats(text.to_numpy(dtype=object), vals)
    return vals


def _is_numbers_row(cells) -> bool:  # noqa: ANN001 - header cells
    """True when every cell of a "header" is a number: the file has no header row, its first line is data."""
    return bool(cells) and all(c.strip() and _NUMBER.fullmatch(c) for c in cells)


def by_index(head: CsvHeader, mapped: list[str], path: Path) -> CsvHeader:
    """``head`` with the file columns that ``mapped`` (the ``--columns`` values) give by 0-based index named by
    their index: a file without a header row (its first line numbers) gets the names ``0 … width−1`` and that
    line as its first row; a header's columns may be given by index too. A name a header has is kept as it is."""
    indices = [c for c in mapped if c not in head.columns]
    if not indices or not all(re.fullmatch(r"\d{1,5}", c) for c in indices):
        return head
    width = len(head.columns)
    if _is_numbers_row(head.columns):  # no header row: the line is the first sample
        out = CsvHeader(head.data, head.meta, tuple(str(k) for k in range(width)), head.sep, head.line - 1,
                        head.data.rfind(b"\n", 0, head.end), headerless=True)
    else:
        names = list(head.columns)
        for c in indices:
            if int(c) < width:
                names[int(c)] = c
        out = replace(head, columns=tuple(names))
    if too_far := [c for c in indices if int(c) >= width]:
        raise LogFormatError(f"column index {too_far[0]} is beyond the {width} columns of the file", path=path,
                             where=out.where, hint=f"indices count from 0: 0 to {width - 1}")
    return out


def _read_mapped(path: Path, options: ReadOptions) -> Log:
    head = read_header(path, options.max_memory)
    head = by_index(head, [c for _, c in options.columns or ()], path)
    meta = head.meta
    cmap = _mapped_columns(list(head.columns), options, path, head.where)
    rows = read_rows(path, head, list(dict.fromkeys(cmap.values())))
    frame, first = rows.frame, rows.first
    n = sum(1 for k in cmap if k.startswith("theta_"))
    kind = next(k.split("_")[0] for k in cmap if k.startswith(("current_", "torque_")))

    def take(keys: list[str], *, nan_ok: bool = False) -> np.ndarray:
        out = np.empty((len(frame), len(keys)))
        for j, key in enumerate(keys):
            cells = frame[cmap[key]].str.strip()
            vals = parse_numbers(cells, rows.decimal)
            missing = cells.isin(_NA).to_numpy()
            bad = np.isnan(vals) & ~missing
            if bad.any():
                i = int(np.argmax(bad))
                raise LogFormatError(f"{cells.iloc[i][:40]!r} is not a number", path=path,
                                     where=f"line {first + i}, column {cmap[key]} ({key})")
            bad = np.isinf(vals) | (missing & (not nan_ok))
            if bad.any():
                i = int(np.argmax(bad))
                what = "is infinite" if np.isinf(vals[i]) else "is missing (empty or nan)"
                raise LogFormatError(f"{cmap[key]} {what}", path=path,
                                     where=f"line {first + i}, column {cmap[key]} ({key})",
                                     hint=None if nan_ok else "only angle cells may be missing")
            out[:, j] = vals
        return out

    t_raw = take(["t"])[:, 0]
    scale, epoch = TIME_UNITS[options.time_unit or "s"]
    fields_ = _header_fields(meta, n, kind, path)
    if epoch:
        cells = frame[cmap["t"]].str.strip()

        def epoch_error(i: int, what: str) -> LogFormatError:
            return LogFormatError(f"epoch time {cells.iloc[i][:40]!r} {what}", path=path,
                                  where=f"line {first + i}, column {cmap['t']} (t)", hint="check --time-unit")

        if (t_raw < 0).any():  # (also keeps the tick differences below inside int64)
            raise epoch_error(int(np.argmax(t_raw < 0)), "is before 1970")
        if cells.str.fullmatch(r"[+-]?\d+").all():  # integer ticks: exact to the nanosecond
            try:
                ticks = cells.astype(np.int64).to_numpy()
            except (OverflowError, ValueError):
                raise epoch_error(next(i for i, c in enumerate(cells) if int(c) >= 2**63),
                                  "is beyond the range of 64-bit ticks") from None
            ns = int(ticks[0]) * round(scale * 1e9)
            t = (ticks - ticks[0]) * scale
        else:
            ns_float = float(t_raw[0]) * scale * 1e9  # a Python float: inf, no overflow warning
            ns = round(ns_float) if ns_float < 2.0**64 else 2**64
            t = (t_raw - t_raw[0]) * scale
        if ns >= 2**64:
            raise epoch_error(0, "is after 2554 (2**64 ns since 1970)")
        fields_["t0_ns"] = int(ns)
    else:
        t = t_raw * scale
    ang = _angle_scale(options, n)

    def to_rad(keys: list[str], raw: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore"):
            out = raw * ang
        if (bad := np.isinf(out)).any():  # a finite cell that the unit conversion overflows
            i, j = (int(k) for k in np.argwhere(bad)[0])
            raise LogFormatError(f"{cmap[keys[j]]} = {float(raw[i, j])!r} {options.angle_unit} is beyond the range "
                                 "of a float in rad", path=path, where=f"line {first + i}, column {cmap[keys[j]]} "
                                 f"({keys[j]})", hint="check --angle-unit and --counts-per-rev")
        return out

    keys = [f"theta_{i}" for i in range(1, n + 1)]
    theta = to_rad(keys, take(keys, nan_ok=True))
    effort = take([f"{kind}_{i}" for i in range(1, n + 1)])
    truth = None
    if present := truth_fields(cmap, n):
        got = {f: take(truth_columns(f, n)) for f in present}
        for q in ("theta", "omega"):
            if q in got:
                got[q] = to_rad(truth_columns(q, n), got[q])
        truth = Truth(**got)
    fields_["metadata"]["csv.columns"] = json.dumps(cmap)
    fields_["metadata"]["csv.units"] = json.dumps({"angle": options.angle_unit or "rad",
                                                    "time": options.time_unit or "s"})
    return Log(t=t, theta=theta, effort=effort, effort_kind=kind, truth=truth, source=str(path), **fields_)


# -------------------------------------------------------------------------------------------- write

def write_csv(log: Log, path: str | Path) -> None:
    """Write ``log`` atomically as a CSV log (bit-exact numbers, JSON-encoded metadata comments)."""
    path = Path(path)
    check_writable(log, path)
    blocks = [log.t[:, None], log.theta, log.effort]
    if log.truth is not None:
        blocks += [getattr(log.truth, f) for f in log.truth.present]
    header = {"format_version": FORMAT_VERSION, "robot_name": log.robot_name,
              "motor_names": list(log.motor_names), "t0_ns": log.t0_ns,
              "units": units(log.effort_kind, log.truth is not None), **log.metadata}
    lines = [f"# {key}: {json.dumps(value)}" for key, value in header.items()]
    cols = columns(log.n_motors, log.effort_kind, log.truth.present if log.truth is not None else False)
    lines.append(",".join(cols))
    template = ",".join(["%r"] * len(cols))
    matrix = np.concatenate(blocks, axis=1)
    lines.extend(template % row for row in zip(*matrix.T.tolist(), strict=True))
    with atomic_file(path, "w") as fh:
        fh.write("\n".join(lines))
        fh.write("\n")


_CDPR_COLUMN = re.compile(r"t|(theta|current|torque)_\d+|true_\w+")  # read as they are, unmapped


def describe(path: Path, options: ReadOptions) -> dict:
    """The header's columns in file order, each with the cdpr column it is read as (``None``: unused), and the
    delimiter and header line: what ``cdpr inspect`` shows of a CSV log."""
    head, _ = _head(path)  # the comments and the header line, not the whole file
    whole = head.startswith(_UTF16_BOMS) or (b"\n" not in head and b"\r" in head.rstrip(b"\r"))
    data = _file_bytes(path) if whole else head.removeprefix(_BOM)
    if not data or data.isspace():
        raise LogFormatError("file is empty", path=path)
    _, header_no, header_at = _preamble(data, path)
    end = data.find(b"\n", header_at)
    text = data[header_at: len(data) if end < 0 else end].decode("utf-8", errors="replace").rstrip("\r")
    mapped = any(getattr(options, k) is not None for k in CSV_OPTIONS)
    sep = max(_DELIMITERS, key=text.count) if mapped else ","
    header = [c.strip().strip('"').strip() for c in next(csv.reader([text], delimiter=sep))]
    headerless = False
    if mapped:
        head = CsvHeader(data, {}, tuple(header), sep, header_no, len(data) if end < 0 else end)
        head = by_index(head, [c for _, c in options.columns or ()], path)
        header, headerless = list(head.columns), head.headerless
        cmap = _mapped_columns(header, options, path, head.where)
        to_cdpr = {file_col: key for key, file_col in cmap.items()}
    else:
        to_cdpr = {c: c for c in header if _CDPR_COLUMN.fullmatch(c)}
    return {"delimiter": sep, "header_line": None if headerless else header_no,
            "columns": [{"name": c, "maps_to": to_cdpr.get(c)} for c in header]}
