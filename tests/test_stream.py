"""The streamed `cdpr estimate` (jobs.estimate.run_to_dir) against the whole-log run, and its parts:
running metrics, the FK1234 velocity carried across parts, the figure rows, the background CSV."""

from __future__ import annotations

import json
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_cli.core.evaluation import metrics
from cdpr_cli.core.kinematics import fk as kinematics
from cdpr_cli.jobs import estimate as est
from cdpr_cli.jobs import measure, stream
from cdpr_cli.report import decimate, export

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def _splits(n: int, cuts: list[int]) -> list[tuple[int, int]]:
    edges = sorted({0, n, *(c % (n + 1) for c in cuts)})
    return list(zip(edges[:-1], edges[1:], strict=True))


# ------------------------------------------------------------------------------------------ metrics

@settings(derandomize=True, max_examples=60, deadline=None)
@given(st.integers(2, 300), st.lists(st.integers(0, 400), max_size=6), st.integers(0, 2**31 - 1))
def test_error_accumulator_over_parts_is_error_stats(n, cuts, seed):
    rng = np.random.default_rng(seed)
    est_, ref = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    est_[rng.random(n) < 0.1, rng.integers(0, 3)] = np.nan  # flagged samples are skipped, row-wise
    acc = metrics.ErrorAccumulator()
    for a, b in _splits(n, cuts):
        acc.add(est_[a:b], ref[a:b])
    whole, parts = metrics.error_stats(est_, ref), acc.stats()
    np.testing.assert_allclose(parts.rms, whole.rms, rtol=1e-12)
    np.testing.assert_array_equal(parts.max, whole.max)
    assert parts.n == whole.n


def test_per_column_accumulator_is_nanmean_and_nanmax():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(500, 4)), rng.normal(size=(500, 4))
    a[rng.random((500, 4)) < 0.2] = np.nan
    a[:, 3] = np.nan  # a column without any value: NaN, not 0
    acc = metrics.ErrorAccumulator(4, per_column=True)
    for lo, hi in _splits(500, [17, 250, 251]):
        acc.add(a[lo:hi], b[lo:hi])
    d = a - b
    with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
        np.testing.assert_allclose(acc.rms(), np.sqrt(np.nanmean(d**2, axis=0)), rtol=1e-12)
        np.testing.assert_array_equal(acc.max(), np.nanmax(np.abs(d), axis=0))


def test_inside_and_constraint_accumulators_match_their_one_pass_functions():
    rng = np.random.default_rng(4)
    p, c = rng.normal(size=(400, 3)), rng.normal(size=(400, 3))
    p[10] = np.nan
    half = np.array([0.5, 1.0, 2.0])
    ins, cv = metrics.InsideAccumulator(half), metrics.ConstraintAccumulator()
    phis = rng.normal(size=(400, 4)) * 1e-3
    for a, b in _splits(400, [1, 99, 300]):
        ins.add(p[a:b], c[a:b])
        cv.add(phis[a:b])
    assert ins.fractions() == pytest.approx(metrics.inside_fraction(p, c, half), rel=0, abs=0)
    np.testing.assert_allclose(cv.result(), metrics.constraint_violation(phis), rtol=1e-12)


def test_fk_velocity_stream_is_the_one_pass_velocity_across_flagged_samples():
    t = np.cumsum(np.full(2000, 1e-3))
    p = np.column_stack([np.sin(3 * t), np.cos(2 * t), 0.1 * t])
    p[[5, 700, 701, 1500]] = np.nan  # flagged FK samples
    ok = np.all(np.isfinite(p), axis=1)
    whole = np.full_like(p, np.nan)
    whole[ok] = kinematics.fk_velocity(t[ok], p[ok], 15.0)
    s = kinematics.FKVelocityStream(15.0)
    parts = np.vstack([s.add(t[a:b], p[a:b]) for a, b in _splits(2000, [1, 6, 700, 701, 702, 1999])])
    np.testing.assert_allclose(parts, whole, rtol=1e-10, atol=1e-12)
    assert np.array_equal(np.isnan(parts), np.isnan(whole))


