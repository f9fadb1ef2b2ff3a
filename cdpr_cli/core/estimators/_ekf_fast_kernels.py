"""Numba kernels of :mod:`cdpr_cli.core.estimators.ekf_fast` (imported lazily: only a compiled filter run imports
numba).

Scalar loops over preallocated work arrays, so a filter step allocates nothing:

* the constraint geometry Φ, Φ_q, Φ̇_q of :mod:`cdpr_cli.core.mechanics.model` over Φ_q's non-zero pattern;
* the three formulations of :mod:`cdpr_cli.core.mechanics.formulations`, term for term, each as q̈ = M⁻¹f + M^{−½} W b
  with its own W (s × n), B = Φ_q M^{−½}: the penalty's W = Bᵀ(I/α + BBᵀ)⁻¹ of eq 10 (push-through form),
  Udwadia–Kalaba's B⁺ of eq 18 (numpy's pinv) and the Udwadia–Kalaba–Phohomsiri N Bᵀ,
  N = (BᵀB + VVᵀ)⁻¹ of eq 20, VVᵀ the projector onto null(B). B⁺ = Bᵀ(BBᵀ)⁻¹ and VVᵀ = I − B⁺B come
  from an n × n LU solve while B is well conditioned (pinv then drops nothing), else from a one-sided
  (Hestenes) Jacobi SVD of Bᵀ with pinv's and null's cut-offs; N Bᵀ by an s × s LU solve;
* the tensions of ``ekf._tension`` (ideal-constraint multipliers, a least-squares solve);
* the covariance prediction of eq 37 by blocks for the paper's A_d (eq 35) and the stiffness one, dense for the
  exact one;
* the disturbance torques d of ``ekf.Disturbance`` (x = [q̇; q; d] when the tuning carries them): the motors get
  τ + d, d decays by a = exp(−h/τ_c), A gains the column block h ∂q̈/∂d = h M^{−½}(I − W B)M^{−½} (the formulation's
  own W) and the diagonal a I, Q the variance σ²(1 − a²); without them the same loops run with empty d ranges;
* the correction of eqs 36, 38–40 with H a selector and the Joseph form;
* the constraint pseudo-measurements of ``ekf.constrain``, one scalar update per row of H_c over its non-zeros;
* the Rauch–Tung–Striebel backward step of ``ekf.rts_step``.

:func:`run_chunk` is one sample step after another of :func:`_predict`, :func:`_correct` and
:func:`_constrain` — ``ekf.predict``, ``ekf.correct`` and ``ekf.constrain`` — and :func:`smooth_chunk`
the backward pass of ``ekf.rts_smooth``. Work arrays are named tuples (:class:`TransitionWork` …),
made once per compiled call. Everything called inside the loop is inlined at numba-IR level, so the
tuples cost nothing to pass; the shared LU and SVD keep short argument lists. :func:`_constrain` is the
exception, a compiled function of its own: its update loops come out faster so than inlined into the loop
(benchmarks/RESULTS.md, the filter step by tuning), and it runs once a step.
``error_model="numpy"`` gives IEEE division (inf/NaN instead of ZeroDivisionError), so a diverging
state reaches the end-of-step finiteness check like in the numpy reference. No fastmath: the kernels
round like the reference's IEEE arithmetic (the order of the terms of a sum may differ).

The per-step clock is :mod:`cdpr_cli.core.estimators._clock`'s, the LU and SVD
:mod:`cdpr_cli.core.estimators._small_linalg`'s.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from cdpr_cli.core.estimators._clock import CLOCK_ID, CLOCK_NAME, TICK_S, _ticks  # noqa: F401 - CLOCK_ID, CLOCK_NAME, TICK_S for ekf_fast
from cdpr_cli.core.estimators._quant_kernels import quantised_reading
from cdpr_cli.core.estimators._small_linalg import _jacobi_svd, _lu, _lu_solve

_jit = njit(cache=True, error_model="numpy", nogil=True)
# Called from one place in the loop: inlined into run_chunk (numba IR level), so the tuples of arrays they
# take are unpacked for free instead of being marshalled through a call (~7 words per array).
_inline = njit(cache=True, error_model="numpy", nogil=True, inline="always")


Model = namedtuple("Model", "a r l0 minv w visc mass grav coul kt")
"""The robot: exit points, winch radii, l0, diag M⁻¹, M^{-½}, viscous c, mass, g, the Coulomb law (4, n: rows F̄_C,
ripple ρ, periods N, phase φ of Robot.coulomb_level), effort → torque."""
Form = namedtuple("Form", "kind c1 c2 c3")
"""A formulation: its ``kernel`` code and its ``coefficients()`` (penalty 2ξω, ω², α; UK/UKP 2χ, φ², –)."""
Options = namedtuple("Options", "exact stiff fric eps open_loop clock_id timed constrained rc_phi rc_phid")
"""Exact Jacobian, eq 35 + constraint stiffness (ekf.constraint_stiffness), Coulomb compensation and
its ε, open loop, clock, timing, constraint pseudo-measurements and their variances."""
TransitionWork = namedtuple("TransitionWork", "Pq3 pqm ph D3 dm f qdd Ms piv G Vn sig Bp qf bb")
"""Φ_q (Pq3, pqm), Φ, D = Φ̇_q + cΦ_q (D3, dm), f, q̈, N (UKP) or the penalty's (I/α + BBᵀ)⁻¹B and the
pivots, the SVD of Bᵀ (G, Vn, sig; Vn holds I/α + BBᵀ for the penalty), W (Bp), M⁻¹f (qf) and b (bb) of one
transition."""
TensionWork = namedtuple("TensionWork", "Pq3 pqm ph f Gt Vt sig rhs Gl piv Ginv lam dl B J")
"""Φ_q, Φ, f, G = Φ_q M⁻¹ Φ_qᵀ and its SVD, the right side, G's LU and inverse, λ of :func:`_tension`; Σ_l d_l λ_l,
db − dG λ and J = ∂T/∂x of :func:`_tension_sigma`."""
PredictWork = namedtuple("PredictWork", "XN xx Avv A T1 Ft At T Astep Atmp Avq Gd Qa Fq")
"""Transitions at x, x ± h e_c (XN), the perturbed state, A_vv, A_d, block products, A over the step, the
disturbance's input block h ∂q̈/∂d (s × nd), Q's diagonal with the disturbance's part (2s + nd) and (h A_vq)ᵀ."""
CorrectionWork = namedtuple("CorrectionWork", "idx nu S piv Kt K PH Gi v1 rs")
"""H as indices, ν, S and its pivots, Kᵀ, K, P Hᵀ, a row of G, a solve column and the m values of R."""
ConstraintWork = namedtuple("ConstraintWork", "g hc hv nnz u w x0 Pq3 pqm ph H Kt")
"""g(x), H_c's rows as columns and values of their non-zeros, P h of a pair of updates, the prior and Φ_q, Φ of
``ekf.constrain``; for a consider sensitivity H_c dense and Kᵀ, the batch gain the scalar updates add up to."""
ConsiderWork = namedtuple("ConsiderWork", "ws xx XN Avv Avq Ag Dn hg T Gd")
"""A transition's work, its state, A_vv, the stiffness, ∂q̈/∂g, the new D, ∂[Φ; Φ_q q̇]/∂g, a product and the
disturbance's input block, of the consider sensitivity (:mod:`cdpr_cli.core.estimators.consider`)."""
Steps = namedtuple("Steps", "gap dts dtn")
"""A chunk's steps: which are gaps and their Δt (the chunk's entries only), the nominal Δt a gap is sub-stepped at."""
LogInputs = namedtuple("LogInputs", "tau_in theta obs")
"""The log: efforts (N, n; scaled to torques in the loop), angles (N, n) and the observed motors' indices."""
Process = namedtuple("Process", "Qd dvar tau_c")
"""The process noise: Q's diagonal (2s) and the disturbance states' (ekf.Disturbance): their stationary variances
σ² (nd = n entries, or none: no disturbance states) and correlation time τ_c (s; unused without them)."""
Noise = namedtuple("Noise", "proc rdiag qstep tsig")
"""The :class:`Process` noise, R's diagonal per motor, per motor the quantisation step Δ and R's rounding part
(2, n), and the input torque's 1σ per motor for the tensions' σ (no entries: not stated)."""
Outputs = namedtuple("Outputs", "X SIG TEN TSIG NIS LDS NOBS TP TC GAPS COV COVC")
"""A chunk's rows: x, σ, tensions and their σ, NIS, log det S, angles used, prediction and correction times, gap
flags, the packed P (no rows: not recorded) and the packed D Σ_g Dᵀ (no rows: none)."""
Consider = namedtuple("Consider", "D sig_g")
"""The consider sensitivity ∂e/∂g (2s × 4n, carried in place; no columns: none) and the geometry's 1σ."""
Filtered = namedtuple("Filtered", "X COV")
"""The filtered x and packed P of a block of samples (the smoother's input)."""


@njit(cache=True)
def transition_work(n):
    """Work arrays of :func:`_transition` for n cables."""
    s = 3 + n
    return TransitionWork(np.empty((n, 3)), np.empty(n), np.empty(n), np.empty((n, 3)), np.empty(n), np.empty(s),
                          np.empty(s), np.empty((s, s)), np.empty(s, dtype=np.int64), np.empty((s, n)),
                          np.empty((n, n)), np.empty(n), np.empty((s, n)), np.empty(s), np.empty(n))


