"""Numba kernels of :mod:`cdpr_cli.core.estimators.rigid_fast`: the rigid-platform EKF's forward pass (imported
lazily: only a compiled rigid run imports numba).

Scalar loops over preallocated work arrays (nothing allocated per step), term for term the numpy reference's:

* the platform's geometry Φ, Φ_q, Φ̇_q, M and the generalized forces of :mod:`cdpr_cli.core.mechanics.rigid`
  (spatial: r, Euler parameters e, θ; planar: x, y, φ, θ), one state at a time;
* the three formulations of :func:`cdpr_cli.core.mechanics.rigid.dynamics` on the augmented system
  M̃ = M + Φ_qᵀKΦ_q = L Lᵀ, B = Φ_q L^{−T}: Udwadia–Kalaba's B⁺ (numpy's pinv) and Udwadia–Kalaba–Phohomsiri's
  N Bᵀ, N = (BᵀB + VVᵀ)⁻¹, from Bᵀ(BBᵀ)⁻¹ while B is well conditioned (pinv then drops nothing; VVᵀ = I − B⁺B),
  else from LAPACK's SVD with the reference's cut-offs; the penalty's push-through form with R = Λ⁻¹ + BBᵀ;
* :func:`cdpr_cli.core.estimators.rigid_ekf.linearised_step`'s forward differences, the same steps h_j: the parts
  of the dynamics that depend on q alone (M, Φ_q, Φ, L, B, B⁺ or R's factors) are computed once for the base state,
  every velocity perturbation and every unit motor force, and again only for the s perturbations of q;
* P⁻ = A P Aᵀ + Γ Σ_τ Γᵀ over A's structure (its lower rows Δt I and I, a disturbance's φ I), the disturbance
  states of :func:`cdpr_cli.core.estimators.rigid_ekf.augmented`;
* the Joseph correction on the observed angles (missing ones skipped), a rounded reading's ν and R by the shared
  rule (:mod:`cdpr_cli.core.estimators._quant_kernels`), symmetrisation, NIS and log det S;
* the held torques of :func:`cdpr_cli.core.estimators.rigid_ekf.held_torques` (eq 48's Coulomb compensation).

``error_model="numpy"``: IEEE division and square roots (a diverging state turns NaN, which the caller checks, and
the loop stops there). No fastmath: the kernels round as IEEE arithmetic (the order of a sum's terms may differ from
numpy's, which the difference Jacobian amplifies as it amplifies any round-off: rigid_fast's docstring).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from cdpr_cli.core.estimators._quant_kernels import quantised_reading
from cdpr_cli.core.estimators._small_linalg import _lu, _lu_solve

_jit = njit(cache=True, error_model="numpy", nogil=True)
_inline = njit(cache=True, error_model="numpy", nogil=True, inline="always")

PENALTY, UK, UKP = 0, 1, 2  # the formulations' ``kernel`` codes
WELL_CONDITIONED = 1e6  # tr(BBᵀ)·‖(BBᵀ)⁻¹B‖²_F ≥ κ₂(B)² below which B⁺ = Bᵀ(BBᵀ)⁻¹ (no SVD)
EPS = 2.220446049250313e-16


# ---------------------------------------------------------------------------------------------------------------
# Geometry, mass matrix and forces of one state


@_inline
def _rot_derivative(e, b, out):
    """∂(A(e) b)/∂e (3 × 4) into out: 2[e0 b + ε × b, (εᵀb) I + ε bᵀ − b εᵀ − e0 b̃] (rigid.rotation_derivative)."""
    e0, ex, ey, ez = e[0], e[1], e[2], e[3]
    bx, by, bz = b[0], b[1], b[2]
    out[0, 0] = 2.0 * (e0 * bx + (ey * bz - ez * by))
    out[1, 0] = 2.0 * (e0 * by + (ez * bx - ex * bz))
    out[2, 0] = 2.0 * (e0 * bz + (ex * by - ey * bx))
    eb = ex * bx + ey * by + ez * bz
    out[0, 1] = 2.0 * eb
    out[0, 2] = 2.0 * (ex * by - bx * ey + e0 * bz)
    out[0, 3] = 2.0 * (ex * bz - bx * ez - e0 * by)
    out[1, 1] = 2.0 * (ey * bx - by * ex - e0 * bz)
    out[1, 2] = 2.0 * eb
    out[1, 3] = 2.0 * (ey * bz - by * ez + e0 * bx)
    out[2, 1] = 2.0 * (ez * bx - bz * ex + e0 * by)
    out[2, 2] = 2.0 * (ez * by - bz * ey - e0 * bx)
    out[2, 3] = 2.0 * eb


@_inline
def _g_matrix(e, G):
    """G(e) = [−ε, −ε̃ + e0 I] (3 × 4) into G (rigid.g_matrix)."""
    e0, x, y, z = e[0], e[1], e[2], e[3]
    G[0, 0], G[1, 0], G[2, 0] = -x, -y, -z
    G[0, 1], G[0, 2], G[0, 3] = e0, z, -y
    G[1, 1], G[1, 2], G[1, 3] = -z, e0, x
    G[2, 1], G[2, 2], G[2, 3] = y, -x, e0


@_inline
def _q_geometry(q, mdl, gw):
    """The parts of the model that depend on q alone: each cable's world lever s_i and ∂s_i/∂(rotation) (Jr),
    d_i = r + s_i − a_i, Φ (nc), Φ_q (nc × s) and M (s × s), into the work tuple ``gw``."""
    kind, dim, k, n, s = mdl[0], mdl[1], mdl[2], mdl[3], mdl[4]
    b, a, l0, rho, jm, mass, inertia = mdl[5], mdl[6], mdl[7], mdl[8], mdl[9], mdl[10], mdl[11]
    Jr, dv, Phi, Aq, M, G, T34 = gw[0], gw[1], gw[2], gw[3], gw[4], gw[5], gw[6]
    for i in range(n):  # Φ_q's pattern is fixed: only its non-zeros are written (the work arrays start at zero)
        if kind == 1:
            _rot_derivative(q[3:7], b[i], Jr[i])
            for c in range(3):
                acc = 0.0
                for m in range(4):
                    acc += Jr[i, c, m] * q[3 + m]
                dv[i, c] = q[c] + 0.5 * acc - a[i, c]
        else:
            cph, sph = math.cos(q[2]), math.sin(q[2])
            sx = b[i, 0] * cph - b[i, 1] * sph
            sy = b[i, 0] * sph + b[i, 1] * cph
            Jr[i, 0, 0] = -sy
            Jr[i, 1, 0] = sx
            dv[i, 0] = q[0] + sx - a[i, 0]
            dv[i, 1] = q[1] + sy - a[i, 1]
        li = l0[i] + rho[i] * q[dim + k + i]
        dd = 0.0
        for c in range(dim):
            dd += dv[i, c] * dv[i, c]
            Aq[i, c] = 2.0 * dv[i, c]
        Phi[i] = dd - li * li
        for m in range(k):
            acc = 0.0
            for c in range(dim):
                acc += dv[i, c] * Jr[i, c, m]
            Aq[i, dim + m] = 2.0 * acc
        Aq[i, dim + k + i] = -2.0 * rho[i] * li
    if kind == 1:
        ee = 0.0
        for m in range(4):
            ee += q[3 + m] * q[3 + m]
            Aq[n, 3 + m] = q[3 + m]
        Phi[n] = 0.5 * (ee - 1.0)
    for i in range(s):
        for j in range(s):
            M[i, j] = 0.0
    for c in range(dim):
        M[c, c] = mass
    if kind == 1:  # 4 GᵀJ'G
        _g_matrix(q[3:7], G)
        for r_ in range(3):
            for m in range(4):
                acc = 0.0
                for c in range(3):
                    acc += inertia[r_, c] * G[c, m]
                T34[r_, m] = acc
        for m in range(4):
            for p in range(4):
                acc = 0.0
                for r_ in range(3):
                    acc += G[r_, m] * T34[r_, p]
                M[3 + m, 3 + p] = 4.0 * acc
    else:
        M[2, 2] = inertia[0, 0]
    for i in range(n):
        M[dim + k + i, dim + k + i] = jm[i]


@_inline
def _qd_geometry(q, qd, mdl, gw, Ad):
    """Φ̇_q (nc × s) at (q, q̇) into Ad, from ``gw``'s levers of q (:func:`_q_geometry`)."""
    kind, dim, k, n = mdl[0], mdl[1], mdl[2], mdl[3]
    b, rho = mdl[5], mdl[8]
    Jr, dv, Jd, ddv = gw[0], gw[1], gw[7], gw[8]
    for i in range(n):  # Φ̇_q's non-zeros only, as Φ_q's
        if kind == 1:
            _rot_derivative(qd[3:7], b[i], Jd)
        else:
            # −(R b) φ̇: Jr holds [−s_y, s_x] of s = R b
            Jd[0, 0] = -Jr[i, 1, 0] * qd[2]
            Jd[1, 0] = Jr[i, 0, 0] * qd[2]
        for c in range(dim):
            acc = 0.0
            for m in range(k):
                acc += Jr[i, c, m] * qd[dim + m]
            ddv[c] = qd[c] + acc
            Ad[i, c] = 2.0 * ddv[c]
        for m in range(k):
            acc1 = 0.0
            acc2 = 0.0
            for c in range(dim):
                acc1 += ddv[c] * Jr[i, c, m]
                acc2 += dv[i, c] * Jd[c, m]
            Ad[i, dim + m] = 2.0 * (acc1 + acc2)
        Ad[i, dim + k + i] = -2.0 * rho[i] * rho[i] * qd[dim + k + i]
    if kind == 1:
        for m in range(4):
            Ad[n, 3 + m] = qd[3 + m]


