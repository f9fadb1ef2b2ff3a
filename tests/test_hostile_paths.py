"""Issue 24, items 1 and 2: no path outside the outputs is replaced, and every input is read under one budget.

Outputs: for every command and output option, an existing FIFO, socket, character device (``/dev/null``) or
symbolic link is refused before any work with one line and exit 2, and is still what it was afterwards.
Inputs: a FIFO without a writer and ``/dev/zero`` given as every kind of input (log, a bag's file,
``--robot``, ``--tuning``, ``--band``, ``--reference``, sweep SPEC, waypoints, a run's metrics.json) are
refused with one line and exit 2 — run in one child process under an address-space limit, each case with an
alarm, so that a regression fails instead of hanging or eating the machine; sparse 10 GiB files as every kind
of input are refused within a 1.5 GB peak RSS (the child's ``ru_maxrss``, measured by its parent); the budget is
validated and reaches ``--reference``; a numeric option is bounded before anything is allocated for it; and
reproduce-paper writes only into a directory it made.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import cli
from cdpr_cli.errors import ConfigError, InputError
from cdpr_cli.inputs import open_input, read_input

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_logs"
LOG = SAMPLES / "line_encoder.mcap"
GIB = 1 << 30


def _invoke(args, **kw):
    return CliRunner().invoke(cli, [str(a) for a in args], **kw)


def _one_error(res) -> str:
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code == 2, res.output
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("cdpr: error: "), lines
    return lines[0]


# ------------------------------------------------------------------------------------------------ outputs

def _node(kind: str, d: Path) -> tuple[Path, object]:
    """An existing output path of ``kind`` in ``d`` and a keeper that holds what it must stay (a socket is
    bound by an open socket object; a FIFO's read end is held open, so that a regression writing to it would
    not block the test)."""
    if kind == "fifo":
        p = d / "node"
        os.mkfifo(p)
        return p, os.open(p, os.O_RDONLY | os.O_NONBLOCK)
    if kind == "socket":
        p = d / "node"
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(p))
        return p, s
    if kind == "/dev/null":
        return Path("/dev/null"), None
    target = d / ("target" + ("_dir" if kind == "link to a directory" else ".txt"))
    if kind == "link to a directory":
        target.mkdir()
    else:
        target.write_text("mine")
    p = d / "node"
    p.symlink_to(target)
    return p, None


def _identity(p: Path) -> tuple:
    st = os.lstat(p)
    return stat.S_IFMT(st.st_mode), st.st_ino, st.st_rdev, os.readlink(p) if stat.S_ISLNK(st.st_mode) else None


def _run_dir(d: Path) -> Path:
    run = d / "run"
    run.mkdir()
    (run / "metrics.json").write_text("{}")
    return run


OUTPUTS = {  # command line with {o} the output under test; what the output is
    "estimate -o": (lambda d, o: ["estimate", LOG, "-o", o, "-q"], "dir"),
    "fk-band -o": (lambda d, o: ["fk-band", LOG, "-o", o, "-q"], "file"),
    "tune -o": (lambda d, o: ["tune", LOG, "-o", o, "-q"], "file"),
    "report -o": (lambda d, o: ["report", _run_dir(d), "-o", o, "-q"], "file"),
    "report --figures": (lambda d, o: ["report", _run_dir(d), "--figures", o, "-q"], "dir"),
    "simulate -o": (lambda d, o: ["simulate", "-o", o, "-q"], "file"),
    "reproduce-paper -o": (lambda d, o: ["reproduce-paper", "-o", o, "-q"], "dir"),
}
KINDS = ["fifo", "socket", "/dev/null", "link to a file", "link to a directory"]
WORD = {"fifo": "is a FIFO (named pipe), not a", "socket": "is a socket, not a",
        "/dev/null": "is a character device, not a", "link to a file": "is a symbolic link (to ",
        "link to a directory": "is a symbolic link (to "}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("command", list(OUTPUTS))
def test_an_output_that_is_not_a_regular_file_or_directory_is_refused_and_left_as_it_was(command, kind, tmp_path):
    make, what = OUTPUTS[command]
    node, keeper = _node(kind, tmp_path)
    args = make(tmp_path, node)
    before, listing = _identity(node), sorted(p.name for p in tmp_path.iterdir())
    try:
        if kind.startswith("link") and (kind == "link to a directory") == (what == "file"):
            line = _one_error(_invoke(args))  # click's own check: a directory for a file option, or the reverse
            assert "is a directory" in line or "is a file" in line, line
        else:
            line = _one_error(_invoke(args))
            assert line.startswith(f"cdpr: error: {node}: "), line
            assert WORD[kind] in line, line
            assert "nothing was run" in line, line
    finally:
        if isinstance(keeper, int):
            os.close(keeper)
        elif keeper is not None:
            keeper.close()
    assert _identity(node) == before  # the same node, not a file renamed over it
    assert sorted(p.name for p in tmp_path.iterdir()) == listing  # nothing left beside it
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    if kind.startswith("link"):
        target = Path(os.readlink(node))
        assert (target.read_text() == "mine") if target.is_file() else not any(target.iterdir())


def test_a_sweep_output_that_is_a_device_fifo_or_socket_is_refused(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(f'logs = ["{LOG.as_posix()}"]\n[grid]\nfilter = ["ekf-p"]\n')
    for kind in ("fifo", "socket", "/dev/null"):
        d = tmp_path / kind.strip("/").replace("/", "_")
        d.mkdir()
        node, keeper = _node(kind, d)
        before = _identity(node)
        try:
            _one_error(_invoke(["sweep", spec, "-o", node, "-q"]))
        finally:
            if isinstance(keeper, int):
                os.close(keeper)
            elif keeper is not None:
                keeper.close()
        assert _identity(node) == before
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_the_writers_refuse_to_rename_over_a_node_made_after_the_check(tmp_path):
    """The check is made again at the rename: a FIFO made where the output goes while cdpr ran stays."""
    from cdpr_cli.atomic import atomic_dir, atomic_file

    out = tmp_path / "out.json"
    with pytest.raises(InputError, match="is a FIFO .* nothing was written"), atomic_file(out, "w") as fh:
        fh.write("{}")
        os.mkfifo(out)
    assert stat.S_ISFIFO(os.lstat(out).st_mode)
    d = tmp_path / "figures"
    d.mkdir()
    os.mkfifo(d / "a.png")
    with pytest.raises(InputError, match="is a FIFO"), atomic_dir(d) as tmp:
        (tmp / "b.png").write_bytes(b"b")
        (tmp / "a.png").write_bytes(b"a")
    assert stat.S_ISFIFO(os.lstat(d / "a.png").st_mode) and not (d / "b.png").exists()  # all or nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figures", "out.json"]


def test_an_output_name_that_is_not_utf8_is_written(tmp_path):
    """A byte such as \\xff in the output's name (held as a surrogate) reaches pyarrow and the MCAP writer only
    through cdpr's temporary names, which are ASCII: the log is written under its own name."""
    name = os.fsdecode(b"sim\xff.mcap")
    out = tmp_path / name
    res = _invoke(["simulate", "-o", out, "--duration", "1", "-q"])
    assert res.exit_code == 0, res.output
    assert os.listdir(tmp_path) == [name] and out.stat().st_size > 0


