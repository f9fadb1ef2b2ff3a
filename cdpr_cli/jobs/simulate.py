"""`cdpr simulate`: a ground-truth log of the robot following a trajectory (paper §4.2, §5.5, §5.6).

``run(config) -> SimulateResult`` loads the robot file (the *nominal* robot, which the controller
uses), draws the *true* robot when a calibration error is asked for, builds the trajectory and the
sensor models, runs :func:`cdpr_cli.core.simulation.simulate.simulate` and writes the log with
:func:`cdpr_cli.ingest.write_log` (format by the output's extension).

What the log holds:

* ``theta`` — the angle-sensor readings in the robot file's convention, angle_sign·θ + angle_offset;
* ``effort`` — drive currents (A) = commanded torque / k_t + noise, or torques (N m) + noise when the
  robot file has no torque_constant; in the model's sign (τ as in J θ̈ = τ + r T), like ``k_t i`` of eq 48;
* ``truth`` — p, ṗ of the true robot and its θ, θ̇ (model convention, θ = (l − l0)/r of the *true*
  l0) and cable tensions, at the sample times;
* metadata ``true_robot_toml`` (the robot the truth was integrated with), ``nominal_robot_toml`` (the
  robot file), ``simulate_settings`` (JSON: every option and derived setting, so a log documents how it
  was made) and ``generator``. ``t0_ns`` is 0, so one seed reproduces a file bit for bit.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.atomic import check_output
from cdpr_cli.config import read_toml, robot_to_toml
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation import rigid as rigid_simulate
from cdpr_cli.core.simulation import trajectories
from cdpr_cli.core.simulation.control import (
    COULOMB_FF_EPSILON,
    COULOMB_GUARD_SPEED,
    COULOMB_GUARD_TIME,
    default_gains,
    workspace_room,
)
from cdpr_cli.core.simulation.sensors import CurrentSensor, Encoder, Resolver, TorqueSensor
from cdpr_cli.core.simulation.simulate import Simulation, SimulationSettings, perturb_geometry, sample_count, simulate
from cdpr_cli.errors import ConfigError, InputError
from cdpr_cli.ingest import write_log
from cdpr_cli.inputs import read_input
from cdpr_cli.limits import MAX_TOML_BYTES
from cdpr_cli.log import Log, Truth
from cdpr_cli.progress import NoProgress, Progress
from cdpr_cli.rigid_config import load_any_robot, rigid_robot_to_toml
from cdpr_cli.schemas_util import validate

TRAJECTORIES = ("line", "circle", "spiral", "waypoints")
SENSORS = ("encoder", "resolver")
OUTPUT_EXTENSIONS = (".mcap", ".csv")
MAX_SAMPLES = 20_000_000  # a guard against typos such as --rate 1e9
MIN_SAMPLES = 10  # fewer is no log to estimate from (a typo such as --rate 1e-3)
MAX_RESOLVER_NOISE = 1.0  # rad, 1σ: more is no angle sensor (and the controller it feeds runs away)
MAX_CURRENT_NOISE = 100.0  # A, 1σ: ten thousand times the default, beyond any motor's current
MAX_TORQUE_NOISE = 100.0  # N m, 1σ: likewise


@dataclass(frozen=True)
class SimulateConfig:
    """Everything `cdpr simulate` was asked to do (built by the CLI, tests or scripts)."""

    output: str
    trajectory: str = "line"
    waypoints: str | None = None
    robot: str | None = None
    sensor: str = "encoder"
    ppr: int = 150
    resolver_bits: int = 16
    resolver_noise: float = 5e-5  # rad
    rate: float = 1000.0  # Hz
    friction: bool = True
    current_noise: float = 0.01  # A
    torque_noise: float = 0.003  # N m, when the robot file has no torque constant
    calibration_error_mm: float = 0.0
    duration: float | None = None  # s of the main motion; None = the trajectory's default
    seed: int = 0
    min_tension: float = 5.0  # N
    calibration_seed: int | None = None  # seed of the calibration-error draw; None = ``seed``
    # Coulomb level varies by ±ripple (paper §5.4: 0.15–0.21 N m around 0.18); None: the robot file's [cogging], else
    # DEFAULT_RIPPLE. Ripple periods per winch revolution (48 per motor revolution × any gear ratio); None: likewise
    friction_ripple: float | None = None
    cogging_periods: int | None = None


@dataclass(frozen=True, eq=False)
class SimulateResult:
    """The written log, the raw simulation and a summary of what was measured."""

    config: SimulateConfig
    log: Log
    simulation: Simulation | rigid_simulate.RigidSimulation
    summary: dict[str, object]


def _check(cfg: SimulateConfig) -> None:
    def positive(value: float, where: str, unit: str) -> None:
        if not np.isfinite(value) or value <= 0:
            raise ConfigError(f"must be a positive number of {unit}, got {value!r}", where=where)

    def non_negative(value: float, where: str, unit: str) -> None:
        if not np.isfinite(value) or value < 0:
            raise ConfigError(f"must be zero or a positive number of {unit}, got {value!r}", where=where)

    if cfg.trajectory not in TRAJECTORIES:
        raise ConfigError(f"unknown trajectory {cfg.trajectory!r}", where="--trajectory", hint=", ".join(TRAJECTORIES))
    if cfg.trajectory == "waypoints" and cfg.waypoints is None:
        raise ConfigError("--trajectory waypoints needs a file", where="--waypoints",
                          hint="a TOML file (schemas/waypoints.schema.json) or a CSV file x,y,z,duration[,dwell]")
    if cfg.trajectory != "waypoints" and cfg.waypoints is not None:
        raise ConfigError(f"given with --trajectory {cfg.trajectory}", where="--waypoints",
                          hint="use --trajectory waypoints")
    if cfg.sensor not in SENSORS:
        raise ConfigError(f"unknown sensor {cfg.sensor!r}", where="--sensor", hint=", ".join(SENSORS))
    if not 1 <= cfg.ppr <= 10_000_000:
        raise ConfigError(f"must be a whole number of pulses per revolution ≥ 1, got {cfg.ppr}", where="--ppr")
    if not 4 <= cfg.resolver_bits <= 32:
        raise ConfigError(f"must be between 4 and 32, got {cfg.resolver_bits}", where="--resolver-bits")
    positive(cfg.rate, "--rate", "Hz")
    if cfg.friction_ripple is not None and not (np.isfinite(cfg.friction_ripple) and 0 <= cfg.friction_ripple < 1):
        raise ConfigError(f"must be in [0, 1) (a fraction of the Coulomb level), got {cfg.friction_ripple!r}",
                          where="--friction-ripple")
    if cfg.cogging_periods is not None and not 1 <= cfg.cogging_periods <= 100_000:
        raise ConfigError(f"must be a whole number of periods per revolution ≥ 1, got {cfg.cogging_periods}",
                          where="--cogging-periods")
    positive(cfg.min_tension, "--min-tension", "N")
    for value, where, unit in ((cfg.resolver_noise, "--resolver-noise", "rad"),
                               (cfg.current_noise, "--current-noise", "A"), (cfg.torque_noise, "--torque-noise", "N m"),
                               (cfg.calibration_error_mm, "--calibration-error", "mm")):
        non_negative(value, where, unit)
    if cfg.resolver_noise > MAX_RESOLVER_NOISE:
        raise ConfigError(f"{cfg.resolver_noise:g} rad is not a resolver's noise (at most {MAX_RESOLVER_NOISE:g} rad)",
                          where="--resolver-noise", hint="give the 1σ noise in rad, e.g. 5e-5")
    for value, where, unit, most in ((cfg.current_noise, "--current-noise", "A", MAX_CURRENT_NOISE),
                                     (cfg.torque_noise, "--torque-noise", "N m", MAX_TORQUE_NOISE)):
        if value > most:  # (1e300: a log of nothing but noise, written with exit 0)
            raise ConfigError(f"must be a 1σ noise from 0 to {most:g} {unit}, got {value:g}", where=where)
    if cfg.calibration_error_mm > 100:
        raise ConfigError(f"{cfg.calibration_error_mm} mm is not a calibration error", where="--calibration-error",
                          hint="give the standard deviation per coordinate in mm, e.g. 1")
    if cfg.duration is not None:
        positive(cfg.duration, "--duration", "seconds")
    for seed, where in ((cfg.seed, "--seed"), (cfg.calibration_seed, "--calibration-seed")):
        if seed is not None and not 0 <= seed < 2**63:
            raise ConfigError(f"must be a non-negative integer, got {seed}", where=where)
    out = Path(cfg.output)
    if out.suffix.lower() not in OUTPUT_EXTENSIONS:
        raise ConfigError(f"cannot tell the log format from the extension {out.suffix!r}", path=out,
                          hint="use " + " or ".join(OUTPUT_EXTENSIONS))
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise InputError("output directory does not exist", path=parent)
    if out.is_dir():
        raise InputError("is a directory", path=out)


@dataclass(frozen=True, eq=False)
class Waypoints:
    """A waypoint file's motion: ``start`` (3,), ``points`` (k, 3) m, ``durations`` and ``dwell`` (k,) s, ``rest`` s,
    and the platform's roll–pitch–yaw ``rpy`` (k, 3) rad at each point and ``start_rpy`` (3,), None when the file
    gives no orientation (a point mass, or a rigid platform held at its home orientation)."""

    start: np.ndarray
    points: np.ndarray
    durations: np.ndarray
    dwell: np.ndarray
    rest: float
    rpy: np.ndarray | None = None
    start_rpy: np.ndarray | None = None


WAYPOINT_COLUMNS = ("x", "y", "z", "duration", "dwell", "roll", "pitch", "yaw")
RPY = ("roll", "pitch", "yaw")


def read_waypoints(path: str | Path, home: np.ndarray) -> Waypoints:
    """A TOML or CSV waypoint file.

    TOML: ``schemas/waypoints.schema.json``. CSV: a header line naming the columns x, y, z, duration, optionally
    dwell, and roll, pitch, yaw (degrees, all three or none), in any order, one point per line, ``#`` comment lines;
    the start is ``home``. Angles in degrees in both, returned in radians.
    """
    p = Path(path)
    if p.suffix.lower() == ".csv":
        table, has_rpy = _read_waypoints_csv(p)
        return Waypoints(np.asarray(home, float), table[:, :3], table[:, 3], table[:, 4], trajectories.DEFAULT_REST,
                         np.radians(table[:, 5:8]) if has_rpy else None, np.zeros(3) if has_rpy else None)
    doc = read_toml(p)
    validate(doc, "waypoints", path=p, index_base=1)
    start = np.array(doc.get("start", home), float)
    pts = np.array([w["p"] for w in doc["waypoint"]], float)
    dur = np.array([w["duration"] for w in doc["waypoint"]], float)
    dwell = np.array([w.get("dwell", 0.0) for w in doc["waypoint"]], float)
    has_rpy = "start_rpy" in doc or any("rpy" in w for w in doc["waypoint"])
    rpy = np.radians([w.get("rpy", [0.0, 0.0, 0.0]) for w in doc["waypoint"]]) if has_rpy else None
    start_rpy = np.radians(doc.get("start_rpy", [0.0, 0.0, 0.0])) if has_rpy else None
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(start))):
        raise ConfigError("a coordinate is not finite", path=p, where="waypoint[*].p")
    if has_rpy and not (np.all(np.isfinite(rpy)) and np.all(np.isfinite(start_rpy))):
        raise ConfigError("an angle is not finite", path=p, where="waypoint[*].rpy")
    return Waypoints(start, pts, dur, dwell, float(doc.get("rest", trajectories.DEFAULT_REST)), rpy, start_rpy)


def _read_waypoints_csv(p: Path) -> tuple[np.ndarray, bool]:
    """The CSV's (k, 8) table in :data:`WAYPOINT_COLUMNS` order (absent columns 0) and whether it has roll–pitch–yaw."""
    try:
        text = read_input(p, MAX_TOML_BYTES, what="a waypoints file may be", error=ConfigError).decode("utf-8-sig")
    except FileNotFoundError:
        raise ConfigError("no such file", path=p) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read: {exc}", path=p) from None
    rows = [(i, r) for i, r in enumerate(csv.reader(io.StringIO(text)), start=1)
            if r and not r[0].lstrip().startswith("#") and any(c.strip() for c in r)]
    header_hint = "header: x,y,z,duration[,dwell][,roll,pitch,yaw]"
    if not rows:
        raise ConfigError("no header line and no waypoint", path=p, hint=header_hint)
    line, header = rows[0]
    names = [h.strip().lower() for h in header]
    unknown = [h for h in names if h not in WAYPOINT_COLUMNS]
    some_rpy = [k for k in RPY if k in names]
    if (unknown or any(k not in names for k in ("x", "y", "z", "duration")) or len(set(names)) != len(names)
            or len(some_rpy) not in (0, 3)):
        raise ConfigError(f"header {','.join(header)!r} is not x,y,z,duration[,dwell][,roll,pitch,yaw]", path=p,
                          where=f"line {line}")
    if len(rows) == 1:
        raise ConfigError("no waypoint after the header", path=p)
    col = {k: names.index(k) for k in names}
    table = np.zeros((len(rows) - 1, len(WAYPOINT_COLUMNS)))
    for k, (line, row) in enumerate(rows[1:]):
        if len(row) != len(names):
            raise ConfigError(f"{len(row)} values, the header has {len(names)}", path=p, where=f"line {line}")
        for j, key in enumerate(WAYPOINT_COLUMNS):
            if key not in col:
                continue
            cell = row[col[key]].strip()
            try:
                value = float(cell)
            except ValueError:
                raise ConfigError(f"{key} {cell!r} is not a number", path=p, where=f"line {line}") from None
            if not np.isfinite(value):
                raise ConfigError(f"{key} is not finite", path=p, where=f"line {line}")
            if (key == "duration" and value <= 0) or (key == "dwell" and value < 0):
                raise ConfigError(f"{key} must be {'positive' if key == 'duration' else '≥ 0'}, got {cell}",
                                  path=p, where=f"line {line}")
            table[k, j] = value
    return table, bool(some_rpy)


