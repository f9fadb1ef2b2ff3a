"""Wiring checks before estimating: a log's angles and efforts against the robot's geometry and statics.

The commonest mistakes on a new robot — a motor's angle sign flipped, two motors swapped, an angle
offset by whole turns, a frozen encoder, a current's sign flipped — each leave a signature that the
log itself shows, without any filter:

* with more cables than degrees of freedom the cable lengths ``l = l0 + r θ`` (eq 3) over-determine
  the position, so the least-squares forward kinematics leaves a residual ``l_i − |p − a_i|``; an
  error in one motor's angle makes it large, and the repair that brings it back to the noise floor
  names the motor and the fix (:func:`kinematic_suspicions`);
* a frozen encoder holds one value while the cables of the other motors say its length is changing
  (:func:`frozen_encoders`);
* a cable can only pull, so the holding torque ``τ_i = −r_i T_i`` (model: ``J θ̈ = τ + r T``) of a
  suspended robot is negative: a motor whose torque is positive over most of the log has its
  current (or torque) sign flipped (:func:`effort_sign_suspicions`).

Every function returns :class:`Suspicion` records with the evidence (residual before → after, in m)
and the fix; whether to refuse is the caller's.

A rigid platform (:class:`~cdpr_cli.core.mechanics.rigid.RigidRobot`) takes the same kinematic checks with its
all-cable least-squares FK over the pose (:func:`cdpr_cli.core.kinematics.rigid.fit`; more cables than its 3 or 6
degrees of freedom), and a stricter effort-sign check (:func:`effort_sign_suspicions`). The force-balance checks
(:func:`statics_swaps`, :func:`symmetric_swaps`, the balance that tells mirrored repairs apart) are the point
mass's statics and are not run on a rigid platform: repairs that fit alike are named together.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np

from cdpr_cli.core.estimators.ekf import coulomb_torque
from cdpr_cli.core.kinematics import rigid as rk
from cdpr_cli.core.kinematics.fk import forward_kinematics
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.core.mechanics.robot import Robot

MAX_SAMPLES = 2000  # the kinematic tests look at this many samples, evenly spread over the log
RESIDUAL_FLOOR_M = 0.005  # an RMS FK residual below this is encoder noise and calibration, not wiring
IMPROVEMENT = 20.0  # a repair must shrink the residual this many times, to at most RESIDUAL_FLOOR_M
FROZEN_MOTION_M = 0.02  # a stuck angle while the other cables move its length by more than this
FROZEN_MIN_SAMPLES = 50
TENSION_MIN_FRACTION = 0.8  # a motor pulling the wrong way on more than this share of the log
TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Suspicion:
    """One wiring mistake the log shows: which motors (1-based), the evidence, and the fix."""

    kind: str  # angle_sign | swap | turns | frozen | effort_sign | ambiguous
    motors: tuple[int, ...]
    before_m: float | None  # RMS residual (m) as configured
    after_m: float | None  # RMS residual (m) with the fix
    detail: str  # evidence and fix in words
    # kind "ambiguous": every repair that fits the log alike, as (kind, motors): a symmetry of the frame makes
    # them indistinguishable, so the log cannot tell which mistake was made (``motors`` is all of theirs)
    candidates: tuple[tuple[str, tuple[int, ...]], ...] = ()


def _subset(robot: Robot, idx: list[int]) -> Robot:
    """The robot made of cables ``idx`` only (for forward kinematics from a subset)."""
    sel = np.asarray(idx)
    kt = None if robot.torque_constant is None else robot.torque_constant[sel]
    return replace(robot, exit_points=robot.exit_points[sel], winch_radius=robot.winch_radius[sel],
                   motor_inertia=robot.motor_inertia[sel], l0=robot.l0[sel], torque_constant=kt,
                   coulomb_friction=robot.coulomb_friction[sel], viscous_friction=robot.viscous_friction[sel],
                   motor_names=tuple(robot.motor_names[i] for i in idx), angle_sign=robot.angle_sign[sel],
                   angle_offset=robot.angle_offset[sel], coulomb_ripple=robot.coulomb_ripple[sel],
                   cogging_periods=robot.cogging_periods[sel], cogging_phase=robot.cogging_phase[sel],
                   pulleys=None if robot.pulleys is None else robot.pulleys.subset(sel))


def _cables(robot: Robot | RigidRobot) -> Robot:
    """The winches and motors of a robot: a rigid platform's ``cables``, or the point-mass robot itself."""
    return robot.cables if isinstance(robot, RigidRobot) else robot


def _dof(robot: Robot | RigidRobot) -> int:
    """The degrees of freedom the cables' lengths fix: the platform's (3 planar, 6 spatial), a point mass's 3."""
    return robot.dof if isinstance(robot, RigidRobot) else 3


