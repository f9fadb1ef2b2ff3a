"""`cdpr estimate`: run one EKF over one log and measure it against its reference (paper §4–5).

``run(config) -> EstimateRun`` reads the robot, tuning and log, runs the filter and builds the
metrics and the per-sample table; writing OUTDIR is :func:`cdpr_cli.report.export.write_estimate`.
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.config import load_robot, load_tuning
from cdpr_cli.core import ekf_fast, kinematics, metrics
from cdpr_cli.core.ekf import (
    CABLE_MISMATCH_M,
    BaumgarteUnstable,
    EstimateResult,
    FilterConfig,
    FilterDivergence,
    calibrated_nis_limit,
    initial_state,
    input_torques,
    nis_divergence,
    observability,
    run_filter,
)
from cdpr_cli.core.ekf_fast import Engine
from cdpr_cli.core.formulations import Filter, Formulation
from cdpr_cli.core.model import phi
from cdpr_cli.core.robot import Robot
from cdpr_cli.core.wiring import MIN_SAMPLES, NegativeTensions
from cdpr_cli.errors import ConfigError, DivergenceError, InputError, warn
from cdpr_cli.ingest import ReadOptions, read_log
from cdpr_cli.ingest.timeline import Regularised, check_cable_speeds, regularise
from cdpr_cli.jobs.reference_eval import ReferenceConfig, ReferenceEvaluation, Trajectory
from cdpr_cli.log import Log
from cdpr_cli.progress import NoProgress, Progress
from cdpr_cli.schemas_util import validate

FILTERS = Filter.names()
ENGINES = tuple(e.value for e in Engine)  # auto: compiled when numba is installed
TABLE_FORMATS = ("csv", "parquet")  # estimate.csv (the default) or estimate.parquet
OBSERVABILITY_LIMIT = 0.01  # m or m/s: worst-direction std above this → warn
INITIAL_REACH_M = 100.0  # --initial farther than this from every exit point is no pose of the robot


@dataclass(frozen=True)
class EstimateConfig:
    """Everything `cdpr estimate` was asked to do (built by the CLI, or by tests and reproduce-paper)."""

    log: str
    robot: str | None = None
    filter: str = "ekf-p"
    sensors: tuple[int, ...] | None = None  # 1-based; None = every motor of the log
    tuning: str = "sensors"
    band: str | None = None
    jacobian: str = "paper"
    friction_comp: str = "none"
    mass_scale: float = 1.0
    open_loop: bool = False
    initial: tuple[float, float, float] | None = None
    alpha: float | None = None
    xi: float | None = None
    omega: float | None = None
    chi: float | None = None
    phi: float | None = None
    fk_cutoff_hz: float = 15.0
    read_options: ReadOptions = ReadOptions()  # how to read a foreign log (ROS 2 topic/joints, CSV columns/units)
    strict: bool = False  # samples out of time order: an error instead of sorted with a warning
    gap_factor: float = 5.0  # a step longer than this many nominal periods is a gap (prediction only)
    engine: str = "auto"
    reference: ReferenceConfig | None = None  # --reference: a measured trajectory to evaluate against
    export_tum: bool = False  # write estimate.tum (the estimate's positions, for evo)
    checks: bool = True  # wiring checks before the filter (cdpr_cli.jobs.checks); --no-checks turns them off
    smoother: str = "none"  # "rts": Rauch–Tung–Striebel smoothing after the filter


SMOOTHERS = ("none", "rts")


@dataclass(frozen=True, eq=False)
class EstimateRun:
    """What one run produced: the filter result, the metrics document and the per-sample table."""

    config: EstimateConfig
    robot: Robot
    log: Log | None  # None for a streamed run (run_to_dir)
    result: EstimateResult | None  # None for a streamed run
    metrics: dict
    table: dict[str, np.ndarray] | None  # a streamed run's: the figure rows only
    band: dict | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        """The run's label as reports show it, e.g. ``EKF-P {1,2,3} ΔM open-loop``."""
        from cdpr_cli.report.runs import default_label

        return default_label(self.metrics)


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
        return x

    f = Filter.from_cli(cfg.filter)
    names = ("alpha", "xi", "omega") if f is Filter.EKF_P else ("chi", "phi")
    params = {name: pick(name) for name in names}
    return f.formulation(**params), params


def calibrated_angles(log: Log, robot: Robot) -> np.ndarray:
    """θ = (logged − angle_offset) / angle_sign, the robot file's per-motor convention (the logged
    array itself when that is the identity: no copy of an hour-long log's angles)."""
    if np.all(robot.angle_offset == 0.0) and np.all(robot.angle_sign == 1.0):
        return log.theta
    return (log.theta - robot.angle_offset) / robot.angle_sign


def _check_inputs(cfg: EstimateConfig, log: Log, robot: Robot) -> tuple[int, ...]:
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
        name = (kinematics.all_cables_name(robot.n) if len(sensors) == robot.n
                else kinematics.scheme_name([i - 1 for i in sensors[:3]]))  # 0-based cables
        sol = kinematics.forward_kinematics(robot, lengths0[None, :], name)
        if not sol.flagged[0]:
            return sol.p[0].copy(), f"FK {name} at the first sample"
        warn(f"FK {name} at the first sample is infeasible; starting from the robot's home pose")
    return robot.home.copy(), "robot home pose"


def load_band(path: str) -> dict:
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such file", path=p, where="--band") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not a band JSON file ({exc})", path=p) from None
    except RecursionError:
        raise InputError("not a band JSON file (nested too deeply to parse)", path=p) from None
    validate(doc, "band", path=p, error=InputError)
    return doc


