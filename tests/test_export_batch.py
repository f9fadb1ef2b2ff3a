"""estimate.mcap of a long run: /cdpr/estimate_batch holds every number of estimate.csv, bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
from mcap.reader import make_reader

from cdpr_cli.ingest.csv_log import exact_float_kw
from cdpr_cli.jobs.estimate import EstimateConfig, run
from cdpr_cli.report import export
from cdpr_cli.schemas_util import load_schema

LINE = str(Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.mcap")


def test_long_runs_get_the_lossless_batched_channel(tmp_path, monkeypatch):
    monkeypatch.setattr(export, "PER_SAMPLE_MAX", 1000)  # the line log's 3001 samples count as long
    monkeypatch.setattr(export, "BATCH_SAMPLES", 700)
    r = run(EstimateConfig(log=LINE, filter="ekf-uk", sensors=(1, 2, 3)))
    export.write_estimate(r, tmp_path / "out", figures=False)
    table = pd.read_csv(tmp_path / "out" / "estimate.csv", comment="#", **exact_float_kw())
    with open(tmp_path / "out" / "estimate.mcap", "rb") as fh:
        msgs = list(make_reader(fh, validate_crcs=True).iter_messages())
    assert len(msgs) == 5  # ceil(3001 / 700)
    parts: dict[str, list[np.ndarray]] = {}
    stamps = []
    for schema, channel, msg in msgs:
        assert channel.topic == "/cdpr/estimate_batch" and channel.message_encoding == "cdpr.batch"
        cut = msg.data.index(b"\n")
        head = json.loads(msg.data[:cut])
        jsonschema.validate(head, load_schema("mcap_estimate_batch"))
        assert json.loads(schema.data) == load_schema("mcap_estimate_batch")
        c, names = head["count"], head["columns"]
        assert names == [k for k in table.columns if k != "t"]
        assert len(msg.data) == cut + 1 + 8 * c * (1 + len(names))
        st = np.frombuffer(msg.data, "<u8", c, cut + 1)
        assert int(st[0]) == msg.log_time
        stamps.append(st)
        for j, k in enumerate(names):
            parts.setdefault(k, []).append(np.frombuffer(msg.data, "<f8", c, cut + 1 + 8 * c * (1 + j)))
    t = (np.concatenate(stamps) - r.log.t0_ns) / 1e9
    np.testing.assert_allclose(t, table["t"], rtol=0, atol=1e-9)
    for k, v in parts.items():
        # the CSV's %.17g round-trips float64: the batch and the CSV hold the same doubles
        np.testing.assert_array_equal(np.concatenate(v), table[k].to_numpy(dtype=float), err_msg=k)
