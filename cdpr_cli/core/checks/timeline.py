"""The time axis of a log, checked with pure numpy: order, duplicates, gaps, jitter and cable speeds.

Real logs are sampled by clocks that jitter, by loggers that repeat or reorder samples and by
networks that drop them. These functions only *describe* a time axis (and give the permutation that
repairs it); what to do about it — sort with a warning, refuse with ``--strict`` — is the caller's policy.

Definitions (the same as the filter's, :func:`cdpr_cli.core.estimators.ekf.run_filter`):

* nominal period Δt₀ = median of the steps Δt_k = t_k − t_{k−1} of the strictly increasing axis;
* a **gap** is a step with Δt_k > gap_factor · Δt₀ (the filter predicts through it in sub-steps);
* **jitter** = Δt_k − Δt₀ over the steps that are not gaps (RMS and largest magnitude).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_GAP_FACTOR = 5.0


@dataclass(frozen=True)
class Gap:
    """A step longer than ``gap_factor`` nominal periods: samples ``index − 1`` → ``index`` (0-based)."""

    index: int
    t_start: float
    t_end: float
    periods: float  # (t_end − t_start) / Δt₀

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start


@dataclass(frozen=True)
class Order:
    """How to turn a time axis in file order into a strictly increasing one.

    ``keep`` — indices into the file-order samples, sorted by time (stable), with every sample whose
    time equals an earlier-kept one left out; ``n_backwards`` — steps of the file order with
    t_k < t_{k−1} (``first_backwards`` = the first such k); ``n_duplicates`` — samples dropped because
    their time was already taken (``first_duplicate`` = the file index of the first one).
    """

    keep: np.ndarray
    n_backwards: int
    first_backwards: int | None
    n_duplicates: int
    first_duplicate: int | None

    @property
    def is_identity(self) -> bool:
        return self.n_backwards == 0 and self.n_duplicates == 0


@dataclass(frozen=True)
class TimeAxis:
    """Statistics of a strictly increasing time axis (s)."""

    n_samples: int
    duration: float
    dt_nominal: float  # NaN with fewer than 2 samples
    dt_min: float
    dt_max: float
    jitter_rms: float  # s, over the non-gap steps
    jitter_max: float  # s, largest |Δt − Δt₀| over the non-gap steps
    gaps: tuple[Gap, ...]
    gap_factor: float

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt_nominal if self.dt_nominal > 0 else float("nan")

    @property
    def n_gaps(self) -> int:
        return len(self.gaps)


def order(t: np.ndarray) -> Order:
    """The stable sort of ``t`` without repeated times (the first sample of each time, in file order, is kept)."""
    t = np.asarray(t, dtype=float)
    steps = np.diff(t)
    if np.all(steps > 0):  # the usual log: already in order, nothing repeated (no sort of millions of times)
        return Order(keep=np.arange(t.shape[0]), n_backwards=0, first_backwards=None, n_duplicates=0,
                     first_duplicate=None)
    back = np.flatnonzero(steps < 0) + 1
    idx = np.argsort(t, kind="stable")
    ts = t[idx]
    repeat = np.zeros(t.shape[0], dtype=bool)
    repeat[1:] = ts[1:] == ts[:-1]
    dropped = idx[repeat]
    return Order(
        keep=idx[~repeat], n_backwards=int(back.size), first_backwards=int(back[0]) if back.size else None,
        n_duplicates=int(dropped.size), first_duplicate=int(dropped.min()) if dropped.size else None,
    )


def gap_mask(t: np.ndarray, gap_factor: float = DEFAULT_GAP_FACTOR) -> np.ndarray:
    """(N−1,) True for the steps Δt_k > gap_factor · median(Δt) of a strictly increasing ``t``."""
    steps = np.diff(np.asarray(t, dtype=float))
    if steps.size == 0:
        return np.zeros(0, dtype=bool)
    return steps > gap_factor * float(np.median(steps))


def analyse(t: np.ndarray, gap_factor: float = DEFAULT_GAP_FACTOR) -> TimeAxis:
    """Nominal period, jitter and gaps of a strictly increasing time axis ``t`` (s)."""
    t = np.asarray(t, dtype=float)
    N = int(t.shape[0])
    if N < 2:
        nan = float("nan")
        return TimeAxis(N, 0.0, nan, nan, nan, nan, nan, (), gap_factor)
    steps = np.diff(t)
    dt0 = float(np.median(steps))
    is_gap = gap_mask(t, gap_factor)
    gaps = tuple(Gap(index=int(k) + 1, t_start=float(t[k]), t_end=float(t[k + 1]), periods=float(steps[k] / dt0))
                 for k in np.flatnonzero(is_gap))
    dev = steps[~is_gap] - dt0
    return TimeAxis(
        n_samples=N, duration=float(t[-1] - t[0]), dt_nominal=dt0, dt_min=float(steps.min()),
        dt_max=float(steps.max()), jitter_rms=float(np.sqrt(np.mean(dev**2))) if dev.size else 0.0,
        jitter_max=float(np.max(np.abs(dev))) if dev.size else 0.0, gaps=gaps, gap_factor=gap_factor,
    )


def step_speeds(t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(N−1, n) |Δvalue / Δt| between consecutive samples (NaN where either value is missing)."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(values, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.abs(np.diff(v, axis=0)) / np.diff(t)[:, None]


def typical_peak_speed(t: np.ndarray, values: np.ndarray, percentile: float = 99.0) -> np.ndarray:
    """(n,) the ``percentile`` of the per-step speeds of each column (NaN for a column without two values).

    A high percentile instead of the maximum: one jittered step or one encoder glitch does not make a
    log implausible, a whole motion that is 57 times too fast (degrees read as radians) does.
    """
    sp = step_speeds(t, values)
    out = np.full(sp.shape[1], np.nan)
    for j in range(sp.shape[1]):
        col = sp[:, j]
        col = col[np.isfinite(col)]
        if col.size:
            out[j] = float(np.percentile(col, percentile))
    return out