# ------------------------------------------------------------------------------------------------- inputs

_DRIVER = r"""
import json, resource, signal, sys
resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))  # a regression reading /dev/zero: MemoryError
from click.testing import CliRunner
from cdpr_cli.cli import cli

def alarm(signum, frame):
    raise TimeoutError("no answer within 30 s")

signal.signal(signal.SIGALRM, alarm)
out = {}
for name, args in json.load(open(sys.argv[1])):
    signal.alarm(30)
    try:
        res = CliRunner().invoke(cli, args)
        out[name] = {"code": res.exit_code, "stderr": res.stderr, "exception": repr(res.exception)}
    except BaseException as exc:
        out[name] = {"code": None, "stderr": "", "exception": repr(exc)}
    finally:
        signal.alarm(0)
print(json.dumps(out))
"""
# runs the driver as its child and adds that child's peak RSS (kB), measured by this parent
_WRAPPER = r"""
import json, resource, subprocess, sys
proc = subprocess.run([sys.executable, "-c", sys.argv[1], sys.argv[2]], capture_output=True, text=True)
if proc.returncode:
    sys.exit(proc.stderr[-2000:])
out = json.loads(proc.stdout.strip().splitlines()[-1])
print(json.dumps({"results": out, "peak_kb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
"""


def _run_cases(cases: dict[str, list[str]], d: Path) -> tuple[dict[str, dict], int]:
    """Every case's exit code and stderr, run in one child process under an 8 GiB address-space limit and a
    30 s alarm each (a regression fails, it does not hang or eat the machine); and that child's peak RSS."""
    (d / "cases.json").write_text(json.dumps(list(cases.items())))
    proc = subprocess.run([sys.executable, "-c", _WRAPPER, _DRIVER, str(d / "cases.json")], capture_output=True,
                          text=True, timeout=600, cwd=ROOT)  # (the timeout: a safety net only)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    return doc["results"], doc["peak_kb"] * 1024


