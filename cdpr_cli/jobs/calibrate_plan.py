"""`cdpr calibrate --plan`: which poses to record for a calibration, or whether a recorded log is informative enough.

``run(config, progress) -> PlanRun``. Without a log: candidate poses in the robot's workspace
(:func:`cdpr_cli.core.calibration.plan.candidate_poses`), K of them chosen by a greedy D-optimal design of the
reduced information of the requested ``--fit`` groups (after the gauge, as calibrate identifies them), ordered
into a short path and written as a waypoint file (schemas/waypoints.schema.json) that
``cdpr simulate --trajectory waypoints --waypoints FILE`` runs as it is: segment times such that the 5th-degree
law stays within 2 m/s² and 1 m/s, slowed down until the nominal robot's controller plan (the simulator's own
check: workspace and tensions ≥ 5 N) accepts it. With logs: the samples calibrate would choose, the combinations
they identify and those they do not, each with its 1σ; when some combination the workspace could identify is not
identified, the K poses that best complete the log are written and the plan is refused with one line.

On a rigid-platform robot file the candidates are poses (:func:`cdpr_cli.core.calibration.plan.candidate_rigid_poses`:
positions about home, each with a grid of tilts) and the information is the rigid identification's (lengths of the
pose with the attachments rotated; ``--fit attachment`` too), the path's order counts a turn by the platform's size,
and each waypoint carries its orientation (``rpy``, degrees), checked by the rigid simulator's plan.

Written atomically beside each other: the waypoint TOML (a header with how it was made and the expected 1σ of
every combination) and ``<stem>.metrics.json`` (the plan's document).
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_file, check_output
from cdpr_cli.config import loads_toml
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.calibration import plan as plan
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation import rigid as rigid_sim
from cdpr_cli.core.simulation import trajectories
from cdpr_cli.core.simulation.control import feedforward
from cdpr_cli.errors import ConfigError, InputError, warn
from cdpr_cli.ingest import ReadOptions
from cdpr_cli.jobs.calibrate import (
    DEFAULT_FIT,
    DEFAULT_SAMPLES,
    MAX_SAMPLES,
    MIN_SAMPLES,
    CalibrateConfig,
    _check_informative,
    _check_platform,
    _geometry,
    _priors,
    _read,
    _rigid_poses,
    choose_samples,
    side_paths,
)
from cdpr_cli.progress import NoProgress, Progress
from cdpr_cli.rigid_config import load_any_robot
from cdpr_cli.schemas_util import validate

DEFAULT_POSES = 20
MIN_POSES, MAX_POSES = 3, 500
ENCODER_COUNTS = 600  # `cdpr simulate`'s default encoder (150 ppr, 4x): the default length 1σ without a log
PLAN_CHECK_RATE = 100.0  # Hz at which the controller's plan of the waypoints is checked
SLOWDOWNS = (1.0, 1.5, 2.25, 3.4)  # segment-time factors tried until the controller's plan accepts the waypoints


@dataclass(frozen=True)
class PlanConfig:
    """What `cdpr calibrate --plan` was asked to do."""

    out: str  # the waypoint TOML
    robot: str | None = None
    fit: tuple[str, ...] = DEFAULT_FIT
    logs: tuple[str, ...] = ()
    poses: int = DEFAULT_POSES  # K, poses planned (with logs: poses to add)
    length_sigma: float | None = None  # m, 1σ of a cable length; None: the log's sensors, else a 600 counts/rev encoder
    samples: int = DEFAULT_SAMPLES  # with logs: the samples calibrate would choose
    read_options: ReadOptions = ReadOptions()
    strict: bool = False
    gap_factor: float = 5.0
    command: str = ""


@dataclass(frozen=True, eq=False)
class PlanRun:
    config: PlanConfig
    document: dict
    written: tuple[Path, ...]
    poses: np.ndarray  # (K, 3) the planned poses in the waypoint file's order (with logs: those to add)
    informative: bool  # with logs: the log identifies every combination the workspace can; without: True
    rpy: np.ndarray | None = None  # (K, 3) a rigid platform's roll, pitch, yaw at the poses, degrees (else None)


@dataclass(frozen=True, eq=False)
class _Poses:
    """Poses the plan weighs: waypoint positions ``p`` (N, 3) and, for a rigid platform, their orientations
    (:class:`cdpr_cli.core.calibration.plan.RigidCandidates`, else None)."""

    p: np.ndarray
    rigid: plan.RigidCandidates | None = None

    def take(self, idx) -> _Poses:  # noqa: ANN001 - indices
        return _Poses(self.p[idx], None if self.rigid is None else self.rigid.take(idx))

    def problem(self, geometry: cal.Geometry) -> cal.Problem:
        """The identification problem at these poses on ``geometry`` (the angles they give, eq 3 inverted)."""
        if self.rigid is None:
            return cal.Problem(phi=plan.angles_at(geometry, self.p), p0=self.p)
        return plan.rigid_problem(geometry, self.rigid)

    def rounded(self) -> _Poses:
        """As written in the waypoint file: positions to 0.1 mm, angles to 0.01°."""
        p = np.round(self.p, 4)
        if self.rigid is None:
            return _Poses(p)
        rpy = np.radians(np.round(np.degrees(self.rigid.rpy), 2))
        return _Poses(p, plan.RigidCandidates(p, rpy, rigid_sim.rpy_matrix(rpy)))


def _stack(a: cal.Problem | None, b: cal.Problem) -> cal.Problem:
    """Two problems' samples in one (their information then shares one set of units)."""
    if a is None:
        return b
    rot0 = None if a.rot0 is None else np.concatenate([a.rot0, b.rot0])
    return cal.Problem(phi=np.vstack([a.phi, b.phi]), p0=np.vstack([a.p0, b.p0]), rot0=rot0)


