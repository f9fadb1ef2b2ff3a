"""`cdpr calibrate`: the geometry a robot really has, from its logs (and a tracker's reference).

``run(config) -> CalibrateRun``: read the nominal robot and the logs (the robot file's angle convention and
cable order, as fk-band), choose K informative samples spread over the logs (the logs' rests, where the robot
holds still, first, then farthest-point sampling of the measured cable lengths: the dwells and repeats of a motion
add nothing), put a tracker's reference on the log's
clock (``--t-offset``/``--sync auto``, as estimate), solve the identification problem
(:mod:`cdpr_cli.core.calibration.identify`) and write, each atomically and only once everything has been computed:

* the calibrated robot TOML (fitted values, a ``[calibration]`` of the remaining 1σ, a header of how it was made);
* ``<stem>.metrics.json`` beside it: every parameter nominal/fitted/σ/identified, the identified and unidentified
  combinations, the gauge, residuals per cable before and after;
* ``<stem>.png`` beside it: residuals per cable before and after.

A log that does not determine the geometry (the robot at rest) is refused with the Jacobian's rank and condition.
A rigid-platform robot file (``[platform]``) is calibrated likewise: each sample's pose (position and orientation,
first from the rigid FK, or the tracker's, whose orientations a rigid platform's reference must carry) is solved
for, and ``--fit attachment`` adds the attachment points.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_file, check_output
from cdpr_cli.config import loads_toml, robot_from_dict, robot_to_toml
from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.estimators.tuning import angle_resolution
from cdpr_cli.core.evaluation import reference as evaluation
from cdpr_cli.core.evaluation.rigid_pose import positions3
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.mechanics.rigid import RigidRobot, quat_to_matrix
from cdpr_cli.core.mechanics.robot import Calibration, Robot
from cdpr_cli.errors import ConfigError, InputError, warn
from cdpr_cli.ingest import ReadOptions, read_log
from cdpr_cli.ingest.timeline import check_cable_speeds, regularise
from cdpr_cli.jobs import calibrate_homing as homing
from cdpr_cli.jobs.fk_band import logged_angles
from cdpr_cli.jobs.reference_eval import ReferenceConfig, ReferenceEvaluation, Trajectory
from cdpr_cli.jobs.rigid_reference import RigidReference
from cdpr_cli.rigid_config import load_any_robot, rigid_robot_from_dict, rigid_robot_to_toml

DEFAULT_FIT = ("exit_points", "l0")
DEFAULT_SAMPLES = 200
MIN_SAMPLES = 10
MAX_SAMPLES = 2000  # the identifiability's dense steps grow as K²
MAX_CANDIDATES = 50_000  # samples farthest-point sampling looks at (evenly thinned beyond)
DISTINCT_M = 1e-3  # two samples whose cable lengths differ by less than this (RMS over cables) are one pose
PARKED_M = 1e-2  # m of cable: a log's opening rest is where no cable has moved this much since its start
REST_S = 0.1  # s: no cable moving DISTINCT_M over this long is a rest (a waypoint's stop, 5th-degree law: < 0.1 mm)


@dataclass(frozen=True)
class CalibrateConfig:
    """What `cdpr calibrate` was asked to do."""

    logs: tuple[str, ...]
    out: str
    robot: str | None = None
    fit: tuple[str, ...] = DEFAULT_FIT
    samples: int = DEFAULT_SAMPLES  # K, the poses solved for
    reference: ReferenceConfig | None = None
    plot: bool = True
    read_options: ReadOptions = ReadOptions()
    strict: bool = False
    gap_factor: float = 5.0
    command: str = ""  # the command line, for the output's header
    homing: tuple[float, float] | str | None = None  # the homing window (s from the log's start) or "auto"


@dataclass(frozen=True, eq=False)
class CalibrateRun:
    config: CalibrateConfig
    nominal: Robot | RigidRobot
    robot: Robot | RigidRobot  # the calibrated robot
    solution: cal.Solution
    before: cal.Solution
    document: dict
    written: tuple[Path, ...]


def side_paths(out: Path) -> tuple[Path, Path]:
    """The metrics JSON and the figure beside the calibrated TOML."""
    return out.with_suffix(".metrics.json"), out.with_suffix(".png")


def parse_fit(text: str) -> tuple[str, ...]:
    """``--fit exit_points,l0,...`` → the groups, each checked."""
    groups = tuple(g.strip() for g in text.split(",") if g.strip())
    for g in groups:
        if g not in cal.GROUPS:
            raise ConfigError(f"unknown parameter group {g!r}", where="--fit", hint=", ".join(cal.GROUPS))
    if not groups:
        raise ConfigError("no parameter group given", where="--fit", hint=", ".join(cal.GROUPS))
    if len(set(groups)) != len(groups):
        raise ConfigError("a group is listed twice", where="--fit")
    return groups


# --------------------------------------------------------------------------------------------- samples

def farthest_points(x: np.ndarray, k: int, max_candidates: int = MAX_CANDIDATES,
                    seed: np.ndarray | None = None) -> np.ndarray:
    """Indices of ``k`` rows of ``x`` (N, d) chosen greedily, each the farthest from those chosen so far
    (Gonzalez 1985), starting from the rows ``seed`` (indices, kept) or else from the row farthest from the mean:
    the spread of a motion, not its dwells. Over ``max_candidates`` rows, every ⌈N/max_candidates⌉-th row is a
    candidate (12 ms apart over 10 minutes)."""
    N = x.shape[0]
    stride = max(1, -(-N // max_candidates))
    cand = np.arange(0, N, stride)
    y = x[cand]
    seed = np.zeros(0, dtype=np.int64) if seed is None else np.asarray(seed, dtype=np.int64)
    if seed.size:
        d = np.full(cand.size, np.inf)
        for j in seed:
            np.minimum(d, np.einsum("ij,ij->i", y - x[j], y - x[j]), out=d)
        todo = min(k, cand.size + seed.size) - seed.size
    else:
        first = int(np.argmax(np.sum((y - y.mean(axis=0)) ** 2, axis=1)))
        d = np.sum((y - y[first]) ** 2, axis=1)
        seed, todo = cand[[first]], min(k, cand.size) - 1
    chosen = []
    for _ in range(max(todo, 0)):
        j = int(np.argmax(d))
        chosen.append(j)
        np.minimum(d, np.einsum("ij,ij->i", y - y[j], y - y[j]), out=d)
    return np.union1d(seed, cand[chosen])


def rest_samples(t: np.ndarray, lengths: np.ndarray, part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The middle sample of every rest of the logs (``t``, ``lengths`` (N, n), ``part`` which log): a stretch of at
    least :data:`REST_S` over which no cable length changes by :data:`DISTINCT_M` (from REST_S/2 before each of
    its samples to REST_S/2 after, within one log). Rests one pose apart (:data:`DISTINCT_M` RMS, e.g. home at
    the start and the end) count once, the first kept. Also whether each is its log's opening rest (no cable has
    moved :data:`PARKED_M` since the log began: the robot parked before the motion)."""
    still = np.zeros(t.size, dtype=bool)
    parked = np.zeros(t.size, dtype=bool)
    for k in np.unique(part):
        idx = np.flatnonzero(part == k)
        tk = t[idx]
        lo = idx[np.searchsorted(tk, tk - REST_S / 2)]
        hi = idx[np.minimum(np.searchsorted(tk, tk + REST_S / 2, side="right"), idx.size) - 1]
        full = (tk - tk[0] >= REST_S / 2) & (tk[-1] - tk >= REST_S / 2)  # the window lies inside the log
        still[idx] = full & (np.max(np.abs(lengths[hi] - lengths[lo]), axis=1) < DISTINCT_M)
        moved = np.max(np.abs(lengths[idx] - lengths[idx[0]]), axis=1) > PARKED_M
        parked[idx[:np.argmax(moved) if moved.any() else idx.size]] = True
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    kept: list[int] = []
    opening: list[bool] = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        m = (a + b - 1) // 2
        if all(np.sqrt(np.mean((lengths[m] - lengths[j]) ** 2)) >= DISTINCT_M for j in kept):
            kept.append(int(m))
            opening.append(bool(parked[m]))
    return np.array(kept, dtype=np.int64), np.array(opening, dtype=bool)


