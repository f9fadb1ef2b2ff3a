"""`cdpr fk-band` end to end (CliRunner): band.json against its schema and the core, σ on stdout, flagged
samples as one warning, one-line errors, the figure, the robot-name check and the sample logs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.config import load_robot, robot_to_toml
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.ingest import write_log
from cdpr_cli.jobs.fk_band import FKBandConfig, run
from cdpr_cli.log import Log
from cdpr_cli.schemas_util import load_schema

SAMPLE_LOGS = Path(__file__).resolve().parents[1] / "sample_logs"
ENCODER_STEP = 2 * np.pi / 600  # the paper's 150 ppr encoder, 4x decoding


def _path(t: np.ndarray) -> np.ndarray:
    """A smooth 3-D Lissajous path over most of the paper robot's workspace (m)."""
    return np.column_stack([0.845 + 0.6 * np.sin(0.9 * t), 0.8875 + 0.62 * np.sin(0.7 * t + 1.0),
                            0.95 + 0.55 * np.sin(0.5 * t)])


def _log(robot, theta: np.ndarray, t: np.ndarray, **kw) -> Log:
    return Log(t=t, theta=theta, effort=np.zeros_like(theta), motor_names=robot.motor_names,
               robot_name=kw.pop("robot_name", robot.name), **kw)


@pytest.fixture(scope="module")
def paper():
    return load_robot()


@pytest.fixture(scope="module")
def logs(tmp_path_factory, paper):
    """Quantised (encoder) and exact IK logs of the same 12 s path, 1 kHz, in MCAP and CSV."""
    d = tmp_path_factory.mktemp("logs")
    t = np.arange(0, 12, 1e-3)
    theta = K.inverse_kinematics(paper, _path(t))[1]
    out = {"t": t, "theta": theta}
    write_log(_log(paper, ENCODER_STEP * np.round(theta / ENCODER_STEP), t), d / "encoder.mcap")
    write_log(_log(paper, theta, t), d / "exact.csv")
    write_log(_log(paper, 1.5 * theta, t), d / "scaled.mcap")  # a wrong angle scale
    return d, out


def _invoke(*args: str):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def _one_error(res) -> str:
    """The single ``cdpr: error:`` line of a failed run (stderr may also hold the progress label)."""
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("cdpr: error: ")]
    assert len(errors) == 1 and res.stderr.endswith(errors[0] + "\n"), res.stderr
    assert "Traceback" not in res.output and res.stdout == ""
    return errors[0]


def test_band_json_validates_and_matches_the_core(logs, paper, tmp_path):
    d, raw = logs
    out = tmp_path / "band.json"
    res = _invoke("fk-band", str(d / "encoder.mcap"), "-o", str(out))
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    jsonschema.Draft202012Validator(load_schema("band")).validate(doc)
    theta = ENCODER_STEP * np.round(raw["theta"] / ENCODER_STEP)
    sb = K.sigma_band(K.forward_kinematics_all(paper, paper.cable_lengths(theta)))
    assert [doc["sigma"][a] for a in "xyz"] == pytest.approx(sb.sigma.tolist(), rel=1e-12)
    assert doc["k"] == 2.0 and doc["schemes"] == ["FK1234", "FK123", "FK124", "FK134", "FK234"]
    assert doc["reference"] == "FK1234" and doc["n_samples"] == raw["t"].size == doc["n_used"]
    assert doc["n_flagged"] == 0 and doc["first_flagged_t"] is None and doc["robot"] == paper.name
    # stdout: σ per axis in mm, nothing else
    lines = res.stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == ["sigma_x", "sigma_y", "sigma_z"]
    for ln, s in zip(lines, sb.sigma, strict=True):
        assert ln.endswith(" mm") and float(ln.split()[1]) == pytest.approx(s * 1e3, abs=5e-5)
    # quantisation only: the spread is a fraction of one cable-length count (0.38 mm)
    q = paper.winch_radius[0] * ENCODER_STEP
    assert np.all(sb.sigma > 0.05 * q) and np.all(sb.sigma < q), sb.sigma / q


def test_exact_log_gives_zero_sigma_and_k_is_honoured(logs, tmp_path):
    d, _ = logs
    out = tmp_path / "b.json"
    res = _invoke("fk-band", str(d / "exact.csv"), "--k", "3", "-o", str(out), "--schemes", "FK1234,fk123, FK234")
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["k"] == 3.0 and doc["schemes"] == ["FK1234", "FK123", "FK234"]
    assert max(doc["sigma"].values()) < 1e-12


