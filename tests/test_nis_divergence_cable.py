"""The innovations in cable length under every tuning (cdpr_cli/core/evaluation/innovations.py; issue 26 item 3): read
back
from the posteriors exactly, refused at their first sustained excess of what the sensors allow, with the time,
and, when the filter later leaves the workspace, at that earlier time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.core.estimators.ekf import CABLE_MISMATCH_M, EstimateResult, FilterDivergence
from cdpr_cli.core.evaluation import innovations
from cdpr_cli.errors import DivergenceError
from cdpr_cli.jobs.estimate_config import EstimateConfig
from cdpr_cli.jobs.prepare import FilterErrors, Prepared, prepare

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def _euler_run(n_motors: int = 2, N: int = 2000, dt: float = 2e-3, seed: int = 0):
    """Posteriors that follow eq 33's step exactly (θ_k = θ_{k−1} + Δt θ̇_{k−1}), and readings off them by a known ν."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) * dt
    s = 3 + n_motors
    x = np.zeros((N, 2 * s))
    x[:, 3:s] = rng.normal(0, 1, (N, n_motors))  # θ̇
    for k in range(1, N):
        x[k, s + 3:] = x[k - 1, s + 3:] + dt * x[k - 1, 3:s]
    nu = rng.normal(0, 1e-3, (N, n_motors))
    y = x[:, s + 3:] + nu
    res = EstimateResult(t=t, x=x, sigma=np.ones_like(x), tension=np.zeros((N, n_motors)), nis=np.ones(N),
                         n_obs=np.full(N, n_motors), predict_s=np.zeros(N), correct_s=np.zeros(N),
                         gaps=np.zeros(N, dtype=bool), n=n_motors)
    return res, y, nu


def test_allowance_is_the_mismatch_with_the_reading_error():
    L = innovations.allowance(np.array([0.036, 0.02]), np.array([2 * np.pi / 600, 0.0]), np.array([0.0, 1e-3]))
    assert L == pytest.approx(np.hypot(CABLE_MISMATCH_M, [0.036 * 2 * np.pi / 600, 0.02 * 3e-3]), rel=1e-15)


def test_innovations_are_read_back_exactly_whole_and_in_parts():
    res, y, nu = _euler_run()
    r, L = np.array([0.036, 0.05]), np.array([0.01, 0.02])
    obs = np.array([0, 1])
    z, c = innovations.normalised_squares(None, res, y, obs, r, L)
    assert c[0] == 0 and np.all(c[1:] == 2)
    assert z[1:] == pytest.approx(np.sum((nu[1:] * r / L) ** 2, axis=1), rel=1e-9)
    from cdpr_cli.core.estimators.registry import cut

    zp, cp, prev = [], [], None
    for a in range(0, res.t.size, 700):  # as Measure gets them from a streamed run
        part = cut(res, a, a + 700)
        zz, cc = innovations.normalised_squares(prev, part, y[a:a + 700], obs, r, L)
        zp.append(zz)
        cp.append(cc)
        prev = (float(part.t[-1]), part.x[-1])
    assert np.array_equal(np.concatenate(cp), c) and np.concatenate(zp) == pytest.approx(z, rel=1e-12)
    # a step over a gap (sub-stepped: not eq 33's single step) and an uncorrected sample count for nothing
    gaps, n_obs = res.gaps.copy(), res.n_obs.copy()
    gaps[10], n_obs[20] = True, 0
    from dataclasses import replace

    z2, c2 = innovations.normalised_squares(None, replace(res, gaps=gaps, n_obs=n_obs), y, obs, r, L)
    assert c2[10] == c2[20] == 0 and z2[10] == z2[20] == 0


def test_first_sustained_excess_and_only_that():
    t = np.arange(5000) * 2e-3
    z, c = np.full(t.size, 0.01), np.ones(t.size, dtype=np.int64)  # 10 % of the allowance, RMS
    assert innovations.first_excess(t, z, c, 0.01) is None
    spike = z.copy()
    spike[2000] = 200.0  # one sample 14 times the allowance: 0.8 on a 250-sample window's mean
    assert innovations.first_excess(t, spike, c, 0.01) is None
    start = z.copy()
    start[:200] = 1e4  # the initial transient (first 0.5 s) is not a fault
    assert innovations.first_excess(t, start, c, 0.01) is None
    run = z.copy()
    run[3000:] = 4.0  # from t = 6 s: twice the allowance, sustained
    ex = innovations.first_excess(t, run, c, 0.01)
    assert ex is not None and 6.0 <= ex.t_end <= 6.0 + 0.5 and ex.t_start == pytest.approx(ex.t_end - 0.5, abs=3e-3)
    assert ex.ratio > 1.0 and ex.allowance == 0.01


