"""estimate.mcap's topics for Foxglove's 3D panel and for ROS users, and the Foxglove layout beside it.

Beside ``/cdpr/estimate`` (every number of every sample), at a display rate (:data:`DISPLAY_HZ`: the
first sample of each 1/DISPLAY_HZ interval of the log's time, every sample of a slower log):

* ``/cdpr/pose`` — ``geometry_msgs/msg/PoseStamped`` in ROS 2 CDR, ``header.frame_id`` :data:`WORLD`, the
  estimated end-effector position (identity orientation: the end effector is a point mass);
* ``/cdpr/tf`` — ``foxglove.FrameTransform`` :data:`WORLD` → :data:`END_EFFECTOR`, the same position;
* ``/cdpr/scene`` — ``foxglove.SceneUpdate``: once, the frame (the box spanned by the exit points and the
  floor z = 0; the paper's robot has its exit points at the upper vertices), the exit points with the
  cable names and the end effector (a sphere locked to its frame: the transforms move it); per display
  frame the cables (exit point → end effector) and the 2σ position ellipsoid (:func:`ellipsoids`).

The foxglove.* messages are the SDK's own schema types (protobuf, Foxglove's published schemas), in the bytes
the SDK's encoder gives: each layout of a message (the lengths of its stamp's varints) is encoded by the SDK
once and the frames' numbers are then written into copies of those bytes a block at a time
(:class:`PatchedMessages`; a frame with a double the encoder would leave out, an exact 0.0, is the SDK's own
encoding). The pose messages are encoded a block at a time by numpy (:func:`encode_poses`), the bytes
mcap_ros2's CDR encoder gives for each (tests/test_foxglove_scene.py checks both bit for bit), because that
encoder builds each message in Python, which costs more than a whole display frame (benchmarks/RESULTS.md,
"MCAP writing").
"""

from __future__ import annotations

import json
import struct
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

WORLD, END_EFFECTOR = "world", "end_effector"
DISPLAY_HZ = 50.0  # display frames per second of log time (the 3D topics; /cdpr/estimate keeps every sample)
SIGMA_K = 2.0  # the ellipsoid's semi-axes are SIGMA_K standard deviations
ESTIMATE_TOPIC = "/cdpr/estimate"
POSE_TOPIC, TF_TOPIC, SCENE_TOPIC = "/cdpr/pose", "/cdpr/tf", "/cdpr/scene"
POSE_SCHEMA = "geometry_msgs/msg/PoseStamped"
# the ros2msg text of geometry_msgs/msg/PoseStamped with its dependencies, as ROS 2 bags store it
POSE_DEFINITION = "\n".join([
    "std_msgs/Header header", "geometry_msgs/Pose pose", "=" * 80, "MSG: std_msgs/Header",
    "builtin_interfaces/Time stamp", "string frame_id", "=" * 80, "MSG: builtin_interfaces/Time", "int32 sec",
    "uint32 nanosec", "=" * 80, "MSG: geometry_msgs/Pose", "Point position", "Quaternion orientation", "=" * 80,
    "MSG: geometry_msgs/Point", "float64 x", "float64 y", "float64 z", "=" * 80, "MSG: geometry_msgs/Quaternion",
    "float64 x 0", "float64 y 0", "float64 z 0", "float64 w 1", ""])
LAYOUT_FILE = "estimate.layout.json"
_INT32_MAX = 2**31 - 1