SCALED = ("line", "circle", "spiral")  # the trajectories sized by trajectory_scale
PAPER_ROOM = 0.845  # m: the paper robot's home lies this far from its workspace's border (x = 0 and x = 1.69 m)


def trajectory_scale(robot: Robot) -> float:
    """How much the line, circle and spiral shrink on ``robot``: its room around home over the paper robot's, ≤ 1.

    The room is the distance from home to the nearest face of the statically feasible region
    (:func:`cdpr_cli.core.simulation.control.workspace_room`). A robot with at least the paper's room (ratio ≥ 1 − 1e-6,
    the paper robot itself included) gets the paper's sizes unchanged.
    """
    ratio = workspace_room(robot, robot.home) / PAPER_ROOM
    return 1.0 if ratio >= 1.0 - 1e-6 else max(ratio, 0.0)


def build_trajectory(cfg: SimulateConfig, robot: Robot) -> trajectories.Trajectory:
    """The desired motion; ``cfg.duration`` replaces the duration of the main motion.

    The line, circle and spiral are the paper's about the robot's own home (the line keeps its offsets from
    the paper robot's home), scaled by :func:`trajectory_scale` to fit a smaller frame.
    """
    kw = {} if cfg.duration is None else {"duration": cfg.duration}
    scale = trajectory_scale(robot) if cfg.trajectory in SCALED else 1.0
    if cfg.trajectory == "line":
        return trajectories.line(*trajectories.line_about(robot.home, scale), **kw)
    if cfg.trajectory == "circle":
        return trajectories.circle(robot.home, radius=trajectories.CIRCLE_RADIUS * scale, **kw)
    if cfg.trajectory == "spiral":
        return trajectories.spiral(robot.home, radius=trajectories.SPIRAL_RADIUS * scale,
                                   rise=trajectories.SPIRAL_RISE * scale, **kw)
    w = read_waypoints(cfg.waypoints, robot.home)  # type: ignore[arg-type]
    if w.rpy is not None:
        raise ConfigError("gives an orientation (roll, pitch, yaw), which a point-mass end effector does not have",
                          path=cfg.waypoints, hint="drop the angles, or use a rigid-platform robot file")
    return trajectories.waypoints(w.start, w.points, w.durations, w.dwell, rest=w.rest, total=cfg.duration)


