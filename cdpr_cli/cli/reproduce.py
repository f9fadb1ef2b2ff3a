"""`cdpr reproduce-paper -o DIR [--quick]`: the paper's numerical study, next to its published numbers."""

from __future__ import annotations

import click

from cdpr_cli.cli import cli
from cdpr_cli.cli._common import ClickProgress, quiet_option
from cdpr_cli.errors import ConfigError
from cdpr_cli.jobs.reproduce import ReproduceConfig
from cdpr_cli.jobs.reproduce import run as run_reproduce

MAX_SEED_OFFSET = 2**31  # the seeds it shifts stay within numpy's 64-bit seeds


@cli.command("reproduce-paper")
@click.option("-o", "--out", "out", type=click.Path(file_okay=False), required=True,
              help="Output directory (report.md, runs/, band.json, figures/).")
@click.option("--quick", is_flag=True, help="Skip the per-run figures (the tables are the same).")
@click.option("--fresh", is_flag=True, help="Simulate the logs anew instead of using sample_logs/.")
@click.option("--seed-offset", type=click.IntRange(0, MAX_SEED_OFFSET), default=0, show_default=True,
              help="With --fresh: shift every simulation seed (another noise realisation).")
@quiet_option
def reproduce_cmd(out: str, quick: bool, fresh: bool, seed_offset: int, quiet: bool) -> None:
    """Re-run Tables 1–3, Fig 8, the §5.2 band and the §5.5–5.6 two-resolver tests; write DIR/report.md."""
    if seed_offset and not fresh:  # (else ignored: the whole study ran on the sample logs as if not given)
        raise ConfigError("only applies with --fresh (the sample logs' noise is fixed)", where="--seed-offset")
    with ClickProgress(quiet) as bar:
        res = run_reproduce(ReproduceConfig(out=out, quick=quick, fresh=fresh, seed_offset=seed_offset), bar)
    if not quiet:
        click.echo(f"wrote {res.out}/report.md ({len(res.runs)} estimate runs in {res.out}/runs/)")
