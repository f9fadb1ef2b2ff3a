"""`cdpr estimate` up to its filter: the robot, tuning and log read and checked, the filter configured and
its initial state (:func:`prepare` → :class:`Prepared`)."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cdpr_cli.config import load_robot, load_tuning
from cdpr_cli.core.checks.wiring import MIN_SAMPLES
from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators.ekf import (
    BaumgarteUnstable,
    FilterConfig,
    FilterDivergence,
    Tuning,
    calibrated_nis_limit,
    initial_state,
    input_torques,
    observability,
)
from cdpr_cli.core.estimators.registry import Estimator, FilterInputs
from cdpr_cli.core.estimators.tuning import without_disturbance
from cdpr_cli.core.evaluation.innovations import CableExcess, allowance, first_excess, normalised_squares
from cdpr_cli.core.kinematics import fk as kinematics
from cdpr_cli.core.mechanics.formulations import Formulation
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError, DivergenceError, InputError, warn
from cdpr_cli.ingest import read_log
from cdpr_cli.ingest.names import match_names
from cdpr_cli.ingest.timeline import Regularised, check_cable_speeds, regularise
from cdpr_cli.inputs import read_json_text
from cdpr_cli.interrupts import phase
from cdpr_cli.jobs.checks import calibrated_angles
from cdpr_cli.jobs.estimate_config import EstimateConfig
from cdpr_cli.log import Log
from cdpr_cli.options import MAX_GAIN
from cdpr_cli.rigid_config import refuse_rigid_log
from cdpr_cli.schemas_util import validate

FILTERS = tuple(estimators.FILTERS)
ENGINES = estimators.ENGINES
OBSERVABILITY_LIMIT = 0.01  # m or m/s: worst-direction std above this → warn
INITIAL_REACH_M = 100.0  # --initial farther than this from every exit point is no pose of the robot
SMOOTHERS = tuple(estimators.SMOOTHERS)


def make_formulation(cfg: EstimateConfig, tf) -> tuple[Formulation, dict[str, float]]:
    """The formulation of ``cfg.filter`` with the tuning file's parameters and any command-line overrides."""

    def pick(name: str) -> float:
        v = getattr(cfg, name)
        x = float(getattr(tf, name) if v is None else v)
        # α must be positive (eq 10 divides by nothing, but α ≤ 0 turns the penalty into a push); the damping
        # and stiffness terms may be 0 (no stabilisation) but not negative (an unstable constraint error).
        ok = np.isfinite(x) and (x > 0 if name == "alpha" else x >= 0)
        if not ok:
            raise ConfigError(f"{name} = {x:g} must be a finite number " + ("above 0" if name == "alpha" else
                              "of 0 or more"), where=f"--{name}" if v is not None else f"tuning {tf.name}")
        if x > MAX_GAIN:  # (omega = 1e300: its square overflows)
            raise ConfigError(f"{name} = {x:g} is out of range (at most {MAX_GAIN:g})",
                              where=f"--{name}" if v is not None else f"tuning {tf.name}")
        return x

    form = estimators.filter_kind(cfg.filter).formulation
    params = {name: pick(name) for name in form.parameters}
    return form(**params), params