def choose_samples(t: np.ndarray, lengths: np.ndarray, part: np.ndarray, k: int) -> np.ndarray:
    """The K samples calibrate solves for: the logs' rests first (where the robot holds still: a planned log's
    waypoints, which farthest-point sampling alone can miss inside the others' hull), then farthest points in
    cable-length space from them. More rests than K: the K farthest apart of them, a log's opening rest (where the
    robot was parked before the motion, not a pose chosen for it) only if the others are fewer than K."""
    rests, opening = rest_samples(t, lengths, part)
    if rests.size > k:
        pool = rests[~opening] if np.count_nonzero(~opening) >= k else rests
        rests = pool[farthest_points(lengths[pool], k)]
    return farthest_points(lengths, k, seed=rests if rests.size else None)


@dataclass(frozen=True, eq=False)
class _Logs:
    phi: np.ndarray  # (N, n) logged angles of the candidate samples, robot order
    t: np.ndarray  # (N,) their times on their own log's clock
    part: np.ndarray  # (N,) which log
    lengths: np.ndarray  # (N, n) nominal cable lengths
    sigma_length: float  # first 1σ of a cable length (the sensors' quantisation and noise)
    sources: tuple[str, ...]


def _read(cfg: CalibrateConfig, robot: Robot) -> tuple[list, _Logs]:
    logs, phis, ts, parts, sig = [], [], [], [], []
    for k, path in enumerate(cfg.logs):
        log = read_log(path, options=replace(cfg.read_options, robot_joints=robot.motor_names))
        if log.n_samples == 0:
            raise InputError("log has no samples", path=log.source)
        log = regularise(log, strict=cfg.strict, gap_factor=cfg.gap_factor).log
        if log.robot_name and log.robot_name != robot.name:
            warn(f"{log.source}: log was recorded for robot {log.robot_name!r}, calibrating {robot.name!r}")
        phi = logged_angles(log, robot)
        dead = [i for i in range(robot.n) if not np.any(np.isfinite(phi[:, i]))]
        if dead:
            i = dead[0]
            raise InputError(f"motor {i + 1} ({robot.motor_names[i]}) has no finite angle; calibrate needs every "
                             "cable of the robot measured", path=log.source)
        check_cable_speeds(log, robot, (phi - robot.angle_offset) / robot.angle_sign)
        res = angle_resolution(phi, log.metadata, cfg.read_options.counts_per_rev)
        sig.append(float(np.max(robot.winch_radius * np.sqrt(res.step**2 / 12.0 + res.noise**2))))
        ok = np.isfinite(phi).all(axis=1)
        logs.append(log)
        phis.append(phi[ok])
        ts.append(log.t[ok])
        parts.append(np.full(int(ok.sum()), k))
    phi = np.concatenate(phis)
    lengths = robot.cable_lengths((phi - robot.angle_offset) / robot.angle_sign)
    sigma = max(sig) if sig and max(sig) > 0 else 1e-5
    return logs, _Logs(phi, np.concatenate(ts), np.concatenate(parts), lengths, sigma,
                       tuple(log.source for log in logs))


