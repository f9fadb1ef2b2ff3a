"""Every MCAP cdpr writes, at 3.6 M samples: written how fast, and decoded message by message by the mcap
library's decoders (ROS 2 and protobuf: what tests/test_foxglove_decodable.py checks at 3 k samples).

    python benchmarks/bench_foxglove.py [--samples 3600000] [--no-decode] [--repeat 2] [--against DIR] [--json PATH]

The log is the circle of ``long_log.py`` at 500 Hz tiled to ``--samples`` (with truth: two messages a
sample); estimate.mcap gets the table of ``cdpr estimate --sensors 1,2,3,4`` on one cycle tiled the same
way (one message a sample), added in the 8192-sample parts of a streamed estimate, with its display-rate
pose, transform and scene (cdpr_cli/report/foxglove_scene.py; the ellipsoids from the cycle's recorded
covariance, tiled) and, as ``estimate-only.mcap``, without them (``/cdpr/estimate`` alone, what it held
before): the two side by side give what the display topics cost. Each is written with LZ4, zstd (level 1)
and uncompressed chunks, alternating, best of ``--repeat``. Goal (issue 14): written at ≥ 0.5 M
samples/s; every message decoded. Decoding runs the pure-Python CDR decoder of mcap_ros2 (minutes).

``--against DIR`` (another checkout, e.g. ``/work/main``) writes the same files with that checkout's cdpr
too, in a child process of its own beside this checkout's, the two alternating write by write: the
ratios of their times hold under load where the absolute times do not.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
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
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory(), ProtobufDecoders()])
        total = reader.get_summary().statistics.message_count
        for _, channel, _, dec in reader.iter_decoded_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            last = dec
    assert sum(counts.values()) == total and last is not None
    return counts


FILES = ("log.mcap", "estimate.mcap", "estimate-only.mcap")


def _write_both(log, cols: dict, tmp: Path, compression: str, scene: tuple | None = None) -> dict:
    """The simulated log and estimate.mcap of the same samples, with chunks in ``compression``: wall and
    CPU seconds (CPU: this process, the SDK's compression threads included) and sizes. ``scene``: (robot,
    position covariances of the cycle (c, 3, 3), the table's row → cycle row index) for the display topics;
    estimate.mcap is left out for a checkout whose writer draws none."""
    import inspect

    from cdpr_cli.ingest import mcap_writer
    from cdpr_cli.ingest.mcap_json import write_mcap
    from cdpr_cli.report.export import McapEstimateWriter

    out: dict = {}
    draws = "robot" in inspect.signature(McapEstimateWriter).parameters
    kept, mcap_writer.COMPRESSION = mcap_writer.COMPRESSION, compression
    try:
        for name in FILES:
            if name == "estimate.mcap" and not (draws and scene is not None):
                continue
            path = tmp / f"{compression}-{name}"
            t, c = time.perf_counter(), time.process_time()
            if name == "log.mcap":
                write_mcap(log, path)
            else:
                robot = scene[0] if name == "estimate.mcap" else None
                w = (McapEstimateWriter(path, log.t, log.t0_ns, log.n_motors, list(cols), robot=robot) if draws
                     else McapEstimateWriter(path, log.t, log.t0_ns, log.n_motors, list(cols)))
                for s in range(0, log.n_samples, 1 << 13):  # the parts of a streamed estimate
                    part = {k: v[s: s + (1 << 13)] for k, v in cols.items()}
                    if robot is None:
                        w.add(s, part)
                    else:
                        w.add(s, part, lambda rows, s=s: scene[1][scene[2][s + rows]])
                w.close({"benchmark": "bench_foxglove"})
            out[name] = {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c,
                         "mb": path.stat().st_size / 1e6}
            if name == "estimate.mcap":  # what the SDK's floor is measured on
                out[name] |= {"frames": w.scene.frames, "cables": int(log.n_motors)}
    finally:
        mcap_writer.COMPRESSION = kept
    return out


def _display_floor(frames: int, n: int, tmp: Path) -> float:
    """CPU seconds of the SDK alone for ``frames`` display frames of ``n`` cables: the same messages as
    estimate.mcap's (a FrameTransform, a SceneUpdate of the cables by index and the ellipsoid, a prebuilt
    PoseStamped), built from constant Python floats, encoded and logged by foxglove-sdk into a file of its own:
    the floor under cdpr's display topics."""
    import foxglove
    import foxglove.messages as fm

    from cdpr_cli.report import foxglove_scene as fs

    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(tmp / "floor.mcap"), allow_overwrite=True, context=ctx)
    tf, sc = (foxglove.Channel(t, message_encoding="protobuf", schema=c.get_schema(), context=ctx).base
              for t, c in (("/tf", fm.FrameTransform), ("/scene", fm.SceneUpdate)))
    pose = foxglove.Channel("/pose", message_encoding="cdr", context=ctx,
                            schema=foxglove.Schema(name=fs.POSE_SCHEMA, encoding="ros2msg", data=b"")).base
    msg = fs.encode_poses(np.zeros(1, np.int64), np.zeros((1, 3)))[0]
    ident, colour = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0), fm.Color(r=1.0, g=0.5, b=0.1, a=1.0)
    exits, idx = [fm.Point3(x=float(i), y=1.0, z=2.0) for i in range(n)], [i for c in range(n) for i in (c, n)]
    x, y, z = 0.5, 0.6, 0.7
    c = time.process_time()
    for k in range(frames):
        pose.log(msg, k)
        ts = fm.Timestamp(sec=k, nsec=0)
        tf.log(fm.FrameTransform(timestamp=ts, parent_frame_id="world", child_frame_id="end_effector",
                                 translation=fm.Vector3(x=x, y=y, z=z), rotation=ident).encode(), k)
        ell = fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z),
                                              orientation=fm.Quaternion(x=0.1, y=0.2, z=0.3, w=0.9)),
                                 size=fm.Vector3(x=0.1, y=0.2, z=0.3), color=colour)
        lines = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.006,
                                 points=[*exits, fm.Point3(x=x, y=y, z=z)], indices=idx, color=colour)
        sc.log(fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=ts, frame_id="world", id="robot", lines=[lines],
                                                       spheres=[ell])]).encode(), k)
    writer.close()
    return time.process_time() - c


