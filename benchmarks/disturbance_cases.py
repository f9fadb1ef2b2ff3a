"""Disturbance torques as states (issue 26): accuracy and σ honesty with and without them, on simulated logs of the
paper's robot, an 8-cable suspended robot and the 8-cable frame of the tests, against their truth.

Each case runs the `sensors` tuning twice through the Python API (the CLI's numbers): as shipped, and with the
disturbance off (``disturbance_fraction = 0``) or forced on (``disturbance_torque``) where the default does not
carry it. Prints position/velocity RMS, 2σ coverage, NEES and the verdict, and on a cdpr simulation with friction
how far the filtered disturbance is from the friction torque the model misses (metrics.json's disturbance_error).
``--long`` adds the 120 s two-resolver circle of issue 26 ({1,3}: a few minutes a run on numpy). Results:
benchmarks/RESULTS.md.

    PYTHONPATH=. python benchmarks/disturbance_cases.py [--long] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cdpr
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--long", action="store_true", help="also the 120 s two-resolver circle ({1,3})")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()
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
        if args.long:
            cases.append(("circle 120 s, resolvers, {1,3}, coulomb",
                          _simulate(tmp, "circle120", trajectory="circle", sensor="resolver", rate=500.0,
                                    duration=120.0), paper, (1, 3), "coulomb", ("sensors", forced)))
        for name, log, robot, sensors, comp, tunings in cases:
            for tuning in tunings:
                r = row(name, log, robot, sensors, comp, tuning)
                rows.append(r)
                print(_fmt(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
