"""`cdpr report RUN_DIR...`: tables and figures comparing `cdpr estimate` runs."""

from __future__ import annotations

import warnings

import click

from cdpr_cli.cli import cli
from cdpr_cli.cli._common import quiet_option
from cdpr_cli.cli._reference import reference_options
from cdpr_cli.errors import CdprWarning, ConfigError
from cdpr_cli.jobs import report as job


def _parse_label(text: str) -> tuple[str, str]:
    name, sep, run_dir = text.partition("=")
    if not sep or not name or not run_dir:
        raise ConfigError(f"expected NAME=RUN_DIR, got {text!r}", where="--label")
    return name, run_dir


@cli.command("report")
@click.argument("run_dirs", nargs=-1, type=click.Path(), metavar="RUN_DIR...")
@click.option("--format", "fmt", type=click.Choice(job.FORMATS), default="md", show_default=True,
              help="Output format of the tables.")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the document to FILE (atomically) instead of stdout.")
@click.option("--figures", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Also write comparison figures (errors over time, RMS bars, CPU time) into DIR.")
@click.option("--label", "labels", multiple=True, metavar="NAME=RUN_DIR",
              help="Column name of a run (repeatable); default e.g. 'EKF-P {1,2,3}', ' ΔM', ' open-loop'.")
@reference_options
@click.option("--metric", default=None, metavar="NAME",
              help="Sweep: the results column the best cells are chosen by (default pos_rms, the RMS of the "
                   "position error's norm; nis_mean: closest to its dof).")
@quiet_option
def report_command(run_dirs: tuple[str, ...], fmt: str, output: str | None, figures: str | None,
                   labels: tuple[str, ...], metric: str | None, quiet: bool, reference=None) -> None:
    """Compare estimate runs: position, velocity, model-mismatch, consistency and CPU-time tables
    (paper Tables 1–3, Fig 8), one column per run. RUN_DIR is a `cdpr estimate -o` directory, or
    one `cdpr sweep -o` directory: its best cells per log and overall, and sensitivity figures."""
    config = job.ReportConfig(run_dirs=tuple(run_dirs), format=fmt, output=output, figures=figures,
                              labels=tuple(_parse_label(s) for s in labels), reference=reference,
                              metric=metric)
    with warnings.catch_warnings():
        if quiet:
            warnings.simplefilter("ignore", CdprWarning)
        result = job.run(config)
    if result.output is None:
        click.echo(result.text, nl=False)
    if quiet:
        return
    to_stderr = result.output is None
    if result.output is not None:
        click.echo(f"wrote {result.output} ({len(result.tables)} tables, {result.what})")
    if result.figures:
        click.echo(f"wrote {len(result.figures)} figures to {result.figures[0].parent}", err=to_stderr)
