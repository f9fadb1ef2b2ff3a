"""A log with only some true_* columns: each field present is measured, the others are listed once (issue 15)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.errors import InputError
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.ingest.options import ReadOptions
from cdpr_cli.jobs.estimate import EstimateConfig, run
from cdpr_cli.log import Log, Truth

LINE = Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.csv"


# a fixed tuning: the default sensors tuning reads the sample's sensor description, which a CSV rewritten
# here does not carry (it would infer the same step but the effort noise from the data: another tuning)
TUNING = "paper"


def with_truth(log: Log, **fields) -> Log:
    return Log(t=log.t, theta=log.theta, effort=log.effort, effort_kind=log.effort_kind, t0_ns=log.t0_ns,
               truth=Truth(**fields), motor_names=log.motor_names, robot_name=log.robot_name)


@pytest.fixture(scope="module")
def full():
    log = read_log(LINE)
    return log, run(EstimateConfig(log=str(LINE), filter="ekf-uk", sensors=(1, 2, 3), tuning=TUNING)).metrics


def test_no_tensions_is_measured_as_far_as_it_goes(full, tmp_path):
    log, m_full = full
    tr = log.truth
    path = tmp_path / "no_tension.csv"
    write_log(with_truth(log, p=tr.p, v=tr.v, theta=tr.theta, omega=tr.omega), path)
    header = next(ln for ln in path.read_text().splitlines() if not ln.startswith("#"))
    assert "true_x" in header and "true_omega_4" in header and "true_tension" not in header
    back = read_log(path)
    assert back.truth.missing == ("tension",)
    np.testing.assert_array_equal(back.truth.p, tr.p)
    m = run(EstimateConfig(log=str(path), filter="ekf-uk", sensors=(1, 2, 3), tuning=TUNING)).metrics
    assert m["reference"] == "truth" and m["truth_missing"] == ["true_tension_i"]
    assert "tension_error" not in m
    for key in ("position_error", "velocity_error", "fk_position_error", "fk_velocity_error", "motor_error"):
        assert m[key] == m_full[key], key
    assert m_full["truth_missing"] == []


def test_velocities_only_measure_the_velocity(full, tmp_path):
    log, m_full = full
    path = tmp_path / "v_only.csv"
    write_log(with_truth(log, v=log.truth.v), path)
    res = CliRunner().invoke(cli, ["estimate", str(path), "--filter", "ekf-uk", "--sensors", "1,2,3", "--tuning",
                                   TUNING, "-o",
                                   str(tmp_path / "out"), "--no-figures"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["reference"] == "fk1234" and m["velocity_reference"] == "truth"
    assert m["velocity_error"] == m_full["velocity_error"] and m["fk_velocity_error"] == m_full["fk_velocity_error"]
    assert "fk_position_error" not in m and "motor_error" not in m
    assert m["truth_missing"] == ["true_x/y/z", "true_theta_i", "true_omega_i", "true_tension_i"]
    assert res.stdout.count("truth in the log lacks true_x/y/z, true_theta_i, true_omega_i, true_tension_i") == 1


def test_mapped_csv_with_partial_truth(full, tmp_path):
    log, _ = full
    path = tmp_path / "plc.csv"
    with open(path, "w") as fh:
        fh.write("time;" + ";".join(f"enc{i}" for i in range(1, 5)) + ";" + ";".join(f"i{i}" for i in range(1, 5))
                 + ";X;Y;Z\n")
        for k in range(0, log.n_samples, 50):
            row = [log.t[k], *log.theta[k], *log.effort[k], *log.truth.p[k]]
            fh.write(";".join(repr(float(v)) for v in row) + "\n")
    cols = (("t", "time"), *((f"theta_{i}", f"enc{i}") for i in range(1, 5)),
            *((f"current_{i}", f"i{i}") for i in range(1, 5)), ("true_x", "X"), ("true_y", "Y"), ("true_z", "Z"))
    got = read_log(path, options=ReadOptions(columns=cols))
    assert got.truth.present == ("p",)
    np.testing.assert_array_equal(got.truth.p, log.truth.p[::50])


def test_mcap_refuses_a_partial_truth(full, tmp_path):
    log, _ = full
    with pytest.raises(InputError, match="truth has no v, theta, omega, tension: the MCAP layout carries complete"):
        write_log(with_truth(log, p=log.truth.p), tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()
    with pytest.raises(ValueError, match="at least one field"):
        Truth()
