"""Forward kinematics of a rigid platform on n cables, its schemes and its σ band (issue 25 item 4).

The pose of the platform frame (position p and rotation R, or φ in the plane) is the least-squares solution of
``l_i = ‖p + R b_i − a_i‖`` over the chosen cables (DESIGN.md "Rigid platforms"), by Gauss–Newton on the
increment (δp, δφ) with R ← exp([δφ]×) R. A length's row of the Jacobian is ``[u_iᵀ, (R b_i × u_i)ᵀ]``
(u_i the unit vector from the exit point to the attachment); in the plane ``[u_iᵀ, u_i · S R b_i]``.

Warm starts keep it on the log's own branch (a minimal scheme has several assembly modes) without a Python loop
per sample: the samples where the lengths have moved 2 cm since the last such one (:func:`coarse_samples`) are
solved one after another, each from the one before, and every other sample from the latest of them, all at once;
a sample that does not converge so is solved again from the sample before it.

Schemes: the all-cable solution and every subset of DOF cables whose Jacobian, with the rotation columns scaled
by the platform's size (so a radian and a metre of attachment motion weigh alike), has κ ≤ ``MAX_CONDITION`` at
the representative pose; the others are skipped and named with their κ. The band is the schemes' per-sample
spread (population standard deviation) about their mean, per position axis and per axis of the rotation vector
that takes the reference scheme's rotation to each scheme's, averaged over the samples no scheme flags (paper §5.2
for the point mass, :func:`cdpr_cli.core.kinematics.fk.sigma_band`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from cdpr_cli.core.kinematics.fk import MAX_CONDITION, condition_number, scheme_name
from cdpr_cli.core.mechanics import rigid as rg

GN_MAX_ITER = 30
GN_TOL = 1e-12  # m (and rad × the platform's size): Gauss–Newton stops when no sample's step is larger
FLAG_RESIDUAL = 1e-3  # m: an RMS length residual above this is no solution of these lengths
COARSE = 256  # samples: the longest stretch between two samples solved one after another
COARSE_STEP_M = 0.02  # m of cable: the most the lengths move between them
_CHUNK = 1 << 15


# ---------------------------------------------------------------------------------------------------------------
# lengths and their Jacobian


def _rotated(robot: rg.RigidRobot, rot: np.ndarray) -> np.ndarray:
    """R b_i (..., n, dim) for rotation coordinates ``rot`` (..., 4) or (..., 1)."""
    b = robot.platform.attachments
    if robot.kind == "spatial":
        return np.einsum("...jk,ik->...ij", rg.quat_to_matrix(rot), b)
    c, s = np.cos(rot[..., 0])[..., None], np.sin(rot[..., 0])[..., None]
    return np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], axis=-1)


def lengths(robot: rg.RigidRobot, position: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Cable lengths ‖p + R b_i − a_i‖ (..., n) of platform-frame poses (inverse kinematics, eq 2)."""
    d = np.asarray(position, float)[..., None, :] + _rotated(robot, np.asarray(rot, float)) - robot.exits
    return np.linalg.norm(d, axis=-1)


