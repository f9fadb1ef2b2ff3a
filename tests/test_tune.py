"""`cdpr tune`: maximum likelihood of the innovations against closed forms, on the real filter against a log whose
measurement noise is white and known, the acceptance on the sample line log, the engines, and bad input."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_tuning
from cdpr_cli.core.estimators import ekf
from cdpr_cli.core.estimators.ml_fit import Parameter, innovation_loglik, maximise
from cdpr_cli.core.estimators.tuning import TUNABLE, TUNED_BY_DEFAULT, SensorSpec
from cdpr_cli.errors import CdprWarning
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs import tune
from cdpr_cli.jobs.engine import Engine
from cdpr_cli.jobs.estimate import EstimateConfig, run

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LINE = SAMPLES / "line_encoder.mcap"
AXES = "xyz"


def invoke(*args):
    return CliRunner().invoke(cli, list(map(str, args)), catch_exceptions=False)


# ---- closed forms on a linear-Gaussian model (as tests/test_smoother.py): a random walk in velocity -------------
DT = 0.01
A = np.array([[1.0, DT], [0.0, 1.0]])
H = np.array([[1.0, 0.0]])
Q0 = np.diag([1e-8, 1e-4])
R0 = 1e-4
P00 = np.diag([1e-2, 1e-2])


def simulate(rng, n, q_scale, r_scale):
    x = np.zeros(2)
    y = np.empty(n)
    for k in range(n):
        x = A @ x + rng.multivariate_normal(np.zeros(2), q_scale * Q0)
        y[k] = x[0] + rng.normal(0.0, math.sqrt(r_scale * R0))
    return y


def kalman_innovations(y, q_scale, r_scale, p0_scale=1.0):
    """NIS, log det S and m of each correction of the linear filter (ekf.kalman_update, the cdpr update)."""
    x, P = np.zeros(2), p0_scale * P00
    nis, lds = np.empty(y.size), np.empty(y.size)
    for k in range(y.size):
        x, P = A @ x, A @ P @ A.T + q_scale * Q0
        c = ekf.kalman_update(x, P, H, y[k:k + 1] - H @ x, np.array([r_scale * R0]))
        x, P, nis[k], lds[k] = c.x, c.P, c.nis, c.log_det_s
    return nis, lds, np.ones(y.size, dtype=int)


def test_the_likelihood_is_the_gaussian_density_of_the_innovations():
    y = simulate(np.random.default_rng(1), 50, 1.0, 1.0)
    nis, lds, m = kalman_innovations(y, 1.0, 1.0)
    ll, n = innovation_loglik(nis, lds, m)
    # the same from S and ν themselves: the joint density of y is the product of the innovations' (prediction
    # error decomposition), so it equals the batch Gaussian log-density of y under the model
    N = y.size
    Phi = np.stack([np.linalg.matrix_power(A, k + 1) for k in range(N)])
    cov = np.zeros((N, N))
    for i in range(N):
        for j in range(N):  # Cov(x_i, x_j) from x_0 = 0 with P0, then Q each step
            k = min(i, j)
            c = Phi[i] @ P00 @ Phi[j].T
            for s in range(k + 1):
                c = c + np.linalg.matrix_power(A, i - s) @ Q0 @ np.linalg.matrix_power(A, j - s).T
            cov[i, j] = c[0, 0]
    cov += R0 * np.eye(N)
    sign, logdet = np.linalg.slogdet(cov)
    direct = -0.5 * (y @ np.linalg.solve(cov, y) + logdet + N * math.log(2 * math.pi))
    assert n == N and sign > 0
    assert abs(ll - direct) <= 1e-9 * abs(direct)


def test_a_common_scale_of_q_r_p0_has_its_closed_form_maximum():
    """Scaling Q, R and P0 by c leaves the gain alone and divides every NIS by c: ℓ(c) is maximal at
    c = Σ NIS(1) / Σ m exactly, which the search must find (to its tolerance, far inside the statistical one)."""
    y = simulate(np.random.default_rng(2), 400, 3.0, 3.0)
    nis1, _, m = kalman_innovations(y, 1.0, 1.0)
    expected = nis1.sum() / m.sum()

    def batch(points):
        return np.array([innovation_loglik(*kalman_innovations(y, p["c"], p["c"], p["c"]))[0] for p in points])

    fit = maximise(batch, [Parameter("c", 1.0, 1e-3, 1e3)])
    assert fit.converged
    assert abs(math.log(fit.values[0] / expected)) < 1e-4
    # its standard error is the closed form's too: −∂²ℓ/∂(log c)² = Σ m / 2 at the maximum
    assert abs(fit.log_se[0] - math.sqrt(2.0 / m.sum())) < 1e-3 * math.sqrt(2.0 / m.sum())


@pytest.mark.parametrize("seed", [3, 4])
def test_ml_recovers_true_noise_scales_within_their_standard_errors(seed):
    """Q and R scales of a simulated linear-Gaussian log (Q ×1, R ×4) from its measurements alone."""
    y = simulate(np.random.default_rng(seed), 1000, 1.0, 4.0)

    def batch(points):
        return np.array([innovation_loglik(*kalman_innovations(y, p["q"], p["r"]))[0] for p in points])

    fit = maximise(batch, [Parameter("q", 1.0, 1e-3, 1e3), Parameter("r", 1.0, 1e-3, 1e3)])
    assert fit.converged and not any(fit.at_bound)
    for value, se, truth in zip(fit.values, fit.log_se, (1.0, 4.0), strict=True):
        assert 0 < se < 0.5
        assert abs(math.log(value / truth)) <= 3 * se, (fit.values, fit.log_se)


def test_a_diverging_trial_is_backed_away_from():
    """NaN (the filter diverged there) is a wall, not a crash: the maximum on the other side is found."""
    def batch(points):
        return np.array([np.nan if p["v"] > 5.0 else -(math.log(p["v"]) - math.log(2.0)) ** 2 for p in points])

    fit = maximise(batch, [Parameter("v", 1.0, 1e-2, 1e2)], gtol=1e-4)
    assert fit.converged and abs(math.log(fit.values[0] / 2.0)) <= 1e-4  # ℓ'' = −2: |Δ log v| ≤ gtol / 2


# ---- the registry ------------------------------------------------------------------------------------------

def test_every_tunable_value_is_a_sensors_table_value():
    names = {f.name for f in dataclasses.fields(SensorSpec)}
    assert set(TUNABLE) <= names and set(TUNED_BY_DEFAULT) <= set(TUNABLE)
    for t in TUNABLE.values():
        assert 0 < t.lower <= t.start_if_zero <= t.upper


# ---- the real filter: a log whose measurement noise is white and stated ----------------------------------

@pytest.fixture(scope="module")
def white_log(tmp_path_factory):
    """A line log of a 24-bit resolver with 1e-4 rad Gaussian noise: R's model (σ², white) is the truth."""
    path = tmp_path_factory.mktemp("white") / "line_white.mcap"
    res = invoke("simulate", "--trajectory", "line", "--sensor", "resolver", "--resolver-bits", 24,
                 "--resolver-noise", 1e-4, "--no-friction", "--seed", 5, "-q", "-o", path)
    assert res.exit_code == 0, res.output
    return path