SLOTS = {  # every kind of input: the command line given x (the input) and o (an output directory)
    "fk-band LOG": lambda x, o: ["fk-band", x, "-o", o / "b.json"],
    "estimate LOG": lambda x, o: ["estimate", x, "-o", o / "e"],
    "tune LOG": lambda x, o: ["tune", x, "-o", o / "t.toml"],
    "inspect LOG": lambda x, o: ["inspect", x],
    "--robot": lambda x, o: ["fk-band", LOG, "--robot", x, "-o", o / "b.json"],
    "--tuning": lambda x, o: ["estimate", LOG, "--tuning", x, "-o", o / "e"],
    "--band": lambda x, o: ["estimate", LOG, "--band", x, "-o", o / "e"],
    "fk-band --reference": lambda x, o: ["fk-band", LOG, "--reference", x, "-o", o / "b.json"],
    "estimate --reference": lambda x, o: ["estimate", LOG, "--reference", x, "-o", o / "e"],
    "report --reference": lambda x, o: ["report", o.parent / "run", "--reference", x],
    "sweep SPEC": lambda x, o: ["sweep", x, "-o", o / "s"],
    "--waypoints": lambda x, o: ["simulate", "--trajectory", "waypoints", "--waypoints", x, "-o", o / "s.mcap"],
}
OTHER_CASES = ["FIFO as a bag's file", "/dev/zero as a run's metrics.json", "FIFO as a run's metrics.json"]
INPUT_CASES = [f"{kind} as {slot}" for kind in ("FIFO", "/dev/zero") for slot in SLOTS] + OTHER_CASES


def _input_cases(d: Path) -> dict[str, tuple[list[str], str]]:
    """name → (command line, the path the error line names), the files made in ``d``."""
    fifo = d / "fifo"
    os.mkfifo(fifo)
    bag = d / "bag"
    bag.mkdir()
    os.mkfifo(bag / "bag_0.mcap")
    run = d / "run"
    run.mkdir()
    (run / "metrics.json").symlink_to("/dev/zero")
    fifo_run = d / "fifo_run"
    fifo_run.mkdir()
    os.mkfifo(fifo_run / "metrics.json")
    o = d / "out"
    o.mkdir()
    cases = {f"{kind} as {slot}": ([str(a) for a in make(x, o)], str(x))
             for kind, x in (("FIFO", fifo), ("/dev/zero", Path("/dev/zero"))) for slot, make in SLOTS.items()}
    cases["FIFO as a bag's file"] = (["fk-band", str(bag), "-o", str(o / "b.json")], str(bag / "bag_0.mcap"))
    cases["/dev/zero as a run's metrics.json"] = (["report", str(run)], str(run / "metrics.json"))
    cases["FIFO as a run's metrics.json"] = (["report", str(fifo_run)], str(fifo_run / "metrics.json"))
    assert sorted(cases) == sorted(INPUT_CASES)
    return cases


@pytest.fixture(scope="module")
def input_results(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    cases = _input_cases(d)
    results, peak = _run_cases({k: v[0] for k, v in cases.items()}, d)
    assert peak <= 1.5e9, f"peak RSS {peak / 1e6:.0f} MB"
    return {k: (results[k], cases[k][1], d) for k in cases}


@pytest.mark.parametrize("case", INPUT_CASES)
def test_a_fifo_or_a_device_as_any_input_is_refused_at_once_with_one_line(case, input_results):
    res, path, d = input_results[case]
    assert res["code"] == 2, res
    lines = res["stderr"].splitlines()
    if case == "FIFO as a bag's file":  # (a bag without its metadata.yaml: the warning that says so first)
        assert lines[0].startswith("cdpr: warning: ") and "no metadata.yaml" in lines[0], lines
        lines = lines[1:]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"cdpr: error: {path}: "), lines
    assert "not a regular file (hint: cdpr reads regular files only" in lines[0], lines
    assert not any((d / "out").iterdir())


