"""`cdpr estimate LOG... --jobs N` and `--engine`: several logs in worker processes, one filter loop or the other."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.core.estimators import ekf_fast
from cdpr_cli.jobs.batch import output_dirs

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LINE = SAMPLES / "line_encoder.mcap"
ARGS = ["--filter", "ekf-uk", "--sensors", "1,2,3", "--no-figures"]


def invoke(*args):
    return CliRunner().invoke(cli, list(map(str, args)), catch_exceptions=False)


def _metrics(d: Path) -> dict:
    return json.loads((d / "metrics.json").read_text())


def _rms(m: dict) -> list[float]:
    return [m["position_error"]["rms"][a] for a in "xyz"] + [m["velocity_error"]["rms"][a] for a in "xyz"]


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "run"
    res = invoke("estimate", LINE, *ARGS, "-o", out)
    assert res.exit_code == 0, res.output
    return _metrics(out)


def test_two_logs_in_two_processes_give_the_single_run_numbers(tmp_path, single):
    copy = tmp_path / "copy.mcap"
    shutil.copyfile(LINE, copy)
    # a real process: the workers are spawned, their warnings and errors come back through the parent. The timeout
    # only guards against a hang: with an empty numba cache the batch first builds the kernels, which took over
    # 300 s at load 9 (a test of the machine, not of cdpr)
    res = subprocess.run([sys.executable, "-m", "cdpr_cli", "estimate", str(LINE), str(copy), *ARGS, "--jobs", "2",
                          "-o", str(tmp_path / "out")], capture_output=True, text=True, timeout=1800)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    for name in ("line_encoder", "copy"):
        m = _metrics(tmp_path / "out" / name)
        assert m["log"].endswith(f"{name}.mcap")
        np.testing.assert_allclose(_rms(m), _rms(single), rtol=0, atol=1e-12)
    assert sum(ln.startswith("position RMS") for ln in res.stdout.splitlines()) == 2


def test_a_failing_log_does_not_stop_the_others(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(LINE.read_bytes()[:5000])  # truncated
    res = CliRunner().invoke(cli, ["estimate", str(bad), str(LINE), *ARGS, "-o", str(tmp_path / "out")])
    assert res.exit_code == 2
    assert (tmp_path / "out" / "line_encoder" / "metrics.json").is_file()
    assert not (tmp_path / "out" / "bad").exists()
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("cdpr: error:")]
    assert len(errors) == 2 and str(bad) in errors[0]
    assert errors[1] == f"cdpr: error: 1 of 2 logs failed: {bad}"


def test_glob_patterns_and_mistakes(tmp_path):
    res = CliRunner().invoke(cli, ["estimate", str(tmp_path / "*.mcap"), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "no file matches this pattern" in res.stderr
    res = CliRunner().invoke(cli, ["estimate", str(LINE), str(LINE), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "is given twice" in res.stderr
    (tmp_path / "file").write_text("")
    res = CliRunner().invoke(cli, ["estimate", str(LINE), str(tmp_path / "x.mcap"), "-o", str(tmp_path / "file")])
    assert res.exit_code == 2 and "is a file" in res.stderr


def test_output_dirs_are_unique():
    assert output_dirs(["a/run.mcap"], "out") == ["out"]
    assert output_dirs(["a/run.mcap", "b/run.mcap", "c/run.csv"], "out") == ["out/run", "out/run-2", "out/run-3"]


@pytest.mark.skipif(not ekf_fast.available(), reason="numba not installed")
@pytest.mark.parametrize("flt", ["ekf-p", "ekf-ukp"])
def test_engines_agree_and_are_recorded(tmp_path, flt):
    runs = {}
    for engine in ("numpy", "compiled"):
        out = tmp_path / engine
        # the paper tuning: with two motors the sensors tuning's tight constraints leave the state weakly
        # determined along the free arc, where the engines' round-off grows to ~1e-5 m (test_smoother has
        # the constrained filter's agreement on a well-determined case)
        res = invoke("estimate", LINE, "--filter", flt, "--sensors", "1,3", "--no-figures", "--engine", engine,
                     "--tuning", "paper", "-q", "-o", out)
        assert res.exit_code == 0, res.output
        runs[engine] = _metrics(out)
        assert runs[engine]["timing"]["engine"] == engine
    # absolute: the states agree to ~1e-10 m (EKF-P's cond(M̄) ≈ 4.5e10 amplifies round-off the most)
    np.testing.assert_allclose(_rms(runs["compiled"]), _rms(runs["numpy"]), rtol=0, atol=1e-9)
    assert runs["compiled"]["nis_mean"] == pytest.approx(runs["numpy"]["nis_mean"], rel=1e-6)
