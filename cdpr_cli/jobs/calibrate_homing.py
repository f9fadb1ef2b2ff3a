"""Initial-pose self-calibration (`cdpr calibrate --homing`): the angle offsets (or l0) an incremental encoder loses at
power-on, and the pose the robot started from, from a homing motion.

An incremental encoder reads 0 at power-on wherever the robot stands, so a cable's length is l0 + r (φ − o)/s with
the offset o unknown: only the combination l0 − r o/s is, and it is what `calibrate --fit angle_offset` (or ``l0``)
fits with the exit points and radii held. Here: the samples of the homing window only (``T0:T1`` seconds from the
log's first sample, or ``auto``: the log's first motion, until the robot first rests for :data:`REST_S` after it
moved), the window's first sample always among the poses solved for, the offsets' prior made uninformative (the
start pose is unknown: :data:`UNKNOWN_M` of cable), and the start pose reported with its 1σ from the posterior
covariance (:func:`pose_sigma`: the poses' block of the inverse normal matrix, by the Schur complement).

Kinematic self-calibration needs more measured cables than the 3 coordinates of the position: with n = 3 every
set of offsets fits any motion exactly (each pose's three lengths place the mass somewhere), so it is refused.
Zoffoli, Idà & Carricato (Robotica 2025) calibrate underactuated platforms from equilibrium poses with cable
tensions or extra sensors; a point mass on 3 cables has no such redundancy in its angles.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.calibration.plan import candidate_poses
from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError, InputError

HOMING_GROUPS = ("l0", "angle_offset")
REST_S = 1.0  # s: the first motion ends where the robot first stays this long within REST_M of one pose
REST_M = 1e-3  # m of cable
UNKNOWN_M = 1.0  # m of cable: the prior 1σ of the homing groups (the start pose is unknown)
START_GRID = 6  # start poses tried per axis of the workspace for the first guess


def parse_homing(text: str | None) -> tuple[float, float] | str | None:
    """``--homing auto`` or ``T0:T1`` (seconds from the log's first sample; either side may be empty)."""
    if text is None:
        return None
    text = text.strip()
    if text == "auto":
        return "auto"
    parts = text.split(":")
    if len(parts) != 2:
        raise ConfigError(f"expected auto or T0:T1 (seconds from the log's start), got {text!r}", where="--homing")
    try:
        t0 = float(parts[0]) if parts[0].strip() else 0.0
        t1 = float(parts[1]) if parts[1].strip() else float("inf")
    except ValueError:
        raise ConfigError(f"expected auto or T0:T1 (seconds from the log's start), got {text!r}",
                          where="--homing") from None
    if not (np.isfinite(t0) and t0 >= 0 and t1 > t0) or np.isnan(t1):
        raise ConfigError(f"needs 0 ≤ T0 < T1, got {text!r}", where="--homing")
    return t0, t1


def check(robot: Robot, groups: tuple[str, ...], n_logs: int, reference: object) -> None:
    """Refuse a homing calibration that cannot work, each with its plain reason."""
    if n_logs != 1:
        raise ConfigError(f"{n_logs} logs with --homing", where="--homing",
                          hint="one log at a time: each power-on has its own offsets")
    if reference is not None:
        raise ConfigError("--homing is the self-calibration at start-up, from the angles alone", where="--homing",
                          hint="with a tracker, calibrate the whole log (--fit angle_offset)")
    if not any(g in groups for g in HOMING_GROUPS):
        raise ConfigError(f"--homing finds the angle offsets or l0; --fit asks for {', '.join(groups)}",
                          where="--fit", hint="--fit angle_offset (or l0)")
    if robot.n <= 3:
        raise ConfigError(f"initial-pose self-calibration needs more measured cables than the 3 coordinates of "
                          f"the position; robot {robot.name!r} has {robot.n}: any offsets fit its angles exactly "
                          "(each pose's lengths place the mass somewhere), so no motion determines them",
                          where="--homing", hint="home the robot at a known pose (against a stop), or give a "
                                                 "tracker's measurement with --reference and --fit angle_offset")


def priors(robot: Robot) -> dict:
    """The homing groups' prior 1σ: uninformative (:data:`UNKNOWN_M` of cable)."""
    return {"l0": UNKNOWN_M, "angle_offset": float(UNKNOWN_M / np.min(robot.winch_radius))}


def first_motion(t: np.ndarray, lengths: np.ndarray) -> float:
    """End (s, on ``t``'s clock) of the first motion: the first time, after some cable has moved REST_M from its
    start, from which every cable stays within REST_M for REST_S; the last sample's time if it never rests."""
    moved = np.flatnonzero(np.max(np.abs(lengths - lengths[0]), axis=1) > REST_M)
    if not moved.size:
        return float(t[-1])
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    w = max(int(round(REST_S / dt)), 1)
    # spread of each cable over the window [k, k + w): the centred filter's value at k + w // 2
    spread = np.max(maximum_filter1d(lengths, w, axis=0) - minimum_filter1d(lengths, w, axis=0), axis=1)
    still = np.zeros(t.size, dtype=bool)
    if t.size >= w:
        still[:t.size - w + 1] = spread[w // 2:t.size - w + 1 + w // 2] <= REST_M
    after = np.flatnonzero(still[moved[0]:])
    return float(t[moved[0] + after[0]]) if after.size else float(t[-1])


def window(t: np.ndarray, lengths: np.ndarray, homing: tuple[float, float] | str, where: str) -> np.ndarray:
    """The sample indices of the homing window (its first sample first)."""
    start = float(t[0])
    t0, t1 = (0.0, first_motion(t, lengths) - start) if homing == "auto" else homing
    idx = np.flatnonzero((t >= start + t0 - 1e-9) & (t <= start + t1 + 1e-9))
    if idx.size < 2:
        raise InputError(f"the homing window {t0:g} to {t1:g} s holds {idx.size} sample(s) of the log's "
                         f"{t[-1] - start:.6g} s", path=where, where="--homing")
    return idx


def initial_guess(robot: Robot, geometry: cal.Geometry, phi: np.ndarray, groups: tuple[str, ...]
                  ) -> tuple[cal.Geometry, np.ndarray]:
    """A first geometry and poses for the solver: the offsets can be metres of cable off, and from the nominal
    ones the solve may settle on poses mirrored through the exit points. Each start pose s of a coarse grid of the
    workspace (:func:`cdpr_cli.core.calibration.plan.candidate_poses`) puts the first sample at s (every length
    shifted by c = ‖s − a‖ − l(φ_0)); the s whose shifted lengths the all-cable FK fits best (RMS of
    ‖p − a‖ − l) gives the shifts, taken into l0 or (l0 held) the offsets: o − s_i c_i / r_i."""
    starts = candidate_poses(robot, per_axis=START_GRID)
    if not starts.size:
        starts = robot.home[None]
    lengths = geometry.lengths(phi)  # (K, n)
    c = np.linalg.norm(starts[:, None, :] - geometry.exit_points[None], axis=2) - lengths[0]  # (S, n)
    shifted = (lengths[None] + c[:, None, :]).reshape(-1, robot.n)
    fk = K.forward_kinematics(robot, shifted)
    res = np.linalg.norm(fk.p[:, None, :] - geometry.exit_points[None], axis=2) - shifted
    res[fk.flagged] = np.inf
    score = np.sqrt(np.mean(res.reshape(len(starts), -1, robot.n) ** 2, axis=(1, 2)))
    best = int(np.argmin(np.where(np.isfinite(score), score, np.inf)))
    shift = c[best]
    if "l0" in groups:
        geo = cal.Geometry(geometry.exit_points, geometry.l0 + shift, geometry.winch_radius, geometry.angle_offset,
                           geometry.angle_sign)
    else:
        geo = cal.Geometry(geometry.exit_points, geometry.l0, geometry.winch_radius,
                           geometry.angle_offset - geometry.angle_sign * shift / geometry.winch_radius,
                           geometry.angle_sign)
    p0 = fk.p.reshape(len(starts), -1, 3)[best].copy()
    bad = ~np.isfinite(p0).all(axis=1) | fk.flagged.reshape(len(starts), -1)[best]
    p0[bad] = starts[best]
    return geo, p0


def pose_sigma(sol: cal.Solution, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The fitted position of pose ``k`` (3,) and its covariance (3, 3) m², data and prior: the pose's block of
    the inverse of the arrow-shaped normal matrix, G_k⁻¹ + (G_k⁻¹H_k) S⁻¹ (G_k⁻¹H_k)ᵀ, S the Schur complement
    with the prior (the identifiability's covariance)."""
    lay = sol.layout
    Ak, Bk = cal._pose_blocks(lay, sol.x, sol.sigma_length, sol.sigma_ref)
    _, GH = cal._schur(Ak, Bk)
    G_inv = np.linalg.inv(Ak[k].T @ Ak[k])
    C = G_inv + GH[k] @ sol.ident.covariance @ GH[k].T
    u = lay.units[3 * k:3 * k + 3]
    return sol.positions[k].copy(), C * np.outer(u, u)


def report(sol: cal.Solution, k: int, t_start: float, window_s: tuple[float, float]) -> dict:
    """The ``homing`` block of the metrics: the window, the start pose and its 1σ."""
    p, C = pose_sigma(sol, k)
    return {"window_s": [float(window_s[0]), float(window_s[1])], "t_start_s": float(t_start),
            "start_pose": [float(v) for v in p], "start_pose_sigma": [float(v) for v in np.sqrt(np.diag(C))],
            "start_pose_covariance": C.tolist()}