def test_a_sparse_10_gib_file_as_any_input_is_refused_in_bounded_memory(tmp_path):
    """A 10 GiB file (sparse: truncate makes it at no disk cost) that starts like the input it stands for, as a
    log, a reference of either text format, a robot, a band, a sweep SPEC and waypoints: each refused with one
    line naming it, and the process that ran them all peaks under 1.5 GB."""
    heads = {"log.csv": b"t,theta_1,current_1\n", "log.mcap": b"\x89MCAP0\r\n", "ref.csv": b"t,x,y,z\n",
             "ref.tum": b"0 0 0 0 0 0 0 1\n", "robot.toml": b"[robot]\n", "band.json": b"{", "spec.toml": b"logs = [",
             "way.csv": b"x,y,z,duration\n", "zeros.csv": b""}
    for name, head in heads.items():
        (tmp_path / name).write_bytes(head)
        os.truncate(tmp_path / name, 10 * GIB)
    o = tmp_path / "out"
    o.mkdir()
    x = {n: str(tmp_path / n) for n in heads}
    cases = {
        "log.csv": ["fk-band", x["log.csv"], "-o", str(o / "b.json")],
        "mapped log.csv": ["fk-band", x["log.csv"], "--columns", "t=t", "-o", str(o / "b.json")],
        "log.mcap": ["estimate", x["log.mcap"], "-o", str(o / "e")],
        "ref.csv": ["fk-band", str(LOG), "--reference", x["ref.csv"], "-o", str(o / "b.json")],
        "ref.tum": ["fk-band", str(LOG), "--reference", x["ref.tum"], "-o", str(o / "b.json")],
        "robot.toml": ["fk-band", str(LOG), "--robot", x["robot.toml"], "-o", str(o / "b.json")],
        "band.json": ["estimate", str(LOG), "--band", x["band.json"], "-o", str(o / "e")],
        "spec.toml": ["sweep", x["spec.toml"], "-o", str(o / "s")],
        "way.csv": ["simulate", "--trajectory", "waypoints", "--waypoints", x["way.csv"], "-o", str(o / "s.mcap")],
        "zeros.csv": ["estimate", x["zeros.csv"], "-o", str(o / "e")],
    }
    results, peak = _run_cases({k: [*v, "-q"] for k, v in cases.items()}, tmp_path)
    for name in cases:
        res = results[name]
        lines = res["stderr"].splitlines()
        assert res["code"] == 2 and len(lines) == 1, (name, res)
        assert lines[0].startswith(f"cdpr: error: {x[name.removeprefix('mapped ')]}: "), lines
    assert results["ref.tum"]["stderr"].strip() == (
        f"cdpr: error: {x['ref.tum']}: {10 * GIB} bytes, more than the {GIB // 3} a text reference may be with a "
        f"{GIB}-byte memory budget (hint: --max-memory SIZE (or $CDPR_MAX_MEMORY) raises the limit for a real log)")
    assert "a tuning or a sweep spec is a few hundred kB at most" in results["spec.toml"]["stderr"]  # (not "a robot")
    # no newline in 10 GiB: told as longer than the 32 MiB a line is measured to, not read to its end (37 s)
    assert "line 1: header line is over 33554432 bytes" in results["zeros.csv"]["stderr"], results["zeros.csv"]
    assert peak <= 1.5e9, f"peak RSS {peak / 1e6:.0f} MB"
    assert not any(o.iterdir())


def test_a_budget_that_is_not_a_size_is_refused(tmp_path):
    for value in ("lots", "512", "-1G"):
        line = _one_error(_invoke(["fk-band", LOG, "-o", tmp_path / "b.json", "-q"], env={"CDPR_MAX_MEMORY": value}))
        assert line == (f"cdpr: error: $CDPR_MAX_MEMORY: expected a size of at least 1M like 2G, 512M or 1500000000, "
                        f"got {value!r} (hint: unset it for the default (1G))")
    assert not (tmp_path / "b.json").exists()


def _tum(path: Path, t: np.ndarray, p: np.ndarray) -> Path:
    path.write_text("".join(f"{float(a)!r} {float(x)!r} {float(y)!r} {float(z)!r} 0 0 0 1\n"
                            for a, (x, y, z) in zip(t, p, strict=True)))
    return path


@pytest.fixture(scope="module")
def truth_reference(tmp_path_factory):
    from cdpr_cli.ingest import read_log

    log = read_log(LOG)
    return log, _tum(tmp_path_factory.mktemp("ref") / "ref.tum", log.t[::5], log.truth.p[::5])


