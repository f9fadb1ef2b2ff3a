"""`cdpr fk-band`: the forward-kinematics schemes over a log and their σ band (paper §5.2): the all-cable
scheme and every well-conditioned minimal one (the paper's five on its four cables), or those of --schemes.

``run(config, progress) -> FKBandRun`` reads the robot and the log, turns motor angles into cable lengths
(l = l0 + rθ, eq 3, after the robot file's angle_sign/angle_offset), runs every scheme, builds the band and
writes ``band.json`` (``schemas/band.schema.json``) and the optional figure, each atomically and only once
everything has been computed. Flagged samples (no real intersection, degenerate geometry, missing angle)
give one warning line, never a crash; a log in which every sample is flagged is an InputError.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_file, check_output
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.kinematics import rigid as RK
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError, InputError, warn
from cdpr_cli.ingest import ReadOptions, read_log
from cdpr_cli.ingest.timeline import check_cable_speeds, regularise
from cdpr_cli.jobs.reference_eval import ReferenceConfig
from cdpr_cli.log import Log
from cdpr_cli.progress import NoProgress, Progress
from cdpr_cli.rigid_config import load_any_robot
from cdpr_cli.schemas_util import validate

FIGURE_NAME = "fk_band.png"
MAX_COND = K.MAX_CONDITION


@dataclass(frozen=True)
class FKBandConfig:
    """What `cdpr fk-band` was asked to do."""

    log: str
    robot: str | None = None
    k: float = 2.0
    out: str | None = None  # band.json path, None = do not write
    plot_dir: str | None = None  # directory for fk_band.png, None = no figure
    schemes: tuple[str, ...] | None = None  # None = kinematics.default_schemes(robot)
    read_options: ReadOptions = ReadOptions()  # how to read a foreign log (ROS 2 topic/joints, CSV columns/units)
    strict: bool = False  # samples out of time order: an error instead of sorted with a warning
    gap_factor: float = 5.0  # FK is per sample, gaps do not matter to it; kept for the shared options
    reference: ReferenceConfig | None = None  # --reference: the band's reference scheme against a tracker


@dataclass(frozen=True, eq=False)
class FKBandRun:
    """The result of one run: the schemes, the band, the band.json document and the files written."""

    config: FKBandConfig
    robot: Robot | RigidRobot
    log: Log
    fk: K.FKSet | list[RK.PoseSolution]
    band: K.SigmaBand | RK.PoseBand
    document: dict
    written: tuple[Path, ...]

    @property
    def sigma_mm(self) -> dict[str, float]:
        """σ per position axis, mm."""
        return {a: float(s) * 1e3 for a, s in self.document["sigma"].items()}

    @property
    def sigma_rotation_mrad(self) -> dict[str, float]:
        """σ per rotation axis of a rigid platform, mrad (empty for a point mass)."""
        return {a: float(s) * 1e3 for a, s in self.document.get("sigma_rotation", {}).items()}


def _schemes(cfg: FKBandConfig, robot: Robot, choice: K.SchemeChoice | None = None) -> tuple[str, ...]:
    """The schemes asked for with --schemes, else ``choice.kept`` (the well-conditioned ones; the home pose's
    choice when ``choice`` is None)."""
    if cfg.schemes is None:
        names = (choice or K.choose_schemes(robot)).kept
    else:
        names = []
        for s in cfg.schemes:
            try:
                names.append(K.make_scheme(robot, s).name)
            except ValueError as exc:
                raise ConfigError(str(exc), where="--schemes", hint=", ".join(K.available_schemes(robot))) from None
    return _band_schemes(names, robot.name, f"offers {', '.join(K.available_schemes(robot)) or 'none'}")


def _band_schemes(schemes: list, robot: str, offers: str) -> tuple:
    """The schemes of a band: none twice, at least two (``offers`` says what the robot has instead)."""
    if len(set(schemes)) != len(schemes):
        raise ConfigError("a scheme is listed twice", where="--schemes")
    if len(schemes) < 2:
        raise ConfigError(f"the σ band needs at least two schemes; robot {robot!r} {offers}", where="--schemes")
    return tuple(schemes)


def logged_angles(log: Log, robot: Robot) -> np.ndarray:
    """The logged angles of a log read with the robot's names (its columns in the robot's cable order:
    :func:`cdpr_cli.ingest.names.match_names`); a log of another motor count is refused."""
    if log.n_motors != robot.n:
        raise InputError(f"log has {log.n_motors} motors but robot {robot.name!r} has {robot.n} cables",
                         path=log.source, hint="pass the robot file of this log with --robot")
    return log.theta


def calibrated_angles(log: Log, robot: Robot) -> np.ndarray:
    """θ = (logged − angle_offset) / angle_sign (rad) of :func:`logged_angles`."""
    return (logged_angles(log, robot) - robot.angle_offset) / robot.angle_sign


def cable_lengths(log: Log, robot: Robot, theta: np.ndarray | None = None) -> np.ndarray:
    """l = l0 + r θ (eq 3) with θ = (logged − angle_offset) / angle_sign, in the robot's cable order."""
    return robot.cable_lengths(calibrated_angles(log, robot) if theta is None else theta)


