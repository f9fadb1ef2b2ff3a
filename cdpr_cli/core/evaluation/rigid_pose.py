"""A rigid platform's estimated pose and twist along a log, and their errors against a truth (issue 25 item 6).

The filter's state (:mod:`cdpr_cli.core.estimators.rigid_ekf`) is turned into the platform frame's position,
orientation (unit quaternion qw qx qy qz, or the planar angle φ), velocity and angular velocity (world frame), with
the covariance of ``[p; δφ; v; ω]`` — orientation in the tangent space, a world rotation vector (planar: δφ) —
from :func:`cdpr_cli.core.estimators.rigid_ekf.pose_sigma`. Against a truth: the per-axis errors (orientation: the
rotation vector from the true orientation to the estimate's, whose norm is the angle of R_estᵀ R_true), the NEES of
each block, and evo's APE of the SE(3) poses (Grupp, evo, ``PoseRelation.full_transformation`` and
``rotation_angle_deg``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.mechanics import rigid as rg

BLOCKS = ("position", "orientation", "velocity", "angular_velocity")


def block_slices(robot: rg.RigidRobot) -> dict[str, slice]:
    """Where each of :data:`BLOCKS` sits in ``[p; δφ; v; ω]``: (2, 1, 2, 1) planar, (3, 3, 3, 3) spatial."""
    d = robot.platform.dim
    r = 3 if robot.kind == "spatial" else 1
    return {"position": slice(0, d), "orientation": slice(d, d + r), "velocity": slice(d + r, 2 * d + r),
            "angular_velocity": slice(2 * d + r, 2 * d + 2 * r)}


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """Per sample: position (N, dim), orientation (N, 4) qw qx qy qz or (N, 1) φ, velocity (N, dim), angular
    velocity (N, 3) world or (N, 1) ω_z, and (with a covariance) the covariance of [p; δφ; v; ω] (N, m, m)."""

    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    cov: np.ndarray | None = None

    def sigma(self) -> np.ndarray:
        """1σ of [p; δφ; v; ω] per sample (N, m)."""
        return np.sqrt(np.maximum(np.diagonal(self.cov, axis1=1, axis2=2), 0.0))

    def vector(self) -> np.ndarray:
        """[p; v; ω] with the orientation left out (N, m − rot): what differences by subtraction."""
        return np.hstack([self.position, self.velocity, self.angular_velocity])


def track(robot: rg.RigidRobot, X: np.ndarray, P: np.ndarray) -> PoseTrack:
    """The pose, twist and their covariance of filter states X (N, 2s) with covariances P (N, 2s, 2s)."""
    y, C, rot = [], [], []
    for k in range(X.shape[0]):
        yk, Ck = rekf.pose_sigma(robot, X[k], P[k])
        y.append(yk)
        C.append(Ck)
        rot.append(rekf.pose_of_state(robot, X[k])[1])
    y = np.array(y)
    sl = block_slices(robot)
    return PoseTrack(y[:, sl["position"]], np.array(rot), y[:, sl["velocity"]], y[:, sl["angular_velocity"]],
                     np.array(C))


def truth_track(robot: rg.RigidRobot, position: np.ndarray, quaternion: np.ndarray, velocity: np.ndarray,
                angular_velocity: np.ndarray) -> PoseTrack:
    """A log's truth as a :class:`PoseTrack`: the platform frame's p, v (N, 3), its quaternion (N, 4) and world
    angular velocity (N, 3); on a planar platform x, y, φ = 2 atan2(q_z, q_w) and ω_z."""
    d = robot.platform.dim
    if robot.kind == "spatial":
        return PoseTrack(position[:, :d], quaternion, velocity[:, :d], angular_velocity)
    phi = 2.0 * np.arctan2(quaternion[:, 3:4], quaternion[:, :1])
    return PoseTrack(position[:, :d], phi, velocity[:, :d], angular_velocity[:, 2:3])


def fk_angular_velocity(t: np.ndarray, rot: np.ndarray, cutoff_hz: float = 15.0) -> np.ndarray:
    """The FK baseline's angular velocity, as :func:`cdpr_cli.core.kinematics.fk.fk_velocity` gives the position's:
    backward differences of the orientation (the world rotation vector from one sample to the next over Δt; Δφ/Δt
    in the plane), then the first-order low-pass at ``cutoff_hz``, at rest before the first sample."""
    from cdpr_cli.core.kinematics.fk import lowpass_first_order

    raw = np.zeros((rot.shape[0], 3 if rot.shape[1] == 4 else 1))
    raw[1:] = rg.rotation_error(rot[1:], rot[:-1]) / np.diff(t)[:, None]
    return lowpass_first_order(t, raw, cutoff_hz)


def errors(est: PoseTrack, ref: PoseTrack) -> np.ndarray:
    """[p; δφ; v; ω] of ``est`` less ``ref`` per sample (N, m); δφ the rotation from ``ref``'s orientation to
    ``est``'s (:func:`cdpr_cli.core.mechanics.rigid.rotation_error`)."""
    dphi = rg.rotation_error(est.orientation, ref.orientation)
    return np.hstack([est.position - ref.position, dphi, est.velocity - ref.velocity,
                      est.angular_velocity - ref.angular_velocity])


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """eᵀ P⁻¹ e per sample for errors (N, k) and covariances (N, k, k); NaN where e or P is not finite or P is
    singular."""
    out = np.full(err.shape[0], np.nan)
    ok = np.isfinite(err).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
    for k in np.flatnonzero(ok):
        try:
            out[k] = float(err[k] @ np.linalg.solve(cov[k], err[k]))
        except np.linalg.LinAlgError:
            pass
    return out


