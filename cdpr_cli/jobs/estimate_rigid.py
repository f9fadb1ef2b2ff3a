"""`cdpr estimate` on a rigid-platform robot file (issue 25 item 6): the EKF or UKF and RTS smoother of
:mod:`cdpr_cli.core.estimators.rigid_ekf` (:mod:`~cdpr_cli.core.estimators.rigid_ukf`'s time update for the UKF) over
one log, measured against its truth, into OUTDIR.

* the filter: EKF-P, EKF-UK, EKF-UKP, UKF-P, UKF-UK or UKF-UKP on the platform's redundant coordinates, the estimator
  the registry chooses (:func:`cdpr_cli.core.estimators.registry.choose_rigid`). The stabilisation defaults to half
  the sample rate (χ = φ = 1/(2Δt); the penalty's ξ = 1, ω = 1/(2Δt), its point-mass ω = 10 leaving the cables off
  the platform: docs/your-robot.md), the setting benchmarks/rigid_cases.py and tests/test_rigid_ekf.py measure;
  ``--chi``/``--phi``/``--xi``/``--omega`` override it;
* the noise of the sensors tuning (:mod:`cdpr_cli.core.estimators.tuning`): R from the angles' quantisation
  (Δ²/12 + noise²), the torque σ from the logged effort's noise and the stated ``model_torque``;
* the unknown torques carried as states (x = [q̇; q; d], :class:`cdpr_cli.core.estimators.ekf.Disturbance`) by the
  point-mass rule: the sensors tuning's prior (``disturbance_fraction`` × the robot file's Coulomb level, or
  ``disturbance_torque``; ``disturbance_time``), dropped where the measured cables leave a pose direction free
  kinematically (:func:`rigid_tuning`);
* the initial pose from the all-cable forward kinematics (:mod:`cdpr_cli.core.kinematics.rigid`) at the first
  sample, at rest, with the prior :data:`P0_QD` / :data:`P0_Q`;
* outputs: estimate.csv or .parquet with named columns (position, quaternion qw qx qy qz — planar: phi —, velocity,
  angular velocity, their σ, orientation σ in the tangent space per axis, the smoothed estimate, the truth and the
  all-cable FK; with the disturbance torques the point mass's disturbance_i, sigma_disturbance_i,
  smoothed_disturbance_i and, on a cdpr simulation with friction, ref_disturbance_i), estimate.mcap (every column,
  and the pose with its orientation as geometry_msgs/PoseStamped), metrics.json (``platform``: the orientation
  blocks of schemas/metrics.schema.json; ``disturbance_error`` as a point mass's) and, with ``--export-tum``,
  estimate.tum with the estimate's own quaternion; figures/*.png (:mod:`cdpr_cli.report.figures_rigid`) unless
  ``--no-figures``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.estimators import tuning as sensor_tuning
from cdpr_cli.core.estimators.ekf import BaumgarteUnstable, FilterDivergence, check_stability
from cdpr_cli.core.evaluation import metrics as M
from cdpr_cli.core.evaluation import rigid_pose as RP
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.kinematics.fk import FKVelocityStream
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.errors import ConfigError, DivergenceError, InputError, warn
from cdpr_cli.ingest import read_log
from cdpr_cli.ingest.timeline import Regularised, check_cable_speeds, regularise
from cdpr_cli.jobs.checks import calibrated_angles, check_wiring
from cdpr_cli.jobs.estimate_config import EstimateConfig
from cdpr_cli.jobs.measure import json_clean, simulated_friction, time_metrics
from cdpr_cli.jobs.prepare import check_inputs, make_formulation
from cdpr_cli.jobs.rigid_observability import observability_block
from cdpr_cli.jobs.rigid_reference import RigidReference
from cdpr_cli.limits import MEMORY_HINT, given_max_memory, held_budget, size_text
from cdpr_cli.log import Log
from cdpr_cli.progress import NoProgress, Progress
from cdpr_cli.report.verdict import sigma_verdict, smoothed_verdict

P0_QD, P0_Q = 1e-4, 1e-6  # prior variances of q̇ (m²/s², 1/s²) and q (m², 1) about the FK start (1 cm/s, 1 mm)
DEFAULT_FILTER = "ekf-uk"  # without --filter on a rigid robot file
GAIN_SYMBOL = {"chi": "χ", "phi": "φ", "xi": "ξ", "omega": "ω"}  # in the tuning notes
AXES = {"spatial": {"position": ("x", "y", "z"), "orientation": ("rx", "ry", "rz"), "velocity": ("vx", "vy", "vz"),
                    "angular_velocity": ("wx", "wy", "wz")},
        "planar": {"position": ("x", "y"), "orientation": ("phi",), "velocity": ("vx", "vy"),
                   "angular_velocity": ("wz",)}}
QUATERNION = ("qw", "qx", "qy", "qz")
# the point-mass options the rigid filter does not take: (field, its default, option, why)
NOT_FOR_RIGID = (
    ("band", None, "--band", "a point-mass FK band"),
    ("initial", None, "--initial", "the rigid filter starts from the all-cable FK pose"),
    ("jacobian", "paper", "--jacobian", "the rigid filter's Jacobian is its own (rigid_ekf.linearised_step)"),
    ("open_loop", False, "--open-loop", "an open-loop rigid run is not built yet"),
    ("mass_scale", 1.0, "--mass-scale", "a scaled rigid platform is not built yet"),
)


# the verdict's advice on a rigid platform: the point-mass ADVICE's, in its terms (what is wrong, what to do)
RIGID_ADVICE = {
    "over-confident": ("σ is too small for the errors",
                       "fit model_torque to the log with cdpr tune LOG --robot FILE -o TUNING.toml and estimate with "
                       "--tuning TUNING.toml, or record at a higher rate (the model's forward Euler step); check the "
                       "robot file (mass, inertia, attachments)"),
    "conservative": ("σ is larger than the errors",
                     "fit model_torque to the log with cdpr tune LOG --robot FILE -o TUNING.toml and estimate with "
                     "--tuning TUNING.toml, or give the angle sensor's resolution (--counts-per-rev)"),
}


def _rigid_advice(verdict: dict | None, friction_left_out: float = 0.0) -> dict | None:
    """The verdict with :data:`RIGID_ADVICE` in place of the point-mass advice; an over-confident σ while the robot
    file's Coulomb friction (``friction_left_out``, its largest, N m) is not compensated names ``--friction-comp
    coulomb`` first: the point mass's force balance that confirms it in the efforts is not a rigid platform's."""
    if verdict is None or verdict["sigma"] not in RIGID_ADVICE:
        return verdict
    problem, remedy = RIGID_ADVICE[verdict["sigma"]]
    if verdict["sigma"] == "over-confident" and friction_left_out > 0:
        remedy = (f"the robot file states Coulomb friction (up to {friction_left_out:.3g} N m) that the model leaves "
                  f"out: --friction-comp coulomb subtracts it (eq 48); else {remedy}")
    return {**verdict, "advice": f"{problem}: {remedy}"}


def friction_left_out(cfg: EstimateConfig, robot: RigidRobot) -> float:
    """The largest Coulomb friction the robot file states that the run does not compensate (0: none)."""
    return float(np.max(robot.cables.coulomb_friction, initial=0.0)) if cfg.friction_comp == "none" else 0.0


@dataclass(frozen=True, eq=False)
class RigidRun:
    """What one rigid run produced: its metrics document and the table file's name."""

    config: EstimateConfig
    robot: RigidRobot
    metrics: dict
    table_file: str
    warnings: list[str]


