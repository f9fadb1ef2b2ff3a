"""Every MCAP cdpr writes, at 3.6 M samples: written how fast, and decoded message by message by the mcap
library's ROS 2 decoder (what tests/test_foxglove_decodable.py checks at 3 k samples).

    python benchmarks/bench_foxglove.py [--samples 3600000] [--no-decode] [--json PATH]

The log is the circle of ``long_log.py`` at 500 Hz tiled to ``--samples`` (with truth: two messages a
sample); estimate.mcap gets the same number of rows (one message a sample). Goal (issue 14): written at
≥ 0.5 M samples/s; every message decoded. Decoding runs the pure-Python CDR decoder of mcap_ros2 (minutes).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import publish  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _decode_all(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        total = reader.get_summary().statistics.message_count
        for _, channel, _, dec in reader.iter_decoded_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            last = dec
    assert sum(counts.values()) == total and last is not None
    return counts


def run(samples: int = 3_600_000, decode: bool = True) -> dict:
    from long_log import tile

    from cdpr_cli.ingest import read_log
    from cdpr_cli.ingest.mcap_json import write_mcap
    from cdpr_cli.jobs import simulate as sim
    from cdpr_cli.report.export import McapEstimateWriter, estimate_fields

    out: dict = {"samples": samples}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sim.run(sim.SimulateConfig(output=str(tmp / "cycle.mcap"), trajectory="circle", rate=500.0, seed=1))
        log = tile(read_log(tmp / "cycle.mcap"), samples)
        t = time.perf_counter()
        write_mcap(log, tmp / "log.mcap")
        out["log_write_s"] = time.perf_counter() - t
        n = log.n_motors
        cols = {"t": log.t}
        for _, width, _, columns in estimate_fields(n):
            src = np.random.default_rng(0).normal(size=(samples, max(width, 1)))
            cols.update({c: src[:, j] for j, c in enumerate(columns)})
        t = time.perf_counter()
        w = McapEstimateWriter(tmp / "estimate.mcap", log.t, log.t0_ns, n, list(cols))
        for s in range(0, samples, 1 << 15):
            w.add(s, {k: v[s: s + (1 << 15)] for k, v in cols.items()})
        w.close({"benchmark": "bench_foxglove"})
        out["estimate_write_s"] = time.perf_counter() - t
        out["sizes_mb"] = {p.name: p.stat().st_size / 1e6 for p in (tmp / "log.mcap", tmp / "estimate.mcap")}
        if decode:
            for name in ("log.mcap", "estimate.mcap"):
                t = time.perf_counter()
                out[f"{name} decoded"] = _decode_all(tmp / name)
                out[f"{name} decode_s"] = time.perf_counter() - t
    return out


def report(res: dict) -> str:
    n = res["samples"]
    lines = [f"MCAP writing, {n / 1e6:.1f} M samples (goal ≥ 0.5 M samples/s):",
             f"  simulated log (motors + truth, 2 messages/sample): {res['log_write_s']:.1f} s, "
             f"{n / res['log_write_s'] / 1e6:.2f} M samples/s, {res['sizes_mb']['log.mcap']:.0f} MB",
             f"  estimate.mcap (1 message/sample):                   {res['estimate_write_s']:.1f} s, "
             f"{n / res['estimate_write_s'] / 1e6:.2f} M samples/s, {res['sizes_mb']['estimate.mcap']:.0f} MB"]
    for name in ("log.mcap", "estimate.mcap"):
        if f"{name} decoded" in res:
            lines.append(f"  {name} decoded by mcap_ros2: {res[f'{name} decoded']} messages in "
                         f"{res[f'{name} decode_s']:.0f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3_600_000)
    ap.add_argument("--no-decode", action="store_true")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(args.samples, not args.no_decode)
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