@njit(cache=True)
def tension_work(n, nd):
    """Work arrays of :func:`_tension` (nd disturbance states: J has a column for each)."""
    s = 3 + n
    return TensionWork(np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(s), np.empty((n, n)), np.empty((n, n)),
                       np.empty(n), np.empty(n), np.empty((n, n)), np.empty(n, dtype=np.int64), np.empty((n, n)),
                       np.empty((n, 1)), np.empty(3), np.empty((n, 2 * s)), np.empty((n, 2 * s + nd)))


@njit(cache=True)
def predict_work(n, nd):
    """Work arrays of :func:`_predict` for a state of 2s + nd entries (nd disturbance states)."""
    s = 3 + n
    ne = 2 * s + nd
    return PredictWork(np.empty((3, ne)), np.empty(ne), np.empty((s, s)), np.empty((ne, ne)), np.empty((s, ne)),
                       np.empty((s, s)), np.empty((ne, ne)), np.empty((ne, ne)), np.empty((ne, ne)),
                       np.empty((ne, ne)), np.empty((s, s)), np.empty((s, nd)), np.empty(ne), np.empty((s, s)))


@njit(cache=True)
def consider_work(n, ng, nd):
    """Work arrays of the consider sensitivity's kernels (:func:`_consider_predict` …) for ``ng`` parameters."""
    s = 3 + n
    ne = 2 * s + nd
    return ConsiderWork(transition_work(n), np.empty(ne), np.empty((3, ne)), np.empty((s, s)), np.empty((s, s)),
                        np.empty((s, ng)), np.empty((ne, ng)), np.empty((2 * n, ng)), np.empty((2 * n, ng)),
                        np.empty((s, nd)))


@njit(cache=True)
def constraint_work(n, nd):
    """Work arrays of :func:`_constrain`."""
    s = 3 + n
    ne, m = 2 * s + nd, 2 * n
    return ConstraintWork(np.empty(m), np.zeros((m, 8), dtype=np.int64), np.zeros((m, 8)),
                          np.zeros(m, dtype=np.int64), np.empty(ne), np.empty(ne), np.empty(ne),
                          np.empty((n, 3)), np.empty(n), np.empty(n), np.zeros((m, ne)), np.zeros((m, ne)))


# ---------------------------------------------------------------------------------------------------
# model (cdpr_cli.core.mechanics.model) and formulations (cdpr_cli.core.mechanics.formulations)
#
# x = [q̇; q] (or [q̇; q; d] with the disturbance torques d, ekf.Disturbance) is indexed in place (q̇_j = x[j],
# q_j = x[s + j], d_i = x[2s + i]); no array views in the hot code.
# Φ_q row i = [Pq3[i] (3 entries), 0…, pqm[i] at column 3+i, …0]; Φ̇_q, D = Φ̇_q + 2χΦ_q (D3, dm)
# and B = Φ_q M^{-½} share the pattern, so products with them run over the non-zero entries only
# (the zeros a dense product adds are exact). The q-dependent parts (Φ, Φ_q and W: the penalty's,
# B⁺ or N Bᵀ) are computed when ``q_cached`` is false and reused otherwise: the velocity columns of
# the exact Jacobian change q̇ only, so they get the same numbers computed once.
#
# ---------------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------------
@_inline
def _geometry(x, s, a, r, l0, Pq3, pqm, ph):
    """Φ (eq 4) and Φ_q (eq 42) at q = x[s:]."""
    n = a.shape[0]
    for i in range(n):
        d0 = x[s] - a[i, 0]
        d1 = x[s + 1] - a[i, 1]
        d2 = x[s + 2] - a[i, 2]
        li = l0[i] + r[i] * x[s + 3 + i]
        ph[i] = (d0 * d0 + d1 * d1 + d2 * d2) - li * li
        Pq3[i, 0] = 2.0 * d0
        Pq3[i, 1] = 2.0 * d1
        Pq3[i, 2] = 2.0 * d2
        pqm[i] = -2.0 * r[i] * li


@_inline
def _sparse_t_times(Pq3, pqm, X3, xm, scale, out):
    """out = scale · Φ_qᵀ X for X (n × s) of Φ_q's pattern, dense s × s."""
    n = Pq3.shape[0]
    s = 3 + n
    for j in range(s):
        for k in range(s):
            out[j, k] = 0.0
    for j in range(3):
        for k in range(3):
            acc = 0.0
            for i in range(n):
                acc += Pq3[i, j] * X3[i, k]
            out[j, k] = scale * acc
        for i in range(n):
            out[j, 3 + i] = scale * (Pq3[i, j] * xm[i])
            out[3 + i, j] = scale * (pqm[i] * X3[i, j])
    for i in range(n):
        out[3 + i, 3 + i] = scale * (pqm[i] * xm[i])


@_inline
def _sparse_times(X3, xm, v, i):
    """(X v)_i for X (n × s) of Φ_q's pattern and v = v[:s]."""
    return ((X3[i, 0] * v[0] + X3[i, 1] * v[1]) + X3[i, 2] * v[2]) + xm[i] * v[3 + i]


@_inline
def _damped_pinv(Pq3, pqm, w, lam, Gl, piv, Z, Bp):
    """Bᵀ(λI + BBᵀ)⁻¹ (s × n) into Bp, B = Φ_q M^{−½}, by an n × n LU solve (Gl, its pivots, Z for Bᵀ's rows).

    λ = 1/α: eq 10's M̄⁻¹ α Φ_qᵀ = M^{−½} W by the push-through identity (instead of M̄'s solve, cond ≈ 4.5e10);
    λ = 0: B⁺ when B has full row rank. Returns tr(BBᵀ) ‖Z‖²_F, Z = (λI + BBᵀ)⁻¹B, an upper bound of
    κ_F(BBᵀ) ≥ κ₂(B)² for λ = 0 (tr ≥ ‖·‖_F for a positive semi-definite matrix, ZZᵀ = (BBᵀ)⁻¹); NaN if singular.
    """
    n = Pq3.shape[0]
    s = 3 + n
    tr = 0.0
    for i in range(n):
        for l in range(n):
            acc = 0.0
            for j in range(3):
                acc += (Pq3[i, j] * w[j]) * (Pq3[l, j] * w[j])
            Gl[i, l] = acc
        bm = pqm[i] * w[3 + i]
        Gl[i, i] = bm * bm + Gl[i, i]
        tr += Gl[i, i]
        Gl[i, i] = Gl[i, i] + lam
        for j in range(s):
            Z[i, j] = 0.0
        for j in range(3):
            Z[i, j] = Pq3[i, j] * w[j]
        Z[i, 3 + i] = bm
    _lu(Gl, piv, n)
    _lu_solve(Gl, piv, n, Z, s)  # Z = (λI + BBᵀ)⁻¹ B, so the result is Zᵀ
    zz = 0.0
    for j in range(s):
        for i in range(n):
            Bp[j, i] = Z[i, j]
            zz += Z[i, j] * Z[i, j]
    return tr * zz


@_inline
def _uk_q(Pq3, pqm, w, ukp, G, Vn, sig, Bp, Ms, piv):
    """B⁺ of eq 18 (numpy.linalg.pinv's) or N Bᵀ of eq 20, B = Φ_q M^{-½}, into Bp (s × n).

    pinv drops singular values σ ≤ 1e-15 σ_max (the UKP reference's rank: ≤ 7ε σ_max). When the bound of
    :func:`_damped_pinv` puts κ₂(B) below 1e3 none is dropped, and B⁺ = Bᵀ(BBᵀ)⁻¹ (to κ₂(B)² ε ≤ 1e-10
    relative), its row-space projector Bᵀ(BBᵀ)⁻¹B = I − VVᵀ: no SVD. Otherwise (a cable of about zero
    length) both come from a one-sided Jacobi SVD of Bᵀ, pinv's and null's cut-offs applied.
    """
    n = Pq3.shape[0]
    s = 3 + n
    if _damped_pinv(Pq3, pqm, w, 0.0, Vn, piv, Ms, Bp) < 1e6:  # NaN: to the SVD
        if not ukp:
            return
        for j in range(s):  # N⁻¹ = BᵀB + VVᵀ, VVᵀ = I − Bᵀ(BBᵀ)⁻¹B = I − B⁺B, over B's non-zeros
            for l in range(3):
                uu = 0.0
                for i in range(n):
                    uu += Bp[j, i] * (Pq3[i, l] * w[l])
                Ms[j, l] = (1.0 if j == l else 0.0) - uu
            for i in range(n):
                Ms[j, 3 + i] = (1.0 if j == 3 + i else 0.0) - Bp[j, i] * (pqm[i] * w[3 + i])
        _ukp_solve(Pq3, pqm, w, Bp, Ms, piv)
        return
    for j in range(s):
        for i in range(n):
            G[j, i] = 0.0
            Bp[j, i] = 0.0
    for i in range(n):  # G = Bᵀ
        G[0, i] = Pq3[i, 0] * w[0]
        G[1, i] = Pq3[i, 1] * w[1]
        G[2, i] = Pq3[i, 2] * w[2]
        G[3 + i, i] = pqm[i] * w[3 + i]
    _jacobi_svd(G, Vn, sig)  # B = Vn Σ Gᵀ: the columns of G with σ > 0 span the row space of B
    smax = 0.0
    for k in range(n):
        smax = max(smax, sig[k])
    if not ukp:  # pinv: B⁺ = U Σ⁺ Vnᵀ with σ ≤ 1e-15 σ_max dropped
        cut = 1e-15 * smax
        for k in range(n):  # Vn Σ⁺ in place (Vn and σ are not needed after), σ_k⁻¹ once
            keep = sig[k] > cut
            isk = 1.0 / sig[k] if keep else 0.0
            sig[k] = 1.0 if keep else 0.0
            for i in range(n):
                Vn[i, k] = isk * Vn[i, k]
        for j in range(s):
            for i in range(n):
                acc = 0.0
                for k in range(n):
                    if sig[k] != 0.0:
                        acc += G[j, k] * Vn[i, k]
                Bp[j, i] = acc
        return
    # UKP: N = (BᵀB + VVᵀ)⁻¹ with VVᵀ = I − U_r U_rᵀ the projector onto null(B) (rank as the reference's)
    cut = smax * max(n, s) * 2.220446049250313e-16
    for j in range(s):
        for l in range(s):
            uu = 0.0
            for k in range(n):
                if sig[k] > cut:
                    uu += G[j, k] * G[l, k]
            Ms[j, l] = (1.0 if j == l else 0.0) - uu
    _ukp_solve(Pq3, pqm, w, Bp, Ms, piv)