# --------------------------------------------------------------------------------------- figure rows

def test_decimator_keeps_every_bins_extremes_and_first_nan():
    n = 3 * decimate.KEEP_ALL
    b = decimate.bin_size(n)
    rng = np.random.default_rng(5)
    cols = {"t": np.arange(n) * 1e-3, "x": rng.normal(size=n), "ref_x": rng.normal(size=n)}
    cols["x"][123_457] = np.nan
    dec = decimate.Decimator(n)
    for a, c in [(0, 4 * b), (4 * b, 9 * b), (9 * b, n)]:
        dec.add(a, {k: v[a:c] for k, v in cols.items()})
    kept = dec.table()
    assert kept["t"].size < n / 20 and np.all(np.diff(kept["t"]) > 0)  # a small subset, in time order
    assert kept["t"][0] == 0.0 and kept["t"][-1] == cols["t"][-1]
    idx = np.round(kept["t"] / 1e-3).astype(int)
    err = cols["x"] - cols["ref_x"]
    for k in (0, 60, n // b - 1):  # some bins, the last one included
        sl = slice(k * b, min(n, (k + 1) * b))
        for y in (cols["x"], cols["ref_x"], err):
            seg = y[sl]
            if np.isfinite(seg).any():
                assert k * b + np.nanargmax(seg) in idx and k * b + np.nanargmin(seg) in idx
    assert 123_457 in idx  # the gap survives
    with pytest.raises(ValueError, match="bin boundary"):
        decimate.Decimator(n).add(b + 1, {k: v[:10] for k, v in cols.items()})


def test_a_short_log_keeps_every_row():
    dec = decimate.Decimator(1000)
    dec.add(0, {"t": np.arange(600.0), "x": np.ones(600)})
    dec.add(600, {"t": np.arange(600.0, 1000.0), "x": np.ones(400)})
    assert dec.table()["t"].size == 1000


# ------------------------------------------------------------------------------------ the whole run

def _csv(path: Path) -> dict[str, np.ndarray]:
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    rows = np.array([[float(v) if v else np.nan for v in ln.split(",")] for ln in lines[1:]])
    return dict(zip(lines[0].split(","), rows.T, strict=True))


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """The same estimate in memory (run + write_estimate) and streamed in parts of 512 samples."""
    cfg = est.EstimateConfig(log=str(SAMPLES / "circle_resolver.mcap"), robot=str(SAMPLES / "robot.toml"),
                             sensors=(1, 3), friction_comp="coulomb")
    tmp = tmp_path_factory.mktemp("stream")
    whole = est.run(cfg)
    export.write_estimate(whole, tmp / "whole", figures=False)
    mp = pytest.MonkeyPatch()
    mp.setattr(est, "STREAM_CHUNK", 512)
    try:
        streamed = est.run_to_dir(cfg, tmp / "stream", figures=True)
    finally:
        mp.undo()
    return whole, streamed, tmp


def test_streamed_outputs_are_the_whole_runs(both):
    whole, streamed, tmp = both
    assert whole.log.n_samples > 5 * 512  # several parts
    a, b = _csv(tmp / "whole" / "estimate.csv"), _csv(tmp / "stream" / "estimate.csv")
    assert a.keys() == b.keys()
    for k in a:  # the filter's output bit for bit whatever the part size; the FK velocity's low-pass
        if k.startswith("fk_v"):  # recursion is vectorised by blocks, which the parts cut elsewhere
            np.testing.assert_allclose(b[k], a[k], rtol=1e-9, atol=1e-12, err_msg=k)
        else:
            np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    ma = json.loads((tmp / "whole" / "metrics.json").read_text())
    mb = json.loads((tmp / "stream" / "metrics.json").read_text())
    assert ma.keys() == mb.keys()

    def close(x, y, path=""):
        if isinstance(x, dict):
            for k in x:
                close(x[k], y[k], f"{path}.{k}")
        elif isinstance(x, list):
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                close(u, v, f"{path}[{i}]")
        elif isinstance(x, float) and "timing" not in path:
            assert y == pytest.approx(x, rel=1e-11, abs=1e-300), path
        elif "timing" not in path:
            assert x == y, path

    close(ma, mb)
    assert sorted(p.name for p in (tmp / "stream" / "figures").iterdir()) == [
        "consistency.png", "errors.png", "motors.png", "positions.png", "tensions.png", "velocities.png"]
    assert streamed.result is None and streamed.log is None and streamed.metrics == mb


def test_streamed_mcap_reads_back_as_the_csv(both):
    from mcap.reader import make_reader

    _, _, tmp = both
    from mcap_ros2.decoder import DecoderFactory

    with open(tmp / "stream" / "estimate.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        msgs = [d for _, _, _, d in reader.iter_decoded_messages(topics=["/cdpr/estimate"])]
    lines = [ln for ln in (tmp / "stream" / "estimate.csv").read_text().splitlines() if not ln.startswith("#")]
    names, rows = lines[0].split(","), lines[1:]
    assert len(msgs) == len(rows)
    k = len(msgs) // 2
    row = dict(zip(names, rows[k].split(","), strict=True))
    assert list(msgs[k].p) == [float(row["x"]), float(row["y"]), float(row["z"])]


def test_a_divergence_found_at_the_end_leaves_no_output(tmp_path, monkeypatch):
    from cdpr_cli.errors import DivergenceError

    def diverged(log, res, *limit):  # what check_innovations raises for a run the χ² test refuses
        raise DivergenceError("filter diverged: innovation NIS", path=log.source)

    monkeypatch.setattr(measure, "check_innovations", diverged)
    cfg = est.EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), robot=str(SAMPLES / "robot.toml"))
    with pytest.raises(DivergenceError):
        est.run_to_dir(cfg, tmp_path / "out")
    assert not (tmp_path / "out").exists() and list(tmp_path.iterdir()) == []