def test_wrongly_scaled_angles_flag_samples_with_one_warning_not_a_crash(logs, tmp_path):
    d, raw = logs
    out = tmp_path / "band.json"
    res = _invoke("fk-band", str(d / "scaled.mcap"), "-o", str(out))
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert 0 < doc["n_flagged"] < doc["n_samples"]
    assert doc["n_used"] == doc["n_samples"] - doc["n_flagged"]
    assert all(0 < c <= doc["n_flagged"] for c in doc["flagged"].values())
    warnings_ = [ln for ln in res.stderr.splitlines() if ln.startswith("cdpr: warning:")]
    assert len(warnings_) == 1, res.stderr
    assert f"{doc['n_flagged']} of {doc['n_samples']} samples flagged" in warnings_[0]
    assert f"t={doc['first_flagged_t']:.6g} s" in warnings_[0]
    assert "Traceback" not in res.output


def test_missing_angles_are_flagged_as_missing(paper, tmp_path):
    t = np.arange(0, 1, 1e-3)
    theta = K.inverse_kinematics(paper, _path(t))[1]
    theta[100:110, 2] = np.nan
    write_log(_log(paper, theta, t), tmp_path / "gap.csv")
    res = _invoke("fk-band", str(tmp_path / "gap.csv"), "-o", str(tmp_path / "b.json"))
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "b.json").read_text())
    assert doc["n_flagged"] == 10 and doc["first_flagged_t"] == pytest.approx(0.1)
    assert doc["flagged"] == {"FK1234": 10, "FK123": 10, "FK124": 0, "FK134": 10, "FK234": 10}
    assert "missing angle" in res.stderr


def test_all_samples_infeasible_is_a_one_line_error(paper, tmp_path):
    t = np.arange(0, 0.1, 1e-3)
    theta = np.full((t.size, 4), -30.0)  # 1.08 m less cable on every winch: the spheres never meet
    write_log(_log(paper, theta, t), tmp_path / "hopeless.mcap")
    res = _invoke("fk-band", str(tmp_path / "hopeless.mcap"), "-o", str(tmp_path / "b.json"))
    assert "every one of the 100 samples is flagged" in _one_error(res)
    assert not (tmp_path / "b.json").exists()


