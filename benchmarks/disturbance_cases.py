"""Disturbance torques as states (issue 26): accuracy and σ honesty with and without them, on simulated logs of the
paper's robot, an 8-cable suspended robot and the 8-cable frame of the tests, against their truth.

Each case runs the `sensors` tuning twice through the Python API (the CLI's numbers): as shipped, and with the
disturbance off (``disturbance_fraction = 0``) or forced on (``disturbance_torque``) where the default does not
carry it. Prints position/velocity RMS, 2σ coverage, NEES and the verdict, and on a cdpr simulation with friction
how far the filtered disturbance is from the friction torque the model misses (metrics.json's disturbance_error).
``--long`` runs the two-resolver circle of issue 26 instead (120 s at 500 Hz unless ``--long-duration`` /
``--long-rate``; {1,3}, ``--friction-comp coulomb``, the nominal robot file, the compiled engine): per formulation,
position/velocity RMS and 2σ coverage per axis of the filter and the RTS smoother, and NEES. ``--long-prior
SIGMA:TAU:MOTORS`` (repeatable) adds EKF-UK rows with the disturbance torques kept on that run although the measured
motors leave a direction free (the `sensors` rule drops them there, ``jobs/prepare.disturbance_where_fixed``): 1σ
SIGMA N m, τ_c TAU s, on ``all`` the motors or the ``unmeasured`` ones. ``--long-budget N`` instruments the numpy
EKF-UK over the first N samples: the variance along the direction the two cables leave free that the time updates
add, and that the angle corrections and the constraint projections take away. Results: benchmarks/RESULTS.md.

    PYTHONPATH=. python benchmarks/disturbance_cases.py [--json out.json]
    PYTHONPATH=. python benchmarks/disturbance_cases.py --long [--long-prior 0.18:1:all] [--long-budget 2000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from unittest import mock

import numpy as np

import cdpr
from cdpr_cli.core.estimators import ekf
from cdpr_cli.jobs import prepare as prepare_job
from cdpr_cli.jobs import simulate as simulate_job
from cdpr_cli.jobs.simulate import SimulateConfig

ROOT = Path(__file__).resolve().parents[1]
SENSORS = (ROOT / "cdpr_cli" / "tunings" / "sensors.toml").read_text()


def _tuning(tmp: Path, name: str, old: str, new: str) -> str:
    path = tmp / f"{name}.toml"
    path.write_text(SENSORS.replace(old, new))
    return str(path)


def _simulate(tmp: Path, name: str, **kw: object) -> Path:
    out = tmp / f"{name}.mcap"
    simulate_job.run(SimulateConfig(output=str(out), **kw))  # type: ignore[arg-type]
    return out


def row(name: str, log_path: Path, robot: str, sensors: tuple[int, ...], comp: str, tuning: str) -> dict:
    log = cdpr.read_log(log_path)
    est = cdpr.estimate(log, robot=robot, filter="ekf-uk", sensors=sensors, tuning=tuning, friction_comp=comp,
                        smoother="rts")
    m = est.metrics
    c = m["consistency"]
    out = {"case": name, "tuning": Path(tuning).stem, "engine": m["timing"]["engine"],
           "disturbance": any(n.startswith("disturbance torques as states") for n in m["tuning_notes"]),
           "pos_rms_mm": [m["position_error"]["rms"][a] * 1e3 for a in "xyz"],
           "vel_rms_mm_s": [m["velocity_error"]["rms"][a] * 1e3 for a in "xyz"],
           "pos_cov": [c["position"]["coverage_2sigma"][a] for a in "xyz"],
           "vel_cov": [c["velocity"]["coverage_2sigma"][a] for a in "xyz"],
           "nees": [c["position"]["nees"]["mean"], c["velocity"]["nees"]["mean"]],
           "smoothed_vel_cov": [m["smoothed"]["consistency"]["velocity"]["coverage_2sigma"][a] for a in "xyz"],
           "verdict": m["verdict"]["text"]}
    if "disturbance_error" in m:  # the filtered d against the friction the model misses (jobs/measure.py)
        out["friction_gap"] = m["disturbance_error"]["relative"]
    return out


def _fmt(r: dict) -> str:
    def v(xs: list[float], f: str) -> str:
        return "/".join(format(x, f) for x in xs)

    gap = r.get("friction_gap")
    return (f"{r['case']:<34} {r['tuning']:<8} d={'on ' if r['disturbance'] else 'off'} "
            f"pos {v(r['pos_rms_mm'], '.3f')} mm  vel {v(r['vel_rms_mm_s'], '.2f')} mm/s  "
            f"cov p {v(r['pos_cov'], '.2f')} v {v(r['vel_cov'], '.2f')} (smoothed v {v(r['smoothed_vel_cov'], '.2f')})"
            f"  NEES {r['nees'][0]:.3g}/{r['nees'][1]:.3g}" + (f"  d−friction {v(gap, '.0%')}" if gap else "")
            + f"  | {r['verdict'][:44]}")


LONG_SENSORS = (1, 3)
FORMULATIONS = ("ekf-p", "ekf-uk", "ekf-ukp")


@contextlib.contextmanager
def kept_disturbance(sigma: float, tau: float, motors: str) -> Iterator[None]:
    """Within: the disturbance torques carried (1σ ``sigma`` N m, τ_c ``tau`` s, on ``all`` motors or the
    ``unmeasured`` ones) where the sensors rule would drop them because the measured motors leave a direction free."""
    def keep(tuning: ekf.Tuning, robot, sensors, poses) -> ekf.Tuning:  # noqa: ANN001 - prepare's signature
        sig = np.full(robot.n, sigma)
        if motors == "unmeasured":
            sig[[i - 1 for i in sensors]] = 0.0
        notes = tuple(n for n in tuning.notes if "disturbance torques as states" not in n)
        return replace(tuning, disturbance=ekf.Disturbance(tuple(map(float, sig)), tau),
                       notes=(*notes, f"disturbance torques as states (kept by the benchmark): 1σ {sigma:g} N m on "
                                      f"{motors} motors, correlation time {tau:g} s"))

    with mock.patch.object(prepare_job, "disturbance_where_fixed", keep):
        yield


def long_row(log: cdpr.Log, robot: str, flt: str, label: str) -> dict:
    """One formulation on the long circle: RMS, 2σ coverage (filter and smoother) and NEES, or the refusal."""
    out: dict = {"case": label, "filter": flt}
    try:
        est = cdpr.estimate(log, robot=robot, filter=flt, sensors=LONG_SENSORS, tuning="sensors",
                            friction_comp="coulomb", smoother="rts")
    except cdpr.CdprError as exc:
        return {**out, "refused": str(exc)}
    m, sm = est.metrics, est.metrics["smoothed"]
    c, sc = m["consistency"], sm["consistency"]
    return {**out, "engine": m["timing"]["engine"],
            "disturbance": [n for n in m["tuning_notes"] if "disturbance torques as states" in n],
            "pos_rms_mm": [m["position_error"]["rms"][a] * 1e3 for a in "xyz"],
            "vel_rms_mm_s": [m["velocity_error"]["rms"][a] * 1e3 for a in "xyz"],
            "pos_cov": [c["position"]["coverage_2sigma"][a] for a in "xyz"],
            "vel_cov": [c["velocity"]["coverage_2sigma"][a] for a in "xyz"],
            "nees": [c["position"]["nees"]["mean"], c["velocity"]["nees"]["mean"]],
            "smoothed_pos_rms_mm": [sm["position_error"]["rms"][a] * 1e3 for a in "xyz"],
            "smoothed_vel_rms_mm_s": [sm["velocity_error"]["rms"][a] * 1e3 for a in "xyz"],
            "smoothed_pos_cov": [sc["position"]["coverage_2sigma"][a] for a in "xyz"],
            "smoothed_vel_cov": [sc["velocity"]["coverage_2sigma"][a] for a in "xyz"],
            "verdict": m["verdict"]["text"]}


def _fmt_long(r: dict) -> str:
    def v(xs: list[float], f: str) -> str:
        return "/".join(format(x, f) for x in xs)

    head = f"{r['case']:<30} {r['filter']:<8}"
    if "refused" in r:
        return f"{head} refused: {r['refused'][:160]}"
    return (f"{head} pos {v(r['pos_rms_mm'], '.2f')} mm vel {v(r['vel_rms_mm_s'], '.2f')} mm/s  "
            f"filter cov p {v(r['pos_cov'], '.2f')} v {v(r['vel_cov'], '.2f')}  "
            f"NEES {r['nees'][0]:.3g}/{r['nees'][1]:.3g}"
            f"  | smoother pos {v(r['smoothed_pos_rms_mm'], '.2f')} mm vel {v(r['smoothed_vel_rms_mm_s'], '.2f')} mm/s "
            f"cov p {v(r['smoothed_pos_cov'], '.2f')} v {v(r['smoothed_vel_cov'], '.2f')}")


def free_direction(robot: cdpr.Robot, p: np.ndarray, sensors: tuple[int, ...] = LONG_SENSORS) -> np.ndarray:
    """The unit direction two measured cables leave free at p: normal to both cables."""
    u = [(p - robot.exit_points[i - 1]) / np.linalg.norm(p - robot.exit_points[i - 1]) for i in sensors]
    f = np.cross(u[0], u[1])
    return f / np.linalg.norm(f)


def variance_budget(log: cdpr.Log, robot_path: str, samples: int) -> dict:
    """The numpy EKF-UK (sensors tuning as shipped) over the first ``samples``: the position variance along the free
    direction (m²) that the time updates add, the angle corrections remove and the constraint projections remove,
    summed over the steps, and its σ at the end."""
    robot = cdpr.load_robot(robot_path)
    s = robot.s
    along = {"predict": 0.0, "correct": 0.0, "constrain": 0.0}
    last = {"var": None}

    def var_f(x: np.ndarray, P: np.ndarray) -> float:
        f = free_direction(robot, x[s:s + 3])
        return float(f @ P[s:s + 3, s:s + 3] @ f)

    real_correct, real_constrain = ekf.correct, ekf.constrain_step

    def correct(rb, cfg, x, P, *a, **k):  # noqa: ANN001, ANN202
        v = var_f(x, P)
        if last["var"] is not None:
            along["predict"] += v - last["var"]
        out = real_correct(rb, cfg, x, P, *a, **k)
        last["var"] = var_f(out.x, out.P)
        along["correct"] += last["var"] - v
        return out

    def constrain(rb, cfg, x, P, D):  # noqa: ANN001, ANN202
        out = real_constrain(rb, cfg, x, P, D)
        v = var_f(out[0], out[1])
        along["constrain"] += v - last["var"] if last["var"] is not None else 0.0
        last["var"] = v
        return out

    with mock.patch.object(ekf, "correct", correct), mock.patch.object(ekf, "constrain_step", constrain):
        cdpr.estimate(log.slice(slice(0, samples)), robot=robot_path, filter="ekf-uk", sensors=LONG_SENSORS,
                      tuning="sensors", friction_comp="coulomb", engine="numpy", checks=False)
    return {**along, "sigma_end_mm": float(np.sqrt(last["var"])) * 1e3, "samples": samples}


def run_long(args: argparse.Namespace, tmp: Path) -> list[dict]:
    """The two-resolver circle of issue 26: every formulation as shipped, then the ``--long-prior`` rows."""
    paper = str(ROOT / "sample_logs" / "robot.toml")
    path = _simulate(tmp, "circle_long", trajectory="circle", sensor="resolver", rate=args.long_rate,
                     duration=args.long_duration)
    log = cdpr.read_log(path)
    label = f"circle {args.long_duration:g} s {args.long_rate:g} Hz"
    rows = []
    for flt in FORMULATIONS:
        rows.append(long_row(log, paper, flt, label))
        print(_fmt_long(rows[-1]), flush=True)
    for prior in args.long_prior:
        sigma, tau, motors = prior.split(":")
        with kept_disturbance(float(sigma), float(tau), motors):
            rows.append(long_row(log, paper, "ekf-uk", f"{label}, d {sigma} N m {tau} s {motors}"))
        print(_fmt_long(rows[-1]), flush=True)
    if args.long_budget:
        b = variance_budget(log, paper, args.long_budget)
        rows.append({"case": label, "variance_budget_m2": b})
        print(f"variance along the free direction over the first {b['samples']} samples (m²): time updates "
              f"{b['predict']:+.3e}, angle corrections {b['correct']:+.3e}, constraint projections "
              f"{b['constrain']:+.3e}; σ at the end {b['sigma_end_mm']:.3g} mm", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--long", action="store_true", help="the two-resolver circle ({1,3}) instead of the cases")
    ap.add_argument("--long-duration", type=float, default=120.0, help="its circle's duration (s)")
    ap.add_argument("--long-rate", type=float, default=500.0, help="its sample rate (Hz)")
    ap.add_argument("--long-prior", action="append", default=[], metavar="SIGMA:TAU:all|unmeasured",
                    help="an EKF-UK row with the disturbance torques kept")
    ap.add_argument("--long-budget", type=int, default=0, metavar="N",
                    help="the free direction's variance budget over the first N samples (numpy)")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()
    if args.long:
        with tempfile.TemporaryDirectory() as d:
            rows = run_long(args, Path(d))
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
        return
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        off = _tuning(tmp, "off", "disturbance_fraction = 1.0", "disturbance_fraction = 0.0")
        forced = _tuning(tmp, "forced", "disturbance_fraction = 1.0", "disturbance_torque = 0.18")
        ring8, box8 = (ROOT / "tests" / "data" / "robots" / f"{name}.toml" for name in ("ring8", "box8"))
        paper = str(ROOT / "sample_logs" / "robot.toml")
        cases = [
            ("ring8, resolvers, all 8, 8 s", _simulate(tmp, "ring8", robot=str(ring8), trajectory="circle",
                                                        sensor="resolver", rate=500.0, duration=8.0),
             str(ring8), tuple(range(1, 9)), "none", (off, "sensors")),
            ("circle_resolver, all 4", ROOT / "sample_logs" / "circle_resolver.mcap", paper, (1, 2, 3, 4), "none",
             (off, "sensors")),
            ("circle_resolver, all 4, coulomb", ROOT / "sample_logs" / "circle_resolver.mcap", paper, (1, 2, 3, 4),
             "coulomb", (off, "sensors")),
            ("box8, resolvers, all 8, coulomb", _simulate(tmp, "box_res", robot=str(box8), trajectory="circle",
                                                           sensor="resolver", rate=500.0, duration=2.0, seed=3),
             str(box8), tuple(range(1, 9)), "coulomb", (off, "sensors")),
            ("box8, encoders, all 8, coulomb", _simulate(tmp, "box_enc", robot=str(box8), trajectory="circle",
                                                          rate=500.0, duration=2.0, seed=3),
             str(box8), tuple(range(1, 9)), "coulomb", ("sensors", forced)),
            ("line_encoder {1,2,3}", ROOT / "sample_logs" / "line_encoder.mcap", paper, (1, 2, 3), "none",
             ("sensors", forced)),
        ]
        for name, log, robot, sensors, comp, tunings in cases:
            for tuning in tunings:
                r = row(name, log, robot, sensors, comp, tuning)
                rows.append(r)
                print(_fmt(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