@_inline
def _ukp_solve(Pq3, pqm, w, Bp, Ms, piv):
    """N Bᵀ into Bp: Ms (VVᵀ on entry) += BᵀB over B's non-zeros, LU-factored, solved for Bᵀ."""
    n = Pq3.shape[0]
    s = 3 + n
    for j in range(3):  # + BᵀB, over B's non-zero entries
        for l in range(3):
            acc = 0.0
            for i in range(n):
                acc += (Pq3[i, j] * w[j]) * (Pq3[i, l] * w[l])
            Ms[j, l] = acc + Ms[j, l]
        for i in range(n):
            bij = (Pq3[i, j] * w[j]) * (pqm[i] * w[3 + i])
            Ms[j, 3 + i] = bij + Ms[j, 3 + i]
            Ms[3 + i, j] = bij + Ms[3 + i, j]
    for i in range(n):
        bm = pqm[i] * w[3 + i]
        Ms[3 + i, 3 + i] = bm * bm + Ms[3 + i, 3 + i]
    for j in range(s):
        for i in range(n):
            Bp[j, i] = 0.0
    for i in range(n):  # right-hand side Bᵀ
        Bp[0, i] = Pq3[i, 0] * w[0]
        Bp[1, i] = Pq3[i, 1] * w[1]
        Bp[2, i] = Pq3[i, 2] * w[2]
        Bp[3 + i, i] = pqm[i] * w[3 + i]
    _lu(Ms, piv, s)
    _lu_solve(Ms, piv, s, Bp, n)


@_inline
def _uk_qd(x, ws, w, phi2, need_avv, Avv):
    """Eq 18/20: q̈ = M⁻¹f + M^{-½} B⁺ b, b = −D q̇ − φ²Φ − Φ_q M⁻¹ f; A_vv = −M^{-½} B⁺ D (ws: the
    transition's work, with Φ_q, Φ, D, f and B⁺ filled in)."""
    f, Pq3, pqm, ph, D3, dm, Bp, qf, bb, qdd = ws.f, ws.Pq3, ws.pqm, ws.ph, ws.D3, ws.dm, ws.Bp, ws.qf, ws.bb, ws.qdd
    n = Pq3.shape[0]
    s = 3 + n
    for j in range(s):
        qf[j] = f[j] * (w[j] * w[j])
    for i in range(n):
        bb[i] = (-_sparse_times(D3, dm, x, i) - phi2 * ph[i]) - _sparse_times(Pq3, pqm, qf, i)
    for j in range(s):
        acc = 0.0
        for i in range(n):
            acc += Bp[j, i] * bb[i]
        qdd[j] = qf[j] + w[j] * acc
    if need_avv:
        for j in range(s):
            for k in range(3):
                acc = 0.0
                for i in range(n):
                    acc += Bp[j, i] * D3[i, k]
                Avv[j, k] = -(w[j] * acc)
            for i in range(n):
                Avv[j, 3 + i] = -(w[j] * (Bp[j, i] * dm[i]))


@_inline
def _forces(x, tau, visc, mass, grav, f):
    """model.generalized_forces: f = [0, 0, −m g, τ_i − c_i θ̇_i], τ + d when x carries disturbance torques d."""
    n = tau.shape[0]
    ns = 6 + 2 * n
    f[0] = 0.0
    f[1] = 0.0
    f[2] = -mass * grav
    if x.shape[0] > ns:
        for i in range(n):
            f[3 + i] = (tau[i] + x[ns + i]) - visc[i] * x[3 + i]
    else:
        for i in range(n):
            f[3 + i] = tau[i] - visc[i] * x[3 + i]


@_inline
def _tension(x, tau, P, tsig, mdl, tw, TEN, TSIG, row):
    """TEN[row] = ekf._tension: T = 2 l λ with formulations.ideal_multipliers' λ at x under ``tau``, and
    TSIG[row] its 1σ under P and the input torque's 1σ ``tsig`` (:func:`_tension_sigma`).

    λ = lstsq(G, Φ_q M⁻¹ f + Φ̇_q q̇), G = Φ_q M⁻¹ Φ_qᵀ. numpy's lstsq drops singular values
    σ ≤ n ε σ_max; when κ_F(G) = ‖G‖_F ‖G⁻¹‖_F ≥ κ₂(G) is below 1e6 none is dropped and the LU
    solution is that least-squares solution (to κ ε ≤ 2e-10 relative), otherwise the minimum-norm
    solution is taken from an SVD with lstsq's cut-off (Φ_q rank-deficient: a cable of zero length).
    """
    a, r, l0, minv, visc, mass, grav = mdl.a, mdl.r, mdl.l0, mdl.minv, mdl.visc, mdl.mass, mdl.grav
    Pq3, pqm, ph, f, Gt, Vt, sig, rhs = tw.Pq3, tw.pqm, tw.ph, tw.f, tw.Gt, tw.Vt, tw.sig, tw.rhs
    Gl, piv, Ginv, lam = tw.Gl, tw.piv, tw.Ginv, tw.lam
    n = a.shape[0]
    s = 3 + n
    _geometry(x, s, a, r, l0, Pq3, pqm, ph)
    _forces(x, tau, visc, mass, grav, f)
    pdq = ((2.0 * x[0]) * x[0] + (2.0 * x[1]) * x[1]) + (2.0 * x[2]) * x[2]  # ṗ part of (Φ̇_q q̇)_i
    gnorm = 0.0
    for i in range(n):
        for l in range(n):
            acc = 0.0
            for j in range(3):
                acc += (Pq3[i, j] * minv[j]) * Pq3[l, j]
            if i == l:
                acc += (pqm[i] * minv[3 + i]) * pqm[i]
            Gt[i, l] = acc
            Gl[i, l] = acc
            Ginv[i, l] = 1.0 if i == l else 0.0
            gnorm += acc * acc
        mf = 0.0
        for j in range(3):
            mf += Pq3[i, j] * (minv[j] * f[j])
        mf += pqm[i] * (minv[3 + i] * f[3 + i])
        rhs[i] = mf + (pdq + (-2.0 * r[i] ** 2 * x[3 + i]) * x[3 + i])
        lam[i, 0] = rhs[i]
    _lu(Gl, piv, n)
    _lu_solve(Gl, piv, n, Ginv, n)
    inorm = 0.0
    for i in range(n):
        for l in range(n):
            inorm += Ginv[i, l] * Ginv[i, l]
    well = math.sqrt(gnorm) * math.sqrt(inorm) < 1e6  # well conditioned (NaN goes to the SVD, as lstsq)
    if well:
        _lu_solve(Gl, piv, n, lam, 1)
    else:
        _jacobi_svd(Gt, Vt, sig)  # G = U Σ Vtᵀ with U in Gt
        smax = 0.0
        for i in range(n):
            smax = max(smax, sig[i])
        cut = 2.220446049250313e-16 * n * smax
        for l in range(n):
            acc = 0.0
            for k in range(n):
                if sig[k] > cut:
                    ut = 0.0
                    for i in range(n):
                        ut += Gt[i, k] * rhs[i]
                    acc += Vt[l, k] * (ut / sig[k])
            lam[l, 0] = acc
    for l in range(n):
        TEN[row, l] = 2.0 * (l0[l] + r[l] * x[s + 3 + l]) * lam[l, 0]
    _tension_sigma(x, P, tsig, mdl, tw, TSIG, row, well)