def check_inputs(cfg: EstimateConfig, log: Log, robot: Robot) -> tuple[int, ...]:
    """The measured motors (1-based) of ``cfg`` on ``log`` of ``robot``, after the checks every estimate needs (the
    filter's name, motors, samples, efforts, --initial, --fk-cutoff, --mass-scale); refusals in one line."""
    if cfg.filter not in FILTERS:
        raise ConfigError(f"unknown filter {cfg.filter!r}", where="--filter", hint=", ".join(FILTERS))
    if log.n_motors != robot.n:
        raise InputError(
            f"log has {log.n_motors} motors but robot {robot.name!r} has {robot.n} cables", path=log.source,
            hint="pass the robot file of this log with --robot",
        )
    if log.n_samples < MIN_SAMPLES:  # a 2-sample log gave a confident estimate of nothing (issue 13)
        raise InputError(f"log has {log.n_samples} sample(s); an estimate needs at least {MIN_SAMPLES}",
                         path=log.source, hint="the wiring checks and the innovation test cannot judge fewer; "
                                               "record a longer log")
    sensors = tuple(range(1, robot.n + 1)) if cfg.sensors is None else tuple(cfg.sensors)
    if not sensors:
        raise ConfigError("no motor selected", where="--sensors")
    bad = [i for i in sensors if not 1 <= i <= robot.n]
    if bad:
        raise ConfigError(f"motor {bad[0]} does not exist (the robot has motors 1..{robot.n})", where="--sensors")
    if len(set(sensors)) != len(sensors):
        raise ConfigError("a motor is listed twice", where="--sensors")
    if log.effort_kind == "current" and robot.torque_constant is None:
        raise ConfigError(
            "the log carries motor currents but the robot file gives no torque_constant", where="cable[*]",
            hint="add torque_constant (N m/A) to every [[cable]] of the robot file",
        )
    if not np.all(np.isfinite(log.effort)):
        k = int(np.argmax(~np.all(np.isfinite(log.effort), axis=1)))
        raise InputError(f"motor {log.effort_kind} is missing or not finite", path=log.source,
                         where=f"t={log.t[k]:.6g} s")
    if cfg.initial is not None and not np.all(np.isfinite(cfg.initial)):
        raise ConfigError(f"must be finite x,y,z in metres, got {','.join(map(str, cfg.initial))}", where="--initial")
    if cfg.initial is not None:  # 1e308: the filter's first Jacobian is inf, a LinAlgError, not an estimate
        gap = np.abs(robot.exit_points - np.asarray(cfg.initial)).max(axis=1)  # (no squares: 1e308² is inf)
        if gap.min() > INITIAL_REACH_M:
            raise ConfigError(f"{','.join(f'{v:g}' for v in cfg.initial)} lies more than {INITIAL_REACH_M:g} m from "
                              "every exit point", where="--initial", hint="x,y,z in metres, in the robot file's frame")
    if not (np.isfinite(cfg.fk_cutoff_hz) and cfg.fk_cutoff_hz > 0):
        raise ConfigError(f"must be a positive frequency in Hz, got {cfg.fk_cutoff_hz:g}", where="--fk-cutoff")
    if cfg.mass_scale <= 0 or not np.isfinite(cfg.mass_scale):
        raise ConfigError(f"must be positive, got {cfg.mass_scale}", where="--mass-scale")
    if cfg.friction_comp == "coulomb" and not np.any(robot.coulomb_friction > 0):
        warn("--friction-comp coulomb: the robot file gives no coulomb_friction, nothing is compensated")
    for i in sensors:
        if not np.any(np.isfinite(log.theta[:, i - 1])):
            raise InputError(f"motor {i} ({log.motor_names[i - 1]}) has no finite angle", path=log.source,
                             hint="drop it from --sensors")
    return sensors


def _initial_position(cfg: EstimateConfig, robot: Robot, lengths0: np.ndarray, sensors: tuple[int, ...]):
    if cfg.initial is not None:
        return np.array(cfg.initial, dtype=float), "--initial"
    if len(sensors) >= 3 and np.all(np.isfinite(lengths0[[i - 1 for i in sensors]])):
        # the FK of every measured cable (a triplet's trilateration, or least squares over more): a robot of many
        # cables measured at 4 of them no longer starts from the first three, which may be nearly collinear
        name = (kinematics.all_cables_name(robot.n) if len(sensors) == robot.n
                else kinematics.scheme_name(sorted(i - 1 for i in sensors)))  # 0-based cables
        sol = kinematics.forward_kinematics(robot, lengths0[None, :], name)
        if not sol.flagged[0]:
            return sol.p[0].copy(), f"FK {name} at the first sample"
        warn(f"FK {name} at the first sample is infeasible; starting from the robot's home pose")
    return robot.home.copy(), "robot home pose"


FK_POSES = 200  # log samples (evenly spaced) whose all-cable FK poses the measured cables' span is judged at