@_inline
def _forces(q, qd, tau, mdl, gw, f):
    """The generalized forces (rigid.generalized_forces) under motor torques tau into f: m g, 8 ĠᵀJ'Ġ e (spatial),
    τ − c θ̇."""
    kind, dim, k, n = mdl[0], mdl[1], mdl[2], mdl[3]
    mass, inertia, visc, grav = mdl[10], mdl[11], mdl[12], mdl[13]
    Gd, w3, v3 = gw[9], gw[10], gw[11]
    for c in range(dim):
        f[c] = mass * grav[c]
    if kind == 1:
        _g_matrix(qd[3:7], Gd)
        for r_ in range(3):
            acc = 0.0
            for m in range(4):
                acc += Gd[r_, m] * q[3 + m]
            w3[r_] = acc
        for r_ in range(3):
            acc = 0.0
            for c in range(3):
                acc += inertia[r_, c] * w3[c]
            v3[r_] = acc
        for m in range(4):
            acc = 0.0
            for r_ in range(3):
                acc += Gd[r_, m] * v3[r_]
            f[3 + m] = 8.0 * acc
    else:
        f[2] = 0.0
    for i in range(n):
        f[dim + k + i] = tau[i] - visc[i] * qd[dim + k + i]


# ---------------------------------------------------------------------------------------------------------------
# The formulations


