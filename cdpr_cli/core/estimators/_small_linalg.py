"""The small dense linear algebra of the compiled filter: an LU with partial pivoting and a one-sided
Jacobi SVD, in place on preallocated arrays (nothing allocated per filter step).

numba's ``np.linalg`` (LAPACK) is the library path; per call it copies to Fortran order and allocates,
and it refuses non-finite and singular input, which costs more than these matrices' own arithmetic
(benchmarks/bench_linalg.py measures both; benchmarks/RESULTS.md records the end-to-end cost that keeps these).
"""

from __future__ import annotations

import math

from numba import njit

_jit = njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _lu(A, piv, m):
    """In-place LU with partial pivoting of A[:m, :m] (LAPACK getrf's algorithm, unblocked)."""
    for k in range(m):
        p = k
        amax = abs(A[k, k])
        for i in range(k + 1, m):
            v = abs(A[i, k])
            if v > amax:
                amax = v
                p = i
        piv[k] = p
        if p != k:
            for j in range(m):
                tmp = A[k, j]
                A[k, j] = A[p, j]
                A[p, j] = tmp
        akk = A[k, k]
        for i in range(k + 1, m):
            lik = A[i, k] / akk
            A[i, k] = lik
            for j in range(k + 1, m):
                A[i, j] -= lik * A[k, j]


@_jit
def _lu_solve(A, piv, m, X, ncol):
    """Solve A[:m, :m] X = X[:m, :ncol] in place from the factors of :func:`_lu` (row-wise, contiguous)."""
    for k in range(m):
        p = piv[k]
        if p != k:
            for c in range(ncol):
                tmp = X[k, c]
                X[k, c] = X[p, c]
                X[p, c] = tmp
    for i in range(1, m):
        for j in range(i):
            lij = A[i, j]
            for c in range(ncol):
                X[i, c] -= lij * X[j, c]
    for i in range(m - 1, -1, -1):
        for j in range(i + 1, m):
            uij = A[i, j]
            for c in range(ncol):
                X[i, c] -= uij * X[j, c]
        d = A[i, i]
        for c in range(ncol):
            X[i, c] /= d


@_jit
def _jacobi_svd(G, V, sig):
    """One-sided Jacobi SVD of G (s × n, s ≥ n) in place: G V = U Σ, G ← U (unit columns where σ > 0).

    Column pairs are rotated until mutually orthogonal to working precision (Hestenes, as LAPACK's
    gesvj); V (n × n) accumulates the rotations, ``sig`` receives the column norms σ (unsorted).
    """
    s, n = G.shape
    for i in range(n):
        for j in range(n):
            V[i, j] = 0.0
        V[i, i] = 1.0
    tol = s * 2.220446049250313e-16
    for _sweep in range(60):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for i in range(s):
                    gp = G[i, p]
                    gq = G[i, q]
                    alpha += gp * gp
                    beta += gq * gq
                    gamma += gp * gq
                if abs(gamma) > tol * math.sqrt(alpha) * math.sqrt(beta):
                    rotated = True
                    zeta = (beta - alpha) / (2.0 * gamma)
                    t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                    c = 1.0 / math.sqrt(1.0 + t * t)
                    sn = c * t
                    for i in range(s):
                        gp = G[i, p]
                        gq = G[i, q]
                        G[i, p] = c * gp - sn * gq
                        G[i, q] = sn * gp + c * gq
                    for i in range(n):
                        vp = V[i, p]
                        vq = V[i, q]
                        V[i, p] = c * vp - sn * vq
                        V[i, q] = sn * vp + c * vq
        if not rotated:
            break
    for j in range(n):
        acc = 0.0
        for i in range(s):
            acc += G[i, j] * G[i, j]
        nrm = math.sqrt(acc)
        sig[j] = nrm
        if nrm > 0.0:
            for i in range(s):
                G[i, j] /= nrm