def _sensors(cfg: SimulateConfig, robot: Robot):
    angle = Encoder(cfg.ppr) if cfg.sensor == "encoder" else Resolver(cfg.resolver_bits, cfg.resolver_noise)
    if robot.torque_constant is not None:
        return angle, CurrentSensor(np.array(robot.torque_constant), cfg.current_noise)
    return angle, TorqueSensor(cfg.torque_noise)


DEFAULT_RIPPLE = 1.0 / 6.0  # the true motors' ripple when neither the option nor the robot file states one
DEFAULT_COGGING = 48


def _scalar(v: np.ndarray, kind: type) -> object:
    """One value when every motor has it, else the list (as the recorded options and settings hold it)."""
    return kind(v[0]) if np.all(v == v[0]) else [kind(x) for x in v]


def resolve_cogging(cfg: SimulateConfig, robot: Robot) -> tuple[SimulateConfig, object]:
    """The true motors' ripple and periods: an option overrides, else the robot file's ``[cogging]``, else the
    defaults; returns the config with them filled in (what the log records) and the phase (the file's, else 0)."""
    stated = bool(np.any(robot.cogging_periods != 0))  # a [cogging] table (periods ≥ 1 when it is there)
    rip = cfg.friction_ripple if cfg.friction_ripple is not None else (
        _scalar(robot.coulomb_ripple, float) if stated else DEFAULT_RIPPLE)
    cog = cfg.cogging_periods if cfg.cogging_periods is not None else (
        _scalar(robot.cogging_periods, int) if stated else DEFAULT_COGGING)
    phase = _scalar(robot.cogging_phase, float) if stated else 0.0
    return replace(cfg, friction_ripple=rip, cogging_periods=cog), phase