@_inline
def _tension_sigma(x, P, tsig, mdl, tw, TSIG, row, well):
    """TSIG[row] = ekf.tension_sigma: σ_T_i² = J_i P J_iᵀ + Σ_m (J_τ[i, m] tsig_m)² (the second term only when
    ``tsig`` has entries), J = ekf.tension_jacobians' J and J_τ from the λ and G⁻¹
    that :func:`_tension` left in ``tw`` (term for term; NaN where G took the SVD: ekf.TENSION_COND_MAX). Disturbance
    states in x (P of 2s + nd rows) enter as the torques they are: their columns of J are J_τ."""
    a, r, l0, minv, visc = mdl.a, mdl.r, mdl.l0, mdl.minv, mdl.visc
    f, Ginv, lam, dl, B, J = tw.f, tw.Ginv, tw.lam, tw.dl, tw.B, tw.J
    n = a.shape[0]
    s = 3 + n
    ns = 2 * s
    if not well:
        for i in range(n):
            TSIG[row, i] = np.nan
        return
    lsum = 0.0
    for i in range(n):
        lsum += lam[i, 0]
    for j in range(3):
        acc = 0.0
        for i in range(n):
            acc += (x[s + j] - a[i, j]) * lam[i, 0]
        dl[j] = acc
    # B = db − dG λ over its non-zeros (column by column of x = [ṗ; θ̇; p; θ]): the ṗ columns are 4 ṗ_j in every
    # row, the θ̇ and θ ones diagonal (B[i, 3 + i], B[i, s + 3 + i]), the p ones full (B[i, s + j])
    for i in range(n):
        li = l0[i] + r[i] * x[s + 3 + i]
        mt = minv[3 + i]
        for j in range(3):
            B[i, s + j] = 2.0 * minv[j] * f[j] - 4.0 * minv[j] * (dl[j] + (x[s + j] - a[i, j]) * lsum)
        B[i, 3 + i] = 2.0 * r[i] * li * mt * visc[i] - 4.0 * r[i] ** 2 * x[3 + i]
        B[i, s + 3 + i] = -2.0 * r[i] ** 2 * mt * f[3 + i] - 8.0 * r[i] ** 3 * li * mt * lam[i, 0]
    for i in range(n):  # J = 2 diag(l) G⁻¹ B + 2 r_i λ_i at θ_i
        li2 = 2.0 * (l0[i] + r[i] * x[s + 3 + i])
        gsum = 0.0
        for m in range(n):
            gsum += Ginv[i, m]
            J[i, 3 + m] = li2 * (Ginv[i, m] * B[m, 3 + m])
            J[i, s + 3 + m] = li2 * (Ginv[i, m] * B[m, s + 3 + m])
        for j in range(3):
            J[i, j] = li2 * (gsum * (4.0 * x[j]))
            acc = 0.0
            for m in range(n):
                acc += Ginv[i, m] * B[m, s + j]
            J[i, s + j] = li2 * acc
        J[i, s + 3 + i] += 2.0 * r[i] * lam[i, 0]
    ne = P.shape[0]
    for i in range(n):  # J_τ on the d columns (as the torque-σ term below)
        for m in range(ne - ns):
            lm = l0[m] + r[m] * x[s + 3 + m]
            J[i, ns + m] = 2.0 * (l0[i] + r[i] * x[s + 3 + i]) * Ginv[i, m] * (-2.0 * r[m] * lm * minv[3 + m])
    for i in range(n):  # J_i P J_iᵀ over P's upper triangle (P symmetric)
        var = 0.0
        for c in range(ne):
            acc = 0.5 * P[c, c] * J[i, c]
            for e in range(c + 1, ne):
                acc += P[c, e] * J[i, e]
            var += J[i, c] * acc
        var *= 2.0
        if tsig.shape[0] > 0:
            for m in range(n):
                lm = l0[m] + r[m] * x[s + 3 + m]
                jt = 2.0 * (l0[i] + r[i] * x[s + 3 + i]) * Ginv[i, m] * (-2.0 * r[m] * lm * minv[3 + m]) * tsig[m]
                var += jt * jt
        TSIG[row, i] = math.sqrt(max(var, 0.0))


@_inline
def _transition(x, tau, dt, decay, need_avv, q_cached, mdl, form, ws, XN, row, Avv):
    """XN[row] = [q̇ + Δt q̈; q + Δt q̇] (eqs 33–34) and A_vv at x under the motor torques ``tau`` (+ d), and
    d ← ``decay`` d when x carries disturbance torques d (ekf.Disturbance).

    ``q_cached``: x's q equals that of the previous call, whose q-dependent parts are reused.
    """
    a, r, l0, w, visc, mass, grav = mdl.a, mdl.r, mdl.l0, mdl.w, mdl.visc, mdl.mass, mdl.grav
    kind, c1, c2, c3 = form.kind, form.c1, form.c2, form.c3
    Pq3, pqm, ph, D3, dm, f, qdd, Ms = ws.Pq3, ws.pqm, ws.ph, ws.D3, ws.dm, ws.f, ws.qdd, ws.Ms
    piv, G, Vn, sig, Bp = ws.piv, ws.G, ws.Vn, ws.sig, ws.Bp
    n = a.shape[0]
    s = 3 + n
    if not q_cached:
        _geometry(x, s, a, r, l0, Pq3, pqm, ph)
        if kind == 0:
            _damped_pinv(Pq3, pqm, w, 1.0 / c3, Vn, piv, Ms, Bp)
        else:
            _uk_q(Pq3, pqm, w, kind == 2, G, Vn, sig, Bp, Ms, piv)
    _forces(x, tau, visc, mass, grav, f)
    for i in range(n):  # D = Φ̇_q + c1 Φ_q (c1 = 2ξω or 2χ), Φ̇_q row i = 2 [ṗᵀ, 0…, −r_i² θ̇_i, …0]
        for k in range(3):
            D3[i, k] = 2.0 * x[k] + c1 * Pq3[i, k]
        dm[i] = -2.0 * r[i] ** 2 * x[3 + i] + c1 * pqm[i]
    _uk_qd(x, ws, w, c2, need_avv, Avv)  # c2 = ω² or φ²
    for j in range(s):
        XN[row, j] = x[j] + dt * qdd[j]
        XN[row, s + j] = x[s + j] + dt * x[j]
    for i in range(2 * s, x.shape[0]):
        XN[row, i] = decay * x[i]


# ---------------------------------------------------------------------------------------------------
# covariance algebra (inner loops run along contiguous rows; every sum keeps its term order)
# ---------------------------------------------------------------------------------------------------
@_inline
def _predict_cov_blocks(P, Avv, Avq, stiff, Gd, decay, dt, Qd, Ft, Fq, T1):
    """P ← A P Aᵀ + Q for A = [[F, 0], [Δt I, I]], F = I + Δt A_vv (eq 35), by s × s blocks, with Δt A_vq (the
    constraint stiffness) in the top right block when ``stiff``; with nd disturbance states (P of 2s + nd rows)
    A = [[F, Δt A_vq, G_d], [Δt I, I, 0], [0, 0, a I]], G_d = h ∂q̈/∂d, a = ``decay``.

    With T1 = F [Pvv Pvq Pvd] + Δt A_vq [Pq·] + G_d [Pd·] (the top block row of A P), T2 = Δt [Pv·] + [Pq·] (the
    middle one) and a [Pd·] (the bottom one), A P Aᵀ = [[T1_v Fᵀ + Δt T1_q A_vqᵀ + T1_d G_dᵀ, Δt T1_v + T1_q, a T1_d],
    [·, Δt T2_v + T2_q, a T2_d], [·, ·, a² Pdd]]; the result is symmetric, so only its upper triangle is computed
    (T2 entry by entry) and mirrored. Without disturbance states the d terms are empty loops.
    """
    s = Avv.shape[0]
    ns = 2 * s
    ne = P.shape[0]
    nd = ne - ns
    for i in range(s):
        for j in range(s):
            Ft[j, i] = (1.0 if i == j else 0.0) + dt * Avv[i, j]
            if stiff:
                Fq[j, i] = dt * Avq[i, j]
    for i in range(s):
        for j in range(ne):
            T1[i, j] = 0.0
        for k in range(s):
            fik = Ft[k, i]
            for j in range(ne):
                T1[i, j] += fik * P[k, j]
        if stiff:
            for k in range(s):
                qik = Fq[k, i]
                for j in range(ne):
                    T1[i, j] += qik * P[s + k, j]
        for k in range(nd):
            gik = Gd[i, k]
            for j in range(ne):
                T1[i, j] += gik * P[ns + k, j]
    for i in range(s):  # qq and qd blocks first: they read the old P
        for j in range(i, s):
            t2_v = dt * P[i, j] + P[s + i, j]
            t2_q = dt * P[i, s + j] + P[s + i, s + j]
            P[s + i, s + j] = t2_v * dt + t2_q
        for j in range(nd):
            P[s + i, ns + j] = decay * (dt * P[i, ns + j] + P[s + i, ns + j])
    for i in range(nd):
        for j in range(i, nd):
            P[ns + i, ns + j] = decay * (decay * P[ns + i, ns + j])
    for i in range(s):
        for j in range(s):
            P[i, s + j] = T1[i, j] * dt + T1[i, s + j]
        for j in range(nd):
            P[i, ns + j] = decay * T1[i, ns + j]
        for j in range(i, s):
            acc = 0.0
            for k in range(s):
                acc += T1[i, k] * Ft[k, j]
            if stiff:
                for k in range(s):
                    acc += T1[i, s + k] * Fq[k, j]
            for k in range(nd):
                acc += T1[i, ns + k] * Gd[j, k]
            P[i, j] = acc
    for i in range(ne):
        P[i, i] += Qd[i]
        for j in range(i + 1, ne):
            P[j, i] = P[i, j]


