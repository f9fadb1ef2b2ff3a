"""How to read a log that is not in cdpr's own layout: the options the readers take besides the path.

One frozen :class:`ReadOptions` travels from the command line (``--topic``, ``--joints``, ``--effort``,
``--columns``, ``--angle-unit``, ``--counts-per-rev``, ``--time-unit``) through the jobs to
:func:`cdpr_cli.ingest.read_log`, which hands it to the reader of the detected format. A reader states
which options it understands (:data:`ROS2_OPTIONS`, :data:`CSV_OPTIONS`); giving an option that the
log's format does not use is a :class:`~cdpr_cli.errors.ConfigError`, not silently ignored.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields

from cdpr_cli.errors import ConfigError
from cdpr_cli.limits import MIN_MEMORY

ANGLE_UNITS = ("rad", "deg", "counts")
MAX_COUNTS_PER_REV = float(1 << 32)  # a 32-bit count per turn; more is a slip (1e300 turns every angle into 0)
# time unit -> (seconds per tick, absolute since the Unix epoch?)
TIME_UNITS: dict[str, tuple[float, bool]] = {
    "s": (1.0, False), "ms": (1e-3, False), "us": (1e-6, False), "ns": (1e-9, False),
    "epoch": (1.0, True), "epoch_s": (1.0, True), "epoch_ms": (1e-3, True), "epoch_us": (1e-6, True),
    "epoch_ns": (1e-9, True),
}
_TIME_ALIASES = {"µs": "us", "μs": "us", "sec": "s", "epoch_µs": "epoch_us", "epoch_μs": "epoch_us"}
EFFORT_KINDS = ("torque", "current")
_CANONICAL = re.compile(r"t|(theta|current|torque|true_theta|true_omega|true_tension)_[1-9][0-9]*"
                        r"|true_(x|y|z|vx|vy|vz)")
_OPTION_FLAGS = {"topic": "--topic", "joints": "--joints", "effort": "--effort", "columns": "--columns",
                 "angle_unit": "--angle-unit", "counts_per_rev": "--counts-per-rev", "time_unit": "--time-unit",
                 "max_memory": "--max-memory"}


@dataclass(frozen=True)
class ReadOptions:
    """Reader settings; ``None`` everywhere (the default) reads every format the way it describes itself.

    * ``topic`` — ROS 2: the ``sensor_msgs/msg/JointState`` topic (default: the only one in the bag);
    * ``joints`` — ROS 2: joint names in cable order (default ``robot_joints`` when the message has
      them all; else the order of the message, which is refused when ``robot_joints`` is set);
    * ``robot_joints`` — the robot file's cable names, set by the jobs: the log's motors are matched to them
      by name (:func:`cdpr_cli.ingest.names.match_names`; names that do not correspond are refused);
    * ``effort`` — ROS 2: what ``JointState.effort`` carries, ``torque`` (N m, default) or ``current`` (A);
    * ``columns`` — CSV: ``(canonical, file column)`` pairs, e.g. ``(("t", "time_s"), ("theta_1", "enc1"))``;
    * ``angle_unit`` — CSV: ``rad`` (default), ``deg`` or ``counts`` (with ``counts_per_rev``, one value
      or one per motor);
    * ``time_unit`` — CSV: one of :data:`TIME_UNITS` (``epoch*`` = absolute time since 1970);
    * ``max_memory`` — every format: the most bytes a reader may decompress or hold for the log
      (``--max-memory``); None: :func:`cdpr_cli.limits.max_memory`'s default. Not a format option
      (never refused as one that the format does not use).
    """

    topic: str | None = None
    joints: tuple[str, ...] | None = None
    effort: str | None = None
    columns: tuple[tuple[str, str], ...] | None = None
    angle_unit: str | None = None
    counts_per_rev: tuple[float, ...] | None = None
    time_unit: str | None = None
    robot_joints: tuple[str, ...] | None = None
    max_memory: int | None = None

    def __post_init__(self) -> None:
        if self.max_memory is not None and not (isinstance(self.max_memory, int) and self.max_memory >= MIN_MEMORY):
            raise ConfigError(f"must be at least 1M, got {self.max_memory!r} bytes", where="--max-memory")
        if self.effort is not None and self.effort not in EFFORT_KINDS:
            raise ConfigError(f"unknown effort kind {self.effort!r}", where="--effort", hint="torque or current")
        if self.angle_unit is not None and self.angle_unit not in ANGLE_UNITS:
            raise ConfigError(f"unknown angle unit {self.angle_unit!r}", where="--angle-unit",
                              hint=", ".join(ANGLE_UNITS))
        if self.time_unit is not None:
            unit = _TIME_ALIASES.get(self.time_unit, self.time_unit)
            if unit not in TIME_UNITS:
                raise ConfigError(f"unknown time unit {self.time_unit!r}", where="--time-unit",
                                  hint=", ".join(TIME_UNITS))
            object.__setattr__(self, "time_unit", unit)
        if self.angle_unit == "counts" and not self.counts_per_rev:
            raise ConfigError("angle unit 'counts' needs the encoder resolution", where="--angle-unit",
                              hint="add --counts-per-rev N (counts per motor revolution)")
        if self.counts_per_rev is not None:
            if self.angle_unit != "counts":
                raise ConfigError("only applies with --angle-unit counts", where="--counts-per-rev")
            if bad := [c for c in self.counts_per_rev if not (math.isfinite(c) and 1 <= c <= MAX_COUNTS_PER_REV)]:
                raise ConfigError(f"must be numbers from 1 to {MAX_COUNTS_PER_REV:g} (counts per motor revolution), "
                                  f"got {bad[0]:g}", where="--counts-per-rev")
        if self.joints is not None:
            if not self.joints or len(set(self.joints)) != len(self.joints):
                raise ConfigError(f"needs distinct joint names, got {list(self.joints)}", where="--joints")
        if self.columns is not None:
            keys = [k for k, _ in self.columns]
            if dup := sorted({k for k in keys if keys.count(k) > 1}):
                raise ConfigError(f"{dup[0]} is mapped twice", where="--columns")
            for key, col in self.columns:
                if not _CANONICAL.fullmatch(key):
                    raise ConfigError(f"{key!r} is not a cdpr column", where="--columns",
                                      hint="map t, theta_i, current_i or torque_i (i from 1), true_*")
                if not col:
                    raise ConfigError(f"no file column given for {key}", where="--columns")

    def given(self) -> list[str]:
        """Names of the options set by the user (``robot_joints`` is a default, not a user option)."""
        return [f.name for f in fields(self) if f.name not in _NOT_FORMAT_OPTIONS and getattr(self, f.name) is not None]

    @staticmethod
    def flag(name: str) -> str:
        """The command-line spelling of option ``name``."""
        return _OPTION_FLAGS.get(name, name)


ROS2_OPTIONS = frozenset({"topic", "joints", "effort"})
_NOT_FORMAT_OPTIONS = frozenset({"robot_joints", "max_memory"})  # defaults and budgets: for every format
CSV_OPTIONS = frozenset({"columns", "angle_unit", "counts_per_rev", "time_unit"})


def parse_columns(text: str) -> tuple[tuple[str, str], ...]:
    """``"t=time_s,theta_1=enc1"`` → ``(("t", "time_s"), ("theta_1", "enc1"))``."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        key, eq, col = part.partition("=")
        if not eq:
            raise ConfigError(f"{part!r} is not NAME=COLUMN", where="--columns",
                              hint="e.g. --columns t=time_s,theta_1=enc1,current_1=i1")
        out.append((key.strip(), col.strip()))
    if not out:
        raise ConfigError("empty column mapping", where="--columns")
    return tuple(out)