def settings_document(cfg: SimulateConfig, settings: SimulationSettings, robot: Robot, angle, effort,
                      traj: trajectories.Trajectory) -> dict[str, object]:
    """Every option and derived setting, JSON-ready (stored in the log's ``simulate_settings``)."""
    gains = default_gains(robot)
    options = asdict(cfg)
    options.pop("output")
    return {
        "options": options,
        "trajectory": {"name": traj.name, "duration_s": traj.duration,
                       "segments": [{k: v for k, v in asdict(s).items() if v or k in ("kind", "duration")}
                                    for s in traj.segments]},
        "integration": {"method": "RK4 on (p, p_dot), projection-matrix model", "sample_rate_hz": settings.rate,
                        "substeps": settings.substeps, "substep_s": settings.dt / settings.substeps,
                        "torque_hold": "zero-order hold over each sample period"},
        "friction": {"coulomb": cfg.friction, "ripple": settings.friction_ripple,
                     "cogging_periods_per_rev": settings.friction_cogging, "epsilon_rad_s": settings.friction_epsilon,
                     **({"phase_rad": settings.friction_phase, "ripple_from": "robot file [cogging]"}
                        if np.any(robot.cogging_periods != 0) else {})},
        "controller": {"kp_Nm_per_rad": gains.kp.tolist(), "kd_Nms_per_rad": gains.kd.tolist(),
                       "speed_cutoff_hz": gains.speed_cutoff_hz, "min_tension_N": settings.min_tension,
                       "deadband_rad": angle.step if settings.pd_deadband is None else settings.pd_deadband,
                       "coulomb_compensation": cfg.friction, "coulomb_ff_epsilon_rad_s": COULOMB_FF_EPSILON,
                       "coulomb_guard_time_s": COULOMB_GUARD_TIME, "coulomb_guard_speed_rad_s": COULOMB_GUARD_SPEED},
        "angle_sensor": angle.describe(),
        "effort_sensor": effort.describe(),
        "calibration_error_m": cfg.calibration_error_mm / 1000.0,
        "seed": cfg.seed,
    }


