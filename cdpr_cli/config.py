"""TOML files → schema check → frozen dataclasses of the core. No click here.

``load_robot(path)`` reads a robot description (``schemas/robot.schema.json``); ``None`` gives the
bundled paper prototype. Every problem raises :class:`~cdpr_cli.errors.ConfigError` naming the file
and key (cables are counted from 1, as in the paper).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cdpr_cli.core.ekf import Block4, Tuning
from cdpr_cli.core.robot import Robot
from cdpr_cli.errors import ConfigError
from cdpr_cli.schemas_util import validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROBOTS_DIR = Path(__file__).resolve().parent / "robots"
PAPER_ROBOT = ROBOTS_DIR / "paper.toml"


def _reject_non_finite(value: Any, path: Path, where: str) -> None:
    """Refuse TOML's ``nan`` and ``inf`` anywhere: JSON Schema bounds let them through (``exclusiveMinimum: 0``
    accepts nan, since no comparison with nan fails, and inf), and they would reach the model."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{value!r} is not a finite number", path=path, where=where or None,
                          hint="nan and inf are not valid in cdpr's TOML files")
    if isinstance(value, dict):
        for key, item in value.items():
            _reject_non_finite(item, path, f"{where}.{key}" if where else str(key))
    elif isinstance(value, list):
        tables = all(isinstance(item, dict) for item in value)
        for i, item in enumerate(value, start=1):  # tables counted from 1 (cable[1]); numbers by their key
            _reject_non_finite(item, path, f"{where}[{i}]" if tables else where)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file, a syntax error or a nan/inf value becomes a one-line ConfigError."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("no such file", path=p) from None
    except IsADirectoryError:
        raise ConfigError("is a directory, expected a TOML file", path=p) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text ({exc.reason})", path=p) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}", path=p) from None
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror}", path=p) from None
    _reject_non_finite(doc, p, "")
    return doc


def load_robot(path: str | Path | None = None) -> Robot:
    """Load and check a robot description; ``None`` loads the paper's prototype."""
    p = PAPER_ROBOT if path is None else Path(path)
    doc = read_toml(p)
    validate(doc, "robot", path=p, index_base=1)
    return robot_from_dict(doc, path=p)


def robot_from_dict(doc: dict[str, Any], *, path: str | Path = "<robot>") -> Robot:
    """Build a Robot from an already schema-valid dict, with the geometric checks the schema cannot do."""
    cables = doc["cable"]
    n = len(cables)
    exit_points = np.array([c["exit_point"] for c in cables], dtype=float)
    home = np.array(doc["robot"].get("home", exit_points.mean(axis=0) - [0.0, 0.0, 1.0]), dtype=float)
    for i, c in enumerate(cables, start=1):
        if not np.all(np.isfinite(c["exit_point"])):
            raise ConfigError("exit_point is not finite", path=path, where=f"cable[{i}].exit_point")
    # Coincident exit points: two cables from one point give no independent constraint.
    for i in range(n):
        for j in range(i + 1, n):
            if np.linalg.norm(exit_points[i] - exit_points[j]) < 1e-6:
                raise ConfigError(
                    f"exit points of cables {i + 1} and {j + 1} coincide", path=path,
                    where=f"cable[{j + 1}].exit_point",
                )
    # Collinear exit points: all cables in one line leave the pose undetermined (rotation about it).
    centred = exit_points - exit_points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < 1e-6 * max(sv[0], 1e-12):
        raise ConfigError(
            "exit points are collinear: the end-effector position is not determined by the cable lengths",
            path=path, where="cable[*].exit_point", hint="at least three exit points must span a plane",
        )
    l0 = []
    for i, c in enumerate(cables, start=1):
        if "l0" in c:
            l0.append(float(c["l0"]))
        else:
            d = float(np.linalg.norm(home - exit_points[i - 1]))
            if d <= 0:
                raise ConfigError("home coincides with the exit point; give l0", path=path,
                                  where=f"cable[{i}].l0")
            l0.append(d)
    names = tuple(c.get("name", f"motor{i}") for i, c in enumerate(cables, start=1))
    if len(set(names)) != n:
        raise ConfigError("cable names are not unique", path=path, where="cable[*].name")
    kt = [c.get("torque_constant") for c in cables]
    if any(k is None for k in kt) and not all(k is None for k in kt):
        missing = next(i for i, k in enumerate(kt, start=1) if k is None)
        raise ConfigError("torque_constant given for some cables only", path=path,
                          where=f"cable[{missing}].torque_constant")
    return Robot(
        name=str(doc["robot"]["name"]),
        gravity=float(doc["robot"].get("gravity", 9.81)),
        home=home,
        mass=float(doc["end_effector"]["mass"]),
        exit_points=exit_points,
        winch_radius=[float(c["winch_radius"]) for c in cables],
        motor_inertia=[float(c["motor_inertia"]) for c in cables],
        l0=l0,
        torque_constant=None if kt[0] is None else [float(k) for k in kt],
        coulomb_friction=[float(c.get("coulomb_friction", 0.0)) for c in cables],
        viscous_friction=[float(c.get("viscous_friction", 0.0)) for c in cables],
        motor_names=names,
        angle_sign=[float(c.get("angle_sign", 1)) for c in cables],
        angle_offset=[float(c.get("angle_offset", 0.0)) for c in cables],
    )