def quaternions(robot: rg.RigidRobot, orientation: np.ndarray) -> np.ndarray:
    """Unit quaternions qw qx qy qz (N, 4) of orientations: themselves (spatial), or about z by φ (planar)."""
    if robot.kind == "spatial":
        return orientation
    h = 0.5 * orientation[:, 0]
    z = np.zeros_like(h)
    return np.column_stack([np.cos(h), z, z, np.sin(h)])


def positions3(position: np.ndarray) -> np.ndarray:
    """Positions as x y z (N, 3): a planar platform's at z = 0."""
    return position if position.shape[1] == 3 else np.column_stack([position, np.zeros(position.shape[0])])


def ape(p_est: np.ndarray, q_est: np.ndarray, p_ref: np.ndarray, q_ref: np.ndarray) -> dict[str, np.ndarray]:
    """evo's absolute pose errors, unaligned, of poses (positions (N, 3), quaternions qw qx qy qz (N, 4)) against a
    reference: E = T_ref⁻¹ T_est; ``full_transformation`` ‖E − I‖_F and ``rotation_angle_deg`` the angle of E's
    rotation (the norm of its log), in degrees."""
    Re = rg.quat_to_matrix(q_est / np.linalg.norm(q_est, axis=1, keepdims=True))
    Rr = rg.quat_to_matrix(q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True))
    RrT = np.swapaxes(Rr, 1, 2)
    E = np.zeros((p_est.shape[0], 4, 4))
    E[:, :3, :3] = RrT @ Re
    E[:, :3, 3] = np.einsum("nij,nj->ni", RrT, p_est - p_ref)
    E[:, 3, 3] = 1.0
    full = np.linalg.norm(E - np.eye(4), axis=(1, 2))
    angle = np.linalg.norm(rg.rotation_error(q_est, q_ref), axis=1)  # the log's norm: exact at small angles
    return {"full_transformation": full, "rotation_angle_deg": np.degrees(angle)}


def stats(x: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error series: rmse, mean, median, std (population), min, max (finite samples)."""
    x = x[np.isfinite(x)]
    if not x.size:
        return dict.fromkeys(("rmse", "mean", "median", "std", "min", "max"), float("nan"))
    return {"rmse": float(np.sqrt(np.mean(x * x))), "mean": float(np.mean(x)), "median": float(np.median(x)),
            "std": float(np.std(x)), "min": float(np.min(x)), "max": float(np.max(x))}