def to_log(sim: Simulation, nominal: Robot, metadata: dict[str, str]) -> Log:
    """The simulation as a :class:`Log` in the robot file's angle convention, with truth."""
    return Log(
        t=sim.t, theta=nominal.angle_sign * sim.theta_measured + nominal.angle_offset, effort=sim.effort,
        effort_kind=sim.effort_kind,  # type: ignore[arg-type]
        t0_ns=0, truth=Truth(p=sim.p, v=sim.v, theta=sim.theta, omega=sim.omega, tension=sim.tension),
        motor_names=nominal.motor_names, robot_name=nominal.name, source="cdpr simulate", metadata=metadata,
    )


def _sample_count(duration: float, rate: float) -> int:
    """The samples of ``duration`` s at ``rate`` Hz, refused beyond MAX_SAMPLES or below MIN_SAMPLES."""
    n_samples = sample_count(duration, rate)
    if n_samples > MAX_SAMPLES:
        raise ConfigError(f"{duration:g} s at {rate:g} Hz is {n_samples} samples, more than {MAX_SAMPLES}",
                          where="--rate", hint="lower --rate or --duration")
    if n_samples < MIN_SAMPLES:  # (--rate 1e-300 wrote a log of one sample)
        raise ConfigError(f"{duration:g} s at {rate:g} Hz is {n_samples} sample(s), fewer than {MIN_SAMPLES}",
                          where="--rate", hint="raise --rate or --duration")
    return n_samples