def filter_function(engine: str, fcfg: FilterConfig):  # noqa: ANN201 - run_filter's signature
    """The filter loop for ``engine``: the compiled one (same results to 1e-8, 50-80x faster here, as
    bench_ekf.py measures) or numpy's.

    ``auto`` takes the compiled loop when numba is installed (it is a dependency; a platform without a
    numba wheel still gets the numpy reference path, which the tests hold the compiled one to).
    """
    try:
        eng = Engine(engine).resolve(fcfg)
    except ValueError:
        raise ConfigError(f"unknown engine {engine!r}", where="--engine", hint=", ".join(ENGINES)) from None
    except ImportError:
        raise ConfigError("the compiled filter needs numba, which is not installed", where="--engine",
                          hint="pip install numba, or --engine numpy") from None
    return ekf_fast.run_filter_fast if eng is Engine.COMPILED else run_filter


def check_innovations(log: Log, res: EstimateResult, per_angle_limit: float = float("inf")) -> None:
    """Refuse a run whose innovations left every plausible χ² bound (:func:`cdpr_cli.core.ekf.nis_divergence`),
    or under a calibrated tuning stayed more than :data:`~cdpr_cli.core.ekf.CABLE_MISMATCH_M` of cable length
    from the model (``per_angle_limit``: :func:`~cdpr_cli.core.ekf.calibrated_nis_limit`).

    Post hoc on the recorded NIS, so the numpy and the compiled loop are held to the same test; the
    estimate past that point would follow angles that the model cannot explain, which is no estimate.
    """
    ex = nis_divergence(res.t, res.nis, res.n_obs, per_angle_limit=per_angle_limit)
    if ex is None:
        return
    if np.isfinite(ex.per_angle_limit):
        what = (f"innovations of more than {CABLE_MISMATCH_M * 1e3:g} mm of cable length under the calibrated "
                f"tuning (NIS limit {ex.per_angle_limit:.3g} per angle), {ex.ratio:.3g} times its χ² bound "
                f"{ex.bound:.3g}")
        hint = ("the angles stay centimetres from the model: check the wiring (cdpr inspect LOG --robot R), the "
                "effort signs and the robot file's geometry")  # (--no-checks turns the wiring checks off, not this)
    else:
        what = (f"{ex.ratio:.3g} times its χ² bound {ex.bound:.3g} (false-alarm probability {ex.false_alarm:g})")
        hint = ("the angles stop fitting the model there: check units, sensors (a jump or wrap of one channel), "
                "the tuning and the robot file")
    raise DivergenceError(
        f"filter diverged: innovation NIS {ex.nis_mean:.3g} per angle over t={ex.t_start:.6g}–{ex.t_end:.6g} s, "
        + what, path=log.source, where=f"t={ex.t_peak:.6g} s", hint=hint)


@dataclass(frozen=True, eq=False)
class _Prepared:
    """A run up to its filter: the log read and checked, the filter configured, its initial state."""

    cfg: EstimateConfig
    robot: Robot
    model_robot: Robot  # the filter's (masses scaled by --mass-scale)
    log: Log
    reg: Regularised
    band: dict | None
    sensors: tuple[int, ...]
    fcfg: FilterConfig
    filt: object  # the filter loop (filter_function)
    params: dict[str, float]
    tuning_name: str
    theta: np.ndarray  # calibrated angles
    x0: np.ndarray
    p0_source: str
    warnings: list[str]
    calibrated: bool = False  # R and Q from the log's sensors (a [sensors] tuning)
    tuning_file: object = None  # the TuningFile the tuning was built from

    @property
    def reference(self) -> str:
        """What position_error is measured against: the log's truth positions, else the FK1234 baseline."""
        return "truth" if self.log.truth is not None and self.log.truth.p is not None else "fk1234"

    def filter_args(self) -> tuple:
        log = self.log
        return (self.model_robot, log.t, self.theta, log.effort, log.effort_kind, self.x0, self.fcfg)

    @property
    def nis_limit(self) -> float:
        """The calibrated NIS limit per angle (:func:`~cdpr_cli.core.ekf.calibrated_nis_limit`) when R is the
        sensors' own (a ``[sensors]`` tuning) and at least three angles pin the position by kinematics, else
        inf: a hand-set R gives the NIS no physical scale, and with one or two angles the state converges
        through the dynamics, for seconds (line_encoder with motors {1,2}: 7e4 per angle over its first 0.5 s)."""
        if not self.calibrated or len(self.fcfg.sensors) < 3:
            return float("inf")
        s = list(self.fcfg.sensors)
        return calibrated_nis_limit(self.model_robot.winch_radius[s], self.fcfg.tuning.r_diag(self.robot.n)[s])

    @property
    def record_cov(self) -> bool:
        """Keep each posterior P: for the NEES against truth and for the smoother."""
        return self.log.truth is not None or self.cfg.smoother == "rts"


def build_tuning(tf, cfg: EstimateConfig, log: Log, robot: Robot, theta: np.ndarray, dt: float):  # noqa: ANN001, ANN201
    """The tuning file's covariances, or for a ``[sensors]`` file (the default preset) those of this log's
    sensors (:func:`cdpr_cli.core.tuning.sensors_tuning`), with notes on where each value came from."""
    from cdpr_cli.core import tuning as sensor_tuning

    if tf.sensors is None:
        return tf.tuning
    ang = sensor_tuning.angle_resolution(theta, log.metadata, cfg.read_options.counts_per_rev)
    tn, note = sensor_tuning.effort_torque_noise(log.effort, log.effort_kind, robot, log.metadata)
    return sensor_tuning.sensors_tuning(robot, dt, ang, tn, note, tf.sensors, name=tf.name)


