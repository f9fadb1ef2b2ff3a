"""Maximum likelihood of a filter's innovations: noise parameters fitted from the measurements alone.

A Kalman filter's innovations ν_k ~ N(0, S_k) are independent when its model is right, so the log-likelihood of
parameters θ of Q and R given the measurements is (Särkkä, *Bayesian Filtering and Smoothing*, 2013, eq 12.4;
Mehra, "Approaches to adaptive filtering", IEEE TAC 1972)

    ℓ(θ) = −½ Σ_k (ν_kᵀ S_k⁻¹ ν_k + log det S_k + m_k log 2π),

the NIS and log det S of each correction (:attr:`cdpr_cli.core.estimators.ekf.EstimateResult.log_det_s`). For an EKF it
is
the usual approximation (prediction error decomposition of the linearised model). :func:`maximise` finds its
maximum over bounded log-scale parameters (L-BFGS-B, Byrd et al. 1995, with central-difference gradients whose
points are evaluated together, so a caller can spread them over workers) and its curvature there: the
observed information, whose inverse gives each parameter's standard error.

Only fresh readings enter ℓ (:func:`fresh_readings`): a quantised angle that repeats its previous reading
repeats its rounding error, and the filter's inflated R for it (:func:`cdpr_cli.core.estimators.ekf.repeat_weight`) is
an
effective-sample-size approximation of that correlation, not a density. Left in, ℓ is raised by any Q
large enough to make the predicted motion count every repeat as fresh again (the line log's fit ran to a
model torque of 7 N m, 700 times the stated one, and twice the preset's position error).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

LOG_2PI = float(np.log(2.0 * np.pi))
STEP = 1e-2  # central-difference step in log space (1 % of the value): round-off ≪ truncation ≪ statistical error


def innovation_loglik(nis: np.ndarray, log_det_s: np.ndarray, n_obs: np.ndarray) -> tuple[float, int]:
    """ℓ of the module docstring over the corrected samples (finite NIS), and how many there were."""
    nis = np.asarray(nis, dtype=float)
    ok = np.isfinite(nis) & (np.asarray(n_obs) > 0)
    m = np.asarray(n_obs, dtype=float)[ok]
    return float(-0.5 * np.sum(nis[ok] + np.asarray(log_det_s, dtype=float)[ok] + m * LOG_2PI)), int(np.sum(ok))


def fresh_readings(theta: np.ndarray) -> np.ndarray:
    """(N,) True where no observed angle of ``theta`` (N, m) equals its previous reading (sample 0 is fresh).

    Parameters
    ----------
    theta : the observed motors' angle readings, one row a sample (NaN where a reading is missing).
    """
    fresh = np.ones(theta.shape[0], dtype=bool)
    fresh[1:] = ~np.any(theta[1:] == theta[:-1], axis=1)
    return fresh


@dataclass(frozen=True)
class Parameter:
    """One fitted value, searched as u = log(value / start) within [lower, upper] (all > 0)."""

    name: str
    start: float
    lower: float
    upper: float

    def value(self, u: float) -> float:
        return float(np.clip(self.start * np.exp(u), self.lower, self.upper))

    @property
    def bounds(self) -> tuple[float, float]:
        return float(np.log(self.lower / self.start)), float(np.log(self.upper / self.start))


@dataclass(frozen=True)
class Fit:
    """The maximum: values, ℓ there, standard errors of log(value) (inverse observed information; NaN
    where ℓ is not curved or the value sits on a bound), and how the search went."""

    names: tuple[str, ...]
    values: tuple[float, ...]
    loglik: float
    log_se: tuple[float, ...]
    at_bound: tuple[bool, ...]
    evaluations: int
    iterations: int
    converged: bool
    message: str

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names, self.values, strict=True))


Batch = Callable[[list[dict[str, float]]], np.ndarray]


def _points(params: Sequence[Parameter], us: np.ndarray) -> list[dict[str, float]]:
    return [{p.name: p.value(u) for p, u in zip(params, row, strict=True)} for row in us]


def _stencil(u: np.ndarray, h: float, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """u and u ± h e_i (a one-sided pair at a bound: u + h, u + 2h or u − h, u − 2h), and each pair's two offsets."""
    d = u.size
    rows, offs = [u.copy()], np.empty((d, 2))
    for i in range(d):
        a, b = -h, h
        if u[i] - h < lo[i]:
            a, b = h, 2 * h
        elif u[i] + h > hi[i]:
            a, b = -2 * h, -h
        for o in (a, b):
            e = u.copy()
            e[i] += o
            rows.append(e)
        offs[i] = a, b
    return np.array(rows), offs


