"""Error and consistency metrics of an estimate against a reference (paper Tables 1–3, Fig 8, §4.3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class AxisStats:
    """RMS and maximum absolute error per axis, over the samples where both series are finite."""

    rms: tuple[float, float, float]
    max: tuple[float, float, float]
    n: int

    def to_dict(self) -> dict:
        return {"rms": dict(zip(AXES, self.rms, strict=True)), "max": dict(zip(AXES, self.max, strict=True))}


def error_stats(est: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> AxisStats:
    """RMS and max |est − ref| per column of (N, 3) arrays; ``mask`` selects samples (default: all finite)."""
    e = np.asarray(est, dtype=float) - np.asarray(ref, dtype=float)
    ok = np.all(np.isfinite(e), axis=1)
    if mask is not None:
        ok &= mask
    e = e[ok]
    if e.shape[0] == 0:
        nan3 = (float("nan"),) * 3
        return AxisStats(nan3, nan3, 0)
    rms = np.sqrt(np.mean(e * e, axis=0))
    mx = np.max(np.abs(e), axis=0)
    return AxisStats(tuple(map(float, rms)), tuple(map(float, mx)), int(e.shape[0]))


def inside_fraction(p: np.ndarray, center: np.ndarray, half_width: np.ndarray) -> tuple[float, float, float]:
    """Fraction of samples per axis with |p − center| ≤ half_width (the ±kσ band of §5.2)."""
    d = np.abs(np.asarray(p) - np.asarray(center))
    ok = np.all(np.isfinite(d), axis=1)
    inside = d[ok] <= np.broadcast_to(half_width, d.shape)[ok]
    return tuple(float(v) for v in inside.mean(axis=0)) if ok.any() else (float("nan"),) * 3


def constraint_violation(phi_values: np.ndarray) -> tuple[float, float]:
    """(max, RMS) over samples of ΦᵀΦ (m⁴), the measure of §4.3; ``phi_values`` is (N, n)."""
    sq = np.einsum("ij,ij->i", phi_values, phi_values)
    return float(np.max(sq)), float(np.sqrt(np.mean(sq * sq)))


@dataclass(frozen=True)
class TimingStats:
    predict_median_s: float
    correct_median_s: float
    step_median_s: float
    step_rms_s: float
    step_max_s: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def timing_stats(predict_s: np.ndarray, correct_s: np.ndarray) -> TimingStats:
    """Per-step CPU-time statistics (paper §4.6 / Fig 8: median, RMS and max of the total)."""
    ok = np.isfinite(predict_s) & np.isfinite(correct_s)
    p, c = predict_s[ok], correct_s[ok]
    tot = p + c
    if tot.size == 0:
        nan = float("nan")
        return TimingStats(nan, nan, nan, nan, nan)
    rms, mx = float(np.sqrt(np.dot(tot, tot) / tot.size)), float(np.max(tot))
    # the medians partition these copies in place (an hour-long log: no fourth and fifth 29 MB array)
    return TimingStats(float(np.median(p, overwrite_input=True)), float(np.median(c, overwrite_input=True)),
                       float(np.median(tot, overwrite_input=True)), rms, mx)


class ErrorAccumulator:
    """:func:`error_stats` over samples that arrive in parts (a streamed hour-long log): the same RMS and
    max, the squares summed part by part (equal to the one-pass value to round-off).

    ``per_column=False`` (error_stats): a sample counts when every column of it is finite;
    ``per_column=True``: each column on its own finite samples (nanmean/nanmax per column).
    """

    def __init__(self, width: int = 3, per_column: bool = False) -> None:
        self.per_column = per_column
        self.ss = np.zeros(width)
        self.mx = np.full(width, -np.inf)
        self.n = np.zeros(width, dtype=np.int64)

    def add(self, est: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> None:
        e = np.asarray(est, dtype=float) - np.asarray(ref, dtype=float)
        if self.per_column:
            ok = np.isfinite(e)
            if mask is not None:
                ok &= mask[:, None]
            e = np.where(ok, e, 0.0)
            self.n += ok.sum(axis=0)
        else:
            ok = np.isfinite(e).all(axis=1)
            if mask is not None:
                ok &= mask
            if not ok.all():  # the usual part has no gap: no copy of it
                e = e[ok]
            self.n += e.shape[0]
        if e.shape[0]:
            self.ss += np.einsum("ij,ij->j", e, e)
            self.mx = np.maximum(self.mx, np.max(np.abs(e), axis=0))

    def rms(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.n > 0, np.sqrt(self.ss / np.maximum(self.n, 1)), np.nan)

    def max(self) -> np.ndarray:
        return np.where(self.n > 0, self.mx, np.nan)

    def stats(self) -> AxisStats:
        """The :class:`AxisStats` of the samples so far (3 columns)."""
        return AxisStats(tuple(map(float, self.rms())), tuple(map(float, self.max())), int(self.n.min()))


class InsideAccumulator:
    """:func:`inside_fraction` over samples that arrive in parts."""

    def __init__(self, half_width: np.ndarray) -> None:
        self.half_width = np.asarray(half_width, dtype=float)
        self.inside = np.zeros(3, dtype=np.int64)
        self.n = 0

    def add(self, p: np.ndarray, center: np.ndarray) -> None:
        d = np.abs(np.asarray(p) - np.asarray(center))
        ok = np.all(np.isfinite(d), axis=1)
        self.inside += np.count_nonzero(d[ok] <= self.half_width, axis=0)
        self.n += int(np.count_nonzero(ok))

    def fractions(self) -> tuple[float, float, float]:
        return tuple(float(v) / self.n for v in self.inside) if self.n else (float("nan"),) * 3


class ConstraintAccumulator:
    """:func:`constraint_violation` (max and RMS of ΦᵀΦ) over samples that arrive in parts."""

    def __init__(self) -> None:
        self.mx = -np.inf
        self.ss = 0.0
        self.n = 0

    def add(self, phi_values: np.ndarray) -> None:
        sq = np.einsum("ij,ij->i", phi_values, phi_values)
        if sq.size:
            self.mx = max(self.mx, float(np.max(sq)))
            self.ss += float(np.dot(sq, sq))
            self.n += sq.size

    def result(self) -> tuple[float, float]:
        return (self.mx, float(np.sqrt(self.ss / self.n))) if self.n else (float("nan"), float("nan"))