def _choice_block(choice: K.SchemeChoice) -> dict:
    """band.json's ``conditioning``: the pose the minimal schemes were judged at, the limit, each one's κ, and
    the skipped ones (κ null when the Jacobian loses rank)."""
    def num(k: float) -> float | None:
        return float(k) if math.isfinite(k) else None

    return {"pose": [float(v) for v in choice.pose], "max_condition": choice.max_condition,
            "condition": {name: num(k) for name, k in choice.condition.items()},
            "skipped": [{"scheme": name, "condition": num(k)} for name, k in choice.skipped]}


def _warn_skipped(choice: K.SchemeChoice) -> None:
    if not choice.skipped:
        return
    p = ", ".join(f"{v:.3g}" for v in choice.pose)
    names = ", ".join(f"{name} ({k:.3g})" for name, k in choice.skipped)
    warn(f"fk-band: {len(choice.skipped)} of {len(choice.condition)} minimal schemes left out of the band, their "
         f"Jacobian at p = [{p}] m having a condition number above {choice.max_condition:g}: {names}")


def band_document(cfg: FKBandConfig, robot: Robot, log: Log, fk: K.FKSet, band: K.SigmaBand,
                  choice: K.SchemeChoice | None = None) -> dict:
    """The band.json content (``schemas/band.schema.json``); ``conditioning`` when the schemes were chosen
    by their condition number (no --schemes) and some were skipped."""
    flagged = fk.flagged
    first = float(log.t[int(np.argmax(flagged))]) if flagged.any() else None
    doc = {
        "format": "cdpr.band/1",
        "cdpr_version": __version__,
        "sigma": {a: float(s) for a, s in zip("xyz", band.sigma, strict=True)},
        "k": float(band.k),
        "schemes": list(band.schemes),
        "reference": band.reference,
        "n_samples": fk.n_samples,
        "n_used": band.n_used,
        "n_flagged": fk.n_flagged,
        "flagged": fk.flagged_counts(),
        "first_flagged_t": first,
        "log": str(cfg.log),
        "robot": robot.name,
        "robot_file": None if cfg.robot is None else str(cfg.robot),
    }
    if choice is not None and choice.skipped:
        doc["conditioning"] = _choice_block(choice)
    validate(doc, "band", path=cfg.out or "band.json", error=InputError)
    return doc


def _warn_flagged(log: Log, fk: K.FKSet) -> None:
    flagged = fk.flagged
    if not flagged.any():
        return
    k = int(np.argmax(flagged))
    per = ", ".join(f"{s.name} {s.n_flagged}" for s in fk if s.n_flagged)
    kinds = [what for what, mask in (("no real intersection", "infeasible"), ("degenerate geometry", "degenerate"),
                                     ("missing angle", "missing"))
             if any(getattr(s, mask).any() for s in fk)]
    warn(f"{log.source}: {fk.n_flagged} of {fk.n_samples} samples flagged ({', '.join(kinds)}), first at "
         f"t={log.t[k]:.6g} s; left out of σ (per scheme: {per})")