@_inline
def _cholesky(A, lo, s):
    """A = L Lᵀ in place (lower triangle; the upper is zeroed) for A's row profile: row i is zero left of lo[i]
    (M̃'s blocks: the point-mass platform coordinates, the Euler parameters, each motor), so L's is too."""
    for j in range(s):
        for i in range(j):
            A[i, j] = 0.0
        for i in range(lo[j]):
            A[j, i] = 0.0
    for j in range(s):
        acc = A[j, j]
        for p in range(lo[j], j):
            acc -= A[j, p] * A[j, p]
        d = math.sqrt(acc)
        A[j, j] = d
        for i in range(j + 1, s):
            if lo[i] > j:
                continue
            acc = A[i, j]
            for p in range(max(lo[i], lo[j]), j):
                acc -= A[i, p] * A[j, p]
            A[i, j] = acc / d


@_inline
def _lower_solve(L, lo, v, s):
    """v ← L⁻¹ v in place (L's row profile lo)."""
    for i in range(s):
        acc = v[i]
        for p in range(lo[i], i):
            acc -= L[i, p] * v[p]
        v[i] = acc / L[i, i]


@_inline
def _upper_solve(L, lo, v, s):
    """v ← L^{−T} v in place, column by column of Lᵀ (L's row profile lo)."""
    for i in range(s - 1, -1, -1):
        vi = v[i] / L[i, i]
        v[i] = vi
        for p in range(lo[i], i):
            v[p] -= L[i, p] * vi