def _reference_samples(cfg: CalibrateConfig, robot: Robot, log, data: _Logs,  # noqa: ANN001 - a Log
                       rigid: RigidRobot | None = None):
    """The tracker's samples on the log's clock with the log's angles interpolated at them, the first
    transform robot ← tracker (with --align: Umeyama of the nominal robot's FK onto the reference; else none)
    and, for a rigid platform (whose reference must carry orientations, as estimate's), the tracker's rotations
    (K, 3, 3) of the platform frame (else None); samples without a usable orientation are dropped."""
    # without --align the reference must be in the robot's frame: estimate's own check refuses one that is not
    if rigid is None:
        ev = ReferenceEvaluation(cfg.reference, log.t0_ns, log.t, 15.0)
        fk = K.forward_kinematics(robot, data.lengths)
        p = np.where(fk.flagged[:, None], np.nan, fk.p)
    else:
        ev = RigidReference(cfg.reference, log, 15.0).ev
        pose = rk.solve(rigid, data.lengths)
        p = positions3(pose.position)  # flagged too: the nominal geometry's residuals, not a failed FK
    traj = Trajectory()
    ok = np.isfinite(p).all(axis=1)
    traj.add(data.t[ok], p[ok], K.fk_velocity(data.t[ok], p[ok]))
    block = ev.result(traj)  # the clock offset (given or --sync auto) and the alignment, as estimate measures
    offset = float(block["t_offset"])
    assoc = evaluation.associate(data.t, ev.ref.t + ev.base - offset, cfg.reference.t_max_diff)
    phi = assoc.interpolate(data.phi)
    ref = ev.ref.p[assoc.ref_index]
    al = block["alignment"]  # reference ≈ R x + t: its inverse is robot ← tracker
    R = np.eye(3) if al is None else np.array(al["rotation"]).T
    t0 = np.zeros(3) if al is None else -R @ np.array(al["translation"])
    info = {"file": ev.ref.source, "kind": ev.ref.kind, "n_samples": ev.ref.n_samples,
            "n_matched": assoc.n_matched, "t_offset": offset, "sync": block["sync"]}
    if rigid is None:
        return phi, ref, None, R, t0, info
    q = ev.ref.q[assoc.ref_index]
    norm = np.linalg.norm(np.where(np.isfinite(q), q, 0.0), axis=1)
    ok = np.isfinite(q).all(axis=1) & (norm > 0)
    info["n_no_orientation"] = int(np.count_nonzero(~ok))
    if np.count_nonzero(ok) < MIN_SAMPLES:
        raise InputError(f"{np.count_nonzero(ok)} of the {ok.size} reference samples on the log have an orientation, "
                         f"fewer than {MIN_SAMPLES}", path=ev.ref.source, where="--reference")
    return phi[ok], ref[ok], quat_to_matrix(q[ok] / norm[ok, None]), R, t0, info


