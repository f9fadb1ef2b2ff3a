"""`cdpr estimate` end to end: outputs, their formats, the summary, and one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from cdpr_cli.cli import cli
from cdpr_cli.ingest.csv_text import exact_float_kw
from cdpr_cli.schemas_util import load_schema

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LINE = str(SAMPLES / "line_encoder.mcap")


def invoke(*args):
    return CliRunner().invoke(cli, list(map(str, args)), catch_exceptions=False)


@pytest.fixture(scope="module")
def line_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("est") / "run"
    res = invoke("estimate", LINE, "--filter", "ekf-uk", "--sensors", "1,2,3", "-o", out)
    assert res.exit_code == 0, res.output
    return out, res


def test_outputs_and_formats(line_run):
    out, res = line_run
    m = json.loads((out / "metrics.json").read_text())
    jsonschema.validate(m, load_schema("metrics"))
    assert m["filter"] == "ekf-uk" and m["sensors"] == [1, 2, 3] and m["reference"] == "truth"
    table = pd.read_csv(out / "estimate.csv", comment="#", **exact_float_kw())
    assert len(table) == m["n_samples"] == 3001
    for col in ("t", "x", "vz", "theta_4", "omega_1", "tension_3", "sigma_x", "sigma_omega_4", "nis", "ref_x",
                "fk_vz"):
        assert col in table.columns
    # metrics are the table's numbers
    e = table[["x", "y", "z"]].to_numpy() - table[["ref_x", "ref_y", "ref_z"]].to_numpy()
    np.testing.assert_allclose(np.sqrt((e**2).mean(axis=0)), [m["position_error"]["rms"][a] for a in "xyz"],
                               rtol=1e-12)
    assert (table[[f"tension_{i}" for i in range(1, 5)]] > 0).all().all()
    from mcap_ros2.decoder import DecoderFactory

    with open(out / "estimate.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        msgs = list(reader.iter_decoded_messages(topics=["/cdpr/estimate"], log_time_order=False))
    assert len(msgs) == 3001
    schema, channel, message, body = msgs[10]
    assert channel.topic == "/cdpr/estimate" and schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
    assert list(body.p) == table.loc[10, ["x", "y", "z"]].tolist()
    assert message.log_time == round(table.loc[10, "t"] * 1e9)
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert {"positions.png", "velocities.png", "errors.png", "motors.png"} <= set(figs)
    assert "position RMS [m]" in res.output and "EKF-UK {1,2,3}" in res.output


def test_quiet_prints_nothing_and_no_figures(tmp_path):
    out = tmp_path / "q"
    res = CliRunner().invoke(cli, ["estimate", LINE, "--sensors", "1,3", "-o", str(out), "--quiet", "--no-figures"])
    assert res.exit_code == 0
    assert res.stdout == ""
    assert not (out / "figures").exists() and (out / "metrics.json").exists()


def test_band_inside_fraction(tmp_path):
    band = tmp_path / "band.json"
    assert invoke("fk-band", LINE, "-o", band, "--quiet").exit_code == 0
    out = tmp_path / "b"
    assert invoke("estimate", LINE, "--sensors", "1,2,3", "--band", band, "-o", out, "--no-figures").exit_code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["band"]["inside_fraction"]) == {"x", "y", "z"}
    assert all(0.3 < v <= 1.0 for v in m["band"]["inside_fraction"].values())


def test_one_sensor_warns_unobservable(tmp_path):
    res = CliRunner().invoke(cli, ["estimate", LINE, "--sensors", "2", "-o", str(tmp_path / "o"), "--quiet",
                                   "--no-figures"])
    assert res.exit_code == 0
    assert "cdpr: warning:" in res.stderr and "unobservable" in res.stderr


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--sensors", "1,7"], "motor 7 does not exist"),
        (["--sensors", "a,b"], "expected motor numbers"),
        (["--tuning", "nonesuch"], "unknown tuning preset 'nonesuch'"),
        (["--mass-scale", "-1"], "--mass-scale"),
        (["--filter", "ekf-uk", "--chi", "3000", "--phi", "3000"], "chi=3000"),
        (["--band", "missing.json"], "missing.json"),
    ],
)
def test_bad_options_one_line_exit_2(tmp_path, args, expect):
    out = tmp_path / "o"
    res = CliRunner().invoke(cli, ["estimate", LINE, "-o", str(out), *args])
    assert res.exit_code == 2
    assert expect in res.stderr
    assert "Traceback" not in res.output
    assert not out.exists()


def test_paper_baumgarte_refused_at_500_hz(tmp_path):
    """ERRATA: χ = φ = 1e3 is unstable at the experiments' Δt = 2 ms; the message names the limit."""
    res = CliRunner().invoke(cli, ["estimate", str(SAMPLES / "circle_resolver.mcap"), "--filter", "ekf-uk",
                                   "--sensors", "1,3", "--tuning", "paper", "-o", str(tmp_path / "o")])
    assert res.exit_code == 2
    lines = [x for x in res.stderr.splitlines() if x.startswith("cdpr: error:")]
    assert len(lines) == 1 and "dt=2 ms" in lines[0] and "stable only for dt < 2 ms" in lines[0]