def fk_reference_eval(ref_cfg: ReferenceConfig, log: Log, fk: K.FKSet, cutoff_hz: float = 15.0) -> dict:
    """The FK schemes against a measured reference (``--reference``): the reference scheme's full block
    (clock offset, alignment, APE/RPE, as `cdpr estimate --reference`) and every scheme's APE with the
    same offset and alignment."""
    from cdpr_cli.core.evaluation import reference as evaluation
    from cdpr_cli.jobs.reference_eval import ReferenceEvaluation, Trajectory

    ev = ReferenceEvaluation(ref_cfg, log.t0_ns, log.t, cutoff_hz)

    def trajectory(name: str) -> Trajectory:
        p = np.where(fk[name].flagged[:, None], np.nan, fk[name].p)
        traj = Trajectory()
        traj.add(log.t, p, K.FKVelocityStream(cutoff_hz).add(log.t, p))
        return traj

    block = {"scheme": fk.reference, **ev.result(trajectory(fk.reference))}
    transform = None if block["alignment"] is None else evaluation.Transform(
        tuple(tuple(r) for r in block["alignment"]["rotation"]), tuple(block["alignment"]["translation"]),
        block["alignment"]["scale"])
    per = {}
    for sol in fk:
        t, p, _ = trajectory(sol.name).arrays()
        ok = np.isfinite(p).all(axis=1)
        assoc = evaluation.associate(t[ok], ev.ref.t + ev.base - block["t_offset"], ref_cfg.t_max_diff)
        est = assoc.interpolate(p[ok])
        est = transform.apply(est) if transform is not None else est
        per[sol.name] = {"n_matched": assoc.n_matched,
                         **evaluation.statistics(evaluation.ape(est, ev.ref.p[assoc.ref_index]))}
    block["schemes_ape"] = per
    return block