def _check_informative(problem: cal.Problem, geometry: cal.Geometry, fit: cal.Fit, where: str) -> None:
    """Refuse samples that are one pose (a robot at rest): nothing to identify from. The reason names the
    spread of the cable lengths and the identification Jacobian's rank and condition at the nominal geometry."""
    x = geometry.lengths(problem.phi)
    spread = float(np.sqrt(np.max(np.sum((x - x.mean(axis=0)) ** 2, axis=1) / x.shape[1])))
    if spread >= DISTINCT_M:
        return
    lay = cal.Layout(geometry, problem, fit)
    idf = cal.identifiability(lay, lay.x0(), fit.sigma_length, fit.sigma_ref)
    P = idf.singular_values.size
    s = idf.singular_values
    cond = float(s[0] / s[-1]) if P and s[-1] > 0 else float("inf")
    raise InputError(f"the robot barely moves: over the chosen samples the cable lengths stay within "
                     f"{spread * 1e3:.3g} mm of their mean (one pose); the identification Jacobian has rank "
                     f"{idf.rank} of {P} (condition {cond:.3g}), {idf.n_identified} of the {P} parameter "
                     f"combinations to {cal.IDENTIFIED_SIGMA * cal.UNIT_M * 1e3:g} mm", path=where,
                     hint="record a motion over the workspace (e.g. sample_logs/calibration_waypoints.toml)")


# --------------------------------------------------------------------------------------------- the run

def _geometry(robot: Robot, rigid: RigidRobot | None = None) -> cal.Geometry:
    """The identification's parameters of ``robot`` (the cables of ``rigid``, whose attachments they add)."""
    pul = robot.pulleys
    if rigid is not None:
        return cal.Geometry(rigid.exits, robot.l0, robot.winch_radius, robot.angle_offset, robot.angle_sign,
                            attachments=rigid.platform.attachments)
    return cal.Geometry(robot.exit_points, robot.l0, robot.winch_radius, robot.angle_offset, robot.angle_sign,
                        None if pul is None else pul.radius, None if pul is None else pul.axis)


def _check_platform(cfg: CalibrateConfig, rigid: RigidRobot | None, name: str) -> None:
    """What calibrate does not do on a platform kind, refused in one line."""
    if rigid is None:
        if "attachment" in cfg.fit:
            raise ConfigError(f"attachment: robot {name!r} is a point mass (no [platform]): it has no attachment "
                              "points", where="--fit", hint="drop attachment, or give a rigid-platform robot file")
        return
    kind = f"a {rigid.kind} rigid platform"
    if cfg.homing is not None:
        raise ConfigError(f"initial-pose self-calibration is not modelled for {kind} yet", where="--homing")
    if "pulley_radius" in cfg.fit:
        raise ConfigError(f"pulley_radius: pulleys are not modelled on {kind} yet (its robot file has fixed exit "
                          "points)", where="--fit", hint="drop pulley_radius")