def _fk_poses(robot: Robot, theta: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """The initial pose and the all-cable FK poses of up to :data:`FK_POSES` samples of the log (only the
    initial pose when some motor of the robot is not recorded there)."""
    rows = theta[:: max(1, -(-theta.shape[0] // FK_POSES))]
    rows = rows[np.all(np.isfinite(rows), axis=1)]
    if rows.shape[0] == 0 or robot.n <= kinematics.minimal_cables(robot):
        return p0[None, :]
    sol = kinematics.forward_kinematics(robot, robot.cable_lengths(rows))
    return np.vstack([p0, sol.p[~sol.flagged]])


ALONG_SAMPLES = 4  # later log samples the Gramian is tried at when the start leaves a direction unobserved


def _observability_along(robot: Robot, log: Log, theta: np.ndarray, fcfg: FilterConfig, s0: tuple[int, ...],
                         dt: float) -> list[tuple[float, object]]:
    """(t, :func:`~cdpr_cli.core.estimators.ekf.observability`) at up to :data:`ALONG_SAMPLES` evenly spaced later
    samples
    whose all-cable FK is defined, at the FK pose and velocity (central differences) with the logged torques:
    a pose of symmetry at rest (the start of a run, often) can hide what the motion then reveals."""
    n = log.n_samples
    out = []
    for k in np.linspace(1, n - 2, ALONG_SAMPLES + 2).astype(int)[1:-1]:
        rows = theta[k - 1:k + 2]
        if not np.all(np.isfinite(rows)) or n < 3:
            continue
        sol = kinematics.forward_kinematics(robot, robot.cable_lengths(rows))
        if sol.flagged.any():
            continue
        span_t = log.t[k + 1] - log.t[k - 1]
        pd = (sol.p[2] - sol.p[0]) / span_t
        tau = input_torques(robot, log.effort[k], log.effort_kind, (rows[2] - rows[0]) / span_t, fcfg, rows[1])
        out.append((float(log.t[k]), observability(robot, sol.p[1], pd, tau, s0, dt=dt)))
    return out


def revealed_later(sigma: Sequence[float], size: float, directions: Sequence[np.ndarray],
                   along: Callable[[], Sequence[tuple[float, object]]],
                   std: Callable[[object, np.ndarray], float]) -> tuple[dict[int, tuple[float, float]], int | None]:
    """Of the directions whose σ at the start is not within ``size`` (m), those a later sample of ``along()`` ((t,
    observability) pairs, asked for only then) fixes: direction → (t, σ) at the best of them; and the first direction
    none fixes (None when every one is fixed). ``std(observability, direction)`` is σ along a direction."""
    lost = [j for j, s in enumerate(sigma) if not s <= size]
    later: dict[int, tuple[float, float]] = {}
    if not lost:
        return later, None
    tries = along()
    for j in lost:
        best = min(((std(o, directions[j]), t) for t, o in tries), default=(np.inf, None))
        if best[0] <= size:
            later[j] = (best[1], best[0])
    gone = [j for j in lost if j not in later]
    return later, (gone[0] if gone else None)

def observability_block(robot: Robot, sensors: tuple[int, ...], p0: np.ndarray, poses: np.ndarray, obs,
                        along: Callable[[], Sequence[tuple[float, object]]] = tuple,
                        ) -> tuple[dict, str | None]:  # noqa: ANN001 - a core.estimators.ekf.Observability
    """What the measured cables (1-based ``sensors``) fix, before filtering: the directions their unit
    vectors do not span kinematically at ``poses`` (:func:`~cdpr_cli.core.kinematics.fk.kinematic_span`) and each
    one's σ through the dynamics after the Gramian's window at the start (``obs``). Returns metrics.json's
    block and its line (None when the cables fix every direction), a warning (``block["warned"]``) when some
    direction's σ exceeds :data:`OBSERVABILITY_LIMIT`, else a note. A direction the dynamics do not
    fix either — σ infinite or above the robot's own size at the start and at every (t, Observability) of
    ``along()`` (called only then) — is refused (ConfigError on --sensors)."""
    span = kinematics.kinematic_span(robot, [i - 1 for i in sensors], poses)
    sigma = [obs.position_std(d) for d in span.directions]
    names = "{" + ",".join(map(str, sensors)) + "}"
    fmt = ["[" + ", ".join(f"{v:.3g}" for v in d) + "]" for d in span.directions]
    size = float(np.linalg.norm(np.ptp(np.vstack([robot.exit_points, p0]), axis=0)))  # m
    later, j = revealed_later(sigma, size, span.directions, along, lambda o, d: o.position_std(d))
    if j is not None:
        s = sigma[j]
        raise ConfigError(f"motors {names} leave the position direction {fmt[j]} unobservable even through "
                          f"the dynamics: after {obs.window:g} s at the start its σ is "
                          f"{'infinite' if not np.isfinite(s) else f'{s:.3g} m'}, more than the robot's size "
                          f"({size:.3g} m), and no later sample of the log tried does better",
                          where="--sensors", hint="add a motor whose cable is not perpendicular to that "
                                                  "direction")
    block = {"kinematic": "full" if span.full else "partial",
             "unobserved_directions": [[float(v) for v in d] for d in span.directions],
             "sigma": [float(later[j][1] if j in later else s) for j, s in enumerate(sigma)],
             "condition": float(span.condition) if np.isfinite(span.condition) else None,
             "pose": [float(v) for v in span.pose],
             "window_s": float(obs.window),
             "worst_std": float(obs.worst_std) if np.isfinite(obs.worst_std) else None}
    if span.full:
        return {**block, "note": None, "warned": False}, None
    where = ("" if not np.isfinite(span.condition) else
             f" (their Jacobian's condition number is {span.condition:.3g} at p = "
             f"[{', '.join(f'{v:.3g}' for v in span.pose)}] m)")
    parts = []
    for j, (f, s) in enumerate(zip(fmt, sigma, strict=True)):
        t_, s_ = later.get(j, (None, s))
        parts.append(f"{f} to ±{s_ * 1e3:.3g} mm " + ("at the start" if t_ is None else
                                                      f"at t = {t_:.3g} s (unobservable at the start)"))
    dirs = "; ".join(parts)
    msg = (f"motors {names} do not fix the position kinematically{where}: only the dynamics fix direction"
           f"{'s' if len(fmt) > 1 else ''} {dirs} (σ after {obs.window:g} s of 1 mrad angle noise); this rests on "
           "the robot file's friction and mass model")
    # the dynamics fixing every such direction to OBSERVABILITY_LIMIT or better (the paper's {1,3}: 0.7 mm) is a
    # note, not a warning: two motors are the paper's own case (§5.3)
    warned = bool(max(block["sigma"]) > OBSERVABILITY_LIMIT)
    return {**block, "note": msg, "warned": warned}, msg


def disturbance_where_fixed(tuning: Tuning, robot: Robot, sensors: tuple[int, ...], poses: np.ndarray) -> Tuning:
    """The tuning's disturbance torques, kept only when the measured cables (1-based ``sensors``) fix the position
    kinematically at ``poses``: where they leave a direction free, an unknown torque cannot be told from motion
    along it, and carrying one made the paper's {1,3} circle worse (benchmarks/RESULTS.md, "Disturbance torques")."""
    if tuning.disturbance is None:
        return tuning
    span = kinematics.kinematic_span(robot, [i - 1 for i in sensors], poses)
    if span.full:
        return tuning
    names = "{" + ",".join(map(str, sensors)) + "}"
    return without_disturbance(tuning, f"motors {names} do not fix the position kinematically, so an unknown "
                                       "torque cannot be told from motion along the direction they leave free")


def load_band(path: str) -> dict:
    p = Path(path)
    try:
        doc = json.loads(read_json_text(p, where="--band"))
    except FileNotFoundError:
        raise InputError("no such file", path=p, where="--band") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not a band JSON file ({exc})", path=p) from None
    except RecursionError:
        raise InputError("not a band JSON file (nested too deeply to parse)", path=p) from None
    validate(doc, "band", path=p, error=InputError)
    return doc


def choose_estimator(cfg: EstimateConfig, fcfg: FilterConfig, n_samples: int, robot: Robot | None = None
                     ) -> Estimator:
    """The estimator of ``cfg.filter`` on ``cfg.engine`` for a log of ``n_samples`` of ``robot``
    (:func:`cdpr_cli.core.estimators.registry.choose`); errors in the user's words."""
    try:
        return estimators.choose(estimators.filter_kind(cfg.filter), cfg.engine, fcfg, steps=n_samples,
                                 smoothed=estimators.smoothed(cfg.smoother), robot=robot)
    except ValueError as exc:
        raise ConfigError(str(exc), where="--engine", hint=", ".join(ENGINES)) from None
    except ImportError:
        raise ConfigError("the compiled filter needs numba, which is not installed", where="--engine",
                          hint="pip install numba, or --engine numpy") from None


@dataclass(frozen=True, eq=False)
class Prepared:
    """A run up to its filter: the log read and checked, the filter configured, its initial state."""

    cfg: EstimateConfig
    robot: Robot
    model_robot: Robot  # the filter's (masses scaled by --mass-scale)
    log: Log
    reg: Regularised
    band: dict | None
    sensors: tuple[int, ...]
    fcfg: FilterConfig
    estimator: Estimator  # the filter that runs (choose_estimator)
    params: dict[str, float]
    tuning_name: str
    theta: np.ndarray  # calibrated angles
    x0: np.ndarray
    p0_source: str
    warnings: list[str]
    calibrated: bool = False  # R and Q from the log's sensors (a [sensors] tuning)
    tuning_file: object = None  # the TuningFile the tuning was built from
    keep_cov: bool = False  # record P whatever the log: estimate.mcap's 2σ ellipsoid (run_to_dir)
    observability: dict | None = None  # metrics.json's "observability" block (observability_block)

    @property
    def reference(self) -> str:
        """What position_error is measured against: the log's truth positions, else the FK1234 baseline."""
        return "truth" if self.log.truth is not None and self.log.truth.p is not None else "fk1234"

    def inputs(self, fcfg: FilterConfig | None = None) -> FilterInputs:
        """What the filter runs over, with the prepared configuration or ``fcfg`` (`cdpr tune`'s trials)."""
        log = self.log
        return FilterInputs(self.model_robot, log.t, self.theta, log.effort, log.effort_kind, self.x0,
                            self.fcfg if fcfg is None else fcfg)

    @property
    def smoothed(self) -> bool:
        """Whether the run is smoothed after the filter (``--smoother``)."""
        return estimators.smoothed(self.cfg.smoother)

    @property
    def nis_limit(self) -> float:
        """The calibrated NIS limit per angle (:func:`~cdpr_cli.core.estimators.ekf.calibrated_nis_limit`) when R is the
        sensors' own (a ``[sensors]`` tuning) and at least three angles pin the position by kinematics, else
        inf: a hand-set R gives the NIS no physical scale, and with one or two angles the state converges
        through the dynamics, for seconds (line_encoder with motors {1,2}: 7e4 per angle over its first 0.5 s)."""
        if not self.calibrated or len(self.fcfg.sensors) < 3:
            return float("inf")
        s = list(self.fcfg.sensors)
        return calibrated_nis_limit(self.model_robot.winch_radius[s], self.fcfg.tuning.r_diag(self.robot.n)[s])

    def cable_allowance(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(observed motors, their winch radii r_i, the cable-length innovation L_i their sensors allow): the
        resolution and noise of the log's own sensors (:func:`cdpr_cli.core.estimators.tuning.angle_resolution`),
        whatever
        the tuning (:func:`cdpr_cli.core.evaluation.innovations.allowance`)."""
        from cdpr_cli.core.estimators.tuning import angle_resolution

        obs = np.array(self.fcfg.sensors, dtype=int)
        ang = angle_resolution(self.theta, self.log.metadata, self.cfg.read_options.counts_per_rev)
        r = self.model_robot.winch_radius[obs]
        return obs, r, allowance(r, ang.step[obs], ang.noise[obs])

    def cable_excess_before(self, k: int) -> CableExcess | None:
        """The first sustained excess of the cable-length innovations over samples 0 … k − 1, filtered again (the
        run stopped at sample k; the compiled loop hands its samples over in parts, so the last are not kept)."""
        if k < 2:
            return None
        inp = self.inputs()
        inp = replace(inp, t=inp.t[:k], theta=inp.theta[:k], effort=inp.effort[:k])
        try:
            res = self.estimator.run(inp, timed=False)
        except FilterDivergence:
            return None
        obs, r, limit = self.cable_allowance()
        z, count = normalised_squares(None, res, self.theta[:k], obs, r, limit)
        return first_excess(res.t, z, count, median_allowance(limit))

    @property
    def record_cov(self) -> bool:
        """Keep each posterior P: for the NEES against truth, for the smoother, and when asked (``keep_cov``)."""
        return self.keep_cov or self.log.truth is not None or self.smoothed


def build_tuning(tf, cfg: EstimateConfig, log: Log, robot: Robot, theta: np.ndarray, dt: float):  # noqa: ANN001, ANN201
    """The tuning file's covariances, or for a ``[sensors]`` file (the default preset) those of this log's
    sensors (:func:`cdpr_cli.core.estimators.tuning.sensors_tuning`), with notes on where each value came from."""
    from cdpr_cli.core.estimators import tuning as sensor_tuning

    if tf.sensors is None:
        return tf.tuning
    ang = sensor_tuning.angle_resolution(theta, log.metadata, cfg.read_options.counts_per_rev)
    tn, note = sensor_tuning.effort_torque_noise(log.effort, log.effort_kind, robot, log.metadata)
    return sensor_tuning.sensors_tuning(robot, dt, ang, tn, note, tf.sensors, name=tf.name)


def prepare(cfg: EstimateConfig, *, log: Log | None = None, robot: Robot | None = None) -> Prepared:
    """A run up to its filter: the log read and checked, the filter configured, its initial state (what
    `cdpr tune` then filters many times with trial tunings, :func:`sensors_config`). ``log`` and ``robot``, when
    given (the Python API's objects), are used instead of reading ``cfg.log`` and ``cfg.robot``."""
    phase("reading")  # (a test hook: cdpr_cli.interrupts)
    robot = load_robot(cfg.robot) if robot is None else robot
    tf = load_tuning(cfg.tuning)
    if log is None:  # the robot's motor names are the soft default for a ROS 2 bag's joint order
        log = read_log(cfg.log, options=replace(cfg.read_options, robot_joints=robot.motor_names))
    else:
        log = match_names(log, robot.motor_names, "log")  # by name, as read_log matches a file's
    refuse_rigid_log(log)
    reg = regularise(log, strict=cfg.strict, gap_factor=cfg.gap_factor, warn_gaps=True)
    log = reg.log
    warnings_out: list[str] = list(reg.warnings)
    band = load_band(cfg.band) if cfg.band else None
    sensors = check_inputs(cfg, log, robot)
    if cfg.jacobian not in ("paper", "exact"):
        raise ConfigError(f"unknown Jacobian {cfg.jacobian!r}", where="--jacobian", hint="paper, exact")
    if cfg.friction_comp not in ("none", "coulomb"):
        raise ConfigError(f"unknown friction compensation {cfg.friction_comp!r}", where="--friction-comp")
    if log.robot_name and log.robot_name != robot.name:
        warn(f"{log.source}: log was recorded for robot {log.robot_name!r}, estimating with {robot.name!r}")
    dt_nominal = float(np.median(np.diff(log.t)))  # strictly increasing after regularise
    form, params = make_formulation(cfg, tf)
    theta = calibrated_angles(log, robot)
    model_robot = robot.with_mass_scale(cfg.mass_scale) if cfg.mass_scale != 1.0 else robot
    # the sensors tuning's medians over the whole log (numpy, which frees the GIL) are worked out in a thread
    # beside the checks, whose errors still come first
    with ThreadPoolExecutor(1, thread_name_prefix="cdpr-tuning") as pool:
        tuning_job = pool.submit(build_tuning, tf, cfg, log, model_robot, theta, dt_nominal)
        check_cable_speeds(log, robot, theta)  # degrees read as radians would make the filter diverge obscurely
        if cfg.checks:
            from cdpr_cli.jobs.checks import check_wiring

            check_wiring(log, robot, theta)  # a flipped sign or swapped motors: refused, not estimated confidently
        if cfg.smoother not in SMOOTHERS:
            raise ConfigError(f"unknown smoother {cfg.smoother!r}", where="--smoother", hint=", ".join(SMOOTHERS))
        tuning = tuning_job.result()
    s0 = [i - 1 for i in sensors]
    p0, p0_source = _initial_position(cfg, robot, robot.cable_lengths(theta[0]), sensors)
    poses = _fk_poses(robot, theta, p0)
    tuning = disturbance_where_fixed(tuning, robot, sensors, poses)
    fcfg = FilterConfig(formulation=form, tuning=tuning, sensors=tuple(s0), jacobian=cfg.jacobian,
                        friction_comp=cfg.friction_comp, open_loop=cfg.open_loop,
                        gap_factor=cfg.gap_factor)
    estimator = choose_estimator(cfg, fcfg, log.n_samples, robot)
    x0 = initial_state(robot, p0, theta[0], tuple(s0))
    why = estimator.unsuited(FilterInputs(model_robot, log.t, theta, log.effort, log.effort_kind, x0, fcfg))
    if why:
        raise ConfigError(f"{cfg.filter} with tuning {tf.name!r}: {why}", where="--tuning",
                          hint="the sensors tuning (the default) or a tuning of your sensors' own noise")
    obs = observability(
        model_robot, p0, np.zeros(3),
        input_torques(model_robot, log.effort[0], log.effort_kind, np.zeros(robot.n), fcfg, x0[robot.s + 3:]),
        tuple(s0),
        dt=dt_nominal,
    )
    if obs.worst_std > OBSERVABILITY_LIMIT:
        msg = (f"motors {{{','.join(map(str, sensors))}}} leave the state practically unobservable at the start: "
               f"after {obs.window:g} s of 1 mrad angle noise the worst direction of [p; ṗ] is known to "
               f"±{obs.worst_std:.3g} (m, m/s); use at least two motors (three for kinematics alone)")
        warn(msg)
        warnings_out.append(msg)
    obs_block, msg = observability_block(
        robot, sensors, p0, poses, obs,
        along=lambda: _observability_along(model_robot, log, theta, fcfg, tuple(s0), dt_nominal))
    if obs_block["warned"]:  # else a note: the summary's observability line and metrics.json's block
        warn(msg)
        warnings_out.append(msg)
    return Prepared(cfg, robot, model_robot, log, reg, band, sensors, fcfg, estimator, params, tf.name, theta,
                     x0, p0_source, warnings_out, calibrated=tf.sensors is not None,
                    tuning_file=tf, observability=obs_block)


def _sample_period(log: Log) -> float:
    """The nominal Δt the sensors tuning is built for: the median step."""
    return float(np.median(np.diff(log.t)))


def sensors_config(prep: Prepared, spec) -> FilterConfig:  # noqa: ANN001 - a core.estimators.tuning.SensorSpec
    """The prepared run's filter configuration with its ``[sensors]`` tuning built from ``spec`` instead, as
    :func:`build_tuning` builds it for `cdpr estimate` (so a fitted file gives the filter that was fitted)."""
    tf = replace(prep.tuning_file, sensors=spec)
    tuning = build_tuning(tf, prep.cfg, prep.log, prep.model_robot, prep.theta, _sample_period(prep.log))
    obs = prep.observability or {}
    if obs.get("kinematic") == "partial":  # as prepare: no disturbance torques where a direction is left free
        tuning = disturbance_where_fixed(tuning, prep.robot, prep.sensors, np.asarray([obs["pose"]]))
    return replace(prep.fcfg, tuning=tuning)


def cable_divergence(prep: Prepared, ex: CableExcess, then: str = "") -> DivergenceError:
    """The refusal of a run whose innovations left what its sensors allow (``then``: what followed, e.g. the
    estimate leaving the workspace)."""
    from cdpr_cli.jobs.checks import reading_hint

    return DivergenceError(
        f"filter diverged: its innovations left what the sensors allow: RMS {ex.ratio * ex.allowance * 1e3:.3g} mm of "
        f"cable length over t={ex.t_start:.6g}–{ex.t_end:.6g} s (at most {ex.allowance * 1e3:.3g} mm), the largest "
        f"at t={ex.t_peak:.6g} s, under the {prep.tuning_name} tuning" + then,
        path=prep.log.source, where=f"t={ex.t_end:.6g} s",
        hint=("the angles stop following the model there: the sensors tuning (the default) or one fitted by "
              "cdpr tune keeps the state on them; check the robot file (friction, cogging, masses), --sensors "
              "and the wiring (cdpr inspect LOG --robot R)") + reading_hint(prep.log))


def median_allowance(limit: np.ndarray) -> float:
    """The allowance an excess is quoted in: the median L_i over the observed cables (m)."""
    return float(np.median(limit)) if limit.size else 0.0


class FilterErrors:
    """The core's filter exceptions in the user's words (one place for the whole-log and the streamed run)."""

    def __init__(self, prep: Prepared) -> None:
        self.prep = prep

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, tb) -> None:  # noqa: ANN001
        log = self.prep.log
        if isinstance(exc, BaumgarteUnstable):
            raise ConfigError(str(exc), where="/".join(f"--{p}" for p in self.prep.fcfg.formulation.stabilisation),
                              hint=f"log {log.source} has dt up to {np.max(np.diff(log.t)) * 1e3:.4g} ms") from None
        if isinstance(exc, FilterDivergence):
            k = int(np.searchsorted(log.t, exc.t))
            ex = self.prep.cable_excess_before(k)
            if ex is not None and ex.t_end < exc.t:  # where the angles were first left, not where the state ended up
                raise cable_divergence(self.prep, ex, f"; then, at t={exc.t:.6g} s: {exc.what}") from None
            raise DivergenceError(f"filter diverged: {exc.what}", path=log.source, where=f"t={exc.t:.6g} s",
                                  hint="check units (rad, A or N m), --sensors and the tuning") from None
