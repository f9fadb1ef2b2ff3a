"""Robot files with a rigid platform (``[platform]``, an ``attachment`` per cable) → a RigidRobot of the core.

The cables, winches and motors are read by :func:`cdpr_cli.config.robot_from_dict` (every check of a point-mass file
that is not about the point mass itself); this module adds the platform: kind, mass, inertia, centre of mass and the
attachment points, and refuses, in one line naming the key, the geometry that cannot work — a singular or
unphysical inertia, attachments at one point or on one line, fewer cables than degrees of freedom, and a home pose
at which the cables cannot span the platform's DOF or hold it at rest with taut cables.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from cdpr_cli.config import (
    COINCIDENT_M,
    FLAT_RATIO,
    PAPER_ROBOT,
    PLAUSIBLE,
    read_robot_doc,
    robot_from_dict,
    robot_to_toml,
)
from cdpr_cli.core.mechanics.rigid import RigidPlatform, RigidRobot
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation.control import distribute_tensions
from cdpr_cli.core.simulation.rigid import SPAN_RCOND, TWIST_NAMES, PlatformFrame, cable_motion, platform_terms
from cdpr_cli.errors import ConfigError
from cdpr_cli.log import Log

INERTIA_RANGE = (1e-9, 1e5)  # kg m²: outside it is a unit slip (g mm², t m²)


def load_any_robot(path: str | Path | None = None) -> Robot | RigidRobot:
    """Load a robot file of any platform kind: a :class:`Robot` (point mass) or a :class:`RigidRobot`."""
    p = PAPER_ROBOT if path is None else Path(path)
    doc = read_robot_doc(p)
    return rigid_robot_from_dict(doc, path=p) if "platform" in doc else robot_from_dict(doc, path=p)


def _point(value: Any, dim: int, path: str | Path, where: str) -> np.ndarray:
    """A point of the platform's dimension: [x, y] or [x, y, 0] on a planar platform, [x, y, z] on a spatial one."""
    v = np.asarray(value, float)
    if dim == 3 and v.size != 3:
        raise ConfigError(f"{v.size} coordinates; a spatial platform's points have 3 ([x, y, z])", path=path,
                          where=where)
    if dim == 2 and v.size == 3:
        if v[2] != 0.0:
            raise ConfigError(f"z = {v[2]:g} m: a planar platform lives in the x-y plane (z = 0)", path=path,
                              where=where, hint="give [x, y], or z = 0")
        v = v[:2]
    lo, hi, _ = PLAUSIBLE["exit_point"]
    if not np.all((lo <= v) & (v <= hi)):
        raise ConfigError(f"{v.tolist()} m is not a plausible point (expected {lo:g} to {hi:g} m)", path=path,
                          where=where, hint="SI units: m")
    return v


def _inertia(value: Any, kind: str, path: str | Path) -> np.ndarray:
    """The inertia tensor about the centre of mass: [[I_z]] (planar) or 3 × 3, symmetric, positive definite and
    physical (each principal moment at most the sum of the other two)."""
    where = "platform.inertia"
    v = np.asarray(value, float)
    if kind == "planar":
        if v.ndim:
            raise ConfigError("a planar platform's inertia is one number, I_z about the centre of mass (kg m²)",
                              path=path, where=where)
        J = v.reshape(1, 1)
    elif v.ndim == 0:
        raise ConfigError("a spatial platform's inertia is [Ixx, Iyy, Izz] or a 3x3 matrix (kg m²)", path=path,
                          where=where)
    else:
        J = np.diag(v) if v.ndim == 1 else v
        if not np.allclose(J, J.T, rtol=1e-9, atol=0.0):
            raise ConfigError("the inertia matrix is not symmetric", path=path, where=where)
    ev = np.linalg.eigvalsh(0.5 * (J + J.T))
    lo, hi = INERTIA_RANGE
    if ev.min() <= 0 or ev.min() < 1e-9 * ev.max():
        raise ConfigError(f"the inertia is singular or not positive definite (principal moments {ev.tolist()} kg m²)",
                          path=path, where=where, hint="every principal moment of a rigid body is positive")
    if not (lo <= ev.min() and ev.max() <= hi):
        raise ConfigError(f"principal moments {ev.tolist()} kg m² are not plausible (expected {lo:g} to {hi:g})",
                          path=path, where=where, hint="SI units: kg m²")
    if ev.size == 3 and ev[2] > (ev[0] + ev[1]) * (1.0 + 1e-9):
        raise ConfigError(f"principal moments {ev.tolist()} kg m² break the triangle inequality (the largest exceeds "
                          "the sum of the other two): no rigid body has them", path=path, where=where)
    return J