def refuse_unsupported(cfg: EstimateConfig) -> None:
    """One line for what the rigid filter does not do (filter, engine, point-mass options), before any reading."""
    try:
        kind = estimators.filter_kind(cfg.filter)
    except ValueError as exc:
        raise ConfigError(str(exc), where="--filter") from None
    try:  # the registry's own refusal (an algorithm without kernels, numba missing)
        estimators.choose_rigid(kind, cfg.engine)
    except ValueError as exc:
        raise ConfigError(str(exc), where="--engine", hint="auto or numpy") from None
    except ImportError as exc:
        raise ConfigError(str(exc), where="--engine", hint="pip install numba, or --engine numpy") from None
    for name, default, option, why in NOT_FOR_RIGID:
        if getattr(cfg, name) != default:
            raise ConfigError(f"not available on a rigid platform: {why}", where=option)
    try:
        estimators.smoothed(cfg.smoother)
    except ValueError as exc:
        raise ConfigError(str(exc), where="--smoother") from None


@dataclass(frozen=True, eq=False)
class RigidPrepared:
    """A rigid run up to its filter."""

    cfg: EstimateConfig
    robot: RigidRobot
    log: Log
    reg: Regularised
    sensors: tuple[int, ...]  # 1-based
    form: object
    params: dict[str, float]
    tuning: rekf.RigidTuning
    tuning_name: str
    notes: tuple[str, ...]
    theta: np.ndarray
    tau: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    fk: rk.PoseSolution
    warnings: list[str]
    observability: dict | None = None  # metrics.json's block (jobs.rigid_observability.observability_block)


def _formulation(cfg: EstimateConfig, tf, dt: float):  # noqa: ANN001, ANN202 - a TuningFile; (Formulation, params)
    """The formulation with χ = φ = 1/(2Δt), and the penalty's ξ = 1, ω = 1/(2Δt), unless given on the command line
    (module docstring)."""
    half = 0.5 / dt
    cfg = replace(cfg, chi=half if cfg.chi is None else cfg.chi, phi=half if cfg.phi is None else cfg.phi,
                  xi=1.0 if cfg.xi is None else cfg.xi, omega=half if cfg.omega is None else cfg.omega)
    return make_formulation(cfg, tf)


def _torques(log: Log, robot: RigidRobot) -> np.ndarray:
    """The motor torques (N, n) the filter holds over each step: the logged effort, times k_t for currents."""
    return robot.cables.torque_constant * log.effort if log.effort_kind == "current" else np.asarray(log.effort)


