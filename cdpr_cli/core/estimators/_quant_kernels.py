"""The compiled rule for rounded readings (``ekf.quantised_reading``), shared by the point-mass kernels
(:mod:`cdpr_cli.core.estimators._ekf_fast_kernels`) and the rigid ones (:mod:`cdpr_cli.core.estimators._rigid_kernels`):
one reading at a time, inlined into each filter's correction."""

from __future__ import annotations

from numba import njit

REPEAT_WEIGHT_MIN = 1e-12  # ekf.REPEAT_WEIGHT_MIN
FRESH_TOL = 1e-6  # ekf.FRESH_TOL


@njit(cache=True, error_model="numpy", nogil=True, inline="always")
def quantised_reading(nu, r, v, prev, st, qv, speed, dt):
    """(ν, R) of one reading v rounded to a step st > 0 after the previous sample's ``prev``, with R's rounding part
    qv and the prediction's RMS motor speed: a repeat gets ``ekf.repeat_variance``'s R (Δ²/12 over ``ekf.repeat_weight``
    at u = speed Δt / Δ), a change by one step while u < 1 ``ekf.fresh_reading``'s mean shift and R; else (ν, R)."""
    u = speed * dt / st
    change = v - prev
    if change == 0.0:  # ekf.repeat_variance
        rho = 1.0 - 6.0 * u * (1.0 - u) if u < 1.0 else 0.0
        w = min(max((1.0 - rho) / (1.0 + rho), REPEAT_WEIGHT_MIN), 1.0)
        return nu, r + st**2 / 12.0 * (1.0 / w - 1.0)
    if u < 1.0 and abs(abs(change) - st) <= FRESH_TOL * st:  # ekf.fresh_reading
        sgn = 1.0 if change > 0.0 else -1.0
        return nu + -sgn * (1.0 - u) * 0.5 * st, r - (1.0 - u**2) * qv
    return nu, r