@_inline
def _q_dynamics(mdl, form, gw, dw):
    """The dynamics' parts of q alone from ``gw`` (:func:`_q_geometry`): K, L of M̃ = M + Φ_qᵀKΦ_q, B = Φ_q L^{−T}, and
    B⁺ or N Bᵀ (UK, UKP: Bp, s × nc) or the LU factors of R = Λ⁻¹ + BBᵀ (penalty: Rl, piv), into ``dw``.

    Penalty and UK augment the normalisation row only, which has no motor column: M̃ is then block diagonal
    (r, e, each θ_i), B's motor columns diagonal (row i's at θ_i), and the loops keep to those blocks. UKP's weight
    on every row couples them: dense."""
    dim, k, n, s = mdl[1], mdl[2], mdl[3], mdl[4]
    kaug = mdl[15]
    fk, alpha = int(form[0]), form[3]
    Aq, M = gw[3], gw[4]
    K, L, B, Bp, Rl, piv, Ms, Z, piv2, lo = dw[0], dw[1], dw[2], dw[3], dw[4], dw[5], dw[6], dw[7], dw[8], dw[12]
    mode, lo0 = dw[13], dw[14]
    nc = Aq.shape[0]
    pc = dim + k
    if fk == UKP:  # ukp_weight: tr M / ‖Φ_q‖²_F on every constraint
        tr = 0.0
        for i in range(s):
            tr += M[i, i]
        aa = 0.0
        for i in range(nc):
            for j in range(s):
                aa += Aq[i, j] * Aq[i, j]
        w = tr / max(aa, 2.2250738585072014e-308)
        for i in range(nc):
            K[i] = w
        for i in range(s):
            lo[i] = 0
    else:
        for i in range(nc):
            K[i] = 0.0
        if mdl[0] == 1:
            K[nc - 1] = kaug
        for i in range(s):
            lo[i] = dim if dim <= i < pc else i
    for i in range(s):
        for j in range(lo[i], i + 1):
            acc = M[i, j]
            for r_ in range(nc):
                if K[r_] != 0.0:
                    acc += Aq[r_, i] * K[r_] * Aq[r_, j]
            L[i, j] = acc
    _cholesky(L, lo, s)
    for r_ in range(nc):  # B's rows: L⁻¹ Φ_q row
        for j in range(s):
            B[r_, j] = Aq[r_, j]
        _lower_solve(L, lo, B[r_], s)
    gram = Rl
    for i in range(nc):  # BBᵀ, by row updates (over Φ_q's pattern but under UKP)
        for j in range(nc):
            gram[i, j] = 0.0
        for p in range(s if fk == UKP else pc):
            bi = B[i, p]
            for j in range(nc):
                gram[i, j] += bi * B[j, p]
        if fk != UKP and i < n:
            gram[i, i] += B[i, pc + i] * B[i, pc + i]
    if fk == PENALTY:
        for i in range(nc):
            Rl[i, i] += 1.0 / (alpha - K[i])
        _lu(Rl, piv, nc)
        return
    # B⁺ = Bᵀ(BBᵀ)⁻¹ while B is well conditioned, kept as BBᵀ = C Cᵀ (Rl) for UK: B⁺u = Bᵀ C^{−T}C⁻¹u.
    # κ₂(B)² = κ₂(BBᵀ) ≤ tr(BBᵀ) tr((BBᵀ)⁻¹), tr((BBᵀ)⁻¹) = ‖C⁻¹‖²_F (C⁻¹ into Z's first nc columns)
    tr = 0.0
    for i in range(nc):
        tr += Rl[i, i]
    _cholesky(Rl, lo0, nc)
    zz = 0.0
    for c in range(nc):
        for i in range(nc):
            acc = 1.0 if i == c else 0.0
            for p in range(c, i):
                acc -= Rl[i, p] * Z[p, c]
            Z[i, c] = acc / Rl[i, i] if i >= c else 0.0
            zz += Z[i, c] * Z[i, c]
    mode[0] = 0
    if not tr * zz < WELL_CONDITIONED:  # (NaN too) the reference's SVD
        mode[0] = 1
        _svd_inverse(B, fk, Bp, Ms)
        if fk == UK:
            return
    elif fk == UK:
        return
    else:  # UKP: B⁺ = (C⁻¹B)ᵀ C⁻¹ explicitly, VVᵀ = I − B⁺B
        mode[0] = 1
        for p in range(s):
            for i in range(nc):
                acc = 0.0
                for j in range(i, nc):  # (C⁻¹B)[j, p] C⁻¹[j, i]
                    cb = 0.0
                    for r_ in range(j + 1):
                        cb += Z[j, r_] * B[r_, p]
                    acc += cb * Z[j, i]
                Bp[p, i] = acc
        # VVᵀ = I − B⁺B
        for i in range(s):
            for j in range(s):
                acc = 0.0
                for r_ in range(nc):
                    acc += Bp[i, r_] * B[r_, j]
                Ms[i, j] = (1.0 if i == j else 0.0) - acc
    for i in range(s):  # N⁻¹ = BᵀB + VVᵀ; N Bᵀ by an s × s LU solve
        for j in range(s):
            acc = 0.0
            for r_ in range(nc):
                acc += B[r_, i] * B[r_, j]
            Ms[i, j] += acc
        for r_ in range(nc):
            Bp[i, r_] = B[r_, i]
    _lu(Ms, piv2, s)
    _lu_solve(Ms, piv2, s, Bp, nc)


@_jit
def _svd_inverse(B, fk, Bp, Ms):
    """B⁺ (UK, numpy's pinv cut-off 1e-15 σ_max) into Bp, or VVᵀ into Ms (UKP, the rank of the reference's null
    basis), from LAPACK's SVD of B: for an ill-conditioned B only."""
    nc, s = B.shape
    U, sv, vt = np.linalg.svd(B)
    if fk == UK:
        cut = 1e-15 * sv[0]
        for p in range(s):
            for i in range(nc):
                acc = 0.0
                for r_ in range(sv.size):
                    if sv[r_] > cut:
                        acc += vt[r_, p] * U[i, r_] / sv[r_]
                Bp[p, i] = acc
        return
    cut = sv[0] * max(nc, s) * EPS
    rank = 0
    for r_ in range(sv.size):
        if sv[r_] > cut:
            rank += 1
    for i in range(s):
        for j in range(s):
            acc = 0.0
            for r_ in range(rank, s):
                acc += vt[r_, i] * vt[r_, j]
            Ms[i, j] = acc


@_inline
def _rows_times(X, v, out, pc, n, dense):
    """out = X v (nc) for X (nc × s) of Φ_q's pattern (cable row i: the platform's pc columns and θ_i's; the
    normalisation row the platform's), or any X when ``dense``; by column updates (independent sums, not one dot
    product's chain of dependent additions)."""
    nc, s = X.shape
    for i in range(nc):
        out[i] = 0.0
    for p in range(s if dense else pc):
        vp = v[p]
        for i in range(nc):
            out[i] += X[i, p] * vp
    if not dense:
        for i in range(n):
            out[i] += X[i, pc + i] * v[pc + i]