def _advance(progress: Progress, n_samples: int, name: str):  # noqa: ANN202 - the simulator's progress callback
    """The simulator's ``progress(k)``: the bar starts once the plan is accepted (no bar before an error)."""
    started = []

    def advance(k: int) -> None:
        if not started:
            started.append(True)
            progress.start(n_samples, f"simulating {name}")
        progress.advance(k)

    return advance


@contextlib.contextmanager
def _waypoint_file_named(cfg: SimulateConfig) -> Iterator[None]:
    """A refusal of the motion (a pose outside the workspace, a slack cable) names the waypoint file it came from."""
    try:
        yield
    except ConfigError as err:
        if cfg.trajectory != "waypoints" or err.path:
            raise
        raise ConfigError(err.what, path=cfg.waypoints, where=err.where, hint=err.hint) from None

def run(cfg: SimulateConfig, progress: Progress | None = None) -> SimulateResult:
    """Simulate, write ``cfg.output`` atomically, and summarise (see the module docstring)."""
    progress = progress or NoProgress()
    check_output(cfg.output, [cfg.robot, cfg.waypoints], kind="file")
    _check(cfg)
    robot = load_any_robot(cfg.robot)
    if isinstance(robot, RigidRobot):
        return run_rigid(cfg, robot, progress)
    cfg, phase = resolve_cogging(cfg, robot)
    traj = build_trajectory(cfg, robot)
    settings = SimulationSettings(rate=cfg.rate, min_tension=cfg.min_tension, friction=cfg.friction,
                                  friction_ripple=cfg.friction_ripple, friction_cogging=cfg.cogging_periods,
                                  friction_phase=phase)
    n_samples = _sample_count(traj.duration, cfg.rate)
    rng = np.random.default_rng(cfg.seed)
    true_robot = perturb_geometry(robot, cfg.calibration_error_mm / 1000.0, rng)
    if cfg.calibration_seed is not None:  # several logs of one true robot, each with its own noise
        true_robot = perturb_geometry(robot, cfg.calibration_error_mm / 1000.0,
                                      np.random.default_rng(cfg.calibration_seed))
    angle, effort = _sensors(cfg, robot)
    advance = _advance(progress, n_samples, traj.name)
    t0 = time.perf_counter()
    with _waypoint_file_named(cfg):
        sim = simulate(robot, traj, angle, effort, rng, settings, true_robot=true_robot, progress=advance)
    wall = time.perf_counter() - t0
    metadata = {
        "generator": f"cdpr {__version__} simulate",
        "true_robot_toml": robot_to_toml(true_robot),
        "nominal_robot_toml": robot_to_toml(robot),
        "simulate_settings": json.dumps(settings_document(cfg, settings, robot, angle, effort, traj), sort_keys=True),
    }
    log = to_log(sim, robot, metadata)
    write_log(log, cfg.output)
    t_low, t_at, i_low = sim.min_tension()
    err = sim.tracking_error
    summary: dict[str, object] = {
        "output": str(cfg.output),
        "trajectory": traj.name,
        "samples": log.n_samples,
        "duration_s": log.duration,
        "rate_hz": cfg.rate,
        "motors": robot.n,
        "sensor": cfg.sensor,
        "effort": sim.effort_kind,
        "substeps": sim.substeps,
        "max_abs_phi_m2": sim.max_abs_phi,
        "min_tension_N": t_low,
        "min_tension_cable": i_low + 1,
        "min_tension_t_s": t_at,
        "tracking_rms_m": float(np.sqrt(np.mean(err**2))),
        "tracking_max_m": float(err.max()),
        "calibration_error_mm": cfg.calibration_error_mm,
        "seed": cfg.seed,
        "simulation_wall_s": wall,
    }
    scale = trajectory_scale(robot) if cfg.trajectory in SCALED else 1.0
    if scale != 1.0:  # only then: the paper robot's summary is unchanged
        summary["trajectory_scale"] = scale
    return SimulateResult(config=cfg, log=log, simulation=sim, summary=summary)