def _check_attachments(b: np.ndarray, kind: str, path: str | Path) -> None:
    """Refuse attachments at one point (the cables cannot turn the platform) or, spatial, on one line (nor about it)."""
    sv = np.linalg.svd(b - b.mean(axis=0), compute_uv=False)
    if sv[0] < COINCIDENT_M:
        raise ConfigError(f"every attachment point is at one point (within {COINCIDENT_M * 1e3:g} mm): the cables "
                          "cannot turn the platform", path=path, where="cable[*].attachment",
                          hint="spread the attachments over the platform, or describe a point mass ([end_effector])")
    if kind == "spatial" and sv[1] < FLAT_RATIO * sv[0]:
        raise ConfigError("the attachment points lie on one line: the rotation about it is not determined by the "
                          f"cable lengths (they leave the line by {sv[1] / sv[0]:.2g} of their span)", path=path,
                          where="cable[*].attachment", hint="attachments must span a plane at least")


def _check_home(robot: RigidRobot, path: str | Path) -> None:
    """At home the cables must span the DOF (rank of the structure matrix) and hold the platform at rest taut."""
    fr = PlatformFrame.of(robot)
    home = np.asarray(robot.cables.home, float)[None]
    R, zero = np.eye(3)[None], np.zeros((1, 3))
    c = np.zeros(3)
    c[: robot.platform.dim] = robot.platform.centre_of_mass
    _, _, _, Jc, _ = cable_motion(fr, home + c, zero, R, zero)
    if robot.n < robot.dof:
        raise ConfigError(f"{robot.n} cables cannot span the {robot.dof} degrees of freedom of a {robot.kind} "
                          "platform", path=path, where="cable", hint=f"a {robot.kind} platform needs at least "
                          f"{robot.dof} cables ({robot.dof + 1} when fully constrained)")
    _, sv, vt = np.linalg.svd(Jc[0])
    if sv[-1] < SPAN_RCOND * sv[0]:
        k = int(np.argmax(np.abs(vt[-1])))
        rank = int(np.sum(sv >= SPAN_RCOND * sv[0]))
        what = (f"at home the cables cannot span the platform's {robot.dof} degrees of freedom: the cable lengths "
                f"do not change along {TWIST_NAMES[robot.kind][k]} (structure matrix rank {rank})")
        raise ConfigError(what, path=path, where="cable[*]", hint="add cables or move exit or attachment points")
    _, _, wg = platform_terms(fr, R, zero)
    T, ok = distribute_tensions(Jc, wg[None], 0.0)
    if not ok[0]:
        i = int(np.argmin(T[0]))
        raise ConfigError(f"at home no taut cables hold the platform at rest: cable {i + 1} "
                          f"({robot.cables.motor_names[i]}) would need {T[0, i]:.3g} N", path=path, where="robot.home",
                          hint="exit points must surround the home pose (fully constrained) or hang above it")