@_inline
def _predict_cov_dense(P, A, Qd, At, T):
    """P ← A P Aᵀ + Q for a dense A (the exact Jacobian); upper triangle of T Aᵀ, mirrored."""
    m = A.shape[0]
    for i in range(m):
        for j in range(m):
            At[j, i] = A[i, j]
            T[i, j] = 0.0
    for i in range(m):
        for k in range(m):
            c = A[i, k]
            for j in range(m):
                T[i, j] += c * P[k, j]
    for i in range(m):
        for j in range(i, m):
            P[i, j] = 0.0
        for k in range(m):
            c = T[i, k]
            for j in range(i, m):
                P[i, j] += c * At[k, j]
        P[i, i] += Qd[i]
    for i in range(m):
        for j in range(i + 1, m):
            P[j, i] = P[i, j]


@_inline
def _correct(x, P, theta, k, obs, s, rdiag, qstep, dt_step, cw):
    """ekf.correct: eqs 36, 38–40 with the finite angles of sample k; returns (number used, NIS or NaN,
    log det S or NaN).

    ``qstep`` (2, n): each motor's quantisation step Δ and the rounding variance its R holds (Tuning.quant_var_diag).
    A reading equal to the previous sample's on a motor with a quantisation step (Δ > 0) gets
    ``ekf.repeat_variance`` (the predicted RMS speed's displacement over ``dt_step``), one that changed by
    one step ``ekf.fresh_reading``'s mean and variance.
    H selects x[idx]: S = P[idx, idx] + R, Kᵀ = S⁻¹ P[idx, :] (LU solve), and the Joseph form
    P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ = G − G[:, idx] Kᵀ + r K Kᵀ with G = P − K P[idx, :], written
    entry by entry over the upper triangle (P⁺ is symmetric) with the m-term sums in registers.
    """
    idx, nu, S, piv, Kt, K, PH, Gi, v1, rs = cw.idx, cw.nu, cw.S, cw.piv, cw.Kt, cw.K, cw.PH, cw.Gi, cw.v1, cw.rs
    ns = x.shape[0]
    m = 0
    for c in range(obs.shape[0]):
        v = theta[k, obs[c]]
        if math.isfinite(v):
            idx[m] = s + 3 + obs[c]
            nu[m] = v - x[s + 3 + obs[c]]
            rs[m] = rdiag[obs[c]]
            st = qstep[0, obs[c]]
            if st > 0.0 and k >= 2:  # from k = 2, as ekf
                j = 3 + obs[c]
                nu[m], rs[m] = quantised_reading(nu[m], rs[m], v, theta[k - 1, obs[c]], st, qstep[1, obs[c]],
                                                 math.sqrt(x[j] ** 2 + P[j, j]), dt_step)
            m += 1
    if m == 0:
        return 0, np.nan, np.nan
    for a in range(m):
        for b in range(m):
            S[a, b] = P[idx[a], idx[b]]
        S[a, a] = S[a, a] + rs[a]
        for j in range(ns):
            Kt[a, j] = P[idx[a], j]  # H P
            PH[j, a] = P[j, idx[a]]  # P Hᵀ
    _lu(S, piv, m)
    logdet = 0.0  # log det S = Σ log |U_aa| of the LU factors (S is positive definite)
    for a in range(m):
        logdet += math.log(abs(S[a, a]))
    _lu_solve(S, piv, m, Kt, ns)  # Kᵀ = S⁻¹ H P, no explicit inverse
    for j in range(ns):
        acc = 0.0
        for a in range(m):
            K[j, a] = Kt[a, j]
            acc += Kt[a, j] * nu[a]
        x[j] = x[j] + acc
    r0 = rs[0]
    for a in range(m):  # R/r0, once (rs is not needed after)
        rs[a] = rs[a] / r0
    for i in range(ns):
        for a in range(m):  # G[i, idx] (read before row i of P is overwritten)
            acc = 0.0
            for b in range(m):
                acc += K[i, b] * PH[idx[a], b]
            Gi[a] = P[i, idx[a]] - acc
        for j in range(i, ns):
            g = 0.0
            gk = 0.0
            kk = 0.0
            for a in range(m):
                g += K[i, a] * PH[j, a]
                gk += Gi[a] * K[j, a]
                kk += K[i, a] * (K[j, a] * rs[a])  # K R Kᵀ = r0 K (R/r0) Kᵀ, as ekf.correct
            P[i, j] = ((P[i, j] - g) - gk) + r0 * kk
    for i in range(ns):
        for j in range(i + 1, ns):
            P[j, i] = P[i, j]
    for a in range(m):  # NIS = νᵀ S⁻¹ ν, reusing the factors of S
        v1[a, 0] = nu[a]
    _lu_solve(S, piv, m, v1, 1)
    nis = 0.0
    for a in range(m):
        nis += nu[a] * v1[a, 0]
    return m, nis, logdet


@_inline
def _scalar_update(x, P, x0, hc, hv, b, nnz, nu, rb, u, pending, up, invp):
    """ekf.scalar_update of row b of H (``nnz`` non-zeros at columns hc[b], values hv[b]), linearised at x₀, but
    for P's own update (:func:`_downdate`): innovation v = ν − h (x − x₀), u = P h (a sum of rows of the symmetric
    P), s = hᵀu + r, x ← x + u v/s. With ``pending`` P is read as P − (up upᵀ) ``invp`` entry by entry, the
    update before it, not yet written: the bits that P would hold. Returns (v, s)."""
    ns = x.shape[0]
    for j in range(ns):
        u[j] = 0.0
    v = nu
    for e in range(nnz):
        c = hc[b, e]
        he = hv[b, e]
        v -= he * (x[c] - x0[c])
        if pending:
            uc = up[c]
            for j in range(ns):
                u[j] += he * (P[c, j] - (uc * up[j]) * invp)
        else:
            for j in range(ns):
                u[j] += he * P[c, j]
    sb = rb
    for e in range(nnz):
        sb += hv[b, e] * u[hc[b, e]]
    gain = v / sb
    for j in range(ns):
        x[j] = x[j] + u[j] * gain
    return v, sb


@_inline
def _downdate(P, u, ia, w, ib):
    """P ← (P − u uᵀ ia) − w wᵀ ib entry by entry: two scalar updates' P ← P − u uᵀ/s in one pass, each entry
    rounded as the two passes would (exactly symmetric: u_i u_j = u_j u_i)."""
    ns = P.shape[0]
    for i in range(ns):
        ui = u[i]
        wi = w[i]
        for j in range(ns):
            P[i, j] = (P[i, j] - (ui * u[j]) * ia) - (wi * w[j]) * ib


@_inline
def _gain_add(Kt, hc, hv, nnz, b, sb, u):
    """ekf.sequential_update's gain: update b adds (u/s)(e_b − h_b K) to K (x − x₀ = K ν), Kᵀ in ``Kt``."""
    for a in range(Kt.shape[0]):
        c = 1.0 if a == b else 0.0
        for e in range(nnz):
            c -= hv[b, e] * Kt[a, hc[b, e]]
        c = c / sb
        for j in range(Kt.shape[1]):
            Kt[a, j] += c * u[j]


@_inline
def _euler_jacobian(A, Avv, Avq, Gd, decay, h, stiff):
    """A = [[I + h A_vv, h A_vq], [h I, I]]: eq 35, with ekf.constraint_stiffness's A_vq when ``stiff`` (else 0);
    with disturbance states (A of 2s + nd rows) A = [[·, ·, G_d], [·, ·, 0], [0, 0, a I]] (G_d = h ∂q̈/∂d)."""
    s = Avv.shape[0]
    ne = A.shape[0]
    for i in range(ne):
        for j in range(ne):
            A[i, j] = 1.0 if i == j else 0.0
    for i in range(s):
        for j in range(s):
            A[i, j] += h * Avv[i, j]
            if stiff:
                A[i, s + j] = h * Avq[i, j]
        A[s + i, i] = h
        for k in range(ne - 2 * s):
            A[i, 2 * s + k] = Gd[i, k]
    for i in range(2 * s, ne):
        A[i, i] = decay


@_inline
def _dqdd_dtau(w, Bp, pqm, j, i):
    """∂q̈_j/∂τ_i = (M^{−½} (I − W B) M^{−½})_{j, 3+i} (consider.accel_tau: q̈ is linear in f; B = Φ_q M^{−½} has
    one entry pqm_i w_{3+i} in column 3 + i), W = Bp the formulation's generalised inverse."""
    wt = w[3 + i]
    return w[j] * ((1.0 if j == 3 + i else 0.0) - Bp[j, i] * (pqm[i] * wt)) * wt


@_inline
def _disturbance_input(mdl, ws, h, Gd):
    """G_d = h ∂q̈/∂d (s × nd), the disturbance torques' column block of A (nd = 0: nothing), from the transition's
    q-parts (ws.Bp, ws.pqm)."""
    s = Gd.shape[0]
    for j in range(s):
        for i in range(Gd.shape[1]):
            Gd[j, i] = h * _dqdd_dtau(mdl.w, ws.Bp, ws.pqm, j, i)


