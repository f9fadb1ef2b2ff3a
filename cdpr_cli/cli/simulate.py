"""`cdpr simulate -o OUT`: a simulated log with ground truth (MCAP or CSV by the extension of OUT)."""

from __future__ import annotations

import click

from cdpr_cli.cli import cli
from cdpr_cli.cli._common import ClickProgress, quiet_option, robot_option
from cdpr_cli.jobs.simulate import SENSORS, TRAJECTORIES, SimulateConfig, run


@cli.command("simulate")
@click.option("--trajectory", type=click.Choice(TRAJECTORIES), default="line", show_default=True,
              help="line: paper §4.2; circle: §5.5 (r 0.4 m, 4 s); spiral: §5.6 (r 0.3 m, 2 turns, +0.3 m, 8 s); "
              "each about the robot's home (the line keeps its offsets from the paper robot's), shrunk for a frame "
              "with less room around home than the paper's; waypoints: from --waypoints.")
@click.option("--waypoints", "waypoints", type=click.Path(dir_okay=False), default=None,
              help="Waypoint file: TOML (schemas/waypoints.schema.json) or CSV with header "
                   "x,y,z,duration[,dwell][,roll,pitch,yaw] (a rigid platform's orientation, degrees).")
@robot_option
@click.option("--sensor", type=click.Choice(SENSORS), default="encoder", show_default=True,
              help="Motor angle sensor: incremental encoder (--ppr, 4x decoding) or resolver.")
@click.option("--ppr", type=int, default=150, show_default=True,
              help="Encoder pulses per revolution (4x decoding: 150 ppr = 600 counts/rev, paper §4.2).")
@click.option("--resolver-bits", type=int, default=16, show_default=True, help="Resolver converter resolution.")
@click.option("--resolver-noise", type=float, default=5e-5, show_default=True, metavar="RAD",
              help="Resolver Gaussian noise, 1σ.")
@click.option("--rate", type=float, default=1000.0, show_default=True, metavar="HZ",
              help="Sample and control rate (the paper's experiments: 500).")
@click.option("--friction/--no-friction", default=True, show_default=True,
              help="Coulomb friction with cogging ripple in the motors (paper §5.4) and its nominal compensation.")
@click.option("--friction-ripple", type=float, default=None, show_default="the robot file's [cogging], else 1/6",
              help="Relative ripple of the Coulomb level with the motor angle (1/6: 0.15–0.21 N m around 0.18).")
@click.option("--cogging-periods", type=int, default=None, show_default="the robot file's [cogging], else 48",
              metavar="N", help="Ripple periods per winch revolution: the motor's 48 cogging periods times its gear "
              "ratio.")
@click.option("--current-noise", type=float, default=0.01, show_default=True, metavar="A",
              help="Gaussian noise on the logged motor currents, 1σ.")
@click.option("--torque-noise", type=float, default=0.003, show_default=True, metavar="NM",
              help="Gaussian noise on logged torques when the robot file has no torque_constant, 1σ.")
@click.option("--calibration-error", type=float, default=0.0, show_default=True, metavar="MM",
              help="The true robot's exit points and l0 differ from the robot file by N(0, MM²) per coordinate.")
@click.option("--duration", type=float, default=None, metavar="S",
              help="Duration of the main motion (line, circle or spiral; waypoints: all segments scaled).")
@click.option("--min-tension", type=float, default=5.0, show_default=True, metavar="N",
              help="Lowest cable tension the controller's tension distribution may plan (suspended or fully "
              "constrained frames); with Coulomb friction the true tension can fall below it by up to about F_C/r.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of all random draws.")
@click.option("--calibration-seed", type=int, default=None,
              help="Seed of the calibration-error draw only (default: --seed); logs sharing it share one true robot.")
@click.option("-o", "--output", "output", type=click.Path(dir_okay=False), required=True,
              help="Log to write (.mcap or .csv), atomically.")
@quiet_option
def simulate(trajectory: str, waypoints: str | None, robot_path: str | None, sensor: str, ppr: int,
             resolver_bits: int, resolver_noise: float, rate: float, friction: bool, friction_ripple: float | None,
             cogging_periods: int | None, current_noise: float,
             torque_noise: float, calibration_error: float, duration: float | None, min_tension: float, seed: int,
             calibration_seed: int | None, output: str, quiet: bool) -> None:
    """Simulate the robot following a trajectory under feed-forward + PD control; write a log with truth.

    The truth is the projection-matrix model (minimal coordinates) integrated by RK4 at ≤ 0.1 ms with
    the motor torques held over each sample period. Prints a summary on stdout.
    """
    cfg = SimulateConfig(
        output=output, trajectory=trajectory, waypoints=waypoints, robot=robot_path, sensor=sensor, ppr=ppr,
        resolver_bits=resolver_bits, resolver_noise=resolver_noise, rate=rate, friction=friction,
        current_noise=current_noise, torque_noise=torque_noise, calibration_error_mm=calibration_error,
        duration=duration, seed=seed, min_tension=min_tension, calibration_seed=calibration_seed,
        friction_ripple=friction_ripple, cogging_periods=cogging_periods,
    )
    with ClickProgress(quiet) as bar:
        result = run(cfg, bar)
    if quiet:
        return
    s = result.summary
    click.echo(f"output: {s['output']}")
    scaled = f" (sizes × {s['trajectory_scale']:.3g} to fit the frame)" if "trajectory_scale" in s else ""
    click.echo(f"trajectory: {s['trajectory']}{scaled}")
    click.echo(f"samples: {s['samples']}")
    click.echo(f"duration_s: {s['duration_s']:.6g}")
    click.echo(f"rate_hz: {s['rate_hz']:g}")
    click.echo(f"sensor: {s['sensor']}")
    click.echo(f"effort: {s['effort']}")
    click.echo(f"max_abs_phi_m2: {s['max_abs_phi_m2']:.3g}")
    click.echo(f"min_tension_n: {s['min_tension_N']:.4g} (cable {s['min_tension_cable']} at t = "
               f"{s['min_tension_t_s']:.4f} s)")
    click.echo(f"tracking_error_rms_mm: {1e3 * s['tracking_rms_m']:.4g}")
    click.echo(f"tracking_error_max_mm: {1e3 * s['tracking_max_m']:.4g}")
    if "orientation_tracking_max_deg" in s:  # a rigid platform
        click.echo(f"orientation_error_max_deg: {s['orientation_tracking_max_deg']:.4g}")
    click.echo(f"simulation_wall_s: {s['simulation_wall_s']:.3g}")
