"""The estimate options, declared once: flag, choices, default, help and kind of every option that builds
an :class:`~cdpr_cli.jobs.estimate.EstimateConfig`, and of the execution options `cdpr estimate`,
`cdpr tune` and `cdpr sweep` share.

Three things are made from :data:`ESTIMATE` and :data:`SHARED`: the click options of those commands
(:mod:`cdpr_cli.cli._options`, which groups them in ``--help`` under :data:`GROUPS`), the option table of a
sweep spec (:data:`cdpr_cli.jobs.sweep.OPTIONS`, the spec key being :attr:`Option.key`), and the choices the
metrics schema lists (a test pins ``schemas/metrics.schema.json``'s enums to :func:`choices`). Adding an
estimate option is one :class:`Option` here and one EstimateConfig field.

This module knows no click (nothing below the CLI does) and imports no job: the sweep job and the CLI both
read it. A value's meaning is checked where it is used (the jobs, :class:`~cdpr_cli.ingest.ReadOptions`);
the choices here are what the command line and a sweep spec accept.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Literal, get_args

from cdpr_cli.core.checks.timeline import DEFAULT_GAP_FACTOR
from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators.ekf import FrictionComp
from cdpr_cli.ingest.options import EFFORT_KINDS

#: alpha, xi, omega, chi, phi: no sample period is stable beyond (chi dt < 2); the tunings' alpha is 1e7
MAX_GAIN = 1e12

#: the ``--help`` headings, in the order they are shown: key -> (title, what the group holds)
GROUPS: dict[str, tuple[str, str]] = {
    "input": ("Input mapping", "how the log is read and checked"),
    "model": ("Model", "the robot and the filter's model of it"),
    "filter": ("Filter", "the estimator and its tuning"),
    "fit": ("Fit", "what the tuning fit varies"),
    "reference": ("Reference", "what the estimate is measured against"),
    "outputs": ("Outputs", "what is written and printed"),
    "execution": ("Execution", "the filter loop and the worker processes"),
}

#: how a value is read; each kind has one click form (cli/_options.py) and one sweep converter (jobs/sweep.py)
Kind = Literal["choice", "text", "float", "int", "flag", "file", "dir", "path", "motors", "xyz", "tuning",
               "names", "columns", "counts", "size"]


def filter_choices() -> tuple[str, ...]:
    """The ``--filter`` names, as the command line, a sweep spec and the metrics schema list them."""
    return tuple(estimators.FILTERS)


def smoother_choices() -> tuple[str, ...]:
    """The ``--smoother`` names, as the command line, a sweep spec and the metrics schema list them."""
    return tuple(estimators.SMOOTHERS)


def engine_choices() -> tuple[str, ...]:
    """The ``--engine`` names: ``auto`` and the filter loops it picks from."""
    return estimators.ENGINES


@dataclass(frozen=True)
class Option:
    """One option: its command-line flags, its value and where it goes.

    ``key`` is the option's name in a sweep spec and in :data:`ESTIMATE`; ``dest`` the parameter the
    command function receives (default: the key); ``target`` the EstimateConfig field it sets
    (``read.<field>`` for a :class:`~cdpr_cli.ingest.ReadOptions` field; None: not an estimate option).
    A ``negated`` flag (``--no-checks``) sets its target to False. ``choices`` of a ``text`` option are
    checked by a sweep spec only (on the command line the reader checks them, with its own message).
    """

    key: str
    flags: tuple[str, ...]
    group: str
    help: str
    kind: Kind = "text"
    default: Any = None
    choices: Callable[[], tuple[str, ...]] | None = None
    dest: str | None = None
    target: str | None = None
    metavar: str | None = None
    show_default: bool | str = False
    envvar: str | None = None
    required: bool = False
    minimum: float | None = None  # kinds "int" and "float": the smallest value
    maximum: float | None = None  # kinds "int" and "float": the largest value
    above: bool = False  # kind "float": the value must be above ``minimum`` (not equal to it)
    negated: bool = False
    sweep: bool = True  # a sweep spec may set it (when it has a target)

    def __post_init__(self) -> None:
        if self.group not in GROUPS:
            raise ValueError(f"option {self.key}: unknown group {self.group!r}")
        if self.kind == "choice" and self.choices is None:
            raise ValueError(f"option {self.key}: a choice needs its choices")

    def out_of_range(self, value: float) -> str | None:
        """What is wrong with ``value`` for this option (not finite, or outside its bounds); None when fine."""
        return out_of_range(value, self.minimum, self.maximum, above=self.above)

    @property
    def param(self) -> str:
        """The name the command function receives the value as."""
        return self.dest or self.key

    @property
    def flag(self) -> str:
        """The long flag, as error messages name the option (``--friction-comp``)."""
        return next(f for f in self.flags if f.startswith("--"))


def out_of_range(value: float, minimum: float | None = None, maximum: float | None = None, *,
                 above: bool = False) -> str | None:
    """Why ``value`` is not a finite number within [``minimum``, ``maximum``] (``above``: over ``minimum``, not
    equal to it), in words naming the allowed range; None when it is. Each numeric option's bounds are what the
    quantity can physically be, generously: past them a value overflows, allocates without bound or is a slip
    (1e300 counts per revolution, a gap factor no log reaches)."""
    if minimum is None and maximum is None:
        allowed = "a finite number"
    elif maximum is None:
        allowed = f"a number {'above' if above else 'of at least'} {minimum:g}"
    elif minimum is None:
        allowed = f"a number of at most {maximum:g}"
    else:
        allowed = f"a number {'above' if above else 'from'} {minimum:g} {'and at most' if above else 'to'} {maximum:g}"
    x = float(value)
    ok = math.isfinite(x) and (minimum is None or (x > minimum if above else x >= minimum)) and (
        maximum is None or x <= maximum)
    return None if ok else f"must be {allowed}, got {value:g}"


def _choice(key: str, group: str, choices: Callable[[], tuple[str, ...]], default: str, help: str,
            **kw: Any) -> Option:
    return Option(key, (f"--{key.replace('_', '-')}",), group, help, "choice", default, choices,
                  target=kw.pop("target", key), show_default=True, **kw)


def fixed(*values: str) -> Callable[[], tuple[str, ...]]:
    """Choices that are these values."""
    return lambda: values


def _number(key: str, group: str, help: str, default: float | None = None, **kw: Any) -> Option:
    return Option(key, (f"--{key.replace('_', '-')}",), group, help, "float", default, target=kw.pop("target", key),
                  show_default=default is not None, **kw)


def _read(key: str, kind: Kind, metavar: str, help: str, **kw: Any) -> Option:
    return Option(key, (f"--{key.replace('_', '-')}",), "input", help, kind, metavar=metavar, target=f"read.{key}",
                  **kw)


#: every option that builds an EstimateConfig, in ``--help`` order within each group
ESTIMATE: tuple[Option, ...] = (
    # the log
    _read("topic", "text", "TOPIC", "ROS 2: the sensor_msgs/msg/JointState topic. Default: the only one in the bag."),
    _read("joints", "names", "J1,J2,...",
          "ROS 2: joint names in cable order. Default: the robot file's cable names (a bag whose joints are not "
          "all among them is refused, never read in the message's order)."),
    _read("effort", "text", "torque|current",
          "ROS 2: what JointState.effort holds, torque (N m, default) or current (A).", choices=fixed(*EFFORT_KINDS)),
    _read("columns", "columns", "t=COL,theta_1=COL,...",
          "CSV: which file column is which cdpr column (t, theta_i, current_i or torque_i, true_*)."),
    _read("angle_unit", "text", "rad|deg|counts",
          "CSV: unit of the angle columns (default rad; counts needs --counts-per-rev)."),
    _read("counts_per_rev", "counts", "N[,N...]",
          "CSV with --angle-unit counts: encoder counts per motor revolution, one or one per motor."),
    _read("time_unit", "text", "s|ms|us|ns|epoch[_ms|_us|_ns]",
          "CSV: unit of the time column (default s; epoch* = absolute time since 1970)."),
    _read("max_memory", "size", "SIZE",
          "Most memory reading the inputs may take (a log's decompressed data; a --columns CSV log or a CSV/TUM "
          "--reference parsed whole, by its bytes and cells), e.g. 2G, 512M. Default: $CDPR_MAX_MEMORY, else 1G; "
          "a file that needs more is refused, not read.", sweep=False),
    Option("strict", ("--strict",), "input",
           "Refuse samples out of time order instead of sorting them (with a warning).", "flag", False,
           target="strict"),
    _number("gap_factor", "input",
            "A step longer than F nominal periods is a gap: predicted through, flagged in the outputs.",
            DEFAULT_GAP_FACTOR, metavar="F", minimum=1, above=True, maximum=1e6),
    Option("checks", ("--no-checks",), "input",
           "Estimate even when the wiring checks suspect the log (a flipped sign, swapped motors, ...).", "flag",
           False, dest="no_checks", target="checks", negated=True),
    # the model
    Option("robot", ("--robot",), "model",
           "Robot description (TOML, schemas/robot.schema.json). Default: the paper's prototype.", "file",
           dest="robot_path", target="robot"),
    _number("mass_scale", "model", "Scale m and J of the filter model (paper §4.5: 1.2).", 1.0, minimum=0.01,
            maximum=100),
    _choice("friction_comp", "model", fixed(*get_args(FrictionComp)), "none",
            "Subtract the robot file's Coulomb friction from the input torque (eq 48)."),
    _number("alpha", "model", "Penalty factor α (default from the tuning).", minimum=0, above=True, maximum=MAX_GAIN),
    _number("xi", "model", "Penalty damping ξ.", minimum=0, maximum=MAX_GAIN),
    _number("omega", "model", "Penalty natural frequency ω (rad/s).", minimum=0, maximum=MAX_GAIN),
    _number("chi", "model", "Baumgarte χ (EKF-UK/UKP).", minimum=0, maximum=MAX_GAIN),
    _number("phi", "model", "Baumgarte φ (EKF-UK/UKP).", minimum=0, maximum=MAX_GAIN),
    # the filter
    _choice("filter", "filter", filter_choices, "ekf-p",
            "Estimator (ekf: extended, ukf: unscented Kalman filter) on a DAE→ODE formulation of the model: "
            "-p penalty, -uk Udwadia–Kalaba, -ukp Udwadia–Kalaba–Phohomsiri.",
            dest="filter_"),
    Option("sensors", ("--sensors",), "filter", "Observed motors, e.g. 1,2,3 or 1,3 (counted from 1). Default: all.",
           "motors", target="sensors"),
    Option("tuning", ("--tuning",), "filter",
           "Tuning preset (sensors: R and Q from this log's sensors; paper; experiment) or TOML file "
           "(schemas/tuning.schema.json).", "tuning", "sensors", target="tuning", show_default=True),
    _choice("smoother", "filter", smoother_choices, "none",
            "rts: Rauch–Tung–Striebel smoothing over the whole log; the outputs keep the filtered estimate and add "
            "the smoothed one (smoothed_* columns)."),
    _choice("jacobian", "filter", fixed("paper", "exact"), "paper",
            "paper: eq 35's approximate A_d; exact: numerical Jacobian of the discrete transition."),
    Option("open_loop", ("--open-loop",), "filter", "Prediction only, no correction (paper Table 3, ΔM rows).",
           "flag", False, target="open_loop"),
    Option("initial", ("--initial",), "filter", "Initial end-effector position x,y,z (m).", "xyz",
           target="initial"),
    # what it is measured against
    Option("band", ("--band",), "reference",
           "band.json from `cdpr fk-band`: report the fraction of the estimate inside FK1234 ± kσ.", "file",
           target="band"),
    _number("fk_cutoff", "reference", "Low-pass cut-off (Hz) of the FK velocity baseline.", 15.0,
            target="fk_cutoff_hz", minimum=0.01, maximum=1e5),
    # how it runs
    _choice("engine", "execution", engine_choices, "auto",
            "Filter loop: compiled (numba, same estimates to 1e-8; the EKFs) or the numpy reference; auto = "
            "compiled when numba is installed, except on a log shorter than building the kernels would take "
            "before they are built for this machine."),
)

#: the execution options of every command that runs estimates (estimate, tune, sweep); --jobs's help is each
#: command's own
SHARED: tuple[Option, ...] = (
    Option("jobs", ("--jobs", "-j"), "execution",
           "How many at once, in worker processes (0 = one per CPU); with --scheduler local, the cluster's workers "
           "(default one per CPU).", "int", minimum=0, show_default="1"),
    Option("scheduler", ("--scheduler",), "execution",
           "Run each task on this Dask cluster (env DASK_SCHEDULER_ADDRESS); 'local' starts a LocalCluster of "
           "--jobs workers. Needs pip install \"cdpr[dask]\".", metavar="tcp://HOST:PORT|local",
           envvar="DASK_SCHEDULER_ADDRESS"),
    Option("quiet", ("--quiet", "-q"), "outputs", "No progress bar and no summary.", "flag", False),
)

OPTIONS: dict[str, Option] = {o.key: o for o in (*ESTIMATE, *SHARED)}
#: the log-reading options (every command that reads a log takes them)
READ: tuple[Option, ...] = tuple(o for o in ESTIMATE if o.group == "input" and o.key != "checks")


def pick(keys: Iterable[str]) -> tuple[Option, ...]:
    """The declared options of ``keys``, in the order they are declared (a command's help shows them so)."""
    wanted = set(keys)
    if unknown := wanted - set(OPTIONS):
        raise KeyError(f"not declared: {sorted(unknown)}")
    return tuple(o for o in OPTIONS.values() if o.key in wanted)


def choices(key: str) -> tuple[str, ...]:
    """The values option ``key`` accepts (a ``choice`` option, or a text option with choices)."""
    opt = OPTIONS[key]
    if opt.choices is None:
        raise ValueError(f"option {key} has no choices")
    return opt.choices()
