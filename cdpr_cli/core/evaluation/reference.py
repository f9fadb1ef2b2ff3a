"""Trajectory evaluation against a measured reference (a laser tracker, motion capture), as evo does it.

The pieces, each one equation or one procedure:

* :func:`associate` — pairs at the reference's stamps: a reference sample is matched when the nearest
  estimate sample is within ``max_diff`` (evo's ``t_max_diff``), the estimate being linearly interpolated
  there — evo's ``SyncMethod.interpolation`` (the nearest sample instead, evo's default, would be up to
  0.5 ms off on a 1 kHz estimate: 0.25 mm at 0.5 m/s);
* :func:`umeyama` — the least-squares Sim(3)/SE(3) transform (Umeyama 1991, eqs 34–43), the same
  equations as ``evo.core.geometry.umeyama_alignment``;
* :func:`ape` / :func:`rpe` — evo's ``translation_part`` APE and RPE, with evo's statistics
  (:class:`Statistic`: rmse, mean, median, std, min, max);
* :func:`estimate_offset` — the clock offset between two trajectories: the peak of the normalised
  cross-correlation of their speed profiles (rotation and translation invariant), refined to a fraction
  of a sample by minimising the aligned position residual over the offset.

Clock convention: ``offset`` is how far the reference's clock runs ahead of the log's; a reference
stamp τ is the log time τ − offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np


class Statistic(Enum):
    """evo's ``StatisticsType`` (the ones cdpr reports), names and definitions as evo/core/metrics.py."""

    rmse = "rmse"
    mean = "mean"
    median = "median"
    std = "std"
    min = "min"
    max = "max"


def statistics(error: np.ndarray) -> dict[str, float]:
    """evo's ``PE.get_all_statistics`` of a 1-D error array: rmse = √mean(e²), std the population one.

    Parameters
    ----------
    error : (N,) per-pair errors (APE or RPE), m; NaN for every statistic when empty.
    """
    e = np.asarray(error, dtype=float)
    if e.size == 0:
        return {s.value: float("nan") for s in Statistic}
    return {"rmse": math.sqrt(float(np.mean(np.power(e, 2)))), "mean": float(np.mean(e)),
            "median": float(np.median(e)), "std": float(np.std(e)), "min": float(np.min(e)),
            "max": float(np.max(e))}


# ------------------------------------------------------------------------------------------ association

@dataclass(frozen=True, eq=False)
class Association:
    """Which reference samples have an estimate, and where to interpolate it.

    ``ref_index`` (M,) indexes the reference; the estimate at pair m is
    ``x[lower[m]] + weight[m] · (x[lower[m] + 1] − x[lower[m]])`` (:meth:`interpolate`, evo's formula).
    """

    ref_index: np.ndarray
    lower: np.ndarray
    weight: np.ndarray
    n_reference: int  # reference samples given
    n_outside: int  # unmatched: outside the estimate's time span
    n_gap: int  # unmatched: inside it, but no estimate sample within max_diff

    @property
    def n_matched(self) -> int:
        return int(self.ref_index.shape[0])

    @property
    def n_unmatched(self) -> int:
        return self.n_reference - self.n_matched

    def interpolate(self, x: np.ndarray) -> np.ndarray:
        """The estimate series ``x`` (N, ...) at the matched reference stamps."""
        w = self.weight.reshape(-1, *(1,) * (np.ndim(x) - 1))
        lo = x[self.lower]
        return lo + w * (x[self.lower + 1] - lo)


def associate(t_est: np.ndarray, t_ref: np.ndarray, max_diff: float = 0.01) -> Association:
    """Match each reference stamp τ (already on the estimate's clock) to the estimate around it, as evo's
    ``associate_trajectories(..., sync_method=SyncMethod.interpolation)`` does when the reference is the
    sparser trajectory: τ is matched when the nearest estimate stamp is within ``max_diff`` (evo's
    ``t_max_diff``), and the estimate is linearly interpolated at τ (clamped to the first/last sample).

    Parameters
    ----------
    t_est : (N,) strictly increasing estimate times, s (N ≥ 2).
    t_ref : (M,) reference times on the same clock, s (NaN = unusable).
    max_diff : the largest distance, s, from τ to its nearest estimate stamp.
    """
    t_est = np.asarray(t_est, dtype=float)
    t_ref = np.asarray(t_ref, dtype=float)
    if not (max_diff >= 0 and math.isfinite(max_diff)):
        raise ValueError(f"max_diff must be finite and non-negative, got {max_diff}")
    N = t_est.shape[0]
    if N < 2:
        raise ValueError("the estimate needs at least two samples to interpolate")
    finite = np.isfinite(t_ref)
    tau = np.where(finite, t_ref, t_est[0])
    idx = np.clip(np.searchsorted(t_est, tau, side="left"), 1, N - 1)  # evo's interpolate()
    t_prev, t_next = t_est[idx - 1], t_est[idx]
    nearest = np.minimum(np.abs(tau - t_prev), np.abs(t_next - tau))
    ok = finite & (nearest <= max_diff)
    dt = t_next - t_prev
    frac = np.clip((tau - t_prev) / np.where(dt > 0.0, dt, 1.0), 0.0, 1.0)
    inside = finite & (t_ref >= t_est[0]) & (t_ref <= t_est[-1])
    sel = np.flatnonzero(ok)
    return Association(ref_index=sel, lower=idx[sel] - 1, weight=frac[sel], n_reference=int(t_ref.shape[0]),
                       n_outside=int(np.count_nonzero(~ok & ~inside)), n_gap=int(np.count_nonzero(~ok & inside)))