def rigid_tuning(cfg: EstimateConfig, robot: RigidRobot, log: Log, theta: np.ndarray, dt: float,
                 spec: sensor_tuning.SensorSpec, name: str, observability: dict | None = None,
                 sensors: tuple[int, ...] = ()) -> tuple[rekf.RigidTuning, tuple[str, ...]]:
    """The rigid filter's noise from a ``[sensors]`` table ``spec`` (module docstring) and the tuning's notes: the
    angle variances (× ``r_scale``), the torque σ (the effort's noise and ``model_torque``) and the disturbance
    torques of the point-mass rule (:func:`cdpr_cli.core.estimators.tuning.disturbance_prior`, not carried where the
    angles resolve the cables coarsely), dropped where ``observability`` (its metrics.json block) says the measured
    cables (1-based ``sensors``, named in the note) leave a pose direction free: an unknown torque cannot be told
    from motion along it (as :func:`cdpr_cli.jobs.prepare.disturbance_where_fixed` for a point mass); the table's
    other values are the point-mass filter's. `cdpr tune` calls it with each trial ``spec``."""
    ang = sensor_tuning.angle_resolution(theta, log.metadata, cfg.read_options.counts_per_rev)
    tn, note = sensor_tuning.effort_torque_noise(log.effort, log.effort_kind, robot.cables, log.metadata)
    pm = sensor_tuning.sensors_tuning(robot.cables, dt, ang, tn, note, spec, name=name)
    if pm.disturbance is not None and observability is not None and observability["kinematic"] == "partial":
        names = "{" + ",".join(map(str, sensors)) + "}"
        pm = sensor_tuning.without_disturbance(pm, f"motors {names} do not fix the pose kinematically, so an unknown "
                                                   "torque cannot be told from motion along the direction they leave "
                                                   "free")
    quant = None if pm.quant_step is None else np.asarray(pm.quant_step, float)  # rounded readings: the sensors rule
    return rekf.RigidTuning(angle_var=pm.r_diag(robot.n), torque_sigma=np.asarray(pm.torque_sigma, float),
                            disturbance=pm.disturbance, quant_step=quant,
                            quant_var=None if quant is None else pm.quant_var_diag(robot.n)), pm.notes


def initial_state(prep: RigidPrepared, tuning: rekf.RigidTuning) -> tuple[np.ndarray, np.ndarray]:
    """(x0, P0) of the filter with ``tuning``: the prepared [q̇; q] start and prior, and with disturbance torques d
    = 0 at their stationary variance σ² (the point mass's P0)."""
    dist = tuning.disturbance
    if dist is None:
        return prep.x0, prep.P0
    m, n = prep.x0.size, prep.robot.n
    P0 = np.zeros((m + n, m + n))
    P0[:m, :m], P0[m:, m:] = prep.P0, np.diag(dist.variance())
    return np.concatenate([prep.x0, np.zeros(n)]), P0


def prepare_rigid(cfg: EstimateConfig, robot: RigidRobot) -> RigidPrepared:
    """Read and check the log, build the noise and the initial state."""
    from cdpr_cli.config import load_tuning

    refuse_unsupported(cfg)
    cables = robot.cables
    tf = load_tuning(cfg.tuning)
    if tf.sensors is None:
        raise ConfigError(f"tuning {tf.name!r} gives point-mass Q and R blocks; a rigid platform takes a [sensors] "
                          "tuning (R from the angles, the torque σ from the effort)", where="--tuning",
                          hint="the sensors tuning (the default)")
    log = read_log(cfg.log, options=replace(cfg.read_options, robot_joints=cables.motor_names))
    reg = regularise(log, strict=cfg.strict, gap_factor=cfg.gap_factor, warn_gaps=True)
    log = reg.log
    sensors = check_inputs(cfg, log, cables)
    if reg.axis.n_gaps:
        g = reg.axis.gaps[0]
        raise InputError(f"the log has {reg.axis.n_gaps} gap(s) (first t={g.t_start:.6g}–{g.t_end:.6g} s); the "
                         "rigid filter does not predict through gaps yet", path=log.source,
                         hint="estimate the parts between the gaps, or raise --gap-factor")
    theta = calibrated_angles(log, cables)
    check_cable_speeds(log, cables, theta)
    if cfg.checks:  # a flipped sign, swapped motors, whole turns, a frozen encoder: refused (jobs.checks)
        check_wiring(log, robot, theta)
    dt = float(reg.axis.dt_nominal)
    form, params = _formulation(cfg, tf, dt)
    try:
        check_stability(form, float(np.max(np.diff(log.t))))
    except BaumgarteUnstable as exc:
        raise ConfigError(str(exc), where="--chi/--phi" if "chi" in params else "--xi/--omega") from None
    fk = rk.solve(robot, cables.cable_lengths(theta))
    if fk.flagged[0]:
        raise InputError("the all-cable forward kinematics finds no pose at the first sample, where the filter "
                         "starts", path=log.source, where=f"t={log.t[0]:.6g} s",
                         hint="check the robot file (l0, winch_radius, exit and attachment points), the angle units")
    pos = np.zeros(3)
    pos[: robot.platform.dim] = fk.position[0]
    q0, qd0 = rg.consistent_state(robot, rg.Pose(position=pos, orientation=fk.rotation[0]))
    s = robot.s
    P0 = np.diag(np.r_[np.full(s, P0_QD), np.full(s, P0_Q)])
    tau = _torques(log, robot)
    warnings_out = list(reg.warnings)
    obs, msg = observability_block(robot, sensors, log.t, fk, tau, dt)
    if obs["warned"]:  # else a note: the summary's observability line and metrics.json's block
        warn(msg)
        warnings_out.append(msg)
    tuning, pm_notes = rigid_tuning(cfg, robot, log, theta, dt, tf.sensors, tf.name, obs, sensors)
    given = [cfg.chi, cfg.phi] if "chi" in params else [cfg.xi, cfg.omega]
    gains = ", ".join(f"{GAIN_SYMBOL.get(k, k)} = {v:g}" for k, v in params.items() if k != "alpha")
    notes = (*pm_notes[:2], f"stabilisation {gains}" + (" (half the sample rate)" if given == [None, None] else ""),
             *(n for n in pm_notes[2:] if sensor_tuning.DISTURBANCE_NOTE in n))
    return RigidPrepared(cfg, robot, log, reg, sensors, form, params, tuning, tf.name, notes, theta,
                         tau, np.concatenate([qd0, q0]), P0, fk, warnings_out, observability=obs)


