"""Error and consistency metrics of an estimate against a reference (paper Tables 1–3, Fig 8, §4.3)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

AXES = ("x", "y", "z")


def _by_column(a: np.ndarray) -> np.ndarray:
    """``a`` (N, k) as a C-contiguous (k, N) copy: numpy reduces a long contiguous row faster than it
    reduces a tall (N, 3) array along its first axis, so the accumulators below reduce rows of this."""
    return np.ascontiguousarray(np.asarray(a, dtype=float).T)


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
    tot = predict_s[ok]
    tot += correct_s[ok]
    if tot.size == 0:
        nan = float("nan")
        return TimingStats(nan, nan, nan, nan, nan)
    rms, mx = float(np.sqrt(np.dot(tot, tot) / tot.size)), float(np.max(tot))
    # one copy at a time, each median partitioning it in place (an hour-long log: one 29 MB array, not five)
    med_tot = float(np.median(tot, overwrite_input=True))
    del tot
    med_p = float(np.median(predict_s[ok], overwrite_input=True))
    return TimingStats(med_p, float(np.median(correct_s[ok], overwrite_input=True)), med_tot, rms, mx)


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
        e = _by_column(est) - _by_column(ref)  # (width, m)
        if self.per_column:
            ok = np.isfinite(e)
            if mask is not None:
                ok &= mask[None, :]
            e = np.where(ok, e, 0.0)
            self.n += np.count_nonzero(ok, axis=1)
        else:
            ok = np.isfinite(e)
            if not ok.all() or mask is not None:  # the usual part has no gap: no copy of it
                keep = ok.all(axis=0)
                if mask is not None:
                    keep &= mask
                e = e[:, keep]
            self.n += e.shape[1]
        if e.shape[1]:
            self.ss += np.einsum("ij,ij->i", e, e)
            self.mx = np.maximum(self.mx, np.max(np.abs(e), axis=1))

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
        d = np.abs(_by_column(p) - _by_column(center))  # (3, m)
        ok = np.isfinite(d).all(axis=0)
        self.inside += np.count_nonzero((d <= self.half_width[:, None]) & ok, axis=1)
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


# ---- consistency (Bar-Shalom et al., *Estimation with Applications to Tracking*, §5.4) ---------------------
CHI2_BAND = 0.95  # two-sided probability of the χ² bands reported


def chi2_band(dof: np.ndarray | float, prob: float = CHI2_BAND) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided χ²(dof) interval holding ``prob`` of a consistent filter's NIS or NEES samples."""
    from scipy.special import chdtri  # inverse survival function of χ²

    a = 0.5 * (1.0 - prob)
    dof = np.asarray(dof, dtype=float)
    return chdtri(dof, 1.0 - a), chdtri(dof, a)


def nis_consistency(nis: np.ndarray, n_obs: np.ndarray) -> dict:
    """Mean NIS with the 95 % band of the mean of that many χ²(m) samples, and the fraction of samples
    inside their own χ²(m) 95 % band (a consistent filter: the mean inside its band, the fraction ≈ 0.95)."""
    ok = np.isfinite(nis) & (np.asarray(n_obs) > 0)
    if not np.any(ok):
        return {"mean": None, "dof": None, "mean_band": None, "inside_fraction": None}
    v, m = np.asarray(nis, dtype=float)[ok], np.asarray(n_obs)[ok]
    inside = 0
    for k in range(1, int(np.max(m)) + 1):  # per number of angles (a few): no per-sample band arrays, no copies
        lo, hi = chi2_band(float(k))
        inside += int(np.count_nonzero((m == k) & (v >= lo) & (v <= hi)))
    total = float(np.sum(m, dtype=np.float64))
    tot_lo, tot_hi = chi2_band(total)
    return {"mean": float(np.mean(v)), "dof": total / m.size,
            "mean_band": [float(tot_lo / v.size), float(tot_hi / v.size)],
            "inside_fraction": inside / v.size, "probability": CHI2_BAND}


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """eᵀ P⁻¹ e per sample for errors (N, 3) and covariances (N, 3, 3) (NaN where P is singular or e missing).

    P⁻¹ e = adj(P) e / det P, the 3 × 3 inverse by cofactors, evaluated elementwise over the samples
    (cheaper per sample than a batched LAPACK solve of a 3 × 3 system; the two agree to round-off
    times P's condition number).
    """
    err, cov = np.asarray(err, dtype=float), np.asarray(cov, dtype=float)
    if err.shape[1:] != (3,) or cov.shape[1:] != (3, 3):
        raise ValueError(f"nees takes errors (N, 3) and covariances (N, 3, 3), got {err.shape} and {cov.shape}")
    e = _by_column(err)
    p = np.ascontiguousarray(cov.reshape(-1, 9).T).reshape(3, 3, -1)  # p[i, j] is P_ij over the samples
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # a non-finite P: NaN below
        # cofactors C_ij of P; adj(P) = Cᵀ
        c = np.empty_like(p)
        for i in range(3):
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            for j in range(3):
                j1, j2 = (j + 1) % 3, (j + 2) % 3
                c[i, j] = p[i1, j1] * p[i2, j2] - p[i1, j2] * p[i2, j1]
        det = p[0, 0] * c[0, 0] + p[0, 1] * c[0, 1] + p[0, 2] * c[0, 2]
        q = np.zeros_like(det)
        for i in range(3):
            q += e[i] * (c[0, i] * e[0] + c[1, i] * e[1] + c[2, i] * e[2])  # e_i (adj(P) e)_i
        out = q / det
    out[~((det != 0) & np.isfinite(out))] = np.nan
    return out