# ----------------------------------------------------------------------------------------------- Umeyama

@dataclass(frozen=True)
class Transform:
    """y ≈ scale · R x + t, the alignment of the estimate (x) onto the reference (y)."""

    rotation: tuple[tuple[float, float, float], ...]
    translation: tuple[float, float, float]
    scale: float

    @property
    def R(self) -> np.ndarray:
        return np.array(self.rotation)

    @property
    def t(self) -> np.ndarray:
        return np.array(self.translation)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``scale · R x + t`` of (N, 3) points (evo's ``transform(sim3)`` on positions)."""
        return self.scale * (np.asarray(x) @ self.R.T) + self.t

    def rotate(self, v: np.ndarray) -> np.ndarray:
        """``scale · R v`` of (N, 3) vectors (velocities: no translation)."""
        return self.scale * (np.asarray(v) @ self.R.T)

    @property
    def angle_deg(self) -> float:
        """The rotation angle, degrees: arccos((tr R − 1)/2)."""
        return math.degrees(math.acos(min(1.0, max(-1.0, (float(np.trace(self.R)) - 1.0) / 2.0))))

    def to_dict(self) -> dict:
        return {"rotation": [list(r) for r in self.rotation], "translation": list(self.translation),
                "scale": self.scale, "rotation_angle_deg": self.angle_deg}

    @staticmethod
    def identity() -> Transform:
        return Transform(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), (0.0, 0.0, 0.0), 1.0)


class DegenerateAlignment(ValueError):
    """The points do not determine a rotation (fewer than 3, or all on one line)."""


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> Transform:
    """Least-squares ``y ≈ c R x + t`` (Umeyama 1991; evo's ``umeyama_alignment`` on (N, 3) rows).

    Parameters
    ----------
    x, y : (N, 3) corresponding points (estimate, reference).
    with_scale : also fit the scale c (Sim(3)); else c = 1 (SE(3)).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 2:
        raise ValueError(f"point sets must have the same (N, m) shape, got {x.shape} and {y.shape}")
    n, m = x.shape
    if n < m:
        raise DegenerateAlignment(f"{n} point pairs cannot fix a rotation in {m} dimensions")
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)  # eqs 34, 35
    xc, yc = x - mean_x, y - mean_y
    sigma_x = float(np.linalg.norm(xc) ** 2) / n  # eq 36
    cov_xy = (yc.T @ xc) / n  # eq 38
    u, d, v = np.linalg.svd(cov_xy)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise DegenerateAlignment("the points lie on a line (degenerate covariance rank)")
    s = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(v) < 0.0:  # a right-handed frame (eq 43)
        s[m - 1, m - 1] = -1.0
    r = u @ s @ v  # eq 40
    c = float(np.trace(np.diag(d) @ s)) / sigma_x if with_scale else 1.0  # eq 42
    t = mean_y - c * (r @ mean_x)  # eq 41
    return Transform(tuple(tuple(float(a) for a in row) for row in r), tuple(float(a) for a in t), c)


def rotation_uncertainty(x: np.ndarray, residual_rms: float) -> tuple[float, np.ndarray]:
    """1σ (rad) of a fitted rotation about its least-determined axis, and that axis: the points' principal axis
    of largest spread, about which a rotation moves them least. With per-axis residual σ = ``residual_rms``/√3
    (``residual_rms`` the 3-D APE RMSE after the fit) and spreads s₁ ≥ s₂ ≥ s₃ along the principal axes,
    σ_θ = σ / √(N (s₂² + s₃²)) (the least-squares rotation's Fisher information about that axis)."""
    x = np.asarray(x, dtype=float)
    _, sv, vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)  # sv² = N s²
    across = float(np.sum(sv[1:] ** 2))
    sigma = residual_rms / math.sqrt(x.shape[1])
    return (math.inf if across <= 0.0 else sigma / math.sqrt(across)), vt[0]