_CHILD = r"""
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[2])
import bench_foxglove as b
log, cols, scene = b.make_log(int(sys.argv[3]), Path(tempfile.mkdtemp()))
print("ready", flush=True)
with tempfile.TemporaryDirectory() as tmp:
    for line in sys.stdin:
        try:
            print(json.dumps(b._write_both(log, cols, Path(tmp), line.strip(), scene)), flush=True)
        except KeyError:  # a compression that checkout's writer does not know
            print("null", flush=True)
"""


def make_log(samples: int, tmp: Path):  # noqa: ANN201 - (Log, estimate columns, scene)
    """The tiled circle log of ``samples`` samples (with truth) and, for estimate.mcap, the table of a real
    estimate of one cycle tiled the same way (what LZ4 makes of a real table: random columns compress
    differently), and :func:`_write_both`'s ``scene`` (the cycle's position covariances, from an in-memory
    run of the same estimate: its log has truth, so P is recorded)."""
    import pyarrow.parquet as pq
    from long_log import tile, tile_index

    from cdpr_cli.ingest import read_log
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.jobs import simulate as sim

    sim.run(sim.SimulateConfig(output=str(tmp / "cycle.mcap"), trajectory="circle", rate=500.0, seed=1))
    cycle = read_log(tmp / "cycle.mcap")
    log = tile(cycle, samples)
    est.run_to_dir(est.EstimateConfig(log=str(tmp / "cycle.mcap"), filter="ekf-p", sensors=(1, 2, 3, 4)),
                   tmp / "cycle-estimate", figures=False, table_format="parquet")
    table = pq.read_table(tmp / "cycle-estimate" / "estimate.parquet")
    idx = tile_index(cycle.n_samples, samples)
    cols = {name: table.column(name).to_numpy()[idx] for name in table.column_names}
    cols["t"] = log.t
    try:
        from cdpr_cli.core.estimators.packed import state_blocks
    except ImportError:  # a checkout before the display topics
        return log, cols, None
    r = est.run(est.EstimateConfig(log=str(tmp / "cycle.mcap"), filter="ekf-p", sensors=(1, 2, 3, 4)))
    return log, cols, (r.robot, state_blocks(r.result, r.result.s), idx)


