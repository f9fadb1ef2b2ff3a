"""The bad-input corpus (tests/bad_inputs/, made by its generate.py): one promise per case.

Every case runs a real command line on a corpus file and checks what issue 7 promises: an error is
exactly one ``cdpr: error: FILE: WHERE: WHAT (hint: ...)`` line on stderr with exit code 2 (a warning
case: one ``cdpr: warning:`` line and exit code 0, the result written), never a traceback, the corpus
byte for byte and mtime unchanged, and no output directory or partial/temporary file left behind.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from approx import assert_same_mcap_content, assert_same_table_text
from click.testing import CliRunner

from cdpr_cli.cli import cli

ROOT = Path(__file__).resolve().parents[1]
CORPUS = Path(__file__).resolve().parent / "bad_inputs"
ERROR, WARNING = "cdpr: error: ", "cdpr: warning: "


@dataclass(frozen=True)
class Case:
    """``args``: the command line ({c} = the corpus directory, {out} = an output path that must not appear);
    ``code``: the exit code; ``expect``: substrings of the error line (code 2) or of the warning (code 0),
    a string starting with ``re:`` is a regular expression."""

    args: str
    code: int
    expect: tuple[str, ...]


E = 2  # every error


MANIFEST: dict[str, Case] = {
    # --- files that are not readable logs
    "empty file": Case("estimate {c}/empty.mcap -o {out}", E, ("empty.mcap: file is empty",)),
    "empty CSV": Case("fk-band {c}/empty.csv -o {out}.json -q", E, ("empty.csv: file is empty",)),
    "truncated MCAP": Case("estimate {c}/truncated.mcap -o {out}", E,
                           ("truncated.mcap: truncated MCAP file: no footer at the end", "hint: the recording was")),
    "flipped payload byte": Case("estimate {c}/crc_flip.mcap -o {out}", E,
                                 ("crc_flip.mcap: chunk 1 (log_time", "chunk CRC mismatch: the file is corrupt")),
    "MCAP without the motor channel": Case("estimate {c}/no_motor_channel.mcap -o {out}", E, (
        "no_motor_channel.mcap: no /cdpr/motors channel: not a cdpr log", "hint: a cdpr MCAP log has /cdpr/motors")),
    "JSON message failing its schema": Case("estimate {c}/schema_message.mcap -o {out}", E, (
        "schema_message.mcap: /cdpr/motors message 120 (log_time 119000000): theta[2] = \"0.5\" is not a number",)),
    "first JSON message failing its schema": Case("fk-band {c}/schema_first.mcap -o {out}.json -q", E, (
        "schema_first.mcap: /cdpr/motors message 1 (log_time 0): 'timestamp' is missing",)),
    # --- CSV content
    "CSV missing column": Case("estimate {c}/missing_column.csv -o {out}", E,
                               ("missing_column.csv: line 7 (header): missing column 'current_3'",)),
    "CSV non-numeric cell": Case("estimate {c}/non_numeric.csv -o {out}", E,
                                 ("non_numeric.csv: line 48, column theta_2: '12.5x' is not a number",)),
    "CSV inf": Case("estimate {c}/inf.csv -o {out}", E,
                    ("inf.csv: line 78, column current_1: current_1 is infinite", "hint: only theta cells")),
    "CSV in UTF-16": Case("estimate {c}/utf16.csv -o {out}", E, (
        "utf16.csv: the file is UTF-16 or UTF-32 text", "hint: save it as UTF-8")),
    "CSV with ';' delimiters": Case("estimate {c}/semicolon.csv -o {out}", E, (
        "semicolon.csv: line 1 (header): the header is ';'-separated", "hint: read it with a column mapping")),
    "CSV header with a trailing comma": Case("fk-band {c}/trailing_comma.csv -o {out}.json -q", E, (
        "trailing_comma.csv: line 7 (header): column 10 has no name (a trailing ',' at the end of the header?)",)),
    "all-NaN motor": Case("estimate {c}/nan_motor.csv -o {out}", E,
                          ("nan_motor.csv: motor 2 (motor2) has no finite angle", "hint: drop it from --sensors")),
    "all-NaN motor, fk-band": Case("fk-band {c}/nan_motor.csv -o {out}.json -q", E, (
        "nan_motor.csv: motor 2 (motor2) has no finite angle; the forward kinematics schemes need every motor",)),
    "non-monotonic time (sorted)": Case("estimate {c}/non_monotonic.csv -o {out} -q --no-figures", 0, (
        "non_monotonic.csv: 1 time step(s) go backwards, first at sample 102", "samples sorted by time")),
    "non-monotonic time, --strict": Case("estimate {c}/non_monotonic.csv --strict -o {out}", E, (
        "non_monotonic.csv: sample 102: sample time goes backwards (0.1 s after 0.101 s)", "hint: without --strict")),
    "non-monotonic time, --strict, fk-band": Case("fk-band {c}/non_monotonic.csv --strict -o {out}.json -q", E, (
        "non_monotonic.csv: sample 102: sample time goes backwards",)),
    # --- the log against the robot
    "wrong motor count": Case("estimate {c}/three_motors.csv -o {out}", E, (
        "three_motors.csv: log has 3 motors but robot 'paper-cspr' has 4 cables", "hint: pass the robot file")),
    "wrong motor count, fk-band": Case("fk-band {c}/three_motors.csv -o {out}.json -q", E, (
        "three_motors.csv: log has 3 motors but robot 'paper-cspr' has 4 cables",)),
    "degrees passed as radians": Case("estimate {c}/degrees.csv -o {out}", E, (
        "degrees.csv: sample 4 (t=0.003 s): cable 2 (motor2) moves at 21.6 m/s",
        "hint: the angles look like degrees: read them with --angle-unit deg")),
    "degrees passed as radians, fk-band": Case("fk-band {c}/degrees.csv -o {out}.json -q", E, (
        "degrees.csv: sample 4 (t=0.003 s)", "--angle-unit deg")),
    "collinear exit points": Case("estimate {c}/valid.mcap --robot {c}/collinear_robot.toml -o {out}", E, (
        "collinear_robot.toml: cable[*].exit_point: exit points are collinear", "hint: at least three exit points")),
    "collinear exit points, fk-band": Case("fk-band {c}/valid.csv --robot {c}/collinear_robot.toml -o {out}.json", E,
                                           ("collinear_robot.toml: cable[*].exit_point: exit points are collinear",)),
    "nan in the robot file": Case("estimate {c}/valid.mcap --robot {c}/nan_robot.toml -o {out}", E, (
        "nan_robot.toml: cable[3].winch_radius: nan is not a finite number", "hint: nan and inf are not valid")),
    "nan in the robot file, fk-band": Case("fk-band {c}/valid.csv --robot {c}/nan_robot.toml -o {out}.json", E, (
        "nan_robot.toml: cable[3].winch_radius: nan is not a finite number",)),
    # --- the filter
    "inf in the tuning file": Case("estimate {c}/valid.mcap --tuning {c}/inf_tuning.toml -o {out}", E, (
        "inf_tuning.toml: penalty.omega: inf is not a finite number",)),
    "unobservable sensor set": Case("estimate {c}/valid.mcap --sensors 1 -o {out} -q --no-figures", 0, (
        "motors {1} leave the state practically unobservable", "use at least two motors")),
    "Baumgarte unstable for the log's dt": Case(
        "estimate {c}/valid.mcap --filter ekf-uk --chi 3000 --phi 3000 -o {out}", E, (
            "--chi/--phi: chi=3000, phi=3000 make the constraint error grow under forward Euler at dt=1 ms",
            "stable only for dt < 0.6667 ms", "hint: log ", "valid.mcap has dt up to 1 ms")),
    "diverging filter": Case("estimate {c}/diverging.csv --tuning paper -o {out}", E, (
        r"re:diverging\.csv: t=0\.\d+ s: filter diverged: ", "hint: check units")),
    "innovations beyond chi2 (encoder wrap)": Case("estimate {c}/encoder_wrap.csv --tuning experiment -o {out}", E, (
        "encoder_wrap.csv: t=0.15 s: filter diverged: innovation NIS", "times its χ² bound",
        "hint: the angles stop fitting the model there")),
    # --- ROS 2 bags
    "ROS 2 wrong joint set in one message": Case("estimate {c}/ros2_wrong_joints.mcap -o {out}", E, (
        "ros2_wrong_joints.mcap: /joint_states message 58 (stamp 1712000000.307000000 s): joint set differs from "
        "the first message's: missing motor4; extra gripper", "hint: record the robot's joints on one topic")),
    "ROS 2 wrong joint set, fk-band": Case("fk-band {c}/ros2_wrong_joints.mcap -o {out}.json -q", E, (
        "ros2_wrong_joints.mcap: /joint_states message 58",)),
    "ROS 2 missing effort": Case("estimate {c}/ros2_no_effort.mcap -o {out}", E, (
        "ros2_no_effort.mcap: /joint_states message 1 (stamp 1712000000.250000000 s): effort is empty: "
        "no torque/current channel", "hint: estimation needs the motor torques or currents")),
    "ROS 2 stamp before 1970": Case("estimate {c}/ros2_negative_stamp.mcap -o {out}", E, (
        "ros2_negative_stamp.mcap: /joint_states message 1 (stamp -5.000000000 s): header.stamp is not a time since "
        "1970 (sec = -5, nanosec = 0)",)),
    # --- cdpr inspect: the same readers, the same messages
    "inspect empty file": Case("inspect {c}/empty.mcap", E, ("empty.mcap: file is empty",)),
    "inspect flipped payload byte": Case("inspect {c}/crc_flip.mcap --json", E, (
        "crc_flip.mcap: chunk 1 (log_time", "chunk CRC mismatch")),
    "inspect CSV non-numeric cell": Case("inspect {c}/non_numeric.csv", E, (
        "non_numeric.csv: line 48, column theta_2: '12.5x' is not a number",)),
    "inspect non-monotonic time, --strict": Case("inspect {c}/non_monotonic.csv --strict", E, (
        "non_monotonic.csv: sample 102: sample time goes backwards",)),
    "inspect ROS 2 missing effort": Case("inspect {c}/ros2_no_effort.mcap", E, (
        "ros2_no_effort.mcap: /joint_states message 1 (stamp 1712000000.250000000 s): effort is empty",)),
}


def corpus_state() -> dict[str, tuple[str, int]]:
    return {p.name: (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(CORPUS.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def corpus_before() -> dict[str, tuple[str, int]]:
    return corpus_state()


def argv(case: Case, out: Path) -> list[str]:
    return case.args.format(c=CORPUS, out=out).split()


def check_line(line: str, expect: tuple[str, ...]) -> None:
    for e in expect:
        if e.startswith("re:"):
            assert re.search(e[3:], line), f"{e[3:]!r} not found in {line!r}"
        else:
            assert e in line, f"{e!r} not in {line!r}"


def check_stderr(stderr: str, code: int, expect: tuple[str, ...]) -> None:
    assert "Traceback" not in stderr
    lines = stderr.splitlines()
    assert all(x.startswith((ERROR, WARNING)) for x in lines), stderr  # nothing but cdpr's own lines
    errors = [x for x in lines if x.startswith(ERROR)]
    if code == 2:
        assert len(errors) == 1, stderr
        check_line(errors[0], expect)
    else:
        assert not errors, stderr
        assert any(all((re.search(e[3:], x) if e.startswith("re:") else e in x) for e in expect)
                   for x in lines if x.startswith(WARNING)), stderr


@pytest.mark.parametrize("name", list(MANIFEST))
def test_case(name, tmp_path, corpus_before):
    case = MANIFEST[name]
    work = tmp_path / "work"
    work.mkdir()
    out = work / "out"
    res = CliRunner().invoke(cli, argv(case, out))
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code == case.code, res.stderr
    assert "Traceback" not in res.stdout
    check_stderr(res.stderr, case.code, case.expect)
    assert corpus_state() == corpus_before, "an input was modified"
    left = sorted(p.name for p in work.iterdir())
    if case.code == 2:
        assert left == [], f"output left behind: {left}"
    else:
        assert left in (["out"], ["out.json"]), left  # the result, and no temporary file next to it
        if (out / "metrics.json").exists():
            warned = json.loads((out / "metrics.json").read_text())["warnings"]
            assert warned == [] or any(all(e in w for e in case.expect if not e.startswith("re:")) for w in warned)


@pytest.mark.parametrize("name", ["flipped payload byte", "ROS 2 wrong joint set, fk-band"])
def test_real_stderr_has_one_line_and_no_traceback(name, tmp_path, corpus_before):
    """Through a real process and its real stderr (the console entry point), not click's runner."""
    case = MANIFEST[name]
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CDPR_DEBUG", None)
    proc = subprocess.run([sys.executable, "-m", "cdpr_cli", *argv(case, out)], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=120)
    assert proc.returncode == case.code
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.endswith("\n")
    check_stderr(proc.stderr, case.code, case.expect)
    assert corpus_state() == corpus_before
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_following_the_degrees_hint_works(tmp_path):
    """The hint of the degrees-as-radians case is the fix: the same file read with --angle-unit deg runs."""
    res = CliRunner().invoke(cli, ["estimate", str(CORPUS / "degrees.csv"), "--angle-unit", "deg", "-o",
                                   str(tmp_path / "out"), "-q", "--no-figures"])
    assert res.exit_code == 0, res.stderr
    assert (tmp_path / "out" / "metrics.json").exists()


