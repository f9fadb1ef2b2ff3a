"""Write small ROS 2 JointState bags for the tests (mcap-ros2-support's CDR writer; nothing is committed).

``write_joint_states(path, ...)`` writes one MCAP file with the ``ros2`` profile, exactly as rosbag2's
MCAP storage lays it out (``sensor_msgs/msg/JointState`` schema in ``ros2msg`` with its dependencies,
``cdr`` messages); ``write_bag_dir(dir, ...)`` adds the ``metadata.yaml`` of a rosbag2 directory.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer

HEADER_MSGDEFS = """\
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""  # the dependencies a stamped message's ros2msg schema carries after its own fields

JOINT_STATE_MSGDEF = """\
# This is a message that holds data to describe the state of a set of torque controlled joints.
std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort

""" + HEADER_MSGDEFS

STRING_MSGDEF = "string data\n"
T0_NS = 1_712_000_000_250_000_000  # a stamp in 2024, not on a second boundary


def stamp(ns: int) -> dict:
    """builtin_interfaces/Time of a nanosecond stamp."""
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def joint_state(stamp_ns: int, names: Sequence[str], position: Sequence[float], effort: Sequence[float],
                velocity: Sequence[float] = ()) -> dict:
    return {"header": {"stamp": stamp(stamp_ns), "frame_id": ""},
            "name": list(names), "position": [float(v) for v in position], "velocity": [float(v) for v in velocity],
            "effort": [float(v) for v in effort]}


def write_joint_states(path: Path, stamps_ns: Sequence[int], names: Sequence[str] | Sequence[Sequence[str]],
                       position: np.ndarray, effort: np.ndarray | Sequence, *, topic: str = "/joint_states",
                       log_times: Sequence[int] | None = None, other_topics: Sequence[str] = ("/rosout_text",),
                       extra_joint_topics: Sequence[str] = (), chunk_size: int = 1024 * 1024,
                       compression: CompressionType = CompressionType.ZSTD) -> Path:
    """One JointState message per row. ``names`` is one list for all messages or one per message;
    ``effort`` rows may be shorter (e.g. ``[]``) to build bad bags. ``log_time`` defaults to stamp + 0.3 ms."""
    path = Path(path)
    per_message = len(names) > 0 and not isinstance(names[0], str)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=compression)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF)
        txt = w.register_msgdef("std_msgs/msg/String", STRING_MSGDEF)
        for k, stamp in enumerate(stamps_ns):
            lt = int(log_times[k]) if log_times is not None else int(stamp) + 300_000
            nm = names[k] if per_message else names
            msg = joint_state(int(stamp), nm, position[k], effort[k])
            w.write_message(topic, js, msg, log_time=lt, publish_time=lt, sequence=k)
            for other in extra_joint_topics:
                w.write_message(other, js, msg, log_time=lt, publish_time=lt, sequence=k)
            if k % 50 == 0:
                for other in other_topics:
                    w.write_message(other, txt, {"data": f"sample {k}"}, log_time=lt, publish_time=lt)
        w.finish()
    return path


def write_bag_dir(directory: Path, stamps_ns: Sequence[int], names, position, effort, **kw) -> Path:
    """A rosbag2 directory: ``metadata.yaml`` + ``<name>_0.mcap``."""
    directory = Path(directory)
    directory.mkdir()
    data = write_joint_states(directory / f"{directory.name}_0.mcap", stamps_ns, names, position, effort, **kw)
    topic = kw.get("topic", "/joint_states")
    n = len(stamps_ns)
    info = {"rosbag2_bagfile_information": {
        "version": 5, "storage_identifier": "mcap",
        "duration": {"nanoseconds": int(stamps_ns[-1] - stamps_ns[0])},
        "starting_time": {"nanoseconds_since_epoch": int(min(stamps_ns))},
        "message_count": n,
        "topics_with_message_count": [{"topic_metadata": {
            "name": topic, "type": "sensor_msgs/msg/JointState", "serialization_format": "cdr",
            "offered_qos_profiles": ""}, "message_count": n}],
        "compression_format": "", "compression_mode": "",
        "relative_file_paths": [data.name],
        "files": [{"path": data.name, "starting_time": {"nanoseconds_since_epoch": int(min(stamps_ns))},
                   "duration": {"nanoseconds": int(stamps_ns[-1] - stamps_ns[0])}, "message_count": n}],
    }}
    (directory / "metadata.yaml").write_text(yaml.safe_dump(info, sort_keys=False), encoding="utf-8")
    return directory