@dataclass(frozen=True, eq=False)
class RigidResult:
    """The filter's (and smoother's) pose tracks, its NIS and angles corrected per sample, the constraint error."""

    filt: RP.PoseTrack
    smooth: RP.PoseTrack | None
    nis: np.ndarray
    n_obs: np.ndarray
    phi_sq: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    held: np.ndarray  # (N, n) the torques the filter held over each step (rigid_ekf.RigidEstimate.tau)
    states: np.ndarray  # (N, 2s or 2s + n) the filter's posterior states
    disturbance: tuple[np.ndarray, np.ndarray] | None = None  # the estimated d (N, n) and its 1σ, N m
    smoothed_disturbance: np.ndarray | None = None  # the smoother's d (N, n)
    engine: str = "numpy"  # the forward pass's (rigid_ekf.RigidEstimate.engine)


def check_held_memory(prep: RigidPrepared, smooth: bool) -> None:
    """Refuse, before filtering, a log whose per-sample covariances (:func:`rigid_ekf.held_bytes`) would not fit
    the memory budget (``--max-memory``, else what the machine has free): one line, not an out-of-memory kill
    minutes into the run."""
    need = rekf.held_bytes(prep.tuning.state_size(prep.robot.s, prep.robot.n), prep.log.n_samples, smooth)
    budget = held_budget(prep.cfg.read_options.max_memory)
    if budget is not None and need > budget:
        raise InputError(f"{prep.log.n_samples} samples on this {prep.robot.kind} platform need about "
                         f"{size_text(need)} for the rigid filter's covariances"
                         f"{' and the smoother' if smooth else ''}, more than the {size_text(budget)} "
                         f"{'budget' if given_max_memory(prep.cfg.read_options.max_memory) else 'free'}",
                         path=prep.log.source, hint="estimate a shorter part of the log"
                         f"{', or without --smoother rts' if smooth else ''}; {MEMORY_HINT}")


def observed_angles(prep: RigidPrepared) -> np.ndarray:
    """(N,) how many measured angles each sample's correction has (none at sample 0, where the filter starts)."""
    obs = np.count_nonzero(np.isfinite(prep.theta[:, [i - 1 for i in prep.sensors]]), axis=1)
    obs[0] = 0
    return obs


def estimator_for(prep: RigidPrepared) -> estimators.RigidEstimator:
    """The rigid estimator ``--filter`` and ``--engine`` choose for the prepared log."""
    return estimators.choose_rigid(estimators.filter_kind(prep.cfg.filter), prep.cfg.engine,
                                   steps=prep.log.n_samples - 1)


def build_note(prep: RigidPrepared, what: str) -> str | None:
    """The line to say before a run that first builds the compiled rigid filter for this machine (the bar does not
    move while numba builds it), or None when nothing is built."""
    if not estimator_for(prep).needs_build():
        return None
    return building_line(what)


def building_line(what: str) -> str:
    """The one line said before the compiled rigid filter's first build on this machine (before ``what``)."""
    return f"building the compiled rigid filter for this machine before {what} (once; a few minutes, then cached)"


def run_filter(prep: RigidPrepared, tuning: rekf.RigidTuning, smooth: bool = False,
               report: Callable[[int], None] | None = None) -> rekf.RigidEstimate:
    """The estimator ``--filter`` names over the prepared log under ``tuning`` (estimate's and each tune trial's):
    FilterDivergence at the sample where a state turns non-finite, or (t NaN: the step is not known) where the
    linear algebra fails (a singular innovation covariance, a smoother's SVD)."""
    estimator = estimator_for(prep)
    t = prep.log.t
    try:
        est = estimator.run(prep.robot, prep.form, tuning, t, prep.theta, prep.tau, tuple(i - 1 for i in prep.sensors),
                            *initial_state(prep, tuning), smooth=smooth, report=report,
                            coulomb=prep.cfg.friction_comp == "coulomb")
    except np.linalg.LinAlgError as exc:
        raise FilterDivergence(f"the rigid filter's linear algebra failed ({exc})", float("nan")) from None
    bad = ~np.isfinite(est.x).all(axis=1)
    if bad.any():
        raise FilterDivergence("the rigid filter diverged (a non-finite state)", float(t[int(np.argmax(bad))]))
    return est


