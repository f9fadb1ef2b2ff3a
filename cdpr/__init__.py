"""cdpr for notebooks and scripts: the command line's jobs as functions returning objects.

    import cdpr
    log = cdpr.read_log("sample_logs/line_encoder.mcap")
    robot = cdpr.load_robot("sample_logs/robot.toml")
    est = cdpr.estimate(log, robot=robot, filter="ekf-uk", sensors=(1, 2, 3))
    est.table        # pandas DataFrame, one row per sample: the columns of estimate.csv
    est.metrics      # dict: metrics.json
    est.plot_errors(axes)   # draws onto three matplotlib Axes

:func:`estimate` runs what ``cdpr estimate`` runs (the same streamed parts, so the same numbers to the bit),
without writing files; the command line is a thin layer over the same jobs (evo's ``ape()`` / ``run()`` split).
Errors are :class:`CdprError` subclasses with the CLI's one-line messages.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cdpr_cli import __version__
from cdpr_cli.config import load_robot
from cdpr_cli.core.estimators.registry import FILTERS
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import CdprError, ConfigError, InputError
from cdpr_cli.ingest import ReadOptions, read_log
from cdpr_cli.jobs.estimate import EstimateConfig, run_collected
from cdpr_cli.log import Log

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.axes import Axes

__all__ = ["FILTERS", "CdprError", "Estimate", "Log", "ReadOptions", "Robot", "__version__", "estimate",
           "load_robot", "read_log"]

_OPTIONS = {f.name for f in fields(EstimateConfig)} - {"log", "robot", "filter", "sensors"}


@dataclass(frozen=True, eq=False)
class Estimate:
    """One estimate: its per-sample table, its metrics and what it was asked (``config``)."""

    config: EstimateConfig
    metrics: dict
    table: pd.DataFrame
    warnings: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        """The run's label as reports show it, e.g. ``EKF-UK {1,2,3}``."""
        from cdpr_cli.report.runs import default_label

        return default_label(self.metrics)

    def _cols(self) -> dict:
        return {c: self.table[c].to_numpy() for c in self.table.columns}

    def plot_state(self, axes: Sequence[Axes], kind: str = "position") -> None:
        """x, y, z (``kind`` position or velocity) of the estimate, the reference and FK, onto three Axes."""
        from cdpr_cli.report.figures import plot_state

        plot_state(axes, self._cols(), self.label, self.config.filter, kind)

    def plot_errors(self, axes: Sequence[Axes], kind: str = "position") -> None:
        """Estimate − reference with ±2σ onto three Axes, the RMS in the legend (paper Figs 5–7)."""
        from cdpr_cli.report.figures import error_settle_time, plot_errors

        cols = self._cols()
        block = self.metrics.get(f"{kind}_error") or {}
        plot_errors(axes, cols, self.label, self.config.filter, kind, rms=block.get("rms"),
                    t_fit=error_settle_time(cols))


def _path(x: Any, what: str) -> str | None:
    if x is None or isinstance(x, str | Path):
        return None if x is None else str(x)
    raise ConfigError(f"expected a file path or a {what} object, got {type(x).__name__}", where=what)


def estimate(log: str | Path | Log, *, robot: str | Path | Robot | None = None, filter: str = "ekf-p",
             sensors: Sequence[int] | None = None, **options: Any) -> Estimate:
    """Estimate the full state of ``log`` (a path, or a :class:`Log` from :func:`read_log`) as ``cdpr estimate``
    does. ``robot``: a robot file or a :class:`Robot` (default: the paper's prototype); ``filter``: one of
    :data:`FILTERS`; ``sensors``: the observed motors, from 1 (default: all); ``options``: any other
    :class:`~cdpr_cli.jobs.estimate_config.EstimateConfig` field (``tuning="sensors"``, ``smoother="rts"``,
    ``friction_comp="coulomb"``, ``engine``, ``reference``, …)."""
    unknown = sorted(set(options) - _OPTIONS)
    if unknown:
        raise ConfigError(f"unknown option {unknown[0]!r}", where="cdpr.estimate", hint=", ".join(sorted(_OPTIONS)))
    the_log = log if isinstance(log, Log) else None
    source = str(log.source) if the_log is not None else _path(log, "Log")
    if source is None:
        raise InputError("the log has no source to name it by", where="cdpr.estimate")
    the_robot = robot if isinstance(robot, Robot) else None
    cfg = EstimateConfig(log=source, robot=None if the_robot is not None else _path(robot, "Robot"), filter=filter,
                         sensors=None if sensors is None else tuple(int(i) for i in sensors), **options)
    run = run_collected(cfg, log=the_log, robot=the_robot)
    import pandas as pd

    return Estimate(cfg, run.metrics, pd.DataFrame(run.table), list(run.warnings))