@_inline
def _cols_times(X, v, g, sign, out, pc, dense):
    """out = g + sign · Xᵀ v (s) for X (nc × s) of Φ_q's pattern (:func:`_rows_times`), or any X when ``dense``;
    by row updates."""
    nc, s = X.shape
    for p in range(s):
        out[p] = 0.0
    for i in range(nc):
        vi = v[i]
        if dense:
            for p in range(s):
                out[p] += X[i, p] * vi
        else:
            for p in range(pc):
                out[p] += X[i, p] * vi
            if pc + i < s:
                out[pc + i] += X[i, pc + i] * vi
    for p in range(s):
        out[p] = g[p] + sign * out[p]


@_inline
def _accelerations(q, qd, f, mdl, form, gw, dw, Ad, qdd):
    """q̈ at (q, q̇) under forces f from the parts of q (``gw``, ``dw``): Φ̇_q here, then eq 18/20's
    q̈ = L^{−T}(g + B⁺(b − B g)), g = L⁻¹(f + Φ_qᵀK b), or the penalty's q̈ = L^{−T}(g − Bᵀ R⁻¹(B g + αΛ⁻¹c)).
    B keeps Φ_q's pattern but under UKP (:func:`_q_dynamics`)."""
    dim, k, n, s = mdl[1], mdl[2], mdl[3], mdl[4]
    pc = dim + k
    fk, c1, c2, alpha = int(form[0]), form[1], form[2], form[3]
    Phi, Aq = gw[2], gw[3]
    K, L, B, Rl, piv = dw[0], dw[1], dw[2], dw[4], dw[5]
    bb, g, u, lo = dw[9], dw[10], dw[11], dw[12]
    v = u[:, 0]
    nc = Aq.shape[0]
    dense = fk == UKP
    _qd_geometry(q, qd, mdl, gw, Ad)
    for i in range(nc):  # D q̇ with D = Φ̇_q + c1 Φ_q, over Φ_q's pattern, by column updates
        bb[i] = 0.0
    for j in range(pc):
        qj = qd[j]
        for i in range(nc):
            bb[i] += (Ad[i, j] + c1 * Aq[i, j]) * qj
    for i in range(n):
        bb[i] += (Ad[i, pc + i] + c1 * Aq[i, pc + i]) * qd[pc + i]
    if fk == PENALTY:
        for j in range(s):
            g[j] = f[j]
        _lower_solve(L, lo, g, s)
        _rows_times(B, g, v, pc, n, False)  # B g + (α/Λ) c, c = D q̇ + c2 Φ
        for i in range(nc):
            v[i] += alpha / (alpha - K[i]) * (bb[i] + c2 * Phi[i])
        _lu_solve(Rl, piv, nc, u, 1)
        _cols_times(B, v, g, -1.0, qdd, pc, False)
        _upper_solve(L, lo, qdd, s)
        return
    for i in range(nc):
        bb[i] = -bb[i] - c2 * Phi[i]
    for j in range(s):
        acc = f[j]
        for i in range(nc):
            if K[i] != 0.0:
                acc += Aq[i, j] * (K[i] * bb[i])
        g[j] = acc
    _lower_solve(L, lo, g, s)
    _rows_times(B, g, v, pc, n, dense)
    for i in range(nc):
        v[i] = bb[i] - v[i]
    _gen_inverse_times(dw, u, g, qdd, 1.0, pc, dense)
    _upper_solve(L, lo, qdd, s)


@_inline
def _gen_inverse_times(dw, u, g, out, sign, pc, dense):
    """out = g + sign · B⁺u (s) for UK and UKP (u (nc, 1) is overwritten): Bᵀ(BBᵀ)⁻¹u from BBᵀ's Cholesky factor
    (mode 0), or the stored B⁺ or N Bᵀ (mode 1)."""
    B, Bp, Rl, mode, lo0 = dw[2], dw[3], dw[4], dw[13], dw[14]
    nc, s = B.shape
    v = u[:, 0]
    if mode[0] == 0:
        _lower_solve(Rl, lo0, v, nc)
        _upper_solve(Rl, lo0, v, nc)
        _cols_times(B, v, g, sign, out, pc, dense)
        return
    for p in range(s):
        acc = 0.0
        for i in range(nc):
            acc += Bp[p, i] * v[i]
        out[p] = g[p] + sign * acc


@_inline
def _force_gain(mdl, form, dw, j, out):
    """∂q̈/∂f_j (s) into out, from the parts of q (``dw``): L^{−T}(I − B⁺B) L⁻¹ e_j (UK: N Bᵀ for B⁺ under UKP) or
    L^{−T}(I − Bᵀ R⁻¹ B) L⁻¹ e_j (penalty): the difference of :func:`_accelerations` under f + e_j and f, which
    q̈'s affinity in f makes exact (rigid_ekf.linearised_step's Γ)."""
    dim, k, n, s = mdl[1], mdl[2], mdl[3], mdl[4]
    pc = dim + k
    fk = int(form[0])
    dense = fk == UKP
    L, B, Rl, piv, g, u, lo = dw[1], dw[2], dw[4], dw[5], dw[10], dw[11], dw[12]
    v = u[:, 0]
    nc = B.shape[0]
    for p in range(s):
        g[p] = 0.0
    g[j] = 1.0
    _lower_solve(L, lo, g, s)
    _rows_times(B, g, v, pc, n, dense)
    if fk == PENALTY:
        _lu_solve(Rl, piv, nc, u, 1)
        _cols_times(B, v, g, -1.0, out, pc, False)
    else:
        _gen_inverse_times(dw, u, g, out, -1.0, pc, dense)
    _upper_solve(L, lo, out, s)