@_inline
def _process_noise(proc, h, Qa):
    """Q's diagonal over a (sub)step of length h into Qa: Q, then the disturbance's σ² (1 − a²), a = exp(−h/τ_c)
    (ekf.Disturbance); returns a (1.0 without disturbance states)."""
    Qd, dvar = proc.Qd, proc.dvar
    ns = Qd.shape[0]
    for i in range(ns):
        Qa[i] = Qd[i]
    if dvar.shape[0] == 0:
        return 1.0
    a = math.exp(-h / proc.tau_c)
    for i in range(dvar.shape[0]):
        Qa[ns + i] = dvar[i] * (1.0 - a * a)
    return a


@_inline
def _predict(x, P, tau, h, nsub, exact, stiff, mdl, form, proc, ws, pw, want_a):
    """ekf.predict: ``nsub`` sub-steps of length h of eqs 33–35 and 37 from (x, P) in place, input ``tau``
    held; with ``want_a`` the step's A (the product over its sub-steps) in ``pw.Astep``. x of 2s + nd entries
    carries nd disturbance torques (``proc``: :class:`Process`), A then their blocks (:func:`_euler_jacobian`;
    the exact one differences them too)."""
    ne = x.shape[0]
    s = (ne - proc.dvar.shape[0]) // 2
    false = nsub < 0  # a run-time False: a literal False would compile a second specialisation of callees
    XN, xx, Avv, A, Astep, Atmp, Gd, Qa = pw.XN, pw.xx, pw.Avv, pw.A, pw.Astep, pw.Atmp, pw.Gd, pw.Qa
    a = _process_noise(proc, h, Qa)
    n_eval = 1 + 2 * ne if exact else 1  # transitions per (sub)step: x, then x ± h e_c for the exact A_d
    for _j in range(nsub):
        for i in range(ne):
            xx[i] = x[i]
        for e in range(n_eval):
            c = (e - 1) // 2  # the column of A_d this evaluation belongs to (e ≥ 1)
            row = 0 if e == 0 else 1 + (e - 1) % 2
            hc = 1e-7 * max(1.0, abs(x[c])) if e else 0.0  # transition_jacobian's step rule
            if e:
                xx[c] = x[c] + hc if row == 1 else x[c] - hc
            # velocity columns (c < s) change q̇ only: they reuse the q-parts of the evaluation at x
            _transition(xx, tau, h, a, (not exact) if e == 0 else false, e > 0 and c < s, mdl, form, ws, XN, row,
                        Avv)
            if row == 2:  # central difference of the discrete transition
                xx[c] = x[c]
                for i in range(ne):
                    A[i, c] = (XN[1, i] - XN[2, i]) / (2 * hc)
        if exact:
            _predict_cov_dense(P, A, Qa, pw.At, pw.T)
        else:
            _disturbance_input(mdl, ws, h, Gd)
            if stiff:
                _stiffness(mdl, form, ws, pw.Avq)
            _predict_cov_blocks(P, Avv, pw.Avq, stiff, Gd, a, h, Qa, pw.Ft, pw.Fq, pw.T1)
        if want_a:
            if not exact:
                _euler_jacobian(A, Avv, pw.Avq, Gd, a, h, stiff)
            if _j == 0:
                Astep[:] = A
            else:
                _matmul(A, Astep, Atmp)
                Astep[:] = Atmp
        for i in range(ne):
            x[i] = XN[0, i]


@_inline
def _a_times_p(pw, P, h, exact, out):
    """out = A P for the A of a one-sub-step :func:`_predict` from P: the dense prediction's T (exact), else
    [T1; h P_v + P_q; a P_d] (:func:`_predict_cov_blocks`' T1, a = A's d diagonal)."""
    ne = P.shape[0]
    s = pw.T1.shape[0]
    if exact:
        for i in range(ne):
            for j in range(ne):
                out[i, j] = pw.T[i, j]
        return
    for i in range(s):
        for j in range(ne):
            out[i, j] = pw.T1[i, j]
            out[s + i, j] = h * P[i, j] + P[s + i, j]
    for i in range(2 * s, ne):
        a = pw.A[i, i]
        for j in range(ne):
            out[i, j] = a * P[i, j]


@_inline
def _stiffness(mdl, form, ws, Avq):
    """ekf.constraint_stiffness from the transition's q-parts: −c2 M^{−½} Bp Φ_q with Bp = W (penalty,
    c2 = ω²), B⁺ (UK) or N Bᵀ (UKP), c2 = φ² (in ws.Bp)."""
    Pq3, pqm, Bp, w = ws.Pq3, ws.pqm, ws.Bp, mdl.w
    n = Pq3.shape[0]
    s = 3 + n
    for j in range(s):
        for k in range(3):
            acc = 0.0
            for i in range(n):
                acc += Bp[j, i] * Pq3[i, k]
            Avq[j, k] = -(form.c2 * (w[j] * acc))
        for i in range(n):
            Avq[j, 3 + i] = -(form.c2 * (w[j] * (Bp[j, i] * pqm[i])))


@_jit
def _constrain(x, P, mdl, rc_phi, rc_phid, kw, gain):
    """ekf.constrain: Φ(q) = 0 and Φ_q q̇ = 0 as 2n scalar pseudo-measurements (ekf.sequential_update).

    H_c = [[0, Φ_q], [Φ_q, Φ̇_q]] and g = [Φ; Φ_q q̇] at the prior x₀; row b of H_c has ``nnz[b]`` non-zeros
    (4 in Φ's rows, 8 in Φ_q q̇'s), at columns ``hc[b]`` with values ``hv[b]``, so u = P h is a sum of as
    many rows of P (P symmetric) and each update is P ← P − u uᵀ/s, both triangles at once, two updates a pass
    over P (:func:`_downdate`; the second reads the first's P entry by entry: the same bits as one by one).
    """
    a, r, l0 = mdl.a, mdl.r, mdl.l0
    g, hc, hv, nnz, u, x0 = kw.g, kw.hc, kw.hv, kw.nnz, kw.u, kw.x0
    Pq3, pqm = kw.Pq3, kw.pqm
    n = a.shape[0]
    s = 3 + n
    ne = x.shape[0]  # 2s, or 2s + nd with disturbance states (H_c's columns for them are 0)
    _geometry(x, s, a, r, l0, Pq3, pqm, kw.ph)
    for i in range(n):  # g = [Φ; Φ_q q̇] and the rows of H_c at x₀
        b = n + i
        for j in range(3):
            hc[i, j] = s + j
            hv[i, j] = Pq3[i, j]
            hc[b, j] = j
            hv[b, j] = Pq3[i, j]
            hc[b, 4 + j] = s + j
            hv[b, 4 + j] = 2.0 * x[j]
        hc[i, 3] = s + 3 + i
        hv[i, 3] = pqm[i]
        hc[b, 3] = 3 + i
        hv[b, 3] = pqm[i]
        hc[b, 7] = s + 3 + i
        hv[b, 7] = -2.0 * r[i] ** 2 * x[3 + i]
        nnz[i] = 4
        nnz[b] = 8
        g[i] = kw.ph[i]
        g[b] = _sparse_times(Pq3, pqm, x, i)
    for j in range(ne):
        x0[j] = x[j]
    H, Kt = kw.H, kw.Kt
    if gain:  # for the consider sensitivity (consider.constrain_sensitivity): H_c dense, Kᵀ from zero
        for b in range(2 * n):
            for j in range(ne):
                H[b, j] = 0.0
                Kt[b, j] = 0.0
            for e in range(nnz[b]):
                H[b, hc[b, e]] = hv[b, e]
    w = kw.w
    for b in range(0, 2 * n, 2):  # 2n updates in pairs: P written once a pair, each entry's bits as in turn
        _, sa = _scalar_update(x, P, x0, hc, hv, b, nnz[b], -g[b], rc_phi if b < n else rc_phid, u, False, u, 0.0)
        if gain:
            _gain_add(Kt, hc, hv, nnz[b], b, sa, u)
        ia = 1.0 / sa
        c = b + 1
        _, sc = _scalar_update(x, P, x0, hc, hv, c, nnz[c], -g[c], rc_phi if c < n else rc_phid, w, True, u, ia)
        if gain:
            _gain_add(Kt, hc, hv, nnz[c], c, sc, w)
        _downdate(P, u, ia, w, 1.0 / sc)


# ---------------------------------------------------------------------------------------------------
# the consider sensitivity D = ∂e/∂g (cdpr_cli.core.estimators.consider), g = [a_1x … a_nz, l0_1 … l0_n]
# ---------------------------------------------------------------------------------------------------
@_inline
def _phi_g(Pq3, pqm, r, i, col, n):
    """∂Φ_i/∂g_col (consider.phi_g) from Φ_q: −2 (p − a_i)_k = −Pq3[i, k], −2 l_i = pqm_i / r_i; 0 off cable i."""
    if col < 3 * n:
        return -Pq3[i, col - 3 * i] if col // 3 == i else 0.0
    return pqm[i] / r[i] if col - 3 * n == i else 0.0


