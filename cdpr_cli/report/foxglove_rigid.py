"""estimate.mcap's 3D scene of a rigid platform (issue 25 item 6): :class:`~cdpr_cli.report.foxglove_scene.
FoxgloveScene`'s topics with the platform's orientation.

At the display rate (:data:`~cdpr_cli.report.foxglove_scene.DISPLAY_HZ`):

* ``/cdpr/pose`` — ``geometry_msgs/msg/PoseStamped``: the platform frame's position and its estimated quaternion;
* ``/cdpr/tf`` — ``foxglove.FrameTransform`` world → :data:`~cdpr_cli.report.foxglove_scene.END_EFFECTOR` (the
  platform frame), translation and rotation of the estimate;
* ``/cdpr/scene`` — once, the robot's frame, exit points and cable names (as a point mass's) and the platform body
  locked to its frame (its attachment points, a line loop through them, a line from each to the frame's origin);
  per display frame the cables, each from its exit point to its attachment point in the world, p + R a_i.

A planar platform is drawn in the z = 0 plane, turned about z by φ.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from cdpr_cli.core.mechanics.rigid import quat_to_matrix
from cdpr_cli.report.foxglove_scene import END_EFFECTOR, WORLD, FoxgloveScene, encode_poses


def _xyz(a: np.ndarray) -> np.ndarray:
    """Points (k, 2 or 3) as x y z, a planar robot's at z = 0."""
    a = np.asarray(a, dtype=float)
    return a if a.shape[1] == 3 else np.column_stack([a, np.zeros(a.shape[0])])


def world_attachments(position: np.ndarray, quaternion: np.ndarray, attachments: np.ndarray) -> np.ndarray:
    """The attachment points in the world (m, n, 3): p + R(q) a_i for positions (m, 3), quaternions qw qx qy qz
    (m, 4) and attachment points in the platform frame (n, 3)."""
    R = quat_to_matrix(quaternion / np.linalg.norm(quaternion, axis=1, keepdims=True))
    return position[:, None, :] + np.einsum("mij,nj->mni", R, attachments)


class RigidScene(FoxgloveScene):
    """The display-rate topics of a rigid platform's estimate.mcap in the SDK context ``ctx`` (module docstring):
    ``exit_points`` (n, 2 or 3) in the world, ``attachments`` (n, 2 or 3) in the platform frame."""

    def __init__(self, ctx, exit_points: np.ndarray, cable_names: list[str], attachments: np.ndarray,  # noqa: ANN001 - a foxglove.Context
                 t0: float) -> None:
        super().__init__(ctx, _xyz(exit_points), cable_names, t0)
        self.attach = _xyz(attachments)

    def _static(self, ns: int) -> None:
        """The point mass's static scene (frame, exit points, names, a sphere at the platform frame's origin) and
        the platform body, locked to the platform frame."""
        super()._static(ns)
        fm = self.fm
        pts = [fm.Point3(x=x, y=y, z=z) for x, y, z in self.attach.tolist()]
        n = len(pts)
        body = fm.Color(r=0.2, g=0.45, b=1.0, a=1.0)
        loop = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.008, points=pts, color=body)
        spokes = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.004,
                                  points=[*pts, fm.Point3(x=0.0, y=0.0, z=0.0)],
                                  indices=[i for c in range(n) for i in (c, n)], color=body)
        size = fm.Vector3(x=0.025, y=0.025, z=0.025)
        balls = [fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=self._ident),
                                    size=size, color=body) for x, y, z in self.attach.tolist()]
        entity = fm.SceneEntity(timestamp=self._stamp(ns), frame_id=END_EFFECTOR, id="platform", frame_locked=True,
                                lines=[loop, spokes], spheres=balls)
        self.scene.base.log(fm.SceneUpdate(entities=[entity]).encode(), ns)

    def add_poses(self, t: np.ndarray, stamps_ns: np.ndarray, position: np.ndarray, quaternion: np.ndarray) -> None:
        """The display frames among samples ``t`` (MCAP times ``stamps_ns``) of the poses ``position`` (N, 3) and
        ``quaternion`` (N, 4, qw qx qy qz); samples with a non-finite pose are not drawn."""
        rows = self.clock.pick(t)
        rows = rows[np.isfinite(position[rows]).all(axis=1) & np.isfinite(quaternion[rows]).all(axis=1)]
        if not rows.size:
            return
        fm = self.fm
        stamps = np.asarray(stamps_ns, dtype=np.int64)[rows]
        p, q = np.asarray(position, float)[rows], np.asarray(quaternion, float)[rows]
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        if not self.static_done:
            self._static(int(stamps[0]))
            self.static_done = True
        ns = stamps.tolist()
        deque(map(self.pose.base.log, encode_poses(stamps, p, q_xyzw=q[:, [1, 2, 3, 0]]), ns), maxlen=0)
        ends = world_attachments(p, q, self.attach)
        n = len(self._exit_pts)
        for k, stamp in enumerate(ns):
            ts = self._stamp(stamp)
            (w, x, y, z), (px, py, pz) = q[k].tolist(), p[k].tolist()
            tf = fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=END_EFFECTOR,
                                   translation=fm.Vector3(x=px, y=py, z=pz),
                                   rotation=fm.Quaternion(x=x, y=y, z=z, w=w))
            self.tf.base.log(tf.encode(), stamp)
            cables = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.006,
                                      points=[*self._exit_pts, *(fm.Point3(x=a, y=b, z=c)
                                                                 for a, b, c in ends[k].tolist())],
                                      indices=[i for c in range(n) for i in (c, n + c)], color=self._cable_colour)
            scene = fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=ts, frame_id=WORLD, id="robot",
                                                            lines=[cables])])
            self.scene.base.log(scene.encode(), stamp)
        self.frames += len(rows)