# ---------------------------------------------------------------------------------------------------------------
# The step


@_inline
def linearised_step(x, tau, dt, h, mdl, form, gw, dw, sw, x1, A, Gm):
    """rigid_ekf.linearised_step into (x1, A's top s rows (s × 2s), Γ's top s rows (s × n)): x_{k+1}, and by forward
    differences with steps h (2s) the Jacobian and ∂x_{k+1}/∂τ (one unit force a motor). The lower rows
    [Δt I, I] and Γ's zeros are the caller's."""
    n, s = mdl[3], mdl[4]
    xx, f, qdd0, qdd, Ad = sw[0], sw[1], sw[2], sw[3], sw[4]
    q0 = x[s:2 * s]
    qd0 = x[:s]
    _q_geometry(q0, mdl, gw)
    _q_dynamics(mdl, form, gw, dw)
    _forces(q0, qd0, tau, mdl, gw, f)
    _accelerations(q0, qd0, f, mdl, form, gw, dw, Ad, qdd0)
    for i in range(s):
        x1[i] = qd0[i] + dt * qdd0[i]
        x1[s + i] = q0[i] + dt * qd0[i]
    for i in range(n):  # Γ: q̈ is affine in f, so the unit force's difference is q̈'s gain (exact)
        _force_gain(mdl, form, dw, s - n + i, qdd)
        for r_ in range(s):
            Gm[r_, i] = dt * qdd[r_]
    for j in range(s):  # q̇ perturbations: q's parts unchanged
        for i in range(2 * s):
            xx[i] = x[i]
        xx[j] += h[j]
        _forces(q0, xx[:s], tau, mdl, gw, f)
        _accelerations(q0, xx[:s], f, mdl, form, gw, dw, Ad, qdd)
        for r_ in range(s):
            A[r_, j] = ((xx[r_] + dt * qdd[r_]) - x1[r_]) / h[j]
    for j in range(s, 2 * s):
        for i in range(2 * s):
            xx[i] = x[i]
        xx[j] += h[j]
        qj = xx[s:2 * s]
        _q_geometry(qj, mdl, gw)
        _q_dynamics(mdl, form, gw, dw)
        _forces(qj, qd0, tau, mdl, gw, f)
        _accelerations(qj, qd0, f, mdl, form, gw, dw, Ad, qdd)
        for r_ in range(s):
            A[r_, j] = ((qd0[r_] + dt * qdd[r_]) - x1[r_]) / h[j]


@_inline
def _predict(x, P, tau, dt, jstep, St, dist, mdl, form, gw, dw, sw, pw, xp, Pp, T):
    """The time update into (xp, Pp) and T = A P (the smoother's cross-covariance): linearised_step at x's
    mechanical part under τ (+ d), P⁻ = A P Aᵀ + Γ Σ_τ Γᵀ over A's structure; with a disturbance (dist = [τ_c, σ²…],
    x = [q̇; q; d]) A = [[A, Γ], [0, φ I]] and Q gains σ²(1 − φ²) on d."""
    n, s = mdl[3], mdl[4]
    m = 2 * s
    ns = x.shape[0]
    nd = ns - m
    h, tt, x1, At, Gm = pw[0], pw[1], pw[2], pw[3], pw[4]
    for i in range(m):
        h[i] = jstep * max(1.0, abs(x[i]))
    for i in range(n):
        tt[i] = tau[i] + (x[m + i] if nd > 0 else 0.0)
    linearised_step(x[:m], tt, dt, h, mdl, form, gw, dw, sw, x1, At, Gm)
    phi = math.exp(-dt / dist[0]) if nd > 0 else 0.0
    for i in range(m):
        xp[i] = x1[i]
    for i in range(nd):
        xp[m + i] = phi * x[m + i]
    # T = A P: top rows At P[:m] (+ Γ P[d]); rows s + i: Δt P[i] + P[s + i]; d rows φ P[d]. Row updates
    # (axpy: the inner loop over independent entries, which the compiler vectorises; a dot product's chain it cannot)
    for r_ in range(s):
        for c in range(ns):
            T[r_, c] = 0.0
        for p in range(m):
            a = At[r_, p]
            for c in range(ns):
                T[r_, c] += a * P[p, c]
        for p in range(nd):
            a = Gm[r_, p]
            for c in range(ns):
                T[r_, c] += a * P[m + p, c]
    for i in range(s):
        for c in range(ns):
            T[s + i, c] = dt * P[i, c] + P[s + i, c]
    for i in range(nd):
        for c in range(ns):
            T[m + i, c] = phi * P[m + i, c]
    # P⁻ = T Aᵀ = A Tᵀ, symmetric: the top-left s × s block densely (+ Γ Σ_τ Γᵀ) by rows of Aᵀ (AtT), every other
    # entry from A's sparse rows, then mirrored
    AtT, GSt = pw[5], pw[6]
    for r_ in range(s):
        for p in range(m):
            AtT[p, r_] = At[r_, p]
        for p in range(nd):
            AtT[m + p, r_] = Gm[r_, p]
        for i in range(n):
            GSt[i, r_] = Gm[r_, i] * St[i]
    for r_ in range(s):
        for c in range(s):
            Pp[r_, c] = 0.0
        for p in range(ns):
            a = T[r_, p]
            for c in range(s):
                Pp[r_, c] += a * AtT[p, c]
        for i in range(n):
            a = GSt[i, r_]
            for c in range(s):
                Pp[r_, c] += a * Gm[c, i]
    for r_ in range(s):
        for c in range(r_):
            v = 0.5 * (Pp[r_, c] + Pp[c, r_])
            Pp[r_, c] = v
            Pp[c, r_] = v
    for r_ in range(ns):
        for c in range(s, ns):
            if c > r_ and r_ >= s:
                continue
            v = dt * T[r_, c - s] + T[r_, c] if c < m else phi * T[r_, c]
            Pp[r_, c] = v
            Pp[c, r_] = v
    for i in range(nd):
        Pp[m + i, m + i] += dist[1 + i] * (1.0 - phi * phi)


