"""The wiring checks run before an estimate (and shown by ``cdpr inspect --robot``): :mod:`cdpr_cli.core.wiring`
in the user's words, and the warnings for estimated tensions that stay negative and for innovations that the
sensors do not explain."""

from __future__ import annotations

import numpy as np

from cdpr_cli.core import wiring
from cdpr_cli.core.robot import Robot
from cdpr_cli.errors import ConfigError, warn
from cdpr_cli.log import Log

NEGATIVE_TENSION_S = 0.5  # a cable estimated to push for longer than this (s) is worth a warning
NEGATIVE_TENSION_SHARE = 0.05  # ... or for more than this share of the log
NIS_WARN_FACTOR = 10.0  # a calibrated run's mean NIS this many times above its χ² band: σ is not to be trusted


def suspicions(log: Log, robot: Robot, theta: np.ndarray) -> list[str]:
    """One line per wiring suspicion of ``log`` (calibrated angles ``theta``) on ``robot``."""
    if log.n_motors != robot.n or log.n_samples < 10:
        return []
    return [s.detail for s in wiring.suspicions(robot, log.t, theta, log.effort, log.effort_kind)]


def check_wiring(log: Log, robot: Robot, theta: np.ndarray) -> None:
    """Refuse a log whose angles or efforts do not fit the robot file (the first suspicion, with its fix)."""
    found = suspicions(log, robot, theta)
    if found:
        more = f" (and {len(found) - 1} more: cdpr inspect LOG --robot R lists them)" if len(found) > 1 else ""
        raise ConfigError(found[0] + more, path=log.source,
                          hint="fix it, or estimate anyway with --no-checks")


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


def warn_inconsistent(log: Log, robot: Robot, nis: dict, friction_comp: str) -> str | None:
    """Warn (and return the message) when a calibrated run's mean NIS (``metrics.nis_consistency``) lies more
    than :data:`NIS_WARN_FACTOR` times above its χ² band: the model does not explain the angles, so its σ
    is overconfident. Names the robot file's Coulomb friction when it is left uncompensated."""
    mean, band = nis.get("mean"), nis.get("mean_band")
    if mean is None or band is None or not mean > NIS_WARN_FACTOR * band[1]:
        return None
    friction = np.asarray(robot.coulomb_friction, dtype=float)
    hint = ("; the robot file states Coulomb friction up to " f"{float(np.max(friction)):.3g} N m that the model "
            "leaves out: --friction-comp coulomb subtracts it (eq 48)"
            if friction_comp == "none" and np.any(friction > 0) else
            "; check the robot file (friction, mass, geometry), the effort units and the tuning")
    msg = (f"{log.source}: mean NIS {mean:.3g} is {mean / band[1]:.3g} times the top of its χ² 95 % band "
           f"({band[0]:.4g}–{band[1]:.4g}): the angles do not fit the model, so σ and the estimate are not to be "
           f"trusted{hint}")
    warn(msg)
    return msg
