"""`cdpr tune` on a rigid-platform robot file, against the truth: a short planar log simulated with the robot's torque
constant, filtered with a robot file that states it 10 % low (a torque mismatch the model does not have), from a
model_torque 10× too small and 10× too large; the fitted file, given to `cdpr estimate`, must make the estimate's σ
match its errors (2σ coverage and NEES against the truth the fit never sees)."""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path

import pytest
from click.testing import CliRunner
from rigid_logs import planar_line

from cdpr_cli.cli import cli
from cdpr_cli.config import TUNINGS_DIR, load_tuning

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
PLANAR = ROBOTS / "planar4.toml"
FITTED = 0.05  # N m: about where ℓ peaks on this log (0.03 and 0.1 both lower it)


def invoke(*args):
    return CliRunner().invoke(cli, list(map(str, args)), catch_exceptions=False)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """(log, robot file stating k_t 10 % low, base tuning of a given model_torque): 150 samples of the line."""
    tmp = tmp_path_factory.mktemp("rigid-tune")
    log = planar_line(tmp, slice(100, 250))
    text = PLANAR.read_text()
    assert text.count("torque_constant = 0.3\n") == 4
    robot = tmp / "planar4_low_kt.toml"
    robot.write_text(text.replace("torque_constant = 0.3\n", "torque_constant = 0.27\n"))
    preset = (TUNINGS_DIR / "sensors.toml").read_text()
    assert preset.count("model_torque = 0.01\n") == 1

    @cache
    def base(model_torque: float) -> Path:
        p = tmp / f"base_{model_torque:g}.toml"
        p.write_text(preset.replace("model_torque = 0.01\n", f"model_torque = {model_torque!r}\n"))
        return p

    @cache
    def fitted(start: float) -> tuple[float, dict, str]:
        out = tmp / f"fitted_{start:g}.toml"
        res = invoke("tune", log, "--robot", robot, "--tuning", base(start), "--fit", "model_torque", "--json",
                     "-o", out)
        assert res.exit_code == 0, res.output
        return load_tuning(str(out)).sensors.model_torque, json.loads(res.output.splitlines()[-1]), str(out)

    return log, robot, base, fitted


def _estimate(log: Path, robot: Path, tuning, out: Path) -> dict:
    res = invoke("estimate", log, "--robot", robot, "--tuning", tuning, "--no-figures", "-q", "-o", out)
    assert res.exit_code == 0, res.output
    return json.loads((out / "metrics.json").read_text())["consistency"]


def _coverage(c: dict, block: str) -> list[float]:
    return [v for v in c[block]["coverage_2sigma"].values() if v is not None]


def _pooled(c: dict, block: str) -> float:
    """The block's 2σ coverage over all its axes (each axis's over the same samples)."""
    v = _coverage(c, block)
    return sum(v) / len(v)


@pytest.mark.parametrize("start", [0.1 * FITTED, 10 * FITTED])
def test_the_fitted_model_torque_makes_the_rigid_estimate_consistent(case, start, tmp_path):
    """From either side the fit moves model_torque towards ℓ's peak, and `cdpr estimate --tuning` of the written
    file covers the truth: position and velocity inside their 2σ 70–99.9 % of the time (over their axes: one scalar
    σ on every motor cannot shape them per axis, vx's σ is twice its errors), the blocks' NEES within a factor 2 of
    their dof; the start from below is over-confident there (position y in 2σ < 70 %)."""
    log, robot, _, fitted = case
    value, doc, out = fitted(start)
    assert 0.5 * FITTED < value < 2 * FITTED and (value > start if start < FITTED else value < start)
    assert doc["converged"] and doc["parameters"]["model_torque"]["log_se"] < math.log(2.0)  # few fresh readings
    after = _estimate(log, robot, out, tmp_path / "after")
    for block in ("position", "velocity"):
        assert 0.7 <= _pooled(after, block) <= 0.999, (block, after[block])
        nees = after[block]["nees"]
        assert 0.5 * nees["dof"] < nees["mean"] < 2 * nees["dof"], (block, nees)
    if start < FITTED:
        before = _estimate(log, robot, case[2](start), tmp_path / "before")
        assert min(_coverage(before, "position")) < 0.7 and before["position"]["nees"]["mean"] > 10


def test_both_starts_reach_the_same_maximum(case):
    (a, da, _), (b, db, _) = case[3](0.1 * FITTED), case[3](10 * FITTED)
    se = da["parameters"]["model_torque"]["log_se"]
    assert abs(math.log(a / b)) < 0.1 * se, (a, b, se)
    assert abs(da["loglik"] - db["loglik"]) < 1e-3


@pytest.mark.parametrize("name", ["model_force"])
def test_a_parameter_the_rigid_filter_does_not_read_is_refused_in_one_line(case, name, tmp_path):
    log, robot, _, _ = case
    res = CliRunner().invoke(cli, ["tune", str(log), "--robot", str(robot), "--fit", f"model_torque,{name}",
                                   "-o", str(tmp_path / "t.toml")])
    assert res.exit_code != 0 and res.output.count("\n") == 1, res.output
    assert f"--fit: {name} is not used by the rigid-platform filter" in res.output
    assert not (tmp_path / "t.toml").exists()


def test_the_fit_filters_with_the_algorithm_asked(case, tmp_path, monkeypatch):
    """--filter ukf-uk on a rigid robot file: every trial runs the registry's rigid UKF, as `cdpr estimate` would."""
    from cdpr_cli.core.estimators import registry

    log, robot, base, _ = case
    ran: list[str] = []
    for cls in registry.RIGID.values():
        real = cls.run
        monkeypatch.setattr(cls, "run",
                            lambda self, *a, _real=real, **k: ran.append(self.algorithm) or _real(self, *a, **k))
    res = invoke("tune", log, "--robot", robot, "--tuning", base(0.05), "--fit", "model_torque", "--filter", "ukf-uk",
                 "--max-iterations", "1", "-o", tmp_path / "t.toml")
    assert res.exit_code == 0, res.output
    assert ran and set(ran) == {"ukf"}, ran


def test_the_compiled_rigid_filter_is_built_once_before_the_trials(case, tmp_path, monkeypatch):
    """--engine compiled on a machine without the rigid kernels: tune says so and builds them before the trials (which
    may run in other processes), once; not when they are built."""
    from cdpr_cli.core.estimators import rigid_fast

    pytest.importorskip("numba")
    log, robot, base, _ = case
    built: list[int] = []
    monkeypatch.setattr(rigid_fast, "build", lambda: built.append(1))
    for missing in (True, False):
        monkeypatch.setattr(rigid_fast, "built", lambda missing=missing: not missing)
        res = CliRunner().invoke(cli, ["tune", str(log), "--robot", str(robot), "--tuning", str(base(0.05)), "--fit",
                                       "model_torque", "--engine", "compiled", "--max-iterations", "1", "-o",
                                       str(tmp_path / f"t{missing}.toml")])
        assert res.exit_code == 0, res.output
        assert res.stderr.count("building the compiled rigid filter") == int(missing), res.stderr
    assert built == [1]