@lru_cache(maxsize=1)
def _chi2_3() -> tuple[float, float]:
    """The per-sample 95 % band of a 3-dof NEES (computed once: scipy's inverse χ² is not for a per-sample call)."""
    lo, hi = chi2_band(3.0)
    return float(lo), float(hi)


def nanmedian_as_float64(a: np.ndarray) -> float:
    """``np.nanmedian(a.astype(float))`` of a float32 array, bit for bit, without its two float64 copies: float32 →
    float64 is exact and keeps the order, so the middle values are found among the float32 ones (a copy of those not
    NaN, partitioned in place) and only they are widened; an even count's two are averaged in float64 as np.median
    does, (a + b) / 2."""
    v = np.asarray(a, dtype=np.float32)
    v = v[~np.isnan(v)]
    if not v.size:
        return float("nan")
    k = v.size // 2
    if v.size % 2:
        v.partition(k)
        return float(np.float64(v[k]))
    v.partition([k - 1, k])
    return float(np.mean(v[k - 1:k + 1].astype(np.float64)))


class ConsistencyAccumulator:
    """NEES (when covariance blocks are given), per-axis 2σ coverage and σ/RMS of one 3-axis quantity,
    accumulated part by part (σ kept per sample in float32 for the median: 12 bytes a sample)."""

    def __init__(self, n_samples: int) -> None:
        self.sig = np.full((n_samples, 3), np.nan, dtype=np.float32)
        self.err2 = np.zeros(3)
        self.inside = np.zeros(3)
        self.count = np.zeros(3)
        self.nees_sum = 0.0
        self.nees_in = 0
        self.nees_n = 0

    def add(self, start: int, err: np.ndarray, sigma: np.ndarray, cov: np.ndarray | None = None,
            nees_values: np.ndarray | None = None) -> None:
        """Errors (m, 3) of samples ``start …``, their 1σ (m, 3) and, optionally, covariance blocks (m, 3, 3)
        or their NEES already computed (``nees_values``, (m,): :func:`nees` of the same errors and blocks)."""
        e, sg = _by_column(err), _by_column(sigma)  # (3, m)
        ok = np.isfinite(e) & np.isfinite(sg)
        self.sig[start: start + e.shape[1]] = np.where(ok, sg, np.nan).T
        e0 = np.where(ok, e, 0.0)
        self.err2 += np.einsum("ij,ij->i", e0, e0)
        self.inside += np.count_nonzero(ok & (np.abs(e0) <= 2.0 * np.where(ok, sg, 0.0)), axis=1)
        self.count += np.count_nonzero(ok, axis=1)
        if nees_values is None and cov is not None:
            nees_values = nees(err, cov)
        if nees_values is not None:
            v = nees_values[np.isfinite(nees_values)]
            lo, hi = _chi2_3()
            self.nees_sum += float(np.sum(v))
            self.nees_in += int(np.count_nonzero((v >= lo) & (v <= hi)))
            self.nees_n += v.size

    def result(self) -> dict:
        """Coverage of ±2σ per axis, median σ / RMS error per axis and, with covariances, the NEES summary."""
        n = np.maximum(self.count, 1)
        rms = np.sqrt(self.err2 / n)
        med = np.full(3, np.nan)
        for j in range(3):  # a column at a time: an hour-long log's σ are 43 MB as float32, 86 MB as float64
            col = self.sig[:, j]
            if np.any(np.isfinite(col)):
                med[j] = nanmedian_as_float64(col)
        out = {"coverage_2sigma": dict(zip("xyz", map(float, self.inside / n), strict=True)),
               "sigma_over_rms": dict(zip("xyz", map(float, med / np.where(rms > 0, rms, np.nan)), strict=True))}
        if self.nees_n:
            lo, hi = chi2_band(3.0 * self.nees_n)
            out["nees"] = {"mean": self.nees_sum / self.nees_n, "dof": 3,
                           "mean_band": [float(lo / self.nees_n), float(hi / self.nees_n)],
                           "inside_fraction": self.nees_in / self.nees_n, "probability": CHI2_BAND}
        return out


# ---- the σ verdict's factor: how many times the errors' spread exceeds the stated σ ---------------------
def nees_factor(mean: float, dof: float) -> float:
    """k = √(NEES mean / dof): the scale σ must be multiplied by for the mean NEES to equal its dof (an estimate
    whose errors are k times larger than P says has E[NEES] = k² dof; Bar-Shalom et al. §5.4). Also the NIS's."""
    return float(np.sqrt(mean / dof))


def coverage_factor(inside: float, nsigma: float = 2.0) -> float:
    """k = nσ / Φ⁻¹((1 + c) / 2): the scale of σ for which a Gaussian error lies inside ±nσ a fraction c = ``inside``
    of the time (c = 2Φ(n / k) − 1; an honest σ: c = 0.954 for n = 2, k = 1). 0 when every error is inside
    (c = 1: no scale of σ is seen), inf when none is."""
    from scipy.special import ndtri  # Φ⁻¹

    if inside >= 1.0:
        return 0.0
    if inside <= 0.0:
        return float("inf")
    return float(nsigma / ndtri(0.5 * (1.0 + inside)))