def robot_to_toml(robot: Robot) -> str:
    """Serialise a Robot back to the TOML format (used to embed the simulated robot in a log)."""

    def num(x: float) -> str:
        return repr(float(x))

    def vec(v: np.ndarray) -> str:
        return "[" + ", ".join(num(x) for x in v) + "]"

    out = [
        "[robot]",
        f'name = "{robot.name}"',
        f"gravity = {num(robot.gravity)}",
        f"home = {vec(robot.home)}",
        "",
        "[end_effector]",
        f"mass = {num(robot.mass)}",
    ]
    for i in range(robot.n):
        out += [
            "",
            "[[cable]]",
            f'name = "{robot.motor_names[i]}"',
            f"exit_point = {vec(robot.exit_points[i])}",
            f"winch_radius = {num(robot.winch_radius[i])}",
            f"motor_inertia = {num(robot.motor_inertia[i])}",
            f"l0 = {num(robot.l0[i])}",
        ]
        if robot.torque_constant is not None:
            out.append(f"torque_constant = {num(robot.torque_constant[i])}")
        out += [
            f"coulomb_friction = {num(robot.coulomb_friction[i])}",
            f"viscous_friction = {num(robot.viscous_friction[i])}",
        ]
        if robot.angle_sign[i] != 1:
            out.append(f"angle_sign = {int(robot.angle_sign[i])}")
        if robot.angle_offset[i] != 0:
            out.append(f"angle_offset = {num(robot.angle_offset[i])}")
    return "\n".join(out) + "\n"


TUNINGS_DIR = Path(__file__).resolve().parent / "tunings"


@dataclass(frozen=True)
class TuningFile:
    """A parsed tuning file: the filter's covariances and the formulation parameters."""

    tuning: Tuning
    alpha: float
    xi: float
    omega: float
    chi: float
    phi: float
    source: str


def tuning_presets() -> list[str]:
    return sorted(p.stem for p in TUNINGS_DIR.glob("*.toml"))


def load_tuning(name_or_path: str | Path = "paper") -> TuningFile:
    """Load a bundled preset by name (``paper``, ``experiment``) or a tuning TOML file."""
    text = str(name_or_path)
    if (TUNINGS_DIR / f"{text}.toml").is_file() and not Path(text).suffix:
        p = TUNINGS_DIR / f"{text}.toml"
    else:
        p = Path(text)
        if not p.is_file() and not p.suffix:
            raise ConfigError(f"unknown tuning preset {text!r}", hint=f"presets: {', '.join(tuning_presets())}; "
                              "or give a TOML file (schemas/tuning.schema.json)")
    doc = read_toml(p)
    validate(doc, "tuning", path=p)

    def block(key: str) -> Block4:
        b = doc[key]
        return Block4(pd=float(b["pd"]), thetad=float(b["thetad"]), p=float(b["p"]), theta=float(b["theta"]))

    pen = doc.get("penalty", {})
    bg = doc.get("baumgarte", {})
    name = doc.get("tuning", {}).get("name", p.stem)
    return TuningFile(
        tuning=Tuning(q=block("Q"), r=float(doc["R"]["theta"]), p0=block("P0"), name=name),
        alpha=float(pen.get("alpha", 1e7)), xi=float(pen.get("xi", 1.0)), omega=float(pen.get("omega", 10.0)),
        chi=float(bg.get("chi", 1e3)), phi=float(bg.get("phi", 1e3)), source=str(p),
    )
