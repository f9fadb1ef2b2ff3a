"""`cdpr inspect`: what a log holds, before anything is estimated from it.

``run(config) -> InspectResult``: the format and how it was recognised, the channels (MCAP, ROS 2) or
columns (CSV, with the cdpr column each is read as), motors, effort kind, samples, duration, rate,
the time axis as logged (duplicates, steps backwards) and after the repair the other commands apply
(nominal period, Δt range, jitter, gaps), missing values per motor, truth, robot name, metadata keys.
The log is read with the same reader options and checks as `estimate` and `fk-band`, so a file that
inspects cleanly reads the same way there, and one that fails gives the same one-line error.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from cdpr_cli.config import load_robot
from cdpr_cli.core.checks.timeline import typical_peak_speed
from cdpr_cli.ingest import ReadOptions, describe_log, detected_by, read_log
from cdpr_cli.ingest.timeline import DEFAULT_GAP_FACTOR, MAX_CABLE_SPEED, regularise
from cdpr_cli.jobs.checks import suspicions
from cdpr_cli.jobs.estimate import rigid_robot

MAX_LISTED_GAPS = 20  # the longest ones; the count is always complete


@dataclass(frozen=True)
class InspectConfig:
    """What `cdpr inspect` was asked to look at."""

    log: str
    read_options: ReadOptions = ReadOptions()
    robot: str | None = None  # optional: motor names for a bag's joint order, cable speeds
    strict: bool = False
    gap_factor: float = DEFAULT_GAP_FACTOR


@dataclass(frozen=True)
class InspectResult:
    """Everything `cdpr inspect` reports; :meth:`to_dict` is the ``--json`` document."""

    path: str
    format: str
    detected_by: str  # content | extension | --columns
    container: dict
    n_motors: int
    motor_names: tuple[str, ...]
    effort_kind: str
    effort_source: str  # "log" (its columns, schema or metadata say), "--effort", or "default" (assumed)
    n_samples: int  # as logged (file order, repeats included)
    n_used: int  # after sorting and dropping repeated times
    t_start: float | None
    t_end: float | None
    t0_ns: int
    duration: float
    rate_hz: float | None
    dt_nominal: float | None
    dt_min: float | None
    dt_max: float | None
    jitter_rms: float | None
    jitter_max: float | None
    n_duplicates: int
    n_backwards: int
    gap_factor: float
    n_gaps: int
    gaps: tuple[dict, ...]  # the longest MAX_LISTED_GAPS, longest first
    nan_angles: tuple[int, ...]  # per motor
    nan_efforts: tuple[int, ...]
    has_truth: bool
    robot_name: str
    metadata_keys: tuple[str, ...]
    robot: str | None = None  # the robot file's robot, when --robot was given
    cable_speed_p99: tuple[float, ...] | None = None  # m/s per cable, with --robot
    suspicions: tuple[str, ...] = field(default_factory=tuple)  # wiring checks (jobs/checks.py), with --robot
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def longest_gap(self) -> dict | None:
        return self.gaps[0] if self.gaps else None

    def to_dict(self) -> dict:
        """Strict-JSON values (NaN → None, tuples → lists)."""
        return _clean(asdict(self))


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return _clean(float(obj))
    return obj


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def effort_source(fmt: str, options: ReadOptions) -> str:
    """Who says what the effort is: ``--effort``; ``default`` for a ROS 2 JointState log without it (its
    ``effort`` field may hold torques or currents: the reader assumes torques); else the ``log`` itself
    (CSV ``torque_i``/``current_i`` columns, the fields of cdpr's MCAP messages)."""
    if options.effort is not None:
        return "--effort"
    return "default" if fmt == "ros2" else "log"


def run(cfg: InspectConfig) -> InspectResult:
    """Read ``cfg.log`` like the other commands do and describe it."""
    rigid = rigid_robot(cfg.robot) if cfg.robot is not None else None  # a rigid platform: its winches' checks
    robot = rigid.cables if rigid is not None else load_robot(cfg.robot) if cfg.robot is not None else None
    options = cfg.read_options if robot is None else replace(cfg.read_options, robot_joints=robot.motor_names)
    fmt, how = detected_by(cfg.log, options)
    log = read_log(cfg.log, fmt=fmt, options=options)
    info = describe_log(cfg.log, fmt, options)
    reg = regularise(log, strict=cfg.strict, gap_factor=cfg.gap_factor, warn_gaps=True, emit=False)
    ax = reg.axis
    longest = sorted(ax.gaps, key=lambda g: -g.duration)[:MAX_LISTED_GAPS]
    speeds = None
    found: tuple[str, ...] = ()
    msgs = list(reg.warnings)
    if robot is not None:
        if robot.n != log.n_motors:
            msgs.append(f"{log.source}: log has {log.n_motors} motors but robot {robot.name!r} has {robot.n} cables")
        else:
            theta = (reg.log.theta - robot.angle_offset) / robot.angle_sign
            speeds = tuple(float(v) for v in typical_peak_speed(reg.log.t, theta * robot.winch_radius))
            found = tuple(suspicions(reg.log, robot if rigid is None else rigid, theta))
            if any(v > MAX_CABLE_SPEED for v in speeds if math.isfinite(v)):
                msgs.append(f"{log.source}: a cable moves faster than {MAX_CABLE_SPEED:g} m/s (99th percentile): "
                            "are the angles in degrees or counts? (--angle-unit)")
    t = reg.log.t
    return InspectResult(
        path=str(cfg.log), format=fmt, detected_by=how, container=info, n_motors=log.n_motors,
        motor_names=tuple(log.motor_names), effort_kind=log.effort_kind,
        effort_source=effort_source(fmt, cfg.read_options), n_samples=log.n_samples,
        n_used=reg.log.n_samples, t_start=float(t[0]) if t.size else None, t_end=float(t[-1]) if t.size else None,
        t0_ns=log.t0_ns, duration=float(ax.duration), rate_hz=_num(ax.rate_hz), dt_nominal=_num(ax.dt_nominal),
        dt_min=_num(ax.dt_min), dt_max=_num(ax.dt_max), jitter_rms=_num(ax.jitter_rms),
        jitter_max=_num(ax.jitter_max), n_duplicates=reg.order.n_duplicates, n_backwards=reg.order.n_backwards,
        gap_factor=cfg.gap_factor, n_gaps=ax.n_gaps,
        gaps=tuple({"t_start": g.t_start, "t_end": g.t_end, "duration": g.duration, "periods": g.periods}
                   for g in longest),
        nan_angles=tuple(int(v) for v in np.count_nonzero(~np.isfinite(log.theta), axis=0)),
        nan_efforts=tuple(int(v) for v in np.count_nonzero(~np.isfinite(log.effort), axis=0)),
        has_truth=log.has_truth, robot_name=log.robot_name, metadata_keys=tuple(sorted(log.metadata)),
        robot=None if robot is None else robot.name, cable_speed_p99=speeds, warnings=tuple(msgs), suspicions=found,
    )