def test_bad_log_and_robot_mismatch(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    res = CliRunner().invoke(cli, ["estimate", str(bad), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and str(bad) in res.stderr
    three = tmp_path / "three.toml"
    text = (SAMPLES / "robot.toml").read_text()
    three.write_text(text[: text.rindex("[[cable]]")])
    res = CliRunner().invoke(cli, ["estimate", LINE, "--robot", str(three), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "4 motors but robot" in res.stderr


def test_currents_need_a_torque_constant(tmp_path):
    robot = tmp_path / "nokt.toml"
    robot.write_text("\n".join(x for x in (SAMPLES / "robot.toml").read_text().splitlines()
                               if not x.startswith("torque_constant")))
    res = CliRunner().invoke(cli, ["estimate", LINE, "--robot", str(robot), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "torque_constant" in res.stderr


def test_inputs_untouched(tmp_path, line_run):
    before = Path(LINE).read_bytes()
    invoke("estimate", LINE, "--sensors", "1,3", "-o", tmp_path / "o", "--quiet", "--no-figures")
    assert Path(LINE).read_bytes() == before


def test_output_directory_parents_are_created_and_removed_on_failure(tmp_path):
    # the README's quick start writes -o out/line on a fresh checkout, where out/ does not exist
    out = tmp_path / "new" / "deeper" / "run"
    res = invoke("estimate", LINE, "--sensors", "1,2,3", "--no-figures", "-q", "-o", out)
    assert res.exit_code == 0, res.output
    assert (out / "metrics.json").is_file()
    # a run that fails while writing leaves none of the parents it made
    from cdpr_cli.atomic import atomic_dir

    target = tmp_path / "a" / "b" / "run"
    with pytest.raises(RuntimeError), atomic_dir(target) as tmp:
        (tmp / "partial.csv").write_text("x")
        raise RuntimeError("disk full")
    assert not (tmp_path / "a").exists()
    (tmp_path / "f").write_text("")
    res = CliRunner().invoke(cli, ["estimate", LINE, "-q", "-o", str(tmp_path / "f" / "run")])
    assert res.exit_code == 2 and "is not a directory" in res.stderr


@pytest.mark.parametrize("fmt", ["mcap", "csv", "ros2"])
def test_a_log_too_short_to_check_is_refused_naming_the_file_and_the_count(tmp_path, fmt):
    """Fewer samples than the wiring checks can judge (a 2-sample log estimated "fine", issue 13) is one line,
    exit 2, on every format; the shortest log accepted is exactly MIN_SAMPLES long."""
    from ros2_bags import T0_NS, write_bag_dir

    from cdpr_cli.core.checks.wiring import MIN_SAMPLES
    from cdpr_cli.ingest import read_log, write_log
    from cdpr_cli.log import Log

    src = read_log(LINE)
    for n, ok in ((2, False), (MIN_SAMPLES - 1, False), (MIN_SAMPLES, True)):
        cut = Log(t=src.t[:n], theta=src.theta[:n], effort=src.effort[:n], effort_kind=src.effort_kind,
                  motor_names=src.motor_names, robot_name=src.robot_name)
        extra = []
        if fmt == "ros2":  # JointState.effort carries the currents
            path = write_bag_dir(tmp_path / f"bag{n}", [T0_NS + int(round(x * 1e9)) for x in cut.t],
                                 list(cut.motor_names), cut.theta, cut.effort)
            extra = ["--effort", src.effort_kind]
        else:
            path = tmp_path / f"short{n}.{fmt}"
            write_log(cut, path)
        res = CliRunner().invoke(cli, ["estimate", str(path), *extra, "--no-figures", "-q", "-o",
                                       str(tmp_path / f"o{n}")])
        if ok:
            assert res.exit_code == 0, res.output
            continue
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1, res.output
        assert lines[0].startswith(f"cdpr: error: {path}: log has {n} sample(s); an estimate needs at least "
                                   f"{MIN_SAMPLES}"), lines
        assert not (tmp_path / f"o{n}").exists()
