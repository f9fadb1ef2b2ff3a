"""`cdpr estimate LOG -o OUTDIR`: run an EKF over a log (paper §3–5)."""

from __future__ import annotations

import click

from cdpr_cli.cli import cli
from cdpr_cli.cli._common import ClickProgress, default_jobs, parse_read_options
from cdpr_cli.cli._options import estimate_config, estimate_options
from cdpr_cli.cli._reference import REFERENCE, parse_reference
from cdpr_cli.errors import CdprError, warn
from cdpr_cli.ingest._common import parse_t0
from cdpr_cli.jobs.batch import expand_logs, run_many
from cdpr_cli.jobs.estimate import TABLE_FORMATS, EstimateConfig, EstimateRun, run_to_dir
from cdpr_cli.options import ESTIMATE, SHARED, Option, fixed
from cdpr_cli.report.summary import estimate_summary


def summary(run: EstimateRun) -> str:
    """The run's one-screen summary (module level: a batch's worker processes pickle it)."""
    return estimate_summary(run.metrics)


#: estimate's own options (the others are declared in cdpr_cli.options)
OUTPUTS = (
    Option("out", ("-o", "--out"), "outputs", "Output directory.", "dir", dest="outdir", required=True),
    Option("format", ("--format",), "outputs",
           "The per-sample table: estimate.csv, or estimate.parquet (columnar: a third of the size, a fifth of the "
           "writing); auto = csv for a log under 1 M samples, parquet from there on.", "choice", "auto",
           fixed(*TABLE_FORMATS), dest="table_format", show_default=True),
    Option("no_figures", ("--no-figures",), "outputs", "Skip the PNG figures.", "flag", False),
    Option("export_tum", ("--export-tum",), "outputs",
           "Write estimate.tum (t x y z qx qy qz qw, for evo); always written with --reference.", "flag", False),
    Option("force", ("--force",), "outputs",
           "Replace an OUTDIR that holds another log's estimate (whole: two runs never mix).", "flag", False),
    Option("t0", ("--t0",), "outputs",
           "Absolute time of t = 0 for a log whose time starts at zero (the simulator's, a CSV without t0_ns): "
           "ISO-8601 with a UTC offset or epoch seconds; estimate.mcap's stamps start there instead of "
           "1970-01-01. Refused for a log with a clock of its own.", metavar="TIME"),
)
JOBS_HELP = ("With several logs: how many to estimate at once, in worker processes (0 = one per CPU); with "
             "--scheduler local, the cluster's workers (default one per CPU).")


@cli.command("estimate")
@click.argument("logs", metavar="LOG...", nargs=-1, required=True)
@estimate_options([o.key for o in (*ESTIMATE, *SHARED)], *OUTPUTS, *REFERENCE, help={"jobs": JOBS_HELP})
@parse_read_options
@parse_reference
def estimate_cmd(logs, outdir, table_format, no_figures, export_tum, force, t0, jobs, scheduler, quiet, read_options,
                 reference, **given) -> None:  # noqa: ANN001, ANN003
    """Estimate the full state (end-effector p, ṗ; motor θ, θ̇; tensions) from LOG with an EKF.

    Several logs (or a quoted glob such as 'logs/*.mcap') are estimated with the same settings, each
    into OUTDIR/<log name>/, --jobs at a time; a log that fails does not stop the others. With
    --scheduler each log is a task on a Dask cluster (OUTDIR must be storage its workers share).
    """
    paths = expand_logs(logs)
    scheduler = scheduler or None  # DASK_SCHEDULER_ADDRESS= (empty): no cluster
    cfg = estimate_config(given, log=paths[0], read_options=read_options, reference=reference,
                          export_tum=export_tum or reference is not None,
                          t0_ns=None if t0 is None else parse_t0(t0))
    cfg = _rigid_default_filter(cfg)
    jobs = default_jobs(jobs, scheduler)  # (bounded with one log too)
    if len(paths) > 1 or scheduler:
        _estimate_many(cfg, paths, outdir, jobs, not no_figures, quiet, table_format, scheduler, force)
        return
    with ClickProgress(quiet) as bar:
        run = run_to_dir(cfg, outdir, figures=not no_figures, progress=bar, table_format=table_format, force=force)
    if not quiet and run.metrics.get("platform"):
        click.echo(summary(run))
        click.echo(f"wrote {outdir}/ ({run.table_file}, estimate.mcap, metrics.json"
                   + (", estimate.tum" if cfg.export_tum else "")
                   + (", estimate_at_reference.tum" if reference is not None else "")
                   + ("" if no_figures else ", figures/") + ")")
    elif not quiet:
        click.echo(summary(run))
        click.echo(f"wrote {outdir}/ ({run.table_file}, estimate.mcap, estimate.layout.json, metrics.json"
                   + (", estimate.tum" if cfg.export_tum else "")
                   + (", estimate_at_reference.tum" if reference is not None else "")
                   + ("" if no_figures else ", figures/") + ")")


def _rigid_default_filter(cfg: EstimateConfig) -> EstimateConfig:
    """A rigid-platform robot file without --filter: its default, EKF-UK (jobs.estimate_rigid.DEFAULT_FILTER)."""
    from dataclasses import replace

    from click.core import ParameterSource

    from cdpr_cli.jobs.estimate import rigid_robot
    from cdpr_cli.jobs.estimate_rigid import DEFAULT_FILTER

    if click.get_current_context().get_parameter_source("filter_") is not ParameterSource.DEFAULT:
        return cfg
    return replace(cfg, filter=DEFAULT_FILTER) if rigid_robot(cfg.robot) is not None else cfg


class _BatchFailed(CdprError):
    """Some logs of a batch failed (each was reported on its own line already)."""

    exit_code = 2


def _estimate_many(cfg: EstimateConfig, paths: list[str], outdir: str, jobs: int, figures: bool,
                   quiet: bool, table_format: str = "auto", scheduler: str | None = None, force: bool = False) -> None:
    with ClickProgress(quiet) as bar:
        bar.start(len(paths), f"{cfg.filter} on {len(paths)} logs")
        items = run_many(cfg, paths, outdir, jobs=jobs, figures=figures, summarise=None if quiet else summary,
                         on_done=lambda item: bar.advance(1), table_format=table_format, scheduler=scheduler,
                         force=force, note=bar.note)
    for item in items:
        for w in item.warnings:
            warn(w)
        if item.ok:
            if not quiet:
                click.echo(item.summary)
                click.echo(f"wrote {item.outdir}/")
        else:
            click.echo(f"cdpr: error: {item.error}", err=True)
    failed = [i for i in items if not i.ok]
    if failed:
        raise _BatchFailed(f"{len(failed)} of {len(items)} logs failed: " + ", ".join(i.log for i in failed))
