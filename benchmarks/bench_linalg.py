"""The compiled filter's hand-written pieces against numba's library ones, per call, side by side.

    python benchmarks/bench_linalg.py [--reps 100000] [--json PATH]

On the matrices one EKF step of a 4-cable robot solves (s = 7): the penalty system M̄ (7 × 7, 8 right-hand
sides), the tension's G (4 × 4), the correction's S (2 × 2, 15 right-hand sides) and B⁺ of B (4 × 7):
``core.estimators._small_linalg``'s in-place LU / Jacobi SVD against numba's ``np.linalg.solve`` / ``pinv`` (LAPACK,
which copies and allocates per call), and ``core.estimators._clock``'s clock read against numba's ``objmode`` escape
to ``time.perf_counter``. Results, with the end-to-end cost of the library path: benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit, objmode

from cdpr_cli.core.estimators import _clock
from cdpr_cli.core.estimators._small_linalg import _jacobi_svd, _lu, _lu_solve

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import publish  # noqa: E402


@njit(cache=True)
def _hand_solve(A, B, reps):
    W, X, piv = np.empty_like(A), np.empty_like(B), np.empty(A.shape[0], dtype=np.int64)
    acc = 0.0
    for _ in range(reps):
        W[:] = A
        X[:] = B
        _lu(W, piv, A.shape[0])
        _lu_solve(W, piv, A.shape[0], X, B.shape[1])
        acc += X[0, 0]
    return acc


@njit(cache=True)
def _lib_solve(A, B, reps):
    acc = 0.0
    for _ in range(reps):
        acc += np.linalg.solve(A, B)[0, 0]
    return acc


@njit(cache=True)
def _hand_pinv(B, reps):
    G, V, sig = np.empty((B.shape[1], B.shape[0])), np.empty((B.shape[0], B.shape[0])), np.empty(B.shape[0])
    acc = 0.0
    for _ in range(reps):
        G[:] = B.T
        _jacobi_svd(G, V, sig)  # B = V Σ Gᵀ; B⁺ = G Σ⁻¹ Vᵀ (one entry: what the kernel sums)
        acc += G[0, 0] / sig[0] * V[0, 0]
    return acc


@njit(cache=True)
def _lib_pinv(B, reps):
    acc = 0.0
    for _ in range(reps):
        acc += np.linalg.pinv(B)[0, 0]
    return acc


@njit(cache=True)
def _objmode_clock(reps):
    acc = 0.0
    for _ in range(reps):
        with objmode(t="float64"):
            t = time.perf_counter()
        acc += t
    return acc


def _per_call(fn, args, reps: int) -> float:
    fn(*args, 10)  # compile or load from the cache
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        fn(*args, reps)
        best = min(best, time.perf_counter() - t)
    return best / reps * 1e6


def run(reps: int = 100_000) -> dict:
    rng = np.random.default_rng(0)

    def spd(m: int) -> np.ndarray:
        a = rng.normal(size=(m, m))
        return a @ a.T + m * np.eye(m)

    cases = {"M̄ 7x7, 8 columns": (spd(7), rng.normal(size=(7, 8))),
             "G 4x4, 1 column": (spd(4), rng.normal(size=(4, 1))),
             "S 2x2, 15 columns": (spd(2), rng.normal(size=(2, 15)))}
    out: dict = {"load": os.getloadavg(), "reps": reps, "solve_us": {}}
    for name, (A, B) in cases.items():
        out["solve_us"][name] = {"hand": _per_call(_hand_solve, (A, B), reps),
                                 "numba np.linalg": _per_call(_lib_solve, (A, B), reps)}
    B = rng.normal(size=(4, 7))
    out["pinv_us"] = {"hand": _per_call(_hand_pinv, (B,), reps), "numba np.linalg": _per_call(_lib_pinv, (B,), reps)}
    _clock.clock_overhead(_clock.CLOCK_ID, 10)  # load from the cache
    ticks, _ = _clock.clock_overhead(_clock.CLOCK_ID, reps)
    out["clock_us"] = {"hand": ticks * _clock.TICK_S * 1e6, "numba objmode": _per_call(_objmode_clock, (), reps)}
    return out


def report(res: dict) -> str:
    lines = [f"per call, µs (best of 3 x {res['reps']}; load {res['load'][0]:.2f}):",
             f"  {'':28}{'hand-written':>14}{'library':>10}{'ratio':>8}"]
    rows = [(f"solve {k}", v) for k, v in res["solve_us"].items()] + [("pinv B 4x7", res["pinv_us"]),
                                                                       ("clock read", res["clock_us"])]
    for name, v in rows:
        hand, lib = v["hand"], next(x for k, x in v.items() if k != "hand")
        lines.append(f"  {name:28}{hand:14.3f}{lib:10.3f}{lib / hand:7.1f}x")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=100_000)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(args.reps)
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
