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

from cdpr_cli.core.estimators.ekf import Block4, Constraints, Tuning
from cdpr_cli.core.estimators.tuning import SensorSpec
from cdpr_cli.core.mechanics.pulleys import Pulleys, pulley_state
from cdpr_cli.core.mechanics.robot import Calibration, Robot
from cdpr_cli.errors import ConfigError
from cdpr_cli.inputs import read_input
from cdpr_cli.limits import MAX_CABLES, MAX_NESTING, MAX_TOML_BYTES, nesting_depth
from cdpr_cli.schemas_util import validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROBOTS_DIR = Path(__file__).resolve().parent / "robots"
COINCIDENT_M = 1e-3  # exit points closer than this are one point: a 1.1 µm gap gave a confident wrong estimate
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


def loads_toml(text: str) -> dict[str, Any]:
    """TOML text as a dict (tomllib, or tomli before Python 3.11)."""
    return tomllib.loads(text)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file, a syntax error or a nan/inf value becomes a one-line ConfigError."""
    p = Path(path)
    try:
        data = read_input(p, MAX_TOML_BYTES, what="a cdpr TOML file may be", error=ConfigError,
                          hint=f"a robot of {MAX_CABLES} cables, a tuning or a sweep spec is a few hundred kB at most: "
                               "is it the right file?")
        doc = tomllib.loads(data.decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError("no such file", path=p) from None
    except IsADirectoryError:
        raise ConfigError("is a directory, expected a TOML file", path=p) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text ({exc.reason})", path=p) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}", path=p) from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ConfigError(f"nested too deeply to parse (more than {MAX_NESTING} levels is never a cdpr file)",
                          path=p) from None
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror}", path=p) from None
    if nesting_depth(doc) > MAX_NESTING:
        raise ConfigError(f"nested more than {MAX_NESTING} levels deep", path=p,
                          hint="cdpr's TOML files nest a few levels; this is not one")
    _reject_non_finite(doc, p, "")
    return doc


def load_robot(path: str | Path | None = None) -> Robot:
    """Load and check a robot description; ``None`` loads the paper's prototype."""
    p = PAPER_ROBOT if path is None else Path(path)
    return robot_from_dict(read_robot_doc(p), path=p)


def read_robot_doc(p: Path) -> dict[str, Any]:
    """A robot file parsed and checked against its schema (any platform kind)."""
    doc = read_toml(p)
    cables = doc.get("cable")
    if isinstance(cables, list) and len(cables) > MAX_CABLES:  # before the schema: it would take minutes
        raise ConfigError(f"{len(cables)} cables, more than the {MAX_CABLES} cdpr models", path=p, where="cable")
    validate(doc, "robot", path=p, index_base=1)
    return doc


FLAT_RATIO = 0.01  # a spread below 1 % of the span is a line or a plane: the position across it is undetermined
#: physically plausible ranges (SI) of a robot file's values; outside them is a typing or unit mistake
PLAUSIBLE: dict[str, tuple[float, float, str]] = {
    "end_effector.mass": (1e-4, 1e5, "kg"),
    "winch_radius": (1e-4, 10.0, "m"),
    "motor_inertia": (1e-10, 1e3, "kg m²"),
    "torque_constant": (1e-6, 1e4, "N m/A"),
    "coulomb_friction": (0.0, 1e4, "N m"),
    "viscous_friction": (0.0, 1e4, "N m s/rad"),
    "l0": (1e-4, 1e4, "m"),
    "robot.gravity": (0.0, 100.0, "m/s²"),
    "exit_point": (-1e4, 1e4, "m"),
    "robot.home": (-1e4, 1e4, "m"),
    "pulley.radius": (1e-4, 10.0, "m"),
}


