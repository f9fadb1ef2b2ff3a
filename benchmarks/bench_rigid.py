"""The rigid-platform filter's step, the one-state-a-call linearisation beside the batched one, in one run.

    PYTHONPATH=$PWD python benchmarks/bench_rigid.py [--case spatial:uk] [--repeat 3]

On one of rigid_cases.py's logs: (1) the linearisation alone (x_{k+1}, A and Γ) at the filter's posteriors, the
reference (one `transition` per state column, 2s + 1 calls, and one dynamics call per motor, as the filter did up to
2026-12-24) against :func:`rigid_ekf.linearised_step` (one batched call), and how far their A and Γ differ; (2) the
whole filter and filter + RTS smoother, each way (the reference swapped in for the run), CPU ms a step, and how
far the estimates differ; (3) the smoother's pseudo-inverses of P⁻ (the filter's posteriors P standing in), one call
a step against one batched call. CPU time (process_time), the best of ``--repeat``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rigid_cases  # noqa: E402

from cdpr_cli.core.estimators import rigid_ekf as rekf  # noqa: E402
from cdpr_cli.core.mechanics import rigid as rg  # noqa: E402


def reference_step(robot, form, x, tau, dt):
    """The linearisation one state a call: x_{k+1} and q̈, A's columns by forward differences of `transition` at
    x + h_j e_j, Γ's by the dynamics under f + e_i (the same steps as :func:`rigid_ekf.linearised_step`)."""
    s, n = robot.s, robot.n
    xn, dyn = rekf.transition(robot, form, x, tau, dt)
    A = np.zeros((x.size, x.size))
    A[s:, :s] = dt * np.eye(s)
    A[s:, s:] = np.eye(s)
    for j in range(x.size):
        h = rekf.JACOBIAN_STEP * max(1.0, abs(x[j]))
        e = np.zeros(x.size)
        e[j] = h
        A[:s, j] = (rekf.transition(robot, form, x + e, tau, dt)[0][:s] - xn[:s]) / h
    qd, q = x[:s], x[s:]
    f = rg.generalized_forces(robot, q, qd, tau)
    G = np.zeros((x.size, n))
    for i in range(n):
        g = f.copy()
        g[s - n + i] += 1.0
        G[:s, i] = dt * (rg.dynamics(form, robot, q, qd, g).qdd - dyn.qdd)
    return xn, A, G


@contextmanager
def reference_in_the_filter():
    """rigid_ekf.run with :func:`reference_step` for its linearisation."""
    new = rekf.linearised_step
    rekf.linearised_step = reference_step
    try:
        yield
    finally:
        rekf.linearised_step = new


def cpu_name() -> str:
    """The processor's model name (Linux), else what :mod:`platform` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def best(fn, repeat: int) -> tuple[float, object]:
    """(least CPU s of ``repeat`` calls, the last result)."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return min(times), out


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """max |a − b| over each column's (last axis) largest |b|."""
    scale = np.abs(b).reshape(-1, b.shape[-1]).max(axis=0)
    return float(np.max(np.abs(a - b).reshape(-1, b.shape[-1]) / np.where(scale > 0, scale, 1.0)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="spatial:uk", help="kind:formulation as rigid_cases.py")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--states", type=int, default=100, help="posteriors the linearisation is timed at")
    args = ap.parse_args()
    kind, form_name = args.case.split(":")
    robot, sim, form, tuning, x0, P0, _ = rigid_cases.setup(kind, form_name)
    N = sim.t.size
    print(f"bench_rigid {args.case}: s = {robot.s}, {N} samples at {rigid_cases.RATE:g} Hz; {cpu_name()}, "
          f"load {os.getloadavg()[0]:.2f}")

    def run(smooth: bool):
        return rekf.run(robot, form, tuning, sim.t, sim.theta_measured, sim.torque, tuple(range(robot.n)), x0, P0,
                        smooth=smooth)

    t_new, est = best(lambda: run(True), args.repeat)
    t_newf, _ = best(lambda: run(False), args.repeat)
    with reference_in_the_filter():
        t_ref, ref = best(lambda: run(True), 1)
        t_reff, _ = best(lambda: run(False), 1)

    ks = np.linspace(1, N - 1, min(args.states, N - 1)).astype(int)
    dts = np.diff(sim.t)
    lin = {}
    for name, fn in (("reference", reference_step), ("batched", rekf.linearised_step)):
        t, _ = best(lambda fn=fn: [fn(robot, form, est.x[k - 1], sim.torque[k - 1], dts[k - 1]) for k in ks],
                    args.repeat)
        lin[name] = (t / ks.size, [fn(robot, form, est.x[k - 1], sim.torque[k - 1], dts[k - 1]) for k in ks])
    dA = max(rel(b[1], a[1]) for a, b in zip(lin["reference"][1], lin["batched"][1], strict=True))
    dG = max(rel(b[2], a[2]) for a, b in zip(lin["reference"][1], lin["batched"][1], strict=True))
    (tr, _), (tb, _) = lin["reference"], lin["batched"]
    print(f"  linearisation (x_k+1, A, Γ) at {ks.size} posteriors: reference {tr * 1e3:.2f} ms, batched "
          f"{tb * 1e3:.2f} ms a step: {tr / tb:.1f}x; A and Γ differ by at most {dA:.1e} / {dG:.1e} of each "
          "column's largest entry")

    per = 1e3 / (N - 1)
    print(f"  filter: reference {t_reff * per:.2f} ms, batched {t_newf * per:.2f} ms a step: {t_reff / t_newf:.1f}x")
    print(f"  filter + RTS smoother: reference {t_ref * per:.2f} ms, batched {t_new * per:.2f} ms a step: "
          f"{t_ref / t_new:.1f}x")
    for f in ("x", "P", "x_smooth", "P_smooth"):
        print(f"    {f:8s} differs by at most {rel(getattr(est, f), getattr(ref, f)):.1e} of each component's "
              "largest")

    P = est.P[1:]
    t1, _ = best(lambda: [rekf._gain_pinv(p) for p in P], args.repeat)
    t2, _ = best(lambda: rekf._gain_pinv(P), args.repeat)
    print(f"  the smoother's (P⁻)⁺: one call a step {t1 * 1e6 / P.shape[0]:.0f} µs, batched "
          f"{t2 * 1e6 / P.shape[0]:.0f} µs a step")


if __name__ == "__main__":
    main()
