"""Issue 13's families of bad input, generated (not committed: some are megabytes), each with its exact message.

Every case runs a real command line and checks the promise of tests/test_bad_inputs.py: one
``cdpr: error:`` line with exit code 2, no traceback, the inputs byte for byte unchanged and nothing left
behind. Families: outputs that would touch an input, row/comment/header bombs, counts beyond the bounds,
deep nesting, implausible values and degenerate geometry, numbers that would break the filter's algebra,
and a bag that points outside itself. Memory and time of the bombs are measured by
benchmarks/bench_bad_inputs.py, not here.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.limits import MAX_CABLES, MAX_COMMENT_BYTES

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_logs"
ROBOT = (SAMPLES / "robot.toml").read_text()
CSV = (SAMPLES / "line_encoder.csv").read_bytes()


def _header_and_rows() -> tuple[bytes, list[bytes]]:
    i = CSV.index(b"\nt,") + 1
    j = CSV.index(b"\n", i) + 1
    return CSV[:j], CSV[j:].rstrip(b"\n").split(b"\n")


def _cables(text: str) -> tuple[str, list[str]]:
    head, *cables = text.split("[[cable]]")
    return head, ["[[cable]]" + c for c in cables]


def _set_exit(text: str, k: int, point: str) -> str:
    head, cables = _cables(text)
    cables[k] = re.sub(r"exit_point = \[[^\]]*\]", f"exit_point = {point}", cables[k])
    return head + "".join(cables)


def _set_home(text: str, home: str) -> str:
    return re.sub(r"home = \[[^\]]*\]", f"home = {home}", text)


def _deep(n: int) -> str:
    return "[" * n + "]" * n


def make(case: str, d: Path) -> tuple[list[str], str]:
    """(command line, expected error line) of ``case``, its files written into ``d``."""
    log = d / "log.mcap"
    shutil.copy(SAMPLES / "line_encoder.mcap", log)
    robot = d / "robot.toml"
    robot.write_text(ROBOT)
    out = d / "out"
    head, rows = _header_and_rows()
    if case == "fk-band -o the log":
        return ["fk-band", str(log), "-o", str(log)], (
            f"{log}: -o: the output is the input {log} (hint: write the output elsewhere: cdpr never modifies its "
            "inputs)")
    if case == "estimate -o the log's directory":
        return ["estimate", str(log), "-o", str(d)], (
            f"{d}: -o: the output contains the input {log} (hint: write the output elsewhere: cdpr never modifies "
            "its inputs)")
    if case == "estimate -o inside a bag directory":
        bag = d / "bag"
        bag.mkdir()
        shutil.copy(log, bag / "bag_0.mcap")
        return ["estimate", str(bag), "-o", str(bag / "run")], (
            f"{bag / 'run'}: -o: the output lies inside the input {bag} (hint: write the output elsewhere: cdpr never "
            "modifies its inputs)")
    if case == "fk-band -o the robot file":
        return ["fk-band", str(log), "--robot", str(robot), "-o", str(robot)], (
            f"{robot}: -o: the output is the input {robot} (hint: write the output elsewhere: cdpr never modifies "
            "its inputs)")
    if case == "report -o inside the run":
        run = d / "run"
        run.mkdir()
        (run / "metrics.json").write_text("{}")
        return ["report", str(run), "-o", str(run / "metrics.json")], (
            f"{run / 'metrics.json'}: -o: the output lies inside the input {run} (hint: write the output elsewhere: "
            "cdpr never modifies its inputs)")
    if case == "simulate -o the robot file":
        return ["simulate", "--robot", str(robot), "-o", str(robot)], (
            f"{robot}: -o: the output is the input {robot} (hint: write the output elsewhere: cdpr never modifies "
            "its inputs)")
    if case == "dangling symlink -o":
        (d / "link").symlink_to(d / "nowhere" / "x")
        return ["estimate", str(log), "-o", str(d / "link")], (
            f"{d / 'link'}: -o: is a symbolic link to '{d / 'nowhere' / 'x'}', which does not exist (hint: remove the "
            "dangling link or choose another output)")
    if case == "300-byte output name":
        name = "a" * 300
        return ["estimate", str(log), "-o", str(d / name)], (
            f"{d / name}: -o: a name in the output path is 300 bytes, more than the 255 the file system allows "
            "(hint: choose a shorter output name)")
    if case == "300-byte input name":
        name = "b" * 300 + ".mcap"
        return ["estimate", str(d / name), "-o", str(out)], f"{d / name}: cannot open: File name too long"
    if case == "not a cdpr directory":
        (d / "notes").mkdir()
        (d / "notes" / "todo.txt").write_text("mine")
        return ["estimate", str(log), "-o", str(d / "notes")], (
            f"{d / 'notes'}: -o: is not empty and holds no cdpr estimate (no metrics.json); an output directory is "
            "replaced whole (hint: choose a new or empty directory)")
    if case == "CSV row bomb":
        f = d / "row.csv"
        f.write_bytes(head + b"\n".join(rows[:5]) + b"\n" + b"1," * 60_000 + b"1\n" + b"\n".join(rows[5:9]) + b"\n")
        line = head.count(b"\n") + 6
        return ["estimate", str(f), "-o", str(out)], (
            f"{f}: line {line}: line is 120001 bytes, more than the 2752 a row of 27 columns may be (hint: a row "
            "holds one sample: is a line break missing?)")
    if case == "CSV comment bomb":
        f = d / "comment.csv"
        f.write_bytes(b"# note: " + b"x" * MAX_COMMENT_BYTES + b"\n" + CSV)
        return ["inspect", str(f)], (f"{f}: line 1: comment line is {MAX_COMMENT_BYTES + 8} bytes, more than the "
                                     f"{MAX_COMMENT_BYTES} a comment may be")
    if case == "CSV of 300 motors":
        n = 300
        cols = ["t", *(f"theta_{i}" for i in range(1, n + 1)), *(f"current_{i}" for i in range(1, n + 1))]
        f = d / "wide.csv"
        f.write_text(",".join(cols) + "\n" + ",".join(["0"] * len(cols)) + "\n")
        return ["inspect", str(f)], f"{f}: line 1 (header): 300 theta columns, more than the 256 motors cdpr reads"
    if case == "CSV header of 100 k columns":
        f = d / "wide.csv"
        f.write_text("t," + ",".join(f"c{i}" for i in range(100_000)) + "\n")
        return ["inspect", str(f)], f"{f}: line 1 (header): no theta_1 ... theta_n columns"
    if case == "robot of 300 cables":
        h, cables = _cables(ROBOT)
        robot.write_text(h + "".join(cables[0].replace('name = "motor1"\n', "") for _ in range(300)))
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: cable: 300 cables, more than the {MAX_CABLES} cdpr models")
    if case == "robot of 100 k cables":
        h, cables = _cables(ROBOT)
        robot.write_text(h + cables[0] * 100_000)
        size = robot.stat().st_size
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: {size} bytes, more than the 1048576 a cdpr TOML file may be (hint: a robot of 256 cables, a "
            "tuning or a sweep spec is a few hundred kB at most: is it the right file?)")
    if case == "deep TOML robot":
        robot.write_text(ROBOT + "x = " + _deep(5000) + "\n")
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: nested too deeply to parse (more than 64 levels is never a cdpr file)")
    if case == "TOML tuning 100 deep":
        tuning = d / "tuning.toml"
        tuning.write_text("x = " + _deep(100) + "\n")
        return ["estimate", str(log), "--tuning", str(tuning), "-o", str(out)], (
            f"{tuning}: nested more than 64 levels deep (hint: cdpr's TOML files nest a few levels; this is not one)")
    if case == "deep --band JSON":
        band = d / "band.json"
        band.write_text(_deep(100_000))
        return ["estimate", str(log), "--band", str(band), "-o", str(out)], (
            f"{band}: not a band JSON file (nested too deeply to parse)")
    if case == "--band JSON 100 deep":
        band = d / "band.json"
        band.write_text(_deep(100))
        return ["estimate", str(log), "--band", str(band), "-o", str(out)], (
            f"{band}: nested more than 64 levels deep (hint: cdpr's band files nest a few levels; this is not one)")
    if case == "deep metrics.json":
        run = d / "run"
        run.mkdir()
        (run / "metrics.json").write_text('{"a":' * 50_000 + "1" + "}" * 50_000)
        return ["report", str(run)], (f"{run / 'metrics.json'}: not a cdpr metrics file (JSON nested too deeply to "
                                      "parse)")
    if case == "deep metadata.yaml":
        bag = d / "bag"
        bag.mkdir()
        shutil.copy(log, bag / "bag_0.mcap")
        (bag / "metadata.yaml").write_text("a: " + _deep(20_000) + "\n")
        return ["inspect", str(bag)], f"{bag / 'metadata.yaml'}: invalid YAML (nested too deeply to parse)"
    if case == "bag file outside the bag":
        import numpy as np
        from ros2_bags import write_bag_dir

        stamps = [1_700_000_000_000_000_000 + k * 1_000_000 for k in range(20)]
        names = ["motor1", "motor2", "motor3", "motor4"]
        good = write_bag_dir(d / "good", stamps, names, np.zeros((20, 4)), -np.ones((20, 4)))
        bag = write_bag_dir(d / "bag", stamps, names, np.zeros((20, 4)), -np.ones((20, 4)))
        meta = bag / "metadata.yaml"
        meta.write_text(meta.read_text().replace("- bag_0.mcap", "- ../good/good_0.mcap"))
        assert good.is_dir()
        return ["inspect", str(bag)], (
            f"{meta}: relative_file_paths: data file '../good/good_0.mcap' lies outside the bag directory "
            "(hint: a bag lists its own files, by name)")
    if case == "winch_radius 1e-300":
        robot.write_text(ROBOT.replace("winch_radius = 0.036", "winch_radius = 1e-300", 1))
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: cable[1].winch_radius: 1e-300 m is not a plausible value (expected 0.0001 to 10 m) (hint: "
            "check the unit (SI: m, kg, kg m², N m/A))")
    if case == "mass 1e300":
        robot.write_text(re.sub(r"\nmass = .*", "\nmass = 1e300", ROBOT))
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: end_effector.mass: 1e+300 kg is not a plausible value (expected 0.0001 to 100000 kg) (hint: "
            "check the unit (SI: m, kg, kg m², N m/A))")
    if case == "inertia 1e-300":
        robot.write_text(re.sub(r"motor_inertia = .*", "motor_inertia = 1e-300", ROBOT, count=1))
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: cable[1].motor_inertia: 1e-300 kg m² is not a plausible value (expected 1e-10 to 1000 kg m²) "
            "(hint: check the unit (SI: m, kg, kg m², N m/A))")
    if case == "R 1e-300":
        tuning = d / "tuning.toml"
        tuning.write_text("[Q]\npd = 0.1\nthetad = 0.1\np = 0.1\ntheta = 0.1\n[R]\ntheta = 1e-300\n"
                          "[P0]\npd = 0.2\nthetad = 0.2\np = 0.2\ntheta = 0.2\n")
        return ["estimate", str(log), "--tuning", str(tuning), "-o", str(out)], (
            f"{tuning}: R.theta: 1e-300 rad² is not a plausible angle variance (expected 1e-20 to 100 rad²) (hint: R "
            "is the variance of one angle: (1 mrad)² = 1e-6)")
    if case == "exit points 1.1 µm apart":
        robot.write_text(_set_exit(ROBOT, 1, "[0.0000011, 0.0, 1.89]"))
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: cable[2].exit_point: exit points of cables 1 and 2 coincide (0.0011 mm apart) (hint: exit "
            "points closer than 1 mm act as one)")
    if case == "nearly collinear exit points":
        text = ROBOT
        for k, pt in enumerate(["[0.0, 0.0, 1.89]", "[1.69, 0.005, 1.89]", "[3.38, 0.0, 1.89]", "[5.07, 0.01, 1.89]"]):
            text = _set_exit(text, k, pt)
        robot.write_text(text)
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: cable[*].exit_point: exit points are collinear: the end-effector position is not determined "
            "by the cable lengths (they leave a line by 0.0016 of their span) (hint: at least three exit points "
            "must span a plane)")
    if case == "exit points in a vertical plane":
        text = ROBOT
        for k, pt in enumerate(["[0.0, 0.8875, 1.89]", "[1.69, 0.8875, 1.89]", "[1.69, 0.8875, 0.2]",
                                "[0.0, 0.8875, 0.2]"]):
            text = _set_exit(text, k, pt)
        robot.write_text(text)
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: robot.home: the exit points and the home position lie in one plane: the position across it is "
            "not determined by the cable lengths (spread 0 of the span) (hint: check the exit points' coordinates "
            "(a column of zeros? a swapped axis?))")
    if case == "home above the exit points":
        robot.write_text(_set_home(ROBOT, "[0.845, 0.8875, 2.5]"))
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: robot.home: home z = 2.5 m is at or above every exit point (highest z = 1.89 m): cables cannot "
            "hold the mass up there (hint: z points up (gravity along -z); check the sign of z)")
    if case == "home outside the footprint":
        robot.write_text(_set_home(ROBOT, "[3.0, 0.8875, 0.95]"))
        return ["estimate", str(log), "--robot", str(robot), "-o", str(out)], (
            f"{robot}: robot.home: home (3, 0.8875) m lies 1.31 m outside the exit points' footprint: hanging cables "
            "cannot hold the mass there (hint: check the exit points' and home's x, y)")
    if case == "--initial 1e308,0,0":
        return ["estimate", str(log), "--initial", "1e308,0,0", "-o", str(out)], (
            "--initial: 1e+308,0,0 lies more than 100 m from every exit point (hint: x,y,z in metres, in the robot "
            "file's frame)")
    if case == "--max-memory not a size":
        return ["estimate", str(log), "--max-memory", "lots", "-o", str(out)], (
            "--max-memory: expected a size like 2G, 512M or 1500000000, got 'lots'")
    raise KeyError(case)


CASES = [
    "fk-band -o the log", "estimate -o the log's directory", "estimate -o inside a bag directory",
    "fk-band -o the robot file", "report -o inside the run", "simulate -o the robot file", "dangling symlink -o",
    "300-byte output name", "300-byte input name", "not a cdpr directory",
    "CSV row bomb", "CSV comment bomb", "CSV of 300 motors", "CSV header of 100 k columns", "robot of 300 cables",
    "robot of 100 k cables", "deep TOML robot", "TOML tuning 100 deep", "deep --band JSON", "--band JSON 100 deep",
    "deep metrics.json", "deep metadata.yaml", "bag file outside the bag",
    "winch_radius 1e-300", "mass 1e300", "inertia 1e-300", "R 1e-300", "exit points 1.1 µm apart",
    "nearly collinear exit points", "exit points in a vertical plane", "home above the exit points",
    "home outside the footprint", "--initial 1e308,0,0", "--max-memory not a size",
]


def _state(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(d.rglob("*")) if not p.is_symlink()}


@pytest.mark.parametrize("case", CASES)
def test_family_case(case, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    d = tmp_path / "w"
    d.mkdir()
    args, expect = make(case, d)
    before = _state(d)
    res = CliRunner().invoke(cli, args)
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code == 2, res.output
    lines = res.stderr.splitlines()
    assert lines == [f"cdpr: error: {expect}"], lines
    assert "Traceback" not in res.stdout
    assert _state(d) == before, "an input was modified or an output left behind"


def _estimate(log: Path, out: Path, *extra: str):
    return CliRunner().invoke(cli, ["estimate", str(log), "-o", str(out), "-q", *extra])


def test_an_existing_run_is_replaced_whole_and_another_logs_only_with_force(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    shutil.copy(SAMPLES / "line_encoder.mcap", a)
    shutil.copy(SAMPLES / "line_encoder.mcap", b)
    out = tmp_path / "run"
    assert _estimate(a, out).exit_code == 0
    assert (out / "figures").is_dir()
    res = _estimate(a, out, "--no-figures")  # the same log again: replaced whole, no stale figures beside it
    assert res.exit_code == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["estimate.csv", "estimate.layout.json", "estimate.mcap",
                                                     "metrics.json"]
    res = _estimate(b, out, "--no-figures")
    assert res.exit_code == 2
    assert res.stderr == (f"cdpr: error: {out}: -o: holds the estimate of another log ({a}) (hint: --force replaces "
                          "it whole, or choose another -o)\n")
    assert json.loads((out / "metrics.json").read_text())["log"] == str(a)
    res = _estimate(b, out, "--no-figures", "--force")
    assert res.exit_code == 0, res.stderr
    assert json.loads((out / "metrics.json").read_text())["log"] == str(b)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap", "b.mcap", "run"]  # no temporary left


def test_a_dead_owners_leftovers_are_swept_and_a_live_ones_kept(tmp_path):
    from cdpr_cli.atomic import _host, sweep_stale

    dead = tmp_path / f".run.cdpr-{_host()}-{2**22 + 12345}-abcdefgh.tmp"  # above pid_max's default: no such pid
    dead.mkdir()
    (dead / "estimate.csv").write_text("partial")
    mine = tmp_path / f".run.cdpr-{_host()}-{os.getpid()}-abcdefgh.tmp"
    mine.mkdir()
    other_host = tmp_path / f".run.cdpr-elsewhere-{2**22 + 12345}-abcdefgh.tmp"
    other_host.mkdir()
    assert sweep_stale(tmp_path) == [dead]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([mine.name, other_host.name])


def test_an_immutable_output_directory_is_refused_before_the_run(tmp_path):
    import subprocess

    imm = tmp_path / "imm"
    imm.mkdir()
    if subprocess.run(["chattr", "+i", str(imm)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available here")
    try:
        res = _estimate(SAMPLES / "line_encoder.mcap", imm)
        assert res.exit_code == 2
        assert res.stderr == (f"cdpr: error: {imm}: -o: cannot write the output here: Operation not permitted "
                              "(hint: nothing was run; choose another output)\n")
    finally:
        subprocess.run(["chattr", "-i", str(imm)], check=True)


def test_a_non_utf8_log_name_is_reported(tmp_path):
    log = Path(os.fsdecode(bytes(tmp_path) + b"/v\xff\xfe.mcap"))
    shutil.copy(SAMPLES / "line_encoder.mcap", log)
    run = tmp_path / "run"
    assert _estimate(log, run, "--no-figures").exit_code == 0
    res = CliRunner().invoke(cli, ["report", str(run), "-o", str(tmp_path / "r.md")])
    assert res.exit_code == 0, res.stderr
    assert "v\\udcff\\udcfe.mcap" in (tmp_path / "r.md").read_text(encoding="utf-8")
