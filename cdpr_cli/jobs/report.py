"""`cdpr report`: compare estimate runs in tables (paper Tables 1–3) and figures (Figs 5–8).

``run(config)`` loads the run directories and calls :func:`build_report`, which also serves
in-memory runs (``reproduce-paper``): a list of :class:`~cdpr_cli.report.runs.Run` or of
``(label, metrics dict, estimate table | None)`` tuples. Nothing is written before everything has
been read, checked and rendered; the figures directory and the output file are then written
atomically.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cdpr_cli.atomic import atomic_dir, atomic_file, check_output
from cdpr_cli.errors import ConfigError, InputError, warn
from cdpr_cli.inputs import check_regular
from cdpr_cli.jobs.reference_eval import ReferenceConfig
from cdpr_cli.report import sweep as sweep_report
from cdpr_cli.report import tables
from cdpr_cli.report.runs import (
    ERROR_COLUMNS,
    SIGMA_COLUMNS,
    Run,
    apply_labels,
    different_logs,
    load_estimate_table,
    load_run,
    log_key,
    table_file,
)
from cdpr_cli.schemas_util import validate

FORMATS = ("md", "csv", "latex", "json")


@dataclass(frozen=True)
class ReportConfig:
    """What `cdpr report` was asked: run directories, output format and files, label overrides."""

    run_dirs: tuple[str, ...]
    format: str = "md"
    output: str | None = None
    figures: str | None = None
    labels: tuple[tuple[str, str], ...] = ()  # (label, run_dir) from --label NAME=RUN_DIR
    reference: ReferenceConfig | None = None  # --reference: (re-)evaluate every run against this trajectory
    metric: str | None = None  # a sweep's ranking metric (default report.sweep.DEFAULT_METRIC)


@dataclass(frozen=True, eq=False)
class ReportResult:
    """The rendered document, its tables, and the files written (output file, figure PNGs)."""

    text: str
    document: tables.Document | sweep_report.SweepDocument
    figures: tuple[Path, ...] = ()
    output: Path | None = None

    @property
    def tables(self) -> tuple:
        return self.document.tables

    @property
    def what(self) -> str:
        """What was reported, for the CLI's one line: ``3 runs`` or ``a sweep``."""
        if isinstance(self.document, sweep_report.SweepDocument):
            return "a sweep"
        return f"{len(self.document.runs)} runs"


RunLike = Run | tuple[str | None, dict[str, Any], Any]


def _as_run(item: RunLike, k: int) -> Run:
    if isinstance(item, Run):
        return item
    label, metrics, table = item
    validate(metrics, "metrics", path=f"run {k + 1}" + (f" ({label})" if label else ""), error=InputError)
    return Run(metrics=metrics, label=label, table=table)


def _check_parent(path: str, what: str) -> Path:
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError("directory does not exist", path=parent, where=what)
    if p.is_dir() and what == "-o":
        raise InputError("is a directory", path=p, where=what, hint="give a file name")
    if p.exists() and not p.is_dir() and what == "--figures":
        raise InputError("exists and is not a directory", path=p, where=what)
    return p


