"""`cdpr calibrate LOG... -o CALIBRATED.toml`: the geometry the robot really has, from its logs (and a tracker)."""

from __future__ import annotations

import click

from cdpr_cli.cli import cli
from cdpr_cli.cli._common import ClickProgress, invocation, quiet_option, read_options, robot_option
from cdpr_cli.cli._options import Bounded
from cdpr_cli.cli._reference import reference_options
from cdpr_cli.core.calibration.identify import GROUPS
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest.options import ReadOptions
from cdpr_cli.jobs import calibrate_plan
from cdpr_cli.jobs.calibrate import DEFAULT_FIT, DEFAULT_SAMPLES, CalibrateConfig, parse_fit, run
from cdpr_cli.jobs.calibrate_homing import parse_homing


@cli.command("calibrate")
@click.argument("logs", nargs=-1, required=False, type=click.Path())
@robot_option
@click.option("-o", "--output", "out", type=click.Path(dir_okay=False), required=True,
              help="Write the calibrated robot TOML here (atomically), with its report beside it: for cal.toml, "
                   "cal.metrics.json and cal.png.")
@click.option("--fit", "fit", default=",".join(DEFAULT_FIT), show_default=True, metavar="GROUP,...",
              help=f"Parameter groups to fit: {', '.join(GROUPS)} (attachment: a rigid platform's).")
@click.option("--samples", type=int, default=DEFAULT_SAMPLES, show_default=True, metavar="K",
              help="Poses solved for: the logs' rests (where the robot stops), then spread over the logs by "
                   "farthest-point sampling of the cable lengths.")
@click.option("--no-plot", is_flag=True, help="Do not write the figure (cal.png for -o cal.toml).")
@click.option("--homing", default=None, metavar="T0:T1|auto",
              help="Initial-pose self-calibration: fit the angle offsets (--fit angle_offset, or l0) from the homing "
                   "motion in this window (seconds from the log's start; auto: its first motion) and report the "
                   "start pose with its 1σ.")
@click.option("--plan", is_flag=True,
              help="Choose poses instead of calibrating: write -o as a waypoint file for `cdpr simulate --trajectory "
                   "waypoints` (with LOG: say whether it is informative enough, else write the poses to add).")
@click.option("--poses", type=int, default=calibrate_plan.DEFAULT_POSES, show_default=True, metavar="K",
              help="--plan: poses to plan (with LOG: poses to add).")
@click.option("--length-sigma", type=Bounded(0, 100, above=True), default=None, metavar="MM",
              show_default="the log's sensors; without a log a 600 counts/rev encoder's quantisation",
              help="--plan: 1σ of a measured cable length, mm.")
@read_options
@reference_options
@quiet_option
def calibrate(logs: tuple[str, ...], robot_path: str | None, out: str, fit: str, samples: int, no_plot: bool,
              quiet: bool, read_options: ReadOptions, strict: bool, gap_factor: float, reference=None,
              homing: str | None = None, plan: bool = False, poses: int = calibrate_plan.DEFAULT_POSES,
              length_sigma: float | None = None) -> None:
    """Fit the robot's exit points, l0, winch radii or angle offsets to LOG(s).

    Without --reference: self-calibration from the redundant cables (more measured cables than the 3
    coordinates of the position). With --reference (a tracker's measurement of the same motion): its
    positions too; --align when it is in another frame (its rotation and translation are fitted). Prints the
    identified and unidentified parameter combinations, every fitted value with its 1σ and the residuals per
    cable before and after; refuses a log that identifies nothing (the robot at rest).

    --homing: initial-pose self-calibration, the angle offsets lost at power-on and the start pose, from a homing
    window. --plan: no calibration; poses to record (a waypoint file for `cdpr simulate`) chosen for the --fit
    groups with their expected 1σ, or, with LOG, whether it is informative enough (exit 2 with the poses to add).
    """
    command = invocation(click.get_current_context())
    if not calibrate_plan.MIN_POSES <= poses <= calibrate_plan.MAX_POSES:
        raise ConfigError(f"must be {calibrate_plan.MIN_POSES} to {calibrate_plan.MAX_POSES}, got {poses}",
                          where="--poses")
    if not plan:
        ctx = click.get_current_context()
        for name, flag in (("poses", "--poses"), ("length_sigma", "--length-sigma")):
            if ctx.get_parameter_source(name).name != "DEFAULT":
                raise ConfigError("is a planning option", where=flag, hint="add --plan")
    if plan:
        for given, flag in ((reference, "--reference"), (homing, "--homing")):
            if given is not None:
                raise ConfigError("is not a planning option", where=flag, hint="drop --plan to calibrate")
        pcfg = calibrate_plan.PlanConfig(out=out, robot=robot_path, fit=parse_fit(fit), logs=tuple(logs),
                                         poses=poses, length_sigma=None if length_sigma is None else length_sigma / 1e3,
                                         samples=samples, read_options=read_options, strict=strict,
                                         gap_factor=gap_factor, command=command)
        with ClickProgress(quiet) as bar:
            planned = calibrate_plan.run(pcfg, bar)
        if not quiet:
            for line in plan_summary(planned.document, planned.written):
                click.echo(line)
        return
    if homing is not None and click.get_current_context().get_parameter_source("fit").name == "DEFAULT":
        fit = "angle_offset"  # what a homing motion finds: the offsets the encoders lost at power-on
    cfg = CalibrateConfig(logs=tuple(logs), out=out, robot=robot_path, fit=parse_fit(fit), samples=samples,
                          reference=reference, plot=not no_plot, read_options=read_options, strict=strict,
                          gap_factor=gap_factor, command=command, homing=parse_homing(homing))
    result = run(cfg)
    if not quiet:
        for line in summary(result.document):
            click.echo(line)


