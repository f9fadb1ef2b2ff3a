"""A calibrated run whose innovations the sensors do not explain says so: the log simulated with the robot
file's Coulomb friction (cdpr simulate's default), estimated without --friction-comp, is a confident wrong
answer (measured: position RMS 1.3–4.6 mm against 0.07 mm compensated, mean NIS ~1.3e3 for 3 angles)."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli


@pytest.fixture(scope="module")
def friction_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("nis") / "line.mcap"
    res = CliRunner().invoke(cli, ["simulate", "--trajectory", "line", "--duration", "1", "--seed", "1", "-q",
                                   "-o", str(path)])
    assert res.exit_code == 0, res.output
    return path


def _estimate(log, out, *options):
    res = CliRunner().invoke(cli, ["estimate", str(log), "--sensors", "1,2,3", "--no-figures", "-q",
                                   "-o", str(out), *options])
    assert res.exit_code == 0, res.output
    return res.stderr, json.loads((out / "metrics.json").read_text())


def test_uncompensated_friction_is_named(friction_log, tmp_path):
    err, m = _estimate(friction_log, tmp_path / "o")
    lines = [w for w in m["warnings"] if "mean NIS" in w]
    assert len(lines) == 1 and "--friction-comp coulomb" in lines[0], m["warnings"]
    assert m["nis"]["mean"] > 10 * m["nis"]["mean_band"][1]
    assert err.count("mean NIS") == 1 and err.count("\n") == 1, err  # one line on stderr, even with -q


def test_a_fitting_model_is_not_warned(friction_log, tmp_path):
    err, m = _estimate(friction_log, tmp_path / "o", "--friction-comp", "coulomb")
    assert not any("mean NIS" in w for w in m["warnings"]) and "mean NIS" not in err, m["warnings"]
    assert m["nis"]["mean"] < 10 * m["nis"]["mean_band"][1]


def test_an_uncalibrated_tuning_is_not_judged_by_its_nis(friction_log, tmp_path):
    """The paper's R is not the sensors': its NIS (~1e-4) means nothing and gives no warning either way."""
    _, m = _estimate(friction_log, tmp_path / "o", "--tuning", "paper")
    assert not any("mean NIS" in w for w in m["warnings"]), m["warnings"]