def _gradient(f: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """∂ℓ/∂u_i from ℓ at u (f[0]) and at its two offsets (f[1 + 2i], f[2 + 2i]): the quadratic through the three."""
    g = np.empty(offs.shape[0])
    for i, (a, b) in enumerate(offs):
        fa, fb = f[1 + 2 * i] - f[0], f[2 + 2 * i] - f[0]
        g[i] = (fa * b * b - fb * a * a) / (a * b * (b - a))
    return g


def maximise(batch: Batch, params: Sequence[Parameter], *, step: float = STEP, max_iterations: int = 60,
             gtol: float = 1e-2, on_round: Callable[[int, float], None] | None = None) -> Fit:
    """The maximum of ℓ over ``params`` (each searched in log space within its bounds).

    Parameters
    ----------
    batch : ℓ at a list of points (each a name → value dict), in their order; NaN where ℓ cannot be computed
        (the filter diverged), which the search treats as far below any computed value.
    params : the fitted values, their starts and bounds.
    step : central-difference step in log space.
    max_iterations : L-BFGS-B iterations at most.
    gtol : |∂ℓ/∂ log value| at which the search stops (ℓ in nats: 1e-2 moves a value by far less than its
        standard error).
    on_round : called with (points evaluated so far, best ℓ) after each batch.
    """
    from scipy.optimize import minimize

    params = list(params)
    d = len(params)
    lo = np.array([p.bounds[0] for p in params])
    hi = np.array([p.bounds[1] for p in params])
    count = [0]
    best = [-np.inf]
    cache: dict[bytes, tuple[float, np.ndarray]] = {}

    def evaluate(us: np.ndarray) -> np.ndarray:
        f = np.asarray(batch(_points(params, us)), dtype=float)
        count[0] += us.shape[0]
        if np.any(np.isfinite(f)):
            best[0] = max(best[0], float(np.nanmax(f)))
        if on_round is not None:
            on_round(count[0], best[0])
        return f

    def objective(u: np.ndarray) -> tuple[float, np.ndarray]:
        u = np.clip(np.asarray(u, dtype=float), lo, hi)
        key = u.tobytes()
        if key not in cache:
            us, offs = _stencil(u, step, lo, hi)
            f = evaluate(us)
            if not np.isfinite(f[0]):  # diverged: a wall the line search backs away from
                cache[key] = (np.inf, np.zeros(d))
            else:
                f = np.where(np.isfinite(f), f, f[0] - 1e6 * (1.0 + abs(f[0])))
                cache[key] = (-f[0], -_gradient(f, offs))
        return cache[key]

    u0 = np.zeros(d)
    f0, _ = objective(u0)
    if not np.isfinite(f0):
        raise ValueError("the likelihood cannot be computed at the start values (the filter diverged there)")
    # ftol: stop when ℓ changes by less than 1e-6 nats relative to its size (ℓ is a sum over every sample)
    res = minimize(objective, u0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi, strict=True)),
                   options={"maxiter": max_iterations, "gtol": gtol, "ftol": 1e-6 / max(1.0, abs(f0))})
    u = np.clip(res.x, lo, hi)
    ll = -objective(u)[0]
    at_bound = (u - lo < 0.5 * step) | (hi - u < 0.5 * step)
    se = _standard_errors(evaluate, u, ll, step, at_bound)
    return Fit(names=tuple(p.name for p in params), values=tuple(p.value(v) for p, v in zip(params, u, strict=True)),
               loglik=float(ll), log_se=tuple(float(v) for v in se), at_bound=tuple(bool(b) for b in at_bound),
               evaluations=count[0], iterations=int(res.nit), converged=bool(res.success),
               message=str(res.message))


def _standard_errors(evaluate: Callable[[np.ndarray], np.ndarray], u: np.ndarray, ll: float, h: float,
                     at_bound: np.ndarray) -> np.ndarray:
    """sqrt(diag((−∇²ℓ)⁻¹)) over the interior parameters, the Hessian by central differences (one batch)."""
    free = np.flatnonzero(~at_bound)
    se = np.full(u.size, np.nan)
    k = free.size
    if k == 0:
        return se
    rows = []
    for i in free:  # ℓ(u ± h e_i) and ℓ(u + h e_i + h e_j), i < j
        for s in (h, -h):
            e = u.copy()
            e[i] += s
            rows.append(e)
    pairs = [(a, b) for a in range(k) for b in range(a + 1, k)]
    for a, b in pairs:
        e = u.copy()
        e[free[a]] += h
        e[free[b]] += h
        rows.append(e)
    f = evaluate(np.array(rows))
    if not np.all(np.isfinite(f)):
        return se
    H = np.empty((k, k))
    for a in range(k):
        H[a, a] = (f[2 * a] - 2 * ll + f[2 * a + 1]) / h**2
    for n, (a, b) in enumerate(pairs):
        H[a, b] = H[b, a] = (f[2 * k + n] - f[2 * a] - f[2 * b] + ll) / h**2
    try:
        cov = np.linalg.inv(-H)
    except np.linalg.LinAlgError:
        return se
    d = np.diag(cov)
    se[free] = np.where(d > 0, np.sqrt(np.abs(d)), np.nan)
    return se
