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

Written atomically beside each other: the waypoint TOML (a header with how it was made and the expected 1σ of
every combination) and ``<stem>.metrics.json`` (the plan's document).
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_file, check_output
from cdpr_cli.config import load_robot, loads_toml
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.calibration import plan as plan
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation import trajectories
from cdpr_cli.core.simulation.control import feedforward
from cdpr_cli.errors import ConfigError, InputError
from cdpr_cli.ingest import ReadOptions
from cdpr_cli.jobs.calibrate import (
    DEFAULT_FIT,
    DEFAULT_SAMPLES,
    MAX_SAMPLES,
    MIN_SAMPLES,
    CalibrateConfig,
    _check_informative,
    _geometry,
    _priors,
    _read,
    choose_samples,
    side_paths,
)
from cdpr_cli.progress import NoProgress, Progress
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
    robot = load_robot(cfg.robot)
    if robot.n <= 3:
        raise ConfigError(f"self-calibration needs more measured cables than the 3 coordinates of the position; "
                          f"robot {robot.name!r} has {robot.n}: no poses make its geometry identifiable from its "
                          "angles alone", where="--plan", hint="calibrate against a tracker (--reference)")
    groups, gauge, notes = cal.resolve_fit(cfg.fit, "none", robot.n)
    geo = _geometry(robot)
    cands = plan.candidate_poses(robot)
    if cands.shape[0] < cfg.poses:
        raise ConfigError(f"the workspace about home holds {cands.shape[0]} candidate poses with taut cables, "
                          f"fewer than the {cfg.poses} asked for", where="--poses")
    progress.note(f"{cands.shape[0]} candidate poses in the workspace about home")
    # the log's samples (if any) and the candidates in one problem: their information shares one set of units
    data = log_p = log_phi = None
    if cfg.logs:
        _, data = _read(CalibrateConfig(logs=cfg.logs, out=cfg.out, robot=cfg.robot, read_options=cfg.read_options,
                                     strict=cfg.strict, gap_factor=cfg.gap_factor), robot)
        chosen = choose_samples(data.t, data.lengths, data.part, cfg.samples)
        log_phi = data.phi[chosen]
        log_p = K.forward_kinematics(robot, data.lengths[chosen]).p
        log_p[~np.isfinite(log_p).all(axis=1)] = robot.home
    sigma = (cfg.length_sigma if cfg.length_sigma is not None else
             data.sigma_length if data is not None else default_length_sigma(robot))
    fit = cal.Fit(groups, gauge, notes, _priors(robot), sigma)
    n_log = 0 if log_p is None else log_p.shape[0]
    phi_all = plan.angles_at(geo, cands) if log_phi is None else np.vstack([log_phi, plan.angles_at(geo, cands)])
    p_all = cands if log_p is None else np.vstack([log_p, cands])
    layout = cal.Layout(geo, cal.Problem(phi=phi_all, p0=p_all), fit)
    Z = plan.pose_rows(layout, layout.x0(), sigma, fit.sigma_ref)
    Z_log, Z_c = Z[:n_log], Z[n_log:]
    prior = cal._prior_information(layout)
    tgt = plan.target(Z_c, cfg.poses)
    doc: dict = {"format": "cdpr.calibration-plan/1", "cdpr_version": __version__, "robot": robot.name,
                 "robot_file": None if cfg.robot is None else str(cfg.robot), "fit": list(groups),
                 "fit_requested": list(cfg.fit), "gauge": list(gauge), "notes": list(notes),
                 "unit_m": cal.UNIT_M, "identified_sigma_units": cal.IDENTIFIED_SIGMA, "sigma_length": sigma,
                 "candidates": int(cands.shape[0]),
                 "design": "greedy D-optimal: max log det of the prior-regularised reduced information on the "
                           "combinations poses in the workspace can identify",
                 "n_parameters": int(Z.shape[2]), "n_identifiable": int(tgt.basis.shape[1])}
    base = None
    informative = True
    if data is not None:
        log_layout = cal.Layout(geo, cal.Problem(phi=log_phi, p0=log_p), fit)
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
    poses = np.zeros((0, 3))
    written: list[Path] = []
    if not informative or data is None:
        picked = plan.greedy_d_optimal(Z_c, cfg.poses, prior, tgt.basis, base)
        order = plan.tour(robot.home, cands[picked])
        picked = [picked[i] for i in order]
        poses = np.round(cands[picked], 4)
        F = np.einsum("kmp,kmq->pq", Z_c[picked], Z_c[picked]) + (0.0 if base is None else base)
        durations, slow = _feasible_durations(robot, poses)
        phi_plan, p_plan = plan.angles_at(geo, poses), poses  # with a log: its samples and the poses to add
        if base is not None:
            phi_plan, p_plan = np.vstack([log_phi, phi_plan]), np.vstack([log_p, p_plan])
        plan_layout = cal.Layout(geo, cal.Problem(phi=phi_plan, p0=p_plan), fit)
        idf = cal.identifiability(plan_layout, plan_layout.x0(), sigma, fit.sigma_ref)
        doc["plan"] = {"poses": int(len(poses)), "worst_sigma_units": plan.worst_sigma(F, prior, tgt.basis),
                       "n_identified": idf.n_identified, "combinations": combinations(plan_layout, idf),
                       "duration_s": float(durations.sum() + 2 * trajectories.DEFAULT_REST), "slowdown": slow,
                       "waypoints": [{"p": [float(v) for v in p], "duration": float(d)}
                                     for p, d in zip(poses, durations, strict=True)]}
        text = _toml(cfg, robot, doc, poses, durations)
        validate(loads_toml(text), "waypoints", path=out, index_base=1)  # what we write is a waypoint file
        with atomic_file(out, "w") as fh:
            fh.write(text)
        written.append(out)
    with atomic_file(metrics_path, "w") as fh:
        fh.write(json.dumps(doc, indent=2) + "\n")
    written.append(metrics_path)
    result = PlanRun(cfg, doc, tuple(written), poses, informative)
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


def _toml(cfg: PlanConfig, robot: Robot, doc: dict, poses: np.ndarray, durations: np.ndarray) -> str:
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    mm = cal.UNIT_M * 1e3
    pl = doc["plan"]
    lines = [f"# Planned by cdpr {__version__} on {when}:", f"#   {cfg.command or 'cdpr calibrate --plan'}",
             f"# {len(poses)} poses for calibrating {', '.join(doc['fit'])} of robot {robot.name!r} "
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
    for p, d in zip(poses, durations, strict=True):
        body += ["", "[[waypoint]]", "p = [" + ", ".join(f"{v:.4f}" for v in p) + "]", f"duration = {d:.3f}"]
    return "\n".join(lines) + "\n\n" + "\n".join(body) + "\n"

