"""The filter's innovations in cable length, whatever its tuning: what the angle sensors allow, and the first
sustained excess of it (a run whose angles the model no longer explains).

The NIS is an innovation in units of the tuning's own S = H P Hᵀ + R, so a hand-set tuning (the paper's R = 1e-3
rad², the experiment's Q on θ of 1e-5 rad² a step) hides in S an innovation that no sensor allows. Eq 33's step
predicts each angle as θ⁻_k = θ_{k−1} + Δt θ̇_{k−1} from the posterior before it, so the innovation of a corrected
angle is read back from the recorded posteriors: ν_i,k = y_i,k − θ⁻_i,k (exact for the EKF's single step, the
unscented mean to O(Δt² θ̈'s spread) for the UKF; steps over a gap, sub-stepped, are left out). In cable length
r_i ν_i it is compared with what the sensor and a plausible model allow, per cable

    L_i² = m² + (r_i (Δ_i + 3 σ_i))²

(m = :data:`~cdpr_cli.core.estimators.ekf.CABLE_MISMATCH_M`, Δ_i the reading's quantisation step, σ_i its noise), and a
run is
refused where the mean of (r_i ν_i / L_i)² over a window of :data:`~cdpr_cli.core.estimators.ekf.NIS_WINDOW_S` exceeds
1:
sustained, not one outlier sample, over windows that start after the log's first one (its samples are the
initial transient from a guessed start).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_cli.core.estimators.ekf import CABLE_MISMATCH_M, NIS_WINDOW_S, EstimateResult, windowed_blocks


def allowance(winch_radius: np.ndarray, step: np.ndarray, noise: np.ndarray,
              mismatch: float = CABLE_MISMATCH_M) -> np.ndarray:
    """L_i (m): the cable-length innovation each sensor and a plausible model mismatch allow (module docstring)."""
    r = np.asarray(winch_radius, dtype=float)
    return np.sqrt(mismatch ** 2 + (r * (np.asarray(step, dtype=float) + 3.0 * np.asarray(noise, dtype=float))) ** 2)


def normalised_squares(prev: tuple[float, np.ndarray] | None, res: EstimateResult, y: np.ndarray, obs: np.ndarray,
                       winch_radius: np.ndarray, limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample of ``res`` (a whole run or a part), Σ_i (r_i ν_i / L_i)² over its corrected angles and their
    count (0 where none: row 0 without ``prev``; a step over a gap; no correction).

    Parameters
    ----------
    prev : (time, posterior) of the sample before ``res``'s first row, or None (``res`` starts the log).
    y : (m, n) the measured angles of ``res``'s rows (all motors; ``obs`` are used).
    obs : 0-based indices of the observed motors.
    winch_radius, limit : r_i and L_i (:func:`allowance`) of the observed motors.
    """
    s = 3 + res.n
    t, x = res.t, res.x
    if prev is not None:
        t, x = np.r_[prev[0], t], np.vstack([prev[1][None, :], x])
    rows = slice(1, None) if prev is None else slice(None)  # the rows of res that have a step before them
    th, om = x[:-1, s + 3:2 * s][:, obs], x[:-1, 3:s][:, obs]
    with np.errstate(invalid="ignore", over="ignore"):
        nu = y[rows][:, obs] - (th + np.diff(t)[:, None] * om)
        z = (nu * (np.asarray(winch_radius) / np.asarray(limit))) ** 2
    ok = np.isfinite(z) & (res.n_obs[rows] > 0)[:, None] & ~res.gaps[rows][:, None]
    zs, cnt = np.zeros(res.t.size), np.zeros(res.t.size, dtype=np.int64)
    zs[rows] = np.where(ok, z, 0.0).sum(axis=1)
    cnt[rows] = ok.sum(axis=1)
    return zs, cnt


@dataclass(frozen=True)
class CableExcess:
    """The first window [t_start, t_end] whose innovations exceed what the sensors allow: their RMS over the
    window in units of the allowance (``ratio`` > 1), the allowance (m, median over the cables) and the sample
    with the largest innovation (``t_peak``)."""

    t_start: float
    t_end: float
    t_peak: float
    ratio: float
    allowance: float


def first_excess(t: np.ndarray, z: np.ndarray, count: np.ndarray, allowance_m: float,
                 window: float = NIS_WINDOW_S) -> CableExcess | None:
    """The first window whose mean (r ν / L)² exceeds 1, of those starting after the log's first ``window`` s;
    None when there is none."""
    t = np.asarray(t, dtype=float)
    if t.size == 0:
        return None
    # (the samples without a count are left out of the sums by windowed_blocks, as is a NaN z)
    for block in windowed_blocks(t, z, count, window):  # stops at the first block with an excess
        a, S, M, lo = block
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(M > 0, S / np.maximum(M, 1), 0.0)
        over = np.flatnonzero((mean > 1.0) & (t[lo] - t[0] >= window))  # windows of samples after the first window
        if over.size:
            break
    else:
        return None
    j = int(over[0])
    k, i0 = a + j, int(lo[j])
    seg = np.where(count[i0:k + 1] > 0, z[i0:k + 1] / np.maximum(count[i0:k + 1], 1), -np.inf)
    return CableExcess(float(t[i0]), float(t[k]), float(t[i0 + int(np.argmax(seg))]), float(np.sqrt(mean[j])),
                       float(allowance_m))