class _Child:
    """A python running :data:`_CHILD` on the cdpr of checkout ``root``: one line in (a compression), the
    timings of writing both files out."""

    def __init__(self, root: Path, samples: int) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(root), str(HERE), str(samples)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=root)
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the writer child of {root} did not start")

    def write(self, compression: str) -> dict:
        self.proc.stdin.write(compression + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def run(samples: int = 3_600_000, decode: bool = True, repeat: int = 2, against: Path | None = None,
        compressions: tuple[str, ...] = ("lz4", "zstd", "none")) -> dict:
    from cdpr_cli.ingest import mcap_writer

    out: dict = {"samples": samples, "default": mcap_writer.COMPRESSION, "load": os.getloadavg()[0],
                 "loadavg": Path("/proc/loadavg").read_text().strip()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log, cols, scene = make_log(samples, tmp) if decode or against is None else (None, None, None)
        sides = {"this": None}
        if against is not None:
            out["against"] = str(against)
            sides["against"] = _Child(against, samples)
            sides["this"] = _Child(HERE.parent, samples)
        best: dict = {}
        floors: list[float] = []
        try:
            for _ in range(repeat):  # the compressions (and the checkouts, and the SDK's floor) alternating, best of
                for comp in compressions:  # ``repeat``
                    for side, child in sides.items():
                        res = _write_both(log, cols, tmp, comp, scene) if child is None else child.write(comp)
                        for name, r in (res or {}).items():
                            b = best.setdefault(side, {}).setdefault(comp, {}).setdefault(name, r)
                            best[side][comp][name] = {k: min(b[k], r[k]) for k in r}
                    drawn = best["this"][comp].get("estimate.mcap")
                    if drawn is not None:  # the same frames through the SDK alone, in this process
                        floors.append(_display_floor(drawn["frames"], drawn["cables"], tmp))
        finally:
            for child in sides.values():
                if child is not None:
                    child.close()
        out["write"] = best["this"]
        if floors:
            out["display_frames"] = next(r["estimate.mcap"]["frames"] for r in best["this"].values()
                                         if "estimate.mcap" in r)
            out["display_floor_cpu_s"] = min(floors)
        if against is not None:
            out["write_against"] = best["against"]
            if decode:  # the files this checkout writes, for the decoding below
                _write_both(log, cols, tmp, out["default"], scene)
        if decode:
            for name in ("log.mcap", "estimate.mcap"):
                t = time.perf_counter()
                out[f"{name} decoded"] = _decode_all(tmp / f"{out['default']}-{name}")
                out[f"{name} decode_s"] = time.perf_counter() - t
    out["load_end"] = os.getloadavg()[0]
    out["loadavg_end"] = Path("/proc/loadavg").read_text().strip()
    return out


def report(res: dict) -> str:
    n = res["samples"]
    lines = [f"MCAP writing, {n / 1e6:.1f} M samples (goal ≥ 0.5 M samples/s; cdpr writes {res['default']}; "
             f"/proc/loadavg {res['loadavg']} .. {res['loadavg_end']}):",
             f"  {'file':44}{'chunks':>7}{'wall':>9}{'CPU':>9}{'M samples/s':>13}{'of CPU':>8}{'size':>9}"
             + (f"{'CPU vs ' + Path(res['against']).name:>16}" if "against" in res else "")]
    what = {"log.mcap": "simulated log (motors + truth, 2 msg/sample)",
            "estimate.mcap": "estimate.mcap (+ pose, tf, scene at 50 Hz)",
            "estimate-only.mcap": "estimate.mcap, /cdpr/estimate alone (before)"}
    for name in FILES:
        for comp, r in res["write"].items():
            if name not in r:
                continue
            w = r[name]
            line = (f"  {what[name]:44}{comp:>7}{w['wall_s']:7.1f} s{w['cpu_s']:7.1f} s"
                    f"{n / w['wall_s'] / 1e6:13.2f}{n / w['cpu_s'] / 1e6:8.2f}{w['mb']:6.0f} MB")
            o = res.get("write_against", {}).get(comp, {})
            o = o.get(name, o.get("estimate-only.mcap") if name == "estimate.mcap" else None)
            if o is not None:
                line += f"{w['cpu_s'] / o['cpu_s']:9.2f} (old {n / o['cpu_s'] / 1e6:.2f} M/s)"
            lines.append(line)
    if "display_frames" in res:
        f, floor = res["display_frames"], res["display_floor_cpu_s"]
        for side, key in (("this checkout", "write"), (Path(res.get("against", "")).name, "write_against")):
            for comp, r in res.get(key, {}).items():
                if "estimate.mcap" in r and "estimate-only.mcap" in r:
                    extra = r["estimate.mcap"]["cpu_s"] - r["estimate-only.mcap"]["cpu_s"]
                    lines.append(f"  display topics, {side} ({comp}): {f} frames, {extra:.2f} s of CPU "
                                 f"({extra / f * 1e6:.1f} µs a frame, {extra / floor:.2f}× the SDK's)")
        lines.append(f"  the SDK alone building, encoding and logging the same messages: {floor:.2f} s "
                     f"({floor / f * 1e6:.1f} µs a frame)")
    for name in ("log.mcap", "estimate.mcap"):
        if f"{name} decoded" in res:
            lines.append(f"  {name} ({res['default']}) decoded by mcap_ros2 / mcap_protobuf: "
                         f"{res[f'{name} decoded']} messages in {res[f'{name} decode_s']:.0f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3_600_000)
    ap.add_argument("--no-decode", action="store_true")
    ap.add_argument("--repeat", type=int, default=2, help="best of this many writes of each")
    ap.add_argument("--against", metavar="DIR", type=Path, help="another checkout, timed side by side")
    ap.add_argument("--compressions", default="lz4,zstd,none", help="chunk compressions to time (comma list)")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(args.samples, not args.no_decode, args.repeat, args.against, tuple(args.compressions.split(",")))
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