def _check_values(doc: dict[str, Any], path: str | Path) -> None:
    """Refuse values no real cable robot has (a unit slip such as mm for m, or 1e300)."""

    def check(key: str, where: str, value: Any) -> None:
        lo, hi, unit = PLAUSIBLE[key]
        for v in np.atleast_1d(np.asarray(value, dtype=float)):
            if not lo <= v <= hi:
                raise ConfigError(f"{float(v):g} {unit} is not a plausible value (expected {lo:g} to {hi:g} {unit})",
                                  path=path, where=where, hint="check the unit (SI: m, kg, kg m², N m/A)")

    check("end_effector.mass", "end_effector.mass", doc["end_effector"]["mass"])
    for key in ("gravity", "home"):
        if key in doc["robot"]:
            check(f"robot.{key}", f"robot.{key}", doc["robot"][key])
    for i, c in enumerate(doc["cable"], start=1):
        for key in ("exit_point", "winch_radius", "motor_inertia", "torque_constant", "coulomb_friction",
                    "viscous_friction", "l0"):
            if key in c:
                check(key, f"cable[{i}].{key}", c[key])
        if "pulley" in c:
            check("pulley.radius", f"cable[{i}].pulley.radius", c["pulley"]["radius"])


def _check_geometry(exit_points: np.ndarray, home: np.ndarray, gravity: float, home_given: bool,
                    path: str | Path) -> None:
    """Refuse a frame in which the cable lengths cannot determine (or hold) the end-effector: exit points and
    home in one plane, or — suspended under gravity — home above every exit point or outside their hull."""
    where = "robot.home" if home_given else "cable[*].exit_point"
    pts = np.vstack([exit_points, home])
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if sv[2] < FLAT_RATIO * sv[0]:
        raise ConfigError("the exit points and the home position lie in one plane: the position across it is not "
                          f"determined by the cable lengths (spread {sv[2] / sv[0]:.2g} of the span)", path=path,
                          where=where, hint="check the exit points' coordinates (a column of zeros? a swapped axis?)")
    if gravity <= 0:
        return
    if home[2] >= exit_points[:, 2].max():
        raise ConfigError(f"home z = {home[2]:g} m is at or above every exit point (highest z = "
                          f"{exit_points[:, 2].max():g} m): cables cannot hold the mass up there", path=path,
                          where=where, hint="z points up (gravity along -z); check the sign of z")
    from scipy.spatial import ConvexHull, QhullError

    xy = exit_points[:, :2]
    try:
        hull = ConvexHull(xy)
    except (QhullError, ValueError):
        return  # exit points in one vertical plane: the plane test above already spoke for a home inside it
    span = float(np.ptp(xy, axis=0).max())
    outside = hull.equations[:, :2] @ home[:2] + hull.equations[:, 2]
    if outside.max() > FLAT_RATIO * span:
        raise ConfigError(f"home ({home[0]:g}, {home[1]:g}) m lies {outside.max():.3g} m outside the exit points' "
                          "footprint: hanging cables cannot hold the mass there", path=path, where=where,
                          hint="check the exit points' and home's x, y")