def _parent(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def run(cfg: FKBandConfig, progress: Progress | None = None) -> FKBandRun:
    """Forward kinematics of every scheme over ``cfg.log``, the σ band, and the requested outputs."""
    progress = progress or NoProgress()
    if not (cfg.k > 0 and math.isfinite(cfg.k)):
        raise ConfigError(f"must be positive and finite, got {cfg.k}", where="--k")
    out = None if cfg.out is None else Path(cfg.out)
    plot_dir = None if cfg.plot_dir is None else Path(cfg.plot_dir)
    # output places are checked before any work, so that nothing is written when one of them is wrong
    inputs = [cfg.log, cfg.robot, getattr(cfg.reference, "path", None)]
    if out is not None:
        check_output(out, inputs, kind="file", option="-o")
    if plot_dir is not None:
        check_output(plot_dir / FIGURE_NAME, inputs, kind="file", option="--plot")
    if plot_dir is not None:
        if plot_dir.exists() and not plot_dir.is_dir():
            raise InputError("exists and is not a directory", path=plot_dir, where="--plot")
        if not plot_dir.exists() and not _parent(plot_dir).is_dir():
            raise InputError("parent directory does not exist", path=_parent(plot_dir), where="--plot")
    if out is not None:
        if out.is_dir():
            raise InputError("is a directory, expected a file name for band.json", path=out, where="-o")
        if not _parent(out).is_dir():
            raise InputError("output directory does not exist", path=_parent(out), where="-o")
    robot = load_any_robot(cfg.robot)
    if isinstance(robot, RigidRobot):
        return _run_rigid(cfg, robot, out, plot_dir, progress)
    schemes = _schemes(cfg, robot) if cfg.schemes is not None else ()  # --schemes checked before any work
    log, l = _read_lengths(cfg, robot)
    choice = K.choose_schemes(robot, K.representative_pose(robot, l))  # judged at the log's median pose
    if cfg.schemes is None:  # the well-conditioned ones
        schemes = _schemes(cfg, robot, choice)
        _warn_skipped(choice)
    else:
        ill = [f"{s} ({choice.condition[s]:.3g})" for s in schemes if choice.condition.get(s, 0.0) > MAX_COND]
        if ill:
            warn(f"--schemes: {', '.join(ill)} ha{'s' if len(ill) == 1 else 've'} a Jacobian condition number above "
                 f"{MAX_COND:g} at the log's median pose; it widens the band by about that factor")
        choice = None

    progress.start(log.n_samples, "forward kinematics")
    fk = K.forward_kinematics_all(robot, l, schemes, progress=progress.advance)
    if fk.n_flagged == fk.n_samples:
        k = int(np.argmax(fk.flagged))
        raise InputError(
            f"every one of the {fk.n_samples} samples is flagged by some FK scheme "
            f"(no real intersection or degenerate geometry), first at t={log.t[k]:.6g} s", path=log.source,
            hint="check the robot file (l0, winch_radius, exit points) and the angle units of the log",
        )
    _warn_flagged(log, fk)
    band = K.sigma_band(fk, cfg.k)
    doc = band_document(cfg, robot, log, fk, band, choice)
    if cfg.reference is not None:
        doc["reference_eval"] = fk_reference_eval(cfg.reference, log, fk)
        validate(doc, "band", path=cfg.out or "band.json", error=InputError)

    png = None
    if plot_dir is not None:
        from cdpr_cli.report.figures_fk import figure_png, fk_band_figure  # matplotlib only when drawing

        note = None if choice is None or not choice.skipped else (
            f"{len(choice.skipped)} of {len(choice.condition)} minimal schemes left out: Jacobian condition number "
            f"above {choice.max_condition:g} (band.json's conditioning)")
        png = figure_png(fk_band_figure(log.t, fk, band, title=f"{Path(cfg.log).name} ({robot.name})", note=note))
    return FKBandRun(cfg, robot, log, fk, band, doc, _write(doc, png, out, plot_dir))


def _write(doc: dict, png: bytes | None, out: Path | None, plot_dir: Path | None) -> tuple[Path, ...]:
    """band.json and the figure, each atomically, once everything has been computed."""
    written: list[Path] = []
    if out is not None:
        with atomic_file(out, "w") as fh:
            fh.write(json.dumps(doc, indent=2) + "\n")
        written.append(out)
    if png is not None:
        plot_dir.mkdir(exist_ok=True)
        with atomic_file(plot_dir / FIGURE_NAME, "wb") as fh:
            fh.write(png)
        written.append(plot_dir / FIGURE_NAME)
    return tuple(written)


def _read_lengths(cfg: FKBandConfig, robot: Robot) -> tuple[Log, np.ndarray]:
    """The log (regularised) and its cable lengths (eq 3), with the checks every scheme needs."""
    # the robot's motor names are the soft default for a ROS 2 bag's joint order
    log = read_log(cfg.log, options=replace(cfg.read_options, robot_joints=robot.motor_names))
    if log.n_samples == 0:
        raise InputError("log has no samples", path=log.source)
    log = regularise(log, strict=cfg.strict, gap_factor=cfg.gap_factor).log
    if log.robot_name and log.robot_name != robot.name:
        warn(f"{log.source}: log was recorded for robot {log.robot_name!r}, computing FK with {robot.name!r}")
    dead = [i for i in range(min(robot.n, log.n_motors)) if not np.any(np.isfinite(log.theta[:, i]))]
    if dead:  # every scheme needs this cable: say so, rather than flag every sample as bad geometry
        i = dead[0]
        raise InputError(f"motor {i + 1} ({log.motor_names[i]}) has no finite angle; the forward kinematics "
                         "schemes need every motor of the robot", path=log.source,
                         hint="fk-band needs a log with all motors recorded")
    theta = calibrated_angles(log, robot)
    check_cable_speeds(log, robot, theta)  # degrees read as radians: no FK error would say so
    return log, cable_lengths(log, robot, theta)


POSITION_AXES = {"spatial": ("x", "y", "z"), "planar": ("x", "y")}
ROTATION_AXES = {"spatial": ("rx", "ry", "rz"), "planar": ("phi",)}


def _rigid_schemes(cfg: FKBandConfig, robot: RigidRobot, choice: RK.RigidSchemes) -> tuple[tuple[int, ...], ...]:
    """The cable sets of --schemes (at least DOF cables each), else the well-conditioned ones of ``choice``."""
    if cfg.schemes is None:
        sets = choice.kept
    else:
        sets = []
        for name in cfg.schemes:
            try:
                sets.append(K.parse_scheme(robot, name))
            except ValueError as exc:
                raise ConfigError(str(exc), where="--schemes") from None
    return _band_schemes(list(sets), robot.name, f"has {len(choice.kept)} well-conditioned ones")


def _rigid_poses(robot: RigidRobot, l: np.ndarray, max_samples: int = 101) -> tuple[np.ndarray, np.ndarray]:
    """The poses the schemes are judged at: the all-cable solutions of up to ``max_samples`` evenly spaced rows
    (home, level, when none solves)."""
    sol = RK.solve(robot, l[:: max(1, -(-l.shape[0] // max_samples))])
    ok = ~sol.flagged
    if not ok.any():
        return RK.home_pose(robot)
    return sol.position[ok], sol.rotation[ok]


def _run_rigid(cfg: FKBandConfig, robot: RigidRobot, out: Path | None, plot_dir: Path | None,
               progress: Progress) -> FKBandRun:
    """`cdpr fk-band` on a rigid platform: the pose schemes of :mod:`cdpr_cli.core.kinematics.rigid`, the band
    per position and rotation axis."""
    if cfg.reference is not None:
        raise ConfigError("a tracker reference is compared with point-mass positions only; a rigid platform's "
                          "pose against a reference is not built yet", where="--reference")
    log, l = _read_lengths(cfg, robot.cables)
    if log.n_motors != robot.n:
        raise InputError(f"log has {log.n_motors} motors but robot {robot.name!r} has {robot.n} cables",
                         path=log.source, hint="pass the robot file of this log with --robot")
    poses = _rigid_poses(robot, l)
    choice = RK.choose_schemes(robot, *poses)
    sets = _rigid_schemes(cfg, robot, choice)
    if cfg.schemes is None and choice.skipped:
        names = ", ".join(f"{name} ({k:.3g})" for name, k in choice.skipped)
        warn(f"fk-band: {len(choice.skipped)} of {len(choice.condition)} minimal schemes left out of the band, their "
             f"scaled Jacobian having a condition number above {choice.max_condition:g} somewhere along the log: "
             f"{names}")
    progress.start(log.n_samples * len(sets), "forward kinematics")
    sols: list[RK.PoseSolution] = []
    for cables in sets:  # the first (all cables, by default) along the log; the others from its poses
        sols.append(RK.solve(robot, l, cables, near=sols[0] if sols else None))
        progress.advance(log.n_samples)
    flagged = np.any([s.flagged for s in sols], axis=0)
    if flagged.all():
        raise InputError(f"every one of the {log.n_samples} samples is flagged by some FK scheme (no pose fits "
                         "the lengths)", path=log.source,
                         hint="check the robot file (l0, winch_radius, exit and attachment points) and the angle "
                              "units of the log")
    if flagged.any():
        k = int(np.argmax(flagged))
        per = ", ".join(f"{s.name} {int(s.flagged.sum())}" for s in sols if s.flagged.any())
        warn(f"{log.source}: {int(flagged.sum())} of {log.n_samples} samples flagged (no pose fits the lengths or "
             f"a missing angle), first at t={log.t[k]:.6g} s; left out of σ (per scheme: {per})")
    band = RK.pose_band(robot, sols)
    pa, ra = POSITION_AXES[robot.kind], ROTATION_AXES[robot.kind]
    doc = {
        "format": "cdpr.band/1", "cdpr_version": __version__, "platform": robot.kind,
        "sigma": {a: float(v) for a, v in zip(pa, band.sigma_position, strict=True)},
        "sigma_rotation": {a: float(v) for a, v in zip(ra, band.sigma_rotation, strict=True)},
        "k": float(cfg.k), "schemes": list(band.schemes), "reference": band.reference,
        "n_samples": int(log.n_samples), "n_used": int(band.used.sum()), "n_flagged": int(flagged.sum()),
        "flagged": {s.name: int(s.flagged.sum()) for s in sols},
        "first_flagged_t": float(log.t[int(np.argmax(flagged))]) if flagged.any() else None,
        "log": str(cfg.log), "robot": robot.name, "robot_file": None if cfg.robot is None else str(cfg.robot),
    }
    if cfg.schemes is None and choice.skipped:
        num = lambda k: float(k) if math.isfinite(k) else None  # noqa: E731
        mid = np.atleast_2d(poses[0]).shape[0] // 2  # the schemes' κ are their worst over the log's poses
        doc["conditioning"] = {"pose": [float(v) for v in np.atleast_2d(poses[0])[mid]],
                               "orientation": [float(v) for v in np.atleast_2d(poses[1])[mid]],
                               "max_condition": choice.max_condition,
                               "condition": {name: num(k) for name, k in choice.condition.items()},
                               "skipped": [{"scheme": name, "condition": num(k)} for name, k in choice.skipped]}
    validate(doc, "band", path=cfg.out or "band.json", error=InputError)
    png = None
    if plot_dir is not None:
        from cdpr_cli.report.figures_fk import figure_png, pose_band_figure  # matplotlib only when drawing

        png = figure_png(pose_band_figure(log.t, sols, band, cfg.k, pa, ra,
                                          title=f"{Path(cfg.log).name} ({robot.name})"))
    return FKBandRun(cfg, robot, log, sols, band, doc, _write(doc, png, out, plot_dir))