def _prepare(cfg: EstimateConfig) -> _Prepared:
    robot = load_robot(cfg.robot)
    tf = load_tuning(cfg.tuning)
    # the robot's motor names are the soft default for a ROS 2 bag's joint order
    log = read_log(cfg.log, options=replace(cfg.read_options, robot_joints=robot.motor_names))
    reg = regularise(log, strict=cfg.strict, gap_factor=cfg.gap_factor, warn_gaps=True)
    log = reg.log
    warnings_out: list[str] = list(reg.warnings)
    band = load_band(cfg.band) if cfg.band else None
    sensors = _check_inputs(cfg, log, robot)
    if cfg.jacobian not in ("paper", "exact"):
        raise ConfigError(f"unknown Jacobian {cfg.jacobian!r}", where="--jacobian", hint="paper, exact")
    if cfg.friction_comp not in ("none", "coulomb"):
        raise ConfigError(f"unknown friction compensation {cfg.friction_comp!r}", where="--friction-comp")
    if log.robot_name and log.robot_name != robot.name:
        warn(f"{log.source}: log was recorded for robot {log.robot_name!r}, estimating with {robot.name!r}")
    dts = np.diff(log.t)  # strictly increasing after regularise
    form, params = make_formulation(cfg, tf)
    theta = calibrated_angles(log, robot)
    check_cable_speeds(log, robot, theta)  # degrees read as radians would make the filter diverge obscurely
    if cfg.checks:
        from cdpr_cli.jobs.checks import check_wiring

        check_wiring(log, robot, theta)  # a flipped sign or swapped motors: refused, not estimated confidently
    s0 = [i - 1 for i in sensors]
    if cfg.smoother not in SMOOTHERS:
        raise ConfigError(f"unknown smoother {cfg.smoother!r}", where="--smoother", hint=", ".join(SMOOTHERS))
    model_robot = robot.with_mass_scale(cfg.mass_scale) if cfg.mass_scale != 1.0 else robot
    tuning = build_tuning(tf, cfg, log, model_robot, theta, _sample_period(log))
    fcfg = FilterConfig(formulation=form, tuning=tuning, sensors=tuple(s0), jacobian=cfg.jacobian,
                        friction_comp=cfg.friction_comp, open_loop=cfg.open_loop,
                        gap_factor=cfg.gap_factor)
    filt = filter_function(cfg.engine, fcfg)
    p0, p0_source = _initial_position(cfg, robot, robot.cable_lengths(theta[0]), sensors)
    x0 = initial_state(robot, p0, theta[0], tuple(s0))
    obs = observability(
        model_robot, p0, np.zeros(3),
        input_torques(model_robot, log.effort[0], log.effort_kind, np.zeros(robot.n), fcfg), tuple(s0),
        dt=float(np.median(dts)),
    )
    if obs.worst_std > OBSERVABILITY_LIMIT:
        msg = (f"motors {{{','.join(map(str, sensors))}}} leave the state practically unobservable at the start: "
               f"after {obs.window:g} s of 1 mrad angle noise the worst direction of [p; ṗ] is known to "
               f"±{obs.worst_std:.3g} (m, m/s); use at least two motors (three for kinematics alone)")
        warn(msg)
        warnings_out.append(msg)
    return _Prepared(cfg, robot, model_robot, log, reg, band, sensors, fcfg, filt, params, tf.name, theta,
                     x0, p0_source, warnings_out, calibrated=tf.sensors is not None,
                     tuning_file=tf)


def _sample_period(log: Log) -> float:
    """The nominal Δt the sensors tuning is built for: the median step."""
    return float(np.median(np.diff(log.t)))


def prepare(cfg: EstimateConfig) -> _Prepared:
    """A run up to its filter: the log read and checked, the filter configured, its initial state (what
    `cdpr tune` then filters many times with trial tunings, :func:`sensors_config`)."""
    return _prepare(cfg)


def sensors_config(prep: _Prepared, spec) -> FilterConfig:  # noqa: ANN001 - a core.tuning.SensorSpec
    """The prepared run's filter configuration with its ``[sensors]`` tuning built from ``spec`` instead, as
    :func:`build_tuning` builds it for `cdpr estimate` (so a fitted file gives the filter that was fitted)."""
    tf = replace(prep.tuning_file, sensors=spec)
    return replace(prep.fcfg, tuning=build_tuning(tf, prep.cfg, prep.log, prep.model_robot, prep.theta,
                                                  _sample_period(prep.log)))


class _FilterErrors:
    """The core's filter exceptions in the user's words (one place for the whole-log and the streamed run)."""

    def __init__(self, prep: _Prepared) -> None:
        self.prep = prep

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, tb) -> None:  # noqa: ANN001
        cfg, log = self.prep.cfg, self.prep.log
        if isinstance(exc, BaumgarteUnstable):
            raise ConfigError(str(exc), where="--chi/--phi" if cfg.filter != "ekf-p" else "--xi/--omega",
                              hint=f"log {log.source} has dt up to {np.max(np.diff(log.t)) * 1e3:.4g} ms") from None
        if isinstance(exc, FilterDivergence):
            raise DivergenceError(f"filter diverged: {exc.what}", path=log.source, where=f"t={exc.t:.6g} s",
                                  hint="check units (rad, A or N m), --sensors and the tuning") from None


class _Stopped(Exception):
    """The consumer of a streamed run went away (an error, Ctrl-C): the numpy filter stops at its next report."""


class _Stop(threading.Event):
    """Set when the consumer of a streamed run went away; ``interrupted`` when by Ctrl-C or SIGTERM (then nobody
    waits for the filter thread: the process, or a batch's worker, exits once its outputs are removed)."""

    interrupted = False


def _stopper(stop: threading.Event | None):  # noqa: ANN202 - a progress callback
    def check(k: int) -> None:
        if stop is not None and stop.is_set():
            raise _Stopped

    return check


