"""Inverse and forward kinematics, the FK velocity baseline and the σ band (paper §5.2, eqs 2–3, 44–46).

Everything is vectorised over samples: lengths ``l`` are (N, n) arrays, positions (N, 3).

Forward-kinematics schemes, named as in the paper (cables counted from 1):

* the **all-cable scheme** ``FK12…n`` (``FK1234`` for four cables). For the paper's rectangle — four
  exit points at one height, a₁a₂ along x, a₂a₃ along y, a₃a₄ along x, a₄a₁ along y — it is eq 45
  literally: x from l₁, l₂, y from l₂, l₃, z from l₄ alone (so it amplifies z errors, ERRATA's last
  observation). For every other geometry it is the **least-squares** position
  ``argmin_p Σ_i (|p − a_i| − l_i)²``: a linear least-squares start from the differences of the sphere
  equations (eq 44 generalised; when the exit points are (nearly) coplanar the normal component comes
  from the averaged sphere equations, root below the exit points), refined by Gauss–Newton.
* the **minimal schemes** ``FKijk`` (a point mass has 3 degrees of freedom, so three cables; every C(n, 3)
  triplet whose exit points are not collinear): closed-form three-sphere trilateration, valid for any
  geometry (eq 46 corrected as in ERRATA 7), with the root on the lower side of the plane of the three exit
  points.

A scheme is named by its cable set (cables counted from 1, dash-separated once a cable number exceeds 9):
``FK1234`` the all-cable scheme of four cables, ``FK135`` cables 1, 3 and 5. The default set
(:func:`choose_schemes`) keeps the all-cable scheme and every minimal scheme whose Jacobian of the cable
lengths, :func:`length_jacobian`, is well conditioned at a representative pose (:data:`MAX_CONDITION`);
the others are skipped and named with their condition number.

Flags, never silent NaNs: a sample whose spheres do not intersect (negative discriminant) is
``infeasible`` — its discriminant is clamped to 0, the returned point is the clamped one, and the flag
is set; a sample whose geometry amplifies length errors by more than :data:`MAX_AMPLIFICATION`
(end-effector in the plane of the exit points) is ``degenerate``; a sample with a non-finite length
(a missing angle) is ``missing`` and its position is NaN. :attr:`FKSolution.flagged` is their union.

With pulleys (:attr:`Robot.pulleys`) every scheme's closed-form point is the start of a Gauss–Newton solve of the
pulley model's lengths (:mod:`cdpr_cli.core.mechanics.pulleys`; Jacobian rows the free segments' directions) over the
scheme's cables; the flags are the closed form's.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from cdpr_cli.core.mechanics.model import cable_geometry, inverse_kinematics
from cdpr_cli.core.mechanics.pulleys import Pulleys, pulley_state
from cdpr_cli.core.mechanics.robot import Robot

__all__ = [
    "MAX_AMPLIFICATION", "MAX_CONDITION", "Band", "FKScheme", "FKSet", "FKSolution", "KinematicSpan",
    "SchemeChoice", "SigmaBand", "all_cables_name", "available_schemes", "cable_rates", "choose_schemes",
    "condition_number", "default_schemes", "fk_velocity", "forward_kinematics", "forward_kinematics_all",
    "inside_fraction", "inverse_kinematics", "kinematic_span", "length_jacobian", "lowpass_first_order",
    "make_band", "make_scheme", "minimal_cables", "parse_scheme", "representative_pose", "scheme_name",
    "sigma_band",
]

MAX_AMPLIFICATION = 1e6
"""A sample is ``degenerate`` when a cable-length error reaches the position amplified more than this."""

MAX_CONDITION = 10.0
"""Largest condition number κ of a minimal scheme's Jacobian of the cable lengths (:func:`length_jacobian`, at
the representative pose) kept in the default σ band.

Its rows are unit vectors, so σ_max ≥ 1 and a length error reaches the position amplified by at most
1/σ_min ≤ κ. The band is the spread of the schemes, so a kept scheme of condition κ can widen it to about κ
times the cables' own length error, while the all-cable least squares stays near one. The paper's four
triplets have κ = 2.1 at the home pose; on an 8-cable robot with exit points on two rings (1.5 m, at 2.5 and
3.0 m) the triplets split into κ ≤ 3, κ ≈ 19–21 (two cables from one post) and κ ≈ 1e16 (coplanar with the
pose): keeping κ ≤ 10 gives σ ≈ 1.5× the all-cable FK's actual error, admitting the κ ≈ 20 ones gives ≈ 6×,
the κ ≈ 1e16 ones 1000× (tests/test_fk_n_cables.py).
"""

GEOMETRY_TOL = 1e-9
"""m: exit points that agree to this are taken as equal when recognising the paper's rectangle."""

_COPLANAR_RATIO = 0.05  # smallest/largest singular value of the centred exit points below which the
#                         all-cable start treats them as coplanar (a 3-D linear solve would be ill-posed)
_GN_MAX_ITER = 30
_GN_TOL = 1e-13  # m, Gauss–Newton stops when no sample moves more than this
_CHUNK = 1 << 15  # samples per block: keeps the working set in cache and drives the progress callback

Method = Literal["eq45", "trilateration", "least-squares"]


# --------------------------------------------------------------------------------------------------
# inverse kinematics
# --------------------------------------------------------------------------------------------------