def pose_dtype(frame_id: str) -> np.dtype:
    """The CDR bytes of a PoseStamped with ``frame_id``: the encapsulation header (little-endian plain CDR),
    stamp (int32 sec, uint32 nanosec), frame_id (uint32 length with its NUL, the bytes, the NUL), padding to
    8 bytes from the header's end, then position x y z and orientation x y z w as float64."""
    name = frame_id.encode("utf-8") + b"\0"
    at = 4 + 12 + len(name)  # after the header, sec, nanosec, length and the string
    first = 4 + -(-(at - 4) // 8) * 8
    return np.dtype({"names": ["cdr", "sec", "nanosec", "length", "frame_id", "pose"],
                     "formats": ["V4", "<i4", "<u4", "<u4", f"V{len(name)}", ("<f8", (7,))],
                     "offsets": [0, 4, 8, 12, 16, first], "itemsize": first + 56})


def encode_poses(stamps_ns: np.ndarray, p: np.ndarray, frame_id: str = WORLD,
                 q_xyzw: np.ndarray | None = None) -> list[bytes]:
    """One PoseStamped (CDR) per row: header.stamp ``stamps_ns`` (ns since the epoch), position ``p``
    (k, 3), orientation ``q_xyzw`` (k, 4: x y z w; None: the identity, a point mass)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if stamps.size and int(stamps.max()) // 10**9 > _INT32_MAX:
        from cdpr_cli.errors import InputError

        raise InputError("a stamp past 2038-01-19 does not fit builtin_interfaces/Time's int32 seconds")
    dt = pose_dtype(frame_id)
    rows = np.zeros(len(stamps), dt)
    rows["cdr"] = np.void(b"\x00\x01\x00\x00")
    rows["sec"], rows["nanosec"] = stamps // 10**9, stamps % 10**9
    rows["length"] = len(frame_id.encode("utf-8")) + 1
    rows["frame_id"] = np.void(frame_id.encode("utf-8") + b"\0")
    rows["pose"][:, :3], rows["pose"][:, 6] = p, 1.0
    if q_xyzw is not None:
        rows["pose"][:, 3:] = q_xyzw
    return rows.view(f"V{dt.itemsize}").tolist()


def varint_lengths(v: np.ndarray) -> np.ndarray:
    """Bytes of protobuf's varint of each non-negative ``v`` (int64), 0 for 0 (proto3 leaves a zero field out)."""
    v = np.asarray(v, dtype=np.int64)
    n = (v != 0).astype(np.int64)
    for j in range(1, 10):
        n += v >= (1 << (7 * j)) if 7 * j < 63 else 0
    return n


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _timestamp_field(sec: int, nsec: int) -> bytes:
    """Field 1 (a google.protobuf.Timestamp, as foxglove's messages hold their stamp) as protobuf encodes it."""
    body = (b"\x08" + _varint(sec) if sec else b"") + (b"\x10" + _varint(nsec) if nsec else b"")
    return b"\x0a" + _varint(len(body)) + body


# the doubles a layout is encoded with, to find where each frame's numbers go: far from any number drawn
_SENTINELS = [float.fromhex(f"0x1.{j + 1:x}a5c3e9f0b7d1p-913") for j in range(32)]


class PatchedMessages:
    """Protobuf messages of one kind, as the SDK encodes them, a block of frames at a time.

    ``build(timestamp, values)`` makes the SDK message of a frame (a foxglove Timestamp, ``width`` floats) whose
    only varying parts are its stamp (field 1) and those doubles. Protobuf writes a double as a tag and 8 bytes
    (left out when 0.0) and the stamp's seconds and nanoseconds as varints, so the frames whose stamps' varints
    have the same lengths have one layout: it is encoded by the SDK once, with sentinel doubles that show where
    each value goes (and checked against the SDK's own bytes of a real frame), then copied for each frame and
    the frame's stamp and values written in. Frames with a 0.0 among their values, or a layout that cannot be
    found so, are encoded by the SDK frame by frame.
    """

    def __init__(self, build: Callable, width: int) -> None:
        from foxglove.messages import Timestamp

        self.build, self.width, self.Timestamp = build, width, Timestamp
        self.layouts: dict[tuple[int, int], tuple | None] = {}

    def _sdk(self, sec: int, nsec: int, values: list[float]) -> bytes:
        return self.build(self.Timestamp(sec=sec, nsec=nsec), values).encode()

    def _layout(self, sec: int, nsec: int, values: list[float]):  # noqa: ANN202 - (template, stamp at, doubles at)
        """The layout of frames stamped like (``sec``, ``nsec``): its bytes, where the stamp's varints start and
        where each value goes (a value may appear more than once); None when not found unambiguously."""
        sent = _SENTINELS[: self.width]
        tmpl = self._sdk(sec, nsec, sent)
        stamp = _timestamp_field(sec, nsec)
        if len(stamp) < 4 or tmpl.count(stamp) != 1:
            return None
        at = []
        for v in sent:
            pat = struct.pack("<d", v)
            hits, i = [], tmpl.find(pat)
            while i >= 0:
                hits.append(i)
                i = tmpl.find(pat, i + 1)
            if not hits:
                return None
            at.append(hits)
        lay = (np.frombuffer(tmpl, dtype=np.uint8).copy(), tmpl.index(stamp) + 2, at)
        real = self._sdk(sec, nsec, values)
        if self._fill(lay, np.array([sec]), np.array([nsec]), np.array([values], dtype=float))[0] != real:
            return None
        return lay

    @staticmethod
    def _fill(lay, sec: np.ndarray, nsec: np.ndarray, values: np.ndarray) -> list[bytes]:  # noqa: ANN001
        tmpl, at, where = lay
        g, L = values.shape[0], tmpl.size
        buf = np.empty((g, L), dtype=np.uint8)
        buf[:] = tmpl
        for v in (sec, nsec):
            n = int(varint_lengths(v[:1])[0])
            if n:
                at += 1  # the field's tag
                for b in range(n):
                    buf[:, at + b] = ((v >> (7 * b)) & 0x7F) | (0x80 if b < n - 1 else 0)
                at += n
        for j, hits in enumerate(where):
            for o in hits:
                np.ndarray((g,), dtype="<f8", buffer=buf, offset=o, strides=(L,))[:] = values[:, j]
        return buf.view(f"V{L}").ravel().tolist()

    def encode(self, stamps_ns: np.ndarray, values: np.ndarray) -> list[bytes]:
        """The message of each frame: stamps (ns since the epoch, (k,)) and values (k, ``width``)."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        values = np.asarray(values, dtype=float)
        sec, nsec = stamps // 1_000_000_000, stamps % 1_000_000_000
        out: list = [None] * stamps.size
        patched = (values != 0.0).all(axis=1)
        key = varint_lengths(sec) * 16 + varint_lengths(nsec)
        for kv in np.unique(key[patched]).tolist():
            idx = np.flatnonzero(patched & (key == kv))
            i0 = int(idx[0])
            lk = (kv >> 4, kv & 15)
            if lk not in self.layouts:
                self.layouts[lk] = self._layout(int(sec[i0]), int(nsec[i0]), values[i0].tolist())
            lay = self.layouts[lk]
            if lay is None:
                patched[idx] = False
                continue
            msgs = self._fill(lay, sec[idx], nsec[idx], values[idx])
            if idx.size == stamps.size:
                return msgs
            for i, m in zip(idx.tolist(), msgs, strict=True):
                out[i] = m
        for i in np.flatnonzero(~patched).tolist():
            out[i] = self._sdk(int(sec[i]), int(nsec[i]), values[i].tolist())
        return out


def ellipsoids(cov: np.ndarray, k: float = SIGMA_K) -> tuple[np.ndarray, np.ndarray]:
    """The kσ ellipsoids of position covariances ``cov`` (m, 3, 3): orientation quaternions (m, 4; x y z w)
    and semi-axes (m, 3; k·sqrt of the eigenvalues, along the quaternion's x, y, z axes).

    P = V diag(λ) Vᵀ (numpy's eigh); V, made a rotation (det +1) by flipping its last column where needed,
    takes the ellipsoid's own axes to the world's. Round-off negative eigenvalues count as 0.
    """
    from scipy.spatial.transform import Rotation

    lam, V = np.linalg.eigh(np.asarray(cov, dtype=float))
    V[np.linalg.det(V) < 0, :, 2] *= -1.0
    return Rotation.from_matrix(V).as_quat(), k * np.sqrt(np.clip(lam, 0.0, None))


def frame_edges(exit_points: np.ndarray) -> np.ndarray:
    """The 12 edges (24 points, LINE_LIST order) of the axis-aligned box spanning the exit points and the
    floor z = 0."""
    a = np.asarray(exit_points, dtype=float)
    lo, hi = a.min(axis=0), a.max(axis=0)
    lo[2], hi[2] = min(lo[2], 0.0), max(hi[2], 0.0)
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1)
                        for k in (0, 1)])
    edges = [(c, c | bit) for c in range(8) for bit in (1, 2, 4) if not c & bit]  # corners differ in one axis
    return np.array([corners[i] for e in edges for i in e])


class DisplayClock:
    """Which samples are display frames: the first of each 1/``hz`` interval of the log's time since ``t0``,
    decided part by part (the state is the last interval seen)."""

    def __init__(self, t0: float, hz: float = DISPLAY_HZ) -> None:
        self.t0, self.hz, self.last = float(t0), float(hz), None

    def pick(self, t: np.ndarray) -> np.ndarray:
        """The indices into ``t`` (the next samples of the log, in order) that are display frames."""
        t = np.asarray(t, dtype=float)
        if not t.size:
            return np.zeros(0, dtype=np.int64)
        # (+1e-6 of an interval: a sample on an interval's start, k/hz, stays in it despite round-off in t)
        bins = np.floor((t - self.t0) * self.hz + 1e-6).astype(np.int64)
        prev = bins[0] - 1 if self.last is None else self.last
        self.last = int(bins[-1])
        return np.flatnonzero(np.diff(bins, prepend=prev) > 0)


class FoxgloveScene:
    """The display-rate topics of an estimate.mcap, logged into the SDK context ``ctx`` beside the estimate.

    ``exit_points`` (n, 3) and ``cable_names`` draw the robot; ``t0`` is the log's first time (s) from which
    display frames are counted. :meth:`add` takes each part of the estimate in order.
    """

    def __init__(self, ctx, exit_points: np.ndarray, cable_names: list[str], t0: float,  # noqa: ANN001 - a foxglove.Context
                 hz: float = DISPLAY_HZ) -> None:
        import foxglove
        from foxglove import messages as fm

        self.fm = fm
        self.exits = np.asarray(exit_points, dtype=float)
        self.names = list(cable_names)
        self.clock = DisplayClock(t0, hz)
        self.pose = foxglove.Channel(POSE_TOPIC, message_encoding="cdr", context=ctx,
                                     schema=foxglove.Schema(name=POSE_SCHEMA, encoding="ros2msg",
                                                            data=POSE_DEFINITION.encode("utf-8")))
        # the SDK's schema types, encoded by the SDK and logged as bytes: its typed channels' log costs more a
        # message than encode() and the raw log together (benchmarks/RESULTS.md, "MCAP writing")
        self.tf, self.scene = (foxglove.Channel(topic, message_encoding="protobuf", context=ctx,
                                                schema=cls.get_schema())
                               for topic, cls in ((TF_TOPIC, fm.FrameTransform), (SCENE_TOPIC, fm.SceneUpdate)))
        self.static_done = False
        self.frames = 0
        self.ellipsoid_frames = 0
        # the objects every frame shares (the SDK's messages are immutable)
        self._exit_pts = [fm.Point3(x=x, y=y, z=z) for x, y, z in self.exits.tolist()]
        self._ident = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        self._cable_colour = fm.Color(r=0.95, g=0.65, b=0.1, a=1.0)
        self._ee_colour = fm.Color(r=0.2, g=0.45, b=1.0, a=1.0)
        self._ell_colour = fm.Color(r=1.0, g=0.25, b=0.2, a=0.35)
        self._ee_size = fm.Vector3(x=0.03, y=0.03, z=0.03)
        self._tf_msgs = PatchedMessages(self._transform, 3)
        self._scene_msgs = {3: PatchedMessages(self._robot, 3), 10: PatchedMessages(self._robot, 10)}

    def _transform(self, ts, v: list[float]):  # noqa: ANN001, ANN202 - a Timestamp; a FrameTransform
        """The frame's transform world → end effector: the estimated position ``v`` (x, y, z)."""
        fm = self.fm
        return fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=END_EFFECTOR,
                                 translation=fm.Vector3(x=v[0], y=v[1], z=v[2]), rotation=self._ident)

    def _robot(self, ts, v: list[float]):  # noqa: ANN001, ANN202 - a Timestamp; a SceneUpdate
        """The frame's scene entity ``robot``: the cables (LINE_LIST: exit point c → the end effector, point n) to
        the position v[:3], and, when ``v`` goes on (qx, qy, qz, qw, then the diameters SpherePrimitive.size
        holds), the ellipsoid about it."""
        fm = self.fm
        x, y, z = v[:3]
        n = len(self._exit_pts)
        cables = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.006,
                                  points=[*self._exit_pts, fm.Point3(x=x, y=y, z=z)],
                                  indices=[i for c in range(n) for i in (c, n)], color=self._cable_colour)
        spheres = []
        if len(v) > 3:
            qx, qy, qz, qw, a, b, c = v[3:]
            spheres = [fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z),
                                                       orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw)),
                                          size=fm.Vector3(x=a, y=b, z=c), color=self._ell_colour)]
        return fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=ts, frame_id=WORLD, id="robot", lines=[cables],
                                                       spheres=spheres)])

    def _stamp(self, ns: int):  # noqa: ANN202 - a foxglove Timestamp
        return self.fm.Timestamp(sec=ns // 10**9, nsec=ns % 10**9)

    def _static(self, ns: int) -> None:
        """Once (no lifetime: they stay): the frame's edges, the exit points and the cable names; the end
        effector, a sphere locked to its frame (so the transforms move it)."""
        fm = self.fm
        grey = fm.Color(r=0.6, g=0.6, b=0.6, a=1.0)
        edges = [fm.Point3(x=x, y=y, z=z) for x, y, z in frame_edges(self.exits).tolist()]
        size = fm.Vector3(x=0.04, y=0.04, z=0.04)
        spheres = [fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=self._ident),
                                      size=size, color=self._cable_colour) for x, y, z in self.exits.tolist()]
        texts = [fm.TextPrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z + 0.08), orientation=self._ident),
                                  billboard=True, font_size=14.0, scale_invariant=True, color=grey, text=name)
                 for (x, y, z), name in zip(self.exits.tolist(), self.names, strict=True)]
        ts = self._stamp(ns)
        frame = fm.SceneEntity(timestamp=ts, frame_id=WORLD, id="frame",
                               lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.01,
                                                       points=edges, color=grey)],
                               spheres=spheres, texts=texts)
        origin = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=self._ident)
        ee = fm.SceneEntity(timestamp=ts, frame_id=END_EFFECTOR, id="end_effector", frame_locked=True,
                            spheres=[fm.SpherePrimitive(pose=origin, size=self._ee_size, color=self._ee_colour)])
        self.scene.base.log(fm.SceneUpdate(entities=[frame, ee]).encode(), ns)

    def add(self, t: np.ndarray, stamps_ns: np.ndarray, xyz, pos_cov=None) -> None:  # noqa: ANN001
        """The display frames among samples ``t`` (their MCAP times ``stamps_ns``, positions ``xyz``: the x, y
        and z columns, each (m,)); ``pos_cov(rows)``, when given, returns the position covariances (k, 3, 3)
        of those rows (the ellipsoid is left out of frames without one: never drawn from a guess)."""
        rows = self.clock.pick(t)
        if not rows.size:
            return
        stamps = np.asarray(stamps_ns, dtype=np.int64)[rows]
        pos = np.column_stack([np.asarray(c, dtype=float)[rows] for c in xyz])
        if not self.static_done:
            self._static(int(stamps[0]))
            self.static_done = True
        drawn = np.zeros(len(rows), dtype=bool)  # the frames with an ellipsoid
        scene: list = [None] * len(rows)
        if pos_cov is not None:
            cov = np.asarray(pos_cov(rows), dtype=float)
            ok = np.flatnonzero(np.isfinite(cov).all(axis=(1, 2)))
            if ok.size:
                drawn[ok] = True
                quats, radii = ellipsoids(cov[ok])
                msgs = self._scene_msgs[10].encode(stamps[ok], np.hstack([pos[ok], quats, 2.0 * radii]))
                if ok.size == len(rows):
                    scene = msgs
                else:
                    for i, m in zip(ok.tolist(), msgs, strict=True):
                        scene[i] = m
        bare = np.flatnonzero(~drawn)
        if bare.size:
            msgs = self._scene_msgs[3].encode(stamps[bare], pos[bare])
            if bare.size == len(rows):
                scene = msgs
            else:
                for i, m in zip(bare.tolist(), msgs, strict=True):
                    scene[i] = m
        ns = stamps.tolist()
        # each channel's messages through the SDK's log in one map (no Python frame a message)
        deque(map(self.pose.base.log, encode_poses(stamps, pos), ns), maxlen=0)
        deque(map(self.tf.base.log, self._tf_msgs.encode(stamps, pos), ns), maxlen=0)
        deque(map(self.scene.base.log, scene, ns), maxlen=0)
        self.frames += len(rows)
        self.ellipsoid_frames += int(np.count_nonzero(drawn))

    def close(self) -> None:
        for ch in (self.pose, self.tf, self.scene):
            ch.close()


