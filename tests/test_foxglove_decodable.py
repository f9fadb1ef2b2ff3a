"""Every MCAP cdpr writes is decoded, message by message, by the mcap library's own ROS 2 decoder (what
Foxglove reads), and holds the numbers of the log or of estimate.csv bit for bit.

Here: a 3 k-sample simulated log and the estimate.mcap of a 3 k-sample run. The 3.6 M-sample case is
``benchmarks/bench_foxglove.py`` (it takes minutes through the pure-Python decoder).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory

from cdpr_cli.ingest import read_log
from cdpr_cli.ingest.csv_text import exact_float_kw
from cdpr_cli.jobs import simulate as sim
from cdpr_cli.jobs.estimate import EstimateConfig, run
from cdpr_cli.report import export

LINE = str(Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.mcap")


def decoded(path: Path) -> dict[str, tuple[list[int], list]]:
    """topic -> (log times, decoded messages), every message through mcap_ros2's DecoderFactory (the ros2msg
    schemas) or mcap_protobuf's (the foxglove.* ones estimate.mcap's display topics carry)."""
    out: dict[str, tuple[list[int], list]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory(), ProtobufDecoders()])
        summary = reader.get_summary()
        for schema, channel, msg, dec in reader.iter_decoded_messages(log_time_order=False):
            assert (schema.encoding, channel.message_encoding) in {("ros2msg", "cdr"), ("protobuf", "protobuf")}
            assert schema.encoding == "protobuf" or not schema.name.startswith("foxglove.")
            assert msg.publish_time == msg.log_time
            times, msgs = out.setdefault(channel.topic, ([], []))
            times.append(msg.log_time)
            msgs.append(dec)
    assert sum(len(m) for _, m in out.values()) == summary.statistics.message_count  # every message decoded
    return out


def stack(msgs: list, key: str) -> np.ndarray:
    return np.array([getattr(m, key) for m in msgs], dtype=float)


def test_simulated_log_is_decoded_by_the_library(tmp_path):
    path = tmp_path / "sim.mcap"
    sim.run(sim.SimulateConfig(output=str(path), trajectory="circle", rate=1000.0, seed=2))
    log = read_log(path)
    assert log.n_samples >= 3000 and log.truth is not None
    got = decoded(path)
    assert set(got) == {"/cdpr/motors", "/cdpr/truth"}
    for topic, (times, msgs) in got.items():
        assert len(msgs) == log.n_samples
        np.testing.assert_array_equal((np.array(times, dtype=np.uint64) - np.uint64(log.t0_ns)).view(np.int64),
                                      np.rint(log.t * 1e9).astype(np.int64), err_msg=topic)
    motors, truth = got["/cdpr/motors"][1], got["/cdpr/truth"][1]
    np.testing.assert_array_equal(stack(motors, "theta"), log.theta)
    np.testing.assert_array_equal(stack(motors, log.effort_kind), log.effort)
    for key in ("p", "v", "theta", "omega", "tension"):
        np.testing.assert_array_equal(stack(truth, key), getattr(log.truth, key), err_msg=key)


@pytest.mark.parametrize("smoother", ["none", "rts"])
def test_estimate_mcap_is_decoded_by_the_library(tmp_path, smoother):
    r = run(EstimateConfig(log=LINE, filter="ekf-uk", sensors=(1, 2, 3), smoother=smoother))
    export.write_estimate(r, tmp_path / "out", figures=False)
    table = pd.read_csv(tmp_path / "out" / "estimate.csv", comment="#", **exact_float_kw())
    got = decoded(tmp_path / "out" / "estimate.mcap")
    assert set(got) == {"/cdpr/estimate", "/cdpr/pose", "/cdpr/tf", "/cdpr/scene"}  # tests/test_foxglove_scene.py
    times, msgs = got["/cdpr/estimate"]
    assert len(msgs) == len(table) == 3001
    np.testing.assert_allclose((np.array(times) - r.log.t0_ns) / 1e9, table["t"], rtol=0, atol=1e-9)
    for name, width, _, columns in export.estimate_fields(r.result.n, list(table.columns)):
        values = stack(msgs, name)
        expect = table[columns].to_numpy(dtype=float)
        # the CSV round-trips float64: the message and the CSV hold the same doubles (NaN where the CSV is empty)
        np.testing.assert_array_equal(values if width else values[:, None], expect, err_msg=name)