@pytest.mark.parametrize("block", [1 << 18, 1000, 1])
def test_the_excess_is_found_the_same_a_block_of_windows_at_a_time(monkeypatch, block):
    """The windows are searched a block at a time (no log-long temporaries): any block size finds the first excess
    of the whole log's windows (ekf.windowed_nis over every sample at once) to the bit, one in a later block
    included, and the same none."""
    from cdpr_cli.core.estimators import ekf

    rng = np.random.default_rng(3)
    t = np.arange(5000) * 2e-3
    z, c = rng.uniform(0.0, 0.02, t.size), np.ones(t.size, dtype=np.int16)
    z[4100:4180], c[4100:4105] = 30.0, 0  # the excess: in the fifth block of 1000, its first samples uncounted
    S, M, lo = ekf.windowed_nis(t, np.where(c > 0, z, np.nan), c)
    mean = np.where(M > 0, S / np.maximum(M, 1), 0.0)
    k = int(np.flatnonzero((mean > 1.0) & (t[lo] - t[0] >= 0.5))[0])
    monkeypatch.setattr(ekf, "NIS_BLOCK", block)
    ex = innovations.first_excess(t, z, c, 0.01)
    assert k > 4105 and ex == innovations.CableExcess(t_start=float(t[lo[k]]), t_end=float(t[k]),
                                                     t_peak=float(t[4105 + int(np.argmax(z[4105:k + 1]))]),
                                                     ratio=float(np.sqrt(mean[k])), allowance=0.01)
    assert innovations.first_excess(t, np.minimum(z, 0.5), c, 0.01) is None


@pytest.fixture(scope="module")
def line_prep() -> Prepared:
    return prepare(EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), sensors=(1, 2, 3), tuning="paper"))


def test_the_check_applies_under_a_hand_set_tuning(tmp_path, monkeypatch):
    """The paper tuning's correct run of line_encoder {1,2,3} passes (its innovations peak at 0.16 mm of cable, 1.6 %
    of the 10 mm; tests/test_reproduce.py runs it); with an allowance of 1 µm it is refused, exit 2, one line naming
    the time, nothing written."""
    args = ["estimate", str(SAMPLES / "line_encoder.mcap"), "--sensors", "1,2,3", "--tuning", "paper", "--no-figures",
            "-q", "-o"]
    tight = Prepared.cable_allowance

    def one_micron(self):  # noqa: ANN001, ANN202
        obs, r, _ = tight(self)
        return obs, r, np.full(obs.size, 1e-6)

    monkeypatch.setattr(Prepared, "cable_allowance", one_micron)
    res = CliRunner().invoke(cli, [*args, str(tmp_path / "bad")], catch_exceptions=False)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert "filter diverged: its innovations left what the sensors allow" in lines[0] and "paper tuning" in lines[0]
    # at the first window of samples after the first 0.5 s (the initial transient's)
    assert lines[0].startswith(f"cdpr: error: {SAMPLES / 'line_encoder.mcap'}: t=0.999 s: filter diverged")
    assert not (tmp_path / "bad").exists()


def test_a_later_divergence_is_reported_where_the_innovations_left(line_prep, monkeypatch):
    """The filter leaving the workspace at t = 2.9 s after innovations beyond the allowance from t = 1.2 s: the
    refusal names the earlier time (the run is filtered again up to the divergence to find it)."""
    ex = innovations.CableExcess(t_start=0.7, t_end=1.2, t_peak=1.1, ratio=3.0, allowance=0.01)
    seen = []
    monkeypatch.setattr(Prepared, "cable_excess_before", lambda self, k: seen.append(k) or ex)
    with pytest.raises(DivergenceError) as err, FilterErrors(line_prep):
        raise FilterDivergence("end-effector estimate left the robot's workspace by more than 100 m", 2.9)
    msg = str(err.value)
    assert err.value.where == "t=1.2 s" and "RMS 30 mm of cable length over t=0.7–1.2 s" in msg
    assert "then, at t=2.9 s: end-effector estimate left" in msg
    assert seen == [int(np.searchsorted(line_prep.log.t, 2.9))]
    monkeypatch.setattr(Prepared, "cable_excess_before", lambda self, k: None)  # none before: the divergence itself
    with pytest.raises(DivergenceError) as err, FilterErrors(line_prep):
        raise FilterDivergence("state or covariance is no longer finite", 2.9)
    assert err.value.where == "t=2.9 s"


def test_cable_excess_before_filters_again_up_to_the_sample(line_prep):
    assert line_prep.cable_excess_before(1500) is None  # the correct run: nothing to report
