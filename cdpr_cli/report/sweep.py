"""A `cdpr sweep` directory as the report sees it: its results table, the best cells, sensitivity figures.

``results.parquet`` (or ``results.csv``) has one row per cell: its options (``sweep.json`` lists them,
and which were swept), then its metrics (``pos_rms`` is the RMS of the position error's norm,
√(RMS_x² + RMS_y² + RMS_z²)), status and error. :func:`build` picks, by one metric, the best cell of
each log and the best setting over all logs (the lowest mean over the logs it succeeded on — all of
them), and renders the tables like the runs report (:mod:`cdpr_cli.report.tables`): Markdown, CSV,
LaTeX, JSON. :func:`plot_sensitivity` draws one swept option's effect: the metric against its values,
per log the best cell with that value as a point and the range over its cells as an error bar.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cdpr_cli.errors import ConfigError, InputError
from cdpr_cli.inputs import check_regular, read_input, read_json_text
from cdpr_cli.limits import MEMORY_HINT, text_budget
from cdpr_cli.report.tables import (
    LATEX_PREAMBLE,
    MISSING,
    Column,
    column,
    eng,
    latex_escape,
    latex_panels,
    md_panels,
    md_wrap,
)

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.axes import Axes

JOURNAL = "cells.jsonl"
RESULTS_PARQUET = "results.parquet"
RESULTS_CSV = "results.csv"
META = "sweep.json"
META_FORMAT = "cdpr.sweep/1"
DEFAULT_METRIC = "pos_rms"
#: metrics judged by how close they are to their expectation (a consistent filter's mean NIS is its dof; a block's
#: mean NEES, ``nees_<block>``, its ``nees_<block>_dof``: :func:`expectation`)
CONSISTENCY = {"nis_mean": "nis_dof"}


def expectation(metric: str) -> str | None:
    """The column a consistency metric is judged against (:data:`CONSISTENCY`), else None."""
    if metric in CONSISTENCY:
        return CONSISTENCY[metric]
    return f"{metric}_dof" if metric.startswith("nees_") and not metric.endswith("_dof") else None


def is_sweep_dir(path: str | Path) -> bool:
    """True for a `cdpr sweep -o` directory (it has ``sweep.json``)."""
    return (Path(path) / META).is_file()


@dataclass(frozen=True, eq=False)
class Sweep:
    """A sweep's results: the table, the options of its cells (all, and those swept) and where it lives."""

    path: Path
    table: pd.DataFrame
    options: tuple[str, ...]
    swept: tuple[str, ...]

    @property
    def ok(self) -> pd.DataFrame:
        return self.table[self.table["status"] == "ok"]


def load_sweep(path: str | Path) -> Sweep:
    """Read ``sweep.json`` and ``results.parquet`` (else ``results.csv``); InputError naming the file."""
    import pandas as pd

    path = Path(path)
    mpath = path / META
    try:
        meta = json.loads(read_json_text(mpath))
        if meta.get("format") != META_FORMAT:
            raise ValueError(f"format {meta.get('format')!r}, expected {META_FORMAT!r}")
        options, swept = tuple(meta["options"]), tuple(meta["swept"])
    except FileNotFoundError:
        raise InputError("not a `cdpr sweep` output directory (no sweep.json)", path=path) from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"not a sweep description ({exc})", path=mpath) from None
    table_path = path / RESULTS_PARQUET
    check_regular(table_path)  # (a FIFO there: refused, not waited on)
    if table_path.is_file():
        try:
            table = pd.read_parquet(table_path)
        except Exception as exc:  # noqa: BLE001 - pyarrow's errors are many; any of them: an unreadable file
            raise InputError(f"not a readable results table ({type(exc).__name__}: {exc})", path=table_path) from None
    else:  # results.csv alone (copied without its parquet twin)
        table_path = path / RESULTS_CSV
        try:
            table = pd.read_csv(io.BytesIO(read_input(table_path, text_budget(), hint=MEMORY_HINT,
                                                      what="bytes a results table may be (1/8 of the memory "
                                                           "budget)")), keep_default_na=True)
        except FileNotFoundError:
            raise InputError("no results table (results.parquet or results.csv) yet", path=path) from None
        except (OSError, ValueError, pd.errors.ParserError) as exc:
            raise InputError(f"not a readable results table ({exc})", path=table_path) from None
    missing = [c for c in ("status", *options) if c not in table.columns]
    if missing:
        raise InputError(f"column {missing[0]!r} is missing", path=table_path)
    return Sweep(path, table, options, swept)