@_inline
def _correct(x, P, z, z_prev, sel, base, speed, rdiag, qstep, dt, cw):
    """Joseph's correction by the finite angles of z at state indices base + sel: x + K r,
    (I − K H) P (I − K H)ᵀ + K R Kᵀ, K = P Hᵀ S⁻¹; returns (NIS, log det S), NaN without an angle.
    ``qstep`` (2, n): each motor's quantisation step Δ and R's rounding part (RigidTuning.quant_table); with Δ > 0
    and the previous sample's readings ``z_prev`` (empty: none) a reading's ν and R are rigid_ekf.run's
    (ekf.quantised_reading at the motor speed x[speed + motor] of the prediction, dt after them)."""
    ns = x.shape[0]
    idx, rv, S, piv, Kt, Y, nu = cw[0], cw[1], cw[2], cw[3], cw[4], cw[5], cw[6]
    o = 0
    for i in range(sel.shape[0]):
        if math.isfinite(z[sel[i]]):
            idx[o] = base + sel[i]
            rv[o] = rdiag[sel[i]]
            nu[o, 0] = z[sel[i]] - x[base + sel[i]]
            st = qstep[0, sel[i]]
            if st > 0.0 and z_prev.shape[0] > 0:
                j = speed + sel[i]
                nu[o, 0], rv[o] = quantised_reading(nu[o, 0], rv[o], z[sel[i]], z_prev[sel[i]], st, qstep[1, sel[i]],
                                                    math.sqrt(x[j] ** 2 + P[j, j]), dt)
            o += 1
    if o == 0:
        return math.nan, math.nan
    for a in range(o):
        for b in range(o):
            S[a, b] = P[idx[a], idx[b]]
        S[a, a] += rv[a]
        for c in range(ns):
            Kt[a, c] = P[idx[a], c]  # H P; solved: Kᵀ = S⁻¹ H P
    for a in range(o):
        nu[a, 1] = nu[a, 0]
    _lu(S, piv, o)
    _lu_solve(S, piv, o, Kt, ns)
    ld = 0.0
    for a in range(o):
        ld += math.log(abs(S[a, a]))
    # r S⁻¹ r: solve a copy of r
    for a in range(o):
        Y[a, 0] = nu[a, 0]
    _lu_solve(S, piv, o, Y, 1)
    nis = 0.0
    for a in range(o):
        nis += nu[a, 0] * Y[a, 0]
    for c in range(ns):
        acc = 0.0
        for a in range(o):
            acc += Kt[a, c] * nu[a, 1]
        x[c] += acc
    # Y = (I − K H) P = P − K (H P); P ← Y − (Y Hᵀ) Kᵀ + K R Kᵀ, by row updates (axpy), then symmetric
    HP = cw[7]
    for a in range(o):
        for c in range(ns):
            HP[a, c] = P[idx[a], c]
    for r_ in range(ns):
        for c in range(ns):
            Y[r_, c] = P[r_, c]
        for a in range(o):
            kk = Kt[a, r_]
            for c in range(ns):
                Y[r_, c] -= kk * HP[a, c]
    for r_ in range(ns):
        for c in range(ns):
            P[r_, c] = Y[r_, c]
        for a in range(o):
            kk = rv[a] * Kt[a, r_] - Y[r_, idx[a]]
            for c in range(ns):
                P[r_, c] += kk * Kt[a, c]
    return nis, ld


