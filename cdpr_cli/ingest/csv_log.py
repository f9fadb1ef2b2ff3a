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
import json
import re
from pathlib import Path

import numpy as np

from cdpr_cli.atomic import atomic_file
from cdpr_cli.errors import LogFormatError
from cdpr_cli.ingest._common import FORMAT_VERSION, HEAD_SIZE, check_writable, units
from cdpr_cli.ingest.csv_mapped import DELIMITERS, CsvHeader, by_index, mapped_columns
from cdpr_cli.ingest.csv_native import read_csv
from cdpr_cli.ingest.csv_text import (
    BOM,
    UTF16_BOMS,
    columns,
    file_bytes,
    header_cells,
    line_spans,
    read_head,
    read_preamble,
)
from cdpr_cli.ingest.options import CSV_OPTIONS, ReadOptions
from cdpr_cli.limits import MAX_COMMENT_BYTES
from cdpr_cli.log import Log


def _has_t_column(line: bytes) -> bool:
    return "t" in header_cells(line.decode("utf-8", errors="replace"))


class CsvReader:
    """Reader of CSV logs (text whose first non-comment line is a header with a ``t`` column)."""

    accepts = CSV_OPTIONS

    def describe(self, path: Path, options: ReadOptions) -> dict:
        return describe(path, options)

    def sniff(self, head: bytes, path: Path) -> bool:
        head = head.removeprefix(BOM)
        if b"\0" in head:
            return False
        if b"\n" not in head and b"\r" in head:  # classic Mac OS line endings, as read_csv takes them
            head = head.replace(b"\r", b"\n")
        for _, a, b in line_spans(head):
            line = head[a:b].strip()
            if not line or line.startswith(b"#"):
                continue
            if b == len(head) and len(head) >= HEAD_SIZE - len(BOM):
                break  # the header line is cut off by the end of the head: look at the file itself
            return _has_t_column(line)
        else:
            if len(head) < HEAD_SIZE - len(BOM):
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
    head, _ = read_head(path)  # the comments and the header line, not the whole file
    whole = head.startswith(UTF16_BOMS) or (b"\n" not in head and b"\r" in head.rstrip(b"\r"))
    data = file_bytes(path) if whole else head.removeprefix(BOM)
    if not data or data.isspace():
        raise LogFormatError("file is empty", path=path)
    _, header_no, header_at = read_preamble(data, path)
    end = data.find(b"\n", header_at)
    text = data[header_at: len(data) if end < 0 else end].decode("utf-8", errors="replace").rstrip("\r")
    mapped = any(getattr(options, k) is not None for k in CSV_OPTIONS)
    sep = max(DELIMITERS, key=text.count) if mapped else ","
    header = [c.strip().strip('"').strip() for c in next(csv.reader([text], delimiter=sep))]
    headerless = False
    if mapped:
        head = CsvHeader(data, {}, tuple(header), sep, header_no, len(data) if end < 0 else end)
        head = by_index(head, [c for _, c in options.columns or ()], path)
        header, headerless = list(head.columns), head.headerless
        cmap = mapped_columns(header, options, path, head.where)
        to_cdpr = {file_col: key for key, file_col in cmap.items()}
    else:
        to_cdpr = {c: c for c in header if _CDPR_COLUMN.fullmatch(c)}
    return {"delimiter": sep, "header_line": None if headerless else header_no,
            "columns": [{"name": c, "maps_to": to_cdpr.get(c)} for c in header]}