def rigid_robot_from_dict(doc: dict[str, Any], *, path: str | Path = "<robot>") -> RigidRobot:
    """Build a :class:`RigidRobot` from a schema-valid dict with a ``[platform]`` table."""
    pf = doc["platform"]
    kind = str(pf["kind"])
    dim = 3 if kind == "spatial" else 2
    if "end_effector" in doc:
        raise ConfigError("both [end_effector] (a point mass) and [platform] (a rigid body) are given", path=path,
                          where="end_effector", hint="keep one: [platform] carries the mass of a rigid platform")
    if "home" not in doc["robot"]:
        raise ConfigError("a rigid platform needs its home position", path=path, where="robot.home",
                          hint="the platform frame origin's rest position, m")
    lo, hi, unit = PLAUSIBLE["end_effector.mass"]
    mass = float(pf["mass"])
    if not lo <= mass <= hi:
        raise ConfigError(f"{mass:g} {unit} is not a plausible value (expected {lo:g} to {hi:g} {unit})", path=path,
                          where="platform.mass", hint="SI units: kg")
    cables = doc["cable"]
    with_pulley = [i for i, c in enumerate(cables, start=1) if "pulley" in c]
    if with_pulley:
        raise ConfigError("pulleys are not modelled on a rigid platform yet: the cable would leave a fixed exit point",
                          path=path, where=f"cable[{with_pulley[0]}].pulley", hint="give the fixed exit points")
    missing = [i for i, c in enumerate(cables, start=1) if "attachment" not in c]
    if missing:
        raise ConfigError("a cable of a rigid platform needs its attachment point", path=path,
                          where=f"cable[{missing[0]}].attachment")
    attach = np.array([_point(c["attachment"], dim, path, f"cable[{i}].attachment")
                       for i, c in enumerate(cables, start=1)])
    home = _point(doc["robot"]["home"], dim, path, "robot.home")
    if kind == "planar":
        for i, c in enumerate(cables, start=1):
            _point(c["exit_point"], 2, path, f"cable[{i}].exit_point")
    com = _point(pf.get("centre_of_mass", [0.0] * dim), dim, path, "platform.centre_of_mass")
    inertia = _inertia(pf["inertia"], kind, path)
    _check_attachments(attach, kind, path)
    exits = np.array([c["exit_point"] for c in cables], float)[:, :dim]
    pm_cables = []
    for i, c in enumerate(cables):
        pc = {k: v for k, v in c.items() if k != "attachment"}
        if "l0" not in pc:  # |home + b_i − a_i| at the home pose (identity orientation)
            d = float(np.linalg.norm(home + attach[i] - exits[i]))
            if d <= 0:
                raise ConfigError("the attachment meets the exit point at home; give l0", path=path,
                                  where=f"cable[{i + 1}].l0")
            pc["l0"] = d
        pm_cables.append(pc)
    pm = {k: v for k, v in doc.items() if k != "platform"}
    pm["end_effector"] = {"mass": mass}
    pm["cable"] = pm_cables
    cab = robot_from_dict(pm, path=path, point_mass_checks=False)
    robot = RigidRobot(cab, RigidPlatform(kind, mass, inertia, com, attach))
    _check_home(robot, path)
    return robot


def rigid_robot_to_toml(robot: RigidRobot) -> str:
    """Serialise a RigidRobot to the robot-file format (:func:`cdpr_cli.config.robot_to_toml` of its cables, with a
    ``[platform]`` table in place of ``[end_effector]`` and each cable's ``attachment``)."""

    def vec(v: np.ndarray) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    p = robot.platform
    head, found, rest = robot_to_toml(robot.cables).partition("[end_effector]\n")
    if not found:  # pragma: no cover - robot_to_toml always writes it
        raise ValueError("robot_to_toml wrote no [end_effector]")
    rest = rest.partition("\n")[2]  # the mass line: the platform's table carries it
    inertia = repr(float(p.inertia[0, 0])) if robot.kind == "planar" else "[" + ", ".join(map(vec, p.inertia)) + "]"
    out = [head + "[platform]", f'kind = "{robot.kind}"', f"mass = {float(p.mass)!r}", f"inertia = {inertia}",
           f"centre_of_mass = {vec(p.centre_of_mass)}"]
    cable = iter(p.attachments)
    table = ""
    for line in rest.split("\n"):
        out.append(line)
        if line.startswith("["):
            table = line
        elif table == "[[cable]]" and line.startswith("exit_point = "):  # not [calibration]'s exit_point
            out.append(f"attachment = {vec(next(cable))}")
    return "\n".join(out)


def refuse_rigid_log(log: Log) -> None:
    """One line for a log simulated on a rigid platform (its embedded ``nominal_robot_toml`` has a ``[platform]``)
    where a point-mass estimate would read it: its p is a platform origin's and its orientation unseen."""
    text = log.metadata.get("nominal_robot_toml", "")
    m = re.search(r'^\[platform\]\s*\nkind = "(\w+)"', text, re.M)
    if m:
        raise ConfigError(f"the log was simulated on a {m.group(1)} rigid platform ([platform] in its "
                          "nominal_robot_toml): a point-mass robot file's filters do not carry its orientation",
                          path=log.source or None, hint="cdpr estimate LOG --robot the rigid robot file")
