"""A filter tuning from the sensors (the ``sensors`` preset): R from the angle quantisation, Q from the effort noise.

* R_i = Δ_i²/12 + σ_i²: the variance of a reading rounded to steps of Δ_i (uniform error, Widrow &
  Kollár, *Quantization Noise*, 2008, §4) plus a resolver's own noise σ_i. The rounding error is white
  only while the angle moves by about a step or more per sample; a reading that repeats the previous
  one carries its rounding part Δ²/12 divided by its effective weight
  (:func:`cdpr_cli.core.estimators.ekf.repeat_weight`),
  so a motor at rest does not shrink P by repeating one error.
* Q: the torque noise σ_τ of the logged effort and an explicit model-uncertainty torque σ_m (friction
  level and ripple that eq 48 does not model), both held over a step, accelerate the motor and, through
  its cable, the end effector: σ_θ̈ = σ_t / J_eff with σ_t² = σ_τ² + σ_m² and J_eff = J + r² m (the
  end-effector mass seen through one cable), σ_p̈ = r σ_θ̈. One step of Δt adds (Δt σ)² to the velocity
  variances and (Δt² σ / 2)² to the positions (the white-noise-acceleration model, Bar-Shalom et al.,
  *Estimation with Applications to Tracking*, §6.3.2, diagonal part).
* The cable constraints as tight pseudo-measurements (:func:`cdpr_cli.core.estimators.ekf.constrain`) make the
  redundant covariance consistent, so Q need not be: the projection removes what the cables forbid.

What the log does not say is inferred from it, and :attr:`SensorTuning.notes` says so.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cdpr_cli.core.estimators.ekf import Block4, Constraints, Disturbance, Tuning
from cdpr_cli.core.mechanics.robot import Robot

GRID_TOL = 1e-3  # a step is a multiple of Δ when within this fraction of Δ of one


@dataclass(frozen=True)
class AngleResolution:
    """Quantisation step Δ (rad) and extra noise σ (rad, 1σ) of each motor's angle, and where they came from."""

    step: np.ndarray
    noise: np.ndarray
    source: str


def infer_step(theta: np.ndarray) -> float | None:
    """Δ of one motor's angle readings: the smallest non-zero change between samples when (almost) every
    change is a whole multiple of it; None when the readings are not on a grid (or never change)."""
    th = theta[np.isfinite(theta)]
    d = np.abs(np.diff(th))
    d = d[d > 1e-12 * max(1.0, float(np.max(np.abs(th))) if th.size else 1.0)]
    if d.size < 10:
        return None
    step = float(np.min(d))
    frac = np.abs(d / step - np.round(d / step))
    return step if np.mean(frac < GRID_TOL) > 0.9 else None


def noise_from_differences(x: np.ndarray) -> float:
    """White-noise 1σ of a slowly varying signal from its second differences (var Δ²x = 6σ²), robustly (MAD)."""
    x = x[np.isfinite(x)]
    if x.size < 5:
        return 0.0
    d2 = np.diff(x, 2)
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return 1.4826 * mad / np.sqrt(6.0)


def angle_resolution(theta: np.ndarray, metadata: dict,
                     counts_per_rev: tuple[float, ...] | None = None) -> AngleResolution:
    """Δ and σ of the angles from the counts per revolution a CSV of counts was read with, else the log's own
    sensor description (cdpr's ``simulate_settings.angle_sensor``), else inferred from the readings: Δ from
    their steps; σ from their second differences when they are not on a grid (on one, the differences are
    the rounding's, so a quantised sensor's own noise is known only from a description)."""
    n = theta.shape[1]
    if counts_per_rev:
        cpr = np.broadcast_to(np.asarray(counts_per_rev, dtype=float), (n,))
        return AngleResolution(2 * np.pi / cpr, np.zeros(n),
                               "--counts-per-rev " + ",".join(f"{c:g}" for c in counts_per_rev))
    sensor = _logged_sensor(metadata)
    if sensor is not None and sensor.get("step_rad"):
        noise = float(sensor.get("noise_rad", 0.0) or 0.0)
        what = sensor.get("kind", "angle sensor")
        detail = f"{sensor['counts_per_rev']} counts/rev" if "counts_per_rev" in sensor else \
            f"step {float(sensor['step_rad']):.3g} rad"
        return AngleResolution(np.full(n, float(sensor["step_rad"])), np.full(n, noise),
                               f"the log's {what}: {detail}" + (f", noise {noise:.3g} rad" if noise else ""))
    steps, noise = np.empty(n), np.empty(n)
    for i in range(n):
        st = infer_step(theta[:, i])
        sd = noise_from_differences(theta[:, i])
        steps[i] = st if st is not None else 0.0
        noise[i] = sd if st is None else 0.0  # on a grid, the differences are the rounding's, not noise
    counts = [f"{2 * np.pi / v:.0f}" if v > 0 else "none" for v in steps]
    return AngleResolution(steps, noise, "inferred from the log's angle steps (counts/rev " + ", ".join(counts) + ")")


