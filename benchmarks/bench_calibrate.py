"""Cost of `cdpr calibrate` on a 10-minute 1 kHz log (goal ≤ 60 s and ≤ 1.5 GB), without and with a tracker.

    python benchmarks/bench_calibrate.py [--minutes 10] [--samples 200] [--json out.json]

The log: the sample calibration motion (sample_logs/calibration_waypoints.toml, resolvers, friction, the
sample logs' 1 mm geometry error) simulated once at 1 kHz and tiled to the length asked for (it starts and
ends at rest at home, as benchmarks/long_log.py's circle), written as cdpr's MCAP and cached in
benchmarks/.cache; the tracker: its true positions at 100 Hz with 0.1 mm noise in another frame (CSV).
Each command runs in a fresh process; wall time, CPU time and peak RSS from ``os.wait4``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from cdpr_cli.core.calibration.identify import rotation
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs import simulate as sim

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import ROOT, measure, publish  # noqa: E402
from long_log import CACHE, tile  # noqa: E402

GOAL_S, GOAL_MB = 60.0, 1536.0


def make_log(minutes: float) -> Path:
    out = CACHE / f"calibration_{minutes:g}min_1khz.mcap"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cyc = Path(tmp) / "cycle.mcap"
        sim.run(sim.SimulateConfig(output=str(cyc), trajectory="waypoints", sensor="resolver", rate=1000.0,
                                   waypoints=str(ROOT / "sample_logs" / "calibration_waypoints.toml"),
                                   calibration_error_mm=1.0, calibration_seed=1, seed=4))
        cycle = read_log(cyc)
    log = tile(cycle, int(round(minutes * 60 * 1000)) + 1)
    write_log(log, out)
    return out


def make_tracker(log_path: Path) -> Path:
    out = log_path.with_suffix(".tracker.csv")
    if out.is_file():
        return out
    log = read_log(log_path)
    t = np.arange(log.t[0], log.t[-1], 0.01)
    p = np.column_stack([np.interp(t, log.t, log.truth.p[:, c]) for c in range(3)])
    q = (p - [2.0, -1.0, 0.3]) @ rotation(np.array([0.1, -0.2, 0.5]))  # robot = R · tracker + t
    q = q + np.random.default_rng(7).normal(0, 1e-4, p.shape)
    np.savetxt(out, np.column_stack([t, q]), delimiter=",", header="t,x,y,z", comments="", fmt="%.9f")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    log = make_log(args.minutes)
    ref = make_tracker(log)
    robot = str(ROOT / "sample_logs" / "robot.toml")
    rows, res = [], {"log": str(log), "minutes": args.minutes, "samples": args.samples}
    with tempfile.TemporaryDirectory() as tmp:
        for name, extra in (("self-calibration", []), ("tracker, another frame", ["--reference", str(ref), "--align"])):
            cmd = [sys.executable, "-m", "cdpr_cli", "calibrate", str(log), "--robot", robot, "-q",
                   "--samples", str(args.samples), "-o", str(Path(tmp) / "cal.toml"), *extra]
            m = measure(cmd, cwd=ROOT)
            res[name] = m
            ok = m["wall_s"] <= GOAL_S and m["peak_rss_mb"] <= GOAL_MB
            rows.append(f"{name:<24} wall {m['wall_s']:6.1f} s  cpu {m['cpu_s']:6.1f} s  peak RSS "
                        f"{m['peak_rss_mb']:7.0f} MB  {'within' if ok else 'OVER'} the goal "
                        f"({GOAL_S:g} s, {GOAL_MB:g} MB)")
    publish(res, f"cdpr calibrate on {log.name} ({args.minutes:g} min at 1 kHz, K = {args.samples}):\n"
            + "\n".join(rows), args.json)


if __name__ == "__main__":
    main()