def filter_log(prep: RigidPrepared, progress: Progress) -> RigidResult:
    """The filter (and the RTS smoother), its states at the samples' times turned into pose tracks."""
    robot, log = prep.robot, prep.log
    smooth = estimators.smoothed(prep.cfg.smoother)
    check_held_memory(prep, smooth)
    note = build_note(prep, f"the {log.n_samples}-sample log")
    if note is not None:
        progress.note(note)
    try:
        est = run_filter(prep, prep.tuning, smooth, progress.advance)
    except FilterDivergence as exc:
        known = not math.isnan(exc.t)
        raise DivergenceError(exc.what, path=log.source, where=f"t={exc.t:.6g} s" if known else None,
                              hint="check units (rad, A or N m), --sensors and "
                              + ("--chi/--phi" if known else "the tuning")) from None
    tracks = []
    for X, P in ((est.x, est.P), (est.x_smooth, est.P_smooth)) if smooth else ((est.x, est.P),):
        tracks.append(RP.track(robot, rekf.at_sample_times(robot, prep.form, log.t, X, est.tau), P))
        progress.advance(log.n_samples)
    s, n = robot.s, robot.n
    phi = np.array([rg.phi(robot, x[s:2 * s]) for x in est.x])
    obs = observed_angles(prep)
    ds = est.disturbance(robot, smoothed=True)
    return RigidResult(tracks[0], tracks[1] if smooth else None, est.nis, obs, np.einsum("ij,ij->i", phi, phi),
                       est.x[:, 2 * s - n:2 * s], est.x[:, s - n:s], est.tau, est.x, est.disturbance(robot),
                       None if ds is None else ds[0], est.engine)


def _named(names: tuple[str, ...], a: np.ndarray, prefix: str = "") -> dict[str, np.ndarray]:
    return {f"{prefix}{c}": a[:, j] for j, c in enumerate(names)}


def _track_columns(robot: RigidRobot, tr: RP.PoseTrack, prefix: str = "") -> dict[str, np.ndarray]:
    """x y z, qw qx qy qz (planar: phi), vx vy vz, wx wy wz (planar: wz) and, with a covariance, sigma_ of each
    (the orientation's per tangent axis: sigma_rx … or sigma_phi)."""
    ax = AXES[robot.kind]
    rot = QUATERNION if robot.kind == "spatial" else ("phi",)
    cols = {**_named(ax["position"], tr.position, prefix), **_named(rot, tr.orientation, prefix),
            **_named(ax["velocity"], tr.velocity, prefix),
            **_named(ax["angular_velocity"], tr.angular_velocity, prefix)}
    if tr.cov is not None:
        sig, sl = tr.sigma(), RP.block_slices(robot)
        for b in RP.BLOCKS:
            cols.update(_named(ax[b], sig[:, sl[b]], f"{prefix}sigma_"))
    return cols


def _fk_track(robot: RigidRobot, prep: RigidPrepared) -> RP.PoseTrack:
    """The all-cable FK baseline: its poses, velocity and angular velocity
    (:func:`~cdpr_cli.core.kinematics.fk.fk_velocity`, :func:`~cdpr_cli.core.evaluation.rigid_pose.fk_angular_velocity`
    at ``--fk-cutoff``), NaN where the FK is flagged: the velocity differentiates across the flagged samples
    (:class:`~cdpr_cli.core.kinematics.fk.FKVelocityStream`), the twist is NaN from there on (its low-pass does not
    forget a missing pose)."""
    bad = prep.fk.flagged[:, None]
    p = np.where(bad, np.nan, prep.fk.position)
    rot = np.where(bad, np.nan, prep.fk.rotation)
    t, fc = prep.log.t, prep.cfg.fk_cutoff_hz
    return RP.PoseTrack(p, rot, FKVelocityStream(fc).add(t, p), RP.fk_angular_velocity(t, rot, fc))


def truth_of(robot: RigidRobot, log: Log) -> RP.PoseTrack | None:
    """The log's platform truth, when it has every part of it (p, v, quaternion, angular velocity)."""
    tr = log.truth
    if tr is None or any(getattr(tr, k) is None for k in ("p", "v", "quaternion", "angular_velocity")):
        return None
    return RP.truth_track(robot, tr.p, tr.quaternion, tr.v, tr.angular_velocity)


def missed_torque(prep: RigidPrepared, res: RigidResult) -> np.ndarray | None:
    """The truth of the disturbance torques d (N, n), N m, on a cdpr simulation with friction: what the filter's
    model misses, −F_C(θ, θ̇) of the simulated motors (:func:`cdpr_cli.jobs.measure.simulated_friction`), plus the
    Coulomb compensation the filter subtracted (τ − the held torque); None without d or such a truth."""
    from cdpr_cli.rigid_config import rigid_robot_from_dict

    if res.disturbance is None:
        return None
    law = simulated_friction(prep.log, lambda doc: rigid_robot_from_dict(doc).cables)
    if law is None:
        return None
    th, om = prep.log.truth.theta, prep.log.truth.omega
    return -(law.torque(th, om) - law.viscous * om) + (prep.tau - res.held)


