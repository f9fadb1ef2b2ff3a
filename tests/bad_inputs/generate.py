"""Regenerate the bad-input corpus in this directory.

    python tests/bad_inputs/generate.py

Every file is derived from one short log made by the project's own simulator and writers: the
paper's line (encoders, 1 kHz, no friction, seed 1), samples 1000..1249 (the end-effector moving),
without truth or simulator metadata so that the files stay small. Each file breaks exactly one
thing; ``tests/test_bad_inputs.py`` holds the command line, exit code and message of each case.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from cdpr_cli.ingest import write_log  # noqa: E402
from cdpr_cli.jobs.simulate import SimulateConfig  # noqa: E402
from cdpr_cli.jobs.simulate import run as simulate  # noqa: E402
from cdpr_cli.log import Log  # noqa: E402
from cdpr_cli.schemas_util import load_schema  # noqa: E402

FIRST, COUNT = 1000, 250  # the slice of the simulated line kept in the corpus
GENERATOR = "tests/bad_inputs/generate.py"


def base_log() -> Log:
    """The valid log every case is made from (4 motors, currents, t from 0 s, Δt = 1 ms)."""
    with tempfile.TemporaryDirectory() as tmp:
        sim = simulate(SimulateConfig(output=str(Path(tmp) / "line.mcap"), trajectory="line", sensor="encoder",
                                      ppr=150, rate=1000.0, friction=False, seed=1)).log
    part = sim.slice(slice(FIRST, FIRST + COUNT))
    return Log(t=np.round(part.t - part.t[0], 9), theta=part.theta, effort=part.effort,
               effort_kind=part.effort_kind, motor_names=part.motor_names, robot_name=part.robot_name,
               metadata={"generator": GENERATOR})


def replace(log: Log, **kw) -> Log:
    fields = {k: getattr(log, k) for k in ("t", "theta", "effort", "effort_kind", "motor_names", "robot_name",
                                           "metadata")}
    fields.update(kw)
    return Log(**fields)


# ------------------------------------------------------------------------------------------- MCAP

def mcap_messages(path: Path, topic: str, schema_name: str, schema_file: str, messages: list[dict],
                  times_ns: list[int]) -> None:
    """An MCAP file with JSON messages on one channel, written with mcap's own writer."""
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library=GENERATOR)
        sid = w.register_schema(schema_name, "jsonschema", json.dumps(load_schema(schema_file)).encode())
        cid = w.register_channel(topic, "json", sid)
        for i, (msg, ns) in enumerate(zip(messages, times_ns, strict=True)):
            w.add_message(cid, ns, json.dumps(msg).encode(), ns, sequence=i)
        w.finish()