def metric_names(sweep: Sweep) -> list[str]:
    """The numeric metric columns a report may rank by."""
    skip = {"n_samples", "nis_dof", *sweep.options}
    return [c for c in sweep.table.columns if c not in skip and not c.endswith("_dof")
            and sweep.table[c].dtype.kind == "f"]


def score(sweep: Sweep, metric: str) -> pd.Series:
    """Lower is better: the metric itself, or for a consistency metric its log-distance to the expectation."""
    import numpy as np

    names = metric_names(sweep)
    if metric not in names:
        raise ConfigError(f"no metric {metric!r} in {sweep.path}", where="--metric", hint=", ".join(names))
    col = sweep.table[metric].astype(float)
    ref = expectation(metric)
    if ref is not None and ref in sweep.table.columns:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.abs(np.log(col / sweep.table[ref].astype(float)))
    return col


# ------------------------------------------------------------------------------------------------ tables

@dataclass(frozen=True)
class SweepTable:
    """``units`` names, per column, the SI unit of a numeric one (``""`` without a unit, ``"count"`` for
    integers, ``"plain:<unit>"`` for option values printed as given) and None for a text one (log, named
    option values, cell, error); empty: every column is text."""

    key: str
    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]  # str, float, int or None cells
    units: tuple[str | None, ...] = ()


@dataclass(frozen=True)
class SweepDocument:
    title: str
    summary: str
    metric: str
    tables: tuple[SweepTable, ...]


def _setting_columns(sweep: Sweep) -> list[str]:
    return [o for o in sweep.swept if o != "log"]


#: the metrics of the grid table, when the results have them (the ranking metric always comes first); a rigid
#: platform's orientation and angular velocity, the rigid filter's mean step
GRID_METRICS = ("pos_rms", "vel_rms", "ori_rms", "angvel_rms", "nis_mean", "constraint_max", "step_median_s",
                "step_mean_s")


def _unit(sweep: Sweep, col: str) -> str | None:
    """The SI unit of a grid column: a metric's (:func:`metric_unit`), a numeric option's, None for text."""
    if col in sweep.options:
        if sweep.table[col].dtype.kind not in "fi":
            return None
        return "plain:" + OPTION_UNITS.get(col, "")  # printed as given, not rescaled
    return metric_unit(col)[2]


def grid_table(sweep: Sweep, metric: str) -> SweepTable:
    """Every cell of the sweep as one row (log × the swept options, in the grid's order), its metrics as
    columns: the pivot a paper's results table is made of. Failed cells keep their row, without metrics."""
    t = sweep.table
    settings = _setting_columns(sweep)
    metrics = [m for m in dict.fromkeys((metric, *GRID_METRICS)) if m in t.columns]
    order = sorted(range(len(t)), key=lambda i: list(dict.fromkeys(t["log"])).index(t["log"].iat[i]))
    rows = []
    for i in order:
        ok = t["status"].iat[i] == "ok"
        rows.append((t["log"].iat[i], *(t[c].iat[i] for c in settings),
                     *((float(t[m].iat[i]) if ok and t[m].iat[i] is not None else None) for m in metrics),
                     "ok" if ok else "failed"))
    units = (None, *(_unit(sweep, c) for c in settings), *(metric_unit(m)[2] for m in metrics), None)
    return SweepTable("grid", f"Every cell: log × {', '.join(settings) or 'nothing swept'}",
                      ("log", *settings, *metrics, "status"), tuple(rows), units)