def build_report(runs: Sequence[RunLike], fmt: str = "md", figures_dir: str | Path | None = None,
                 output: str | Path | None = None) -> ReportResult:
    """Tables (and with ``figures_dir`` the figures) comparing ``runs``; writes ``output`` if given.

    Runs without a label get :func:`~cdpr_cli.report.runs.assign_labels` ones. Warns (CdprWarning)
    when the runs were estimated on different logs.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"unknown format {fmt!r}", where="--format", hint=", ".join(FORMATS))
    runs = [_as_run(r, k) for k, r in enumerate(runs)]
    if not runs:
        raise ConfigError("no run to report", hint="give one or more `cdpr estimate` output directories")
    out_path = _check_parent(str(output), "-o") if output is not None else None
    fig_path = _check_parent(str(figures_dir), "--figures") if figures_dir is not None else None
    runs = apply_labels(runs)
    diff = different_logs(runs)
    if diff:
        logs = "; ".join(f"{r.label}: {log_key(r.metrics)[0]}" for r in runs)
        warn(f"runs use different logs ({logs}); the comparison is labelled 'different logs'")
    labels = [r.label or "" for r in runs]
    doc = tables.build_document(labels, [r.metrics for r in runs],
                                [str(r.path) if r.path is not None else "" for r in runs], diff)
    text = tables.render(doc, fmt)
    rendered: dict[str, Any] = {}
    if fig_path is not None:
        from cdpr_cli.report import figures  # matplotlib only when figures are asked for

        # a run directory must have its estimate.csv or .parquet; an in-memory run without a table is left
        # out of the error-over-time overlay only
        loaded = [_with_error_table(r) if r.path is not None else r for r in runs]
        rendered = figures.report_figures(labels, [r.metrics for r in loaded], [r.table for r in loaded])
    return _save(text, doc, rendered, fig_path, out_path)


def _with_error_table(run: Run) -> Run:
    """The run with the columns of the error overlay loaded; a planar platform's z columns NaN (it has no z: its
    line is left out of the z axes)."""
    if run.metrics.get("platform") != "planar":
        return run.with_table(ERROR_COLUMNS, SIGMA_COLUMNS)
    from dataclasses import replace

    import numpy as np

    run = run.with_table([c for c in ERROR_COLUMNS if not c.endswith("z")], SIGMA_COLUMNS)
    nan = np.full(len(run.table["t"]), np.nan)
    return replace(run, table={**run.table, **dict.fromkeys((c for c in ERROR_COLUMNS if c.endswith("z")), nan)})


def _save(text: str, doc: Any, rendered: dict[str, Any], fig_path: Path | None, out_path: Path | None) -> ReportResult:
    """Write the rendered figures (one atomic directory) and the report text (one atomic file)."""
    written: list[Path] = []
    if rendered and fig_path is not None:
        from cdpr_cli.report import figures

        with atomic_dir(fig_path) as tmp:
            names = [p.name for p in figures.save_figures(rendered, tmp)]
        written = [fig_path / n for n in names]
    if out_path is not None:
        with atomic_file(out_path, "w") as fh:
            fh.write(text)
    return ReportResult(text=text, document=doc, figures=tuple(written), output=out_path)


def evaluate_run(run: Run, ref: ReferenceConfig) -> Run:
    """``run`` with its ``reference_eval`` (re)computed from its estimate.csv or .parquet against ``ref`` (the log's
    clock origin from metrics.json's ``t0_ns``; 0, a relative clock, for runs that predate it)."""
    from dataclasses import replace

    import numpy as np

    from cdpr_cli.jobs.reference_eval import ReferenceEvaluation, Trajectory

    if run.path is None:
        raise InputError("--reference needs run directories (their estimate.csv or .parquet)", path=run.name)
    cols = load_estimate_table(table_file(run.path), ("t", "x", "y", "z", "vx", "vy", "vz"))
    t = cols["t"]
    traj = Trajectory()
    traj.add(t, np.column_stack([cols[a] for a in "xyz"]), np.column_stack([cols[f"v{a}"] for a in "xyz"]))
    ev = ReferenceEvaluation(ref, int(run.metrics.get("t0_ns", 0)), t, 15.0)
    return replace(run, metrics={**run.metrics, "reference_eval": ev.result(traj)})


def run(config: ReportConfig) -> ReportResult:
    """Load ``config.run_dirs`` (and directories named only by ``--label``) and build the report; a single
    `cdpr sweep` directory gets the sweep report (:func:`build_sweep_report`)."""
    inputs = [*config.run_dirs, *(d for _, d in config.labels), getattr(config.reference, "path", None)]
    if config.reference is not None:  # a FIFO or a device: refused before the runs are read, -o or not
        check_regular(config.reference.path, where="--reference", dir_ok=True)
    if config.output is not None:  # before anything is read: `-o RUN/metrics.json` would destroy the run
        check_output(config.output, inputs, kind="file", option="-o")
    if config.figures is not None:
        check_output(config.figures, inputs, kind="dir", option="--figures")
    if any(sweep_report.is_sweep_dir(d) for d in config.run_dirs):
        if len(config.run_dirs) != 1 or config.labels:
            raise ConfigError("a sweep directory is reported on its own", where="RUN_DIR",
                              hint="cdpr report SWEEP_DIR [--metric NAME]")
        return build_sweep_report(config.run_dirs[0], config.format, config.figures, config.output,
                                  config.metric or sweep_report.DEFAULT_METRIC)
    if config.metric is not None:
        raise ConfigError("--metric ranks the cells of a sweep; these are estimate runs", where="--metric")
    loaded = [load_run(d) for d in config.run_dirs]
    if config.reference is not None:
        loaded = [evaluate_run(r, config.reference) for r in loaded]
    runs = apply_labels(loaded, config.labels)
    return build_report(runs, config.format, config.figures, config.output)


def build_sweep_report(sweep_dir: str | Path, fmt: str = "md", figures_dir: str | Path | None = None,
                       output: str | Path | None = None, metric: str = sweep_report.DEFAULT_METRIC) -> ReportResult:
    """The best cell per log and overall by ``metric``, the failed cells, and (with ``figures_dir``) one
    sensitivity figure per swept option."""
    if fmt not in FORMATS:
        raise ConfigError(f"unknown format {fmt!r}", where="--format", hint=", ".join(FORMATS))
    out_path = _check_parent(str(output), "-o") if output is not None else None
    fig_path = _check_parent(str(figures_dir), "--figures") if figures_dir is not None else None
    sweep = sweep_report.load_sweep(sweep_dir)
    doc = sweep_report.build(sweep, metric)
    text = sweep_report.render(doc, fmt)
    rendered = sweep_report.sensitivity_figures(sweep, metric) if fig_path is not None else {}
    return _save(text, doc, rendered, fig_path, out_path)