@_jit
def run_steps(k0, k1, t, theta, tau, sel, coulomb, eps, coul, jstep, St, dist, rdiag, qstep, mdl, form,
              X, PP, NIS, LDS, smooth, XP, PPp, CR):
    """Samples k0 … k1 − 1 of rigid_ekf.run's loop from the posterior (X, PP)[k0 − 1] into (X, PP, NIS, LDS) and,
    ``smooth``, the predictions and cross-covariances A P (XP, PPp, CR). Returns the first sample whose state is not
    finite (the rest left as they are), or k1."""
    n, s = mdl[3], mdl[4]
    ns = X.shape[1]
    nc = n + (1 if mdl[0] == 1 else 0)
    gw, dw, sw, pw, cw = work(n, s, nc, ns, sel.shape[0])
    x = np.empty(ns)
    P = np.empty((ns, ns))
    T = np.empty((ns, ns))
    xp = np.empty(ns)
    Pp = np.empty((ns, ns))
    held = np.empty(n)
    base = s + (s - n)
    for i in range(ns):
        x[i] = X[k0 - 1, i]
        for j in range(ns):
            P[i, j] = PP[k0 - 1, i, j]
    for kk in range(k0, k1):
        dt = t[kk] - t[kk - 1]
        held_torques(x, tau[kk - 1], coulomb, eps, coul, s, n, held)
        _predict(x, P, held, dt, jstep, St, dist, mdl, form, gw, dw, sw, pw, xp, Pp, T)
        if smooth:
            for i in range(ns):
                XP[kk, i] = xp[i]
                for j in range(ns):
                    PPp[kk, i, j] = Pp[i, j]
                    CR[kk, i, j] = T[i, j]
        for i in range(ns):
            x[i] = xp[i]
            for j in range(ns):
                P[i, j] = Pp[i, j]
        z_prev = theta[kk - 1] if kk >= 2 else theta[kk - 1, :0]  # from k = 2, as rigid_ekf.run (sample 0 gave x0)
        NIS[kk], LDS[kk] = _correct(x, P, theta[kk], z_prev, sel, base, s - n, rdiag, qstep, dt, cw)
        finite = True
        for i in range(ns):
            if not math.isfinite(x[i]):
                finite = False
            for j in range(i + 1):
                v = 0.5 * (P[i, j] + P[j, i])
                P[i, j] = v
                P[j, i] = v
        for i in range(ns):
            X[kk, i] = x[i]
            for j in range(ns):
                PP[kk, i, j] = P[i, j]
        if not finite:
            return kk
    return k1


@_jit
def work(n, s, nc, ns, o):
    """The step's work arrays: geometry (gw), dynamics (dw), linearisation (sw), prediction (pw) and correction (cw)
    tuples, for n cables, s coordinates, nc constraints, ns states and at most o observed angles."""
    m = 2 * s
    gw = (np.zeros((n, 3, 4)), np.zeros((n, 3)), np.zeros(nc), np.zeros((nc, s)), np.zeros((s, s)),
          np.zeros((3, 4)), np.zeros((3, 4)), np.zeros((3, 4)), np.zeros(3), np.zeros((3, 4)), np.zeros(3),
          np.zeros(3))
    dw = (np.zeros(nc), np.zeros((s, s)), np.zeros((nc, s)), np.zeros((s, nc)), np.zeros((nc, nc)),
          np.zeros(nc, np.int64), np.zeros((s, s)), np.zeros((nc, s)), np.zeros(s, np.int64), np.zeros(nc),
          np.zeros(s), np.zeros((nc, 1)), np.zeros(s, np.int64), np.zeros(1, np.int64), np.zeros(nc, np.int64))
    sw = (np.zeros(m), np.zeros(s), np.zeros(s), np.zeros(s), np.zeros((nc, s)))
    pw = (np.zeros(m), np.zeros(n), np.zeros(m), np.zeros((s, m)), np.zeros((s, n)), np.zeros((ns, s)),
          np.zeros((n, s)))
    cw = (np.zeros(o, np.int64), np.zeros(o), np.zeros((o, o)), np.zeros(o, np.int64), np.zeros((o, ns)),
          np.zeros((ns, ns)), np.zeros((o, 2)), np.zeros((o, ns)))
    return gw, dw, sw, pw, cw


@_inline
def held_torques(x, tau, coulomb, eps, coul, s, n, out):
    """rigid_ekf.held_torques into out: τ less, with ``coulomb``, F_C(θ̂) tanh(θ̂̇/ε) (eq 48; coul's rows F̄_C, ripple
    ρ, periods N, phase φ of Robot.coulomb_level)."""
    for i in range(n):
        out[i] = tau[i]
        if coulomb:
            level = coul[0, i]
            if coul[1, i] != 0.0:
                level = level * (1.0 + coul[1, i] * math.sin(coul[2, i] * x[2 * s - n + i] + coul[3, i]))
            out[i] = out[i] - level * math.tanh(x[s - n + i] / eps)