def test_max_memory_bounds_the_reference_too(truth_reference, tmp_path):
    """--max-memory (or $CDPR_MAX_MEMORY) is the one budget: a text reference whose parse would take more (by its
    bytes and its lines, TUM_PARSE_COST) is refused before it is parsed, and read under a larger budget."""
    from cdpr_cli.limits import TUM_PARSE_COST

    log, _ = truth_reference
    ref = _tum(tmp_path / "ref.tum", log.t, log.truth.p)
    with open(ref, "a") as fh:  # comment lines cost as lines do (the log itself needs 2 MiB)
        fh.write(("#" * 19 + "\n") * 20_000)
    size, lines = ref.stat().st_size, ref.read_bytes().count(b"\n") + 1
    need = TUM_PARSE_COST[0] * size + TUM_PARSE_COST[1] * lines
    args = ["fk-band", LOG, "--reference", ref, "-o", tmp_path / "b.json", "-q"]
    expect = (f"cdpr: error: {ref}: {size} bytes in {lines} lines would take about {need} bytes to parse, more than "
              f"the {3 << 20}-byte memory budget (hint: --max-memory SIZE (or $CDPR_MAX_MEMORY) raises the limit for "
              "a real log)")
    assert need > 3 << 20 and size < (3 << 20) // TUM_PARSE_COST[0]  # refused by its lines, not its bytes
    assert _one_error(_invoke([*args, "--max-memory", "3M"])) == expect
    assert _one_error(_invoke(args, env={"CDPR_MAX_MEMORY": "3M"})) == expect
    assert not (tmp_path / "b.json").exists()
    assert _invoke([*args, "--max-memory", "8M"]).exit_code == 0


def test_read_input_counts_bytes_and_refuses_past_the_limit(tmp_path):
    p = tmp_path / "f"
    p.write_bytes(b"x" * 100)
    assert read_input(p, 100) == b"x" * 100  # exactly at the limit: read
    with pytest.raises(InputError, match="100 bytes, more than the 99 bytes cdpr reads from one input"):
        read_input(p, 99)
    with open_input(p, limit=150) as fh:  # a file that grows while it is read: counted, not taken from st_size
        with open(p, "ab") as grow:
            grow.write(b"y" * 100)
        with pytest.raises(InputError, match="more bytes, more than the 150|200 bytes, more than the 150"):
            fh.read()
    with pytest.raises(IsADirectoryError):
        open_input(tmp_path)
    with pytest.raises(FileNotFoundError):
        open_input(tmp_path / "nowhere")


# ------------------------------------------------------------------------------------------ numeric bounds

def test_sync_window_is_bounded_before_allocating(truth_reference):
    """A window wider than the log and the reference together is cut to them (offsets beyond cannot overlap:
    the default window's offset, no 1.5 TiB lag array); one that is still more than MAX_SYNC_LAGS
    offsets of the reference's period is refused."""
    from cdpr_cli.jobs.reference_eval import MAX_SYNC_LAGS, ReferenceConfig, ReferenceEvaluation, Trajectory

    log, ref = truth_reference
    traj = Trajectory()
    traj.add(log.t, log.truth.p, log.truth.v)
    offsets = []
    for window in (1.0, 1e9):
        ev = ReferenceEvaluation(ReferenceConfig(path=str(ref), sync="auto", sync_window=window), 0, log.t, 15.0)
        offsets.append(ev.result(traj)["sync"]["offset"])
    assert ev.sync_window == pytest.approx(2 * (log.t[-1] - log.t[0]), rel=0.01)
    assert offsets[1] == pytest.approx(offsets[0], abs=1e-7)  # (the fine search's tolerance)
    assert abs(offsets[0]) < 1e-6  # the truth, on the log's own clock
    fine = _tum(ref.parent / "fine.tum", np.arange(2000) * 1e-5, np.tile(log.truth.p[0], (2000, 1)))
    with pytest.raises(ConfigError, match=rf"--sync-window: 1e\+09 s at the reference's 1e-05 s period is \d+ "
                                          rf"offsets to try, more than the {MAX_SYNC_LAGS} cdpr searches"):
        ReferenceEvaluation(ReferenceConfig(path=str(fine), sync="auto", sync_window=1e9), 0, log.t, 15.0)