def build(sweep: Sweep, metric: str = DEFAULT_METRIC) -> SweepDocument:
    """The best cell per log, the best settings over all logs, and the failed cells."""
    t = sweep.table
    s = score(sweep, metric)
    ok = (t["status"] == "ok") & s.notna()
    settings = _setting_columns(sweep)
    tables = []
    best_rows = []
    for log, group in t[ok].groupby("log", sort=False):
        i = s[group.index].idxmin()
        best_rows.append((log, *(t.at[i, c] for c in settings), t.at[i, metric], str(t.at[i, "cell"])))
    unit = metric_unit(metric)[2]
    setting_units = tuple(_unit(sweep, c) for c in settings)
    tables.append(SweepTable("best_per_log", f"Best cell per log by {metric}",
                             ("log", *settings, metric, "cell"), tuple(best_rows),
                             (None, *setting_units, unit, None)))
    n_logs = t["log"].nunique()
    if settings:
        df = t[ok].assign(_score=s[ok])
        agg = df.groupby(settings, sort=False, dropna=False).agg(
            mean=(metric, "mean"), worst=(metric, "max"), score=("_score", "mean"), logs=("log", "nunique"))
        full = agg[agg["logs"] == n_logs].sort_values("score")
        rows = [(*(k if isinstance(k, tuple) else (k,)), r["mean"], r["worst"], int(r["logs"]))
                for k, r in full.head(10).iterrows()]
        tables.append(SweepTable("best_overall", f"Best settings over all {n_logs} logs by mean {metric} "
                                 "(settings that succeeded on every log)",
                                 (*settings, f"mean {metric}", f"worst {metric}", "logs"), tuple(rows),
                                 (*setting_units, unit, unit, "count")))
    tables.append(grid_table(sweep, metric))
    failed = t[t["status"] != "ok"]
    if len(failed):
        tables.append(SweepTable("failed", "Failed cells", ("cell", "log", *settings, "error"),
                                 tuple((str(r["cell"]), r["log"], *(r[c] for c in settings), str(r["error"]))
                                       for _, r in failed.iterrows())))
    how = f"closest to its expectation ({expectation(metric)})" if expectation(metric) else "lower is better"
    summary = (f"{len(t)} cells ({len(failed)} failed) over {n_logs} log{'s' * (n_logs != 1)}; swept: "
               f"{', '.join(sweep.swept) or 'nothing'}; metric {metric} ({how})")
    return SweepDocument("cdpr sweep report", summary, metric, tuple(tables))