def _length_from_others(robot: Robot | RigidRobot, th: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Cable i's length (N,) at the FK of the other cables' lengths (angles ``th`` (N, n), all finite), and the
    FK's flags (N,)."""
    others = [k for k in range(robot.n) if k != i]
    if isinstance(robot, RigidRobot):
        l = robot.cables.cable_lengths(th)
        pos, rot = rk.fit(robot, l, cables=tuple(others))
        model = rk.lengths(robot, pos, rot)
        res = np.sqrt(np.mean((model - l)[:, others] ** 2, axis=1))
        return model[:, i], ~(res <= rk.FLAG_RESIDUAL)
    sub = _subset(robot, others)
    sol = forward_kinematics(sub, sub.cable_lengths(th[:, others]))
    return np.linalg.norm(sol.p - robot.exit_points[i], axis=1), sol.flagged


def sample_rows(n_samples: int, limit: int = MAX_SAMPLES) -> np.ndarray:
    """Indices of at most ``limit`` samples spread evenly over the log."""
    return np.unique(np.linspace(0, n_samples - 1, min(n_samples, limit)).round().astype(int))


def fk_residual(robot: Robot | RigidRobot, lengths: np.ndarray) -> float:
    """RMS over samples and cables of ``l_i − |p − a_i|`` at the least-squares position (m); samples with a
    missing length are left out. Needs more cables than 3 (else it is 0 by construction). A rigid platform: the
    residual of its all-cable least-squares pose (more cables than its degrees of freedom)."""
    ok = np.all(np.isfinite(lengths), axis=1)
    if not ok.any():
        return float("nan")
    lengths = lengths[ok]
    if isinstance(robot, RigidRobot):
        r = lengths - rk.lengths(robot, *rk.fit(robot, lengths))
        return float(np.sqrt(np.nanmean(r**2))) if np.isfinite(r).any() else float("nan")
    sol = forward_kinematics(robot, lengths)
    d = np.linalg.norm(sol.p[:, None, :] - robot.exit_points[None, :, :], axis=2)
    r = lengths - d
    return float(np.sqrt(np.nanmean(r**2)))


def kinematic_suspicions(robot: Robot | RigidRobot, theta: np.ndarray, effort: np.ndarray | None = None,
                         effort_kind: str = "torque", t: np.ndarray | None = None) -> list[Suspicion]:
    """Angle-sign, swap and whole-turn suspicions from the FK residual (``theta``: calibrated angles,
    (N, n) rad; needs n > 3 cables). Each repair is tried alone; the best one that brings the residual
    down :data:`IMPROVEMENT` times to the noise floor is reported (none when the log fits as it is).
    Repairs that fit alike are told apart by the force balance (quasi-static, and dynamic with the times
    ``t``); those it cannot tell apart are named together (kind ``ambiguous``). A rigid platform: n > its degrees
    of freedom, and no force balance (module docstring)."""
    n, cab = robot.n, _cables(robot)
    if n <= _dof(robot):
        return []
    if isinstance(robot, RigidRobot):
        effort = None
    th = theta[sample_rows(theta.shape[0])]
    before = fk_residual(robot, cab.cable_lengths(th))
    if not before > RESIDUAL_FLOOR_M:
        return []
    trials: list[tuple[float, Suspicion]] = []
    names = cab.motor_names

    def trial(kind: str, motors: tuple[int, ...], fixed: np.ndarray, words: str) -> None:
        after = fk_residual(robot, cab.cable_lengths(fixed))
        if np.isfinite(after):
            trials.append((after, Suspicion(kind, motors, before, after, words), fixed))

    for i in range(n):
        fixed = th.copy()
        fixed[:, i] = -fixed[:, i]
        new_sign = int(-cab.angle_sign[i])
        trial("angle_sign", (i + 1,), fixed, f"motor {i + 1} ({names[i]}) looks sign-flipped: residual "
              f"{_m(before)} → {_m(None)} with angle_sign = {new_sign} in the robot file (cable[{i + 1}])")
    for i, j in itertools.combinations(range(n), 2):
        fixed = th.copy()
        fixed[:, [i, j]] = fixed[:, [j, i]]
        trial("swap", (i + 1, j + 1), fixed, f"motors {i + 1} and {j + 1} ({names[i]}, {names[j]}) look swapped: "
              f"residual {_m(before)} → {_m(None)} with their angles exchanged; fix the wiring or the log's "
              f"motor order (or exchange cable[{i + 1}] and cable[{j + 1}] in the robot file)")
    for i in range(n):
        if n - 1 < _dof(robot):
            continue
        ok = np.all(np.isfinite(th), axis=1)
        pred, _ = _length_from_others(robot, th[ok], i)
        turns = float(np.nanmedian(pred - cab.cable_lengths(th[ok])[:, i])) / (TWO_PI * cab.winch_radius[i])
        if not np.isfinite(turns):  # (the others' FK found no pose: a rigid platform's Gauss–Newton)
            continue
        k = int(round(turns))
        if k == 0 or abs(turns - k) > 0.25:
            continue
        fixed = th.copy()
        fixed[:, i] += TWO_PI * k
        offset = float(cab.angle_offset[i] - cab.angle_sign[i] * TWO_PI * k)
        trial("turns", (i + 1,), fixed, f"motor {i + 1} ({names[i]}) looks offset by {-k:+d} whole turn(s): "
              f"residual {_m(before)} → {_m(None)} with angle_offset = {offset:.6g} rad in the robot file "
              f"(cable[{i + 1}])")
    if not trials:
        return []
    least = min(x[0] for x in trials)
    if not (least <= RESIDUAL_FLOOR_M and least * IMPROVEMENT <= before):
        return []
    # Repairs that fit equally well are mirror images (on a rectangle, exchanging motors 1, 2 or 3, 4 gives
    # consistent lengths alike): the one whose positions the held tensions carry is the real one — unless the
    # tensions carry both alike (the efforts were exchanged with the angles: the mirrored log is as consistent
    # as the real one), when the log cannot tell which and every candidate is named.
    fits = [x for x in trials if x[0] <= max(2.0 * least, least + 1e-4)]
    if len(fits) > 1 and effort is not None:
        ten = _holding_tensions(robot, effort[sample_rows(theta.shape[0])], effort_kind)
        dyn = None if t is None else (t, theta, effort, effort_kind)
        scored = sorted(((_repair_balance(robot, s, fixed, ten, dyn), after, s) for after, s, fixed in fits),
                        key=lambda x: x[0])
        alike = [x for x in scored if x[0] <= AMBIGUOUS_RATIO * scored[0][0]]
        if len(alike) > 1:
            return [_ambiguous(robot, [(after, s) for _, after, s in alike], before,
                               scored[0][0] if np.isfinite(scored[0][0]) else None)]
        fits = [(after, s, None) for _, after, s in scored]
    elif len(fits) > 1:
        return [_ambiguous(robot, [(after, s) for after, s, _ in fits], before, None)]
    after, best, _ = fits[0]
    return [replace(best, detail=best.detail.replace(_m(None), _m(after)))]


AMBIGUOUS_RATIO = 1.5  # repairs whose force balances lie within this factor of the best fit the log alike


def _repair_balance(robot: Robot, s: Suspicion, fixed: np.ndarray, tension: np.ndarray,
                    dyn: tuple[np.ndarray, np.ndarray, np.ndarray, str] | None) -> float:
    """How well the held tensions carry the mass with a repair (``fixed``: the repaired sampled angles): the
    quasi-static :func:`force_residual`, and for a swap the better of the angles alone and of the angles with
    the efforts (a log whose motor order is wrong has both exchanged), each also in the dynamic balance
    (:func:`dynamic_residual`, ``dyn`` = the whole log's t, angles, efforts and effort kind), which the
    accelerations of a fast log need."""
    scores = [force_residual(robot, fixed, tension)]
    if s.kind == "swap":
        i, j = (m - 1 for m in s.motors)
        both = tension.copy()
        both[:, [i, j]] = both[:, [j, i]]
        scores.append(force_residual(robot, fixed, both))
        if dyn is not None:
            t, theta, effort, kind = dyn
            k = max(1, theta.shape[0] // DYNAMICS_SAMPLES)
            th, eff = theta[::k].copy(), effort[::k]
            th[:, [i, j]] = th[:, [j, i]]
            scores.append(dynamic_residual(robot, t[::k], th, eff, kind))
            eff = eff.copy()
            eff[:, [i, j]] = eff[:, [j, i]]
            scores.append(dynamic_residual(robot, t[::k], th, eff, kind))
    finite = [x for x in scores if np.isfinite(x)]
    return min(finite) if finite else float("inf")


_REPAIR_WORDS = {"swap": ("motors {0} and {1} ({2}, {3})", "swapped"),
                 "angle_sign": ("motor {0} ({1})", "sign-flipped"),
                 "turns": ("motor {0} ({1})", "offset by whole turns")}


def _ambiguous(robot: Robot | RigidRobot, fits: list[tuple[float, Suspicion]], before: float,
               balance: float | None) -> Suspicion:
    """One suspicion naming every repair of ``fits`` (residual after, suspicion): a frame symmetry makes them fit
    alike, so the log cannot tell which mistake it is."""
    fits = sorted(fits, key=lambda x: x[1].motors)
    words = [(_REPAIR_WORDS[s.kind][0].format(*s.motors, *(_cables(robot).motor_names[m - 1] for m in s.motors)),
              _REPAIR_WORDS[s.kind][1]) for _, s in fits]
    if len({w for _, w in words}) == 1:
        said = [" or ".join(who for who, _ in words) + f" look {words[0][1]}"]
    else:
        said = [f"{who} {what}" for who, what in words]
    worst = max(after for after, _ in fits)
    carried = "" if balance is None else f", the held tensions at {balance:.2g} of the weight"
    detail = (f"{' or '.join(said)}: each repair fits the log alike (residual {_m(before)} → at most {_m(worst)}"
              f"{carried}) — a symmetry of the frame mirrors one into the other, so the log cannot tell which; "
              "check the wiring of each (angles and efforts: the log's motor order), then fix the one that is wrong")
    motors = tuple(sorted({m for _, s in fits for m in s.motors}))
    return Suspicion("ambiguous", motors, before, worst, detail,
                     candidates=tuple((s.kind, s.motors) for _, s in fits))


def _m(x: float | None) -> str:
    if x is None:
        return "\0after\0"  # replaced once the residual after the fix is known
    return f"{x * 1e3:.3g} mm" if x < 0.1 else f"{x:.3g} m"


def _longest_run(values: np.ndarray) -> tuple[int, int]:
    """(start, length) of the longest run of exactly equal consecutive finite values."""
    v = np.asarray(values)
    same = np.isfinite(v[1:]) & (v[1:] == v[:-1])
    if not same.any():
        return 0, 1
    edges = np.diff(np.concatenate([[0], same.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k] - starts[k] + 1)


def frozen_encoders(robot: Robot | RigidRobot, t: np.ndarray, theta: np.ndarray) -> list[Suspicion]:
    """Motors whose angle holds one value over a stretch in which the other cables (at least three; a rigid
    platform: its degrees of freedom) say that its cable length changes by more than :data:`FROZEN_MOTION_M`."""
    n = robot.n
    out: list[Suspicion] = []
    if n <= _dof(robot):
        return out
    for i in range(n):
        start, length = _longest_run(theta[:, i])
        if length < FROZEN_MIN_SAMPLES:
            continue
        rows = np.arange(start, start + length)
        rows = rows[sample_rows(rows.size)]
        others = [k for k in range(n) if k != i]
        ok = np.all(np.isfinite(theta[rows][:, others]), axis=1)
        if ok.sum() < 2:
            continue
        th = theta[rows[ok]].copy()
        th[:, i] = 0.0  # (its own angle may be missing: the others' FK does not read it)
        pred, flagged = _length_from_others(robot, th, i)
        pred = pred[~flagged]
        if pred.size < 2:
            continue
        moved = float(np.ptp(pred))
        if moved > FROZEN_MOTION_M:
            out.append(Suspicion("frozen", (i + 1,), None, None,
                                 f"motor {i + 1} ({_cables(robot).motor_names[i]})'s encoder looks frozen: its "
                                 f"angle stays at "
                                 f"{theta[start, i]:.6g} rad over t={t[start]:.6g}–{t[start + length - 1]:.6g} s "
                                 f"while the other cables change its length by {moved * 1e3:.3g} mm; check the "
                                 f"encoder and its wiring, or leave it out with --sensors"))
    return out


def effort_sign_suspicions(robot: Robot | RigidRobot, effort: np.ndarray, effort_kind: str,
                           t: np.ndarray | None = None, theta: np.ndarray | None = None) -> list[Suspicion]:
    """Motors whose torque holds the cable the wrong way (positive: ``τ = −r T`` with ``T > 0``) on more
    than :data:`TENSION_MIN_FRACTION` of the samples while the others hold it the right way.

    A rigid platform (its times ``t`` and calibrated angles ``theta`` needed): its slack side holds the minimum
    tension, whose torque r T_min (5 N × 0.036 m = 0.18 N m on the test frames) is about the Coulomb friction, so a
    motor wired right pushes while it unwinds (a clean spatial8 log: motor 6 positive on 89 % of a stretch). A motor
    is named only when its torque is positive on that share both as logged and as the model's holding torque
    τ − J θ̈ − c θ̇ − F_C tanh(θ̇/ε) = −r T (:func:`_rigid_holding`; a clean log: ≤ 3.3 % of the samples); a
    flipped motor at low tension can pass unseen (its holding torque is then about its friction either way)."""
    if isinstance(robot, RigidRobot):
        if t is None or theta is None:
            return []
        cab = robot.cables
        if effort_kind == "current" and cab.torque_constant is None:
            return []  # currents without a torque constant: no torque to hold the motor equation against
        k = max(1, theta.shape[0] // DYNAMICS_SAMPLES)
        tau = effort[::k] * (cab.torque_constant if effort_kind == "current" else 1.0)
        hold = _rigid_holding(cab, t[::k], theta[::k], tau)
        ok = np.all(np.isfinite(hold), axis=1)
        robot = cab
        if ok.sum() < 10:
            return []
        pos = np.minimum(np.mean(tau[ok] > 0, axis=0), np.mean(hold[ok] > 0, axis=0))
    else:
        if robot.gravity <= 0:
            return []
        tau = effort[sample_rows(effort.shape[0], 20 * MAX_SAMPLES)] * (
            robot.torque_constant if effort_kind == "current" and robot.torque_constant is not None else 1.0)
        ok = np.all(np.isfinite(tau), axis=1)
        if ok.sum() < 10:
            return []
        pos = np.mean(tau[ok] > 0, axis=0)
    wrong = [i for i in range(robot.n) if pos[i] > TENSION_MIN_FRACTION]
    if not wrong or len(wrong) == robot.n:  # every motor positive: a convention, not one miswired motor
        if len(wrong) == robot.n:
            return [Suspicion("effort_sign", tuple(range(1, robot.n + 1)), None, None,
                              f"every motor's {effort_kind} is positive on most samples: cdpr's holding torques are "
                              f"negative (J θ̈ = τ + r T); negate the {effort_kind} channels (or the torque_constant "
                              f"signs are wrong)")]
        return []
    return [Suspicion("effort_sign", (i + 1,), None, None,
                      f"motor {i + 1} ({robot.motor_names[i]})'s {effort_kind} looks sign-flipped: it pushes the "
                      f"cable (positive) on {pos[i]:.0%} of the samples, where holding a hanging load is negative; "
                      f"negate that channel" + (" (or its torque_constant)" if effort_kind == "current" else ""))
            for i in wrong]


def _rigid_holding(cables: Robot, t: np.ndarray, theta: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """−r T (N, n) from the motor equation J θ̈ = τ + r T − c θ̇ − τ_C: τ − J θ̈ − c θ̇ − τ_C with θ̇, θ̈ by
    Savitzky–Golay derivatives of the angles (:data:`DYNAMICS_WINDOW` samples; NaN at the ends), τ_C eq 48's
    Coulomb term as the compensation has it (its cogging ripple too, when the robot file states one), ``tau`` the
    motor torques (N m) at the times ``t``."""
    if theta.shape[0] < 3 * DYNAMICS_WINDOW:
        return np.full(theta.shape, np.nan)
    dt = float(np.median(np.diff(t)))
    om, al = _savgol(theta, DYNAMICS_WINDOW, 1, dt), _savgol(theta, DYNAMICS_WINDOW, 2, dt)
    return (tau - cables.motor_inertia * al - cables.viscous_friction * om
            - coulomb_torque(cables, om, FRICTION_SPEED, theta_hat=theta))


def _holding_tensions(robot: Robot, effort: np.ndarray, effort_kind: str) -> np.ndarray:
    """T = −τ / r (N): the tension each motor's torque holds, quasi-statically (``J θ̈ = τ + r T``)."""
    kt = robot.torque_constant if effort_kind == "current" and robot.torque_constant is not None else 1.0
    return -(effort * kt) / robot.winch_radius


def force_residual(robot: Robot, theta: np.ndarray, tension: np.ndarray) -> float:
    """RMS over samples of |Σ T_i u_i − m g ẑ| / (m g): how far the held tensions are from carrying the
    mass at the FK position (accelerations, friction and noise stay well below 1)."""
    sol = forward_kinematics(robot, robot.cable_lengths(theta))
    ok = ~sol.flagged & np.all(np.isfinite(tension), axis=1)
    if ok.sum() < 10:
        return float("nan")
    d = robot.exit_points[None, :, :] - sol.p[ok][:, None, :]
    u = d / np.linalg.norm(d, axis=2, keepdims=True)
    f = np.einsum("ni,nij->nj", tension[ok], u)
    f[:, 2] -= robot.mass * robot.gravity
    return float(np.sqrt(np.mean(np.sum(f**2, axis=1)))) / (robot.mass * robot.gravity)


STATICS_FLOOR = 0.3  # a force residual below this share of the weight is noise, friction and dynamics left out
STATICS_IMPROVEMENT = 3.0
DYNAMICS_SAMPLES = 4000  # the dynamic balance is taken on every k-th sample, k = N // this
DYNAMICS_WINDOW = 21  # samples of that grid in the Savitzky–Golay derivatives
#: the fewest samples every check above can judge: a frozen run of FROZEN_MIN_SAMPLES, and three
#: Savitzky–Golay windows for the dynamic balance (one at each end is discarded); a shorter log passes
#: every check unseen, so an estimate refuses it
MIN_SAMPLES = max(FROZEN_MIN_SAMPLES, 3 * DYNAMICS_WINDOW)
FRICTION_SPEED = 0.05  # rad/s: the tanh width of the Coulomb friction (as eq 48's compensation)


def _savgol(y: np.ndarray, window: int, deriv: int, dt: float) -> np.ndarray:
    """Savitzky–Golay derivative (cubic over ``window`` samples) along axis 0, ends left as NaN: the
    least-squares polynomial's ``deriv``-th derivative at the window's centre (scipy.signal's, without
    importing it: 1-2 s of every estimate)."""
    h = window // 2
    x = np.arange(-h, h + 1, dtype=float)
    coef = np.linalg.pinv(np.vander(x, 4, increasing=True))[deriv] * math.factorial(deriv) / dt**deriv
    out = np.full(y.shape, np.nan)
    for j in range(y.shape[1]):
        out[h:-h, j] = np.convolve(y[:, j], coef[::-1], mode="valid")
    return out


def dynamic_residual(robot: Robot, t: np.ndarray, theta: np.ndarray, effort: np.ndarray,
                     effort_kind: str, window: int = DYNAMICS_WINDOW) -> float:
    """RMS of |Σ T_i u_i − m (g ẑ + p̈)| / (m g), the tensions from the motor equation
    ``T = (J θ̈ + c θ̇ + τ_c tanh(θ̇/ε) − τ) / r`` and p̈, θ̇, θ̈ by Savitzky–Golay derivatives (over ``window``
    samples) on an even grid: the balance of a log that moves fast (where the quasi-static one is dominated by
    the accelerations)."""
    k = max(1, theta.shape[0] // DYNAMICS_SAMPLES)
    th, eff = theta[::k], effort[::k]
    w = window
    if th.shape[0] < 3 * w or not np.all(np.isfinite(th)) or not np.all(np.isfinite(eff)):
        return float("nan")
    dt = float(np.median(np.diff(t))) * k
    sol = forward_kinematics(robot, robot.cable_lengths(th))
    acc = _savgol(sol.p, w, 2, dt)
    om, al = _savgol(th, w, 1, dt), _savgol(th, w, 2, dt)
    kt = robot.torque_constant if effort_kind == "current" and robot.torque_constant is not None else 1.0
    ten = (robot.motor_inertia * al + robot.viscous_friction * om
           + robot.coulomb_friction * np.tanh(om / FRICTION_SPEED) - eff * kt) / robot.winch_radius
    d = robot.exit_points[None, :, :] - sol.p[:, None, :]
    u = d / np.linalg.norm(d, axis=2, keepdims=True)
    f = np.einsum("ni,nij->nj", ten, u) - robot.mass * acc
    f[:, 2] -= robot.mass * robot.gravity
    ok = ~sol.flagged & np.all(np.isfinite(acc), axis=1)
    ok[:w], ok[-w:] = False, False
    if ok.sum() < 10:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(f[ok] ** 2, axis=1)))) / (robot.mass * robot.gravity)


def statics_swaps(robot: Robot, t: np.ndarray, theta: np.ndarray, effort: np.ndarray,
                  effort_kind: str) -> list[Suspicion]:
    """Two motors whose angles are exchanged, seen in the force balance: the tensions held by the motors
    carry the mass at the FK positions only with the pair put back. It sees what the FK residual cannot:
    on a rectangle of exit points l₁² + l₃² = l₂² + l₄² for every position (the British flag theorem),
    so exchanging the angles of a diagonal pair leaves every cable length consistent. Two balances are
    tried, the quasi-static one (slow logs, coarse encoders whose derivatives are noise) and the dynamic
    one (:func:`dynamic_residual`); either must fall below :data:`STATICS_FLOOR` with the pair put back."""
    if robot.gravity <= 0 or robot.mass <= 0:
        return []
    rows = sample_rows(theta.shape[0])
    ten = _holding_tensions(robot, effort[rows], effort_kind)
    k = max(1, theta.shape[0] // DYNAMICS_SAMPLES)  # the dynamic balance's grid, cut out once (an hour-long
    t_k, eff_k = t[::k], effort[::k]  # log's angles are not copied for every pair)

    def static(th: np.ndarray) -> float:
        return force_residual(robot, th, ten)

    def dynamic(th: np.ndarray) -> float:
        return dynamic_residual(robot, t_k, th, eff_k, effort_kind)

    names = robot.motor_names
    for balance, base in ((static, theta[rows]), (dynamic, theta[::k])):
        before = balance(base)
        if not before > STATICS_FLOOR:
            continue
        best = None
        for i, j in itertools.combinations(range(robot.n), 2):
            th = base.copy()
            th[:, [i, j]] = th[:, [j, i]]
            after = balance(th)
            if np.isfinite(after) and (best is None or after < best[0]):
                best = (after, i, j)
        if best is None or not (best[0] < STATICS_FLOOR and best[0] * STATICS_IMPROVEMENT < before):
            continue
        after, i, j = best
        return [Suspicion("swap", (i + 1, j + 1), None, None,
                          f"motors {i + 1} and {j + 1} ({names[i]}, {names[j]}) look swapped: the motors' tensions "
                          f"miss the {'weight' if balance is static else 'mass times acceleration'} by {before:.2g} "
                          f"of the weight at the FK positions, {after:.2g} with their angles exchanged; fix the "
                          "wiring or the log's motor order")]
    return []


SYMMETRIC_GAIN = 1.05  # a symmetric swap must balance the efforts this many times better than the log as it is


def _balance(robot: Robot, t_k: np.ndarray, parts: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
             effort_kind: str) -> float:
    """The better of the quasi-static (:func:`force_residual`) and the dynamic (:func:`dynamic_residual`) force
    balance of a log: the first holds on slow logs with coarse encoders, the second on fast ones. ``parts`` =
    the angles and efforts at :func:`sample_rows`, then on the dynamic balance's grid (times ``t_k``)."""
    th_rows, eff_rows, th_k, eff_k = parts
    scores = [force_residual(robot, th_rows, _holding_tensions(robot, eff_rows, effort_kind)),
              dynamic_residual(robot, t_k, th_k, eff_k, effort_kind)]
    finite = [x for x in scores if np.isfinite(x)]
    return min(finite) if finite else float("nan")


def symmetric_swaps(robot: Robot, t: np.ndarray, theta: np.ndarray, effort: np.ndarray,
                    effort_kind: str) -> Suspicion | None:
    """Pairs of motors whose angles exchanged (alone, or with the efforts: as if their exit points were exchanged
    in the robot file) leave every cable length consistent — a symmetry of the frame (on a rectangle
    l₁² + l₃² = l₂² + l₄², so the diagonal pairs) — and balance the weight better than the log as it is
    (:data:`SYMMETRIC_GAIN`). The wiring checks cannot refuse such a log by a margin (with the efforts, it is a
    consistent motion of a near-mirrored robot); when the innovations say the model does not fit, these pairs
    are the suspects. None when no pair qualifies (or the lengths are inconsistent as they are: the wiring
    checks' case); a ``swap`` for one pair, an ``ambiguous`` suspicion naming every pair when more fit alike."""
    if robot.n <= 3 or robot.gravity <= 0 or robot.mass <= 0 or theta.shape[0] < 2:
        return None
    rows = sample_rows(theta.shape[0])
    k = max(1, theta.shape[0] // DYNAMICS_SAMPLES)
    t_k, parts = t[::k], (theta[rows], effort[rows], theta[::k], effort[::k])  # (copies of a few thousand rows)
    fk_before = fk_residual(robot, robot.cable_lengths(parts[0]))
    before = _balance(robot, t_k, parts, effort_kind)
    if not (np.isfinite(before) and fk_before <= RESIDUAL_FLOOR_M):  # (inconsistent lengths: the wiring checks')
        return None
    found = []
    for i, j in itertools.combinations(range(robot.n), 2):
        swapped = tuple(a.copy() for a in parts)
        for a in swapped:
            a[:, [i, j]] = a[:, [j, i]]
        fk = fk_residual(robot, robot.cable_lengths(swapped[0]))
        if not fk <= RESIDUAL_FLOOR_M:
            continue
        both = _balance(robot, t_k, swapped, effort_kind)
        alone = _balance(robot, t_k, (swapped[0], parts[1], swapped[2], parts[3]), effort_kind)
        after, what = min((both, "angles with efforts"), (alone, "angles alone"), key=lambda x: x[0])
        if after * SYMMETRIC_GAIN < before:
            found.append((after, i, j, what))
    if not found:
        return None
    found.sort()
    after = found[0][0]
    alike = sorted((x for x in found if x[0] <= AMBIGUOUS_RATIO * after), key=lambda x: x[1:3])
    names = robot.motor_names
    who = " or ".join(f"motors {i + 1} and {j + 1} ({names[i]}, {names[j]})" for _, i, j, _ in alike)
    what = {w for *_, w in alike}
    how = ("angles with efforts: the log's motor order, or the exit points in the robot file" if what == {
        "angles with efforts"} else "their angles: the encoder wiring" if what == {"angles alone"} else
        "angles, or angles with efforts")
    either = "either pair" if len(alike) > 1 else "them"
    detail = (f"{who} may be exchanged ({how}): the efforts balance the weight better with {either} exchanged "
              f"({before:.3g} → {after:.3g} of it), and the cable lengths stay consistent either way (a symmetry of "
              "the frame: only the force balance and the innovations show it)"
              + ("; the log cannot tell which pair" if len(alike) > 1 else ""))
    motors = tuple(sorted({m + 1 for _, i, j, _ in alike for m in (i, j)}))
    if len(alike) == 1:
        return Suspicion("swap", motors, None, None, detail)
    return Suspicion("ambiguous", motors, None, None, detail,
                     candidates=tuple(("swap", (i + 1, j + 1)) for _, i, j, _ in alike))


FRICTION_WINDOW_S = 0.1  # the derivatives of the friction test span at least this long (coarse encoders)
FRICTION_GAIN = 1.5  # the stated friction must change the dynamic balance this many times to count as seen


def friction_seen(robot: Robot, t: np.ndarray, theta: np.ndarray, effort: np.ndarray,
                  effort_kind: str) -> bool | None:
    """Whether the log shows the robot file's Coulomb friction: the dynamic balance (:func:`dynamic_residual`,
    derivatives over at least :data:`FRICTION_WINDOW_S`) with the stated friction against without it. True: it
    fits :data:`FRICTION_GAIN` times better with it; False: as many times better without; None: the log cannot
    tell (no friction stated, too short, or no clear difference)."""
    if not np.any(robot.coulomb_friction > 0) or robot.gravity <= 0 or robot.mass <= 0 or theta.shape[0] < 2:
        return None
    k = max(1, theta.shape[0] // DYNAMICS_SAMPLES)
    dt = float(np.median(np.diff(t[::k])))
    if not (np.isfinite(dt) and dt > 0):
        return None
    w = max(DYNAMICS_WINDOW, 2 * int(FRICTION_WINDOW_S / dt / 2) + 1)
    args = (t[::k], theta[::k], effort[::k], effort_kind)
    with_ = dynamic_residual(robot, *args, window=w)
    without = dynamic_residual(replace(robot, coulomb_friction=np.zeros(robot.n)), *args, window=w)
    if not (np.isfinite(with_) and np.isfinite(without)):
        return None
    if with_ * FRICTION_GAIN < without:
        return True
    if without * FRICTION_GAIN < with_:
        return False
    return None


def suspicions(robot: Robot | RigidRobot, t: np.ndarray, theta: np.ndarray, effort: np.ndarray,
               effort_kind: str) -> list[Suspicion]:
    """Every wiring suspicion of a log (calibrated angles ``theta``), most telling first (a rigid platform: no
    force-balance checks, module docstring)."""
    out = frozen_encoders(robot, t, theta)
    if not out:  # a frozen motor spoils the residual of every repair
        out += kinematic_suspicions(robot, theta, effort, effort_kind, t)
    signs = effort_sign_suspicions(robot, effort, effort_kind, t, theta)
    # (a sign or a kinematic mistake spoils the force balance too)
    if not out and not signs and not isinstance(robot, RigidRobot):
        out += statics_swaps(robot, t, theta, effort, effort_kind)
    return out + signs


@dataclass
class NegativeTensions:
    """The longest stretch, per cable, over which an estimate's tension stays below zero (a cable
    cannot push: a long stretch means a model or wiring problem), accumulated part by part."""

    n: int

    def __post_init__(self) -> None:
        self.run_start = np.full(self.n, np.nan)  # time the current negative stretch began
        self.longest = np.zeros(self.n)
        self.where = np.full(self.n, np.nan)

    def add(self, t: np.ndarray, tension: np.ndarray) -> None:
        neg = np.asarray(tension) < 0
        for i in range(self.n):
            col = neg[:, i]
            if not col.any():
                self.run_start[i] = np.nan
                continue
            edges = np.diff(np.concatenate([[0], col.astype(np.int8), [0]]))
            starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
            t0 = np.nan
            for a, b in zip(starts, ends, strict=True):
                t0 = self.run_start[i] if a == 0 and np.isfinite(self.run_start[i]) else float(t[a])
                self._close(i, t0, float(t[b - 1]))
            self.run_start[i] = t0 if col[-1] else np.nan

    def _close(self, i: int, t0: float, t1: float) -> None:
        if t1 - t0 > self.longest[i]:
            self.longest[i], self.where[i] = t1 - t0, t0