def test_ahead_hands_the_producers_error_to_the_consumer_and_stops_early():
    def boom():
        yield 1
        raise RuntimeError("producer failed")

    it = stream.ahead(boom())
    assert next(it) == 1
    with pytest.raises(RuntimeError, match="producer failed"):
        next(it)
    produced = []

    def endless():
        k = 0
        while True:
            produced.append(k)
            yield k
            k += 1

    before = threading.active_count()
    for k in stream.ahead(endless()):
        if k == 3:
            break
    # the producer stopped too: 4 taken, AHEAD queued, one waiting to be put, one made before the stop was seen
    assert threading.active_count() == before and len(produced) <= 4 + stream.AHEAD + 2


def test_background_csv_writer_writes_the_same_bytes_and_raises_its_error(tmp_path):
    rng = np.random.default_rng(6)
    cols = {"t": np.arange(5000) * 1e-3, "x": rng.normal(size=5000), "y": np.where(rng.random(5000) < 0.1,
                                                                                  np.nan, 1.0)}
    fg = export.CsvWriter(tmp_path / "a.csv", list(cols))
    bg = export.CsvWriter(tmp_path / "b.csv", list(cols), background=True)
    for a, b in _splits(5000, [100, 2500]):
        part = {k: v[a:b] for k, v in cols.items()}
        fg.add(part)
        bg.add(part)
    fg.close()
    bg.close()
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    bad = export.CsvWriter(tmp_path / "c.csv", ["t", "x"], background=True)
    bad.add({"t": np.zeros(3)})  # no column x: fails in the writer's thread
    with pytest.raises(KeyError):
        bad.close()



def test_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, monkeypatch):
    import errno

    from cdpr_cli.errors import InputError

    def full(names, cols):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export, "_arrow_table", full)
    cfg = est.EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), robot=str(SAMPLES / "robot.toml"))
    with pytest.raises(InputError, match="cannot write the output: No space left on device"):
        est.run_to_dir(cfg, tmp_path / "out", figures=False)
    assert list(tmp_path.iterdir()) == []


