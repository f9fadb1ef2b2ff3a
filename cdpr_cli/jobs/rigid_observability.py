"""What the chosen motors fix on a rigid platform, before filtering (issue 25 item 5): the pose directions their
cables leave free kinematically at the log's all-cable FK poses and each one's σ through the dynamics
(:mod:`cdpr_cli.core.checks.rigid_observability`), metrics.json's ``observability`` block and its line; a set that
leaves a direction unobservable even through the dynamics is refused on ``--sensors``. The point-mass counterpart
is :func:`cdpr_cli.jobs.prepare.observability_block`."""

from __future__ import annotations

import numpy as np

from cdpr_cli.core.checks import rigid_observability as ro
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.kinematics.fk import MAX_CONDITION
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.errors import ConfigError
from cdpr_cli.jobs.prepare import ALONG_SAMPLES, FK_POSES, OBSERVABILITY_LIMIT, revealed_later


def _robot_size(robot: RigidRobot, position: np.ndarray) -> float:
    """The frame's diagonal (m): the exit points' and the start position's extent, as the point-mass check."""
    pts = np.vstack([robot.exits, np.asarray(position, float)[None, :]])
    return float(np.linalg.norm(np.ptp(pts, axis=0)))


def _later(robot: RigidRobot, t: np.ndarray, fk: rk.PoseSolution, tau: np.ndarray, s0: tuple[int, ...],
           dt: float) -> list[tuple[float, ro.RigidObservability]]:
    """(t, Gramian) at up to :data:`ALONG_SAMPLES` evenly spaced later samples whose FK (and its neighbours') is
    defined, at the FK pose and twist (central differences) with the logged torques: a pose at rest can hide what
    the motion then reveals."""
    n = t.size
    out = []
    if n < 3:
        return out
    for k in np.linspace(1, n - 2, ALONG_SAMPLES + 2).astype(int)[1:-1]:
        if fk.flagged[k - 1:k + 2].any():
            continue
        tw = ro.twist_between(robot, fk.position[[k - 1, k + 1]], fk.rotation[[k - 1, k + 1]], t[k + 1] - t[k - 1])
        out.append((float(t[k]), ro.observability(robot, fk.position[k], fk.rotation[k], tw, tau[k], s0, dt=dt)))
    return out


def observability_block(robot: RigidRobot, sensors: tuple[int, ...], t: np.ndarray, fk: rk.PoseSolution,
                        tau: np.ndarray, dt: float) -> tuple[dict, str | None]:
    """metrics.json's ``observability`` block of the (1-based) ``sensors`` and its line (None when the cables fix
    every direction): the directions of (δp, L δφ) the cables do not fix at up to :data:`FK_POSES` of the log's FK
    poses ``fk`` (:func:`~cdpr_cli.core.kinematics.rigid.kinematic_span`; L the platform's size), each one's σ (m)
    after the Gramian's window at the first sample, at rest, with the logged torques ``tau`` (N, n) — or at a later
    sample when the start does not fix it. A warning (``block["warned"]``) when some σ exceeds
    :data:`OBSERVABILITY_LIMIT`, else a note. A direction whose σ is infinite or above the robot's size at the
    start and at every later sample tried is refused (ConfigError on --sensors, the direction in words)."""
    s0 = tuple(i - 1 for i in sensors)
    names = "{" + ",".join(map(str, sensors)) + "}"
    ok = np.flatnonzero(~fk.flagged)
    rows = ok[:: max(1, -(-ok.size // FK_POSES))]
    span = rk.kinematic_span(robot, s0, fk.position[rows], fk.rotation[rows])
    start = ro.observability(robot, fk.position[0], fk.rotation[0], np.zeros(robot.dof), tau[0], s0, dt=dt)
    sigma = [start.std(d) for d in span.directions]
    size = _robot_size(robot, fk.position[0])
    later, j = revealed_later(sigma, size, span.directions, lambda: _later(robot, t, fk, tau, s0, dt),
                              lambda o, d: o.std(d))
    if j is not None:
        s = sigma[j]
        raise ConfigError(
            f"motors {names} leave the pose direction {rk.describe_direction(robot, span.directions[j])} "
            f"unobservable even through the dynamics: after {start.window:g} s at the start its σ is "
            f"{'infinite' if not np.isfinite(s) else f'{s:.3g} m'}, more than the robot's size ({size:.3g} m), "
            "and no later sample of the log tried does better", where="--sensors",
            hint="add a motor whose cable moves along that direction")
    sig = [later[j][1] if j in later else s for j, s in enumerate(sigma)]
    k = int(rows[span.pose]) if rows.size else 0
    block = {"kinematic": "full" if span.full else "partial",
             "unobserved_directions": [[float(v) for v in d] for d in span.directions],
             "directions": [rk.describe_direction(robot, d) for d in span.directions],
             "sigma": [float(s) for s in sig],
             "sigma_t": [later[j][0] if j in later else float(t[0]) for j in range(len(sig))],
             "condition": float(span.condition) if np.isfinite(span.condition) else None,
             "pose": {"t": float(t[k]), "position": [float(v) for v in fk.position[k]],
                      "rotation": [float(v) for v in fk.rotation[k]]},
             "scale_m": float(start.scale), "window_s": float(start.window),
             "worst_std": float(start.worst_std) if np.isfinite(start.worst_std) else None}
    if span.full:
        return {**block, "note": None, "warned": False}, None
    why = (f"fewer cables than the platform's {robot.dof} degrees of freedom" if not np.isfinite(span.condition)
           else f"their scaled Jacobian's condition number is {span.condition:.3g} > {MAX_CONDITION:g} at "
                f"t = {t[k]:.6g} s")
    parts = [f"{d} to ±{s * 1e3:.3g} mm " + ("at the start" if j not in later else
                                               f"at t = {later[j][0]:.3g} s (unobservable at the start)")
             for j, (d, s) in enumerate(zip(block["directions"], sig, strict=True))]
    msg = (f"motors {names} do not fix the pose kinematically ({why}): only the dynamics fix direction"
           f"{'s' if len(parts) > 1 else ''} {'; '.join(parts)} (σ after {start.window:g} s of 1 mrad angle noise, "
           f"rotations in m of motion at the platform's size {start.scale:.3g} m); this rests on the robot file's "
           "friction and mass model")
    return {**block, "note": msg, "warned": bool(max(sig) > OBSERVABILITY_LIMIT)}, msg
