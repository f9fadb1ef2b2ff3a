"""What a job does with a real log's time axis before using it, and the checks that need the robot.

:func:`regularise` sorts samples that went backwards (a warning, or an InputError with ``strict``),
drops samples whose time repeats an earlier one (a warning; the first one is kept) and describes the
result (:class:`~cdpr_cli.core.checks.timeline.TimeAxis`: nominal period, jitter, gaps longer than
``gap_factor`` periods). :func:`check_cable_speeds` refuses angles whose cable speed is implausible —
degrees or encoder counts read as radians — before a filter or FK turns them into nonsense.
The arithmetic is in :mod:`cdpr_cli.core.checks.timeline`; here are the policy and the messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cdpr_cli.core.checks.timeline import DEFAULT_GAP_FACTOR, Order, TimeAxis, analyse, order, typical_peak_speed
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError, InputError, warn
from cdpr_cli.log import Log

MAX_CABLE_SPEED = 15.0  # m/s: beyond the fastest CDPRs built; degrees-as-radians give ~57x the real speed
_DEG = 180.0 / math.pi


@dataclass(frozen=True, eq=False)
class Regularised:
    """A log with a strictly increasing time axis, what was done to get it, and its statistics."""

    log: Log
    order: Order  # applied to the log as read (file order); its keep is empty when nothing was reordered
    axis: TimeAxis
    warnings: tuple[str, ...]


def _at(log: Log, k: int) -> str:
    return f"sample {k + 1} (t={log.t[k]:.6g} s)"


MAX_STEP_S = 10.0  # a nominal sample period longer than this (s) is no robot log's: a time unit read as seconds
EPOCH_FROM_S = 1e11  # a time this far past 0 in "seconds" (3000 years) is a time since 1970 in a finer unit
_FINER_UNITS = (("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9))


def check_time_unit(log: Log, axis: TimeAxis) -> None:
    """Refuse times that are plainly not seconds (a nominal period above :data:`MAX_STEP_S`, or times since 1970
    in ms, µs or ns: beyond :data:`EPOCH_FROM_S`), naming ``--time-unit`` and the unit the numbers fit: a CSV's
    epoch ns read as seconds made the filter report an unobservable state, then dt = 1e9 ms."""
    if log.n_samples < 2:
        return
    step, start = float(axis.dt_nominal), float(np.max(np.abs(log.t[[0, -1]])))
    epoch = start > EPOCH_FROM_S
    if not (epoch or step > MAX_STEP_S):
        return
    fits = [(u, k) for u, k in _FINER_UNITS if (1e8 <= start * k <= 1e10 if epoch else 1e-5 <= step * k <= 0.1)]
    what = f"times of up to {start:.4g} s" if epoch else f"a sample period of {step:.4g} s"
    if fits:
        unit, k = fits[0]
        unit = f"epoch_{unit}" if epoch else unit
        what += (f" are no robot log's in seconds: they fit {unit} (" +
                 (f"{start * k:.4g} s since 1970)" if epoch else f"a period of {step * k:.4g} s)"))
    else:
        what += " is no robot log's in seconds"
    raise InputError(what, path=log.source or "log", where="its time column",
                     hint=f"a CSV's time unit is --time-unit {unit if fits else 'UNIT'} (s, ms, us, ns, epoch_s, "
                          "epoch_ms, epoch_us, epoch_ns)")


def check_gap_factor(gap_factor: float) -> None:
    if not (math.isfinite(gap_factor) and gap_factor > 1.0):
        raise ConfigError(f"must be a number above 1 (periods), got {gap_factor:g}", where="--gap-factor")


def regularise(log: Log, *, strict: bool = False, gap_factor: float = DEFAULT_GAP_FACTOR,
               warn_gaps: bool = False, emit: bool = True) -> Regularised:
    """Sort by time and drop repeated times (each with one warning), then analyse the time axis.

    ``strict`` makes samples out of time order an InputError instead. ``warn_gaps`` adds one warning
    for the gaps (for the filter, which predicts through them without corrections). ``emit=False``
    only collects the messages (``cdpr inspect`` prints them itself).
    """
    check_gap_factor(gap_factor)
    src = log.source or "log"
    od = order(log.t)
    msgs: list[str] = []
    if od.n_backwards:
        k = od.first_backwards
        if strict:
            raise InputError(f"sample time goes backwards ({log.t[k]:.9g} s after {log.t[k - 1]:.9g} s)",
                             path=src, where=f"sample {k + 1}", hint="without --strict the samples are sorted by time")
        msgs.append(f"{src}: {od.n_backwards} time step(s) go backwards, first at {_at(log, k)}; "
                    "samples sorted by time")
    if od.n_duplicates:
        msgs.append(f"{src}: {od.n_duplicates} sample(s) repeat an earlier time and were dropped, first at "
                    f"{_at(log, od.first_duplicate)}")
    out = log if od.is_identity else log.slice(od.keep)
    axis = analyse(out.t, gap_factor)
    check_time_unit(out, axis)
    if warn_gaps and axis.gaps:
        longest = max(axis.gaps, key=lambda g: g.periods)
        first = axis.gaps[0]
        msgs.append(f"{src}: {axis.n_gaps} gap(s) longer than {gap_factor:g} nominal periods "
                    f"({axis.dt_nominal * 1e3:.4g} ms), first at t={first.t_start:.6g} s, longest "
                    f"{longest.duration:.4g} s at t={longest.t_start:.6g} s; predicted through without corrections")
    if emit:
        for m in msgs:
            warn(m)
    if od.is_identity:  # (keep is then every index: 29 MB for an hour at 1 kHz, held for nothing)
        od = replace(od, keep=np.empty(0, dtype=od.keep.dtype))
    return Regularised(out, od, axis, tuple(msgs))


def check_cable_speeds(log: Log, robot: Robot, theta: np.ndarray, limit: float = MAX_CABLE_SPEED) -> np.ndarray:
    """Refuse a log whose cables move faster than ``limit`` (99th percentile of |r_i Δθ_i/Δt|).

    ``theta`` are the calibrated angles (rad) in cable order, ``log.t`` strictly increasing. Returns the
    per-cable speeds (m/s). The hint tells degrees from other unit mistakes by the factor 180/π.
    """
    if not (math.isfinite(limit) and limit > 0):
        raise ConfigError(f"must be a positive speed in m/s, got {limit:g}", where="cable speed limit")
    if log.n_samples < 2:
        return np.full(robot.n, np.nan)
    r = robot.winch_radius
    # l = l0 + r θ: the speed needs no l0; one cable at a time (no (N, n) temporaries on an hour-long log)
    speeds = np.array([typical_peak_speed(log.t, theta[:, i: i + 1] * r[i])[0] for i in range(robot.n)])
    bad = np.flatnonzero(speeds > limit)
    if bad.size:
        i = int(bad[np.argmax(speeds[bad])])
        step = np.abs(np.diff(theta[:, i] * r[i])) / np.diff(log.t)
        k = int(np.argmax(np.nan_to_num(step, nan=0.0) > limit)) + 1
        hint = ("the angles look like degrees: read them with --angle-unit deg" if speeds[i] / _DEG <= limit else
                "check the angle unit (--angle-unit deg, or counts with --counts-per-rev) and winch_radius")
        raise InputError(f"cable {i + 1} ({log.motor_names[i]}) moves at {speeds[i]:.4g} m/s (99th percentile of "
                         f"r·|Δθ/Δt|), more than a cable-driven robot can ({limit:g} m/s)", path=log.source or "log",
                         where=_at(log, k), hint=hint)
    return speeds