# ------------------------------------------------------------------------------------------- APE / RPE

def ape(est: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """evo's APE, ``translation_part``: ‖p_est,i − p_ref,i‖ per pair (N,).

    Parameters
    ----------
    est, ref : (N, 3) associated positions (the estimate aligned first when aligning), m.
    """
    return np.linalg.norm(np.asarray(est, dtype=float) - np.asarray(ref, dtype=float), axis=1)


def delta_pairs(t: np.ndarray, delta: float, rel_tol: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive index pairs (i, j), j the sample nearest t_i + delta, accepted when
    |t_j − t_i − delta| ≤ rel_tol · delta; the next pair starts at j (evo's consecutive pairs, with
    delta in seconds instead of frames: on a uniform stamp grid they are evo's ``delta`` frames).

    Parameters
    ----------
    t : (N,) increasing stamps, s.
    delta : the time between the two samples of a pair, s.
    rel_tol : accepted relative deviation from ``delta`` (evo's ``rel_delta_tol``).
    """
    t = np.asarray(t, dtype=float)
    if not (delta > 0 and math.isfinite(delta)):
        raise ValueError(f"delta must be a positive number of seconds, got {delta}")
    first, second = [], []
    i, N = 0, t.shape[0]
    # a target past the last stamp by more than half a period has no sample (evo: i + delta < N)
    end = t[-1] + 0.5 * float(np.median(np.diff(t))) if N > 1 else -np.inf
    while i < N - 1:
        target = t[i] + delta
        if target > end:
            break
        j = int(np.searchsorted(t, target))
        if j >= N:
            j = N - 1
        if j > i + 1 and abs(t[j - 1] - target) <= abs(t[j] - target):
            j -= 1
        if j <= i:
            j = i + 1
        if abs(t[j] - target) <= rel_tol * delta:
            first.append(i)
            second.append(j)
        elif t[j] < target:  # the end of the series: nothing further reaches t_i + delta
            break
        i = j
    return np.array(first, dtype=np.int64), np.array(second, dtype=np.int64)


def rpe(est: np.ndarray, ref: np.ndarray, pairs: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """evo's RPE, ``translation_part``, for position-only poses (identity rotations):
    ‖(p_est,j − p_est,i) − (p_ref,j − p_ref,i)‖ per pair.

    Parameters
    ----------
    est, ref : (N, 3) associated positions, m.
    pairs : (i, j) index arrays (:func:`delta_pairs`).
    """
    i, j = pairs
    est = np.asarray(est, dtype=float)
    ref = np.asarray(ref, dtype=float)
    return np.linalg.norm((est[j] - est[i]) - (ref[j] - ref[i]), axis=1)


# ------------------------------------------------------------------------------------------ clock offset

def central_speed(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """‖dp/dt‖ by central differences on the samples' own stamps (zero phase: no lag to bias an offset)."""
    t = np.asarray(t, dtype=float)
    p = np.asarray(p, dtype=float)
    if t.shape[0] < 3:
        return np.zeros(t.shape[0])
    return np.linalg.norm(np.gradient(p, t, axis=0), axis=1)


@dataclass(frozen=True)
class OffsetEstimate:
    """The reference clock's lead over the log's, s, and how it was found."""

    offset: float
    correlation: float  # the normalised cross-correlation of the speed profiles at the coarse peak
    coarse: float  # the coarse (cross-correlation, parabolic) estimate
    residual_rms: float  # aligned position residual at ``offset``, m
    n_pairs: int


def _ncc(t_est: np.ndarray, s_est: np.ndarray, t_ref: np.ndarray, s_ref: np.ndarray, lags: np.ndarray,
         min_pairs: int) -> np.ndarray:
    """Normalised cross-correlation of the reference speed with the estimate speed, per lag.

    The estimate speed is resampled once on a uniform grid a tenth of the lag step fine, so each lag is a
    lookup (no search in an hour-long estimate per lag)."""
    step = float(lags[1] - lags[0]) / 10.0 if lags.shape[0] > 1 else float(np.median(np.diff(t_est)))
    g0 = float(t_est[0])
    n_grid = int((t_est[-1] - g0) / step) + 1
    s_grid = np.interp(g0 + step * np.arange(n_grid), t_est, s_est)
    out = np.full(lags.shape[0], np.nan)
    for k, lag in enumerate(lags):
        x = (t_ref - lag - g0) / step
        ok = (x >= 0.0) & (x <= n_grid - 1)
        if np.count_nonzero(ok) < min_pairs:
            continue
        x = x[ok]
        i = np.minimum(x.astype(np.int64), n_grid - 2)
        f = x - i
        b = s_grid[i] + f * (s_grid[i + 1] - s_grid[i])
        a = s_ref[ok] - s_ref[ok].mean()
        b = b - b.mean()
        den = math.sqrt(float(a @ a) * float(b @ b))
        out[k] = float(a @ b) / den if den > 0 else np.nan
    return out


def aligned_residual(t_est: np.ndarray, p_est: np.ndarray, t_ref: np.ndarray, p_ref: np.ndarray, offset: float,
                     max_diff: float, align: bool = True) -> tuple[float, int]:
    """RMS of the position residual of the reference against the estimate shifted by ``offset``
    (Umeyama-aligned when ``align``), and the pair count (inf with fewer than 3 pairs).

    Parameters
    ----------
    t_est, p_est : (N,), (N, 3) the estimate.
    t_ref, p_ref : (M,), (M, 3) the reference on its own clock.
    offset : the reference clock's lead, s.
    max_diff : association gap (:func:`associate`), s.
    align : fit the frames (SE(3)) before measuring.
    """
    assoc = associate(t_est, t_ref - offset, max_diff)
    if assoc.n_matched < 3:
        return float("inf"), assoc.n_matched
    pe = assoc.interpolate(p_est)
    pr = p_ref[assoc.ref_index]
    if align:
        try:
            pe = umeyama(pe, pr).apply(pe)
        except DegenerateAlignment:
            return float("inf"), assoc.n_matched
    e = ape(pe, pr)
    return math.sqrt(float(np.mean(e * e))), assoc.n_matched


def estimate_offset(t_est: np.ndarray, p_est: np.ndarray, t_ref: np.ndarray, p_ref: np.ndarray, *,
                    max_offset: float = 1.0, max_diff: float = 0.01, align: bool = True,
                    tol: float = 1e-7) -> OffsetEstimate:
    """The clock offset (reference minus log, s) that best superposes the two trajectories.

    Coarse: the peak of the normalised cross-correlation of the speed profiles (:func:`central_speed`,
    invariant to the frames' rotation and translation) over lags |offset| ≤ ``max_offset`` on a grid of the
    reference's median period, with a parabola through the peak and its neighbours. Fine: a golden-section
    search within one grid step of it for the least RMS position residual (:func:`aligned_residual`, the
    estimate Umeyama-aligned when ``align``), to ``tol`` seconds. A long reference is thinned to ~20k
    evenly spaced samples for both searches (an hour at 100 Hz: every 18th).

    Parameters
    ----------
    t_est, p_est : (N,), (N, 3) the estimate (finite rows), times strictly increasing.
    t_ref, p_ref : (M,), (M, 3) the reference on its own clock (finite rows), times strictly increasing.
    max_offset : the largest |offset| searched, s.
    max_diff : association gap (:func:`associate`), s.
    align : align the frames in the fine search (a reference in another frame).
    """
    t_est, p_est = np.asarray(t_est, dtype=float), np.asarray(p_est, dtype=float)
    t_ref, p_ref = np.asarray(t_ref, dtype=float), np.asarray(p_ref, dtype=float)
    if t_ref.shape[0] < 4 or t_est.shape[0] < 4:
        raise ValueError("too few samples to estimate a clock offset")
    h = float(np.median(np.diff(t_ref)))
    s_est, s_ref = central_speed(t_est, p_est), central_speed(t_ref, p_ref)
    stride = max(1, t_ref.shape[0] // 20000)  # both searches on at most ~20k reference samples
    n_lags = int(math.ceil(max_offset / h))
    lags = np.arange(-n_lags, n_lags + 1) * h
    corr = _ncc(t_est, s_est, t_ref[::stride], s_ref[::stride], lags, min_pairs=max(4, 10 // stride))
    if not np.isfinite(corr).any():
        raise ValueError("the trajectories do not overlap in time at any offset searched")
    k = int(np.nanargmax(corr))
    coarse = float(lags[k])
    if 0 < k < lags.shape[0] - 1 and np.isfinite(corr[k - 1]) and np.isfinite(corr[k + 1]):
        c0, c1, c2 = corr[k - 1], corr[k], corr[k + 1]
        den = c0 - 2.0 * c1 + c2
        if den < 0:
            coarse += 0.5 * h * float(c0 - c2) / float(den)

    t_fine, p_fine = t_ref[::stride], p_ref[::stride]  # the fine search on the same ~20k samples

    def f(x: float) -> float:
        return aligned_residual(t_est, p_est, t_fine, p_fine, x, max_diff, align)[0]

    a, b = coarse - h, coarse + h
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    best = 0.5 * (a + b)
    res, n = aligned_residual(t_est, p_est, t_ref, p_ref, best, max_diff, align)
    return OffsetEstimate(offset=best, correlation=float(corr[k]), coarse=coarse, residual_rms=res, n_pairs=n)
