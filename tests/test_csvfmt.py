"""The compiled CSV formatter writes exactly what pandas writes with float_format="%.17g", na_rep=""."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("numba")

from cdpr_cli.report import csvfmt  # noqa: E402
from cdpr_cli.report.export import write_table_csv  # noqa: E402


def _ref(block: np.ndarray) -> bytes:
    # pandas applies float_format with the % operator: the reference is exactly that
    return "".join(",".join("" if v != v else "%.17g" % v for v in row) + "\n" for row in block).encode()  # noqa: UP031


EDGES = [0.0, -0.0, 1.0, -1.0, 0.1, 0.5, 1e16, 1e17, 9.999999999999999e16, 123456789012345678.0, 1e-4, 1e-5,
         9.99999999999999e-5, 0.00010000000000000001, 2.0**-25, 1 / 3, 2 / 3, 1e22, 1e23, 5e-7, 1e100, 1.5e-100,
         np.nan, np.inf, -np.inf, 1e300, 1e-300, 5e-324, np.finfo(float).max, np.finfo(float).tiny]


@pytest.mark.parametrize("v", EDGES)
def test_edge_values(v):
    row = np.array([[v]])
    out = csvfmt.format_rows(row)
    assert out is None or out == _ref(row)  # None: declined, pandas writes it (exactly)


def test_declines_only_what_it_cannot_decide():
    # a tie where 10^k is inexact (2**-25 has 18 significant digits ending in 5, k = 24), extreme
    # magnitudes and subnormals; ties where 10^k is exact are rounded half to even (1197998419422568.75)
    for v in (2.0**-25, 1e300, 1e-300, 5e-324):
        assert csvfmt.format_rows(np.array([[v]])) is None
    for v in (0.1, 1e-5, 12.5, 1e16, 1197998419422568.75, 1197998419422568.25):
        assert csvfmt.format_rows(np.array([[v]])) is not None


@settings(derandomize=True, deadline=None, max_examples=300)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=12))
def test_any_row_matches_percent_17g(values):
    row = np.array([values])
    out = csvfmt.format_rows(row)
    assert out is None or out == _ref(row)


def test_random_magnitudes_are_formatted_not_declined():
    rng = np.random.default_rng(3)
    block = np.exp(rng.uniform(-200, 200, (3000, 5))) * rng.choice([-1.0, 1.0], (3000, 5))
    block[::17, 2] = np.nan
    out = [csvfmt.format_rows(r[None, :]) for r in block]
    assert sum(o is None for o in out) <= 3  # ties are rare: a chunk almost never falls back
    assert b"".join(o for o in out if o is not None) == b"".join(_ref(r[None, :]) for r, o in zip(block, out,
                                                                                                 strict=True)
                                                                 if o is not None)


def test_estimate_csv_is_the_same_file_either_way(tmp_path):
    rng = np.random.default_rng(4)
    cols = {"t": np.arange(1000) * 1e-3, "x": rng.normal(0.9, 0.1, 1000), "tension_1": rng.normal(10, 2, 1000),
            "nis": np.where(rng.random(1000) < 0.1, np.nan, rng.exponential(1e-4, 1000)),
            "tiny": np.full(1000, 2.0**-25)}  # a tie in every row of one chunk: that chunk goes to pandas
    cols["tiny"][:500] = 1e-9
    write_table_csv(cols, tmp_path / "a.csv", comments={"log": "x.mcap"}, chunk=300, compiled=True)
    write_table_csv(cols, tmp_path / "b.csv", comments={"log": "x.mcap"}, chunk=300, compiled=False)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