BOUNDED = {  # an option's value that overflowed, allocated or ran away (exit 70 or worse): the one line instead
    "estimate --omega 1e300": (["estimate", LOG, "--omega", "1e300"],
                               "Invalid value for '--omega': must be a number from 0 to 1e+12, got 1e+300"),
    "estimate --chi 1e300": (["estimate", LOG, "--filter", "ekf-uk", "--chi", "1e300"],
                             "Invalid value for '--chi': must be a number from 0 to 1e+12, got 1e+300"),
    "simulate --resolver-noise 1e300": (["simulate", "--sensor", "resolver", "--resolver-noise", "1e300"],
                                        "--resolver-noise: 1e+300 rad is not a resolver's noise (at most 1 rad)"),
    "simulate --rate 1e-300": (["simulate", "--rate", "1e-300"],
                               "--rate: 3 s at 1e-300 Hz is 1 sample(s), fewer than 10"),
    "tune --max-iterations 1e12": (["tune", LOG, "--max-iterations", "1000000000000"],
                                   "Invalid value for '--max-iterations': 1000000000000 is not in the range "
                                   "1<=x<=10000."),
}


@pytest.mark.parametrize("case", list(BOUNDED))
def test_a_numeric_option_out_of_range_is_refused_before_anything_is_allocated(case, tmp_path):
    args, expect = BOUNDED[case]
    out = tmp_path / ("out.mcap" if args[0] == "simulate" else "out.toml" if args[0] == "tune" else "out")
    line = _one_error(_invoke([*args, "-o", out, "-q"]))
    assert line.startswith(f"cdpr: error: {expect}"), line
    assert not any(tmp_path.iterdir())


def test_an_exit_point_of_1e300_is_out_of_range_not_collinear(tmp_path):
    robot = tmp_path / "robot.toml"
    text = (SAMPLES / "robot.toml").read_text()
    i = text.index("exit_point = [")
    robot.write_text(text[:i] + "exit_point = [1e300, 0.0, 0.0]" + text[text.index("\n", i):])
    line = _one_error(_invoke(["fk-band", LOG, "--robot", robot, "-o", tmp_path / "b.json", "-q"]))
    assert line == (f"cdpr: error: {robot}: cable[1].exit_point: 1e+300 m is not a plausible value (expected -10000 "
                    "to 10000 m) (hint: check the unit (SI: m, kg, kg m², N m/A))")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.toml"]


@pytest.mark.parametrize("command", ["estimate", "tune", "sweep"])
def test_more_worker_processes_than_the_machine_can_run_are_refused_before_any_starts(command, tmp_path):
    first = tmp_path / "spec.toml" if command == "sweep" else LOG
    if command == "sweep":
        first.write_text(f'logs = ["{LOG.as_posix()}"]\n[grid]\nfilter = ["ekf-p"]\n')
    cpus = os.cpu_count() or 1
    line = _one_error(_invoke([command, first, "-o", tmp_path / "out", "-j", "100000", "-q"]))
    assert line == (f"cdpr: error: --jobs: 100000 worker processes on this machine's {cpus} CPUs, more than the "
                    f"{4 * cpus} cdpr starts (hint: 0 starts one per CPU; a Dask cluster (--scheduler tcp://...) "
                    "runs more)")
    assert not (tmp_path / "out").exists()


def test_reproduce_paper_writes_only_into_a_directory_it_made(tmp_path):
    """reproduce-paper writes report.md, band.json, runs/ and figures/ into -o: an existing directory with other
    contents (a report.md of the user's) is refused, one that holds its own report.md is not."""
    from cdpr_cli.jobs.outputs import check_made_by_cdpr
    from cdpr_cli.jobs.reproduce import REPORT_TITLE

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.md").write_text("# my notes\n")
    line = _one_error(_invoke(["reproduce-paper", "-o", mine, "--quick", "-q"]))
    assert line == (f"cdpr: error: {mine}: -o: is not empty and holds no report.md of `cdpr reproduce-paper`: its "
                    "files of the same names would be replaced (hint: choose a new or empty directory)")
    assert os.listdir(mine) == ["report.md"] and (mine / "report.md").read_text() == "# my notes\n"
    (mine / "report.md").write_text(REPORT_TITLE + "\n\nan earlier run\n")
    check_made_by_cdpr(mine, "report.md", REPORT_TITLE.encode(), "reproduce-paper")  # its own: taken over
    check_made_by_cdpr(tmp_path / "new", "report.md", b"x", "reproduce-paper")  # a new or empty one too
