"""`cdpr fk-band LOG -o band.json`: σ of the five forward-kinematics schemes and the ±kσ band (paper §5.2)."""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from contextlib import ExitStack

import click

from cdpr_cli.cli import cli
from cdpr_cli.cli._common import progress, quiet_option, read_options, robot_option
from cdpr_cli.cli._options import Bounded
from cdpr_cli.cli._reference import reference_options
from cdpr_cli.errors import CdprWarning
from cdpr_cli.ingest.options import ReadOptions
from cdpr_cli.jobs.fk_band import FIGURE_NAME, FKBandConfig, run


class _BarProgress:
    """The job's Progress sink drawn as a click bar on stderr (nothing with --quiet)."""

    def __init__(self, quiet: bool) -> None:
        self._quiet = quiet
        self._stack = ExitStack()
        self._advance: Callable[[int], None] = lambda k: None
        self._left = 0

    def start(self, total: int, label: str) -> None:
        self._stack.close()
        self._left = total
        self._advance = self._stack.enter_context(progress(total, label, self._quiet))

    def advance(self, k: int) -> None:
        self._advance(k)
        self._left -= k
        if self._left <= 0:  # finish the bar's line before any warning is printed
            self.close()

    def close(self) -> None:
        self._stack.close()
        self._advance = lambda k: None


_SPLIT = re.compile(r",(?![^{(]*[})])")  # commas between schemes, not those inside FK{1,3,5}


@cli.command("fk-band")
@click.argument("log", type=click.Path())
@robot_option
@click.option("--k", "k", type=Bounded(0, 100, above=True), default=2.0, show_default=True,
              help="Band half-width in units of σ (2 ≈ 95 %, paper §5.2).")
@click.option("-o", "--output", "out", type=click.Path(dir_okay=False), required=True,
              help="Write the band here (JSON, schemas/band.schema.json), atomically.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), default=None,
              help=f"Also write {FIGURE_NAME} (schemes and band over time) into this directory.")
@click.option("--schemes", default=None, metavar="FK1234,FK123,...",
              help="Comma-separated schemes named by their cables, counted from 1 (FK135, FK{1,3,5}, FK1-2-10, "
                   "all). Default: all cables + every triplet whose cable-length Jacobian at the log's median pose "
                   "has a condition number of at most 10 (the others are named in a warning).")
@read_options
@reference_options
@quiet_option
def fk_band(log: str, robot_path: str | None, k: float, out: str, plot_dir: str | None, schemes: str | None,
            quiet: bool, read_options: ReadOptions, strict: bool, gap_factor: float, reference=None) -> None:
    """Forward kinematics of LOG by every scheme; prints σ per axis (mm) and writes the band JSON.

    σ is the time average of the per-sample standard deviation of the schemes about their mean; the
    band is the all-cable scheme ± kσ (FK1234 on the paper's robot). Samples a scheme cannot solve (no
    real intersection, degenerate geometry, missing angle) are flagged, counted in the JSON and left out
    of σ, with one warning.
    """
    cfg = FKBandConfig(
        log=log, robot=robot_path, k=k, out=out, plot_dir=plot_dir,
        schemes=None if schemes is None else tuple(s for s in _SPLIT.split(schemes) if s.strip()),
        read_options=read_options, strict=strict, gap_factor=gap_factor, reference=reference,
    )
    bar = _BarProgress(quiet)
    with warnings.catch_warnings():
        if quiet:
            warnings.simplefilter("ignore", CdprWarning)
        try:
            result = run(cfg, bar)
        finally:
            bar.close()
    if not quiet:
        for axis, mm in result.sigma_mm.items():
            click.echo(f"sigma_{axis} {mm:.4f} mm")
        for axis, mrad in result.sigma_rotation_mrad.items():
            click.echo(f"sigma_{axis} {mrad:.4f} mrad")
        if "reference_eval" in result.document:
            from cdpr_cli.report.summary import reference_summary

            r = result.document["reference_eval"]
            for line in reference_summary(r):
                click.echo(f"{r['scheme']} {line}")
            click.echo("APE rmse per scheme [mm]: " + ", ".join(
                f"{name} {v['rmse'] * 1e3:.4g}" for name, v in r["schemes_ape"].items()))
