"""The ``--reference`` options (a measured trajectory to evaluate against), shared by the commands
that take one; the command receives ``reference`` (a ReferenceConfig or None) and ``export_tum``."""

from __future__ import annotations

import functools
from collections.abc import Callable

from cdpr_cli.cli._options import options
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest.reference import LENGTH_UNITS, ReferenceOptions
from cdpr_cli.jobs.reference_eval import SYNC_MODES, ReferenceConfig
from cdpr_cli.options import Option, fixed

MAX_SECONDS = 1e10  # s, ~317 years: an offset between two clocks, one of them epoch time, is within it
MAX_SPAN = 1e6  # s, ~11 days: a --t-max-diff or --delta longer than any log is a slip

#: ``--reference FILE`` and its clock, frame and metric options (not sweep options: a sweep has no reference)
REFERENCE: tuple[Option, ...] = (
    Option("reference", ("--reference",), "reference",
           "A measured trajectory (laser tracker, motion capture) to evaluate against: CSV t,x,y,z[,vx,vy,vz], TUM "
           "(t x y z qx qy qz qw) or a ROS 2 bag (PointStamped, PoseStamped, TransformStamped; the log's own bag is "
           "fine).", "path", dest="reference_path", metavar="FILE"),
    Option("reference_topic", ("--reference-topic",), "reference",
           "ROS 2 reference: the topic (default: the only point/pose/transform topic).", metavar="TOPIC"),
    Option("reference_columns", ("--reference-columns",), "reference",
           "CSV reference: which file column is t, x, y, z (vx, vy, vz).", metavar="t=COL,x=COL,..."),
    Option("reference_time_unit", ("--reference-time-unit",), "reference",
           "CSV reference: unit of its time column (default s).", metavar="s|ms|us|ns|epoch[_ms|_us|_ns]"),
    Option("reference_length_unit", ("--reference-length-unit",), "reference",
           "CSV/TUM reference: unit of its positions.", "choice", "m", fixed(*LENGTH_UNITS), show_default=True),
    Option("t_offset", ("--t-offset",), "reference",
           "How far the reference's clock runs ahead of the log's (reference stamp − log time).", "float", 0.0,
           metavar="SECONDS", show_default=True, minimum=-MAX_SECONDS, maximum=MAX_SECONDS),
    Option("sync", ("--sync",), "reference",
           "auto: estimate the clock offset (speed cross-correlation, refined to a fraction of a sample); printed "
           "and stored in metrics.json.", "choice", "none", fixed(*SYNC_MODES), show_default=True),
    Option("sync_window", ("--sync-window",), "reference", "--sync auto searches offsets within this of --t-offset.",
           "float", 1.0, metavar="SECONDS", show_default=True, minimum=0, above=True, maximum=MAX_SECONDS),
    Option("align", ("--align",), "reference",
           "Fit the rigid transform from the robot's frame to the reference's (Umeyama SE(3), as evo's --align) "
           "before measuring; stored in metrics.json.", "flag", False),
    Option("correct_scale", ("--correct-scale",), "reference", "With --align: fit a scale too (Sim(3)).", "flag",
           False),
    Option("t_max_diff", ("--t-max-diff",), "reference",
           "A reference sample is evaluated when an estimate sample is this close (evo's --t_max_diff), the "
           "estimate interpolated at its stamp; the others are counted unmatched.", "float", 0.01,
           metavar="SECONDS", show_default=True, minimum=0, above=True, maximum=MAX_SPAN),
    Option("delta", ("--delta",), "reference", "RPE: the time between the pairs of reference samples compared.",
           "float", 1.0, metavar="SECONDS", show_default=True, minimum=0, above=True, maximum=MAX_SPAN),
)
_DEFAULTS = {o.param: o.default for o in REFERENCE[1:]}


def _columns(text: str | None) -> tuple[tuple[str, str], ...] | None:
    if text is None:
        return None
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        key, eq, col = part.partition("=")
        if not eq:
            raise ConfigError(f"{part!r} is not NAME=COLUMN", where="--reference-columns",
                              hint="e.g. --reference-columns t=time,x=X,y=Y,z=Z")
        out.append((key.strip(), col.strip()))
    return tuple(out)


def parse_reference(command: Callable) -> Callable:
    """The values of :data:`REFERENCE` handed to ``command`` as one ``reference`` (a ReferenceConfig, or None
    without ``--reference``; another of these options without it is a ConfigError)."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        given = {k: kwargs.pop(k) for k in list(_DEFAULTS)}
        path = kwargs.pop("reference_path")
        if path is None:
            if used := [k for k, v in given.items() if v != _DEFAULTS[k]]:
                raise ConfigError("only applies with --reference FILE", where="--" + used[0].replace("_", "-"))
            kwargs["reference"] = None
        else:
            opts = ReferenceOptions(topic=given["reference_topic"], columns=_columns(given["reference_columns"]),
                                    time_unit=given["reference_time_unit"],
                                    length_unit=given["reference_length_unit"],
                                    max_memory=getattr(kwargs.get("read_options"), "max_memory", None))
            kwargs["reference"] = ReferenceConfig(
                path=path, options=opts, t_offset=given["t_offset"], sync=given["sync"],
                sync_window=given["sync_window"], align=given["align"], correct_scale=given["correct_scale"],
                t_max_diff=given["t_max_diff"], delta=given["delta"])
        return command(*args, **kwargs)

    return wrapper


def reference_options(command: Callable) -> Callable:
    """Add ``--reference FILE`` and its clock, frame and metric options to a command."""
    return options(*REFERENCE)(parse_reference(command))
