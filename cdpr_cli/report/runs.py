"""Estimate runs as the report layer sees them: ``metrics.json`` + ``estimate.csv`` of one OUTDIR.

A :class:`Run` is the metrics document of one ``cdpr estimate`` run (schemas/metrics.schema.json),
its display label and, when figures are needed, its per-sample table (the columns of
``estimate.csv``, see /work/notes/ESTIMATE_CONTRACT.md). Runs come from a directory
(:func:`load_run`) or from memory (``Run(metrics, label, table)``, e.g. from ``reproduce-paper``).
"""

from __future__ import annotations

import io
import json
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cdpr_cli.errors import ConfigError, InputError
from cdpr_cli.inputs import check_regular, read_input, read_json_text
from cdpr_cli.limits import MEMORY_HINT, max_memory
from cdpr_cli.schemas_util import validate

if TYPE_CHECKING:
    import pandas as pd

METRICS_FILE = "metrics.json"
TABLE_FILE = "estimate.csv"
TABLE_FILES = (TABLE_FILE, "estimate.parquet")  # `cdpr estimate --format`: one of them in a run directory
AXES = ("x", "y", "z")
#: columns of estimate.csv that the overlay figures of `cdpr report` need
ERROR_COLUMNS = ("t", *AXES, *(f"v{a}" for a in AXES), *(f"ref_{a}" for a in AXES),
                 *(f"ref_v{a}" for a in AXES))
#: columns they use when a table has them: the filter's σ, where its initial transient ends
SIGMA_COLUMNS = (*(f"sigma_{a}" for a in AXES), *(f"sigma_v{a}" for a in AXES))

Table = Mapping[str, np.ndarray]


@dataclass(frozen=True, eq=False)
class Run:
    """One estimate run: its metrics document, label (None = derive one), table and directory."""

    metrics: Mapping[str, Any]
    label: str | None = None
    table: Table | pd.DataFrame | None = None
    path: Path | None = None

    @property
    def name(self) -> str:
        """How messages name this run: its directory, else its label."""
        return str(self.path) if self.path is not None else (self.label or "(in-memory run)")

    @property
    def perturbed(self) -> bool:
        """True for a model-mismatch run (paper §4.5): mass_scale ≠ 1 or open loop."""
        return float(self.metrics.get("mass_scale", 1.0)) != 1.0 or bool(self.metrics.get("open_loop", False))

    def with_table(self, columns: Sequence[str] | None = None, optional: Sequence[str] = ()) -> Run:
        """This run with its table loaded from ``path/estimate.csv`` or ``estimate.parquet`` (no-op when it has
        one): ``columns`` (all when None) and those of ``optional`` the table has."""
        if self.table is not None:
            return self
        if self.path is None:
            raise InputError("run has no per-sample table (needed for figures)", path=self.name)
        return replace(self, table=load_estimate_table(table_file(self.path), columns, optional))


def table_file(run_dir: Path) -> Path:
    """A run directory's per-sample table: its estimate.csv, else its estimate.parquet (``--format``), else the
    estimate.csv that :func:`load_estimate_table` reports missing."""
    return next((run_dir / n for n in TABLE_FILES if (run_dir / n).is_file()), run_dir / TABLE_FILE)


def load_metrics(path: str | Path) -> dict[str, Any]:
    """Read and schema-check one ``metrics.json``; InputError naming the file and the JSON path."""
    path = Path(path)
    try:
        text = read_json_text(path)
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read ({type(exc).__name__}: {exc})", path=path) from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg})", path=path, where=f"line {exc.lineno}") from None
    except RecursionError:
        raise InputError("not a cdpr metrics file (JSON nested too deeply to parse)", path=path) from None
    validate(doc, "metrics", path=path, error=InputError)
    return doc