def summary(doc: dict) -> list[str]:
    """The summary lines: the gauge and notes, combinations, parameters with σ, residuals before/after."""
    mm = doc["unit_m"] * 1e3
    out = [f"calibrated {', '.join(doc['fit'])} from {doc['samples']['chosen']} of {doc['samples']['candidates']} "
           f"samples; length 1σ {doc['sigma_length'] * 1e6:.3g} µm"
           + ("" if doc["sigma_reference"] is None else f", reference 1σ {doc['sigma_reference'] * 1e6:.3g} µm")
           + ("" if "sigma_reference_rotation" not in doc else
              f" and {doc['sigma_reference_rotation'] * 1e3:.3g} mrad")]
    out += [f"note: {n}" for n in doc["notes"]]
    out.append(f"identified {doc['n_identified']} of {doc['n_parameters']} combinations (1σ ≤ "
               f"{doc['identified_sigma_units'] * mm:g} mm; condition {doc['condition'] or float('inf'):.3g}):")
    for c in doc["combinations"]:
        s = c["sigma_units"]
        tag = "identified    " if c["identified"] else "NOT identified"
        out.append(f"  {tag} 1σ {s * mm if s is not None else float('inf'):10.4g} mm  {c['description']}")
    out.append("parameter     nominal      fitted        1σ   (mm; offsets mrad)")
    for name, p in doc["parameters"].items():
        out.append(f"  {name:<9} {p['nominal'] * 1e3:10.4f} {p['fitted'] * 1e3:11.4f} {p['sigma'] * 1e3:9.4f}"
                   + ("" if p["identified"] else "  not identified"))
    r = doc["residuals"]
    out.append("RMS residual per cable before -> after (µm): " + ", ".join(
        f"{n} {b * 1e6:.4g} -> {a * 1e6:.4g}" for n, b, a in zip(r["cables"], r["before_rms"], r["after_rms"],
                                                                 strict=True)))
    if r["reference_after_rms"] is not None:
        out.append("RMS reference residual x, y, z before -> after (µm): " + ", ".join(
            f"{b * 1e6:.4g} -> {a * 1e6:.4g}" for b, a in zip(r["reference_before_rms"], r["reference_after_rms"],
                                                               strict=True)))
    if "homing" in doc:
        h = doc["homing"]
        out.append(f"start pose (t = {h['t_start_s']:.6g} s): (" + ", ".join(
            f"{p:.6f} ± {s * 1e3:.3g} mm" for p, s in zip(h["start_pose"], h["start_pose_sigma"], strict=True))
            + ") m (1σ)")
    if "frame_transform" in doc:
        ft = doc["frame_transform"]
        out.append("frame: robot = R · reference + t, t = (" + ", ".join(f"{v:.6g}" for v in ft["translation"])
                   + ") m")
    return out


def plan_summary(doc: dict, written: tuple) -> list[str]:
    """The plan's lines: what was planned, the combinations with their expected 1σ, what was written."""
    mm = doc["unit_m"] * 1e3
    out = [f"plan for {', '.join(doc['fit'])}: {doc['n_identifiable']} of {doc['n_parameters']} combinations "
           f"identifiable from poses in the workspace ({doc['candidates']} candidates); length 1σ "
           f"{doc['sigma_length'] * 1e6:.3g} µm"]
    out += [f"note: {n}" for n in doc["notes"]]

    def block(title: str, part: dict) -> None:
        worst = part["worst_sigma_units"] * mm
        out.append(f"{title}: {part['n_identified']} of {doc['n_parameters']} combinations identified, worst 1σ of "
                   f"the identifiable {worst:.4g} mm:")
        for c in part["combinations"]:
            s = c["sigma_units"]
            tag = "identified    " if c["identified"] else "NOT identified"
            out.append(f"  {tag} 1σ {s * mm if s is not None else float('inf'):10.4g} mm  {c['description']}")

    if "log" in doc:
        block(f"log ({'informative' if doc['log']['informative'] else 'NOT informative enough'})", doc["log"])
    if "plan" in doc:
        pl = doc["plan"]
        block(f"planned {pl['poses']} poses ({pl['duration_s']:.3g} s)" + (" added to the log" if "log" in doc else ""),
              pl)
    out.append("written: " + ", ".join(str(p) for p in written))
    return out