def length_jacobian(robot: rg.RigidRobot, position: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """∂l/∂(δp, δφ) (..., n, dof): rows [u_iᵀ, (R b_i × u_i)ᵀ] (spatial, δφ a world rotation vector) or
    [u_iᵀ, u_i · S R b_i] (planar)."""
    s = _rotated(robot, np.asarray(rot, float))
    d = np.asarray(position, float)[..., None, :] + s - robot.exits
    u = d / np.linalg.norm(d, axis=-1, keepdims=True)
    if robot.kind == "spatial":
        return np.concatenate([u, np.cross(s, u)], axis=-1)
    return np.concatenate([u, (u[..., 1] * s[..., 0] - u[..., 0] * s[..., 1])[..., None]], axis=-1)


def size(robot: rg.RigidRobot) -> float:
    """The platform's size: the largest distance of an attachment point from the frame's origin (m; 1 if 0)."""
    r = float(np.max(np.linalg.norm(robot.platform.attachments, axis=1)))
    return r if r > 0 else 1.0


def _retract(robot: rg.RigidRobot, position: np.ndarray, rot: np.ndarray, step: np.ndarray):
    dim = robot.platform.dim
    p = position + step[..., :dim]
    if robot.kind == "spatial":
        e = rg.quat_multiply(rg.quat_exp(step[..., dim:]), rot)
        return p, e / np.linalg.norm(e, axis=-1, keepdims=True)
    return p, rot + step[..., dim:]


def _gauss_newton(robot: rg.RigidRobot, l: np.ndarray, cables: np.ndarray, position: np.ndarray,
                  rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss–Newton from (position, rot) for every row of ``l`` (m, n) at once, over ``cables``; returns the
    pose and whether each row converged."""
    L = size(robot)
    scale = np.ones(robot.dof)
    scale[robot.platform.dim:] = L  # δφ in units of attachment motion: a well-scaled normal matrix
    done = np.zeros(l.shape[0], dtype=bool)
    lm = l[:, cables]
    for _ in range(GN_MAX_ITER):
        J = length_jacobian(robot, position, rot)[:, cables] / scale
        r = lengths(robot, position, rot)[:, cables] - lm
        JtJ = np.einsum("mij,mik->mjk", J, J)
        g = np.einsum("mij,mi->mj", J, r)
        ok = np.isfinite(JtJ).all(axis=(1, 2)) & np.isfinite(g).all(axis=1)
        JtJ[~ok], g[~ok] = np.eye(robot.dof), 0.0
        try:
            step = -np.linalg.solve(JtJ, g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular row: solve one by one, least squares
            step = np.stack([-np.linalg.lstsq(A, b, rcond=None)[0] for A, b in zip(JtJ, g, strict=True)])
        step[~ok] = np.nan
        big = ~(np.max(np.abs(step), axis=1) <= GN_TOL)
        position, rot = _retract(robot, position, rot, np.where(big[:, None], step / scale, 0.0))
        done = ~big
        if done.all():
            break
    return position, rot, done & np.isfinite(position).all(axis=1)


@dataclass(frozen=True, eq=False)
class PoseSolution:
    """Platform-frame poses from one scheme: ``position`` (N, dim) m, ``rotation`` (N, 4) unit Euler parameters
    (spatial) or (N, 1) φ rad (planar), the RMS length residual (N,) m, and the per-sample flags."""

    name: str
    cables: tuple[int, ...]
    position: np.ndarray
    rotation: np.ndarray
    residual: np.ndarray
    flagged: np.ndarray  # (N,) bool: a missing length, no convergence, or a residual above FLAG_RESIDUAL


def home_pose(robot: rg.RigidRobot) -> tuple[np.ndarray, np.ndarray]:
    """The robot file's home position of the platform frame, level (identity orientation): where FK starts."""
    p = np.asarray(robot.cables.home, float)[: robot.platform.dim]
    return p, (np.array([1.0, 0.0, 0.0, 0.0]) if robot.kind == "spatial" else np.zeros(1))


def fit(robot: rg.RigidRobot, l: np.ndarray, cables: tuple[int, ...] | None = None
        ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares poses (position (N, dim), rotation (N, 4) or (N, 1)) of lengths ``l`` (N, n) over ``cables``,
    Gauss–Newton from the home pose for every row at once, the last iterate kept where it has not converged (NaN
    where it failed): the wiring checks' residual of lengths that may fit no pose
    (:mod:`cdpr_cli.core.checks.wiring`), where :func:`solve`'s sample-by-sample retries cost a minute."""
    l = np.atleast_2d(np.asarray(l, dtype=float))
    sel = np.arange(robot.n) if cables is None else np.asarray(cables, dtype=int)
    p0, e0 = home_pose(robot)
    N = l.shape[0]
    p, e, _ = _gauss_newton(robot, l, sel, np.repeat(p0[None], N, axis=0), np.repeat(e0[None], N, axis=0))
    bad = ~np.isfinite(l[:, sel]).all(axis=1)
    p[bad], e[bad] = np.nan, np.nan
    return p, e


def solve(robot: rg.RigidRobot, l: np.ndarray, cables: tuple[int, ...] | None = None,
          start: tuple[np.ndarray, np.ndarray] | None = None, near: PoseSolution | None = None) -> PoseSolution:
    """The poses whose cable lengths best match ``l`` (N, n) over ``cables`` (0-based; all by default), warm
    started along the log from ``start`` (the robot's home, level, by default), or each sample from ``near``'s
    pose of it (another scheme's solution of the same lengths: the minimal schemes from the all-cable one)."""
    l = np.atleast_2d(np.asarray(l, dtype=float))
    N = l.shape[0]
    sel = np.arange(robot.n) if cables is None else np.asarray(cables, dtype=int)
    if sel.size < robot.dof:
        raise ValueError(f"{sel.size} cables cannot fix the {robot.dof} degrees of freedom of a {robot.kind} platform")
    p0, e0 = home_pose(robot) if start is None else (np.asarray(start[0], float), np.asarray(start[1], float))
    k_rot = e0.size
    P, E = np.full((N, robot.platform.dim), np.nan), np.full((N, k_rot), np.nan)
    ok = np.zeros(N, dtype=bool)
    missing = ~np.isfinite(l[:, sel]).all(axis=1)
    if near is not None:  # every sample at once from the other scheme's pose of it
        good = ~near.flagged & ~missing
        for a in range(0, N, _CHUNK):
            idx = np.arange(a, min(N, a + _CHUNK))
            idx = idx[good[idx]]
            if idx.size:
                p, e, c = _gauss_newton(robot, l[idx], sel, near.position[idx], near.rotation[idx])
                P[idx[c]], E[idx[c]], ok[idx[c]] = p[c], e[c], True
    # 1. the coarse samples not solved yet, one after another, each from the one before
    prev = (p0[None], e0[None])
    for k in coarse_samples(l[:, sel]):
        if ok[k]:
            prev = (P[k:k + 1], E[k:k + 1])
            continue
        if missing[k]:
            continue
        p, e, c = _gauss_newton(robot, l[k:k + 1], sel, *prev)
        if c[0]:
            P[k], E[k], ok[k], prev = p[0], e[0], True, (p, e)
    # 2. every other sample from the latest solved coarse one, all at once
    for a in range(0, N, _CHUNK):
        idx = np.arange(a, min(N, a + _CHUNK))
        idx = idx[~ok[idx] & ~missing[idx]]
        if idx.size == 0:
            continue
        src = _latest_solved(ok, idx)
        have = src >= 0
        p_init = np.where(have[:, None], P[np.maximum(src, 0)], p0)
        e_init = np.where(have[:, None], E[np.maximum(src, 0)], e0)
        p, e, c = _gauss_newton(robot, l[idx], sel, p_init, e_init)
        P[idx[c]], E[idx[c]], ok[idx[c]] = p[c], e[c], True
    # 4. what still failed: one by one from the sample before
    for k in np.flatnonzero(~ok & ~missing):
        before = P[k - 1] if k > 0 and ok[k - 1] else p0
        eb = E[k - 1] if k > 0 and ok[k - 1] else e0
        p, e, c = _gauss_newton(robot, l[k:k + 1], sel, before[None], eb[None])
        if c[0]:
            P[k], E[k], ok[k] = p[0], e[0], True
    res = np.full(N, np.nan)
    if ok.any():
        d = lengths(robot, P[ok], E[ok])[:, sel] - l[ok][:, sel]
        res[ok] = np.sqrt(np.mean(d * d, axis=1))
    flagged = ~ok | ~(res <= FLAG_RESIDUAL)
    return PoseSolution(scheme_name(tuple(int(i) for i in sel)), tuple(int(i) for i in sel), P, E, res, flagged)


def coarse_samples(l: np.ndarray) -> np.ndarray:
    """The samples solved one after another: the first, then each where the lengths have moved by
    ``COARSE_STEP_M`` (summed over the steps, the largest cable's change each) or ``COARSE`` samples have passed
    since the last, so every other sample lies within a few centimetres of cable from a solved one."""
    d = np.abs(np.diff(l, axis=0))
    step = np.nanmax(np.where(np.isfinite(d), d, 0.0), axis=1, initial=0.0) if d.size else np.zeros(0)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    k = np.arange(l.shape[0])
    mark = np.floor(cum / COARSE_STEP_M).astype(np.int64) * (COARSE + 1) + k // COARSE  # changes at either edge
    return np.flatnonzero(np.concatenate([[True], mark[1:] != mark[:-1]]))


def _latest_solved(ok: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """For each sample in ``idx``, the latest solved sample before it (the first solved one for samples ahead of
    it), −1 where none is solved."""
    solved = np.flatnonzero(ok)
    if solved.size == 0:
        return np.full(idx.size, -1)
    j = np.searchsorted(solved, idx, side="right") - 1
    return np.where(j >= 0, solved[np.maximum(j, 0)], solved[0])


# ---------------------------------------------------------------------------------------------------------------
# schemes and the band


@dataclass(frozen=True)
class RigidSchemes:
    """The schemes at ``pose``: ``kept`` cable sets (all cables first, when n > DOF), ``skipped`` minimal sets
    with their κ, and every minimal set's κ by name."""

    kept: tuple[tuple[int, ...], ...]
    skipped: tuple[tuple[str, float], ...]
    condition: dict[str, float]
    max_condition: float

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(scheme_name(c) for c in self.kept)


def scaled_jacobian(robot: rg.RigidRobot, position: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """:func:`length_jacobian` with its rotation columns times the platform's :func:`size` (unit-consistent κ)."""
    J = length_jacobian(robot, position, rot).copy()
    J[..., robot.platform.dim:] /= size(robot)
    return J


def choose_schemes(robot: rg.RigidRobot, position: np.ndarray | None = None, rot: np.ndarray | None = None,
                   max_condition: float = MAX_CONDITION) -> RigidSchemes:
    """All cables and every DOF-cable subset whose scaled Jacobian has κ ≤ ``max_condition`` at every one of the
    poses (m, ·) (home, level, by default): a subset that nears a singularity anywhere along a log is skipped,
    with its worst κ."""
    p0, e0 = home_pose(robot)
    P = np.atleast_2d(p0 if position is None else position)
    E = np.atleast_2d(e0 if rot is None else rot)
    J = scaled_jacobian(robot, P, E)  # (m, n, dof)
    kept: list[tuple[int, ...]] = [tuple(range(robot.n))] if robot.n > robot.dof else []
    skipped, cond = [], {}
    for c in itertools.combinations(range(robot.n), robot.dof):
        k = max(condition_number(j) for j in J[:, list(c)])
        cond[scheme_name(c)] = k
        (kept.append(c) if k <= max_condition else skipped.append((scheme_name(c), k)))
    return RigidSchemes(tuple(kept), tuple(skipped), cond, float(max_condition))


@dataclass(frozen=True, eq=False)
class PoseBand:
    """σ of the schemes about their mean per position axis (dim,) m and per rotation axis (3,) or (1,) rad, time
    averages of the per-sample spreads over the samples no scheme flags (``used``)."""

    sigma_position: np.ndarray
    sigma_rotation: np.ndarray
    spread_position: np.ndarray
    spread_rotation: np.ndarray
    schemes: tuple[str, ...]
    reference: str
    used: np.ndarray


def pose_band(robot: rg.RigidRobot, solutions: list[PoseSolution], reference: int = 0) -> PoseBand:
    """The band of ``solutions`` (two or more), rotations measured from ``solutions[reference]``'s."""
    if len(solutions) < 2:
        raise ValueError("the σ band needs at least two forward-kinematics schemes")
    ref = solutions[reference]
    used = ~np.any([s.flagged for s in solutions], axis=0)
    if not used.any():
        raise ValueError("every sample is flagged by at least one scheme: σ is undefined")
    pos = np.stack([s.position for s in solutions])
    rot = np.stack([rg.rotation_error(s.rotation, ref.rotation) for s in solutions])
    sp, sr = pos.std(axis=0), rot.std(axis=0)
    return PoseBand(np.mean(sp, axis=0, where=used[:, None]), np.mean(sr, axis=0, where=used[:, None]), sp, sr,
                    tuple(s.name for s in solutions), ref.name, used)


@dataclass(frozen=True, eq=False)
class PoseSpan:
    """What the measured cables fix kinematically on a rigid platform: ``directions`` (k, dof) unit directions of
    (δp, L δφ) (L the platform's :func:`size`) they do not fix (k = 0: all), ``condition`` κ of their scaled rows at
    the worst pose (inf with fewer cables than degrees of freedom), that pose's index."""

    directions: np.ndarray
    condition: float
    pose: int

    @property
    def full(self) -> bool:
        return self.directions.shape[0] == 0


def kinematic_span(robot: rg.RigidRobot, cables: tuple[int, ...], position: np.ndarray, rot: np.ndarray,
                   max_condition: float = MAX_CONDITION) -> PoseSpan:
    """The pose directions the (0-based) ``cables`` do not fix at the worst of the poses (m, ·): the right singular
    vectors of their scaled Jacobian rows below σ_max/``max_condition``, and its null space with fewer cables
    than degrees of freedom (the point-mass :func:`cdpr_cli.core.kinematics.fk.kinematic_span` on a platform)."""
    from cdpr_cli.core.kinematics.fk import canonical_sign

    J = scaled_jacobian(robot, np.atleast_2d(position), np.atleast_2d(rot))[:, list(cables)]
    conds = [condition_number(j) if len(cables) >= robot.dof else math.inf for j in J]
    k = int(np.argmax(conds)) if max(conds) > max_condition else 0
    _, sv, vt = np.linalg.svd(J[k])
    weak = [j for j in range(vt.shape[0]) if j >= sv.size or sv[j] < sv[0] / max_condition]
    dirs = np.array([canonical_sign(vt[j]) for j in weak]).reshape(-1, robot.dof)
    return PoseSpan(dirs, float(conds[k]), k)


def describe_direction(robot: rg.RigidRobot, v: np.ndarray) -> str:
    """A direction of :func:`kinematic_span` in words: its position part (m) and rotation part (rad), e.g.
    ``"position [0.71, 0, 0.71], rotation [0, 0, 0]"``."""
    dim = robot.platform.dim
    fmt = lambda a: "[" + ", ".join(f"{x:.2g}" if abs(x) > 5e-3 else "0" for x in a) + "]"  # noqa: E731
    return f"position {fmt(v[:dim])}, rotation {fmt(v[dim:])}"