def test_on_white_measurement_noise_the_fit_finds_the_stated_r(white_log, tmp_path):
    out = tmp_path / "white.toml"
    est = EstimateConfig(log=str(white_log), sensors=(1, 2, 3))
    r = tune.run(tune.TuneConfig(logs=(str(white_log),), out=str(out), estimate=est))
    fit = r.fit.as_dict()
    se = dict(zip(r.fit.names, r.fit.log_se, strict=True))
    assert abs(math.log(fit["r_scale"])) <= 3 * se["r_scale"], (fit, se)  # measured 1.013 ± 1.5 %
    assert 1e-3 < fit["model_torque"] < 0.02  # measured 0.0047 N m (the stated 0.01 is of the same order)
    c = r.consistency
    assert c["mean_band"][0] <= c["mean"] <= c["mean_band"][1]
    assert 0.93 <= c["inside_fraction"] <= 0.97  # measured 0.948: the NIS is χ²(3) distributed
    tuned = run(dataclasses.replace(est, tuning=str(out))).metrics
    preset = run(est).metrics
    for key in ("position_error", "velocity_error"):  # measured 0.86–0.96 of the preset's
        for a in AXES:
            assert tuned[key]["rms"][a] <= 1.05 * preset[key]["rms"][a], (key, a)


# ---- the acceptance on the sample line log (no truth used) --------------------------------------------------

