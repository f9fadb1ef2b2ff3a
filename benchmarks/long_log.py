"""An hour-long simulated log for the benchmarks, without an hour of simulation.

    python benchmarks/long_log.py [--hours 1] [--rate 1000] [--layout batched|cdr|csv] [-o PATH]

Layouts: ``batched`` (the format-1.1 batched MCAP cdpr wrote before, by tests/legacy_mcap.py: old
files must stay readable and fast), ``cdr`` (what ``cdpr simulate`` writes now: one CDR message per
sample) and ``csv`` (cdpr's CSV with truth columns).

The simulator integrates the projection model by RK4 at 0.1 ms (~0.35 ms of CPU per 1 kHz sample
here), so 3.6 M samples would take ~20 minutes. Instead one cycle is simulated — the paper's circle
(§5.5) at 1 kHz with encoders, friction and noisy currents: rest at home, approach, circle, return,
rest at home — and repeated end to end with the time axis continued. Every cycle starts and ends
at rest at the same pose, so the tiled truth is a continuous, physically valid motion of the robot;
only the sensor noise repeats from cycle to cycle, which no timing depends on.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs import simulate as sim
from cdpr_cli.log import Log, Truth

CACHE = Path(__file__).resolve().parent / ".cache"
LAYOUTS = ("batched", "cdr", "csv")


def tile_index(cycle_samples: int, n_samples: int) -> np.ndarray:
    """The rows of a cycle of ``cycle_samples`` samples that :func:`tile` repeats to ``n_samples``."""
    period = cycle_samples - 1
    return np.tile(np.arange(period), -(-n_samples // period))[:n_samples]


def tile(cycle: Log, n_samples: int) -> Log:
    """``cycle`` repeated (its last sample dropped each time, as it equals the next first one) to ``n_samples``."""
    idx = tile_index(cycle.n_samples, n_samples)
    dt = float(np.median(np.diff(cycle.t)))
    t = np.arange(n_samples) * dt
    tr = cycle.truth
    truth = None if tr is None else Truth(p=tr.p[idx], v=tr.v[idx], theta=tr.theta[idx], omega=tr.omega[idx],
                                         tension=tr.tension[idx])
    # Motor angles wind up identically each cycle (same start and end pose), so no offset is needed.
    return Log(t=t, theta=cycle.theta[idx], effort=cycle.effort[idx], effort_kind=cycle.effort_kind,
               t0_ns=cycle.t0_ns, truth=truth, motor_names=cycle.motor_names, robot_name=cycle.robot_name,
               source="", metadata={"benchmark": "circle cycle tiled by benchmarks/long_log.py"})


def make(hours: float = 1.0, out: Path | None = None, layout: str = "batched", rate: float = 1000.0) -> Path:
    """Write (once; cached by name) the tiled log and return its path."""
    out = out or CACHE / f"circle_{hours:g}h_{rate:g}hz_{layout}.{'csv' if layout == 'csv' else 'mcap'}"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cyc_path = Path(tmp) / "cycle.mcap"
        sim.run(sim.SimulateConfig(output=str(cyc_path), trajectory="circle", rate=rate, seed=1))
        cycle = read_log(cyc_path)
    log = tile(cycle, int(round(hours * 3600 * rate)) + 1)
    if layout == "batched":
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from legacy_mcap import write_legacy_mcap

        write_legacy_mcap(log, out, layout="batched")
    else:
        write_log(log, out)  # cdr: write_mcap; csv: write_csv
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--layout", default="batched", choices=LAYOUTS)
    ap.add_argument("-o", "--output", type=Path, default=None)
    args = ap.parse_args()
    path = make(args.hours, args.output, args.layout, args.rate)
    print(path, file=sys.stdout)


if __name__ == "__main__":
    main()