def cable_rates(robot: Robot, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cable-length rates l̇_i = (p − a_i)·ṗ / l_i (time derivative of eq 2) and motor speeds θ̇ = l̇ / r (eq 3).

    ``p`` and ``v`` are (..., 3); returns (l̇, θ̇), each (..., n).
    """
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    if robot.pulleys is not None:
        u = cable_geometry(robot, p)[1]
        ldot = np.einsum("...ij,...j->...i", u, v)
        return ldot, ldot / robot.winch_radius
    d = p[..., None, :] - robot.exit_points
    ldot = np.einsum("...ij,...j->...i", d, v) / np.linalg.norm(d, axis=-1)
    return ldot, ldot / robot.winch_radius


# --------------------------------------------------------------------------------------------------
# scheme names
# --------------------------------------------------------------------------------------------------


def scheme_name(cables: Sequence[int]) -> str:
    """The paper's name of the scheme using the (0-based) ``cables``: ``(0, 1, 3)`` → ``FK124``.

    Indices above 9 are separated by dashes (``FK1-2-10``) so names stay unambiguous.
    """
    ones = [int(c) + 1 for c in cables]
    sep = "-" if max(ones) > 9 else ""
    return "FK" + sep.join(str(c) for c in ones)


def all_cables_name(n: int) -> str:
    """Name of the all-cable scheme of an ``n``-cable robot (``FK1234`` for n = 4)."""
    return scheme_name(range(n))


def minimal_cables(robot: Robot) -> int:
    """Cables of a minimal forward-kinematics scheme: the platform's degrees of freedom (3 for a point mass)."""
    return int(getattr(robot, "dof", 3))


def parse_scheme(robot: Robot, name: str) -> tuple[int, ...]:
    """The sorted 0-based cables of a scheme name (``FK124``, ``fk1,2,4``, ``FK{1,2,4}``, ``FK1-2-10``,
    ``all``).

    Raises ValueError for a malformed name, an unknown cable, a repeated cable, or fewer cables than a minimal
    set (:func:`minimal_cables`); more are solved by least squares.
    """
    if name.strip().lower() in ("all", "fkall"):
        return tuple(range(robot.n))
    m = re.fullmatch(r"\s*fk\s*[({]?([\d,\- ]+)[)}]?\s*", name, flags=re.IGNORECASE)
    if not m:
        raise ValueError(f"scheme {name!r} is not of the form FK<cables>, e.g. FK124 or FK{{1,2,4}}, or all")
    body = m.group(1).strip()
    parts = re.split(r"[,\- ]+", body) if re.search(r"[,\- ]", body) else list(body)
    try:
        ones = [int(x) for x in parts if x]
    except ValueError:
        raise ValueError(f"scheme {name!r}: cannot read the cable numbers") from None
    if any(c < 1 or c > robot.n for c in ones):
        raise ValueError(f"scheme {name!r}: cables are numbered 1..{robot.n} for robot {robot.name!r}")
    if len(set(ones)) != len(ones):
        raise ValueError(f"scheme {name!r} repeats a cable")
    k = minimal_cables(robot)
    if len(ones) < k:  # more than k: least squares over those cables (an 8-cable robot measured at 4 of them)
        raise ValueError(f"scheme {name!r}: use at least {k} cables (all {robot.n}: 'all')")
    return tuple(sorted(c - 1 for c in ones))


def _collinear(a: np.ndarray) -> bool:
    """Whether three exit points leave trilateration undetermined (a circle of solutions)."""
    u, w = a[1] - a[0], a[2] - a[0]
    return float(np.linalg.norm(np.cross(u, w))) <= 1e-9 * max(float(np.dot(u, u) + np.dot(w, w)), 1e-300)


def available_schemes(robot: Robot) -> tuple[str, ...]:
    """Every scheme of ``robot``: the all-cable one first, then each non-collinear triplet in order.

    For the paper's four cables: ``FK1234, FK123, FK124, FK134, FK234`` (paper §5.2).
    """
    triplets = [
        scheme_name(c) for c in itertools.combinations(range(robot.n), minimal_cables(robot))
        if not _collinear(robot.exit_points[list(c)])
    ]
    if robot.n == minimal_cables(robot):
        return tuple(triplets)
    return (all_cables_name(robot.n), *triplets)


def length_jacobian(robot: Robot, p: np.ndarray) -> np.ndarray:
    """∂l/∂p at the position ``p`` (3,): the (n, 3) matrix of the cables' unit directions u_i = (p − a_i)/l_i
    (the derivative of eq 2; with pulleys the free segments' directions). Forward kinematics inverts it and
    observability asks whether it has full rank."""
    if robot.pulleys is not None:
        return cable_geometry(robot, np.asarray(p, dtype=float))[1]
    d = np.asarray(p, dtype=float) - robot.exit_points
    return d / np.linalg.norm(d, axis=1)[:, None]


def condition_number(jac: np.ndarray) -> float:
    """σ_max/σ_min of a Jacobian with at least as many rows as columns (inf when it loses rank)."""
    sv = np.linalg.svd(np.asarray(jac, dtype=float), compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf


def representative_pose(robot: Robot, l: np.ndarray | None = None, max_samples: int = 1001) -> np.ndarray:
    """The pose the schemes' conditioning is judged at: the per-axis median of the all-cable FK over up to
    ``max_samples`` evenly spaced rows of the lengths ``l`` (N, n), its unflagged ones; the robot's home pose
    without lengths, for a three-cable robot, or when every one of those samples is flagged."""
    if l is None or robot.n <= minimal_cables(robot):
        return robot.home.copy()
    l = np.asarray(l, dtype=float)
    rows = l[:: max(1, -(-l.shape[0] // max_samples))]
    sol = forward_kinematics(robot, rows)
    ok = ~sol.flagged
    return np.median(sol.p[ok], axis=0) if ok.any() else robot.home.copy()


@dataclass(frozen=True)
class SchemeChoice:
    """The default schemes at ``pose``: ``kept`` (all-cable first), ``skipped`` minimal schemes as
    (name, condition number), ``condition`` every minimal scheme's κ (by name), the limit used."""

    kept: tuple[str, ...]
    skipped: tuple[tuple[str, float], ...]
    condition: dict[str, float]
    pose: np.ndarray
    max_condition: float


def choose_schemes(robot: Robot, pose: np.ndarray | None = None, max_condition: float = MAX_CONDITION
                   ) -> SchemeChoice:
    """The all-cable scheme and every minimal scheme of :func:`available_schemes` whose Jacobian
    (:func:`length_jacobian` at ``pose``, default the home pose) has κ ≤ ``max_condition``; the others skipped."""
    pose = robot.home.copy() if pose is None else np.asarray(pose, dtype=float)
    jac = length_jacobian(robot, pose)
    kept, skipped, cond = [], [], {}
    for name in available_schemes(robot):
        cables = parse_scheme(robot, name)
        if len(cables) == robot.n and robot.n > minimal_cables(robot):
            kept.append(name)
            continue
        k = condition_number(jac[list(cables)])
        cond[name] = k
        (kept.append(name) if k <= max_condition else skipped.append((name, k)))
    return SchemeChoice(tuple(kept), tuple(skipped), cond, pose, float(max_condition))


@dataclass(frozen=True, eq=False)
class KinematicSpan:
    """What the measured cables fix kinematically (:func:`kinematic_span`).

    ``directions`` (k, 3): unit position directions the cables do not fix (k = 0: full), each with the sign
    that makes its first non-zero component positive; ``condition``: κ of the measured rows at ``pose``, the
    pose the directions were taken at (inf with fewer cables than degrees of freedom).
    """

    directions: np.ndarray
    condition: float
    pose: np.ndarray

    @property
    def full(self) -> bool:
        return self.directions.shape[0] == 0


def canonical_sign(v: np.ndarray) -> np.ndarray:
    v = np.where(np.abs(v) > 1e-12, v, 0.0)  # round-off zeros read as zeros
    nz = np.flatnonzero(np.abs(v) > 1e-9)
    return -v if nz.size and v[nz[0]] < 0 else v


def kinematic_span(robot: Robot, cables: Sequence[int], poses: np.ndarray,
                   max_condition: float = MAX_CONDITION) -> KinematicSpan:
    """The position directions the (0-based) ``cables`` do not fix at the worst of ``poses`` (m, 3):
    the right singular vectors of their rows of :func:`length_jacobian` whose singular value is below
    σ_max/``max_condition`` (a length error reaches them amplified more than that, as a skipped FK scheme),
    and the null space when fewer cables than degrees of freedom are measured. The worst pose is the first
    one with the largest κ (the first pose, i.e. the initial one, when none exceeds the limit)."""
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    sel = list(cables)
    conds = [condition_number(length_jacobian(robot, p)[sel]) if len(sel) >= 3 else math.inf for p in poses]
    k = int(np.argmax(conds)) if max(conds) > max_condition else 0
    jac = length_jacobian(robot, poses[k])[sel]
    _, sv, vt = np.linalg.svd(jac)  # vt: (3, 3), rows beyond len(sv) span the null space
    weak = [j for j in range(vt.shape[0]) if j >= sv.size or sv[j] < sv[0] / max_condition]
    dirs = np.array([canonical_sign(vt[j]) for j in weak]).reshape(-1, 3)
    return KinematicSpan(dirs, float(conds[k]), poses[k].copy())


def default_schemes(robot: Robot, pose: np.ndarray | None = None) -> tuple[str, ...]:
    """The schemes the σ band is built from by default: :func:`choose_schemes` at ``pose`` (the home pose by
    default), the paper's five for its four cables."""
    return choose_schemes(robot, pose).kept


# --------------------------------------------------------------------------------------------------
# solutions
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FKSolution:
    """Positions from one scheme, with the per-sample flags (see the module docstring)."""

    name: str
    p: np.ndarray  # (N, 3) m
    infeasible: np.ndarray  # (N,) bool: no real intersection, discriminant clamped to 0
    degenerate: np.ndarray  # (N,) bool: near-singular geometry (amplification > MAX_AMPLIFICATION)
    missing: np.ndarray  # (N,) bool: a non-finite input length; p is NaN there

    @property
    def flagged(self) -> np.ndarray:
        """(N,) bool: infeasible | degenerate | missing."""
        return self.infeasible | self.degenerate | self.missing

    @property
    def n_flagged(self) -> int:
        return int(np.count_nonzero(self.flagged))


@dataclass(frozen=True, eq=False)
class FKSet:
    """Several schemes over the same samples; ``reference`` is the all-cable scheme when present."""

    solutions: tuple[FKSolution, ...]
    reference: str

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.solutions)

    def __getitem__(self, name: str) -> FKSolution:
        for s in self.solutions:
            if s.name == name:
                return s
        raise KeyError(name)

    def __iter__(self) -> Iterator[FKSolution]:
        return iter(self.solutions)

    def __len__(self) -> int:
        return len(self.solutions)

    @property
    def n_samples(self) -> int:
        return int(self.solutions[0].p.shape[0])

    @property
    def flagged(self) -> np.ndarray:
        """(N,) bool: flagged in at least one scheme."""
        out = np.zeros(self.n_samples, dtype=bool)
        for s in self.solutions:
            out |= s.flagged
        return out

    @property
    def n_flagged(self) -> int:
        return int(np.count_nonzero(self.flagged))

    def flagged_counts(self) -> dict[str, int]:
        return {s.name: s.n_flagged for s in self.solutions}


# --------------------------------------------------------------------------------------------------
# the schemes
# --------------------------------------------------------------------------------------------------


def _down_normal(normal: np.ndarray, centroid: np.ndarray, home: np.ndarray) -> np.ndarray:
    """The unit normal of a plane of exit points pointing to the side the end-effector hangs on.

    "Below the exit points": the side with decreasing z; for a (nearly) vertical plane, where "below" says
    nothing, the side of the robot's home pose.
    """
    nrm = normal / np.linalg.norm(normal)
    if abs(nrm[2]) > 1e-6:
        return -nrm if nrm[2] > 0 else nrm
    side = float(np.dot(home - centroid, nrm))
    return -nrm if side < 0 else nrm


@dataclass(frozen=True, eq=False)
class FKScheme:
    """One forward-kinematics scheme with its geometry precomputed; :meth:`solve` maps lengths to positions.

    ``method`` is ``"eq45"`` (the paper's rectangle), ``"trilateration"`` (three cables) or
    ``"least-squares"`` (all cables, general geometry). Every method ends in local coordinates
    ``u = (u₁, u₂, ρ)`` with ρ ≥ 0 along the downward normal, mapped to p = origin + u · frame
    (``frame`` rows: the local axes in world coordinates).
    """

    name: str
    cables: tuple[int, ...]  # 0-based, sorted
    method: Method
    exit_points: np.ndarray  # (k, 3) of the cables used
    origin: np.ndarray  # (3,)
    frame: np.ndarray  # (3, 3)
    coef: tuple[float, ...]  # method-specific constants
    pulleys: Pulleys | None = None  # the scheme's cables' pulleys: the closed form then starts a Gauss–Newton solve

    def __post_init__(self) -> None:
        object.__setattr__(self, "_affine", np.vstack([self.frame, self.origin]))  # (4, 3): [u, 1] @ affine

    def solve(self, l: np.ndarray, progress: Callable[[int], None] | None = None) -> FKSolution:
        """Positions for cable lengths ``l`` (N, n) of the whole robot (only this scheme's columns are read).

        ``progress(k)`` is called after each block of ``k`` samples.
        """
        return _solve_all((self,), l, progress)[0]

    # -- kernels on one block of m samples. lT, l2T: (n, m) lengths and squared lengths of ALL cables.

    def _kernel(self, lT: np.ndarray, l2T: np.ndarray, p: np.ndarray, infeasible: np.ndarray,
                degenerate: np.ndarray) -> None:
        if self.method == "trilateration":
            self._trilaterate(l2T, p, infeasible, degenerate)
        elif self.method == "eq45":
            self._eq45(l2T, p, infeasible, degenerate)
        else:
            self._least_squares(lT, l2T, p, infeasible, degenerate)

    def _finish(self, u: np.ndarray, rho2: np.ndarray, scale2: np.ndarray, p: np.ndarray,
                infeasible: np.ndarray, degenerate: np.ndarray) -> None:
        """Flag and clamp the discriminant ρ², take the root below: u[:, 2] = √ρ², p = [u, 1] · affine."""
        np.less(rho2, 0.0, out=infeasible)
        # |∂ρ/∂l| ≈ l/ρ: degenerate when ρ² < l² / MAX_AMPLIFICATION² (and not already infeasible)
        np.less(rho2, scale2 * (1.0 / MAX_AMPLIFICATION**2), out=degenerate)
        degenerate &= ~infeasible
        np.maximum(rho2, 0.0, out=rho2)
        np.sqrt(rho2, out=u[:, 2])
        u[:, 3] = 1.0
        np.matmul(u, self._affine, out=p)

    def _trilaterate(self, l2T: np.ndarray, p: np.ndarray, infeasible: np.ndarray,
                     degenerate: np.ndarray) -> None:
        # Local frame: a_i at the origin, a_j on the x axis (distance d), a_k at (i, j, 0) with j > 0; the
        # sphere differences give x and y linearly, ρ² = l_i² − x² − y² (ERRATA 7: l_i² − l_j², general frame).
        d, i_, j_ = self.coef
        ci, cj, ck = self.cables
        li2 = l2T[ci]
        u = np.empty((l2T.shape[1], 4))
        x = u[:, 0]
        y = u[:, 1]
        np.subtract(li2, l2T[cj], out=x)
        x += d * d
        x *= 1.0 / (2.0 * d)
        np.subtract(li2, l2T[ck], out=y)
        y += i_ * i_ + j_ * j_
        y *= 1.0 / (2.0 * j_)
        y -= (i_ / j_) * x
        rho2 = li2 - x * x
        rho2 -= y * y
        self._finish(u, rho2, li2, p, infeasible, degenerate)

    def _eq45(self, l2T: np.ndarray, p: np.ndarray, infeasible: np.ndarray, degenerate: np.ndarray) -> None:
        # Eq 45 for a₁a₂ ∥ x, a₂a₃ ∥ y: x from l₁² − l₂², y from l₂² − l₃², z = a₄z − √(l₄² − Δx² − Δy²)
        # (frame rows eₓ, e_y, −e_z and origin (0, 0, a₄z)).
        a1x, a2x, a2y, a3y, a4x, a4y = self.coef
        l12, l22, l32, l42 = (l2T[c] for c in self.cables)
        u = np.empty((l2T.shape[1], 4))
        x = u[:, 0]
        y = u[:, 1]
        np.subtract(l12, l22, out=x)
        x += a2x * a2x - a1x * a1x
        x *= 1.0 / (2.0 * (a2x - a1x))
        np.subtract(l22, l32, out=y)
        y += a3y * a3y - a2y * a2y
        y *= 1.0 / (2.0 * (a3y - a2y))
        dx = x - a4x
        dy = y - a4y
        dx *= dx
        dy *= dy
        rho2 = l42 - dx
        rho2 -= dy
        self._finish(u, rho2, l42, p, infeasible, degenerate)

    def _least_squares(self, lT: np.ndarray, l2T: np.ndarray, p: np.ndarray, infeasible: np.ndarray,
                       degenerate: np.ndarray) -> None:
        a = self.exit_points
        coplanar = bool(self.coef[0])
        sel = list(self.cables)
        l_ = lT[sel]
        l2 = l2T[sel]
        m = l_.shape[1]
        # Start: differences of the sphere equations about their mean (eq 44 generalised) are linear in p:
        #   2 (a_i − ā)ᵀ p = |a_i|² − mean|a|² − (l_i² − mean l²).
        rhs = l2.mean(axis=0) - l2
        aa = np.einsum("ij,ij->i", a, a)
        rhs += (aa - aa.mean())[:, None]
        if coplanar:
            # Only the in-plane coordinates follow from the differences; the normal one from the averaged
            # sphere equations, root below the exit points (frame rows: e₁, e₂ of the plane, n_down).
            E = self.frame[:2]
            w = np.linalg.pinv(2.0 * (a - a.mean(axis=0)) @ E.T) @ rhs  # (2, m): E p
            u = np.empty((m, 4))
            u[:, :2] = w.T - self.origin @ E.T
            a_loc = (a - self.origin) @ self.frame.T  # exit points in the plane frame (3rd coord ≈ 0)
            dx = u[:, 0, None] - a_loc[:, 0]
            dy = u[:, 1, None] - a_loc[:, 1]
            # (t − h_i)² = l_i² − Δx_i² − Δy_i²; the origin is the centroid, so mean h_i = 0: t² ≈ mean ρ_i²
            rho2 = (l2.T - dx * dx - dy * dy).mean(axis=1)
            q = np.empty((m, 3))
            self._finish(u, rho2, l2.mean(axis=0), q, infeasible, degenerate)
        else:
            q = np.ascontiguousarray((np.linalg.pinv(2.0 * (a - a.mean(axis=0))) @ rhs).T)
        # Gauss–Newton on r_i = |p − a_i| − l_i, J_i = (p − a_i)ᵀ/|p − a_i|; 3×3 normal equations by Cramer,
        # iterating only on the samples still moving.
        singular = np.zeros(m, dtype=bool)
        idx = np.arange(m)
        qT = np.ascontiguousarray(q.T)  # (3, m)
        for _ in range(_GN_MAX_ITER):
            x, y, z = qT[0, idx], qT[1, idx], qT[2, idx]
            jx = x - a[:, 0, None]  # (k, m'): p − a_i, normalised below to the Jacobian rows
            jy = y - a[:, 1, None]
            jz = z - a[:, 2, None]
            dist = np.sqrt(jx * jx + jy * jy + jz * jz)
            r = dist - l_[:, idx]
            jx /= dist
            jy /= dist
            jz /= dist
            g0, g1, g2 = (jx * r).sum(axis=0), (jy * r).sum(axis=0), (jz * r).sum(axis=0)
            h00, h11, h22 = (jx * jx).sum(axis=0), (jy * jy).sum(axis=0), (jz * jz).sum(axis=0)
            h01, h02, h12 = (jx * jy).sum(axis=0), (jx * jz).sum(axis=0), (jy * jz).sum(axis=0)
            c00 = h11 * h22 - h12 * h12
            c01 = h02 * h12 - h01 * h22
            c02 = h01 * h12 - h02 * h11
            c11 = h00 * h22 - h02 * h02
            c12 = h01 * h02 - h00 * h12
            c22 = h00 * h11 - h01 * h01
            det = h00 * c00 + h01 * c01 + h02 * c02
            tr = h00 + h11 + h22
            # λ_min ≥ det / (tr/2)²: degenerate when the amplification 1/√λ_min may exceed MAX_AMPLIFICATION
            sing = ~(det >= (0.25 * tr * tr) / MAX_AMPLIFICATION**2)  # NaN (missing) counts as singular
            inv = 1.0 / np.where(sing, 1.0, det)
            inv[sing] = 0.0
            s0 = (c00 * g0 + c01 * g1 + c02 * g2) * inv
            s1 = (c01 * g0 + c11 * g1 + c12 * g2) * inv
            s2 = (c02 * g0 + c12 * g1 + c22 * g2) * inv
            qT[0, idx] = x - s0
            qT[1, idx] = y - s1
            qT[2, idx] = z - s2
            singular[idx[sing]] = True
            moving = ~sing & (np.maximum(np.maximum(np.abs(s0), np.abs(s1)), np.abs(s2)) > _GN_TOL)
            idx = idx[moving]
            if idx.size == 0:
                break
        else:
            singular[idx] = True  # did not converge: the least-squares problem is ill-conditioned here
        q = qT.T
        p[:] = q
        degenerate |= singular & ~infeasible


def _solve_all(schemes: Sequence[FKScheme], l: np.ndarray,
               progress: Callable[[int], None] | None) -> list[FKSolution]:
    """Run ``schemes`` block by block; the transposed (squared) lengths of a block are shared by all."""
    l = np.asarray(l, dtype=float)
    if l.ndim != 2 or any(max(s.cables) >= l.shape[1] for s in schemes):
        raise ValueError(f"cable lengths must be (N, n) with every scheme's cables, got shape {l.shape}")
    N = l.shape[0]
    p = [np.empty((N, 3)) for _ in schemes]
    infeasible = [np.zeros(N, dtype=bool) for _ in schemes]
    degenerate = [np.zeros(N, dtype=bool) for _ in schemes]
    bad = ~np.isfinite(l)
    with np.errstate(invalid="ignore", divide="ignore"):
        for a in range(0, N, _CHUNK):
            b = min(a + _CHUNK, N)
            lT = np.ascontiguousarray(l[a:b].T)
            l2T = lT * lT
            for k, sch in enumerate(schemes):
                sch._kernel(lT, l2T, p[k][a:b], infeasible[k][a:b], degenerate[k][a:b])
                if sch.pulleys is not None:
                    _refine_pulleys(sch, l[a:b], p[k][a:b])
            if progress is not None:
                progress(b - a)
    out = []
    for k, sch in enumerate(schemes):
        missing = bad[:, list(sch.cables)].any(axis=1)
        if missing.any():
            p[k][missing] = np.nan
            infeasible[k] &= ~missing
            degenerate[k] &= ~missing
        out.append(FKSolution(sch.name, p[k], infeasible[k], degenerate[k], missing))
    return out


def _refine_pulleys(sch: FKScheme, l: np.ndarray, p: np.ndarray) -> None:
    """Gauss–Newton on the pulley model's lengths of ``sch``'s cables from the closed-form points ``p`` (m, 3), in
    place: p ← p − (UᵀU)⁻¹Uᵀ(l(p) − l), U the free segments' directions; rows that are not finite are left."""
    lm = l[:, list(sch.cables)]
    idx = np.flatnonzero(np.isfinite(lm).all(axis=1) & np.isfinite(p).all(axis=1))
    for _ in range(_GN_MAX_ITER):
        if idx.size == 0:
            return
        st = pulley_state(sch.exit_points, sch.pulleys, p[idx])
        res = st.l - lm[idx]
        G = np.einsum("kia,kib->kab", st.u, st.u)
        g = np.einsum("kia,ki->ka", st.u, res)
        ok = np.linalg.det(G) > 1e-12
        step = np.zeros_like(g)
        step[ok] = np.linalg.solve(G[ok], g[ok][..., None])[..., 0]
        p[idx] -= step
        idx = idx[ok & (np.abs(step).max(axis=1) > _GN_TOL)]


def _paper_rectangle(a: np.ndarray) -> bool:
    """Four exit points at one height with a₁a₂ ∥ x, a₂a₃ ∥ y, a₃a₄ ∥ x, a₄a₁ ∥ y (the frame eq 45 assumes)."""
    if a.shape[0] != 4:
        return False
    tol = GEOMETRY_TOL
    same = np.ptp(a[:, 2]) <= tol
    edges = (abs(a[0, 1] - a[1, 1]) <= tol and abs(a[1, 0] - a[2, 0]) <= tol
             and abs(a[2, 1] - a[3, 1]) <= tol and abs(a[3, 0] - a[0, 0]) <= tol)
    return bool(same and edges and abs(a[1, 0] - a[0, 0]) > tol and abs(a[2, 1] - a[1, 1]) > tol)


def make_scheme(robot: Robot, name: str) -> FKScheme:
    """Precompute the scheme ``name`` (see :func:`parse_scheme`) for ``robot``'s geometry.

    Raises ValueError for an unknown name or a triplet whose exit points are collinear.
    """
    cables = parse_scheme(robot, name)
    a = robot.exit_points[list(cables)]
    canonical = scheme_name(cables)
    home = robot.home
    if robot.pulleys is not None:
        plain = make_scheme(replace(robot, pulleys=None), name)
        return replace(plain, pulleys=robot.pulleys.subset(list(cables)))
    if len(cables) == 3:
        if _collinear(a):
            raise ValueError(f"scheme {canonical}: the exit points of cables "
                             f"{', '.join(str(c + 1) for c in cables)} are collinear")
        ex = a[1] - a[0]
        d = float(np.linalg.norm(ex))
        ex = ex / d
        w = a[2] - a[0]
        i_ = float(np.dot(ex, w))
        ey = w - i_ * ex
        j_ = float(np.linalg.norm(ey))
        ey = ey / j_
        nd = _down_normal(np.cross(ex, ey), a.mean(axis=0), home)
        return FKScheme(canonical, cables, "trilateration", a, a[0].copy(), np.array([ex, ey, nd]), (d, i_, j_))
    if _paper_rectangle(a):
        coef = (a[0, 0], a[1, 0], a[1, 1], a[2, 1], a[3, 0], a[3, 1])
        frame = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])
        return FKScheme(canonical, cables, "eq45", a, np.array([0.0, 0.0, a[3, 2]]), frame,
                        tuple(float(c) for c in coef))
    centroid = a.mean(axis=0)
    _, sv, vt = np.linalg.svd(a - centroid)
    coplanar = sv[2] < _COPLANAR_RATIO * sv[0]
    nd = _down_normal(vt[2], centroid, home)
    e1 = vt[0]
    e2 = np.cross(nd, e1)
    return FKScheme(canonical, cables, "least-squares", a, centroid, np.array([e1, e2, nd]), (float(coplanar),))


def forward_kinematics(robot: Robot, l: np.ndarray, scheme: str | None = None) -> FKSolution:
    """One scheme (default: the all-cable one) for cable lengths ``l`` (N, n), l = l0 + rθ (eq 3)."""
    return make_scheme(robot, scheme or all_cables_name(robot.n)).solve(l)


def forward_kinematics_all(
    robot: Robot,
    l: np.ndarray,
    schemes: Sequence[str] | None = None,
    *,
    progress: Callable[[int], None] | None = None,
) -> FKSet:
    """Several schemes (default :func:`default_schemes`) over the same lengths ``l`` (N, n).

    ``progress(k)`` is called after each block of ``k`` samples (all schemes done for it; total N).
    """
    l = np.asarray(l, dtype=float)
    if l.ndim != 2 or l.shape[1] != robot.n:
        raise ValueError(f"cable lengths must be (N, {robot.n}), got shape {l.shape}")
    names = tuple(schemes) if schemes is not None else default_schemes(robot)
    built = [make_scheme(robot, s) for s in names]
    seen = [s.name for s in built]
    if len(set(seen)) != len(seen):
        raise ValueError(f"schemes repeat: {', '.join(names)}")
    out = _solve_all(built, l, progress)
    full = all_cables_name(robot.n)
    reference = full if full in seen else seen[0]
    return FKSet(tuple(out), reference)


# --------------------------------------------------------------------------------------------------
# FK velocities: numerical differentiation + first-order low-pass (paper §4.2 baseline)
# --------------------------------------------------------------------------------------------------

_BLOCK_DECAY = 30.0  # ω·(t − t_block_start) per block of the vectorised recursion: e^30 ≈ 1e13, no overflow


def lowpass_first_order(t: np.ndarray, u: np.ndarray, cutoff_hz: float = 15.0, y0: float | np.ndarray = 0.0
                        ) -> np.ndarray:
    """First-order low-pass y' = ω (u − y), ω = 2π f_c, discretised exactly for a held input:

        y_k = y_{k−1} + α_k (u_k − y_{k−1}),   α_k = 1 − exp(−ω Δt_k),   Δt_k = t_k − t_{k−1},

    with each step's own Δt. ``y_0 = y0`` (``u_0`` is not used). A unit step from y0 = 0 gives
    y_k = 1 − exp(−ω (t_k − t_0)) exactly. Vectorised: y_k = e^{−s_k}(y_b e^{s_b} + Σ α_m e^{s_m} u_m)
    over blocks short enough (ω Δ ≤ 30) that the exponentials stay in range.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    if not (cutoff_hz > 0 and math.isfinite(cutoff_hz)):
        raise ValueError(f"cutoff frequency must be positive and finite, got {cutoff_hz}")
    if t.ndim != 1 or u.shape[:1] != t.shape:
        raise ValueError(f"t must be (N,) and u (N, ...), got {t.shape} and {u.shape}")
    dt = np.diff(t)
    if dt.size and not (dt > 0).all():
        raise ValueError("sample times must be strictly increasing")
    omega = 2.0 * math.pi * cutoff_hz
    y = np.empty_like(u)
    if u.shape[0] == 0:
        return y
    y[0] = y0
    s = omega * (t - t[0])
    alpha = -np.expm1(-omega * dt)  # (N−1,)
    k = 1
    N = t.shape[0]
    extra = (1,) * (u.ndim - 1)
    while k < N:
        # block k..e−1 referenced to its first sample f = k: e^{s_m − s_f} ≤ e^{_BLOCK_DECAY}
        e = int(np.searchsorted(s, s[k] + _BLOCK_DECAY, side="right"))
        e = max(e, k + 1)
        rel = s[k:e] - s[k]
        w = (alpha[k - 1 : e - 1] * np.exp(rel)).reshape(-1, *extra)
        acc = np.cumsum(w * u[k:e], axis=0)
        acc += (y[k - 1] * math.exp(-(s[k] - s[k - 1])))
        y[k:e] = acc * np.exp(-rel).reshape(-1, *extra)
        k = e
    return y


def fk_velocity(t: np.ndarray, p: np.ndarray, cutoff_hz: float = 15.0) -> np.ndarray:
    """The paper's baseline velocity (§4.2): backward differences (p_k − p_{k−1})/Δt_k, then
    :func:`lowpass_first_order` at ``cutoff_hz`` (15 Hz default). The robot is taken at rest before the
    first sample (v_0 = 0), so a transient of time constant 1/(2π f_c) follows the start.
    """
    t = np.asarray(t, dtype=float)
    p = np.asarray(p, dtype=float)
    if not np.isfinite(p).all():
        raise ValueError("positions contain non-finite values; drop or fill the flagged samples first")
    raw = np.zeros_like(p)
    if p.shape[0] > 1:
        dt = np.diff(t)
        if not (dt > 0).all():
            raise ValueError("sample times must be strictly increasing")
        raw[1:] = np.diff(p, axis=0) / dt.reshape(-1, *(1,) * (p.ndim - 1))
    return lowpass_first_order(t, raw, cutoff_hz, 0.0)


class FKVelocityStream:
    """:func:`fk_velocity` over the finite rows of positions that arrive in parts (a streamed log): the
    last finite sample and the filter's output there are carried, so the velocities are the one-pass
    ones to round-off. Rows with a non-finite position (a flagged FK sample) get NaN and are skipped:
    the next finite sample differentiates across them.
    """

    def __init__(self, cutoff_hz: float = 15.0) -> None:
        self.cutoff_hz = cutoff_hz
        self.last: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, p, v) of the last finite row

    def add(self, t: np.ndarray, p: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        p = np.asarray(p, dtype=float)
        v = np.full_like(p, np.nan)
        ok = np.all(np.isfinite(p), axis=1)
        if not ok.any():
            return v
        tt, pp = t[ok], p[ok]
        y0, skip = 0.0, 0  # the first part: at rest before its first sample, as fk_velocity
        if self.last is not None:  # later ones start from the carried sample (its output is y0)
            t_prev, p_prev, y0 = self.last
            tt, pp, skip = np.concatenate([[t_prev], tt]), np.vstack([p_prev, pp]), 1
        raw = np.zeros_like(pp)  # fk_velocity's backward differences
        raw[1:] = np.diff(pp, axis=0) / np.diff(tt)[:, None]
        vv = lowpass_first_order(tt, raw, self.cutoff_hz, y0)[skip:]
        self.last = (float(tt[-1]), pp[-1].copy(), vv[-1].copy())
        v[ok] = vv
        return v


# --------------------------------------------------------------------------------------------------
# σ band (§5.2)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Band:
    """Per-sample bounds ``lower ≤ p ≤ upper`` (N, 3); ``valid`` (N,) marks samples where they are defined."""

    lower: np.ndarray
    upper: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True, eq=False)
class SigmaBand:
    """Paper §5.2: per-sample spread of the schemes about their mean, σ its time average, band ref ± kσ."""

    sigma: np.ndarray  # (3,) m, time average of ``spread`` over ``used`` samples
    spread: np.ndarray  # (N, 3) m, per-sample population standard deviation across the schemes
    band: Band
    k: float
    reference: str
    schemes: tuple[str, ...]
    used: np.ndarray  # (N,) bool: samples flagged by no scheme (the ones averaged into σ)

    @property
    def sigma_x(self) -> float:
        return float(self.sigma[0])

    @property
    def sigma_y(self) -> float:
        return float(self.sigma[1])

    @property
    def sigma_z(self) -> float:
        return float(self.sigma[2])

    @property
    def n_used(self) -> int:
        return int(np.count_nonzero(self.used))


def make_band(p_ref: np.ndarray, sigma: np.ndarray, k: float = 2.0, valid: np.ndarray | None = None) -> Band:
    """The band ``p_ref ± k σ`` (σ per axis, e.g. the paper's 0.95, 0.95, 1.5 mm)."""
    p_ref = np.asarray(p_ref, dtype=float)
    half = k * np.asarray(sigma, dtype=float).reshape(3)
    ok = np.isfinite(p_ref).all(axis=1) if valid is None else np.asarray(valid, dtype=bool)
    return Band(p_ref - half, p_ref + half, ok)


def sigma_band(fk: FKSet, k: float = 2.0, reference: str | None = None) -> SigmaBand:
    """σ per axis from the schemes in ``fk`` and the band ``reference ± kσ`` (paper §5.2).

    Per sample, the population standard deviation (ddof = 0) of the schemes about their mean; σ is its
    time average over the samples no scheme flags. The band is defined (``valid``) where the reference
    scheme is not flagged. Raises ValueError with fewer than two schemes or no usable sample.
    """
    if len(fk) < 2:
        raise ValueError("the σ band needs at least two forward-kinematics schemes")
    if not (k > 0 and math.isfinite(k)):
        raise ValueError(f"k must be positive and finite, got {k}")
    ref = fk[reference or fk.reference]
    used = ~fk.flagged
    if not used.any():
        raise ValueError("every sample is flagged by at least one scheme: σ is undefined")
    S = len(fk)
    mean = np.zeros_like(ref.p)
    for s in fk:
        mean += s.p
    mean *= 1.0 / S
    var = np.zeros_like(ref.p)
    d = np.empty_like(ref.p)
    for s in fk:
        np.subtract(s.p, mean, out=d)
        d *= d
        var += d
    var *= 1.0 / S
    spread = np.sqrt(var, out=var)
    sigma = np.mean(spread, axis=0, where=used[:, None])
    band = make_band(ref.p, sigma, k, valid=~ref.flagged)
    return SigmaBand(sigma, spread, band, float(k), ref.name, fk.names, used)


def inside_fraction(p: np.ndarray, band: Band) -> np.ndarray:
    """Per axis, the fraction of samples with ``lower ≤ p ≤ upper`` among those where the band is valid and
    ``p`` finite (3,). Raises ValueError when there is no such sample."""
    p = np.asarray(p, dtype=float)
    if p.shape != band.lower.shape:
        raise ValueError(f"positions {p.shape} and band {band.lower.shape} differ in shape")
    ok = band.valid & np.isfinite(p).all(axis=1)
    if not ok.any():
        raise ValueError("no sample where both the band and the positions are defined")
    inside = (p[ok] >= band.lower[ok]) & (p[ok] <= band.upper[ok])
    return inside.mean(axis=0)
