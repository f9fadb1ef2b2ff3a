"""Disturbance torques as consider states (the Schmidt–Kalman filter) on issue 26's two-resolver circle: an experiment
on the numpy EKF, nothing shipped changes.

The Gauss–Markov disturbance d of ``ekf.Disturbance`` (x = [q̇; q; d]) is propagated as the shipped filter does, but
its gain rows are zero in every update (Schmidt 1966; Simon, *Optimal State Estimation*, 2006, §7.5): d is never
corrected, so it cannot run away along the arc the two measured cables leave free, while P keeps d's variance and
its cross-covariances with [q̇; q], so its effect on the estimate is in σ. For any gain K the Joseph form is
P⁺ = P_opt + (K − K_opt) S (K − K_opt)ᵀ; with K = K_opt but the consider rows zeroed, (K − K_opt) has only those rows,
so the Schmidt update is the optimal one with the consider states' entries of x and their block of P put back to the
prior (the cross-covariances are the optimal update's). That holds for the angle update (``ekf.correct``) and for
each scalar constraint pseudo-measurement (``ekf.scalar_update``: P − k uᵀ − u kᵀ + s k kᵀ with the masked k), which
are patched so. The RTS smoother runs on the filter's x and P: ``--smoother-d smoothed`` (default) lets its gain
move d too; ``held`` zeroes the gain's consider rows (d and its variance kept as filtered).

Modes of ``--prior SIGMA:TAU:MODE`` (1σ SIGMA N m and τ_c TAU s on all the motors' d): ``consider`` (every d a
consider state), ``consider-unmeasured`` (the unmeasured motors' d consider, the measured motors' d estimated),
``estimated`` (the plain EKF with d, for comparison). The first row is the `sensors` tuning as shipped (its rule
drops d on {1,3}). Per row: position/velocity RMS, 2σ coverage per axis of filter and smoother; NEES and NIS
means, the filter's.

``--minimal ARGS…`` runs ``benchmarks/minimal_coordinates.py ARGS…`` (its EKF + RTS on [ṗ; p; d]) with the same
consider rule: the gain's d rows zeroed in its (Joseph-form) angle update and the RTS gain's d rows zeroed (d held),
for all motors' d or, with ``--minimal-consider unmeasured`` before ``--minimal``, the unmeasured motors' only
(``--smoother-d smoothed`` before it: the RTS gain's d rows left as they are).

    cdpr simulate --trajectory circle --sensor resolver --friction --rate 500 --duration 120 -o long.mcap
    PYTHONPATH=$PWD python benchmarks/schmidt_disturbance.py --log long.mcap --sensors 1,3 --friction-comp coulomb \
        --prior 0.045:2:consider --prior 0.045:2:consider-unmeasured [--samples 15000] [--smoother-d held]
    PYTHONPATH=$PWD python benchmarks/schmidt_disturbance.py --minimal --log long.mcap --sensors 1,3 --d 0.045:2
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

import minimal_coordinates
import numpy as np
from disturbance_cases import kept_disturbance

import cdpr
from cdpr_cli.core.estimators import ekf

ROOT = Path(__file__).resolve().parents[1]
MODES = ("consider", "consider-unmeasured", "estimated")


def _reset(x0: np.ndarray, P0: np.ndarray, x: np.ndarray, P: np.ndarray, idx: np.ndarray) -> tuple:
    """The optimal update's (x, P) with the consider states' entries and their block of P put back to the prior."""
    x, P = x.copy(), P.copy()
    x[idx] = x0[idx]
    P[np.ix_(idx, idx)] = P0[np.ix_(idx, idx)]
    return x, P


@contextlib.contextmanager
def schmidt(n: int, motors: tuple[int, ...], smoother_d: str = "smoothed") -> Iterator[None]:
    """Within: the numpy EKF's updates with zero gain rows for the disturbance torques of ``motors`` (0-based; the
    last n entries of x are d). ``smoother_d`` ``held``: the RTS gain's rows of those states zeroed too."""
    real_correct, real_scalar = ekf.correct, ekf.scalar_update

    def idx_of(size: int) -> np.ndarray:
        return size - n + np.asarray(motors, dtype=int)

    def correct(robot, cfg, x, P, *a, **k):  # noqa: ANN001, ANN202 - ekf.correct's signature
        c = real_correct(robot, cfg, x, P, *a, **k)
        if not c.m:
            return c
        xs, Ps = _reset(x, P, c.x, c.P, idx_of(x.size))
        return c._replace(x=xs, P=Ps)

    def scalar_update(x, P, h, nu, r):  # noqa: ANN001, ANN202
        x1, P1, s, u = real_scalar(x, P, h, nu, r)
        xs, Ps = _reset(x, P, x1, P1, idx_of(x.size))
        return xs, Ps, s, u

    def rts_step(x_f, P_f, pred, x_s, P_s):  # noqa: ANN001, ANN202
        cross = pred.cross_covariance(P_f)
        Ct = np.linalg.solve(pred.P, cross)
        Ct[:, idx_of(x_f.size)] = 0.0  # C's consider rows: d and its variance as filtered
        x = x_f + Ct.T @ (x_s - pred.x)
        P = P_f + Ct.T @ (P_s - pred.P) @ Ct
        return x, 0.5 * (P + P.T), Ct

    patches = [mock.patch.object(ekf, "correct", correct), mock.patch.object(ekf, "scalar_update", scalar_update)]
    if smoother_d == "held":
        patches.append(mock.patch.object(ekf, "rts_step", rts_step))
    with contextlib.ExitStack() as stack:
        for p in patches:
            stack.enter_context(p)
        yield