def _parts(prep: _Prepared, chunk: int, stop: threading.Event | None = None) -> Iterator[tuple[int, EstimateResult]]:
    """The filter's output in order, ``chunk`` samples at a time (the compiled loop streams; the numpy
    reference runs whole and is cut up, and stops within 1/200 of the log once ``stop`` is set)."""
    with _FilterErrors(prep):
        if prep.filt is ekf_fast.run_filter_fast:
            yield from ekf_fast.iter_filter_fast(*prep.filter_args(), chunk=chunk, record_cov=prep.record_cov)
            return
        res = prep.filt(*prep.filter_args(), _stopper(stop), record_cov=prep.record_cov)
    for start in range(0, res.t.shape[0], chunk):
        yield start, _rows(res, start, start + chunk)


def _cut(a: np.ndarray | None, i: int, j: int) -> np.ndarray | None:
    return None if a is None else a[i:j]


def _rows(res: EstimateResult, a: int, b: int) -> EstimateResult:
    return EstimateResult(t=res.t[a:b], x=res.x[a:b], sigma=res.sigma[a:b], tension=res.tension[a:b],
                          nis=res.nis[a:b], log_det_s=_cut(res.log_det_s, a, b), n_obs=res.n_obs[a:b],
                          predict_s=res.predict_s[a:b],
                          correct_s=res.correct_s[a:b], gaps=res.gaps[a:b], n=res.n, meta=res.meta,
                          cov=_cut(res.cov, a, b), x_smooth=_cut(res.x_smooth, a, b),
                          sigma_smooth=_cut(res.sigma_smooth, a, b))


def _blocks(cov: np.ndarray, first: int, ns: int) -> np.ndarray:
    """The 3 × 3 blocks P[first:first+3, first:first+3] of packed upper triangles (m, ns(ns+1)/2)."""
    iu = {(i, j): c for c, (i, j) in enumerate(zip(*np.triu_indices(ns), strict=True))}
    out = np.empty((cov.shape[0], 3, 3))
    for a in range(3):
        for b in range(3):
            i, j = sorted((first + a, first + b))
            out[:, a, b] = cov[:, iu[(i, j)]]
    return out


def _smoother(prep: _Prepared):  # noqa: ANN202 - a block smoother
    """The backward pass of the engine that ran the filter: ``block(a, b, x_f, cov_f) -> (x_s, σ_s)``."""
    log = prep.log
    if prep.filt is ekf_fast.run_filter_fast:
        return ekf_fast.Smoother(prep.model_robot, log.t, log.effort, log.effort_kind, prep.fcfg)
    return _NumpySmoother(prep)