def robot_from_dict(doc: dict[str, Any], *, path: str | Path = "<robot>", point_mass_checks: bool = True) -> Robot:
    """Build a Robot from an already schema-valid dict, with the geometric checks the schema cannot do.

    A rigid-platform file (``[platform]``) is refused: only :func:`cdpr_cli.rigid_config.load_any_robot` reads one.
    ``point_mass_checks`` False skips the checks that hold for a point mass only (the rigid loader's cable part)."""
    _refuse_platform(doc, path)
    cables = doc["cable"]
    n = len(cables)
    exit_points = np.array([c["exit_point"] for c in cables], dtype=float)
    home = np.array(doc["robot"].get("home", exit_points.mean(axis=0) - [0.0, 0.0, 1.0]), dtype=float)
    for i, c in enumerate(cables, start=1):
        if not np.all(np.isfinite(c["exit_point"])):
            raise ConfigError("exit_point is not finite", path=path, where=f"cable[{i}].exit_point")
    _check_values(doc, path)  # first: 1e300 is out of range, not "collinear" (its square overflows the SVD)
    # Coincident exit points: two cables from one point give no independent constraint.
    gaps = np.linalg.norm(exit_points[:, None, :] - exit_points[None, :, :], axis=2)  # n ≤ MAX_CABLES
    gaps[np.tril_indices(n)] = np.inf
    if (gaps < COINCIDENT_M).any():
        i, j = (int(k) for k in np.argwhere(gaps < COINCIDENT_M)[0])
        raise ConfigError(f"exit points of cables {i + 1} and {j + 1} coincide ({gaps[i, j] * 1e3:.3g} mm apart)",
                          path=path, where=f"cable[{j + 1}].exit_point",
                          hint=f"exit points closer than {COINCIDENT_M * 1e3:g} mm act as one")
    # Collinear exit points: all cables in one line leave the pose undetermined (rotation about it).
    centred = exit_points - exit_points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < FLAT_RATIO * max(sv[0], 1e-12):
        raise ConfigError(
            "exit points are collinear: the end-effector position is not determined by the cable lengths"
            + (f" (they leave a line by {sv[1] / sv[0]:.2g} of their span)" if sv[1] > 0 else ""),
            path=path, where="cable[*].exit_point", hint="at least three exit points must span a plane",
        )
    if point_mass_checks:
        _check_geometry(exit_points, home, float(doc["robot"].get("gravity", 9.81)), "home" in doc["robot"], path)
    pulleys = _pulleys(cables, exit_points, home, path)
    home_lengths = None if pulleys is None else pulley_state(exit_points, pulleys, home).l
    l0 = []
    for i, c in enumerate(cables, start=1):
        if "l0" in c:
            l0.append(float(c["l0"]))
        else:
            d = float(np.linalg.norm(home - exit_points[i - 1]) if home_lengths is None else home_lengths[i - 1])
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
        calibration=_calibration(doc, path),
        **_cogging(doc, n, path),
        pulleys=pulleys,
    )


def _refuse_platform(doc: dict[str, Any], path: str | Path) -> None:
    """One line for a rigid-platform file where a point-mass robot is read (a command, or a path of one, that has
    no rigid-platform model), and for attachment points without a platform."""
    if "platform" in doc:
        kind = doc["platform"].get("kind", "rigid") if isinstance(doc["platform"], dict) else "rigid"
        raise ConfigError(f"describes a {kind} rigid platform ([platform]): this command handles point-mass robots "
                          "only (it has no model of a platform's orientation)", path=path, where="platform",
                          hint="cdpr estimate (into OUTDIR), cdpr tune, cdpr sweep, cdpr inspect, cdpr simulate, cdpr "
                          "fk-band, cdpr report and cdpr calibrate (with --plan and --reference) run rigid "
                          "platforms (docs/your-robot.md)")
    for i, c in enumerate(doc.get("cable", []), start=1):
        if isinstance(c, dict) and "attachment" in c:
            raise ConfigError("an attachment point needs a rigid platform ([platform]); a point-mass end-effector "
                              "([end_effector]) has none", path=path, where=f"cable[{i}].attachment")


