"""The run-wide statistics that metrics.json takes from log-long arrays give the numbers of their plain numpy
forms bit for bit, without those forms' log-long copies (cdpr_cli/core/evaluation/metrics.py)."""

from __future__ import annotations

import numpy as np
import pytest

from cdpr_cli.core.evaluation import metrics


@pytest.mark.parametrize("seed", range(6))
def test_the_float32_median_is_numpys_of_the_widened_array(seed):
    """Odd and even counts, small (numpy's masked-array path) and large, NaN left out, an inf kept, ties."""
    rng = np.random.default_rng(seed)
    for n in (1, 2, 3, 10, 599, 600, 601, 5000, 5001):
        a = rng.lognormal(0.0, 2.0, n).astype(np.float32)
        if seed % 2:
            a[rng.integers(0, n, max(1, n // 4))] = np.nan
        if seed == 4:
            a = np.round(a, 1)
        if seed == 5:
            a[0] = np.inf
        got = metrics.nanmedian_as_float64(a)
        want = np.nanmedian(a.astype(float)) if np.any(~np.isnan(a)) else np.nan
        assert np.array_equal(np.float64(got), np.float64(want), equal_nan=True), n
    strided = rng.normal(1.0, 0.1, (1001, 3)).astype(np.float32)  # a column of the accumulator's (N, 3) σ
    assert metrics.nanmedian_as_float64(strided[:, 1]) == np.nanmedian(strided[:, 1].astype(float))


def test_the_nis_band_fraction_counts_each_angle_count_in_its_own_band():
    rng = np.random.default_rng(1)
    n_obs = rng.integers(0, 5, 20000)
    nis = rng.chisquare(np.maximum(n_obs, 1)) * rng.choice([0.5, 1.0, 3.0], n_obs.size)
    nis[::97] = np.nan
    ok = np.isfinite(nis) & (n_obs > 0)
    inside = 0
    for k in range(1, 5):
        lo, hi = metrics.chi2_band(float(k))
        vk = nis[ok & (n_obs == k)]
        inside += np.count_nonzero((vk >= lo) & (vk <= hi))
    got = metrics.nis_consistency(nis, n_obs)
    assert got["inside_fraction"] == inside / np.count_nonzero(ok)
    assert got["mean"] == float(np.mean(nis[ok])) and got["dof"] == float(np.sum(n_obs[ok])) / np.count_nonzero(ok)