def _candidates(robot: Robot, rigid: RigidRobot | None) -> _Poses:
    if rigid is None:
        return _Poses(plan.candidate_poses(robot))
    c = plan.candidate_rigid_poses(rigid)
    return _Poses(c.position, c)


def default_length_sigma(robot: Robot) -> float:
    """1σ of a cable length from a 600 counts/rev encoder's quantisation on the largest winch: r 2π/600/√12."""
    return float(np.max(robot.winch_radius) * 2.0 * np.pi / ENCODER_COUNTS / np.sqrt(12.0))


def combinations(layout: cal.Layout, ident: cal.Identifiability) -> list[dict]:
    """Every eigen-combination of ``ident``: its 1σ (units), identified or not, named by its largest weights."""
    names, M = cal.physical_map(layout)
    return [{"sigma_units": float(1.0 / s) if s > 0 else None, "identified": bool(ok),
             "description": cal.describe_combination(names, M, ident.vectors[:, j])}
            for j, (s, ok) in enumerate(zip(ident.singular_values, ident.identified, strict=True))]


def _check(cfg: PlanConfig) -> None:
    if not MIN_POSES <= cfg.poses <= MAX_POSES:
        raise ConfigError(f"must be {MIN_POSES} to {MAX_POSES}, got {cfg.poses}", where="--poses")
    if cfg.logs and not MIN_SAMPLES <= cfg.samples <= MAX_SAMPLES:
        raise ConfigError(f"must be {MIN_SAMPLES} to {MAX_SAMPLES}, got {cfg.samples}", where="--samples")
    if cfg.length_sigma is not None and not (np.isfinite(cfg.length_sigma) and 0 < cfg.length_sigma <= 0.1):
        raise ConfigError(f"must be a 1σ above 0 and at most 100 mm, got {cfg.length_sigma * 1e3:g} mm",
                          where="--length-sigma")