@_inline
def _accel_g(mdl, form, ws, Ag):
    """consider.accel_g from the transition's q-parts: −c2 M^{−½} W Φ_g (penalty −M̄⁻¹ αω² Φ_qᵀΦ_g = −ω² M^{−½} W Φ_g,
    UK/UKP −φ² M^{−½} B⁺ Φ_g), W in ws.Bp."""
    Pq3, pqm, r, w = ws.Pq3, ws.pqm, mdl.r, mdl.w
    n = Pq3.shape[0]
    s = 3 + n
    ng = 4 * n
    for j in range(s):
        for c in range(ng):
            i = c // 3 if c < 3 * n else c - 3 * n  # the cable of parameter c
            pg = _phi_g(Pq3, pqm, r, i, c, n)
            Ag[j, c] = -(form.c2 * (w[j] * (ws.Bp[j, i] * pg)))
        for i in range(Ag.shape[1] - ng):  # consider.accel_tau: a stated ripple's torque biases
            Ag[j, ng + i] = _dqdd_dtau(w, ws.Bp, pqm, j, i)


@_inline
def _consider_predict(x, D, tau, h, nsub, mdl, form, proc, cs):
    """ekf.predict_consider: D ← A D + [h ∂q̈/∂g; 0] over ``nsub`` sub-steps from the posterior x (not changed),
    A = eq 35's with the constraint stiffness, and the disturbance states' blocks when x carries them."""
    ne, ng = D.shape[0], D.shape[1]
    nd = proc.dvar.shape[0]
    ns = ne - nd
    s = ns // 2
    ws, xx, XN, Avv, Avq, Ag, Dn, Gd = cs.ws, cs.xx, cs.XN, cs.Avv, cs.Avq, cs.Ag, cs.Dn, cs.Gd
    a = 1.0 if nd == 0 else math.exp(-h / proc.tau_c)  # _process_noise's decay
    for i in range(ne):
        xx[i] = x[i]
    for _j in range(nsub):
        _transition(xx, tau, h, a, True, False, mdl, form, ws, XN, 0, Avv)
        _stiffness(mdl, form, ws, Avq)
        _accel_g(mdl, form, ws, Ag)
        _disturbance_input(mdl, ws, h, Gd)
        for i in range(s):
            for c in range(ng):
                acc = 0.0
                for j in range(s):
                    acc += Avv[i, j] * D[j, c] + Avq[i, j] * D[s + j, c]
                gd = 0.0
                for k in range(nd):
                    gd += Gd[i, k] * D[ns + k, c]
                Dn[i, c] = (D[i, c] + h * (acc + Ag[i, c])) + gd
                Dn[s + i, c] = D[s + i, c] + h * D[i, c]
        for i in range(nd):
            for c in range(ng):
                Dn[ns + i, c] = a * D[ns + i, c]
        for i in range(ne):
            xx[i] = XN[0, i]
            for c in range(ng):
                D[i, c] = Dn[i, c]


@_inline
def _consider_correct(D, K, idx, m, T):
    """consider.correct_sensitivity: D ← D − K D[idx] (H selects x[idx]; K from :func:`_correct`)."""
    ns, ng = D.shape[0], D.shape[1]
    for a in range(m):
        for c in range(ng):
            T[a, c] = D[idx[a], c]
    for i in range(ns):
        for c in range(ng):
            acc = 0.0
            for a in range(m):
                acc += K[i, a] * T[a, c]
            D[i, c] = D[i, c] - acc


@_inline
def _consider_constraint_g(x, mdl, hg):
    """∂[Φ; Φ_q q̇]/∂g at x (consider.phi_g, consider.phi_dot_g), before the constraint update moves x."""
    a, r, l0 = mdl.a, mdl.r, mdl.l0
    n = a.shape[0]
    s = 3 + n
    for i in range(2 * n):
        for c in range(hg.shape[1]):  # a stated ripple's torque-bias columns stay 0
            hg[i, c] = 0.0
    for i in range(n):
        for k in range(3):
            hg[i, 3 * i + k] = -2.0 * (x[s + k] - a[i, k])
            hg[n + i, 3 * i + k] = -2.0 * x[k]
        hg[i, 3 * n + i] = -2.0 * (l0[i] + r[i] * x[s + 3 + i])
        hg[n + i, 3 * n + i] = -2.0 * r[i] * x[3 + i]


@_inline
def _consider_constrain(D, kw, hg, T):
    """consider.constrain_sensitivity: D ← D − K (H_c D + ∂h_c/∂g), H_c and Kᵀ from :func:`_constrain`."""
    H, Kt = kw.H, kw.Kt
    m, ns = H.shape[0], H.shape[1]
    ng = D.shape[1]
    for b in range(m):
        for c in range(ng):
            acc = 0.0
            for j in range(ns):
                acc += H[b, j] * D[j, c]
            T[b, c] = acc + hg[b, c]
    for i in range(ns):
        for c in range(ng):
            acc = 0.0
            for b in range(m):
                acc += Kt[b, i] * T[b, c]
            D[i, c] = D[i, c] - acc


@_inline
def _consider_out(P, D, sig_g, SIG, COVC, row, record):
    """SIG[row] = √diag(P + D Σ_g Dᵀ) (ekf.posterior_sigma); COVC[row] ← packed D Σ_g Dᵀ when ``record``."""
    ns, ng = D.shape[0], D.shape[1]
    c = 0
    for i in range(ns):
        acc = 0.0
        for k in range(ng):
            v = D[i, k] * sig_g[k]
            acc += v * v
        SIG[row, i] = math.sqrt(max(P[i, i] + acc, 0.0))
        if record:
            for j in range(i, ns):
                acc = 0.0
                for k in range(ng):
                    acc += (D[i, k] * sig_g[k]) * (D[j, k] * sig_g[k])
                COVC[row, c] = acc
                c += 1


@_inline
def _matmul(A, B, out):
    """out = A B for square A, B, each entry summed over k in order (the loops' products, one place)."""
    m = A.shape[0]
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc


@_inline
def _triangle(P, v, row, pack):
    """Row ``row`` of packed upper triangles ← P (``pack``, ekf.pack_upper) or P ← it (ekf.unpack_upper)."""
    ns = P.shape[0]
    c = 0
    for i in range(ns):
        for j in range(i, ns):
            if pack:
                v[row, c] = P[i, j]
            else:
                P[i, j] = v[row, c]
                P[j, i] = v[row, c]
            c += 1


@_inline
def _substeps(gap, dts, dtn, i):
    """ekf.Steps.substeps of step i: (number of sub-steps, their length), a gap sub-stepped at ``dtn``."""
    dt = dts[i]
    if gap[i]:
        m = int(math.ceil(dt / dtn))
        return m, dt / m
    return 1, dt


@_inline
def _input(tau_in, k, x, fric, coul, eps, tau, kt):
    """ekf.input_torques of sample k: the logged effort times ``kt`` (the torque constants for currents,
    ones for torques; the product numpy's conversion would give), minus the estimated Coulomb
    friction (eq 48), its level rippling with the estimated angle where ``coul[1]`` states a ripple."""
    n = tau.shape[0]
    for i in range(n):
        tau[i] = kt[i] * tau_in[k, i]
        if fric:
            level = coul[0, i]
            if coul[1, i] != 0.0:  # F̄_C (1 + ρ sin(N θ̂ + φ)), θ̂ = x[s + 3 + i], s = 3 + n
                level = level * (1.0 + coul[1, i] * math.sin(coul[2, i] * x[6 + n + i] + coul[3, i]))
            tau[i] = tau[i] - level * math.tanh(x[3 + i] / eps)


@_inline
def _check(x, P, centre, s):
    """ekf.check_step: 0 fine, 1 not finite, 2 negative variance, 3 left the workspace."""
    ns = x.shape[0]
    finite = True
    dmax = -np.inf
    dmin = np.inf
    for i in range(ns):
        d = P[i, i]
        if not (math.isfinite(x[i]) and math.isfinite(d)):
            finite = False
        dmax = max(dmax, d)
        dmin = min(dmin, d)
    if not finite:
        return 1
    if dmin < -1e-12 * max(1.0, dmax):
        return 2
    far = 0.0
    for i in range(3):
        far = max(far, abs(x[s + i] - centre[i]))
    if far > 100.0:
        return 3
    return 0