def effort_torque_noise(effort: np.ndarray, effort_kind: str, robot: Robot, metadata: dict) -> tuple[np.ndarray, str]:
    """σ_τ (N m, per motor) of the logged effort: the log's sensor description, else its second differences."""
    kt = robot.torque_constant if effort_kind == "current" and robot.torque_constant is not None else np.ones(robot.n)
    sensor = _logged_effort(metadata)
    if sensor is not None:
        key = "noise_A" if effort_kind == "current" else "noise_Nm"
        if key in sensor:
            sd = float(sensor[key])
            return kt * sd, f"the log's {sensor.get('kind', 'effort')} sensor: noise {sd:.3g} " + \
                ("A" if effort_kind == "current" else "N m")
    sd = np.array([noise_from_differences(effort[:, i]) for i in range(robot.n)])
    return kt * sd, "inferred from the log's effort (second differences)"


def _settings(metadata: dict) -> dict:
    import json

    try:
        doc = json.loads(metadata.get("simulate_settings", "") or "{}")
    except (TypeError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _logged_sensor(metadata: dict) -> dict | None:
    s = _settings(metadata).get("angle_sensor")
    return s if isinstance(s, dict) else None


def _logged_effort(metadata: dict) -> dict | None:
    s = _settings(metadata).get("effort_sensor")
    return s if isinstance(s, dict) else None


@dataclass(frozen=True)
class SensorSpec:
    """The ``[sensors]`` table of a tuning file: the stated model uncertainty and the constraint variances."""

    model_torque: float  # σ_m, N m per motor (1σ): unmodelled friction level and ripple
    model_force: float  # N per axis (1σ) on the end effector: mass and unmodelled forces
    constraint_phi: float  # m⁴
    constraint_phi_dot: float  # m⁴/s²
    p0: Block4
    r_scale: float = 1.0  # factor on every R the sensors give (a fitted tuning's, `cdpr tune`)
    # the unknown torques carried as states (ekf.Disturbance): 1σ per motor, N m (0: disturbance_fraction of the
    # robot file's Coulomb level), and their correlation time (s); no disturbance when both give 0
    disturbance_torque: float = 0.0
    disturbance_fraction: float = 0.0
    disturbance_time: float = 0.1


@dataclass(frozen=True)
class Tunable:
    """A ``[sensors]`` value `cdpr tune` may fit: its unit, its search range (> 0: searched in log space) and the
    start when the file's value is 0 (no stated term)."""

    unit: str
    lower: float
    upper: float
    start_if_zero: float


#: the log-independent scalars of the sensors tuning that `cdpr tune` can fit (SensorSpec field → range);
#: every other value (the constraints' tightness, P0) is the file's
TUNABLE: dict[str, Tunable] = {
    "model_torque": Tunable("N m", 1e-5, 10.0, 1e-2),
    "model_force": Tunable("N", 1e-4, 1e3, 1e-1),
    "r_scale": Tunable("", 1e-3, 1e3, 1.0),
    "disturbance_torque": Tunable("N m", 1e-4, 10.0, 0.05),
    "disturbance_time": Tunable("s", 1e-3, 10.0, 0.1),
}
#: what `cdpr tune` fits unless told: Q's model uncertainty and R's scale. The end-effector force is left out: the
#: cable constraints remove most of what it adds to Q, so the logs hardly determine it (on the sample line log its
#: standard error is many orders of magnitude; --fit can still ask for it)
TUNED_BY_DEFAULT: tuple[str, ...] = ("model_torque", "r_scale")


def sensors_tuning(robot: Robot, dt: float, angles: AngleResolution, torque_noise: np.ndarray, effort_note: str,
                   spec: SensorSpec, name: str = "sensors") -> Tuning:
    """The tuning of the module docstring for a robot, a sample period and the sensors' description.

    Parameters
    ----------
    robot : the filter's model.
    dt : nominal sample period (s).
    angles : quantisation and noise of the angles.
    torque_noise : σ_τ per motor (N m).
    effort_note : where σ_τ came from.
    spec : stated model uncertainty and constraint variances.
    name : the tuning's name.
    """
    r_var = spec.r_scale * (angles.step**2 / 12.0 + angles.noise**2)
    r_var = np.where(r_var > 0, r_var, 1e-12)  # an unquantised noiseless channel: a tiny floor, not zero
    sig_t = np.sqrt(np.max(torque_noise) ** 2 + spec.model_torque**2)
    J = float(np.max(robot.motor_inertia))
    rr = float(np.mean(robot.winch_radius))
    J_eff = J + rr**2 * robot.mass
    a_theta = sig_t / J_eff
    a_p = np.hypot(rr * a_theta, spec.model_force / robot.mass)
    q = Block4(pd=(dt * a_p) ** 2, thetad=(dt * a_theta) ** 2, p=(0.5 * dt**2 * a_p) ** 2,
               theta=(0.5 * dt**2 * a_theta) ** 2)
    scaled = f", × {spec.r_scale:.4g} (fitted)" if spec.r_scale != 1.0 else ""
    notes = (f"R from the angle quantisation Δ²/12 (+ noise²){scaled}: {angles.source}",
             f"Q from the effort noise ({effort_note}: σ_τ ≤ {np.max(torque_noise):.3g} N m) and the stated model "
             f"uncertainty {spec.model_torque:g} N m per motor, {spec.model_force:g} N on the end effector")
    r_out: float | tuple[float, ...] = float(r_var[0]) if np.all(r_var == r_var[0]) else tuple(map(float, r_var))
    quant = tuple(map(float, angles.step)) if np.any(angles.step > 0) else None
    dist = disturbance_prior(robot, spec)
    resolution = cable_resolution(robot, angles)
    if dist is not None and resolution > DISTURBANCE_RESOLUTION_M and spec.disturbance_torque == 0:  # a default prior
        notes += (f"no {DISTURBANCE_NOTE}: the angles resolve {resolution * 1e3:.3g} mm of cable, coarser than "
                  f"{DISTURBANCE_RESOLUTION_M * 1e3:g} mm (set disturbance_torque to carry them)",)
        dist = None
    if dist is not None:
        lo, hi = min(dist.sigma), max(dist.sigma)
        level = f"{lo:.3g}" if f"{lo:.3g}" == f"{hi:.3g}" else f"{lo:.3g}–{hi:.3g}"
        notes += (f"{DISTURBANCE_NOTE}: 1σ {level} N m per motor, correlation time {dist.tau_c:g} s",)
    return Tuning(q=q, r=r_out, p0=spec.p0, name=name,
                  constraints=Constraints(spec.constraint_phi, spec.constraint_phi_dot), notes=notes,
                  quant_step=quant, quant_var=tuple(map(float, spec.r_scale * angles.step**2 / 12.0)),
                  disturbance=dist,
                  torque_sigma=tuple(map(float, np.sqrt(np.broadcast_to(torque_noise, (robot.n,)) ** 2
                                                        + spec.model_torque**2))))


DISTURBANCE_NOTE = "disturbance torques as states"
# The default prior is carried only where the angles resolve the cables finely: on the 8-cable frame of the tests
# (all motors, Coulomb compensation) it took position RMS from 4 to 1 µm and x's 2σ coverage from 0.38 to 0.87 with
# 16-bit resolvers (6 µm of cable, step or noise), but x's from 0.05 to 0.22 mm with 600 count/rev encoders (0.38 mm a
# step), whose rounding it cannot tell from an unknown torque (benchmarks/RESULTS.md, "Disturbance torques")
DISTURBANCE_RESOLUTION_M = 50e-6


def cable_resolution(robot: Robot, angles: AngleResolution) -> float:
    """The coarsest motor's reading resolution in cable length (m): max(Δ, √12 σ) × r, a step or its noise's width."""
    width = np.maximum(angles.step, np.sqrt(12.0) * angles.noise)
    return float(np.max(width * robot.winch_radius))


def without_disturbance(tuning: Tuning, why: str) -> Tuning:
    """``tuning`` with no disturbance torques, its notes saying ``why``."""
    notes = tuple(n for n in tuning.notes if not n.startswith(DISTURBANCE_NOTE))
    return replace(tuning, disturbance=None, notes=(*notes, f"no {DISTURBANCE_NOTE}: {why}"))


def disturbance_prior(robot: Robot, spec: SensorSpec) -> Disturbance | None:
    """The disturbance torques' prior: ``disturbance_torque`` N m on every motor, else ``disturbance_fraction`` of
    each motor's Coulomb level in the robot file (whether or not ``--friction-comp`` subtracts its model: what that
    model misses, or the whole of it); None when that is 0 everywhere."""
    if spec.disturbance_torque > 0:
        sigma = np.full(robot.n, spec.disturbance_torque)
    else:
        sigma = spec.disturbance_fraction * np.asarray(robot.coulomb_friction, dtype=float)
    if not np.any(sigma > 0):
        return None
    return Disturbance(sigma=tuple(map(float, sigma)), tau_c=float(spec.disturbance_time))
