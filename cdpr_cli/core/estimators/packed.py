"""The 3 × 3 blocks of the packed covariances an :class:`~cdpr_cli.core.estimators.ekf.EstimateResult` records (``cov``
and ``cov_consider``: the upper triangle of each sample's 2s × 2s matrix, row-major)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=8)
def block_columns(first: int, ns: int) -> list[int]:
    """Where P[first + a, first + b] (a, b < 3, row-major) sits in a packed upper triangle of size ns."""
    iu = {(i, j): c for c, (i, j) in enumerate(zip(*np.triu_indices(ns), strict=True))}
    return [iu[tuple(sorted((first + a, first + b)))] for a in range(3) for b in range(3)]


def blocks(cov: np.ndarray, first: int, ns: int) -> np.ndarray:
    """The 3 × 3 blocks P[first:first+3, first:first+3] of packed upper triangles (m, ns(ns+1)/2)."""
    return cov[:, block_columns(first, ns)].reshape(-1, 3, 3)


def state_blocks(res, first: int, rows: np.ndarray | None = None) -> np.ndarray | None:  # noqa: ANN001
    """The 3 × 3 covariance blocks at state index ``first`` (0: velocity, ``res.s``: position) of the samples
    ``rows`` of ``res`` (all when None): P's, plus the consider covariance D Σ_g Dᵀ's when recorded (what
    ``res.sigma`` holds the diagonal of). None when P was not recorded."""
    if res.cov is None:
        return None
    ns = res.x.shape[1]

    def pick(a: np.ndarray) -> np.ndarray:
        return a if rows is None else a[rows]

    out = blocks(pick(res.cov), first, ns)
    if res.cov_consider is not None:
        out += blocks(pick(res.cov_consider), first, ns)
    return out