def test_a_failed_run_leaves_no_writer_thread(tmp_path, monkeypatch):
    from cdpr_cli.errors import DivergenceError

    def diverged(log, res, *limit):
        raise DivergenceError("filter diverged", path=log.source)

    monkeypatch.setattr(measure, "check_innovations", diverged)
    before = {t.name for t in threading.enumerate()}
    cfg = est.EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), robot=str(SAMPLES / "robot.toml"))
    with pytest.raises(DivergenceError):
        est.run_to_dir(cfg, tmp_path / "out", figures=False)
    assert {t.name for t in threading.enumerate()} - before == set()


@pytest.fixture(scope="module")
def smoothed_runs():
    """--smoother rts on the line log in memory, with both engines."""
    cfg = est.EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), sensors=(1, 2, 3), smoother="rts")
    return {e: est.run(replace(cfg, engine=e)) for e in ("numpy", "compiled")}


def _engines_agree(a, b):
    # 1e-8 of max(1, |x|) (θ̇ ~ 5 rad/s) and of σ's largest; measured ≤ 8e-11 for every formulation (x, σ, filtered
    # and smoothed). It was 3e-8 for EKF-P while eq 10 was solved with M + αΦ_qᵀΦ_q (cond 4.5e10), whose
    # round-off the constrained filter amplified; the push-through form (formulations.Penalty) removed that.
    np.testing.assert_allclose(b.x_smooth, a.x_smooth, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(b.sigma_smooth, a.sigma_smooth, rtol=0, atol=1e-8 * a.sigma_smooth.max())
    np.testing.assert_allclose(b.sigma, a.sigma, rtol=0, atol=1e-8 * a.sigma.max())


def test_smoother_engines_agree_on_the_line_log(smoothed_runs):
    pytest.importorskip("numba")
    _engines_agree(smoothed_runs["numpy"].result, smoothed_runs["compiled"].result)


@pytest.mark.parametrize("flt", ["ekf-uk", "ekf-ukp"])
def test_smoother_engines_agree_for_the_uk_formulations(flt):
    pytest.importorskip("numba")
    cfg = est.EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), sensors=(1, 2, 3), smoother="rts", filter=flt)
    _engines_agree(*(est.run(replace(cfg, engine=e)).result for e in ("numpy", "compiled")))


def test_streamed_smoother_equals_the_in_memory_one_and_leaves_no_spill(smoothed_runs, tmp_path, monkeypatch):
    whole = smoothed_runs["compiled"]
    monkeypatch.setattr(est, "STREAM_CHUNK", 512)  # six parts, read back in reverse
    est.run_to_dir(whole.config, tmp_path / "out", figures=False)
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # the spill files had no name, nothing is left
    b = _csv(tmp_path / "out" / "estimate.csv")
    s, res = whole.robot.s, whole.result
    for j, a in enumerate("xyz"):
        np.testing.assert_array_equal(b[f"smoothed_{a}"], res.x_smooth[:, s + j])
        np.testing.assert_array_equal(b[f"smoothed_sigma_v{a}"], res.sigma_smooth[:, j])
        np.testing.assert_array_equal(b[f"smoothed_v{a}"], res.x_smooth[:, j])  # at the sample times, across parts
        np.testing.assert_array_equal(b[a], res.x[:, s + j])  # the filtered estimate is kept
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["smoothed"]["position_error"]["rms"] == pytest.approx(whole.metrics["smoothed"]["position_error"]["rms"],
                                                                   rel=1e-12)


def test_a_failing_backward_pass_leaves_nothing(tmp_path, monkeypatch):
    from cdpr_cli.core.estimators import ekf, ekf_fast

    def fail(self, a, b, x_f, cov_f):  # noqa: ANN001
        raise OSError("disk gone")

    monkeypatch.setattr(ekf_fast.Smoother, "block", fail)
    monkeypatch.setattr(ekf.RtsBlocks, "block", fail)
    cfg = est.EstimateConfig(log=str(SAMPLES / "line_encoder.mcap"), sensors=(1, 2, 3), smoother="rts")
    with pytest.raises(OSError, match="disk gone"):
        est.run_to_dir(cfg, tmp_path / "out", figures=False)
    assert list(tmp_path.iterdir()) == []