class _MaskedLinalg:
    """numpy.linalg whose ``solve`` zeroes columns ``cols`` of a 2-D result with ``m`` columns: in
    minimal_coordinates.run those results are Kᵀ of the angle update and (m × m) Cᵀ of the RTS step, so the gain's
    rows of the consider states are zero, and with ``held`` the smoother's too (m × m solves elsewhere in it: none)."""

    def __init__(self, m: int, cols: np.ndarray, held: bool) -> None:
        self.m, self.cols, self.held = m, cols, held

    def __getattr__(self, name: str) -> object:
        return getattr(np.linalg, name)

    def solve(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        out = np.linalg.solve(a, b)
        if out.ndim == 2 and out.shape[1] == self.m and (self.held or out.shape[0] != self.m):
            out[:, self.cols] = 0.0
        return out


class _Numpy:
    """numpy with :class:`_MaskedLinalg` as its linalg (patched into minimal_coordinates' namespace only)."""

    def __init__(self, linalg: _MaskedLinalg) -> None:
        self.linalg = linalg

    def __getattr__(self, name: str) -> object:
        return getattr(np, name)


def run_minimal(argv: list[str], which: str, smoother_d: str) -> None:
    """minimal_coordinates.py's main on ``argv`` with the d states (6 + motor) consider: ``all`` or ``unmeasured``;
    ``smoother_d`` ``held``: the RTS gain's rows of those states zeroed too."""
    a = argparse.ArgumentParser(add_help=False)
    a.add_argument("--sensors", default="1,3")
    a.add_argument("--robot", default=str(ROOT / "sample_logs" / "robot.toml"))
    known, _ = a.parse_known_args(argv)
    n = cdpr.load_robot(known.robot).n
    measured = [int(i) - 1 for i in known.sensors.split(",")]
    motors = [i for i in range(n) if which == "all" or i not in measured]
    proxy = _Numpy(_MaskedLinalg(6 + n, 6 + np.asarray(motors, dtype=int), smoother_d == "held"))
    print(f"minimal_coordinates with the d of motors {[i + 1 for i in motors]} as consider states, d {smoother_d} "
          "by the smoother", flush=True)
    with mock.patch.object(minimal_coordinates, "np", proxy), mock.patch.object(sys, "argv", ["minimal", *argv]):
        minimal_coordinates.main()


def measure(log: cdpr.Log, robot: str, sensors: tuple[int, ...], comp: str, label: str) -> dict:
    """One numpy EKF-UK run + RTS: RMS, 2σ coverage per axis (filter and smoother), NEES, NIS; or the refusal."""
    t0 = time.perf_counter()
    try:
        est = cdpr.estimate(log, robot=robot, filter="ekf-uk", sensors=sensors, tuning="sensors",
                            friction_comp=comp, smoother="rts", engine="numpy")
    except cdpr.CdprError as exc:
        return {"case": label, "refused": str(exc)}
    m, sm = est.metrics, est.metrics["smoothed"]
    c, sc = m["consistency"], sm["consistency"]

    def ax(d: dict, scale: float = 1.0) -> list[float]:
        return [float("nan") if d[a] is None else d[a] * scale for a in "xyz"]  # None: not finite

    return {"case": label, "wall_s": time.perf_counter() - t0,
            "pos_rms_mm": ax(m["position_error"]["rms"], 1e3), "vel_rms_mm_s": ax(m["velocity_error"]["rms"], 1e3),
            "pos_cov": ax(c["position"]["coverage_2sigma"]), "vel_cov": ax(c["velocity"]["coverage_2sigma"]),
            "nees": [c["position"]["nees"]["mean"], c["velocity"]["nees"]["mean"]], "nis": m["nis_mean"],
            "pos_sigma_over_rms": ax(c["position"]["sigma_over_rms"]),
            "s_pos_rms_mm": ax(sm["position_error"]["rms"], 1e3),
            "s_vel_rms_mm_s": ax(sm["velocity_error"]["rms"], 1e3),
            "s_pos_cov": ax(sc["position"]["coverage_2sigma"]), "s_vel_cov": ax(sc["velocity"]["coverage_2sigma"])}


def fmt(r: dict) -> str:
    """One markdown table row."""
    def v(xs: list[float], f: str) -> str:
        return "/".join(format(x, f) for x in xs)

    if "refused" in r:
        return f"| {r['case']} | refused: {r['refused'][:120]} |"
    return (f"| {r['case']} | {v(r['pos_rms_mm'], '.2f')} | {v(r['vel_rms_mm_s'], '.2f')} | {v(r['pos_cov'], '.2f')} "
            f"| {v(r['vel_cov'], '.2f')} | {v(r['pos_sigma_over_rms'], '.3f')} "
            f"| {r['nees'][0]:.3g}/{r['nees'][1]:.3g} | {r['nis']:.3g} "
            f"| {v(r['s_pos_rms_mm'], '.2f')} | {v(r['s_pos_cov'], '.2f')} | {v(r['s_vel_cov'], '.2f')} |")


HEADER = ("| run | position RMS (mm) | velocity RMS (mm/s) | cov p | cov v | σ/RMS p | NEES p/v | NIS "
          "| smoothed position RMS | smoothed cov p | smoothed cov v |\n" + "| --- " * 11 + "|")


def main() -> None:
    if "--minimal" in sys.argv:
        i = sys.argv.index("--minimal")
        pre = argparse.ArgumentParser()
        pre.add_argument("--minimal-consider", choices=("all", "unmeasured"), default="all")
        pre.add_argument("--smoother-d", choices=("smoothed", "held"), default="held")
        opts, _ = pre.parse_known_args(sys.argv[1:i])
        run_minimal(sys.argv[i + 1:], opts.minimal_consider, opts.smoother_d)
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", required=True)
    ap.add_argument("--robot", default=str(ROOT / "sample_logs" / "robot.toml"))
    ap.add_argument("--sensors", default="1,3", help="the observed motors, from 1")
    ap.add_argument("--friction-comp", default="coulomb")
    ap.add_argument("--prior", action="append", default=[], metavar="SIGMA:TAU:MODE", help=f"MODE one of {MODES}")
    ap.add_argument("--samples", type=int, default=0, help="the log's first N samples only (0: all)")
    ap.add_argument("--smoother-d", choices=("smoothed", "held"), default="smoothed")
    ap.add_argument("--no-shipped", action="store_true", help="leave out the shipped row")
    ap.add_argument("--json", help="append the rows here (one JSON object a line)")
    args = ap.parse_args()
    sensors = tuple(int(i) for i in args.sensors.split(","))
    log = cdpr.read_log(args.log)
    if args.samples:
        log = log.slice(slice(0, args.samples))
    n = cdpr.load_robot(args.robot).n
    unmeasured = tuple(i for i in range(n) if i + 1 not in sensors)
    base = f"{Path(args.log).stem} {args.sensors}" + (f" first {args.samples}" if args.samples else "")
    rows = [] if args.no_shipped else [measure(log, args.robot, sensors, args.friction_comp, f"{base}, shipped")]
    print(HEADER, flush=True)
    if rows:
        print(fmt(rows[-1]), flush=True)
    for prior in args.prior:
        sigma, tau, mode = prior.split(":")
        if mode not in MODES:
            raise SystemExit(f"--prior {prior}: MODE must be one of {MODES}")
        motors = {"consider": tuple(range(n)), "consider-unmeasured": unmeasured, "estimated": ()}[mode]
        label = f"{base}, d {sigma} N m {tau} s, {mode}" + (", d held" if args.smoother_d == "held" else "")
        with kept_disturbance(float(sigma), float(tau), "all"), schmidt(n, motors, args.smoother_d):
            rows.append(measure(log, args.robot, sensors, args.friction_comp, label))
        print(fmt(rows[-1]), flush=True)
    if args.json:
        with open(args.json, "a", encoding="utf-8") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
