"""Speed of the evaluation against a reference (``--reference``): an hour-long 1 kHz estimate against a
100 Hz tracker, and evo's own functions side by side on the same data (when evo is installed).

    python benchmarks/bench_reference.py [--hours 1] [--evo-seconds 120] [--repeat 3]

Prints the best-of-``repeat`` wall time of each step cdpr runs after the filter (association with
interpolation, Umeyama, APE and RPE statistics, the clock-offset search of ``--sync auto``), then, on
``--evo-seconds`` of the data, evo's ``associate_trajectories`` (interpolation) + ``align`` + ``APE`` against
cdpr's same three steps, with the ratio.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from cdpr_cli.core.evaluation import reference as ev

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import best_of  # noqa: E402


def _data(seconds: float, rng: np.random.Generator):
    t = np.arange(0.0, seconds, 1e-3)
    def path(x: np.ndarray) -> np.ndarray:
        return np.column_stack([0.4 * np.sin(1.3 * x) + 0.8, 0.3 * np.sin(2.1 * x + 0.4) + 0.8,
                                0.1 * np.cos(0.9 * x) + 1.0])
    s = np.arange(0.0037, seconds - 0.05, 0.01)
    th = math.radians(3.0)
    R = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    p_ref = path(s) @ R.T + [0.2, 0.0, 0.0] + rng.normal(scale=50e-6, size=(s.size, 3))
    return t, path(t), s + 0.0123, p_ref


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--evo-seconds", type=float, default=120.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    t, p, s, q = _data(3600.0 * args.hours, rng)
    print(f"estimate {t.size} samples (1 kHz), reference {s.size} samples (100 Hz)")
    a = ev.associate(t, s - 0.0123)
    pe, pr = a.interpolate(p), q[a.ref_index]
    fit = ev.umeyama(pe, pr)
    rows = [("associate (interpolating)", best_of(lambda: ev.associate(t, s - 0.0123), args.repeat)[0]),
            ("umeyama SE(3)", best_of(lambda: ev.umeyama(pe, pr), args.repeat)[0]),
            ("APE + statistics", best_of(lambda: ev.statistics(ev.ape(fit.apply(pe), pr)), args.repeat)[0]),
            ("RPE over 1 s + statistics",
             best_of(lambda: ev.statistics(ev.rpe(pe, pr, ev.delta_pairs(s, 1.0))), args.repeat)[0]),
            ("--sync auto (estimate_offset, ±1 s)", best_of(lambda: ev.estimate_offset(t, p, s, q), 1)[0])]
    off = ev.estimate_offset(t, p, s, q)
    for name, sec in rows:
        print(f"{name:40} {sec:9.3f} s")
    print(f"offset found {off.offset * 1e3:.6f} ms (true 12.3 ms)")

    try:
        from evo.core import metrics, sync, trajectory
        from evo.core.sync_method import SyncMethod
    except ImportError:
        print("evo not installed: no side-by-side")
        return
    n_est, n_ref = int(args.evo_seconds * 1000), int(args.evo_seconds * 100) - 5
    tt, pp, ss, qq = t[:n_est], p[:n_est], s[:n_ref], q[:n_ref]
    quat_e, quat_r = np.tile([1.0, 0, 0, 0], (n_est, 1)), np.tile([1.0, 0, 0, 0], (n_ref, 1))

    def evo_steps() -> float:
        tr = trajectory.PoseTrajectory3D(positions_xyz=qq, orientations_quat_wxyz=quat_r, timestamps=ss)
        te = trajectory.PoseTrajectory3D(positions_xyz=pp, orientations_quat_wxyz=quat_e, timestamps=tt)
        tr, te = sync.associate_trajectories(tr, te, sync_method=SyncMethod.interpolation, max_diff=0.01,
                                             offset_2=0.0123)
        te.align(tr)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((tr, te))
        return float(ape.get_statistic(metrics.StatisticsType.rmse))

    def cdpr_steps() -> float:
        a = ev.associate(tt, ss - 0.0123)
        pe = a.interpolate(pp)
        pr = qq[a.ref_index]
        return ev.statistics(ev.ape(ev.umeyama(pe, pr).apply(pe), pr))["rmse"]

    te_, tc_ = best_of(evo_steps, args.repeat)[0], best_of(cdpr_steps, args.repeat)[0]
    print(f"\n{args.evo_seconds:g} s of data: associate + align + APE")
    print(f"{'evo 1.38 (interpolation)':40} {te_:9.4f} s   rmse {evo_steps():.12e}")
    print(f"{'cdpr':40} {tc_:9.4f} s   rmse {cdpr_steps():.12e}   ({te_ / tc_:.1f}x faster)")


if __name__ == "__main__":
    main()