@pytest.mark.parametrize("content", [b"not a log at all\n", b"\x89MCAP0\r\n truncated"])
def test_bad_log_is_exit_2_with_one_line(tmp_path, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    res = _invoke("fk-band", str(bad), "-o", str(tmp_path / "b.json"))
    assert res.stderr.startswith("cdpr: error: ") and str(bad) in _one_error(res)
    assert not (tmp_path / "b.json").exists()


def test_missing_log_and_wrong_motor_count_and_bad_options(paper, tmp_path):
    res = _invoke("fk-band", str(tmp_path / "nope.mcap"), "-o", str(tmp_path / "b.json"))
    assert "no such file" in _one_error(res)
    t = np.arange(0, 0.01, 1e-3)
    three = Log(t=t, theta=np.zeros((t.size, 3)), effort=np.zeros((t.size, 3)))
    write_log(three, tmp_path / "three.csv")
    res = _invoke("fk-band", str(tmp_path / "three.csv"), "-o", str(tmp_path / "b.json"))
    assert "3 motors" in _one_error(res)
    for opts, word in ((["--k", "0"], "--k"), (["--schemes", "FK12"], "--schemes"),
                       (["--schemes", "FK123"], "at least two")):
        res = _invoke("fk-band", str(tmp_path / "three.csv"), "-o", str(tmp_path / "b.json"), *opts)
        assert word in _one_error(res)
    res = _invoke("fk-band", str(tmp_path / "three.csv"), "-o", str(tmp_path / "no" / "b.json"))
    assert "does not exist" in _one_error(res)
    assert not (tmp_path / "b.json").exists()


def test_robot_file_name_mismatch_warns_and_columns_follow_motor_names(paper, tmp_path):
    t = np.arange(0, 2, 1e-3)
    theta = K.inverse_kinematics(paper, _path(t))[1]
    theta = ENCODER_STEP * np.round(theta / ENCODER_STEP)
    write_log(_log(paper, theta, t), tmp_path / "a.mcap")
    perm = [2, 0, 3, 1]
    write_log(Log(t=t, theta=theta[:, perm], effort=np.zeros_like(theta), robot_name=paper.name,
                  motor_names=tuple(paper.motor_names[i] for i in perm)), tmp_path / "perm.mcap")
    robot_file = tmp_path / "renamed.toml"
    robot_file.write_text(robot_to_toml(paper).replace(f'name = "{paper.name}"', 'name = "my-cspr"', 1))
    sig = {}
    for name, extra in (("a", []), ("perm", []), ("a", ["--robot", str(robot_file)])):
        out = tmp_path / f"{name}{len(extra)}.json"
        res = _invoke("fk-band", str(tmp_path / f"{name}.mcap"), "-o", str(out), *extra)
        assert res.exit_code == 0, res.output
        doc = json.loads(out.read_text())
        sig[(name, len(extra))] = doc["sigma"]
        if extra:
            assert doc["robot"] == "my-cspr" and doc["robot_file"] == str(robot_file)
            assert "recorded for robot 'paper-cspr'" in res.stderr and "'my-cspr'" in res.stderr
        elif name == "perm":  # matched by name, said once
            assert res.stderr.count("warning") == 1 and "matched by name: cable 1 = motor1 (log motor 2)" in res.stderr
        else:
            assert "warning" not in res.stderr
    assert sig[("perm", 0)] == sig[("a", 0)] == sig[("a", 2)]


def test_plot_and_quiet(logs, tmp_path):
    d, _ = logs
    res = _invoke("fk-band", str(d / "scaled.mcap"), "-o", str(tmp_path / "b.json"),
                  "--plot", str(tmp_path / "figs"), "--quiet")
    assert res.exit_code == 0
    assert res.stdout == "" and res.stderr == ""  # --quiet: no summary, no progress, no warnings
    png = (tmp_path / "figs" / "fk_band.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000
    width, height = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
    assert width > 1000 and height > 700


def test_job_api_returns_the_band_and_writes_nothing_without_outputs(logs):
    d, raw = logs
    r = run(FKBandConfig(log=str(d / "exact.csv")))
    assert r.written == () and r.fk.names[0] == "FK1234"
    np.testing.assert_allclose(r.fk["FK1234"].p, _path(raw["t"]), rtol=0, atol=1e-9)
    assert set(r.sigma_mm) == {"x", "y", "z"}


def test_sample_calibration_log_has_a_millimetre_band(tmp_path):
    """sample_logs/calibration.mcap: ~1 mm calibration error (paper: σ = 0.95, 0.95, 1.5 mm)."""
    log = SAMPLE_LOGS / "calibration.mcap"
    if not log.exists():
        pytest.skip("sample_logs/calibration.mcap not generated yet")
    robot = SAMPLE_LOGS / "robot.toml"
    args = ["fk-band", str(log), "-o", str(tmp_path / "band.json")]
    if robot.exists():
        args += ["--robot", str(robot)]
    res = _invoke(*args)
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "band.json").read_text())
    sigma = doc["sigma"]
    for a in "xyz":  # measured 0.98, 0.94, 1.68 mm when the file was generated
        assert 5e-4 < sigma[a] < 2.5e-3, sigma
    assert sigma["z"] > max(sigma["x"], sigma["y"])  # z is the worst-conditioned axis, as in the paper
    assert doc["n_flagged"] == 0 and "warning" not in res.stderr


def test_robot_file_angle_sign_and_offset_are_undone_before_fk(paper, tmp_path):
    """Logged angle = sign·θ + offset (the robot file's convention): FK must see θ again."""
    t = np.arange(0, 1, 1e-3)
    p = _path(t)
    theta = K.inverse_kinematics(paper, p)[1]
    sign, offset = np.array([1.0, -1.0, 1.0, -1.0]), np.array([0.0, 0.3, -2.0, 5.0])
    write_log(_log(paper, sign * theta + offset, t), tmp_path / "signed.csv")
    robot_file = tmp_path / "signed.toml"
    robot_file.write_text(robot_to_toml(replace(paper, angle_sign=sign, angle_offset=offset)))
    r = run(FKBandConfig(log=str(tmp_path / "signed.csv"), robot=str(robot_file)))
    for s in r.fk:
        np.testing.assert_allclose(s.p, p, rtol=0, atol=1e-9, err_msg=s.name)


def test_sample_encoder_log_without_calibration_error_is_at_the_quantisation_level(paper, tmp_path):
    """sample_logs/line_encoder.mcap: exact geometry, 150 ppr encoders: only quantisation spreads the schemes."""
    log = SAMPLE_LOGS / "line_encoder.mcap"
    if not log.exists():
        pytest.skip("sample_logs/line_encoder.mcap not generated yet")
    res = _invoke("fk-band", str(log), "-o", str(tmp_path / "band.json"))
    assert res.exit_code == 0, res.output
    sigma = np.array([json.loads((tmp_path / "band.json").read_text())["sigma"][a] for a in "xyz"])
    q = paper.winch_radius[0] * ENCODER_STEP  # one count of cable length, 0.38 mm
    assert np.all(sigma > 0.05 * q) and np.all(sigma < q), sigma / q  # measured 0.21, 0.20, 0.47 q