def run(cfg: PlanConfig, progress: Progress | None = None) -> PlanRun:
    """Plan (or judge the logs), write the waypoints and the document (see the module docstring)."""
    progress = progress or NoProgress()
    _check(cfg)
    out = Path(cfg.out)
    if out.suffix.lower() != ".toml":  # simulate reads a .csv waypoint file as CSV
        raise ConfigError(f"the plan is a TOML waypoint file; {out.name!r} does not end in .toml", where="-o")
    metrics_path = side_paths(out)[0]
    for p in (out, metrics_path):
        check_output(p, [*cfg.logs, cfg.robot], kind="file", option="-o")
    loaded = load_any_robot(cfg.robot)
    rigid = loaded if isinstance(loaded, RigidRobot) else None
    robot = loaded.cables if rigid is not None else loaded
    dof = 3 if rigid is None else rigid.dof
    if robot.n <= dof:
        what = "the 3 coordinates of the position" if rigid is None else f"the {dof} of the {rigid.kind} pose"
        raise ConfigError(f"self-calibration needs more measured cables than {what}; robot {robot.name!r} has "
                          f"{robot.n}: no poses make its geometry identifiable from its angles alone", where="--plan",
                          hint="calibrate against a tracker (--reference)")
    _check_platform(CalibrateConfig(logs=cfg.logs, out=cfg.out, fit=cfg.fit), rigid, robot.name)
    if "pulley_radius" in cfg.fit:  # the plan's cable lengths are the straight exit-point model's
        raise ConfigError("pulley_radius: the plan does not model pulleys", where="--fit",
                          hint="plan without pulley_radius; cdpr calibrate fits it from the planned log")
    groups, gauge, notes = cal.resolve_fit(cfg.fit, "none", robot.n, "point" if rigid is None else rigid.kind)
    geo = _geometry(robot, rigid)
    cands = _candidates(robot, rigid)
    if cands.p.shape[0] < cfg.poses:
        raise ConfigError(f"the workspace about home holds {cands.p.shape[0]} candidate poses with taut cables, "
                          f"fewer than the {cfg.poses} asked for", where="--poses")
    progress.note(f"{cands.p.shape[0]} candidate poses in the workspace about home")
    # the log's samples (if any) and the candidates in one problem: their information shares one set of units
    data = log_problem = None
    if cfg.logs:
        _, data = _read(CalibrateConfig(logs=cfg.logs, out=cfg.out, robot=cfg.robot, read_options=cfg.read_options,
                                     strict=cfg.strict, gap_factor=cfg.gap_factor), robot)
        chosen = choose_samples(data.t, data.lengths, data.part, cfg.samples)
        if rigid is None:
            log_p = K.forward_kinematics(robot, data.lengths[chosen]).p
            log_p[~np.isfinite(log_p).all(axis=1)] = robot.home
            log_problem = cal.Problem(phi=data.phi[chosen], p0=log_p)
        else:
            p0, rot0 = _rigid_poses(rigid, data.lengths, chosen)
            log_problem = cal.Problem(phi=data.phi[chosen], p0=p0, rot0=rot0)
    sigma = (cfg.length_sigma if cfg.length_sigma is not None else
             data.sigma_length if data is not None else default_length_sigma(robot))
    fit = cal.Fit(groups, gauge, notes, _priors(robot), sigma)
    n_log = 0 if log_problem is None else log_problem.K
    layout = cal.Layout(geo, _stack(log_problem, cands.problem(geo)), fit)
    Z = plan.pose_rows(layout, layout.x0(), sigma, fit.sigma_ref)
    Z_log, Z_c = Z[:n_log], Z[n_log:]
    prior = cal._prior_information(layout)
    tgt = plan.target(Z_c, cfg.poses)
    per_pose = robot.n - dof  # each pose's rows have rank n − dof once its own coordinates are eliminated
    if data is None and cfg.poses * per_pose < tgt.basis.shape[1]:
        warn(f"{cfg.poses} poses give at most {cfg.poses * per_pose} of the {tgt.basis.shape[1]} combinations "
             f"poses in the workspace can identify ({per_pose} per pose: {robot.n} cables less the {dof} coordinates "
             f"of the pose); plan at least {-(-tgt.basis.shape[1] // per_pose)} (--poses)")
    doc: dict = {"format": "cdpr.calibration-plan/1", "cdpr_version": __version__, "robot": robot.name,
                 "robot_file": None if cfg.robot is None else str(cfg.robot), "fit": list(groups),
                 "fit_requested": list(cfg.fit), "gauge": list(gauge), "notes": list(notes),
                 "platform": "point" if rigid is None else rigid.kind,
                 "unit_m": cal.UNIT_M, "identified_sigma_units": cal.IDENTIFIED_SIGMA, "sigma_length": sigma,
                 "candidates": int(cands.p.shape[0]),
                 "design": "greedy D-optimal: max log det of the prior-regularised reduced information on the "
                           "combinations poses in the workspace can identify",
                 "n_parameters": int(Z.shape[2]), "n_identifiable": int(tgt.basis.shape[1])}
    base = None
    informative = True
    if data is not None:
        log_layout = cal.Layout(geo, log_problem, fit)
        where = ", ".join(data.sources)
        _check_informative(log_layout.problem, geo, fit, where)  # a robot at rest: refused as calibrate does
        base = np.einsum("kmp,kmq->pq", Z_log, Z_log)
        log_worst = plan.worst_sigma(base, prior, tgt.basis)
        informative = log_worst <= cal.IDENTIFIED_SIGMA
        idf = cal.identifiability(log_layout, log_layout.x0(), sigma, fit.sigma_ref)
        doc["log"] = {"logs": list(data.sources), "samples": int(n_log), "informative": informative,
                      "worst_sigma_units": log_worst, "n_identified": idf.n_identified,
                      "combinations": combinations(log_layout, idf)}
        progress.note(f"{where}: identifies {idf.n_identified} of {idf.singular_values.size} combinations "
                      f"(worst 1σ of those the workspace can identify: {log_worst * cal.UNIT_M * 1e3:.3g} mm)")
    poses, rpy = np.zeros((0, 3)), None
    written: list[Path] = []
    if not informative or data is None:
        picked = plan.greedy_d_optimal(Z_c, cfg.poses, prior, tgt.basis, base)
        if rigid is None:
            order = plan.tour(robot.home, cands.p[picked])
        else:  # a turn counts as the platform's size per radian of path
            order = plan.tour(np.concatenate([robot.home, np.zeros(3)]),
                              cands.rigid.take(picked).path_points(rk.size(rigid)))
        picked = [picked[i] for i in order]
        chosen = cands.take(picked).rounded()
        poses = chosen.p
        rpy = None if rigid is None else np.degrees(chosen.rigid.rpy)
        F = np.einsum("kmp,kmq->pq", Z_c[picked], Z_c[picked]) + (0.0 if base is None else base)
        via = np.zeros(len(poses), dtype=bool)
        if rigid is None:
            durations, slow = _feasible_durations(robot, poses)
        else:
            way, via, durations, slow = _feasible_rigid_durations(rigid, chosen.rigid)
            poses, rpy = way.position, np.round(np.degrees(way.rpy), 6)
        # with a log: its samples and the poses to add
        plan_layout = cal.Layout(geo, _stack(log_problem, chosen.problem(geo)), fit)
        idf = cal.identifiability(plan_layout, plan_layout.x0(), sigma, fit.sigma_ref)
        doc["plan"] = {"poses": int(np.count_nonzero(~via)), "worst_sigma_units": plan.worst_sigma(F, prior, tgt.basis),
                       "n_identified": idf.n_identified, "combinations": combinations(plan_layout, idf),
                       "duration_s": float(durations.sum() + 2 * trajectories.DEFAULT_REST), "slowdown": slow,
                       "waypoints": [{"p": [float(v) for v in p], "duration": float(d)}
                                     | ({} if rpy is None else {"rpy": [float(v) for v in rpy[k]]})
                                     | ({"via": True} if via[k] else {})
                                     for k, (p, d) in enumerate(zip(poses, durations, strict=True))]}
        text = _toml(cfg, robot, doc, poses, durations, rpy, via)
        validate(loads_toml(text), "waypoints", path=out, index_base=1)  # what we write is a waypoint file
        with atomic_file(out, "w") as fh:
            fh.write(text)
        written.append(out)
    with atomic_file(metrics_path, "w") as fh:
        fh.write(json.dumps(doc, indent=2) + "\n")
    written.append(metrics_path)
    result = PlanRun(cfg, doc, tuple(written), poses, informative, rpy)
    if not informative:
        lg = doc["log"]
        raise InputError(f"not informative enough for {', '.join(groups)}: of the {tgt.basis.shape[1]} combinations "
                         f"poses in the workspace can identify, the log leaves some at 1σ up to "
                         f"{lg['worst_sigma_units'] * cal.UNIT_M * 1e3:.3g} mm (above "
                         f"{cal.IDENTIFIED_SIGMA * cal.UNIT_M * 1e3:g} mm); {len(poses)} poses to add written to "
                         f"{out}", path=", ".join(lg["logs"]),
                         hint=f"record them (cdpr simulate --trajectory waypoints --waypoints {out} on a simulator) "
                              "and calibrate both logs together")
    return result


