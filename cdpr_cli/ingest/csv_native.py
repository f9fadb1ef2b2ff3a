"""The reader of cdpr's own CSV layout (:mod:`cdpr_cli.ingest.csv_log` describes it): the header's columns
checked, the rows parsed by pyarrow straight from the file in blocks (two threads on the two halves of a
large file), each row's length bounded, and a file pyarrow refuses searched line by line for its first bad
row. :func:`read_csv` hands a file read with a CSV reader option to :mod:`cdpr_cli.ingest.csv_mapped`.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import IO

import numpy as np

from cdpr_cli.errors import InputError, LogFormatError
from cdpr_cli.ingest.csv_mapped import read_mapped
from cdpr_cli.ingest.csv_text import (
    BOM,
    NA_CELLS,
    NUMBER,
    UTF16_BOMS,
    columns,
    duplicates,
    file_bytes,
    header_cells,
    header_fields,
    is_numbers_row,
    line_spans,
    read_head,
    read_preamble,
    row_too_long,
    truth_columns,
    truth_fields,
)
from cdpr_cli.ingest.options import CSV_OPTIONS, ReadOptions
from cdpr_cli.limits import MAX_CABLES, max_memory, max_row_bytes
from cdpr_cli.log import Log, Truth, frozen


def _layout(cols: list[str], path: Path, where: str) -> tuple[int, str, tuple[str, ...]]:
    """Check the header's columns; returns (n motors, effort kind, the truth fields present). Linear in the
    columns."""
    if dup := duplicates(cols):
        raise LogFormatError("duplicate column " + ", ".join(map(repr, dup)), path=path, where=where)
    if "t" not in cols:
        if is_numbers_row(cols):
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


def _locate_bad_row(body: bytes, cols: list[str], first_line: int, path: Path) -> None:
    """Find and report the first row with a wrong field count or a cell that is not a number."""
    limit = max_row_bytes(len(cols))
    for number, a, b in line_spans(body):
        where = f"line {first_line + number - 1}"
        if b - a > limit:  # (not split: a 250 MB line is millions of cells)
            raise row_too_long(b - a, len(cols), path, where)
        line = body[a:b].rstrip(b"\r")
        if not line.strip():
            raise LogFormatError("empty line inside the data", path=path, where=where)
        cells = line.split(b",")
        if len(cells) != len(cols):
            raise LogFormatError(f"{len(cells)} fields, expected {len(cols)}", path=path, where=where)
        for j, cell in enumerate(cells):
            text = cell.decode("utf-8", errors="replace")
            if not NUMBER.fullmatch(text):
                raise LogFormatError(f"{text.strip()[:40]!r} is not a number", path=path,
                                     where=f"{where}, column {cols[j]}")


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
        self.error = row_too_long(size, self.width, self.path, f"line {line}", at_least=at_least)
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
                                             null_values=list(NA_CELLS), strings_can_be_null=False))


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
        return read_mapped(path, options)
    head, _ = read_head(path)
    whole = head.startswith(UTF16_BOMS) or (b"\n" not in head and b"\r" in head.rstrip(b"\r"))
    data = file_bytes(path, max_memory(None if options is None else options.max_memory)) if whole else \
        head.removeprefix(BOM)  # UTF-16 (refused there), or Mac CR lines
    bom = 0 if whole else len(head) - len(data)
    if not data or data.isspace():
        raise LogFormatError("file is empty", path=path)
    meta, header_no, header_at = read_preamble(data, path)
    header_end = data.find(b"\n", header_at)
    header_end = len(data) if header_end < 0 else header_end
    header_where = f"line {header_no} (header)"
    try:
        cols = header_cells(data[header_at:header_end].rstrip(b"\r").decode("utf-8"))
    except UnicodeDecodeError:
        raise LogFormatError("header is not UTF-8 text", path=path, where=header_where) from None
    n, kind, has_truth = _layout(cols, path, header_where)
    first = header_no + 1
    offset = header_end + 1  # where the rows start (in the text without its BOM)

    def bad_row(exc: Exception | None = None) -> LogFormatError:
        body = file_bytes(path, max_memory(None if options is None else options.max_memory))[offset:].rstrip(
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
               **header_fields(meta, n, kind, path))