def _pulleys(cables: list[dict[str, Any]], exit_points: np.ndarray, home: np.ndarray,
             path: str | Path) -> Pulleys | None:
    """The cables' optional ``pulley`` tables (radius m, swivel axis towards the winch) as :class:`Pulleys`, None when
    no cable has one; a cable without one gets radius 0 (a fixed exit point). Refused: a zero axis, and a home pose
    the pulley model cannot place — on a pulley's swivel axis (no swivel angle) or inside its circle."""
    if not any("pulley" in c for c in cables):
        return None
    radius, axis = np.zeros(len(cables)), np.tile([0.0, 0.0, 1.0], (len(cables), 1))
    for i, c in enumerate(cables, start=1):
        if "pulley" not in c:
            continue
        k = np.asarray(c["pulley"]["axis"], dtype=float)
        norm = float(np.linalg.norm(k))
        if not norm > 1e-9 * max(1.0, float(np.abs(k).max())):
            raise ConfigError("the pulley's swivel axis is zero", path=path, where=f"cable[{i}].pulley.axis",
                              hint="give the direction from the exit point towards the winch, e.g. [0, 0, 1]")
        radius[i - 1], axis[i - 1] = float(c["pulley"]["radius"]), k / norm
    pulleys = Pulleys(radius, axis)
    st = pulley_state(exit_points, pulleys, home)
    for i in np.flatnonzero(radius > 0):
        where = f"cable[{i + 1}].pulley"
        if st.h[i] <= 1e-6 * max(1.0, float(np.linalg.norm(home - exit_points[i]))):
            raise ConfigError("the home pose lies on the pulley's swivel axis: its swivel angle is undefined there",
                              path=path, where=where, hint="check the axis (it points from the exit point towards "
                              "the winch) and robot.home")
        if not st.free[i] > 0.0:
            raise ConfigError(f"the home pose lies within the pulley's {radius[i]:g} m radius: no cable can leave the "
                              "pulley towards it", path=path, where=where, hint="check the radius' unit (m)")
    return pulleys


CALIBRATION_MAX_M = 0.1  # a stated 1σ above 10 cm is a unit slip (mm for m), not a calibration


def _calibration(doc: dict[str, Any], path: str | Path) -> Calibration | None:
    """The optional ``[calibration]`` table: 1σ (m) of the exit-point coordinates and of l0."""
    c = doc.get("calibration")
    if c is None:
        return None
    for key in ("exit_point", "l0"):
        v = float(c.get(key, 0.0))
        if not 0.0 <= v <= CALIBRATION_MAX_M:
            raise ConfigError(f"{v:g} m is not a plausible calibration 1σ (expected 0 to {CALIBRATION_MAX_M:g} m)",
                              path=path, where=f"calibration.{key}", hint="SI units: 1 mm is 0.001")
    return Calibration(exit_point=float(c.get("exit_point", 0.0)), l0=float(c.get("l0", 0.0)))


COGGING_MAX_PERIODS = 100_000  # as `cdpr simulate --cogging-periods`


def _cogging(doc: dict[str, Any], n: int, path: str | Path) -> dict[str, np.ndarray]:
    """The optional ``[cogging]`` table: the Coulomb level's ripple ρ, periods N and phase φ per cable."""
    c = doc.get("cogging")
    if c is None:
        return {}
    out = {}
    for key, field_, default in (("ripple", "coulomb_ripple", None), ("periods", "cogging_periods", None),
                                 ("phase", "cogging_phase", 0.0)):
        v = np.asarray(c.get(key, default), dtype=float)
        if v.ndim == 1 and v.size != n:
            raise ConfigError(f"{v.size} values for {n} cables", path=path, where=f"cogging.{key}",
                              hint="one number for every cable, or one per cable")
        v = np.broadcast_to(v, (n,))
        for i, x in enumerate(v, start=1):
            bad = {"ripple": not 0.0 <= x < 1.0,
                   "periods": not (x == round(x) and 1 <= x <= COGGING_MAX_PERIODS)}.get(key, False)
            if bad:
                what = ("must be in [0, 1) (a fraction of the Coulomb level)" if key == "ripple" else
                        f"must be a whole number of periods per revolution from 1 to {COGGING_MAX_PERIODS}")
                where = f"cogging.{key}" + (f"[{i}]" if np.ndim(c.get(key)) else "")
                raise ConfigError(f"{what}, got {x:g}", path=path, where=where)
        out[field_] = v.copy()
    return out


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
        if robot.pulleys is not None and robot.pulleys.radius[i] > 0:
            out.append(f"pulley = {{ radius = {num(robot.pulleys.radius[i])}, axis = {vec(robot.pulleys.axis[i])} }}")
    if np.any(robot.coulomb_ripple != 0):
        out += ["", "[cogging]", f"ripple = {vec(robot.coulomb_ripple)}", f"periods = {vec(robot.cogging_periods)}",
                f"phase = {vec(robot.cogging_phase)}"]
    if robot.calibration is not None:
        out += ["", "[calibration]", f"exit_point = {num(robot.calibration.exit_point)}",
                f"l0 = {num(robot.calibration.l0)}"]
    return "\n".join(out) + "\n"