@_jit
def run_chunk(k0, k1, N, base, steps, inp, mdl, form, opts, noise, centre, x, P, out, cons):
    """Filter steps k0 ≤ k < k1 (k ≥ 1) of ekf.run_filter over a log of N samples, carrying x and P in
    place (x of 2s + nd entries, P of as many rows: nd disturbance torques when ``noise.proc`` states them,
    ekf.Disturbance); the last-sample tension when k1 = N. Sample k is row k − ``base`` of the outputs (X … GAPS),
    so a chunk's outputs need only its own rows (base = k0 − 1: the tension of sample k0 − 1 lands in row 0);
    step k−1 → k is entry k − 1 − ``base`` of ``gap`` and ``dts`` (the chunk's steps only; ``dtn`` the
    nominal period a gap is sub-stepped at, ekf.Steps).

    Every row k0 − ``base`` … k1 − 1 − ``base`` of the outputs is written (NaN where a step has no value), so
    the caller allocates them empty, and GAPS, NOBS zeroed: the calling thread needs the GIL for nothing
    but allocating and the call itself (the filter streams beside the writers, which hold it).
    ``steps`` :class:`Steps`, ``inp`` :class:`LogInputs`, ``mdl`` a :class:`Model`, ``form`` a :class:`Form`,
    ``opts`` :class:`Options`, ``noise`` :class:`Noise`, ``out`` :class:`Outputs` (X … COVC below), ``cons``
    :class:`Consider` (D, sig_g below); ``centre`` the workspace's, for the divergence check. TP, TC receive the
    prediction and correction times in s (NaN untimed); NIS and LDS the NIS and log det S of each correction
    (NaN without one); COV (rows × 2s(2s+1)/2, or no rows) the
    packed posterior P of each sample when it has rows. D (2s + nd × 4n, or no columns) the consider sensitivity,
    carried in place, with the geometry's 1σ ``sig_g``: SIG then includes D Σ_g Dᵀ, packed into COVC when it has rows.
    Returns (status, k): 0 = fine, 1 = not finite, 2 = negative variance, 3 = left the workspace, at step k.
    """
    gap, dts, dtn = steps.gap, steps.dts, steps.dtn
    tau_in, theta, obs = inp.tau_in, inp.theta, inp.obs
    proc, rdiag, qstep, tsig = noise.proc, noise.rdiag, noise.qstep, noise.tsig
    X, SIG, TEN, TSIG, NIS, LDS, NOBS, TP, TC, GAPS, COV, COVC = out
    D, sig_g = cons.D, cons.sig_g
    n = tau_in.shape[1]
    s = 3 + n
    nd = proc.dvar.shape[0]
    ne = 2 * s + nd
    record = COV.shape[0] > 0
    ws = transition_work(n)
    pw = predict_work(n, nd)
    kw = constraint_work(n, nd)
    tw = tension_work(n, nd)
    m0 = obs.shape[0]
    cw = CorrectionWork(np.empty(m0, dtype=np.int64), np.empty(m0), np.empty((m0, m0)), np.empty(m0, dtype=np.int64),
                        np.empty((m0, ne)), np.empty((ne, m0)), np.empty((ne, m0)), np.empty(m0),
                        np.empty((max(m0, 1), 1)), np.empty(m0))
    tau = np.empty(n)
    t0 = 0
    t1 = 0
    consider = sig_g.shape[0] > 0
    cs = consider_work(n, D.shape[1], nd)
    # k = N is a last, partial pass: only the tension at the last sample (its posterior, its input)
    for k in range(k0, k1 + 1 if k1 == N else k1):
        if opts.timed:
            t0 = _ticks(opts.clock_id)
        # ---- prediction from k−1 (input held over the step: ZOH) ----
        _input(tau_in, k - 1, x, opts.fric, mdl.coul, opts.eps, tau, mdl.kt)
        _tension(x, tau, P, tsig, mdl, tw, TEN, TSIG, k - 1 - base)  # at the posterior of k−1 under its own input
        if k == N:
            break
        m_sub, h = _substeps(gap, dts, dtn, k - 1 - base)
        if consider:
            _consider_predict(x, D, tau, h, m_sub, mdl, form, proc, cs)
        _predict(x, P, tau, h, m_sub, opts.exact, opts.stiff, mdl, form, proc, ws, pw, k < 0)
        if gap[k - 1 - base]:
            GAPS[k - base] = True
        if opts.timed:
            t1 = _ticks(opts.clock_id)
        # ---- correction ----
        NIS[k - base] = np.nan
        LDS[k - base] = np.nan
        if not opts.open_loop:
            mk, nis, lds = _correct(x, P, theta, k, obs, s, rdiag, qstep, h * m_sub, cw)
            if mk:
                NIS[k - base] = nis
                LDS[k - base] = lds
                NOBS[k - base] = mk
                if consider:
                    _consider_correct(D, cw.K, cw.idx, mk, cs.T)
            if opts.constrained:
                if consider:
                    _consider_constraint_g(x, mdl, cs.hg)
                _constrain(x, P, mdl, opts.rc_phi, opts.rc_phid, kw, consider)
                if consider:
                    _consider_constrain(D, kw, cs.hg, cs.T)
        if opts.timed:
            t2 = _ticks(opts.clock_id)
            TP[k - base] = (t1 - t0) * TICK_S
            TC[k - base] = (t2 - t1) * TICK_S
        else:
            TP[k - base] = np.nan
            TC[k - base] = np.nan
        status = _check(x, P, centre, s)
        if status:
            return status, k
        for i in range(ne):
            X[k - base, i] = x[i]
            SIG[k - base, i] = math.sqrt(max(P[i, i], 0.0))
        if consider:
            _consider_out(P, D, sig_g, SIG, COVC, k - base, COVC.shape[0] > 0)
        if record:
            _triangle(P, COV, k - base, True)
    return 0, k1


@_jit
def constrain_state(x, P, mdl, opts, D):
    """The initial state's constraint update (ekf.run_filter does it before the first step), with the
    consider sensitivity D when it has columns."""
    n = mdl.a.shape[0]
    nd = x.shape[0] - 2 * (3 + n)
    kw = constraint_work(n, nd)
    cs = consider_work(n, D.shape[1], nd)
    if D.shape[1] > 0:
        _consider_constraint_g(x, mdl, cs.hg)
    _constrain(x, P, mdl, opts.rc_phi, opts.rc_phid, kw, D.shape[1] > 0)
    if D.shape[1] > 0:
        _consider_constrain(D, kw, cs.hg, cs.T)


@_jit
def consider_out(P, D, sig_g, SIG, COVC, record):
    """:func:`_consider_out` of the initial state (row 0)."""
    _consider_out(P, D, sig_g, SIG, COVC, 0, record)


@_jit
def smooth_chunk(k_hi, k_lo, base, steps, tau_in, mdl, form, opts, proc, filt, xs, Ps, XS, SS, XC):
    """Backward RTS steps k = k_hi − 1 … k_lo of ekf.rts_smooth, carrying the smoothed (xs, Ps) of sample
    k + 1 in place. Sample k is row k − ``base`` of ``filt`` (:class:`Filtered`: the filtered posteriors) and of
    XS, SS (smoothed state and σ); step k → k + 1 is entry k − ``base`` of ``steps``' gap and dts, sub-stepped as
    in :func:`run_chunk`. Each step's prediction is computed again from the filtered posterior (the same bits
    as the forward pass). ``proc`` the :class:`Process` noise; x has 2s + nd entries with nd disturbance states.
    XC (rows, s): the velocities' lag-one cross-covariances diag(C P_k+1|N) of ekf.lag_one_diagonal."""
    gap, dts, dtn = steps.gap, steps.dts, steps.dtn
    Xf, COVf = filt.X, filt.COV
    n = tau_in.shape[1]
    nd = proc.dvar.shape[0]
    ns = 2 * (3 + n) + nd  # the state's entries
    ws = transition_work(n)
    pw = predict_work(n, nd)
    tau = np.empty(n)
    xf = np.empty(ns)
    Pf = np.empty((ns, ns))
    xp = np.empty(ns)
    Pp = np.empty((ns, ns))
    Ct = np.empty((ns, ns))
    D = np.empty((ns, ns))
    T = np.empty((ns, ns))
    piv = np.empty(ns, dtype=np.int64)
    for k in range(k_hi - 1, k_lo - 1, -1):
        row = k - base
        for i in range(ns):
            xf[i] = Xf[row, i]
            xp[i] = xf[i]
        _triangle(Pf, COVf, row, False)
        _triangle(Pp, COVf, row, False)
        _input(tau_in, k, xf, opts.fric, mdl.coul, opts.eps, tau, mdl.kt)
        m_sub, h = _substeps(gap, dts, dtn, row)
        _predict(xp, Pp, tau, h, m_sub, opts.exact, opts.stiff, mdl, form, proc, ws, pw, k >= 0)
        if m_sub == 1:  # A P_f, computed by the prediction: the dense one's T, or the blocks' T1 and its cheap rows
            _a_times_p(pw, Pf, h, opts.exact, Ct)
        else:
            _matmul(pw.Astep, Pf, Ct)  # Cᵀ = P⁻⁻¹ (A P_f)
        for i in range(ns):
            for j in range(ns):
                D[i, j] = Pp[i, j]
        _lu(D, piv, ns)
        _lu_solve(D, piv, ns, Ct, ns)
        for j in range(ns):  # the innovation of the smoothed next state, xs − x⁻
            xp[j] = xs[j] - xp[j]
        for i in range(ns):  # xs ← x_f + C (xs − x⁻)
            acc = 0.0
            for j in range(ns):
                acc += Ct[j, i] * xp[j]
            xs[i] = xf[i] + acc
        for j in range(3 + n):  # diag(C Ps) of the velocities, Ps still the next sample's
            acc = 0.0
            for l in range(ns):
                acc += Ct[l, j] * Ps[l, j]
            XC[row, j] = acc
        for i in range(ns):
            for j in range(ns):
                D[i, j] = Ps[i, j] - Pp[i, j]
        _matmul(D, Ct, T)  # T = (Ps − P⁻) Cᵀ
        for i in range(ns):  # Ps = P_f + C T, symmetrised
            for j in range(i, ns):
                acc = 0.0
                for l in range(ns):
                    acc += Ct[l, i] * T[l, j]
                Ps[i, j] = Pf[i, j] + acc
        for i in range(ns):
            for j in range(i + 1, ns):
                Ps[j, i] = Ps[i, j]
        for i in range(ns):
            XS[row, i] = xs[i]
            SS[row, i] = math.sqrt(max(Ps[i, i], 0.0))
