"""The wiring checks run before an estimate (and shown by ``cdpr inspect --robot``): :mod:`cdpr_cli.core.checks.wiring`
in the user's words, and the warnings for estimated tensions that stay negative and for innovations that the
sensors do not explain."""

from __future__ import annotations

import numpy as np

from cdpr_cli.core.checks import wiring
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError, warn
from cdpr_cli.log import Log

NEGATIVE_TENSION_S = 0.5  # a cable estimated to push for longer than this (s) is worth a warning
NEGATIVE_TENSION_SHARE = 0.05  # ... or for more than this share of the log
NIS_WARN_FACTOR = 10.0  # a calibrated run's mean NIS this many times above its χ² band: σ is not to be trusted
SWAP_NIS_FACTOR = 3.0  # ... or this many times, with motors a frame symmetry lets be exchanged unseen


def suspicions(log: Log, robot: Robot | RigidRobot, theta: np.ndarray) -> list[str]:
    """One line per wiring suspicion of ``log`` (calibrated angles ``theta``) on ``robot`` (a point mass or a rigid
    platform: :mod:`cdpr_cli.core.checks.wiring`)."""
    if log.n_motors != robot.n or log.n_samples < 10:
        return []
    return [s.detail for s in wiring.suspicions(robot, log.t, theta, log.effort, log.effort_kind)]


def check_wiring(log: Log, robot: Robot | RigidRobot, theta: np.ndarray) -> None:
    """Refuse a log whose angles or efforts do not fit the robot file (the first suspicion, with its fix)."""
    found = suspicions(log, robot, theta)
    if found:
        more = f" (and {len(found) - 1} more: cdpr inspect LOG --robot R lists them)" if len(found) > 1 else ""
        raise ConfigError(found[0] + more, path=log.source,
                          hint="fix it, or estimate anyway with --no-checks")


def reading_hint(log: Log) -> str:
    """What else to check when a filter diverges on ``log``: for a ROS 2 bag, how it was read (the joints' cable
    order and what ``JointState.effort`` was taken to hold), the commonest slips of a bag; else nothing."""
    if "ros2.topic" not in log.metadata:
        return ""
    kind = log.metadata.get("ros2.effort", log.effort_kind)
    other = "current" if kind == "torque" else "torque"
    return (f"; this ROS 2 bag was read with joints {', '.join(log.motor_names)} as cables 1..{log.n_motors} "
            f"(--joints sets the order) and JointState.effort as {kind} (--effort {other} if it holds {other}s)")


def warn_negative_tensions(log: Log, acc: wiring.NegativeTensions) -> str | None:
    """Warn (and return the message) when an estimated cable tension stays negative for long."""
    limit = max(NEGATIVE_TENSION_S, NEGATIVE_TENSION_SHARE * float(log.duration))
    bad = [i for i in range(acc.n) if acc.longest[i] > limit]
    if not bad:
        return None
    i = max(bad, key=lambda k: acc.longest[k])
    msg = (f"{log.source}: the estimated tension of cable {i + 1} stays negative for {acc.longest[i]:.3g} s from "
           f"t={acc.where[i]:.6g} s (a cable cannot push): check the robot file (mass, geometry), the effort "
           f"units and signs, and the tuning" + (f"; cables {', '.join(str(k + 1) for k in bad)} too"
                                                 if len(bad) > 1 else ""))
    warn(msg)
    return msg


def calibrated_angles(log: Log, robot: Robot) -> np.ndarray:
    """θ = (logged − angle_offset) / angle_sign, the robot file's per-motor convention (the logged
    array itself when that is the identity: no copy of an hour-long log's angles)."""
    if np.all(robot.angle_offset == 0.0) and np.all(robot.angle_sign == 1.0):
        return log.theta
    return (log.theta - robot.angle_offset) / robot.angle_sign


def warn_inconsistent(log: Log, robot: Robot, nis: dict, friction_comp: str) -> str | None:
    """Warn (and return the message) when a calibrated run's mean NIS (``metrics.nis_consistency``) lies more
    than :data:`NIS_WARN_FACTOR` times above its χ² band — the model does not explain the angles, so its σ is
    overconfident — or more than :data:`SWAP_NIS_FACTOR` times with motors the frame's symmetry lets be
    exchanged unseen (:func:`~cdpr_cli.core.checks.wiring.symmetric_swaps`). The cause named is one the log supports
    (:func:`cause`)."""
    mean, band = nis.get("mean"), nis.get("mean_band")
    if mean is None or band is None or not mean > SWAP_NIS_FACTOR * band[1]:
        return None
    theta = calibrated_angles(log, robot)  # (no copy of an hour-long log's angles at the run's end)
    swap = wiring.symmetric_swaps(robot, log.t, theta, log.effort, log.effort_kind)
    if swap is None and not mean > NIS_WARN_FACTOR * band[1]:
        return None
    hint = f"; {swap.detail}: check their wiring" if swap is not None else cause(log, robot, theta, friction_comp)
    msg = (f"{log.source}: mean NIS {mean:.3g} is {mean / band[1]:.3g} times the top of its χ² 95 % band "
           f"({band[0]:.4g}–{band[1]:.4g}): the angles do not fit the model, so σ and the estimate are not to be "
           f"trusted{hint}")
    warn(msg)
    return msg


def cause(log: Log, robot: Robot, theta: np.ndarray, friction_comp: str) -> str:
    """What to check when the innovations do not fit, as far as the log tells
    (:func:`~cdpr_cli.core.checks.wiring.friction_seen`): the robot file's Coulomb friction left uncompensated only when
    the efforts show it, compensated friction the efforts do not show, else the geometry and the tuning."""
    seen = wiring.friction_seen(robot, log.t, theta, log.effort, log.effort_kind)
    top = float(np.max(robot.coulomb_friction)) if robot.n else 0.0
    if friction_comp == "none" and seen is True:
        return (f"; the efforts show the Coulomb friction the robot file states (up to {top:.3g} N m) and the model "
                "leaves it out: --friction-comp coulomb subtracts it (eq 48)")
    if friction_comp == "coulomb" and seen is False:
        return (f"; the efforts fit better without the robot file's Coulomb friction ({top:.3g} N m) than with it: "
                "--friction-comp coulomb subtracts friction the log does not show (try none), or check the "
                "geometry and the tuning")
    if friction_comp == "coulomb" and seen is True:
        return ("; the efforts show the friction that is compensated: check the robot file's friction model (a "
                "[cogging] ripple, viscous friction), its geometry and mass, and the tuning")
    friction = ", friction" if seen is None and top > 0 else ""
    return (f"; check the robot file's geometry (exit points, l0, winch radii), its mass{friction}, the effort units "
            "and the tuning")
