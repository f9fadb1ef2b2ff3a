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
    return TimingStats(float(np.median(p)), float(np.median(c)), float(np.median(tot)),
                       float(np.sqrt(np.mean(tot * tot))), float(np.max(tot)))