def _feasible_durations(robot: Robot, poses: np.ndarray) -> tuple[np.ndarray, float]:
    """Segment times the nominal robot's controller plan accepts (the simulator's check), slowed as needed."""
    err = ConfigError("no segment time tried")
    for slow in SLOWDOWNS:
        dur = np.round(plan.segment_durations(robot.home, poses, slow), 3)
        traj = trajectories.waypoints(robot.home, poses, dur)
        t = np.arange(0.0, traj.duration, 1.0 / PLAN_CHECK_RATE)
        try:
            feedforward(robot, t, *traj.evaluate(t), t_min=plan.MIN_TENSION, coulomb=False, name="planned")
        except ConfigError as exc:
            err = exc
            continue
        return dur, slow
    raise ConfigError(f"{err.what}, even with the segment times × {SLOWDOWNS[-1]:g}", where=err.where,
                      hint="plan fewer poses (--poses), or use a robot file whose home lies well inside the frame")


def _feasible_rigid_durations(robot: RigidRobot, poses: plan.RigidCandidates
                              ) -> tuple[plan.RigidCandidates, np.ndarray, np.ndarray, float]:
    """A rigid platform's waypoints from home (level) through ``poses``, with segment times the rigid simulator's
    plan (tensions, singular poses) of the pose-waypoint trajectory accepts, as `cdpr simulate` builds it from the
    written file. Segment by segment (each is rest to rest, its path set by its two stops): slowed as needed, and
    one the tilts' interpolation takes out of the wrench-feasible workspace at every speed tried is split by a level
    via pose at its midpoint (a waypoint of its own). Returns the waypoints, whether each is a via pose, their
    segment times and the largest slow-down used."""
    home = np.array(robot.cables.home, float)
    way, via = poses, np.zeros(len(poses.position), dtype=bool)
    dur = np.zeros(len(via))
    slowest, k = 1.0, 0
    while k < len(via):
        R = np.concatenate([np.eye(3)[None], way.rotation])
        turns = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).magnitude()
        base = plan.segment_durations(home, way.position, 1.0, turns)
        for slow in SLOWDOWNS:
            dur[k] = round(float(base[k]) * slow, 3)
            traj = rigid_sim.pose_waypoints(home, way.position, way.rpy, np.where(dur > 0, dur, base))
            start = trajectories.DEFAULT_REST + float(dur[:k].sum())
            try:
                rigid_sim.plan(robot, traj, np.arange(start, start + dur[k], 1.0 / PLAN_CHECK_RATE),
                               t_min=plan.MIN_TENSION, coulomb=False)
            except ConfigError as exc:
                err = exc
                continue
            slowest = max(slowest, slow)
            k += 1
            break
        else:
            if via[k] or (k > 0 and via[k - 1]):  # a segment from or to a via pose: no second via
                raise ConfigError(f"{err.what}, even through a level pose halfway and with the segment times × "
                                  f"{SLOWDOWNS[-1]:g}", where=err.where,
                                  hint="plan fewer poses (--poses), or use a robot file whose home lies well inside "
                                       "the frame")
            prev = home if k == 0 else way.position[k - 1]
            mid = (0.5 * (prev + way.position[k]), np.zeros(3), np.eye(3))
            way = plan.RigidCandidates(*(np.insert(a, k, b, axis=0) for a, b in
                                         zip((way.position, way.rpy, way.rotation), mid, strict=True)))
            via, dur = np.insert(via, k, True), np.insert(dur, k, 0.0)
    return way, via, dur, slowest


