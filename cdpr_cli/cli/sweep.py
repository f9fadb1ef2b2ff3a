"""`cdpr sweep SPEC.toml -o DIR`: estimate every cell of a grid of logs × options; one table row per cell."""

from __future__ import annotations

import click

from cdpr_cli.cli import cli, one_line
from cdpr_cli.cli._common import ClickProgress, default_jobs
from cdpr_cli.cli._options import estimate_options
from cdpr_cli.errors import CdprError
from cdpr_cli.interrupts import Interrupted, exit_code
from cdpr_cli.jobs import sweep as job
from cdpr_cli.jobs.engine import Engine
from cdpr_cli.options import Option


class _CellsFailed(CdprError):
    """Some cells failed (each failed log was named on a line of its own; the table has every cell)."""

    exit_code = 2


MAX_SHOWN = 10  # failed logs named on a line each; the summary line counts the rest


#: sweep's own options (the execution ones are the estimate's, declared in cdpr_cli.options)
OWN = (
    Option("out", ("-o", "--out"), "outputs",
           "Sweep directory: results.parquet, results.csv, sweep.json, cells.jsonl (the journal).", "dir",
           dest="outdir", required=True),
    Option("retry_failed", ("--retry-failed",), "execution", "Run again the cells that failed in an earlier run.",
           "flag", False),
    Option("max_cells", ("--max-cells",), "execution",
           "Refuse a grid of more cells than this (counted from the spec before any runs).", "int", job.MAX_CELLS,
           minimum=1, maximum=job.MOST_CELLS, show_default=True),
)
JOBS_HELP = ("Cells at once, in worker processes (0 = one per CPU); with --scheduler local, the cluster's workers "
             "(default one per CPU).")


@cli.command("sweep")
@click.argument("spec", type=click.Path(dir_okay=False), metavar="SPEC.toml")
@estimate_options(("jobs", "scheduler", "quiet"), *OWN, help={"jobs": JOBS_HELP})
def sweep_cmd(spec: str, outdir: str, jobs: int | None, scheduler: str | None, retry_failed: bool,
              max_cells: int, quiet: bool) -> None:
    """Estimate every combination of SPEC's logs and [grid] options (any `cdpr estimate` option) into one
    table, DIR/results.parquet (and .csv): the cell's options, metrics, timing, status and error.

    Resumable: a cell whose content hash (its inputs' bytes, options and the cdpr version) is already in
    DIR is skipped. `cdpr report DIR` ranks the cells and draws each option's sensitivity. A grid of more
    than --max-cells cells is refused before anything runs; a failed cell (its error in the table) makes
    the exit status 2, naming its log.
    """
    scheduler = scheduler or None
    config = job.SweepConfig(spec=spec, outdir=outdir, engine=Engine(jobs=default_jobs(jobs, scheduler),
                                                                     scheduler=scheduler),
                             retry_failed=retry_failed, max_cells=max_cells)
    state = {"done": 0, "total": 0, "todo": 0}
    with ClickProgress(quiet) as bar:
        def start(todo: int, total: int) -> None:
            state.update(todo=todo, total=total)
            bar.start(todo, f"sweep: {todo} of {total} cells on {config.engine.describe()}")

        def cell(c: job.Cell, rec: dict) -> None:
            state["done"] += 1
            bar.advance(1)

        try:
            result = job.run(config, on_start=start, on_cell=cell, on_note=bar.note)
        except KeyboardInterrupt as exc:
            bar.close()
            what = (f"interrupted: {state['done']} of {state['todo']} cells to run finished; the table holds every "
                    "finished cell" if state["done"] else "interrupted before a cell finished")
            raise Interrupted(what, path=outdir, signum=exit_code(exc) - 128,
                              hint="run the same command again to resume") from None
    if not quiet:
        click.echo(f"sweep: {result.n_cells} cells ({result.ran} run, {result.skipped} already done), "
                   f"{result.failed} failed; wrote " + ", ".join(str(p) for p in result.files))
    if result.failed:
        _report_failures(result)


def _report_failures(result: job.SweepResult) -> None:
    """A line per failed log (its first error), then the count as the error that makes the exit non-zero."""
    logs = job.failed_logs(result.rows)
    for log, error in list(logs.items())[:MAX_SHOWN]:
        click.echo(f"cdpr: error: {one_line(error if log in error else f'{log}: {error}')}", err=True)
    more = f" and {len(logs) - MAX_SHOWN} more" if len(logs) > MAX_SHOWN else ""
    ok = result.n_cells - result.failed
    raise _CellsFailed(f"{result.failed} of {result.n_cells} cells failed, of {len(logs)} logs: "
                       + ", ".join(list(logs)[:MAX_SHOWN]) + more
                       + (f"; the table holds the {ok} good ones" if ok else "")
                       + " (errors in its error column)")