def _rigid_poses(rigid: RigidRobot, lengths: np.ndarray, chosen: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """First poses of the chosen samples for :class:`cal.Problem`: the rigid FK of every candidate (warm started
    along the logs, so each stays on its assembly branch), home where it fails; planar (x, y, φ); spatial the
    position and a zero rotation vector about the FK's rotation (returned as ``rot0``)."""
    fk = rk.solve(rigid, lengths)
    p, rot = fk.position[chosen].copy(), fk.rotation[chosen].copy()
    bad = ~(np.isfinite(p).all(axis=1) & np.isfinite(rot).all(axis=1))
    p[bad], rot[bad] = rk.home_pose(rigid)
    if rigid.kind == "planar":
        return np.column_stack([p, rot]), None
    return np.column_stack([p, np.zeros((p.shape[0], 3))]), quat_to_matrix(rot)


def _priors(robot: Robot) -> dict:
    prior = dict(cal.PRIOR_DEFAULT)
    c = robot.calibration
    if c is not None:
        if c.exit_point > 0:
            prior["exit_points"] = c.exit_point
        if c.l0 > 0:
            prior["l0"] = c.l0
    prior["winch_radius"] = float(cal.PRIOR_DEFAULT["winch_radius"] * np.max(robot.winch_radius))
    return prior


def run(cfg: CalibrateConfig) -> CalibrateRun:
    """Read, choose samples, solve, write (see the module docstring)."""
    if not cfg.logs:
        raise ConfigError("no log given", where="LOG")
    if not MIN_SAMPLES <= cfg.samples <= MAX_SAMPLES:
        raise ConfigError(f"must be {MIN_SAMPLES} to {MAX_SAMPLES}, got {cfg.samples}", where="--samples")
    out = Path(cfg.out)
    metrics_path, png_path = side_paths(out)
    inputs = [*cfg.logs, cfg.robot, None if cfg.reference is None else cfg.reference.path]
    for p in (out, metrics_path, *((png_path,) if cfg.plot else ())):
        check_output(p, inputs, kind="file", option="-o")
    if cfg.reference is not None and cfg.reference.correct_scale:
        raise ConfigError("calibrate fits the tracker's rotation and translation, not a scale", where="--correct-scale",
                          hint="a tracker measures in metres; drop --correct-scale")
    if cfg.reference is not None and len(cfg.logs) != 1:
        raise ConfigError(f"{len(cfg.logs)} logs with one --reference", where="--reference",
                          hint="calibrate against a tracker one log at a time (the reference is on its clock)")
    loaded = load_any_robot(cfg.robot)
    rigid = loaded if isinstance(loaded, RigidRobot) else None
    robot = loaded.cables if rigid is not None else loaded  # the cables, winches and motors
    _check_platform(cfg, rigid, robot.name)
    _check_pulley_fit(cfg, robot)
    frame = "none" if cfg.reference is None else ("fit" if cfg.reference.align else "robot")
    groups, gauge, notes = cal.resolve_fit(cfg.fit, frame, robot.n, "point" if rigid is None else rigid.kind)
    if cfg.homing is not None:
        homing.check(robot, groups, len(cfg.logs), cfg.reference)
    logs, data = _read(cfg, robot)
    home_at = None
    if cfg.homing is not None:  # initial-pose self-calibration: the window's samples, its first always solved for
        idx = homing.window(data.t, data.lengths, cfg.homing, data.sources[0])
        data = replace(data, phi=data.phi[idx], t=data.t[idx], part=data.part[idx], lengths=data.lengths[idx])
    dof = 3 if rigid is None else rigid.dof
    if frame == "none" and robot.n <= dof:
        what = "the 3 coordinates of the position" if rigid is None else f"the {dof} of the {rigid.kind} pose"
        raise ConfigError(f"self-calibration needs more measured cables than {what}; robot {robot.name!r} has "
                          f"{robot.n}", where="--fit",
                          hint="give a tracker's measurement of the same motion with --reference" if rigid is None
                          else "add cables: each sample's redundant lengths are what calibrates")
    fit = cal.Fit(groups, gauge, notes, _priors(robot) | (homing.priors(robot) if cfg.homing else {}),
                  data.sigma_length)
    if cfg.reference is None:
        # the homing window: its opening pose is solved for anyway, the rest spread by farthest points
        chosen = (choose_samples(data.t, data.lengths, data.part, cfg.samples) if cfg.homing is None else
                  farthest_points(data.lengths, cfg.samples))
        if cfg.homing is not None:
            chosen = np.union1d(chosen, [0])
            home_at = 0
        phi = data.phi[chosen]
        rot0 = None
        if rigid is None:
            p0 = K.forward_kinematics(robot, data.lengths[chosen]).p
            bad = ~np.isfinite(p0).all(axis=1)
            p0[bad] = robot.home
        else:
            p0, rot0 = _rigid_poses(rigid, data.lengths, chosen)
        problem = cal.Problem(phi=phi, p0=p0, rot0=rot0)
        ref_info = None
        _check_informative(problem, _geometry(robot, rigid), fit, ", ".join(data.sources))
    else:
        phi_r, ref, ref_rot, R0, t0, ref_info = _reference_samples(cfg, robot, logs[0], data, rigid)
        lengths = robot.cable_lengths((phi_r - robot.angle_offset) / robot.angle_sign)
        chosen = farthest_points(lengths, cfg.samples)
        p0, rot0 = ref[chosen] @ R0.T + t0, None
        if rigid is not None:  # the tracker's poses in the robot's frame, first guesses of the platform's
            rot = R0 @ ref_rot[chosen]
            p0 = (np.column_stack([p0[:, :2], np.arctan2(rot[:, 1, 0], rot[:, 0, 0])]) if rigid.kind == "planar"
                  else np.column_stack([p0, np.zeros((p0.shape[0], 3))]))
            rot0 = None if rigid.kind == "planar" else rot
        problem = cal.Problem(phi=phi_r[chosen], p0=p0, rot0=rot0, ref=ref[chosen],
                              ref_rot=None if ref_rot is None else ref_rot[chosen], frame=frame, R0=R0, t0=t0)
        _check_informative(problem, _geometry(robot, rigid), fit, ", ".join(data.sources))
    start = _geometry(robot, rigid)
    if cfg.homing is not None:  # the offsets may be metres of cable off: a first guess of where the robot started
        start, p0 = homing.initial_guess(robot, start, problem.phi, groups)
        problem = replace(problem, p0=p0)
    sol = cal.solve(start, problem, fit)
    # the nominal geometry's residuals, its poses (and frame) fitted with the calibration's σ
    before = cal.solve(_geometry(robot, rigid), problem,
                       cal.Fit((), (), (), fit.prior, sol.sigma_length, sol.sigma_ref,
                               sol.sigma_rot or fit.sigma_rot), rounds=0)
    _check_rank(sol, ", ".join(data.sources))
    _check_pulley_radii(sol.geometry, ", ".join(data.sources))
    n_un = sol.ident.singular_values.size - sol.ident.n_identified
    if n_un:
        warn(f"{', '.join(data.sources)}: {n_un} of {sol.ident.singular_values.size} parameter combinations are not "
             f"identified (1σ above {cal.IDENTIFIED_SIGMA * cal.UNIT_M * 1e3:g} mm); they keep the robot file's "
             f"values (named in {side_paths(out)[0].name})")
    if not sol.converged:
        warn(f"{', '.join(data.sources)}: the least-squares solve stopped at its evaluation limit ({sol.nfev}) "
             "before its tolerances; the residuals and σ are those of where it stopped")
    calibrated = _calibrated_robot(loaded, sol)
    doc = _document(cfg, robot, sol, before, ref_info, data)
    if home_at is not None:
        doc["homing"] = homing.report(sol, home_at, float(data.t[0]), (float(data.t[0] - logs[0].t[0]),
                                                                      float(data.t[-1] - logs[0].t[0])))
    text = _toml(cfg, robot, calibrated, sol, doc)
    # what we write is a robot file cdpr reads
    (robot_from_dict if rigid is None else rigid_robot_from_dict)(loads_toml(text), path=out)
    png = None
    if cfg.plot:
        from cdpr_cli.report.figures_calibrate import calibration_figure, figure_png

        png = figure_png(calibration_figure(doc, title=f"{out.name} ({robot.name})"))
    written = []
    with atomic_file(out, "w") as fh:
        fh.write(text)
    written.append(out)
    with atomic_file(metrics_path, "w") as fh:
        fh.write(json.dumps(doc, indent=2) + "\n")
    written.append(metrics_path)
    if png is not None:
        with atomic_file(png_path, "wb") as fh:
            fh.write(png)
        written.append(png_path)
    return CalibrateRun(cfg, loaded, calibrated, sol, before, doc, tuple(written))


def _check_pulley_fit(cfg: CalibrateConfig, robot: Robot) -> None:
    """``--fit pulley_radius`` needs a pulley on every cable of the robot file."""
    if "pulley_radius" not in cfg.fit:
        return
    pul = robot.pulleys
    bare = list(range(robot.n)) if pul is None else [i for i in range(robot.n) if pul.radius[i] == 0]
    if bare:
        raise ConfigError(f"pulley_radius: cable {bare[0] + 1} of robot {robot.name!r} has no pulley", where="--fit",
                          hint="give every [[cable]] a pulley = { radius = ..., axis = [...] } in the robot file, "
                               "or drop pulley_radius")


def _check_pulley_radii(g: cal.Geometry, where: str) -> None:
    """A fitted pulley radius must stay positive: the log then contradicts the pulley model."""
    if g.pulley_radius is not None and not (g.pulley_radius > 0).all():
        i = int(np.flatnonzero(~(g.pulley_radius > 0))[0])
        raise InputError(f"the fitted pulley radius of cable {i + 1} is {g.pulley_radius[i] * 1e3:.3g} mm, not "
                         "positive: the log contradicts the pulley model", path=where,
                         hint="check the pulley's swivel axis (it points from the exit point towards the winch)")


def _check_rank(sol: cal.Solution, where: str) -> None:
    idf = sol.ident
    P = idf.singular_values.size
    if idf.n_identified == 0:
        raise InputError(f"the log identifies none of the {P} parameters: the identification Jacobian's largest "
                         f"singular value gives a 1σ of {1e3 * cal.UNIT_M / max(idf.singular_values[0], 1e-300):.3g}"
                         f" mm (rank {idf.rank} of {P})", path=where,
                         hint="record a motion over the workspace, or give a tracker's reference")


def _rms(x: np.ndarray, axis: int = 0) -> list[float]:
    return [float(v) for v in np.sqrt(np.mean(x**2, axis=axis))]


def _document(cfg: CalibrateConfig, robot: Robot, sol: cal.Solution, before: cal.Solution, ref_info: dict | None,
              data: _Logs) -> dict:
    lay, idf = sol.layout, sol.ident
    names, M = cal.physical_map(lay)
    sig = sol.parameter_sigma()
    nominal, fitted = lay.nominal, sol.geometry
    # per physical parameter: nominal, fitted, σ, identified (its direction lies in the identified combinations)
    V_un = idf.vectors[:, ~idf.identified]
    params = {}
    row = 0
    for g in lay.slices:
        nom_g, fit_g = _group_values(nominal, g), _group_values(fitted, g)
        sig_g = sig[g].reshape(nom_g.shape)
        for i in range(robot.n):
            for c in range(nom_g.shape[1]):
                m = M[row]
                frac = float(np.sum((V_un.T @ m) ** 2) / max(float(m @ m), 1e-300)) if V_un.size else 0.0
                params[names[row]] = {"nominal": float(nom_g[i, c]), "fitted": float(fit_g[i, c]),
                                      "sigma": float(sig_g[i, c]), "identified": frac < 0.01}
                row += 1
    combos = []
    for j, s in enumerate(idf.singular_values):
        w = M @ idf.vectors[:, j]
        combos.append({"sigma_units": float(1.0 / s) if s > 0 else None, "identified": bool(idf.identified[j]),
                       "description": cal.describe_combination(names, M, idf.vectors[:, j]),
                       "weights": {n_: float(v) for n_, v in zip(names, w, strict=True) if abs(v) > 1e-3}})
    doc = {
        "format": "cdpr.calibration/1",
        "cdpr_version": __version__,
        "logs": list(data.sources),
        "robot_file": None if cfg.robot is None else str(cfg.robot),
        "robot": robot.name,
        "fit": list(lay.fit.groups),
        "fit_requested": list(cfg.fit),
        "gauge": list(lay.fit.gauge),
        "platform": "point" if nominal.attachments is None else ("spatial" if nominal.dim == 3 else "planar"),
        "notes": list(lay.fit.notes),
        "frame": lay.problem.frame,
        "unit_m": cal.UNIT_M,
        "identified_sigma_units": cal.IDENTIFIED_SIGMA,
        "prior_sigma": {g: float(lay.fit.prior[g]) for g in lay.fit.groups},
        "samples": {"chosen": int(lay.problem.K), "candidates": int(data.phi.shape[0]),
                    "method": "the logs' rests, then farthest-point sampling of the cable lengths"},
        "sigma_length": sol.sigma_length,
        "sigma_reference": sol.sigma_ref if lay.problem.ref is not None else None,
        "rank": idf.rank, "n_parameters": int(idf.singular_values.size), "n_identified": idf.n_identified,
        "condition": idf.condition if math.isfinite(idf.condition) else None,
        "parameters": params,
        "combinations": combos,
        "residuals": {
            "cables": list(robot.motor_names),
            "before_rms": _rms(before.residual_length), "after_rms": _rms(sol.residual_length),
            "reference_before_rms": None if before.residual_ref is None else _rms(before.residual_ref),
            "reference_after_rms": None if sol.residual_ref is None else _rms(sol.residual_ref),
        },
        "solver": {"method": "scipy.optimize.least_squares trf/lsmr, analytic sparse Jacobian",
                   "nfev": sol.nfev, "cost": sol.cost, "converged": sol.converged},
    }
    if lay.problem.frame == "fit":
        fs = sig["frame"]
        doc["frame_transform"] = {"description": "robot = R · reference + t", "rotation": sol.R.tolist(),
                                  "translation": sol.t.tolist(), "sigma_rotation_rad": fs[:3].tolist(),
                                  "sigma_translation": fs[3:].tolist()}
    if ref_info is not None:
        doc["reference"] = ref_info
    if sol.residual_rot is not None:  # a rigid platform's tracker rotations (world-frame rotation vectors, rad)
        doc["sigma_reference_rotation"] = sol.sigma_rot
        doc["residuals"]["reference_rotation_before_rms"] = _rms(before.residual_rot)
        doc["residuals"]["reference_rotation_after_rms"] = _rms(sol.residual_rot)
    return doc


def _group_values(g: cal.Geometry, group: str) -> np.ndarray:
    """A group's values as (n, c): points (n, dim), one value per cable (n, 1)."""
    return np.asarray(g.attachments if group == "attachment" else getattr(g, group)).reshape(g.n, -1)


def _calibrated_robot(loaded: Robot | RigidRobot, sol: cal.Solution) -> Robot | RigidRobot:
    """The robot file's robot with the fitted values (a rigid platform's attachments too) and a
    ``[calibration]`` of their remaining 1σ."""
    if isinstance(loaded, RigidRobot):
        g = sol.geometry
        a = loaded.cables.exit_points.copy()
        a[:, :g.dim] = g.exit_points  # a planar robot's exit points keep their z
        cables = _calibrated_robot(loaded.cables, replace(sol, geometry=replace(g, exit_points=a)))
        return RigidRobot(cables, replace(loaded.platform, attachments=g.attachments))
    robot = loaded
    g = sol.geometry
    sig = sol.parameter_sigma()
    ep = float(np.sqrt(np.mean(sig["exit_points"] ** 2))) if "exit_points" in sig else 0.0
    l0 = float(np.sqrt(np.mean(sig["l0"] ** 2))) if "l0" in sig else 0.0
    if "exit_points" not in sig and robot.calibration is not None:
        ep = robot.calibration.exit_point
    if "l0" not in sig and "angle_offset" in sig:  # an offset's σ is a length's: r σ_o
        l0 = float(np.sqrt(np.mean((g.winch_radius * sig["angle_offset"]) ** 2)))
    elif "l0" not in sig and robot.calibration is not None:
        l0 = robot.calibration.l0
    pulleys = robot.pulleys if robot.pulleys is None else robot.pulleys.with_radius(g.pulley_radius)
    return replace(robot, exit_points=g.exit_points, l0=g.l0, winch_radius=g.winch_radius,
                   angle_offset=g.angle_offset, calibration=Calibration(exit_point=min(ep, 0.1), l0=min(l0, 0.1)),
                   pulleys=pulleys)


def _toml(cfg: CalibrateConfig, nominal: Robot, robot: Robot | RigidRobot, sol: cal.Solution, doc: dict) -> str:
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"# Calibrated by cdpr {__version__} on {when}:",
             f"#   {cfg.command or 'cdpr calibrate'}",
             f"# logs: {', '.join(doc['logs'])}; nominal robot: {cfg.robot or 'the bundled paper prototype'}",
             f"# fitted: {', '.join(doc['fit'])} from {doc['samples']['chosen']} samples"
             + ("" if doc["frame"] == "none" else f" and the reference {doc['reference']['file']}"),
             f"# {doc['n_identified']} of {doc['n_parameters']} parameter combinations identified "
             f"(1σ ≤ {cal.IDENTIFIED_SIGMA * cal.UNIT_M * 1e3:g} mm); see {side_paths(Path(cfg.out))[0].name}"]
    for note in doc["notes"]:
        lines.append(f"# {note}")
    if "homing" in doc:
        h = doc["homing"]
        lines.append(f"# homing window {h['window_s'][0]:g} to {h['window_s'][1]:g} s; start pose (m, ± 1σ mm): "
                     + ", ".join(f"{p:.6f} ± {s * 1e3:.3g}" for p, s in zip(h["start_pose"], h["start_pose_sigma"],
                                                                              strict=True)))
    lines.append("# [calibration] is the RMS over coordinates of the fitted values' remaining 1σ (data and prior)")
    lines.append("# fitted value ± 1σ (mm):")
    for name, p in doc["parameters"].items():
        scale, unit = (1e3, "mm") if not name.startswith("offset") else (1e3, "mrad")
        lines.append(f"#   {name:<10} {p['fitted'] * scale:12.4f} ± {p['sigma'] * scale:.4f} {unit}"
                     + ("" if p["identified"] else "  (not identified: held near the nominal by the prior)"))
    # a file name may hold a line break: each comment stays one line
    body = rigid_robot_to_toml(robot) if isinstance(robot, RigidRobot) else robot_to_toml(robot)
    return "\n".join("\\n".join(line.splitlines()) or line for line in lines) + "\n\n" + body