def _text(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return MISSING
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return eng(v)
    return str(v)


def _split(t: SweepTable) -> tuple[list[int], list[int], list[Column]]:
    """The text columns, the numeric ones and their :class:`~cdpr_cli.report.tables.Column` s."""
    units = t.units or (None,) * len(t.header)
    text = [j for j, u in enumerate(units) if u is None]
    nums = [j for j, u in enumerate(units) if u is not None]
    cols = [column(t.header[j], *_kind(str(units[j])), [_num(r[j]) for r in t.rows]) for j in nums]
    return text, nums, cols


def _kind(unit: str) -> tuple[str, str]:
    """(unit, kind) of a :class:`SweepTable` unit."""
    if unit == "count":
        return "", "count"
    if unit.startswith("plain:"):
        return unit.removeprefix("plain:"), "plain"
    return unit, "value"


def _num(v: Any) -> float | None:
    if v is None or isinstance(v, str):
        return None
    f = float(v)
    return None if math.isnan(f) else f


def to_markdown(doc: SweepDocument) -> str:
    """Each table as Markdown panels of at most 100 columns: the text columns (log, options) on every panel,
    the numbers scaled to one unit per column stated in its header."""
    lines = ["# " + doc.title, "", *md_wrap(f"{doc.summary}.", ""), ""]
    logs = {str(r[t.header.index("log")]) for t in doc.tables if "log" in t.header for r in t.rows}
    names = {log: Path(log).name for log in logs}
    if len(set(names.values())) != len(names) or all(k == v for k, v in names.items()):
        names = {}
    else:  # the tables name the logs by file name; their paths once, here
        lines += ["Logs:", "", *(ln for log in sorted(logs) for ln in md_wrap(f"- {names[log]}: {log}")), ""]
    for t in doc.tables:
        text, nums, cols = _split(t)
        keys = [[names.get(_text(r[j]), _text(r[j])) if t.header[j] == "log" else _text(r[j]) for j in text]
                for r in t.rows]
        body = [[c.text(_num(r[j])) for c, j in zip(cols, nums, strict=True)] for r in t.rows]
        heads = [f"{c.head} [{c.unit}]" if c.unit else c.head for c in cols]
        lines += [f"## {t.title}", "", *md_panels(keys, [t.header[j] for j in text], heads, body), ""]
    return "\n".join(lines)


def to_csv(doc: SweepDocument) -> str:
    """One block per table (``table`` column first), full precision."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for t in doc.tables:
        w.writerow(["table", *t.header])
        for r in t.rows:
            w.writerow([t.key, *("" if v is None or (isinstance(v, float) and math.isnan(v)) else
                                 repr(v) if isinstance(v, float) else v for v in r)])
    return buf.getvalue()


def to_latex(doc: SweepDocument) -> str:
    """Each table as booktabs tabulars: text columns ``l``, numbers in siunitx ``S`` columns scaled to one unit
    per column (:func:`~cdpr_cli.report.tables.column`), at most six numeric columns a tabular."""
    out = [f"% {doc.title}: {latex_escape(doc.summary)}", LATEX_PREAMBLE]
    for t in doc.tables:
        text, nums, cols = _split(t)
        keys = [[_text(r[j]) for j in text] for r in t.rows]
        values = [[_num(r[j]) for j in nums] for r in t.rows]
        out += ["", f"% {latex_escape(t.title)}", *latex_panels([t.header[j] for j in text], keys, cols, values)]
    return "\n".join(out) + "\n"


def to_json(doc: SweepDocument) -> str:
    def val(v: Any) -> Any:
        if isinstance(v, float) and math.isnan(v):
            return None
        return v.item() if hasattr(v, "item") else v

    obj = {"format": "cdpr.sweep-report/1", "title": doc.title, "summary": doc.summary, "metric": doc.metric,
           "tables": [{"key": t.key, "title": t.title, "header": list(t.header),
                       "rows": [[val(v) for v in r] for r in t.rows]} for t in doc.tables]}
    return json.dumps(obj, indent=2, ensure_ascii=False) + "\n"


RENDERERS = {"md": to_markdown, "csv": to_csv, "latex": to_latex, "json": to_json}


def render(doc: SweepDocument, fmt: str) -> str:
    return RENDERERS[fmt](doc)


# ----------------------------------------------------------------------------------------------- figures

#: units of the numeric sweep options (the others are names: filter, sensors, tuning, …)
OPTION_UNITS = {"omega": "rad/s", "fk_cutoff": "Hz", "fk_cutoff_hz": "Hz", "gap_factor": "periods"}
#: options without a unit
DIMENSIONLESS = ("alpha", "xi", "chi", "phi", "mass_scale")


def metric_unit(metric: str) -> tuple[float, str, str]:
    """(display scale, display unit, SI unit) of a results column: ``pos_*`` m shown in mm, ``vel_*`` m/s in mm/s,
    a rigid platform's ``ori_*`` rad in mrad and ``angvel_*`` rad/s in mrad/s (each also as ``fk_*`` and
    ``smoothed_*``), timings ``*_s`` in s, the constraint ΦᵀΦ in m⁴, NIS/NEES and fractions without a unit ("")."""
    base = metric.removeprefix("fk_").removeprefix("smoothed_")
    for prefix, unit in (("pos_", "m"), ("vel_", "m/s"), ("ori_", "rad"), ("angvel_", "rad/s")):
        if base.startswith(prefix):
            return 1e3, "m" + unit, unit
    if metric.endswith("_s"):
        return 1.0, "s", "s"
    if metric.startswith("constraint"):
        return 1.0, "m⁴", "m⁴"
    return 1.0, "", ""


METRIC_NAMES = {"pos_rms": "position error RMS (norm)", "vel_rms": "velocity error RMS (norm)",
                "ori_rms": "orientation error RMS (rotation angle)", "angvel_rms": "angular velocity error RMS (norm)",
                "nis_mean": "NIS mean", "constraint_max": "ΦᵀΦ max"}


def metric_axis_label(metric: str) -> str:
    """``position error RMS (norm) [mm]``; ``NIS mean (dimensionless)``."""
    _, unit, _ = metric_unit(metric)
    name = METRIC_NAMES.get(metric, metric)
    return f"{name} [{unit}]" if unit else f"{name} (dimensionless)"


def sensitivity(sweep: Sweep, option: str, metric: str
                ) -> tuple[list[Any], dict[str, list[float | None]], dict[str, list[tuple[float, float] | None]]]:
    """For each value of ``option`` (in the table's order) and each log: the metric of the best cell with that
    value (by :func:`score`; None where every such cell failed), and the (lowest, highest) metric over all
    the successful cells with that value (the spread the other options make)."""
    t = sweep.table
    s = score(sweep, metric)
    ok = (t["status"] == "ok") & s.notna()
    values = list(dict.fromkeys(t[option].tolist()))
    lines: dict[str, list[float | None]] = {}
    spans: dict[str, list[tuple[float, float] | None]] = {}
    for log in dict.fromkeys(t["log"].tolist()):
        ys: list[float | None] = []
        rs: list[tuple[float, float] | None] = []
        for v in values:
            sel = ok & (t["log"] == log) & (t[option] == v)
            ys.append(float(t.at[s[sel].idxmin(), metric]) if sel.any() else None)
            col = t.loc[sel, metric].astype(float)
            rs.append((float(col.min()), float(col.max())) if sel.any() else None)
        lines[str(log)] = ys
        spans[str(log)] = rs
    return values, lines, spans


def plot_sensitivity(ax: Axes, sweep: Sweep, option: str, metric: str) -> None:
    """The metric against ``option``'s values, per log: a point for the best cell with that value, an error bar
    from the lowest to the highest metric of its cells (what the other options change). Named values
    (filters, tunings) are points side by side, never joined; numeric ones are joined in their order."""
    import numpy as np

    values, lines, spans = sensitivity(sweep, option, metric)
    scale = metric_unit(metric)[0]
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    x = np.array(values, dtype=float) if numeric else np.arange(len(values), dtype=float)
    order = np.argsort(x)
    n = len(lines)
    dodge = 0.0 if numeric else min(0.12, 0.6 / max(n, 1))
    markers = ("o", "s", "^", "D", "v", "P", "X", "*")
    for k, (log, ys) in enumerate(lines.items()):
        y = np.array([np.nan if v is None else v for v in ys], dtype=float) * scale
        lo = np.array([np.nan if r is None else r[0] for r in spans[log]], dtype=float) * scale
        hi = np.array([np.nan if r is None else r[1] for r in spans[log]], dtype=float) * scale
        xs = x + (k - (n - 1) / 2) * dodge
        ax.errorbar(xs[order], y[order], yerr=np.vstack([y - lo, hi - y])[:, order], fmt=markers[k % len(markers)],
                    ls="-" if numeric else "none", lw=0.9, capsize=3, label=Path(log).name)
    if numeric and np.all(x > 0) and x.max() / x.min() > 50:
        ax.set_xscale("log")
    ys = np.array([v for r in spans.values() for p in r if p is not None for v in p], dtype=float) * scale
    if ys.size and np.all(ys > 0) and ys.max() / ys.min() > 20:  # errors that span decades
        ax.set_yscale("log")
    if not numeric:
        ax.set_xticks(x, [str(v) for v in values])
        ax.set_xlim(-0.5, len(values) - 0.5)
        ax.set_xlabel(option)
    else:
        unit = OPTION_UNITS.get(option)
        ax.set_xlabel(f"{option} [{unit}]" if unit else f"{option} (dimensionless)")
    ax.set_ylabel(metric_axis_label(metric))
    ax.grid(True, alpha=0.3)
    if n <= 12:
        handles, labels = ax.get_legend_handles_labels()
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color="0.3", marker="|", ls="none", ms=10))
        labels.append("bar: range over the other options' cells")
        ax.legend(handles, labels, fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)


def sensitivity_figures(sweep: Sweep, metric: str) -> dict[str, Any]:
    """One figure per swept option other than the log (``sensitivity_<option>``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figs = {}
    for option in _setting_columns(sweep):
        fig = Figure(figsize=(8.5, 4.2), layout="constrained")
        FigureCanvasAgg(fig)
        plot_sensitivity(fig.subplots(), sweep, option, metric)
        fig.suptitle(f"{METRIC_NAMES.get(metric, metric)}: best cell per {option} value")
        figs[f"sensitivity_{_safe(option)}"] = fig
    return figs


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