def layout(exit_points: np.ndarray) -> dict:
    """The Foxglove layout written beside estimate.mcap (:data:`LAYOUT_FILE`): a 3D panel of the scene and
    the pose, and plots of ``/cdpr/estimate``'s position, its σ and the NIS.

    The document is Foxglove's layout file (what its "Import from file…" loads and "Export…" writes:
    ``configById``, the ``layout`` split tree, ``globalVariables``, ``userNodes``, ``playbackConfig``); the
    panels' configurations are built with foxglove-sdk's layout types (``foxglove.layouts``).
    """
    import foxglove.layouts as fl

    a = np.asarray(exit_points, dtype=float)
    centre = ((a.min(axis=0) + a.max(axis=0)) / 2.0).tolist()
    centre[2] = float(max(a[:, 2].max(), 0.0)) / 2.0
    span = float(np.ptp(np.vstack([a, np.zeros((1, 3))]), axis=0).max())
    three = fl.ThreeDeeConfig(
        follow_tf=WORLD, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=2.5 * span, perspective=True, phi=60.0, theta_offset=45.0,
                                            target_offset=tuple(centre), fovy=45.0, near=0.01, far=1000.0),
        topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                POSE_TOPIC: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.25)},
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=WORLD, size=max(2.0, 2 * span),
                                                          divisions=max(2, round(2 * span / 0.25)),
                                                          position=(centre[0], centre[1], 0.0),
                                                          instance_id="grid", label="Grid")},
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=True, axis_size=0.15)))

    def plot(title: str, field: str, labels: list[str], unit: str) -> dict:
        paths = [fl.PlotSeries(value=f"{ESTIMATE_TOPIC}.{field}" + (f"[{i}]" if len(labels) > 1 else ""),
                               label=label, enabled=True, timestamp_method="receiveTime")
                 for i, label in enumerate(labels)]
        return json.loads(fl.PlotConfig(paths=paths, show_legend=True, legend_display="floating",
                                        x_axis_val="timestamp", y_axis_label=unit, is_synced=True).to_json()) | {
            "foxglovePanelTitle": title}

    configs = {"3D!cdpr": json.loads(three.to_json()),
               "Plot!position": plot("position", "p", ["x", "y", "z"], "m"),
               "Plot!sigma": plot("position σ", "sigma_p", ["σx", "σy", "σz"], "m"),
               "Plot!nis": plot("NIS", "nis", ["NIS"], "NIS (χ², dof = angles observed)")}
    tree = {"direction": "row", "splitPercentage": 60, "first": "3D!cdpr",
            "second": {"direction": "column", "splitPercentage": 34, "first": "Plot!position",
                       "second": {"direction": "column", "splitPercentage": 50, "first": "Plot!sigma",
                                  "second": "Plot!nis"}}}
    return {"configById": configs, "layout": tree, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0}}


def write_layout(path: Path, exit_points: np.ndarray) -> None:
    """:func:`layout` as JSON at ``path``."""
    Path(path).write_text(json.dumps(layout(exit_points), indent=2, allow_nan=False) + "\n", encoding="utf-8")
