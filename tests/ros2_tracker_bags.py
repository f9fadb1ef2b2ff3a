"""ROS 2 bags of a robot log plus a tracker topic (geometry_msgs PointStamped / PoseStamped /
TransformStamped) for the reference tests, written with mcap-ros2-support as rosbag2's MCAP storage does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer
from ros2_bags import HEADER_MSGDEFS, JOINT_STATE_MSGDEF, joint_state, stamp

_POINT = """
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
"""
_QUAT = """
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""
_VECTOR3 = """
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""
MSGDEFS = {
    "geometry_msgs/msg/PointStamped": "std_msgs/Header header\ngeometry_msgs/Point point\n\n" + HEADER_MSGDEFS + _POINT,
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n\n" + HEADER_MSGDEFS
    + "\n================================================================================\nMSG: geometry_msgs/Pose\n"
      "Point position\nQuaternion orientation\n" + _POINT + _QUAT,
    "geometry_msgs/msg/TransformStamped": "std_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/Transform transform\n\n" + HEADER_MSGDEFS
    + "\n================================================================================\n"
      "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n" + _VECTOR3 + _QUAT,
}


def tracker_message(kind: str, ns: int, p, q=None) -> dict:
    """One tracker message at ``ns`` of position ``p`` and orientation ``q`` (qw qx qy qz; None: the identity)."""
    header = {"stamp": stamp(ns), "frame_id": "tracker"}
    xyz = {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
    w, x, y, z = (1.0, 0.0, 0.0, 0.0) if q is None else map(float, q)
    quat = {"x": x, "y": y, "z": z, "w": w}
    if kind == "geometry_msgs/msg/PointStamped":
        return {"header": header, "point": xyz}
    if kind == "geometry_msgs/msg/PoseStamped":
        return {"header": header, "pose": {"position": xyz, "orientation": quat}}
    return {"header": header, "child_frame_id": "ee", "transform": {"translation": xyz, "rotation": quat}}


def write_robot_and_tracker(path: Path, log_stamps_ns, names, position, effort, ref_stamps_ns, ref_p, *,
                            kind: str = "geometry_msgs/msg/PoseStamped", topic: str = "/tracker/pose",
                            ref_q=None) -> Path:
    """One MCAP (ros2 profile): /joint_states (JointState) and ``topic`` of ``kind``, interleaved by time
    (``ref_q``: the tracker's orientations qw qx qy qz, None: the identity)."""
    path = Path(path)
    events = [(int(s), 0, k) for k, s in enumerate(log_stamps_ns)] + [(int(s), 1, k) for k, s in
                                                                       enumerate(ref_stamps_ns)]
    events.sort()
    with open(path, "wb") as fh:
        w = Writer(fh)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF)
        tk = w.register_msgdef(kind, MSGDEFS[kind])
        for ns, which, k in events:
            lt = ns + 300_000
            if which == 0:
                w.write_message("/joint_states", js, joint_state(ns, names, position[k], effort[k]), log_time=lt,
                                publish_time=lt, sequence=k)
            else:
                w.write_message(topic, tk, tracker_message(kind, ns, np.asarray(ref_p)[k],
                                                                None if ref_q is None else ref_q[k]), log_time=lt,
                                publish_time=lt, sequence=k)
        w.finish()
    return path