# ---- rigid platforms ---------------------------------------------------------------------------------------------

RIGID_TRAJECTORIES = ("line", "circle", "waypoints")
RIGID_CIRCLE_RADIUS = 0.2  # m
RIGID_TILT_DEG = 10.0  # the spatial platform's tilt along the circle
RIGID_LINE_HALF = (0.2, 0.15, 0.1)  # m: the line runs from home − this to home + this (z = 0 on a planar robot)
RIGID_ROTATION_DEG = 15.0  # the platform's turn about z along the line
# s: the truth's RK4 substep without Coulomb friction, whose smooth sign is what needs 0.1 ms
# (core.simulation.simulate);
# the rigid cables and the PD loop are not stiff
RIGID_SMOOTH_SUBSTEP = 1e-3


def build_rigid_trajectory(cfg: SimulateConfig, robot: RigidRobot) -> rigid_simulate.PoseTrajectory:
    """``circle``: :func:`~cdpr_cli.core.simulation.rigid.tilted_circle` of 0.2 m about home, tilted 10° (a planar
    platform: no tilt); ``line``: :func:`~cdpr_cli.core.simulation.rigid.rotating_line` through home turning 15°."""
    home = np.asarray(robot.cables.home, float)
    kw = {} if cfg.duration is None else {"duration": cfg.duration}
    planar = robot.kind == "planar"
    if cfg.trajectory == "circle":
        return rigid_simulate.tilted_circle(home, radius=RIGID_CIRCLE_RADIUS,
                                            tilt=0.0 if planar else np.radians(RIGID_TILT_DEG), **kw)
    if cfg.trajectory == "waypoints":
        return rigid_waypoints(cfg, robot)
    half = np.array(RIGID_LINE_HALF) * ([1.0, 1.0, 0.0] if planar else 1.0)
    return rigid_simulate.rotating_line(home - half, home + half, rotation=np.radians(RIGID_ROTATION_DEG), **kw)


def rigid_waypoints(cfg: SimulateConfig, robot: RigidRobot) -> rigid_simulate.PoseTrajectory:
    """The waypoint file's motion of the platform origin (default start: home) and, when it gives roll–pitch–yaw, its
    orientation (default: home's, the identity); a planar platform turns about z only."""
    w = read_waypoints(cfg.waypoints, np.asarray(robot.cables.home, float))  # type: ignore[arg-type]
    rpy = np.zeros_like(w.points) if w.rpy is None else w.rpy
    start_rpy = np.zeros(3) if w.start_rpy is None else w.start_rpy
    if robot.kind == "planar" and (np.any(rpy[:, :2] != 0) or np.any(start_rpy[:2] != 0)
                                   or np.any(np.append(w.points[:, 2], w.start[2]) != 0)):
        raise ConfigError("a planar platform moves in z = 0 and turns about z only: a waypoint has z, roll or pitch "
                          "≠ 0", path=cfg.waypoints)
    return rigid_simulate.pose_waypoints(w.start, w.points, rpy, w.durations, w.dwell, rest=w.rest,
                                         total=cfg.duration, start_rpy=start_rpy)

def _check_rigid(cfg: SimulateConfig, robot: RigidRobot) -> None:
    """What the rigid-platform simulator does not model yet, refused in one line."""
    kind = f"a {robot.kind} rigid platform"
    if cfg.trajectory not in RIGID_TRAJECTORIES:
        raise ConfigError(f"{cfg.trajectory!r} is not available for {kind} yet", where="--trajectory",
                          hint=f"use {' or '.join(RIGID_TRAJECTORIES)} (with orientation)")
    if Path(cfg.output).suffix.lower() != ".mcap":
        raise ConfigError(f"the CSV layout does not carry the orientation truth of {kind} yet", where="--output",
                          hint="write a .mcap log")