def load_run(run_dir: str | Path, label: str | None = None) -> Run:
    """The :class:`Run` of one ``cdpr estimate`` OUTDIR (metrics only; the table loads on demand)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        what = "no such directory" if not run_dir.exists() else "not a directory"
        raise InputError(f"{what} (expected a `cdpr estimate` output directory)", path=run_dir)
    mpath = run_dir / METRICS_FILE
    check_regular(mpath)  # a FIFO or a device named metrics.json: said so, not "no metrics.json"
    if not mpath.is_file():
        raise InputError(f"not a `cdpr estimate` output directory (no {METRICS_FILE})", path=run_dir)
    return Run(metrics=load_metrics(mpath), label=label, path=run_dir)


def _comment_lines(data: bytes) -> int:
    """Number of leading ``# key: value`` lines of an estimate.csv's bytes."""
    n = 0
    for line in io.BytesIO(data):
        if not line.startswith(b"#"):
            break
        n += 1
    return n


def load_estimate_table(path: str | Path, columns: Sequence[str] | None = None,
                        optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Columns of an ``estimate.csv`` as float arrays (all columns when ``columns`` is None; with ``columns``,
    also those of ``optional`` that the file has).

    Raises InputError naming the file for a missing file, a missing column or a non-numeric cell.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no {path.name} in the run directory (needed for figures)", path=path)
    if path.suffix == ".parquet":
        return _load_parquet_table(path, columns, optional)
    import pandas as pd

    from cdpr_cli.ingest.csv_text import exact_float_kw

    try:
        # read whole, at most half the memory budget: its float64 columns take less than its text
        data = read_input(path, max_memory() // 2, what="bytes an estimate table may be (half the memory budget)",
                          hint=MEMORY_HINT)
        skip = _comment_lines(data)
        header = pd.read_csv(io.BytesIO(data), skiprows=skip, nrows=0).columns
        missing = [c for c in (columns or ()) if c not in header]
        if missing:
            raise InputError(f"column {missing[0]!r} is missing", path=path, where=f"line {skip + 1} (header)")
        if columns:
            columns = [*columns, *(c for c in optional if c in header and c not in columns)]
        df = pd.read_csv(io.BytesIO(data), skiprows=skip, usecols=list(columns) if columns else None, dtype=float,
                         **exact_float_kw())
    except (ValueError, pd.errors.ParserError, UnicodeDecodeError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"not a readable estimate table ({msg})", path=path) from None
    if df.shape[0] == 0:
        raise InputError("has no data rows", path=path)
    return {c: df[c].to_numpy() for c in df.columns}


def _load_parquet_table(path: Path, columns: Sequence[str] | None, optional: Sequence[str] = ()
                        ) -> dict[str, np.ndarray]:
    """Columns of an ``estimate.parquet`` as float arrays (nulls as NaN), as :func:`load_estimate_table`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    check_regular(path)  # (a FIFO named estimate.parquet: refused, not waited on)
    try:
        names = pq.read_schema(path).names
        missing = [c for c in (columns or ()) if c not in names]
        if missing:
            raise InputError(f"column {missing[0]!r} is missing", path=path)
        if columns:
            columns = [*columns, *(c for c in optional if c in names and c not in columns)]
        table = pq.read_table(path, columns=list(columns) if columns else None)
        out = {c: table.column(c).cast(pa.float64()).to_numpy(zero_copy_only=False) for c in table.column_names}
    except (pa.ArrowException, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"not a readable estimate table ({msg})", path=path) from None
    if table.num_rows == 0:
        raise InputError("has no data rows", path=path)
    return out


def table_columns(table: Table | pd.DataFrame) -> dict[str, np.ndarray]:
    """A DataFrame or a mapping of arrays as a dict of float arrays."""
    pd = sys.modules.get("pandas")  # a DataFrame means pandas is imported; no import for a dict of arrays
    if pd is not None and isinstance(table, pd.DataFrame):
        return {str(c): table[c].to_numpy(dtype=float) for c in table.columns}
    return {str(k): np.asarray(v, dtype=float) for k, v in table.items()}


# ---------------------------------------------------------------------------------------------- labels

def default_label(metrics: Mapping[str, Any]) -> str:
    """``EKF-P {1,2,3}``, plus `` ΔM`` for mass_scale ≠ 1 and `` open-loop`` (paper Tables 1–3)."""
    label = f"{str(metrics['filter']).upper()} {{{','.join(str(i) for i in metrics['sensors'])}}}"
    if float(metrics.get("mass_scale", 1.0)) != 1.0:
        label += " ΔM"
    if metrics.get("open_loop", False):
        label += " open-loop"
    return label


def _distinguishers(run: Run) -> list[str | None]:
    """Candidate suffixes that tell runs with the same default label apart, most telling first."""
    m = run.metrics
    form = m.get("formulation") or {}
    return [
        Path(str(m["log"])).stem,
        f"tuning {m['tuning']}",
        f"jacobian {m['jacobian']}" if "jacobian" in m else None,
        f"friction {m['friction_comp']}" if "friction_comp" in m else None,
        f"reference {m['reference']}",
        f"mass×{float(m.get('mass_scale', 1.0)):g}",
        ", ".join(f"{k}={v:g}" for k, v in sorted(form.items())) or None,
        run.path.name if run.path is not None else None,
    ]


def assign_labels(runs: Sequence[Run]) -> list[str]:
    """Final, unique labels: the runs' own labels, else :func:`default_label` disambiguated.

    Runs sharing a default label get the first suffix (log stem, tuning, Jacobian, friction
    compensation, reference, mass scale, formulation parameters, directory name) whose values
    differ between all of them, e.g. ``EKF-P {1,2,3} (tuning experiment)``; failing that ``#1``, ``#2``.
    Two runs given the same explicit label are a ConfigError.
    """
    given = [r.label for r in runs if r.label]
    dup = sorted({g for g in given if given.count(g) > 1})
    if dup:
        raise ConfigError(f"label {dup[0]!r} is given to two runs", where="--label")
    labels = [r.label or default_label(r.metrics) for r in runs]
    groups: dict[str, list[int]] = {}
    for i, (r, lab) in enumerate(zip(runs, labels, strict=True)):
        if not r.label:
            groups.setdefault(lab, []).append(i)
    for lab, idx in groups.items():
        if len(idx) == 1:  # unique, or clashing with an explicit label only: numbered below
            continue
        cands = list(zip(*(_distinguishers(runs[i]) for i in idx), strict=True))
        for cand in cands:
            if None not in cand and len(set(cand)) == len(cand):
                for i, suffix in zip(idx, cand, strict=True):
                    labels[i] = f"{lab} ({suffix})"
                break
        else:
            for k, i in enumerate(idx, start=1):
                labels[i] = f"{lab} #{k}"
    # a disambiguated label may still collide with an explicit one: number what is left
    seen: dict[str, int] = {}
    for i, lab in enumerate(labels):
        seen[lab] = seen.get(lab, 0) + 1
        if seen[lab] > 1:
            labels[i] = f"{lab} #{seen[lab]}"
    return labels


def apply_labels(runs: Sequence[Run], overrides: Sequence[tuple[str, str]] = (),
                 loader: Callable[[str], Run] = load_run) -> list[Run]:
    """Runs with their final labels; ``overrides`` are ``(label, run_dir)`` pairs (``--label NAME=DIR``).

    A directory named only by an override is loaded and appended to the runs.
    """
    runs = list(runs)
    keyed = {_dir_key(r.path): k for k, r in enumerate(runs) if r.path is not None}
    for label, run_dir in overrides:
        if not label:
            raise ConfigError(f"empty label for {run_dir}", where="--label", hint="use --label NAME=RUN_DIR")
        key = _dir_key(Path(run_dir))
        if key not in keyed:
            keyed[key] = len(runs)
            runs.append(loader(run_dir))
        runs[keyed[key]] = replace(runs[keyed[key]], label=label)
    labels = assign_labels(runs)
    return [replace(r, label=lab) for r, lab in zip(runs, labels, strict=True)]


def _dir_key(path: Path | None) -> str:
    return os.path.normcase(os.path.realpath(path)) if path is not None else ""


def log_key(metrics: Mapping[str, Any]) -> tuple[str, int]:
    """What identifies the log of a run: its normalised path and its number of samples."""
    return os.path.normpath(str(metrics["log"])), int(metrics["n_samples"])


def different_logs(runs: Sequence[Run]) -> bool:
    """True when the runs were not all estimated on the same log."""
    return len({log_key(r.metrics) for r in runs}) > 1
