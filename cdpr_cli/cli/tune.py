"""`cdpr tune LOG... -o TUNING.toml`: Q and R of the sensors tuning fitted to the logs' innovations (no truth)."""

from __future__ import annotations

import json
import math
import sys
import warnings

import click

from cdpr_cli.cli import cli
from cdpr_cli.cli._common import default_jobs, parse_read_options
from cdpr_cli.cli._options import estimate_config, estimate_options
from cdpr_cli.cli.estimate import _rigid_default_filter
from cdpr_cli.core.estimators.tuning import TUNABLE, TUNED_BY_DEFAULT
from cdpr_cli.jobs import tune as job
from cdpr_cli.jobs.engine import Engine
from cdpr_cli.options import READ, Option


class _Bar:
    """The fit's progress on stderr: optimiser rounds against the most it may take, with the best ℓ so far."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bar = None
        self.text = ""
        self.done = 0

    def start(self, total: int, label: str) -> None:
        if self.quiet or not sys.stderr.isatty():
            return
        self.bar = click.progressbar(length=total, label=label, file=sys.stderr, item_show_func=lambda _: self.text)
        self.bar.__enter__()

    def round(self, evaluations: int, best: float) -> None:
        if self.bar is None:
            return
        self.text = f"{evaluations} evaluations, log-likelihood {best:.10g}"
        if self.done < self.bar.length - 1:
            self.done += 1
            self.bar.update(1)
        else:
            self.bar.update(0)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.update(self.bar.length - self.done)
            self.bar.__exit__(None, None, None)
            self.bar = None


def summary(result: job.TuneResult) -> str:
    """``name value`` lines: what was fitted, the likelihood and the consistency reached."""
    f, c = result.fit, result.consistency
    n = len(result.logs)
    lines = [f"tune: {result.config.estimate.filter} on {n} log{'s' if n > 1 else ''}, {result.filter_runs} filter "
             f"runs ({f.iterations} iterations, {'converged' if f.converged else 'not converged'}) in "
             f"{result.seconds:.3g} s on {result.config.engine.describe()}"]
    for name, v, se, b in zip(f.names, f.values, f.log_se, f.at_bound, strict=True):
        unit = TUNABLE[name].unit
        tail = " (at its bound)" if b else (" (not determined)" if not se <= job.UNDETERMINED
                                            else f" ±{100 * math.expm1(se):.2g} %")
        lines.append(f"{name} {v:.6g}" + (f" {unit}" if unit else "") + tail)
    lines.append(f"loglik {f.loglik:.10g}")
    if c["mean"] is not None:
        lo, hi = c["mean_band"]
        lines.append(f"nis_mean {c['mean']:.4g} (χ² 95 % band of the mean {lo:.4g}–{hi:.4g}, {c['dof']:.3g} angles)")
        lines.append(f"nis_inside_fraction {c['inside_fraction']:.4g}")
    lines.append(f"wrote {result.out}")
    return "\n".join(lines)


#: tune's own options (the others are declared in cdpr_cli.options)
OWN = (
    Option("out", ("-o", "--out"), "outputs",
           "The fitted tuning (TOML; `cdpr estimate --tuning` takes it), written atomically.", "file", required=True),
    Option("fit", ("--fit",), "fit",
           f"Parameters to fit, of {', '.join(TUNABLE)}. Default: {','.join(TUNED_BY_DEFAULT)}, and "
           "disturbance_torque where the tuning carries disturbance torques.", metavar="NAME,..."),
    Option("max_iterations", ("--max-iterations",), "fit", "Optimiser iterations at most.", "int",
           job.MAX_ITERATIONS, minimum=1, maximum=10_000, show_default=True),
    Option("json", ("--json",), "outputs", "Print the summary as one JSON object.", "flag", False, dest="as_json"),
)
#: the estimate options a tuning fit takes: those of the filter's model and the log, not of one run's outputs
KEYS = ("robot", "mass_scale", "friction_comp", "filter", "sensors", "tuning", "jacobian", "engine", "checks",
        *(o.key for o in READ), "jobs", "scheduler", "quiet")
HELP = {
    "filter": "The filter the tuning is fitted for (as `cdpr estimate --filter`; a rigid-platform robot file's "
              "default is its own, ekf-uk).",
    "tuning": "The [sensors] tuning whose parameters are fitted (a preset or a TOML file); its other values "
              "(constraints, P0, formulation) are kept.",
    "checks": "Fit even when the wiring checks suspect a log.",
    "jobs": "Filter runs at once, in worker processes (0 = one per CPU); with --scheduler local, the cluster's "
            "workers (default one per CPU).",
}


@cli.command("tune")
@click.argument("logs", metavar="LOG...", nargs=-1, required=True)
@estimate_options(KEYS, *OWN, help=HELP)
@parse_read_options
def tune_cmd(logs, out, fit, max_iterations, as_json, jobs, scheduler, quiet, read_options, **given) -> None:  # noqa: ANN001, ANN003
    """Fit the sensors tuning's Q and R to LOG... alone (no truth): the values that maximise the likelihood of
    the filter's innovations over every log, written as a tuning file with the consistency they reach.

    Each optimiser step filters every log at a few trial values; those runs are spread over --jobs worker
    processes or a Dask cluster (--scheduler), which give the same file as one process.
    """
    scheduler = scheduler or None
    est = _rigid_default_filter(estimate_config(given, log=logs[0], read_options=read_options))
    names = None if fit is None else tuple(p.strip() for p in fit.split(",") if p.strip())
    cfg = job.TuneConfig(logs=tuple(logs), out=out, estimate=est, fit=names, max_iterations=max_iterations,
                         engine=Engine(jobs=default_jobs(jobs, scheduler), scheduler=scheduler))
    bar = _Bar(quiet)
    caught: list[warnings.WarningMessage] = []
    try:
        with warnings.catch_warnings(record=True) as caught:  # shown after the bar, not through it
            result = job.run(cfg, on_start=bar.start, on_round=bar.round,
                             on_note=None if quiet else lambda text: click.echo(f"cdpr: {text}", err=True))
    finally:
        bar.close()
        for w in caught:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if as_json:
        click.echo(json.dumps(result.to_dict(), allow_nan=False))
    elif not quiet:
        click.echo(summary(result))
