"""The round-off comparisons of tests/approx.py pass round-off and catch a real change, saying where."""

from __future__ import annotations

import json

import numpy as np
import pytest
from approx import RESIM_RTOL, assert_close, assert_same_mcap_content, assert_same_table_text
from mcap.writer import Writer


def test_assert_close_passes_round_off_and_names_the_worst_value():
    e = np.array([[1.0, -2.0], [0.0, 3.0], [np.nan, 4.0]])
    assert_close(e * (1 + 3e-16), e)
    assert_close(e + np.array([[0, 0], [1e-16, 0], [0, 0]]), e)  # near zero: judged against the column
    worse = e.copy()
    worse[1, 1] *= 1 + 1e-9
    with pytest.raises(AssertionError, match=r"1 of 6 values .* worst at index \(1, 1\)"):
        assert_close(worse, e, what="x")
    nan_moved = e.copy()
    nan_moved[2, 0] = 0.0
    with pytest.raises(AssertionError, match="non-finite"):
        assert_close(nan_moved, e)


TABLE = "# meta: 1.5\nt,theta_1,current_1,label\n0.001,0.5,-1.25,a\n0.002,0.5,1.0000000000000002e-17,b\n"


def test_table_text_compares_layout_exactly_and_numbers_to_round_off():
    base = TABLE.encode()
    assert_same_table_text(TABLE.replace("-1.25", "-1.2500000000000002").encode(), base)
    for changed, message in ((TABLE.replace("-1.25", "-1.2500001"), "line 3, cell 3"),
                             (TABLE.replace(",b", ",c"), "line 4, cell 4"),
                             (TABLE.replace("meta: 1.5", "meta: 1.6"), "line 1"),
                             (TABLE.replace("\n", "\r\n"), "line endings"),
                             (TABLE.replace(",a", ",a,"), "cells")):
        with pytest.raises(AssertionError, match=message):
            assert_same_table_text(changed.encode(), base)
    assert_same_table_text(TABLE.encode("utf-16"), TABLE.encode("utf-16"))


def _mcap(path, values):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        for i, v in enumerate(values):
            w.add_message(cid, i, json.dumps({"v": [v, 2.0]}).encode(), i)
        w.finish()


def test_mcap_content_compares_messages_not_bytes(tmp_path):
    _mcap(tmp_path / "a.mcap", [1.0, 0.5])
    _mcap(tmp_path / "b.mcap", [1.0 + 2e-16, 0.5])
    assert_same_mcap_content(tmp_path / "b.mcap", tmp_path / "a.mcap")
    _mcap(tmp_path / "c.mcap", [1.0, 0.5 * (1 + 100 * RESIM_RTOL)])
    with pytest.raises(AssertionError, match=r"messages\[1\]\.data\.v\[0\]"):
        assert_same_mcap_content(tmp_path / "c.mcap", tmp_path / "a.mcap")
    _mcap(tmp_path / "d.mcap", [1.0])
    with pytest.raises(AssertionError, match="1 messages vs 2"):
        assert_same_mcap_content(tmp_path / "d.mcap", tmp_path / "a.mcap")
