"""The reader of CSV from other tools (a PLC, a TwinCAT scope): columns mapped by name or by index
(``--columns``), a ``,``, ``;`` or tab delimiter, quoted cells, decimal commas, angle and time units
converted (see :mod:`cdpr_cli.ingest.csv_log`). Its header and rows reader (:func:`read_header`,
:func:`read_rows`, :func:`parse_numbers`) reads the reference CSVs of :mod:`cdpr_cli.ingest.reference` too.
"""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cdpr_cli.errors import ConfigError, LogFormatError
from cdpr_cli.ingest.csv_text import (
    NA_CELLS,
    check_row_lengths,
    columns,
    duplicates,
    exact_float_kw,
    exact_floats,
    file_bytes,
    header_fields,
    is_numbers_row,
    lazy_pandas,
    line_spans,
    read_preamble,
    row_too_long,
    truth_columns,
    truth_fields,
)
from cdpr_cli.ingest.options import TIME_UNITS, ReadOptions
from cdpr_cli.limits import CSV_PARSE_COST, MAX_CABLES, check_parse_cost, max_memory, max_row_bytes, text_budget
from cdpr_cli.log import Log, Truth

DELIMITERS = (",", ";", "\t")


def mapped_columns(header: list[str], options: ReadOptions, path: Path, where: str) -> dict[str, str]:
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
    for number, a, b in line_spans(body):
        where = f"line {first_line + number - 1}"
        if b - a > limit:
            raise row_too_long(b - a, width, path, where)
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
    data = file_bytes(path, text_budget(budget), f"{kind} may be with a {whole}-byte memory budget")
    meta, line, header_at = read_preamble(data, path)
    end = data.find(b"\n", header_at)
    end = len(data) if end < 0 else end
    where = f"line {line} (header)"
    try:
        text = data[header_at:end].decode("utf-8").rstrip("\r")
    except UnicodeDecodeError:
        raise LogFormatError("header is not UTF-8 text", path=path, where=where) from None
    sep = max(DELIMITERS, key=text.count)
    check_parse_cost(len(data), data.count(sep.encode()) + data.count(b"\n") + 1, CSV_PARSE_COST, budget, path=path)
    try:
        cells = [c.strip().strip('"').strip() for c in next(csv.reader([text], delimiter=sep))]
    except csv.Error as exc:  # e.g. a bare carriage return inside the header line
        raise LogFormatError(f"cannot parse the header ({exc})", path=path, where=where) from None
    if dup := [c for c in duplicates(cells) if c]:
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
    pd = lazy_pandas()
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
    vals = lazy_pandas().to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
    if exact_float_kw():  # pandas < 3.1's to_numeric is up to 1 ulp off; numpy's parse is correctly rounded
        vals = exact_floats(text.to_numpy(dtype=object), vals)
    return vals


def by_index(head: CsvHeader, mapped: list[str], path: Path) -> CsvHeader:
    """``head`` with the file columns that ``mapped`` (the ``--columns`` values) give by 0-based index named by
    their index: a file without a header row (its first line numbers) gets the names ``0 … width−1`` and that
    line as its first row; a header's columns may be given by index too. A name a header has is kept as it is."""
    indices = [c for c in mapped if c not in head.columns]
    if not indices or not all(re.fullmatch(r"\d{1,5}", c) for c in indices):
        return head
    width = len(head.columns)
    if is_numbers_row(head.columns):  # no header row: the line is the first sample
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


def read_mapped(path: Path, options: ReadOptions) -> Log:
    head = read_header(path, options.max_memory)
    head = by_index(head, [c for _, c in options.columns or ()], path)
    meta = head.meta
    cmap = mapped_columns(list(head.columns), options, path, head.where)
    rows = read_rows(path, head, list(dict.fromkeys(cmap.values())))
    frame, first = rows.frame, rows.first
    n = sum(1 for k in cmap if k.startswith("theta_"))
    kind = next(k.split("_")[0] for k in cmap if k.startswith(("current_", "torque_")))

    def take(keys: list[str], *, nan_ok: bool = False) -> np.ndarray:
        out = np.empty((len(frame), len(keys)))
        for j, key in enumerate(keys):
            cells = frame[cmap[key]].str.strip()
            vals = parse_numbers(cells, rows.decimal)
            missing = cells.isin(NA_CELLS).to_numpy()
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
    fields_ = header_fields(meta, n, kind, path)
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
