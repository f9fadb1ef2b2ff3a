"""APE and RPE of SE(3) poses with evo's pose relations (Grupp, evo: ``evo.core.metrics``), for a rigid platform's
estimate against a measured reference with orientation.

* :func:`slerp` — evo's orientation interpolation at the association (``PoseTrajectory3D.interpolate``:
  ``transformations.quaternion_slerp``, the short way round), positions being linear
  (:meth:`cdpr_cli.core.evaluation.reference.Association.interpolate`);
* :func:`poses` — 4×4 SE(3) matrices of positions and quaternions, aligned (``T' = S T``, evo's
  ``PoseTrajectory3D.align``: the Umeyama transform multiplied on the left);
* :func:`ape` — E_i = T_ref,i⁻¹ T_est,i (evo's ``APE``); :func:`rpe` — E_ij = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j), Q the
  reference and P the estimate (evo's ``RPE``, ``lie.relative_se3``);
* :func:`relations` — each error matrix measured as :data:`RELATIONS`: ``translation_part`` ‖t(E)‖,
  ``rotation_angle_rad``/``_deg`` |log R(E)| (the rotation vector's norm, as evo's ``so3_log_angle``),
  ``full_transformation`` ‖E − I‖_F.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

RELATIONS = ("translation_part", "rotation_angle_deg", "rotation_angle_rad", "full_transformation")
_EPS = np.finfo(float).eps * 4.0  # transformations.py's _EPS: q0 itself when the two are this close


def unit(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) scaled to unit length (evo normalises what it reads)."""
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation q0 → q1 at fractions ``w`` (N,) of quaternions (N, 4) qw qx qy qz, the short
    way round: evo's ``quaternion_slerp(q0, q1, w)`` per row (q0 at w = 0 and when the two agree, q1 at w = 1)."""
    q0, q1 = unit(q0), unit(q1).copy()
    w = np.asarray(w, dtype=float)
    d = np.einsum("ij,ij->i", q0, q1)
    flip = d < 0.0
    q1[flip] *= -1.0
    d = np.abs(d)
    angle = np.arccos(np.clip(d, -1.0, 1.0))
    same = (np.abs(d - 1.0) < _EPS) | (angle < _EPS)
    safe = np.where(same, 1.0, angle)
    isin = 1.0 / np.sin(safe)
    a = (np.sin((1.0 - w) * safe) * isin)[:, None]
    b = (np.sin(w * safe) * isin)[:, None]
    out = a * q0 + b * q1
    out = np.where((same | (w == 0.0))[:, None], q0, out)
    return np.where((~same & (w == 1.0))[:, None], q1, out)


def poses(p: np.ndarray, q: np.ndarray, R: np.ndarray | None = None, t: np.ndarray | None = None,
          scale: float = 1.0) -> np.ndarray:
    """SE(3) matrices (N, 4, 4) of positions (N, 3) and quaternions (N, 4) qw qx qy qz, multiplied on the left by
    the alignment [R t] (positions ``scale · R p + t``, rotations ``R R_i``: evo's ``align``) when given."""
    T = np.zeros((p.shape[0], 4, 4))
    T[:, :3, :3] = Rotation.from_quat(unit(q)[:, [1, 2, 3, 0]]).as_matrix()
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    if R is not None:
        T[:, :3, :3] = R @ T[:, :3, :3]
        T[:, :3, 3] = scale * (p @ R.T) + t
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """The inverses of SE(3) matrices (N, 4, 4): [Rᵀ, −Rᵀ t]."""
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def ape(T_est: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """evo's APE error matrices E_i = T_ref,i⁻¹ T_est,i (N, 4, 4)."""
    return inverse(T_ref) @ T_est


def rpe(T_est: np.ndarray, T_ref: np.ndarray, pairs: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """evo's RPE error matrices of index pairs (i, j): E_ij = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j), Q = ``T_ref``,
    P = ``T_est``."""
    i, j = pairs
    rel_ref = inverse(T_ref[i]) @ T_ref[j]
    rel_est = inverse(T_est[i]) @ T_est[j]
    return inverse(rel_ref) @ rel_est


def relations(E: np.ndarray) -> dict[str, np.ndarray]:
    """Each of :data:`RELATIONS` of error matrices E (N, 4, 4) (module docstring), per matrix (N,)."""
    if not E.shape[0]:
        return {k: np.zeros(0) for k in RELATIONS}
    angle = Rotation.from_matrix(E[:, :3, :3]).magnitude()
    return {"translation_part": np.linalg.norm(E[:, :3, 3], axis=1), "rotation_angle_deg": np.degrees(angle),
            "rotation_angle_rad": angle, "full_transformation": np.linalg.norm(E - np.eye(4), axis=(1, 2))}