def test_the_corpus_is_what_generate_py_makes(tmp_path):
    """generate.py rebuilds the committed corpus, and every file is a case (or a base of some).

    What is cdpr's own is compared exactly: the text layout, quantised angles, TOML edits, the damaged copies
    of valid.mcap (from the committed valid.mcap's bytes). Re-simulated currents may differ in the last bits
    with another numpy or BLAS: they are compared to approx.RESIM_RTOL, and MCAP files by what the mcap
    library reads from them, never by their compressed bytes.
    """
    spec = importlib.util.spec_from_file_location("bad_inputs_generate", CORPUS / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    gen.generate(tmp_path)
    made = sorted(p.name for p in tmp_path.iterdir())
    committed = sorted(p.name for p in CORPUS.iterdir() if p.is_file() and p.name != "generate.py")
    assert made == committed, "run python tests/bad_inputs/generate.py"
    damaged = gen.damaged_mcaps((CORPUS / "valid.mcap").read_bytes())
    for name in committed:
        new, old = tmp_path / name, CORPUS / name
        if name in damaged:
            assert damaged[name] == old.read_bytes(), f"{name}: not valid.mcap damaged as generate.py damages it"
        elif name.endswith(".mcap") and old.stat().st_size:
            assert_same_mcap_content(new, old)
        elif name.endswith(".csv"):
            assert_same_table_text(new.read_bytes(), old.read_bytes(), what=name)
        else:
            assert new.read_bytes() == old.read_bytes(), f"{name}: differs (run python tests/bad_inputs/generate.py)"
    named = {m for case in MANIFEST.values() for m in re.findall(r"\{c\}/([\w.]+)", case.args)}
    assert set(committed) - named <= {"valid.csv", "valid.mcap", "mac_line_endings.csv"}  # bases; read in a test


@pytest.mark.parametrize(("args", "expect"), [
    ("estimate", "Missing argument 'LOG...'. (hint: cli estimate --help)"),
    ("nonesuch", "No such command 'nonesuch'. (hint: cli --help)"),
    ("--nonesuch", "No such option '--nonesuch'. (hint: cli --help)"),
    ("estimate {c}/valid.mcap --sensors a -o {out}", "Invalid value for '--sensors': expected motor numbers"),
    ("fk-band {c}/valid.csv --k", "Option '--k' requires an argument. (hint: cli fk-band --help)"),
    ("inspect", "Missing argument 'LOG'. (hint: cli inspect --help)"),
])
def test_usage_errors_are_one_line(args, expect, tmp_path):
    """Click prints usage, a 'Try --help' line, a blank line and the error; cdpr promises one line."""
    res = CliRunner().invoke(cli, Case(args, E, ()).args.format(c=CORPUS, out=tmp_path / "out").split())
    assert res.exit_code == 2
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(ERROR) and expect in lines[0], res.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("name", "extra", "key", "expect"), [
    ("nan_motor.csv", [], "nan_angles", [0, 250, 0, 0]),
    ("non_monotonic.csv", [], "n_backwards", 1),
    ("degrees.csv", ["--robot", str(ROOT / "cdpr_cli" / "robots" / "paper.toml")], "warnings",
     ["degrees.csv: a cable moves faster than 15 m/s (99th percentile): are the angles in degrees or counts? "
      "(--angle-unit)"]),
])
def test_inspect_shows_what_estimate_refuses(name, extra, key, expect, corpus_before):
    res = CliRunner().invoke(cli, ["inspect", str(CORPUS / name), "--json", *extra])
    assert res.exit_code == 0, res.stderr
    got = json.loads(res.stdout)[key]
    if key == "warnings":
        assert len(got) == 1 and got[0].endswith(expect[0]), got
    else:
        assert got == expect
    assert corpus_state() == corpus_before


@pytest.mark.parametrize(("name", "extra"), [("mac_line_endings.csv", []), ("semicolon.csv", ["--columns", "t=t"])])
def test_readable_oddities(name, extra, corpus_before):
    """CR-only line endings are read as lines (they were one comment line: 'the file has only comments'), and
    the hint of the ';' case works."""
    res = CliRunner().invoke(cli, ["inspect", str(CORPUS / name), "--json", *extra])
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["n_samples"] == 20 and doc["n_motors"] == 4
    assert corpus_state() == corpus_before


def test_a_newline_in_a_file_name_stays_one_line(tmp_path):
    log = tmp_path / "bad\nname\u2028.mcap"
    log.write_bytes(b"")
    res = CliRunner().invoke(cli, ["estimate", str(log), "-o", str(tmp_path / "out")])
    assert res.exit_code == 2
    assert res.stderr.splitlines() == [f"{ERROR}{tmp_path}/bad\\nname\\u2028.mcap: file is empty"]