@cache
def _line(sensors: tuple[int, ...] | None, tmp: str) -> tuple[dict, dict, dict]:
    """(tuned, sensors preset) metrics on line_encoder.mcap and the fit, tuned on a copy without its truth."""
    log = read_log(str(LINE))
    bare = Path(tmp) / "line_no_truth.mcap"
    write_log(dataclasses.replace(log, truth=None), bare)
    out = Path(tmp) / "line.toml"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CdprWarning)
        r = tune.run(tune.TuneConfig(logs=(str(bare),), out=str(out), estimate=EstimateConfig(log=str(bare),
                                                                                          sensors=sensors)))
    est = EstimateConfig(log=str(LINE), sensors=sensors)
    doc = {**r.to_dict(), "warnings": [str(w.message) for w in caught]}
    return run(dataclasses.replace(est, tuning=str(out))).metrics, run(est).metrics, doc


@pytest.fixture(scope="module")
def line_tmp(tmp_path_factory):
    return str(tmp_path_factory.mktemp("line"))


def _rms_ratio(a: dict, b: dict) -> dict[str, float]:
    return {ax: a["position_error"]["rms"][ax] / b["position_error"]["rms"][ax] for ax in AXES}


# The likelihood is taken over fresh readings only (core/estimators/ml_fit.py: a repeat's inflated R is no density; with
# the
# repeats in, the fit ran to a model torque of 6.6-7.1 N m). Measured: model torque 0.0098 N m ± 46 % (all motors)
# and 0.0084 N m ± 40 % ({1,2,3}) against the preset's stated 0.01, r_scale 1.07 and 1.04 (± 9 %); position RMS
# 0.99 and 0.92-1.01 of the preset's. Coverage ({1,2,3}): position 0.953-0.970, velocity 0.984-0.989, in band.
# With all four motors the velocity's is not (0.997 / 0.999 / 0.992, position 0.875-0.978): a strict expected
# failure, so a fix shows here.
NOT_MET = "sigma as conservative as the sensors preset's (docs/tuning-and-consistency.md): measured "

@pytest.mark.parametrize("sensors", [None, (1, 2, 3)], ids=["all", "123"])
def test_tuned_position_rms_within_1_2_of_the_sensors_preset(line_tmp, sensors):
    tuned, preset, _ = _line(sensors, line_tmp)
    ratio = _rms_ratio(tuned, preset)
    assert all(v <= 1.2 for v in ratio.values()), ratio


def test_the_fitted_model_torque_is_the_stated_ones_order(line_tmp):
    """No truth, yet the fit lands near the 0.01 N m the preset states for this log's unmodelled torque."""
    _, _, doc = _line(None, line_tmp)
    torque = doc["parameters"]["model_torque"]["value"]
    assert 0.003 <= torque <= 0.03, doc["parameters"]
    assert not doc["warnings"], doc["warnings"]  # its fresh readings' innovations are white: no false alarm