class _NumpySmoother:
    """:func:`cdpr_cli.core.ekf.rts_smooth` a block at a time in reverse (as ``ekf_fast.Smoother``)."""

    def __init__(self, prep: _Prepared) -> None:
        from cdpr_cli.core import ekf

        self.prep, self.ekf = prep, ekf
        self.cfg = ekf.smoother_config(prep.fcfg)  # as ekf.rts_smooth
        self.steps = ekf.steps_of(prep.log.t, self.cfg)
        self.next_x = None

    def block(self, a: int, b: int, x_f: np.ndarray, cov_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ekf, robot, log = self.ekf, self.prep.model_robot, self.prep.log
        ns = x_f.shape[1]
        XS, SS = np.empty_like(x_f), np.empty_like(x_f)
        hi = b
        if self.next_x is None:
            self.next_x, self.next_P = x_f[-1].copy(), ekf.unpack_upper(cov_f[-1], ns)
            XS[-1], SS[-1] = self.next_x, np.sqrt(np.maximum(np.diag(self.next_P), 0.0))
            hi = b - 1
        for k in range(hi - 1, a - 1, -1):
            xf, Pf = x_f[k - a], ekf.unpack_upper(cov_f[k - a], ns)
            tau = ekf.input_torques(robot, log.effort[k], log.effort_kind, xf[3:robot.s], self.cfg)
            m_sub, dt = self.steps.substeps(k)
            pred = ekf.predict(robot, self.cfg, xf, Pf, tau, dt, m_sub)
            self.next_x, self.next_P = ekf.rts_step(xf, Pf, pred, self.next_x, self.next_P)
            XS[k - a], SS[k - a] = self.next_x, np.sqrt(np.maximum(np.diag(self.next_P), 0.0))
        return XS, SS


class _Measure:
    """Everything metrics.json says, accumulated over the filter's output as it arrives, and each
    part's table rows (estimate, reference, FK1234 baseline).

    The per-sample NIS, observation counts, step times and gap marks are kept whole (the χ² divergence
    test and the timing medians need them: 29 MB each for an hour at 1 kHz); the rest is running sums.
    """

    def __init__(self, prep: _Prepared) -> None:
        self.prep = prep
        N, n = prep.log.n_samples, prep.robot.n
        self.nis, self.n_obs = np.full(N, np.nan), np.zeros(N, dtype=np.int16)
        self.predict_s, self.correct_s = np.full(N, np.nan), np.full(N, np.nan)
        self.gaps = np.zeros(N, dtype=bool)
        self.engine = None
        self.pos, self.vel = metrics.ErrorAccumulator(), metrics.ErrorAccumulator()
        self.fk_pos, self.fk_vel = metrics.ErrorAccumulator(), metrics.ErrorAccumulator()
        self.theta_err, self.omega_err = metrics.ErrorAccumulator(n), metrics.ErrorAccumulator(n)
        self.tension_err = metrics.ErrorAccumulator(n, per_column=True)
        self.cv = metrics.ConstraintAccumulator()
        self.inside = None
        if prep.band is not None:
            sig = np.array([prep.band["sigma"][a] for a in "xyz"], dtype=float)
            self.inside = metrics.InsideAccumulator(float(prep.band["k"]) * sig)
        self.fk_velocity = kinematics.FKVelocityStream(prep.cfg.fk_cutoff_hz)
        cfg = prep.cfg
        self.reference_eval = None if cfg.reference is None else ReferenceEvaluation(
            cfg.reference, prep.log.t0_ns, prep.log.t, cfg.fk_cutoff_hz)
        self.trajectory = Trajectory() if cfg.reference is not None or cfg.export_tum else None
        self.negative = NegativeTensions(n)
        self.smoothed = prep.cfg.smoother == "rts"
        self.cons_p, self.cons_v = metrics.ConsistencyAccumulator(N), metrics.ConsistencyAccumulator(N)
        if self.smoothed:
            self.spos, self.svel = metrics.ErrorAccumulator(), metrics.ErrorAccumulator()
            self.scons_p, self.scons_v = metrics.ConsistencyAccumulator(N), metrics.ConsistencyAccumulator(N)
        self.done = 0

    def add(self, start: int, part: EstimateResult) -> dict[str, np.ndarray]:
        """Take the filter's samples ``start …``; returns their table rows."""
        prep, robot = self.prep, self.prep.robot
        end = start + part.t.shape[0]
        if start != self.done:
            raise ValueError(f"filter part starts at sample {start}, expected {self.done}")
        self.done = end
        self.engine = part.meta.get("engine")
        for name in ("nis", "n_obs", "predict_s", "correct_s", "gaps"):
            getattr(self, name)[start:end] = getattr(part, name)
        sol = kinematics.forward_kinematics(robot, robot.cable_lengths(prep.theta[start:end]))
        fk_p = np.where(sol.flagged[:, None], np.nan, sol.p)
        fk_v = self.fk_velocity.add(part.t, fk_p)
        ref_p, ref_v = fk_p, fk_v
        tr = prep.log.truth  # every field it has is measured (a partial truth: the others are listed missing)
        if tr is not None:
            if tr.p is not None:
                ref_p = tr.p[start:end]
                self.fk_pos.add(fk_p, ref_p)
            if tr.v is not None:
                ref_v = tr.v[start:end]
                self.fk_vel.add(fk_v, ref_v)
            for name, acc, est in (("theta", self.theta_err, part.theta), ("omega", self.omega_err, part.omega),
                                   ("tension", self.tension_err, part.tension)):
                if getattr(tr, name) is not None:
                    acc.add(est, getattr(tr, name)[start:end])
        if self.trajectory is not None:
            self.trajectory.add(part.t, part.p, part.v)
        self.pos.add(part.p, ref_p)
        self.vel.add(part.v, ref_v)
        s, ns = robot.s, 2 * robot.s
        has_p, has_v = tr is not None and tr.p is not None, tr is not None and tr.v is not None
        # consistency against the truth: NEES from the P blocks, coverage, σ/RMS
        nees: dict[str, np.ndarray] = {}
        if has_p:
            cp = None if part.cov is None else _blocks(part.cov, s, ns)
            self.cons_p.add(start, part.p - ref_p, part.sigma[:, s:s + 3], cp)
            if cp is not None:
                nees["nees_p"] = metrics.nees(part.p - ref_p, cp)
        if has_v:
            cv = None if part.cov is None else _blocks(part.cov, 0, ns)
            self.cons_v.add(start, part.v - ref_v, part.sigma[:, :3], cv)
            if cv is not None:
                nees["nees_v"] = metrics.nees(part.v - ref_v, cv)
        if self.smoothed:
            xs = part.x_smooth
            self.spos.add(xs[:, s:s + 3], ref_p)
            self.svel.add(xs[:, :3], ref_v)
            if has_p:
                self.scons_p.add(start, xs[:, s:s + 3] - ref_p, part.sigma_smooth[:, s:s + 3])
            if has_v:
                self.scons_v.add(start, xs[:, :3] - ref_v, part.sigma_smooth[:, :3])
        self.cv.add(phi(robot, part.x[:, robot.s:]))
        self.negative.add(part.t, part.tension)
        if self.inside is not None:
            self.inside.add(part.p, fk_p)
        return {**_table(part, ref_p, ref_v, fk_p, fk_v), **nees}

    def check(self) -> None:
        """The χ² test of the innovations over the whole run (:func:`check_innovations`)."""
        if self.done != self.prep.log.n_samples:
            raise ValueError(f"the filter stopped at sample {self.done} of {self.prep.log.n_samples}")
        check_innovations(self.prep.log, self, self.prep.nis_limit)
        from cdpr_cli.jobs.checks import warn_negative_tensions

        msg = warn_negative_tensions(self.prep.log, self.negative)
        if msg is not None:
            self.prep.warnings.append(msg)

    @property
    def t(self) -> np.ndarray:
        return self.prep.log.t

    def metrics(self) -> dict:
        return _metrics(self.prep, self)


def run(cfg: EstimateConfig, progress: Progress | None = None) -> EstimateRun:
    """Run one estimate in memory (the whole :class:`EstimateResult` and table), reporting the samples
    processed to ``progress``. `cdpr estimate` streams instead: :func:`run_to_dir`."""
    progress = progress or NoProgress()
    prep = _prepare(cfg)
    progress.start(prep.log.n_samples, f"{cfg.filter} {Path(cfg.log).name}")
    with _FilterErrors(prep):
        res = prep.filt(*prep.filter_args(), progress.advance, record_cov=prep.record_cov)
    if cfg.smoother == "rts":
        xs, ss = _smoother(prep).block(0, res.x.shape[0], res.x, res.cov)
        res = replace(res, x_smooth=xs, sigma_smooth=ss)
    meas = _Measure(prep)
    table = meas.add(0, res)
    meas.check()
    return EstimateRun(cfg, prep.robot, prep.log, res, meas.metrics(), table, prep.band, prep.warnings)


STREAM_CHUNK = 1 << 15  # samples per streamed part: a multiple of estimate.mcap's batches (and of the figure bins)


def run_to_dir(cfg: EstimateConfig, outdir: str | Path, *, figures: bool = True,
               progress: Progress | None = None, table_format: str = "csv",
               force: bool = False) -> EstimateRun:
    """Run one estimate and write OUTDIR as it goes (estimate.csv or, ``table_format="parquet"``,
    estimate.parquet; estimate.mcap, metrics.json, figures).

    The filter runs in a background thread (the compiled loop releases the GIL) one part ahead of the
    writers, so on two cores formatting and writing the outputs costs little more than the filter
    itself; only one part of the per-sample outputs is in memory at a time. The directory is atomic:
    a run that fails (a divergence found at the end included) leaves nothing. The returned run has
    the metrics and the figure rows as ``table``; ``log`` and ``result`` are None (released before
    the figures are drawn). An existing OUTDIR is replaced whole, and only when it may be
    (:func:`cdpr_cli.jobs.outputs.check_estimate_outdir`, checked before anything is read; ``force``
    replaces another log's run).
    """
    from cdpr_cli.atomic import atomic_dir
    from cdpr_cli.jobs.outputs import check_estimate_outdir
    from cdpr_cli.report import decimate, export

    check_estimate_outdir(outdir, cfg, force=force)
    progress = progress or NoProgress()
    prep = _prepare(cfg)
    meas = _Measure(prep)
    log = prep.log
    passes = 3 if cfg.smoother == "rts" else 1  # filter, backward pass, output
    progress.start(log.n_samples * passes, f"{cfg.filter} {Path(cfg.log).name}")
    meta = {"filter": cfg.filter, "sensors": list(prep.sensors), "log": str(log.source or cfg.log),
            "robot": prep.robot.name, "reference": prep.reference}
    with atomic_dir(Path(outdir), replace=True) as tmp:
        writer = None
        chunk = max(STREAM_CHUNK, decimate.bin_size(log.n_samples))  # both powers of two
        stop = _Stop()
        try:
            # (the compiled kernels load in the filter thread: a first compile is seconds inside LLVM, where the
            # main thread could not take Ctrl-C; nothing else imports them, so no other thread races it)
            parts = (_smoothed_parts(prep, chunk, tmp.parent, progress, stop) if cfg.smoother == "rts"
                     else _ahead(_parts(prep, chunk, stop), stop=stop))
            for start, part in parts:
                cols = meas.add(start, part)
                if writer is None:
                    writer = export.EstimateWriter(tmp, log.t, log.t0_ns, prep.robot.n, list(cols), meta, figures,
                                                   table_format)
                writer.add(start, cols)
                progress.advance(part.t.shape[0])
            meas.check()
            m = meas.metrics()
            gaps = export.gap_spans(log.t, meas.gaps)
            extra = _write_trajectory_files(tmp, meas, log.t0_ns)
        except BaseException as exc:
            if isinstance(exc, KeyboardInterrupt):
                stop.interrupted = True
            if writer is not None:  # no CSV thread left waiting for parts that will not come
                writer.abort(wait=not stop.interrupted)
            raise
        run = EstimateRun(cfg, prep.robot, None, None, m, None, prep.band, prep.warnings)
        # the figures need none of the per-sample arrays: let the log (0.8 GB for an hour with truth)
        # and the measuring go before drawing them
        del prep, meas, log, part, cols
        writer.close(m, run.label, run.band, gaps)
        if figures and extra is not None:
            from cdpr_cli.report.figures_ref import write_reference_figure

            write_reference_figure(extra, m["reference_eval"], Path(tmp) / "figures", run.label)
    table = writer.decimator.table() if writer.decimator is not None else None
    return replace(run, table=table)


def _write_trajectory_files(tmp: Path, meas: _Measure, t0_ns: int):  # noqa: ANN202 - Pairs or None
    """estimate.tum (``--export-tum`` or ``--reference``) and, with a reference, estimate_at_reference.tum
    (the estimate at the associated reference stamps, in the reference's clock, before alignment: evo on
    it and the reference file gives metrics.json's APE). Returns the reference pairs, if any."""
    from cdpr_cli.report.tum import write_tum

    if meas.trajectory is None:
        return None
    t, p, _ = meas.trajectory.arrays()
    write_tum(Path(tmp) / "estimate.tum", t + t0_ns * 1e-9, p)
    pairs = None if meas.reference_eval is None else meas.reference_eval.pairs
    if pairs is not None:
        write_tum(Path(tmp) / "estimate_at_reference.tum", pairs.stamps, pairs.est_p_raw)
    return pairs


def run_metrics(cfg: EstimateConfig) -> dict:
    """The metrics document of :func:`run_to_dir` — the same parts, so the same numbers — without writing
    anything (`cdpr sweep`'s cells: hundreds of runs whose tables nobody reads)."""
    from cdpr_cli.report import decimate

    prep = _prepare(cfg)
    meas = _Measure(prep)
    chunk = max(STREAM_CHUNK, decimate.bin_size(prep.log.n_samples))
    if cfg.smoother == "rts":
        import tempfile

        parts = _smoothed_parts(prep, chunk, Path(tempfile.gettempdir()), NoProgress())
    else:
        parts = _ahead(_parts(prep, chunk))
    for start, part in parts:
        meas.add(start, part)
    meas.check()
    return meas.metrics()


def _smoothed_parts(prep: _Prepared, chunk: int, where: Path, progress: Progress,
                    stop: threading.Event | None = None) -> Iterator[tuple[int, EstimateResult]]:
    """The filter's parts with their RTS-smoothed state and σ, in order, for a log of any length.

    The forward pass spills each part's posteriors (x, packed P, tension, NIS, counts, timings: ~1 kB a
    sample) to an unlinked temporary file next to the output; the backward pass reads them back a
    part at a time in reverse and spills the smoothed x and σ to a second one; the parts are then read
    forward and yielded. Memory: one part of matrices at a time; both files vanish when closed, on
    success or failure alike (they have no name on disk).
    """
    import tempfile

    n, ns = prep.robot.n, 2 * prep.robot.s
    nc = ns * (ns + 1) // 2
    width = ns + nc + n + 5
    meta: dict = {}
    bounds: list[tuple[int, int]] = []
    with tempfile.TemporaryFile(dir=where, prefix=".cdpr-spill-") as fwd, \
            tempfile.TemporaryFile(dir=where, prefix=".cdpr-smooth-") as bwd:
        for start, part in _ahead(_parts(prep, chunk, stop), stop=stop):
            m = part.t.shape[0]
            rec = np.empty((m, width))
            rec[:, :ns], rec[:, ns:ns + nc], rec[:, ns + nc:ns + nc + n] = part.x, part.cov, part.tension
            rec[:, -5], rec[:, -4], rec[:, -3], rec[:, -2] = part.nis, part.n_obs, part.predict_s, part.correct_s
            rec[:, -1] = part.gaps
            fwd.write(rec.tobytes())
            bounds.append((start, start + m))
            meta = part.meta
            progress.advance(m)
        sm = _smoother(prep)

        def read(f, a: int, b: int, w: int) -> np.ndarray:  # noqa: ANN001
            f.seek(a * w * 8)
            return np.frombuffer(f.read((b - a) * w * 8), dtype=np.float64).reshape(b - a, w)

        bwd.truncate(bounds[-1][1] * 2 * ns * 8 if bounds else 0)
        for a, b in reversed(bounds):
            rec = read(fwd, a, b, width)
            xs, ss = sm.block(a, b, rec[:, :ns], rec[:, ns:ns + nc])
            bwd.seek(a * 2 * ns * 8)
            bwd.write(np.hstack([xs, ss]).tobytes())
            progress.advance(b - a)
        t = prep.log.t
        for a, b in bounds:
            rec, smo = read(fwd, a, b, width), read(bwd, a, b, 2 * ns)
            x = rec[:, :ns]
            cov = rec[:, ns:ns + nc]
            diag = np.cumsum(np.r_[0, np.arange(ns, 1, -1)])  # packed positions of P's diagonal
            yield a, EstimateResult(t=t[a:b], x=x, sigma=np.sqrt(np.maximum(cov[:, diag], 0.0)),
                                    tension=rec[:, ns + nc:ns + nc + n], nis=rec[:, -5], n_obs=rec[:, -4].astype(int),
                                    predict_s=rec[:, -3], correct_s=rec[:, -2], gaps=rec[:, -1].astype(bool), n=n,
                                    meta=meta, cov=cov, x_smooth=smo[:, :ns], sigma_smooth=smo[:, ns:])


_END = object()
_JOIN_GRACE = 0.25  # s: the longest a stopped stream waits for its producer thread


def _ahead(items: Iterator, depth: int = 1, stop: threading.Event | None = None) -> Iterator:
    """``items`` produced in a background thread, up to ``depth`` ahead of the consumer; an exception
    in the producer is raised in the consumer, and a consumer that stops early stops the producer
    (sets ``stop``, which the producer may watch inside a long item)."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = stop if stop is not None else threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((True, item)):
                    return
            put((True, _END))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, raised there
            put((False, exc))

    worker = threading.Thread(target=produce, name="cdpr-filter", daemon=True)
    worker.start()
    interrupted = False
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is _END:
                return
            yield item
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        stop.set()
        # A consumer that stopped (an error) waits for the producer only briefly: the numpy loop stops at
        # its next report, but a compiled part runs to its end (seconds on a long log) and then finds
        # ``stop`` set. Left alone, the daemon thread ends there. Ctrl-C/SIGTERM does not wait at all: the
        # process exits (or a batch's worker does) once its outputs are removed.
        if not (interrupted or getattr(stop, "interrupted", False)):
            worker.join(_JOIN_GRACE)


def _metrics(prep: _Prepared, meas: _Measure) -> dict:
    cfg, robot, log, sensors = prep.cfg, prep.robot, prep.log, prep.sensors
    cv_max, cv_rms = meas.cv.result()
    nis = meas.nis[np.isfinite(meas.nis)]
    obs_counts = meas.n_obs[meas.n_obs > 0]
    out = {
        "format": "cdpr.metrics/1",
        "cdpr_version": __version__,
        "filter": cfg.filter,
        "formulation": prep.params,
        "sensors": list(sensors),
        "log": str(log.source or cfg.log),
        "robot": robot.name,
        "robot_file": cfg.robot,
        "tuning": prep.tuning_name,
        "jacobian": cfg.jacobian,
        "friction_comp": cfg.friction_comp,
        "mass_scale": cfg.mass_scale,
        "open_loop": cfg.open_loop,
        "initial_state": prep.p0_source,
        "t0_ns": int(log.t0_ns),  # the log's clock origin (ns since 1970, 0 = relative): a reference's clock needs it
        "n_samples": int(log.n_samples),
        "duration_s": float(log.duration),
        "dt": float(prep.reg.axis.dt_nominal),  # the median step, computed once by regularise
        "reference": prep.reference,
        "position_error": meas.pos.stats().to_dict(),
        "velocity_error": meas.vel.stats().to_dict(),
        "timing": {**metrics.timing_stats(meas.predict_s, meas.correct_s).to_dict(),
                   "engine": "compiled" if meas.engine == "numba" else "numpy"},
        "constraint_violation": {"max": cv_max, "rms": cv_rms},
        "nis_mean": float(np.mean(nis)) if nis.size else None,
        "nis": metrics.nis_consistency(meas.nis, meas.n_obs),
        "tuning_notes": list(prep.fcfg.tuning.notes),
        "smoother": cfg.smoother,
        "nis_dof": float(np.mean(obs_counts)) if obs_counts.size else 0.0,
        "n_gaps": int(np.count_nonzero(meas.gaps)),
        "n_masked": sum(int(np.count_nonzero(~np.isfinite(log.theta[1:, i - 1]))) for i in sensors),
        "warnings": list(prep.warnings),
    }
    out["time"] = time_metrics(prep.reg)
    out.update(truth_metrics(log.truth, meas))
    if meas.reference_eval is not None:
        out["reference_eval"] = meas.reference_eval.result(meas.trajectory)
    tr = log.truth
    which = [] if tr is None else [w for w, f in (("position", tr.p), ("velocity", tr.v)) if f is not None]
    acc = {"position": (meas.cons_p, getattr(meas, "scons_p", None)),
           "velocity": (meas.cons_v, getattr(meas, "scons_v", None))}
    if which:
        out["consistency"] = {w: acc[w][0].result() for w in which}
    if meas.smoothed:
        out["smoothed"] = {"position_error": meas.spos.stats().to_dict(), "velocity_error": meas.svel.stats().to_dict()}
        if which:
            out["smoothed"]["consistency"] = {w: acc[w][1].result() for w in which}
    if prep.band is not None:
        out["band"] = {"sigma": prep.band["sigma"], "k": float(prep.band["k"]),
                       "inside_fraction": dict(zip("xyz", meas.inside.fractions(), strict=True)),
                       "source": str(cfg.band)}
    return _json_clean(out)


def truth_metrics(tr, meas: _Measure) -> dict:  # noqa: ANN001 - a Truth or None
    """The blocks of metrics.json measured against the log's truth: each field the log has (a partial
    truth is measured as far as it goes), and ``truth_missing``, the columns of the ones it lacks."""
    from cdpr_cli.log import TRUTH_COLUMNS

    if tr is None:
        return {}
    out: dict = {"truth_missing": [TRUTH_COLUMNS[k] for k in tr.missing]}
    if tr.p is not None:
        out["fk_position_error"] = meas.fk_pos.stats().to_dict()
    if tr.v is not None:
        out["fk_velocity_error"] = meas.fk_vel.stats().to_dict()
        if tr.p is None:  # velocity_error is against the truth, positions against FK1234
            out["velocity_reference"] = "truth"
    if tr.theta is not None or tr.omega is not None:
        out["motor_error"] = {}
        if tr.theta is not None:
            out["motor_error"]["theta_rms"] = [float(v) for v in meas.theta_err.rms()]
        if tr.omega is not None:
            out["motor_error"]["omega_rms"] = [float(v) for v in meas.omega_err.rms()]
    if tr.tension is not None:
        out["tension_error"] = {"rms": [float(v) for v in meas.tension_err.rms()],
                                "max": [float(v) for v in meas.tension_err.max()]}
    return out


MAX_LISTED_GAPS = 100  # metrics.json stays small on a log with thousands of dropouts; n_gaps counts them all


def time_metrics(reg: Regularised) -> dict:
    """The ``time`` block of metrics.json: nominal period, jitter, what was sorted/dropped, and the gaps."""
    ax = reg.axis
    return {
        "dt_nominal": ax.dt_nominal, "dt_min": ax.dt_min, "dt_max": ax.dt_max,
        "jitter_rms": ax.jitter_rms, "jitter_max": ax.jitter_max,
        "n_backwards": reg.order.n_backwards, "n_duplicates": reg.order.n_duplicates,
        "gap_factor": ax.gap_factor, "n_gaps": ax.n_gaps,
        "gaps": [[g.t_start, g.t_end] for g in ax.gaps[:MAX_LISTED_GAPS]],
    }


def _json_clean(obj):
    """NaN/inf → None, so metrics.json is strict JSON."""
    if isinstance(obj, dict):
        return {k: _json_clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_clean(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _table(res: EstimateResult, ref_p, ref_v, fk_p, fk_v) -> dict[str, np.ndarray]:
    n = res.n
    s = 3 + n
    cols: dict[str, np.ndarray] = {"t": res.t}
    for j, a in enumerate("xyz"):
        cols[a] = res.p[:, j]
    for j, a in enumerate("xyz"):
        cols[f"v{a}"] = res.v[:, j]
    for i in range(n):
        cols[f"theta_{i + 1}"] = res.theta[:, i]
    for i in range(n):
        cols[f"omega_{i + 1}"] = res.omega[:, i]
    for i in range(n):
        cols[f"tension_{i + 1}"] = res.tension[:, i]
    for j, a in enumerate("xyz"):
        cols[f"sigma_{a}"] = res.sigma[:, s + j]
    for j, a in enumerate("xyz"):
        cols[f"sigma_v{a}"] = res.sigma[:, j]
    for i in range(n):
        cols[f"sigma_theta_{i + 1}"] = res.sigma[:, s + 3 + i]
    for i in range(n):
        cols[f"sigma_omega_{i + 1}"] = res.sigma[:, 3 + i]
    cols["nis"] = res.nis
    if res.x_smooth is not None:  # the smoothed estimate next to the filtered one
        for j, a in enumerate("xyz"):
            cols[f"smoothed_{a}"] = res.x_smooth[:, s + j]
        for j, a in enumerate("xyz"):
            cols[f"smoothed_v{a}"] = res.x_smooth[:, j]
        for j, a in enumerate("xyz"):
            cols[f"smoothed_sigma_{a}"] = res.sigma_smooth[:, s + j]
        for j, a in enumerate("xyz"):
            cols[f"smoothed_sigma_v{a}"] = res.sigma_smooth[:, j]
    for name, arr in (("ref", ref_p), ("fk", fk_p)):
        for j, a in enumerate("xyz"):
            cols[f"{name}_{a}"] = arr[:, j]
        vel = ref_v if name == "ref" else fk_v
        for j, a in enumerate("xyz"):
            cols[f"{name}_v{a}"] = vel[:, j]
    return cols