def disturbance_error(prep: RigidPrepared, res: RigidResult, X: np.ndarray, ref: np.ndarray) -> dict:
    """metrics.json's ``disturbance_error``, as a point mass's (:class:`cdpr_cli.jobs.measure.MissedFriction`): per
    motor the RMS of d − truth, the truth's RMS, their ratio and the share of samples inside d's ±2σ; and the
    error's part that moves the platform (``observable_rms``, ``observable_relative``): without the torques along
    which the cables only pull against each other at the filter's states X (:func:`rigid_ekf.unmoving_torques`),
    which no angle tells (d keeps its prior there)."""
    d, sig = res.disturbance
    e = d - ref
    rms = np.sqrt(np.mean(e**2, axis=0))
    ref_rms = np.sqrt(np.mean(ref**2, axis=0))
    seen = e - np.einsum("kij,kj->ki", rekf.unmoving_torques(prep.robot, prep.form, X, res.held), e)
    seen_rms = np.sqrt(np.mean(seen**2, axis=0))

    def ratio(num: np.ndarray) -> list[float | None]:
        return [float(a / b) if b > 0 else None for a, b in zip(num, ref_rms, strict=True)]

    return {"rms": [float(v) for v in rms], "truth_rms": [float(v) for v in ref_rms], "relative": ratio(rms),
            "coverage_2sigma": [float(v) for v in np.mean(np.abs(e) <= 2.0 * sig, axis=0)],
            "observable_rms": [float(v) for v in seen_rms], "observable_relative": ratio(seen_rms)}