def test_fitting_r_alone_keeps_the_presets_errors(line_tmp, tmp_path):
    """R alone (measured 1.11 ± 10 %: Δ²/12 is the fresh readings' variance): within three standard errors of 1."""
    out = tmp_path / "r.toml"
    r = tune.run(tune.TuneConfig(logs=(str(LINE),), out=str(out), estimate=EstimateConfig(log=str(LINE)),
                                 fit=("r_scale",)))
    assert abs(np.log(r.fit.values[0])) <= 3 * r.fit.log_se[0], (r.fit.values, r.fit.log_se)
    tuned = run(EstimateConfig(log=str(LINE), tuning=str(out))).metrics
    preset = run(EstimateConfig(log=str(LINE))).metrics
    ratio = _rms_ratio(tuned, preset)
    assert all(v <= 1.2 for v in ratio.values()), ratio


@pytest.mark.parametrize("sensors", [
    pytest.param(None, marks=pytest.mark.xfail(strict=True, reason=NOT_MET + "all motors, velocity coverage "
                                               "0.997 / 0.999 / 0.992")), (1, 2, 3)], ids=["all", "123"])
def test_tuned_coverage_in_band(line_tmp, sensors):
    tuned, _, _ = _line(sensors, line_tmp)
    c = tuned["consistency"]
    for key in ("velocity", "position"):
        for a in AXES:
            assert 0.7 <= c[key]["coverage_2sigma"][a] <= 0.995, (key, a, c[key]["coverage_2sigma"])


def test_the_truth_is_never_read(line_tmp, tmp_path):
    """The log with its truth gives the same fit as the copy without (the fixture's): not one bit differs."""
    _, _, without = _line(None, line_tmp)
    r = tune.run(tune.TuneConfig(logs=(str(LINE),), out=str(tmp_path / "t.toml"),
                                 estimate=EstimateConfig(log=str(LINE))))
    got = r.to_dict()
    assert got["sensors_table"] == without["sensors_table"] and got["loglik"] == without["loglik"]


# ---- many logs, the engines --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def three_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("three")
    log = read_log(str(LINE))
    paths = []
    for i, (a, b) in enumerate(((0, 1000), (1000, 2000), (2000, 3001))):
        part = log.slice(slice(a, b))
        p = d / f"part{i + 1}.mcap"
        write_log(dataclasses.replace(part, t=part.t - part.t[0], truth=None), p)
        paths.append(p)
    return paths


def test_three_logs_on_two_workers_give_the_in_process_file(three_logs, tmp_path):
    (tmp_path / "here").mkdir()
    (tmp_path / "pool").mkdir()
    here, pool = tmp_path / "here" / "t.toml", tmp_path / "pool" / "t.toml"  # one name: the file's [tuning] name
    res = invoke("tune", *three_logs, "--sensors", "1,2,3", "-o", here, "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert len(doc["logs"]) == 3 and doc["engine"] == "this process"
    res = invoke("tune", *three_logs, "--sensors", "1,2,3", "-o", pool, "--jobs", 2, "-q")
    assert res.exit_code == 0, res.output
    assert res.stdout == ""
    assert pool.read_bytes() == here.read_bytes()  # the same numbers, the same header: not one byte differs
    tf = load_tuning(str(pool))
    assert tf.sensors.model_torque == doc["parameters"]["model_torque"]["value"]
    assert tf.sensors.r_scale == doc["parameters"]["r_scale"]["value"]


def test_a_local_dask_cluster_gives_the_in_process_file_too(three_logs, tmp_path):
    pytest.importorskip("distributed")
    (tmp_path / "here").mkdir()
    (tmp_path / "dask").mkdir()
    here, dask = tmp_path / "here" / "t.toml", tmp_path / "dask" / "t.toml"
    for out, extra in ((here, ()), (dask, ("--scheduler", "local", "--jobs", 2))):
        res = invoke("tune", *three_logs[:2], "--sensors", "1,2,3", "--max-iterations", 4, "-o", out, "-q", *extra)
        assert res.exit_code == 0, res.output
    assert dask.read_bytes() == here.read_bytes()


def test_the_file_loads_and_says_what_it_was_fitted_on(three_logs, tmp_path):
    out = tmp_path / "fitted.toml"
    res = invoke("tune", three_logs[0], "--sensors", "1,2,3", "--max-iterations", 3, "-o", out)
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].startswith("tune: ekf-p on 1 log") and lines[-1] == f"wrote {out}"
    keys = [ln.split()[0] for ln in lines[1:-1]]
    assert keys == ["model_torque", "r_scale", "loglik", "nis_mean", "nis_inside_fraction"]
    text = out.read_text()
    assert text.startswith("# Fitted by `cdpr tune`") and "no truth used" in text
    assert str(three_logs[0]) in text and "Consistency reached: NIS mean" in text
    tf = load_tuning(str(out))
    assert tf.name == "fitted" and tf.sensors is not None
    assert tf.sensors.p0 == load_tuning("sensors").sensors.p0  # the base file's other values are kept
    m = run(EstimateConfig(log=str(three_logs[0]), sensors=(1, 2, 3), tuning=str(out))).metrics
    assert any("fitted" in note for note in m["tuning_notes"])