TUNINGS_DIR = Path(__file__).resolve().parent / "tunings"
R_PLAUSIBLE = (1e-20, 1e2)  # rad²: an encoder count of 2^-30 rev to 10 rad of noise
BLOCK_MAX = 1e12  # the largest diagonal entry of Q or P0 that float64 arithmetic of the filter survives


@dataclass(frozen=True)
class TuningFile:
    """A parsed tuning file: the filter's covariances and the formulation parameters.

    A ``[sensors]`` file has no covariances yet: ``tuning`` is None and ``sensors`` says how to build them
    for a log (:func:`cdpr_cli.core.estimators.tuning.sensors_tuning`)."""

    tuning: Tuning | None
    alpha: float
    xi: float
    omega: float
    chi: float
    phi: float
    source: str
    sensors: SensorSpec | None = None
    name: str = ""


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
    r = float(doc["R"]["theta"]) if "R" in doc else R_PLAUSIBLE[0]  # a [sensors] file: R is built per log
    if not R_PLAUSIBLE[0] <= r <= R_PLAUSIBLE[1]:  # 1e-300: the innovation covariance is singular in float64
        raise ConfigError(f"{r:g} rad² is not a plausible angle variance (expected {R_PLAUSIBLE[0]:g} to "
                          f"{R_PLAUSIBLE[1]:g} rad²)", path=p, where="R.theta",
                          hint="R is the variance of one angle: (1 mrad)² = 1e-6")
    for key in ("Q", "P0"):
        for name, v in doc.get(key, {}).items():
            if isinstance(v, int | float) and not 0 <= float(v) <= BLOCK_MAX:
                raise ConfigError(f"{float(v):g} is not a plausible variance (expected 0 to {BLOCK_MAX:g})", path=p,
                                  where=f"{key}.{name}")

    def block(key: str) -> Block4:
        b = doc[key]
        return Block4(pd=float(b["pd"]), thetad=float(b["thetad"]), p=float(b["p"]), theta=float(b["theta"]))

    pen = doc.get("penalty", {})
    bg = doc.get("baumgarte", {})
    name = doc.get("tuning", {}).get("name", p.stem)
    cons = doc.get("constraints")
    constraints = Constraints(float(cons["phi"]), float(cons["phi_dot"])) if cons else None
    tuning, spec = None, None
    if "sensors" in doc:
        if constraints is None:
            raise ConfigError("a [sensors] tuning needs a [constraints] table (phi, phi_dot)", where=str(p))
        spec = SensorSpec(model_torque=float(doc["sensors"]["model_torque"]),
                          model_force=float(doc["sensors"].get("model_force", 0.0)),
                          r_scale=float(doc["sensors"].get("r_scale", 1.0)),
                          disturbance_torque=float(doc["sensors"].get("disturbance_torque", 0.0)),
                          disturbance_fraction=float(doc["sensors"].get("disturbance_fraction", 0.0)),
                          disturbance_time=float(doc["sensors"].get("disturbance_time", 0.1)),
                          constraint_phi=constraints.phi, constraint_phi_dot=constraints.phi_dot, p0=block("P0"))
    else:
        tuning = Tuning(q=block("Q"), r=float(doc["R"]["theta"]), p0=block("P0"), name=name, constraints=constraints)
    return TuningFile(
        tuning=tuning, sensors=spec, name=name,
        alpha=float(pen.get("alpha", 1e7)), xi=float(pen.get("xi", 1.0)), omega=float(pen.get("omega", 10.0)),
        chi=float(bg.get("chi", 1e3)), phi=float(bg.get("phi", 1e3)), source=str(p),
    )