def run_rigid(cfg: SimulateConfig, robot: RigidRobot, progress: Progress) -> SimulateResult:
    """`cdpr simulate` on a rigid-platform robot file: :func:`~cdpr_cli.core.simulation.rigid.simulate_rigid`, an MCAP
    log
    whose truth holds the platform frame origin's p, v and (channel /cdpr/platform_truth) its orientation and
    angular velocity; the summary of :func:`run` plus the orientation tracking."""
    _check_rigid(cfg, robot)
    cfg, phase = resolve_cogging(cfg, robot.cables)
    traj = build_rigid_trajectory(cfg, robot)
    settings = SimulationSettings(rate=cfg.rate, min_tension=cfg.min_tension, friction=cfg.friction,
                                  friction_ripple=cfg.friction_ripple, friction_cogging=cfg.cogging_periods,
                                  friction_phase=phase,
                                  max_substep=SimulationSettings.max_substep if cfg.friction else RIGID_SMOOTH_SUBSTEP)
    n_samples = _sample_count(traj.duration, cfg.rate)
    angle, effort = _sensors(cfg, robot.cables)
    # the geometry's own stream (the noise's is the seed's alone, as without an error): --calibration-seed or
    # the seed's second child
    geo_rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(2)[1] if cfg.calibration_seed is None
                                    else cfg.calibration_seed)
    true_robot = rigid_simulate.perturb_rigid_geometry(robot, cfg.calibration_error_mm / 1000.0, geo_rng)
    t0 = time.perf_counter()
    with _waypoint_file_named(cfg):
        sim = rigid_simulate.simulate_rigid(robot, traj, angle, effort, np.random.default_rng(cfg.seed), settings,
                                            progress=_advance(progress, n_samples, traj.name), true_robot=true_robot)
    wall = time.perf_counter() - t0
    doc = settings_document(cfg, settings, robot.cables, angle, effort, traj.position)
    doc["trajectory"]["name"] = traj.name
    doc["trajectory"]["orientation"] = {"angles": "R = Rz(psi) Rx(beta) Rz(gamma - psi), rad",
                                        "segments": [asdict(s) for s in traj.angles.segments]}
    doc["integration"]["method"] = ("RK4 on (r, e, v, omega) of the centre of mass, minimal-coordinate rigid-platform "
                                    "model, e renormalised every step")
    toml = rigid_robot_to_toml(robot)
    nominal = robot.cables
    log = Log(
        t=sim.t, theta=nominal.angle_sign * sim.theta_measured + nominal.angle_offset, effort=sim.effort,
        effort_kind=sim.effort_kind,  # type: ignore[arg-type]
        t0_ns=0, truth=Truth(p=sim.position, v=sim.velocity, theta=sim.theta, omega=sim.omega, tension=sim.tension,
                             quaternion=sim.quaternion, angular_velocity=sim.angular_velocity),
        motor_names=nominal.motor_names, robot_name=nominal.name, source="cdpr simulate",
        metadata={"generator": f"cdpr {__version__} simulate", "true_robot_toml": rigid_robot_to_toml(true_robot),
                  "nominal_robot_toml": toml,
                  "simulate_settings": json.dumps(doc, sort_keys=True)},
    )
    write_log(log, cfg.output)
    t_low, t_at, i_low = sim.min_tension()
    err = np.linalg.norm(sim.position - sim.position_desired, axis=1)
    cos_half = np.minimum(np.abs(np.einsum("ij,ij->i", sim.quaternion, sim.quaternion_desired)), 1.0)
    summary: dict[str, object] = {
        "output": str(cfg.output), "trajectory": traj.name, "platform": robot.kind, "samples": log.n_samples,
        "duration_s": log.duration, "rate_hz": cfg.rate, "motors": robot.n, "sensor": cfg.sensor,
        "effort": sim.effort_kind, "substeps": sim.substeps, "max_abs_phi_m2": float(np.abs(sim.phi).max()),
        "max_abs_norm_error": float(np.abs(sim.norm_error).max()), "min_tension_N": t_low,
        "min_tension_cable": i_low + 1, "min_tension_t_s": t_at, "tracking_rms_m": float(np.sqrt(np.mean(err**2))),
        "tracking_max_m": float(err.max()),
        "orientation_tracking_max_deg": float(np.degrees(2.0 * np.arccos(cos_half)).max()),
        "calibration_error_mm": cfg.calibration_error_mm, "seed": cfg.seed, "simulation_wall_s": wall,
    }
    return SimulateResult(config=cfg, log=log, simulation=sim, summary=summary)