def _toml(cfg: PlanConfig, robot: Robot, doc: dict, poses: np.ndarray, durations: np.ndarray,
          rpy: np.ndarray | None = None, via: np.ndarray | None = None) -> str:
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    mm = cal.UNIT_M * 1e3
    pl = doc["plan"]
    lines = [f"# Planned by cdpr {__version__} on {when}:", f"#   {cfg.command or 'cdpr calibrate --plan'}",
             f"# {len(poses) if via is None else int(np.count_nonzero(~via))} poses"
             + ("" if via is None or not via.any() else f" and {int(np.count_nonzero(via))} level via poses")
             + ("" if rpy is None else " (position and roll, pitch, yaw)")
             + f" for calibrating {', '.join(doc['fit'])} of robot {robot.name!r} "
             f"({doc['design']}), from {doc['candidates']} candidates",
             f"# expected with a length 1σ of {doc['sigma_length'] * 1e6:.3g} µm"
             + (" and the log's samples" if "log" in doc else "")
             + f": {pl['n_identified']} of {doc['n_parameters']} combinations identified, worst 1σ "
               f"{pl['worst_sigma_units'] * mm:.3g} mm:"]
    for c in pl["combinations"]:
        s = c["sigma_units"]
        lines.append(f"#   {'identified    ' if c['identified'] else 'NOT identified'} 1σ "
                     f"{s * mm if s is not None else float('inf'):10.4g} mm  {c['description']}")
    lines.append("# Run it: cdpr simulate --trajectory waypoints --waypoints THIS_FILE (format: "
                 "schemas/waypoints.schema.json)")
    lines = ["\\n".join(line.splitlines()) or line for line in lines]
    body = [f"rest = {trajectories.DEFAULT_REST}", "start = [" + ", ".join(f"{v:.6g}" for v in robot.home) + "]"]
    if rpy is not None:
        body.append("start_rpy = [0.0, 0.0, 0.0]  # level, as the robot file's home")
    for k, (p, d) in enumerate(zip(poses, durations, strict=True)):
        body += ["", "[[waypoint]]" + ("  # via: a level pose halfway, where the tilted path would slacken a cable"
                                       if via is not None and via[k] else ""),
                 "p = [" + ", ".join(f"{v:.4f}" for v in p) + "]"]
        if rpy is not None:
            body.append("rpy = [" + ", ".join(f"{v:.2f}" for v in rpy[k]) + "]  # roll, pitch, yaw (deg)")
        body.append(f"duration = {d:.3f}")
    return "\n".join(lines) + "\n\n" + "\n".join(body) + "\n"