def motor_messages(log: Log) -> tuple[list[dict], list[int]]:
    ns = [int(round(t * 1e9)) for t in log.t]
    msgs = [{"timestamp": {"sec": n // 10**9, "nsec": n % 10**9}, "theta": th.tolist(), "current": ef.tolist()}
            for n, th, ef in zip(ns, log.theta, log.effort, strict=True)]
    return msgs, ns


# -------------------------------------------------------------------------------------------- CSV

def csv_lines(log: Log) -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "x.csv"
        write_log(log, p)
        return p.read_text(encoding="utf-8").splitlines()


def edit_cell(lines: list[str], row: int, column: str, value: str) -> list[str]:
    """``lines`` with data row ``row`` (0-based) of ``column`` replaced by ``value``."""
    header = next(i for i, x in enumerate(lines) if not x.startswith("#"))
    j = lines[header].split(",").index(column)
    out = list(lines)
    cells = out[header + 1 + row].split(",")
    cells[j] = value
    out[header + 1 + row] = ",".join(cells)
    return out


def drop_column(lines: list[str], column: str) -> list[str]:
    header = next(i for i, x in enumerate(lines) if not x.startswith("#"))
    j = lines[header].split(",").index(column)
    return [x if i < header else ",".join(c for k, c in enumerate(x.split(",")) if k != j)
            for i, x in enumerate(lines)]


def write_text(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


# ----------------------------------------------------------------------------------------- ROS 2

def ros2_bags(log: Log, out: Path) -> None:
    from ros2_bags import T0_NS, write_joint_states

    stamps = [T0_NS + int(round(t * 1e9)) for t in log.t[:100]]
    names = list(log.motor_names)
    torque = log.effort[:100] * 0.3  # k_t of the paper robot: torques in N m
    per_message = [names] * len(stamps)
    per_message[57] = [*names[:3], "gripper"]  # message 58 carries another joint set
    write_joint_states(out / "ros2_wrong_joints.mcap", stamps, per_message, log.theta[:100], torque,
                       other_topics=())
    write_joint_states(out / "ros2_no_effort.mcap", stamps, names, log.theta[:100], [[]] * len(stamps),
                       other_topics=())
    # header.stamp 5 s before the epoch (int32 sec = -5), received at a normal log_time
    before = [s - T0_NS - 5_000_000_000 for s in stamps[:20]]
    write_joint_states(out / "ros2_negative_stamp.mcap", before, names, log.theta[:20], torque[:20],
                       other_topics=(), log_times=stamps[:20])


# ------------------------------------------------------------------------------------------ cases

def damaged_mcaps(valid: bytes) -> dict[str, bytes]:
    """valid.mcap cut at 3/5 of its length, and with one bit flipped inside its zstd chunk of messages."""
    flipped = bytearray(valid)
    flipped[len(valid) // 2] ^= 0x10
    return {"truncated.mcap": valid[: len(valid) * 3 // 5], "crc_flip.mcap": bytes(flipped)}


def generate(out: Path = HERE) -> dict[str, str]:
    """Write the corpus into ``out`` (this directory by default); returns {file name: short sha256}."""
    log = base_log()
    for old in out.iterdir():
        if old.suffix in (".mcap", ".csv", ".toml", ".bin") or old.name.startswith("empty"):
            old.unlink()

    # valid files (the base of the option/filter cases)
    write_log(log, out / "valid.mcap")
    write_log(log, out / "valid.csv")

    (out / "empty.mcap").write_bytes(b"")
    (out / "empty.csv").write_bytes(b"")
    for name, data in damaged_mcaps((out / "valid.mcap").read_bytes()).items():
        (out / name).write_bytes(data)

    msgs, ns = motor_messages(log)
    # a well-formed MCAP log of somebody else: the motors on another topic
    mcap_messages(out / "no_motor_channel.mcap", "/robot/motors", "cdpr.MotorState", "mcap_motor_state", msgs, ns)
    # message 120 has theta[2] as a string: the structural checks name message and key
    bad = [dict(m) for m in msgs]
    bad[119] = {**bad[119], "theta": [*bad[119]["theta"][:2], "0.5", bad[119]["theta"][3]]}
    mcap_messages(out / "schema_message.mcap", "/cdpr/motors", "cdpr.MotorState", "mcap_motor_state", bad, ns)
    # the first message lacks its timestamp: JSON-Schema validation names the key
    bad = [dict(m) for m in msgs]
    del bad[0]["timestamp"]
    mcap_messages(out / "schema_first.mcap", "/cdpr/motors", "cdpr.MotorState", "mcap_motor_state", bad, ns)

    lines = csv_lines(log)
    write_text(out / "missing_column.csv", drop_column(lines, "current_3"))
    write_text(out / "non_numeric.csv", edit_cell(lines, 40, "theta_2", "12.5x"))
    write_text(out / "inf.csv", edit_cell(lines, 70, "current_1", "inf"))
    # text-level variants of a short CSV (20 samples): encodings, delimiters, line endings
    short = csv_lines(log.slice(slice(0, 20)))
    (out / "utf16.csv").write_bytes(("\n".join(short) + "\n").encode("utf-16"))
    header = next(i for i, x in enumerate(short) if not x.startswith("#"))
    write_text(out / "semicolon.csv", [x.replace(",", ";") for x in short[header:]])
    write_text(out / "trailing_comma.csv", short[:header] + [x + "," for x in short[header:]])
    (out / "mac_line_endings.csv").write_bytes(("\r".join(short) + "\r").encode("utf-8"))
    theta = np.array(log.theta)
    theta[:, 1] = np.nan
    write_log(replace(log, theta=theta), out / "nan_motor.csv")
    t = np.array(log.t)
    t[[100, 101]] = t[[101, 100]]  # two samples swapped
    write_log(replace(log, t=t), out / "non_monotonic.csv")
    write_log(replace(log, theta=log.theta[:, :3], effort=log.effort[:, :3], motor_names=log.motor_names[:3]),
              out / "three_motors.csv")
    write_log(replace(log, theta=np.degrees(log.theta)), out / "degrees.csv")
    # motor 1's current jumps to 10 kA at t = 0.15 s: the filter's model is thrown out of the workspace
    effort = np.array(log.effort)
    effort[150:, 0] = 1e4
    write_log(replace(log, effort=effort), out / "diverging.csv")
    # motor 1's encoder counter wraps by 16 turns at t = 0.15 s: innovations far beyond their chi2 bound
    theta = np.array(log.theta)
    theta[150:, 0] += 16 * 2 * np.pi
    write_log(replace(log, theta=theta), out / "encoder_wrap.csv")

    # all four exit points on the line y = 0, z = 1.89 (the paper robot otherwise)
    robot = (ROOT / "cdpr_cli" / "robots" / "paper.toml").read_text(encoding="utf-8")
    robot = robot.replace("exit_point = [1.69, 1.775, 1.89]", "exit_point = [1.2, 0.0, 1.89]")
    robot = robot.replace("exit_point = [0.0, 1.775, 1.89]", "exit_point = [0.5, 0.0, 1.89]")
    (out / "collinear_robot.toml").write_text(robot, encoding="utf-8")
    # TOML has nan and inf, and the JSON Schema's bounds let them through
    robot = (ROOT / "cdpr_cli" / "robots" / "paper.toml").read_text(encoding="utf-8")
    at = robot.index("winch_radius = 0.036", robot.index('name = "motor3"'))
    (out / "nan_robot.toml").write_text(robot[:at] + "winch_radius = nan" + robot[at + 20:], encoding="utf-8")
    tuning = (ROOT / "cdpr_cli" / "tunings" / "paper.toml").read_text(encoding="utf-8")
    (out / "inf_tuning.toml").write_text(tuning.replace("omega = 10.0", "omega = inf"), encoding="utf-8")

    ros2_bags(log, out)
    files = sorted(p for p in out.iterdir() if p.is_file() and p.name not in ("generate.py",))
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()[:16] for p in files}


if __name__ == "__main__":
    for name, digest in generate().items():
        print(f"{digest}  {name}  ({(HERE / name).stat().st_size} bytes)")