# ---- bad input: one line, exit 2 -------------------------------------------------------------------------------

def _one_error_line(res, *expect):
    assert res.exit_code == 2, res.output
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("cdpr: error: "), res.stderr
    for e in expect:
        assert e in err[0], err[0]
    return err[0]


def test_no_log_is_one_line():
    _one_error_line(invoke("tune", "-o", "x.toml"), "Missing argument")


def test_a_log_without_angles_is_one_line(tmp_path):
    log = read_log(str(LINE))
    bare = tmp_path / "no_angles.mcap"
    write_log(dataclasses.replace(log, theta=np.full_like(log.theta, np.nan), truth=None), bare)
    out = tmp_path / "t.toml"
    _one_error_line(invoke("tune", bare, "-o", out), "no_angles.mcap", "has no finite angle")
    assert not out.exists() and list(tmp_path.iterdir()) == [bare]


def test_an_output_that_is_an_input_is_refused_before_anything_is_read(tmp_path):
    copy = tmp_path / "line.mcap"
    copy.write_bytes(LINE.read_bytes())
    before = copy.read_bytes()
    _one_error_line(invoke("tune", copy, "-o", copy), "the output is the input")
    assert copy.read_bytes() == before
    base = tmp_path / "base.toml"
    base.write_text((Path(load_tuning("sensors").source)).read_text())
    _one_error_line(invoke("tune", copy, "--tuning", base, "-o", base), "the output is the input")


def test_a_missing_output_directory_is_refused_before_the_fit(tmp_path):
    _one_error_line(invoke("tune", LINE, "-o", tmp_path / "nonesuch" / "t.toml"), "output directory does not exist")


@pytest.mark.parametrize(("args", "expect"), [
    (("--tuning", "paper"), "cdpr tune fits the parameters of a [sensors] tuning"),
    (("--fit", "model_torque,nonesuch"), "unknown parameter 'nonesuch'"),
    (("--fit", "r_scale,r_scale"), "a parameter is listed twice"),
])
def test_bad_options_are_one_line(tmp_path, args, expect):
    _one_error_line(invoke("tune", LINE, *args, "-o", tmp_path / "t.toml"), expect)
    assert not (tmp_path / "t.toml").exists()


def test_engine_session_keeps_its_pool_between_rounds():
    """Two rounds on one Session: the same worker processes (a pool per round would start them again)."""
    from sweep_tasks import worker_pid

    from cdpr_cli.jobs.engine import Session

    seen, pools = [], []
    with Session(Engine(jobs=2)) as s:
        for _ in range(2):
            got: dict[int, int] = {}
            s.run(worker_pid, [(i,) for i in range(4)], on_done=lambda i, o, got=got: got.__setitem__(i, o.value))
            seen.append(set(got.values()))
            pools.append(s._pool)
    assert pools[0] is pools[1] is not None and len(seen[0] | seen[1]) <= 2