def table(prep: RigidPrepared, res: RigidResult, truth: RP.PoseTrack | None,
          fk: RP.PoseTrack, missed: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The per-sample table (module docstring), columns by name; ``missed``: the disturbance torques' truth."""
    robot = prep.robot
    cols = {"t": prep.log.t, **_track_columns(robot, res.filt)}
    for i in range(robot.n):
        cols[f"theta_{i + 1}"] = res.theta[:, i]
    for i in range(robot.n):
        cols[f"omega_{i + 1}"] = res.omega[:, i]
    cols["nis"] = res.nis
    if res.disturbance is not None:  # the torques the robot file misses (ekf.Disturbance), N m
        for i in range(robot.n):
            cols[f"disturbance_{i + 1}"] = res.disturbance[0][:, i]
        for i in range(robot.n):
            cols[f"sigma_disturbance_{i + 1}"] = res.disturbance[1][:, i]
        if res.smoothed_disturbance is not None:
            for i in range(robot.n):
                cols[f"smoothed_disturbance_{i + 1}"] = res.smoothed_disturbance[:, i]
        if missed is not None:
            for i in range(robot.n):
                cols[f"ref_disturbance_{i + 1}"] = missed[:, i]
    if res.smooth is not None:
        cols.update(_track_columns(robot, res.smooth, "smoothed_"))
    if truth is not None:
        cols.update(_track_columns(robot, truth, "ref_"))
        sl = RP.block_slices(robot)
        err = RP.errors(res.filt, truth)
        for b, short in zip(RP.BLOCKS, ("p", "r", "v", "w"), strict=True):
            cols[f"nees_{short}"] = RP.nees(err[:, sl[b]], res.filt.cov[:, sl[b], sl[b]])
    cols.update(_track_columns(robot, fk, "fk_"))
    return cols


def _axis_stats(names: tuple[str, ...], err: np.ndarray, pad: tuple[str, ...] = ()) -> dict:
    """{rms, max} per named axis of errors (N, k) over the finite samples; ``pad``: axes given as None."""
    ok = np.isfinite(err).all(axis=1)
    e = err[ok]
    rms = np.sqrt(np.mean(e * e, axis=0)) if e.size else np.full(err.shape[1], np.nan)
    mx = np.max(np.abs(e), axis=0) if e.size else np.full(err.shape[1], np.nan)
    return {"rms": {**dict(zip(names, map(float, rms), strict=True)), **dict.fromkeys(pad)},
            "max": {**dict(zip(names, map(float, mx), strict=True)), **dict.fromkeys(pad)}}


def _xyz_pad(robot: RigidRobot) -> tuple[str, ...]:
    return ("z",) if robot.kind == "planar" else ()


def error_blocks(robot: RigidRobot, err: np.ndarray, prefix: str = "") -> dict:
    """position_error, velocity_error (x y z; planar z None), orientation_error (per tangent axis, and the rotation
    angle |δφ| RMS and max) and angular_velocity_error of errors [p; δφ; v; ω] (N, m)."""
    sl, ax = RP.block_slices(robot), AXES[robot.kind]
    pad = _xyz_pad(robot)
    ori = _axis_stats(ax["orientation"], err[:, sl["orientation"]])
    ang = np.linalg.norm(err[:, sl["orientation"]], axis=1)
    ang = ang[np.isfinite(ang)]
    ori["angle_rms"] = float(np.sqrt(np.mean(ang * ang))) if ang.size else None
    ori["angle_max"] = float(np.max(ang)) if ang.size else None
    return {f"{prefix}position_error": _axis_stats(("x", "y", "z")[: robot.platform.dim], err[:, sl["position"]], pad),
            f"{prefix}orientation_error": ori,
            f"{prefix}velocity_error": _axis_stats(("x", "y", "z")[: robot.platform.dim], err[:, sl["velocity"]], pad),
            f"{prefix}angular_velocity_error": _axis_stats(ax["angular_velocity"], err[:, sl["angular_velocity"]])}


def consistency(robot: RigidRobot, err: np.ndarray, tr: RP.PoseTrack, with_nees: bool = True) -> dict:
    """Per block: 2σ coverage and median σ / RMS per axis and (``with_nees``) the NEES against its χ² band, as
    :class:`cdpr_cli.core.evaluation.metrics.ConsistencyAccumulator` gives them for a point mass."""
    sl, ax = RP.block_slices(robot), AXES[robot.kind]
    sig = tr.sigma()
    out = {}
    for b in RP.BLOCKS:
        e, s = err[:, sl[b]], sig[:, sl[b]]
        ok = np.isfinite(e) & np.isfinite(s)
        n = np.maximum(ok.sum(axis=0), 1)
        inside = np.count_nonzero(ok & (np.abs(np.where(ok, e, 0.0)) <= 2.0 * np.where(ok, s, 0.0)), axis=0) / n
        rms = np.sqrt(np.sum(np.where(ok, e, 0.0) ** 2, axis=0) / n)
        med = np.array([np.median(s[ok[:, j], j]) if ok[:, j].any() else np.nan for j in range(e.shape[1])])
        names = ("x", "y", "z")[: e.shape[1]] if b in ("position", "velocity") else ax[b]
        pad = _xyz_pad(robot) if b in ("position", "velocity") else ()
        block = {"coverage_2sigma": {**dict(zip(names, map(float, inside), strict=True)), **dict.fromkeys(pad)},
                 "sigma_over_rms": {**dict(zip(names, map(float, med / np.where(rms > 0, rms, np.nan)), strict=True)),
                                    **dict.fromkeys(pad)}}
        if with_nees:
            v = RP.nees(e, tr.cov[:, sl[b], sl[b]])
            v = v[np.isfinite(v)]
            dof = e.shape[1]
            if v.size:
                lo, hi = M.chi2_band(float(dof))
                tlo, thi = M.chi2_band(float(dof * v.size))
                block["nees"] = {"mean": float(np.mean(v)), "dof": dof,
                                 "mean_band": [float(tlo / v.size), float(thi / v.size)],
                                 "inside_fraction": float(np.mean((v >= lo) & (v <= hi))), "probability": M.CHI2_BAND}
        out[b] = block
    return out


def rigid_metrics(prep: RigidPrepared, res: RigidResult, truth: RP.PoseTrack | None, fk: RP.PoseTrack,
                  cpu_s: float, missed: np.ndarray | None = None) -> dict:
    """metrics.json of a rigid run (schemas/metrics.schema.json with ``platform``); ``missed``: the disturbance
    torques' truth (:func:`missed_torque`)."""
    cfg, robot, log = prep.cfg, prep.robot, prep.log
    ref = truth if truth is not None else fk
    nis = res.nis[np.isfinite(res.nis)]
    out = {
        "format": "cdpr.metrics/1", "cdpr_version": __version__, "platform": robot.kind, "filter": cfg.filter,
        "formulation": prep.params, "sensors": list(prep.sensors), "log": str(log.source or cfg.log),
        "robot": robot.name, "robot_file": cfg.robot, "tuning": prep.tuning_name, "friction_comp": cfg.friction_comp,
        "initial_state":
        "all-cable FK at the first sample, at rest", "t0_ns": int(log.t0_ns), "n_samples": int(log.n_samples),
        "duration_s": float(log.duration), "dt": float(prep.reg.axis.dt_nominal),
        "reference": "truth" if truth is not None else "fk-all",
    }
    err = RP.errors(res.filt, ref)
    out.update(error_blocks(robot, err))
    if truth is not None:
        fk_err = RP.errors(fk, truth)
        fk_blocks = error_blocks(robot, fk_err, "fk_")
        out.update(fk_blocks)
        out["consistency"] = consistency(robot, err, res.filt)
        q3 = RP.quaternions(robot, res.filt.orientation)
        ape = RP.ape(RP.positions3(res.filt.position), q3, RP.positions3(truth.position),
                     RP.quaternions(robot, truth.orientation))
        out["ape"] = {k: RP.stats(v) for k, v in ape.items()}
        fk_ok = np.isfinite(fk.position).all(axis=1)
        fk_ape = RP.ape(RP.positions3(fk.position[fk_ok]), RP.quaternions(robot, fk.orientation[fk_ok]),
                        RP.positions3(truth.position[fk_ok]), RP.quaternions(robot, truth.orientation[fk_ok]))
        out["fk_ape"] = {k: RP.stats(v) for k, v in fk_ape.items()}
    if missed is not None:
        out["disturbance_error"] = disturbance_error(prep, res, res.states, missed)
    out["timing"] = {"step_mean_s": cpu_s / max(log.n_samples - 1, 1), "engine": res.engine}
    out["constraint_violation"] = {"max": float(np.max(res.phi_sq)), "rms": float(np.sqrt(np.mean(res.phi_sq**2)))}
    out["nis_mean"] = float(np.mean(nis)) if nis.size else None
    out["nis"] = M.nis_consistency(res.nis, res.n_obs)
    out["nis_dof"] = float(np.mean(res.n_obs[res.n_obs > 0])) if np.any(res.n_obs > 0) else 0.0
    out["tuning_notes"] = list(prep.notes)
    out["smoother"] = cfg.smoother
    out["n_gaps"] = 0
    out["n_masked"] = sum(int(np.count_nonzero(~np.isfinite(log.theta[1:, i - 1]))) for i in prep.sensors)
    out["warnings"] = list(prep.warnings)
    if prep.observability is not None:
        out["observability"] = prep.observability
    out["time"] = time_metrics(prep.reg)
    left_out = friction_left_out(cfg, robot)
    out["verdict"] = _rigid_advice(sigma_verdict(out["nis"], out.get("consistency"), quantities=RP.BLOCKS), left_out)
    if res.smooth is not None:
        serr = RP.errors(res.smooth, ref)
        out["smoothed"] = error_blocks(robot, serr)
        if truth is not None:
            out["smoothed"]["consistency"] = consistency(robot, serr, res.smooth, with_nees=True)
            out["smoothed"]["verdict"] = _rigid_advice(smoothed_verdict(out["smoothed"]["consistency"],
                                                                        quantities=RP.BLOCKS), left_out)
    return json_clean(out)


def write_tum_of(path: Path, robot: RigidRobot, t: np.ndarray, t0_ns: int, tr: RP.PoseTrack) -> None:
    """estimate.tum: t x y z qx qy qz qw of the filter's pose (planar: z = 0, the turn about z)."""
    from cdpr_cli.report.tum import write_tum

    write_tum(path, t + t0_ns * 1e-9, RP.positions3(tr.position), RP.quaternions(robot, tr.orientation))


def _measured(prep: RigidPrepared, ref: RigidReference | None, progress: Progress):  # noqa: ANN202
    """The prepared run filtered (and smoothed) and measured: its result, the truth and FK tracks, the torque the
    model misses (:func:`missed_torque`, or None) and metrics.json."""
    import time

    cfg, robot, log = prep.cfg, prep.robot, prep.log
    passes = 4 if estimators.smoothed(cfg.smoother) else 2  # forward, backward, and each pose track
    progress.start(log.n_samples * passes, f"{cfg.filter} {Path(cfg.log).name}")
    cpu = time.process_time()
    res = filter_log(prep, progress)
    cpu = time.process_time() - cpu
    truth, fk = truth_of(robot, log), _fk_track(robot, prep)
    missed = missed_torque(prep, res)
    m = rigid_metrics(prep, res, truth, fk, cpu, missed)
    if ref is not None:
        m["reference_eval"] = json_clean(ref.result(robot, res.filt))
    return res, truth, fk, missed, m


def run_metrics(cfg: EstimateConfig, robot: RigidRobot) -> dict:
    """The metrics document of :func:`run_to_dir` — the same filter on the same prepared log, so the same numbers
    (but the CPU time) — without writing anything (`cdpr sweep`'s cells on a rigid-platform robot file)."""
    prep = prepare_rigid(cfg, robot)
    ref = None if cfg.reference is None else RigidReference(cfg.reference, prep.log, cfg.fk_cutoff_hz)
    return _measured(prep, ref, NoProgress())[-1]


def run_to_dir(cfg: EstimateConfig, robot: RigidRobot, outdir: str | Path, *, progress: Progress | None = None,
               table_format: Callable[[int], str] = lambda n: "csv", figures: bool = True) -> RigidRun:
    """`cdpr estimate` on a rigid platform into OUTDIR (atomic; module docstring), its table in the format
    ``table_format(n_samples)`` gives (``csv`` or ``parquet``: :func:`cdpr_cli.jobs.estimate.table_format_for`). The
    caller has checked OUTDIR."""
    from cdpr_cli.atomic import atomic_dir
    from cdpr_cli.report import export

    progress = progress or NoProgress()
    prep = prepare_rigid(cfg, robot)
    log = prep.log
    ref = None if cfg.reference is None else RigidReference(cfg.reference, log, cfg.fk_cutoff_hz)  # read before the run
    fmt = table_format(log.n_samples)
    t0_ns, clock = export.clock_origin(log.t0_ns, cfg.t0_ns, log.source or cfg.log)
    res, truth, fk, missed, m = _measured(prep, ref, progress)
    cols = table(prep, res, truth, fk, missed)
    meta = export.output_meta(m)
    with atomic_dir(Path(outdir), replace=True) as tmp:
        writer = export.TABLE_WRITERS[fmt](Path(tmp) / f"estimate.{fmt}", list(cols), comments=meta)
        writer.add(cols)
        writer.close()
        export.write_rigid_mcap(Path(tmp) / "estimate.mcap", cols, log.t, t0_ns, clock, meta,
                                RP.positions3(res.filt.position), RP.quaternions(robot, res.filt.orientation), robot)
        if cfg.export_tum:
            write_tum_of(Path(tmp) / "estimate.tum", robot, log.t, log.t0_ns, res.filt)
        if ref is not None:
            ref.write_pairs_tum(Path(tmp) / "estimate_at_reference.tum")
        export.write_metrics(Path(tmp) / "metrics.json", m)
        if figures:
            from cdpr_cli.report.figures_rigid import write_run_figures

            write_run_figures(Path(tmp) / "figures", robot, cols, res.filt, m)
    return RigidRun(cfg, robot, m, f"estimate.{fmt}", prep.warnings)
