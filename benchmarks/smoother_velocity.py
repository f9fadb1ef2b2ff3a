"""The smoothed velocity at its sample's time (core/estimators/ekf.py: SampleTimeVelocity) against the state's own,
half a step ahead: smoothed velocity RMS and ±2σ coverage, before and after, on the 8-cable ring robot of the tests
(simulated here: 5 s circle, 16-bit resolvers, friction, all 8 motors), line_encoder.mcap {1,2,3} and all four
motors, and circle_resolver.mcap with all four; the `sensors` tuning, --smoother rts, EKF-UK and EKF-P. "Before" is
the backward pass's raw output (SampleTimeVelocity.part made the identity for that run). On the ring robot it also
measures the filter's velocity against the truth at t_k and at t_k + Δt/2, where eq 33's state velocity sits.
Results: benchmarks/RESULTS.md, "The RTS smoother"; docs/tuning-and-consistency.md.

    PYTHONPATH=. python benchmarks/smoother_velocity.py [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import cdpr
from cdpr_cli.core.estimators import ekf
from cdpr_cli.jobs import estimate as est
from cdpr_cli.jobs import simulate as simulate_job
from cdpr_cli.jobs.simulate import SimulateConfig

ROOT = Path(__file__).resolve().parents[1]
SAMPLES, RING8 = ROOT / "sample_logs", ROOT / "tests" / "data" / "robots" / "ring8.toml"
AXES = "xyz"


def _state_velocity(self, start, x, sigma, cross):  # noqa: ANN001, ANN202 - SampleTimeVelocity.part's signature
    return x, sigma


def smoothed(log, robot: Path, sensors: tuple[int, ...], flt: str, at_sample: bool) -> dict:  # noqa: ANN001
    """One run's smoothed velocity RMS (mm/s) and coverage, its position coverage and verdict."""
    part = ekf.SampleTimeVelocity.part
    if not at_sample:
        ekf.SampleTimeVelocity.part = _state_velocity
    try:
        m = cdpr.estimate(log, robot=robot, filter=flt, sensors=sensors, tuning="sensors", smoother="rts").metrics
    finally:
        ekf.SampleTimeVelocity.part = part
    s = m["smoothed"]
    return {"vel_rms_mm_s": [s["velocity_error"]["rms"][a] * 1e3 for a in AXES],
            "vel_cov": [s["consistency"]["velocity"]["coverage_2sigma"][a] for a in AXES],
            "vel_sigma_over_rms": [s["consistency"]["velocity"]["sigma_over_rms"][a] for a in AXES],
            "pos_cov": [s["consistency"]["position"]["coverage_2sigma"][a] for a in AXES],
            "verdict": s["verdict"]["text"]}


def filter_lead(log_path: Path) -> list[dict]:
    """The ring robot's filtered velocity against the truth at t_k and at t_k + Δt/2 (RMS mm/s, ±2σ coverage)."""
    r = est.run(est.EstimateConfig(log=str(log_path), robot=str(RING8), filter="ekf-uk", sensors=tuple(range(1, 9))))
    t, out = r.result.t, []
    half = np.append(np.diff(t), np.diff(t)[-1]) / 2
    for j, a in enumerate(AXES):
        v, sig, ref = r.result.x[:, j], r.result.sigma[:, j], r.table[f"ref_v{a}"]
        row = {"axis": a, "sigma_median_mm_s": float(np.median(sig)) * 1e3}
        for name, truth in (("t_k", ref), ("t_k+dt/2", np.interp(t + half, t, ref))):
            e = v - truth
            row[name] = {"rms_mm_s": float(np.sqrt(np.mean(e**2))) * 1e3, "cov": float(np.mean(np.abs(e) <= 2 * sig))}
        out.append(row)
    return out


def _f(v: list[float], d: int = 2) -> str:
    return " / ".join(f"{x:.{d}f}" for x in v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the numbers to this file")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ring = Path(tmp) / "ring8.mcap"
        simulate_job.run(SimulateConfig(output=str(ring), robot=str(RING8), trajectory="circle", sensor="resolver",
                                        rate=500.0, duration=5.0, seed=5))
        cases = {"ring8, all 8": (ring, RING8, tuple(range(1, 9))),
                 "line_encoder {1,2,3}": (SAMPLES / "line_encoder.mcap", SAMPLES / "robot.toml", (1, 2, 3)),
                 "line_encoder, all 4": (SAMPLES / "line_encoder.mcap", SAMPLES / "robot.toml", (1, 2, 3, 4)),
                 "circle_resolver, all 4": (SAMPLES / "circle_resolver.mcap", SAMPLES / "robot.toml", (1, 2, 3, 4))}
        rows = []
        for name, (path, robot, sensors) in cases.items():
            log = cdpr.read_log(path)
            for flt in ("ekf-uk", "ekf-p"):
                b, a = (smoothed(log, robot, sensors, flt, at) for at in (False, True))
                rows.append({"case": name, "filter": flt, "state": b, "at_sample": a})
                print(f"{name:22s} {flt:6s} smoothed velocity RMS {_f(b['vel_rms_mm_s'])} -> {_f(a['vel_rms_mm_s'])}"
                      f" mm/s, coverage {_f(b['vel_cov'], 3)} -> {_f(a['vel_cov'], 3)} (σ/RMS "
                      f"{_f(a['vel_sigma_over_rms'])}); position coverage {_f(a['pos_cov'])}; {a['verdict']}",
                      flush=True)
        lead = filter_lead(ring)
    for r in lead:
        print(f"ring8 filter v{r['axis']}: σ median {r['sigma_median_mm_s']:.2f} mm/s; against the truth at t_k RMS "
              f"{r['t_k']['rms_mm_s']:.2f} mm/s, ±2σ {r['t_k']['cov']:.3f}; at t_k + Δt/2 RMS "
              f"{r['t_k+dt/2']['rms_mm_s']:.2f}, ±2σ {r['t_k+dt/2']['cov']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"smoothed": rows, "filter_lead": lead}, indent=1))


if __name__ == "__main__":
    main()
