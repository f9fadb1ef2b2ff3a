"""Choosing good data for `cdpr calibrate` (issue 28, "Choosing good data"): poses that condition the identification.

The reduced information of the parameters (the poses eliminated by the Schur complement, after the gauge, whitened,
in units: :func:`cdpr_cli.core.calibration.identify.reduced_information`) is a sum over the poses,

    F = Σ_k Z_kᵀ Z_k,   Z_k = B_k − A_k (A_kᵀA_k)⁻¹ A_kᵀ B_k   (m rows of pose k, P parameter columns),

so the information a set of poses gives is known before any of them is visited. The poses are chosen by a greedy
*D-optimal* design (Fedorov 1972; the observability index O1 of Sun & Hollerbach 2008): each step adds the
candidate that most increases log det of the prior-regularised information restricted to the combinations the
workspace can identify at all, log det(I_m + Z_k C Z_kᵀ) with C the current covariance (the matrix
determinant lemma). D rather than E (the smallest eigenvalue, i.e. the worst σ): log det is smooth and
submodular, so the greedy choice is within (1 − 1/e) of the best (Nemhauser et al. 1978), and it is invariant to
how the parameters are scaled, which matters with exit points, radii and offsets together; E-optimality is
non-smooth (the greedy step chases one eigenvalue at a time). The worst σ is what the plan then reports.

Candidates (:func:`candidate_poses`) are a grid about the robot's home inside the region where taut cables hold
the mass at rest (:func:`cdpr_cli.core.simulation.control.workspace_facets`, as the simulator checks) with a tension
distribution within bounds (:func:`cdpr_cli.core.simulation.control.distribute_tensions`). A rigid platform's
(:func:`candidate_rigid_poses`) are poses: a grid of its frame origin's positions about home, each with every tilt
of a grid of roll–pitch–yaw angles (planar: turns about z), kept where the static wrench is met by tensions within
the same bounds (the rigid simulator's structure matrix); their rows are the rigid identification's (cable lengths of
the pose, the attachments rotated), so Z_k eliminates each pose's 6 (planar 3) coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_cli.core.calibration import identify as cal
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation import control
from cdpr_cli.core.simulation import rigid as rigid_sim

GRID_PER_AXIS = 11  # candidate grid points per axis of the region about home
REGION_FRACTION = 0.8  # the region's half-width: this fraction of home's distance to the workspace's border
MARGIN_FRACTION = 0.05  # candidates keep this fraction of the exit points' span from the workspace's border
MAX_TENSION_FACTOR = 5.0  # a candidate's static tensions stay below this many times the weight (cables not flat)
MIN_TENSION = 5.0  # N: as `cdpr simulate --min-tension`'s default
PEAK_ACCELERATION = 2.0  # m/s²: the planned segments' 5th-degree law peaks at most at this
PEAK_SPEED = 1.0  # m/s
MIN_SEGMENT = 0.5  # s
PEAK_ANGULAR_ACCELERATION = 2.0  # rad/s²: a rigid platform's turn between poses, as PEAK_ACCELERATION
PEAK_ANGULAR_SPEED = 1.0  # rad/s
RIGID_GRID = {"spatial": 4, "planar": 9}  # candidate positions per axis of a rigid platform's region
TILTS_DEG = {"spatial": (-15.0, 0.0, 15.0), "planar": (-12.0, -6.0, 0.0, 6.0, 12.0)}  # per angle (planar: yaw)
RIGID_REGION_FRACTION = 0.6  # a rigid platform's region: this fraction of home's room (a tilt reaches further)
RIGID_TENSION_MARGIN = 2.0  # a rigid candidate's static tensions stay above this many times t_min: the straight
# paths between candidates, which the tilts' interpolation bends, keep their cables taut
SINGULAR_RCOND = 1e-3  # a candidate whose structure matrix's smallest singular value is below this fraction of
# its largest is near a singular pose (a lost DOF): left out


def candidate_poses(robot: Robot, per_axis: int = GRID_PER_AXIS, t_min: float = MIN_TENSION) -> np.ndarray:
    """(N, 3) grid positions in a cube about ``robot.home`` of half-width :data:`REGION_FRACTION` of home's room
    (:func:`cdpr_cli.core.simulation.control.workspace_room`; the exit points' span when the region is unbounded), each
    inside the statically feasible region with a margin and with taut cables between ``t_min`` and
    :data:`MAX_TENSION_FACTOR` m g (without gravity: ``t_min`` only)."""
    span = float(np.ptp(robot.exit_points, axis=0).max())
    room = control.workspace_room(robot, robot.home)
    half = REGION_FRACTION * (room if np.isfinite(room) and room > 0 else 0.5 * span)
    axis = np.linspace(-half, half, per_axis)
    grid = robot.home + np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    facets = control.workspace_facets(robot)
    if facets is not None:
        dist = grid @ facets[:, :3].T + facets[:, 3]
        grid = grid[dist.max(axis=1) < -MARGIN_FRACTION * span]
    d = grid[:, None, :] - robot.exit_points[None]
    length = np.linalg.norm(d, axis=2)
    away = length.min(axis=1) > 0
    grid, d, length = grid[away], d[away], length[away]
    if not grid.size:
        return grid
    U = d / length[..., None]
    T, ok = control.distribute_tensions(U, control.required_wrench(robot, np.zeros_like(grid)), t_min)
    if robot.gravity > 0:
        ok &= T.max(axis=1) <= MAX_TENSION_FACTOR * robot.mass * robot.gravity
    return grid[ok]


@dataclass(frozen=True, eq=False)
class RigidCandidates:
    """Candidate poses of a rigid platform: its frame origin's ``position`` (N, 3) (planar: z = 0), the
    roll–pitch–yaw ``rpy`` (N, 3) rad (:func:`cdpr_cli.core.simulation.rigid.rpy_matrix`) and ``rotation``
    (N, 3, 3)."""

    position: np.ndarray
    rpy: np.ndarray
    rotation: np.ndarray

    def take(self, idx) -> RigidCandidates:  # noqa: ANN001 - indices
        return RigidCandidates(self.position[idx], self.rpy[idx], self.rotation[idx])

    def path_points(self, reach: float) -> np.ndarray:
        """(N, 6) points for :func:`tour`: the position and the rotation vector scaled by ``reach`` (m per rad)."""
        from scipy.spatial.transform import Rotation

        return np.column_stack([self.position, reach * Rotation.from_matrix(self.rotation).as_rotvec()])


def candidate_rigid_poses(robot: RigidRobot, t_min: float = MIN_TENSION) -> RigidCandidates:
    """Poses about home: positions on a grid of :data:`RIGID_GRID` per axis (spatial x, y, z; planar x, y) over a
    box of half-width :data:`RIGID_REGION_FRACTION` of home's distance to the exit points' bounding box's nearer face
    on each axis (outside the box: to the face it lies beyond, a suspended robot's exit height), each with every
    combination of :data:`TILTS_DEG` (spatial roll, pitch, yaw; planar yaw); kept where no cable nears its exit
    point, the structure matrix keeps every DOF and the static wrench is met by tensions between
    :data:`RIGID_TENSION_MARGIN` ``t_min`` and :data:`MAX_TENSION_FACTOR` m g (without gravity: the lower bound
    only), as the rigid simulator's plan checks."""
    c, dim, kind = robot.cables, robot.platform.dim, robot.kind
    home = np.array(c.home, float)
    ex = np.array(c.exit_points, float)[:, :dim]
    lo, hi = ex.min(axis=0), ex.max(axis=0)
    # home's distance to the box's nearer face on each axis; outside the box (a suspended robot's height, where the
    # exit points may all be at one height) its distance to the face it is beyond; on a face, half the largest span
    room = np.abs(np.minimum(home[:dim] - lo, hi - home[:dim]))
    half = RIGID_REGION_FRACTION * np.where(room > 0, room, 0.5 * float(np.ptp(ex, axis=0).max()))
    axes = [home[j] + np.linspace(-half[j], half[j], RIGID_GRID[kind]) for j in range(dim)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    tilt = np.radians(TILTS_DEG[kind])
    if kind == "spatial":
        rpy = np.stack(np.meshgrid(tilt, tilt, tilt, indexing="ij"), axis=-1).reshape(-1, 3)
    else:
        rpy = np.column_stack([np.zeros((tilt.size, 2)), tilt])
    pos = np.zeros((grid.shape[0] * rpy.shape[0], 3))
    pos[:, :dim] = np.repeat(grid, rpy.shape[0], axis=0)
    rpy = np.tile(rpy, (grid.shape[0], 1))
    R = rigid_sim.rpy_matrix(rpy)
    fr = rigid_sim.PlatformFrame.of(robot)
    cm = np.zeros(3)
    cm[:dim] = robot.platform.centre_of_mass
    zero = np.zeros_like(pos)
    length, _, _, Jc, _ = rigid_sim.cable_motion(fr, pos + R @ cm, zero, R, zero)
    sv = np.linalg.svd(Jc, compute_uv=False)
    ok = (length.min(axis=1) > MARGIN_FRACTION * float(np.ptp(ex, axis=0).max())) & (
        sv[:, -1] > SINGULAR_RCOND * sv[:, 0])
    wg = rigid_sim.platform_terms(fr, R[:1], zero[:1])[2]
    idx = np.flatnonzero(ok)
    T, feasible = control.distribute_tensions(Jc[idx], np.broadcast_to(wg, (idx.size, wg.size)),
                                              RIGID_TENSION_MARGIN * t_min)
    if c.gravity > 0:
        feasible &= T.max(axis=1) <= MAX_TENSION_FACTOR * robot.platform.mass * c.gravity
    keep = idx[feasible]
    return RigidCandidates(pos[keep], rpy[keep], R[keep])


def rigid_problem(geometry: cal.Geometry, poses: RigidCandidates) -> cal.Problem:
    """The identification problem of a rigid platform at ``poses`` on ``geometry`` (the logged angles they give,
    eq 3 inverted; first poses exactly these: planar x, y, φ; spatial the position and a zero rotation vector about
    their rotations)."""
    dim = geometry.dim
    R = poses.rotation[:, :dim, :dim]
    phi = _angles(geometry, geometry.geometric(poses.position[:, :dim], R)[0])
    if dim == 2:
        return cal.Problem(phi=phi, p0=np.column_stack([poses.position[:, :2], poses.rpy[:, 2]]))
    return cal.Problem(phi=phi, p0=np.column_stack([poses.position, np.zeros((len(R), 3))]), rot0=poses.rotation)


def _angles(geometry: cal.Geometry, length: np.ndarray) -> np.ndarray:
    """Eq 3 inverted in the file's convention: φ = s (l − l0)/r + o."""
    return geometry.angle_sign * (length - geometry.l0) / geometry.winch_radius + geometry.angle_offset


def angles_at(geometry: cal.Geometry, p: np.ndarray) -> np.ndarray:
    """The logged angles (K, n) of positions ``p`` (K, 3) on ``geometry``: eq 3 inverted in the file's convention,
    φ = s (‖p − a‖ − l0)/r + o."""
    return _angles(geometry, np.linalg.norm(p[:, None, :] - geometry.exit_points[None], axis=2))


def pose_rows(layout: cal.Layout, x: np.ndarray, sigma_length: float, sigma_ref: float) -> np.ndarray:
    """Z (K, m, P): the whitened rows of each pose with its own position eliminated, in units; Σ_k Z_kᵀZ_k is
    :func:`cdpr_cli.core.calibration.identify.reduced_information`."""
    Ak, Bk = cal._pose_blocks(layout, x, sigma_length, sigma_ref)
    _, GH = cal._schur(Ak, Bk)
    return Bk - np.einsum("kmi,kip->kmp", Ak, GH)


@dataclass(frozen=True, eq=False)
class Target:
    """The combinations (columns of ``basis``, P × q, orthonormal, in units) that poses in the workspace can
    identify: the eigenvectors of the information of K poses at the candidates' average with 1σ ≤
    :data:`cdpr_cli.core.calibration.identify.IDENTIFIED_SIGMA`; ``best_sigma`` (P,) the 1σ of every eigen-combination
    so
    (descending information)."""

    basis: np.ndarray
    best_sigma: np.ndarray


def target(Z: np.ndarray, K: int) -> Target:
    """:class:`Target` of candidate rows ``Z`` (N, m, P) for ``K`` poses."""
    F = np.einsum("kmp,kmq->pq", Z, Z) * (K / Z.shape[0])
    ev, V = np.linalg.eigh(F)
    order = np.argsort(ev)[::-1]
    ev, V = np.clip(ev[order], 0.0, None), V[:, order]
    sigma = np.where(ev > 0, 1.0 / np.sqrt(np.where(ev > 0, ev, 1.0)), np.inf)
    return Target(V[:, sigma <= cal.IDENTIFIED_SIGMA], sigma)


def greedy_d_optimal(Z: np.ndarray, k: int, prior: np.ndarray, basis: np.ndarray,
                     base: np.ndarray | None = None) -> list[int]:
    """Indices of ``k`` distinct candidates (rows ``Z`` (N, m, P)) chosen greedily to maximise
    log det(Qᵀ(base + diag(prior) + Σ Z_kᵀZ_k)Q), Q = ``basis`` (P, q): each step the candidate with the largest
    log det(I_m + Z_kQ C QᵀZ_kᵀ), C the current inverse (the matrix determinant lemma)."""
    Zq = Z @ basis  # (N, m, q)
    P = Z.shape[2]
    M = basis.T @ ((np.zeros((P, P)) if base is None else base) + np.diag(prior)) @ basis
    free = np.ones(Z.shape[0], dtype=bool)
    chosen: list[int] = []
    eye = np.eye(Z.shape[1])
    for _ in range(min(k, Z.shape[0])):
        C = np.linalg.inv(M)
        S = eye + np.einsum("kmq,qr,knr->kmn", Zq, C, Zq)
        gain = np.linalg.slogdet(S)[1]
        gain[~free] = -np.inf
        j = int(np.argmax(gain))
        chosen.append(j)
        free[j] = False
        M = M + Zq[j].T @ Zq[j]
    return chosen


def worst_sigma(F: np.ndarray, prior: np.ndarray, basis: np.ndarray) -> float:
    """The largest 1σ (units) of any combination in span(``basis``) given information ``F`` and the prior:
    sqrt(λ_max(Qᵀ(F + diag(prior))⁻¹Q))."""
    if not basis.size:
        return 0.0
    C = np.linalg.inv(F + np.diag(prior))
    return float(np.sqrt(np.linalg.eigvalsh(basis.T @ C @ basis).max()))


def tour(start: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The order (indices) visiting ``points`` (k, 3) from ``start`` along a short path: nearest neighbour, then
    2-opt exchanges until none shortens it (an open path; the start fixed)."""
    k = len(points)
    if k < 2:
        return np.arange(k)
    left = list(range(k))
    order, at = [], np.asarray(start, float)
    while left:
        j = min(left, key=lambda i: float(np.linalg.norm(points[i] - at)))
        order.append(j)
        left.remove(j)
        at = points[j]
    path = np.vstack([start, points[order]])
    idx = list(range(k + 1))

    def dist(a: int, b: int) -> float:
        return float(np.linalg.norm(path[a] - path[b]))

    improved = True
    while improved:
        improved = False
        for i in range(1, k):
            for j in range(i + 1, k + 1):
                a, b = idx[i - 1], idx[i]
                c = idx[j]
                d = idx[j + 1] if j + 1 <= k else None
                old = dist(a, b) + (dist(c, d) if d is not None else 0.0)
                new = dist(a, c) + (dist(b, d) if d is not None else 0.0)
                if new < old - 1e-12:
                    idx[i:j + 1] = idx[i:j + 1][::-1]
                    improved = True
    return np.array([order[i - 1] for i in idx[1:]])


def segment_durations(start: np.ndarray, points: np.ndarray, scale: float = 1.0,
                      turns: np.ndarray | None = None) -> np.ndarray:
    """Seconds of each rest-to-rest straight segment (k,) so that the 5th-degree law's peaks stay within
    :data:`PEAK_ACCELERATION` (5.77 d/T²) and :data:`PEAK_SPEED` (1.875 d/T), at least :data:`MIN_SEGMENT`, and
    a rigid platform's turn of ``turns`` (k,) rad on each within :data:`PEAK_ANGULAR_ACCELERATION` and
    :data:`PEAK_ANGULAR_SPEED`; ``scale`` lengthens them all (a plan the controller cannot follow is slowed
    down)."""
    d = np.linalg.norm(np.diff(np.vstack([start, points]), axis=0), axis=1)
    limits = [np.full_like(d, MIN_SEGMENT), np.sqrt(10.0 / np.sqrt(3.0) * d / PEAK_ACCELERATION),
              1.875 * d / PEAK_SPEED]
    if turns is not None:
        limits += [np.sqrt(10.0 / np.sqrt(3.0) * turns / PEAK_ANGULAR_ACCELERATION), 1.875 * turns / PEAK_ANGULAR_SPEED]
    return np.maximum.reduce(limits) * scale
