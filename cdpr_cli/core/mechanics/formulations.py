"""Four ways to turn the index-3 DAEs (eq 1) into accelerations q̈ and multipliers λ.

* :class:`Projection` — minimal coordinates z = p, velocity projection matrix T (eqs 5–7). Exact, no
  parameters; the simulator's reference model.
* :class:`Penalty` — eq 10 (λ = α(Φ̈ + 2ξωΦ̇ + ω²Φ), eq 8). EKF-P.
* :class:`UdwadiaKalaba` — eq 18 with Baumgarte (χ, φ) and γ = −Φ̇_q q̇ (ERRATA 3). EKF-UK.
* :class:`UdwadiaKalabaPhohomsiri` — eq 20 with N = (BᵀB + VVᵀ)⁻¹ (ERRATA 6). EKF-UKP.

All share one interface, :meth:`Formulation.dynamics`, returning :class:`Dynamics`: q̈, λ, and the
velocity block ``A_vv`` of the first-order model (eqs 23, 26, 29 with the ERRATA 4–5 signs), i.e.
q̈ = A_vv q̇ + M_eff⁻¹ f_eq, which the paper's approximate Jacobian (eq 35) is built from.

Linear solves throughout, never explicit inverses; the penalty's M + αΦ_qᵀΦ_q (cond ≈ 4.5e10 at α = 1e7)
only through its well-conditioned n × n push-through form.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from cdpr_cli.core.mechanics.model import length_curvature, phi, phi_q, phi_q_dot
from cdpr_cli.core.mechanics.robot import Robot


@dataclass(frozen=True)
class Dynamics:
    """Result of a formulation at one state."""

    qdd: np.ndarray  # (s,) accelerations
    lam: np.ndarray  # (n,) Lagrange multipliers (tension T_i = 2 l_i λ_i)
    A_vv: np.ndarray  # (s, s) velocity block of the first-order model (eq 35 uses only this block)


class Formulation(Protocol):
    """What an estimator or simulator needs from a DAE→ODE conversion: its equations, the parameters it
    declares (the tuning's and the command line's names for them) and its compiled kernels' code (None: none)."""

    name: str
    parameters: tuple[str, ...]
    kernel: int | None

    def dynamics(self, robot: Robot, q: np.ndarray, qd: np.ndarray, f: np.ndarray) -> Dynamics:
        """q̈, λ and A_vv at state (q, q̇) under generalised forces f."""
        ...

    def baumgarte(self) -> tuple[float, float] | None:
        """(χ, φ) of the constraint-error dynamics Φ̈ + 2χΦ̇ + φ²Φ = 0 it enforces, or None (exact)."""
        ...


def euler_constraint_radius(chi: float, phi_: float, dt: float) -> float:
    """Spectral radius of the constraint-error dynamics Φ̈ + 2χΦ̇ + φ²Φ = 0 under forward Euler.

    With e = Φ, d = Φ̇ and the filter's discretisation (q_k = q + Δt q̇, q̇_k = q̇ + Δt q̈) the error
    propagates as [e; d]_k = [[1, Δt], [−φ²Δt, 1 − 2χΔt]] [e; d]_{k−1}, characteristic polynomial
    z² + (2χΔt − 2) z + (1 − 2χΔt + φ²Δt²). χ = φ = 1/Δt makes it dead-beat (both roots 0).
    """
    a = 2.0 * chi * dt
    b = (phi_ * dt) ** 2
    roots = np.roots([1.0, a - 2.0, 1.0 - a + b])
    return float(np.max(np.abs(roots)))


def stability_limit_dt(chi: float, phi_: float) -> float:
    """Largest Δt for which :func:`euler_constraint_radius` < 1 (found by bisection on (0, 10/χ])."""
    lo, hi = 0.0, 10.0 / max(chi, phi_, 1e-12)
    if euler_constraint_radius(chi, phi_, hi) < 1.0:
        return hi
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if euler_constraint_radius(chi, phi_, mid) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def _minv_sqrt(robot: Robot) -> np.ndarray:
    return 1.0 / np.sqrt(robot.mass_diag)


@dataclass(frozen=True)
class Projection:
    """Projection-matrix method in minimal coordinates z = p (eqs 5–7).

    q̇ = T ż with T = [I₃; diag(1/r) U], U_i = u_iᵀ = (p − a_i)ᵀ/l_i; the θ rows of Ṫż are
    (|ṗ|² − (u_i·ṗ)²)/(l_i r_i). Only p and ṗ of the state are used: θ, θ̇ follow from them, so
    the returned q̈ is exactly consistent. λ comes from the motor rows of M q̈ + Φ_qᵀλ = f with the
    geometric cable length: λ_i = (J_i θ̈_i − f_θ,i)/(2 r_i l_i). With pulleys U_i is the free segment's direction
    and the θ rows of Ṫż are ṗᵀ∇²l_i ṗ / r_i (:func:`cdpr_cli.core.mechanics.model.length_curvature`).
    """

    name: ClassVar[str] = "projection"
    parameters: ClassVar[tuple[str, ...]] = ()
    kernel: ClassVar[int | None] = None  # no compiled kernels: the simulator's model, which no filter runs

    def baumgarte(self) -> tuple[float, float] | None:
        return None

    def accelerations(self, robot: Robot, q: np.ndarray, qd: np.ndarray, f: np.ndarray):
        p, pd = q[:3], qd[:3]
        r, J = robot.winch_radius, robot.motor_inertia
        if robot.pulleys is not None:
            l, U, curv = length_curvature(robot, p, pd)
            tdz = curv / r
        else:
            d = p - robot.exit_points
            l = np.sqrt(np.einsum("ij,ij->i", d, d))
            U = d / l[:, None]
            Up = U @ pd
            tdz = (pd @ pd - Up * Up) / (l * r)  # θ rows of Ṫ ż
        Mbar = robot.mass * np.eye(3) + (U.T * (J / r**2)) @ U
        fbar = f[:3] + U.T @ ((f[3:] - J * tdz) / r)
        pdd = np.linalg.solve(Mbar, fbar)
        thdd = (U @ pdd) / r + tdz
        lam = (J * thdd - f[3:]) / (2.0 * r * l)
        return np.concatenate([pdd, thdd]), lam

    def dynamics(self, robot: Robot, q: np.ndarray, qd: np.ndarray, f: np.ndarray) -> Dynamics:
        qdd, lam = self.accelerations(robot, q, qd, f)
        # The projection model has no constant-f first-order form; A_vv is ∂q̈/∂q̇ at fixed f by
        # central differences of the (quadratic-in-ṗ) Ṫż term.
        s = robot.s
        A = np.zeros((s, s))
        h = 1e-6
        for j in range(3):
            e = np.zeros(s)
            e[j] = h
            hi, lo = self.accelerations(robot, q, qd + e, f)[0], self.accelerations(robot, q, qd - e, f)[0]
            A[:, j] = (hi - lo) / (2 * h)
        return Dynamics(qdd, lam, A)


@dataclass(frozen=True)
class Penalty:
    """Penalty formulation, eq 10: (M + αΦ_qᵀΦ_q) q̈ = f − αΦ_qᵀ[(Φ̇_q + 2ξωΦ_q) q̇ + ω²Φ].

    In the notation of eqs 22–24: M̄ = M + αΦ_qᵀΦ_q, C̄ = αΦ_qᵀ(Φ̇_q + 2ξωΦ_q), k̄ = αω²Φ_qᵀΦ;
    A_vv = −M̄⁻¹C̄. Solved through the push-through identity M̄⁻¹αΦ_qᵀ = M^{−½} W, W = Bᵀ(I/α + BBᵀ)⁻¹,
    B = Φ_q M^{−½}: q̈ = M⁻¹f + M^{−½} W b with Udwadia–Kalaba's b (χ = ξω, φ = ω), λ = −(I/α + BBᵀ)⁻¹ b,
    A_vv = −M^{−½} W (Φ̇_q + 2ξωΦ_q) — the same equations with an n × n system of cond(BBᵀ) in place of
    M̄'s (≈ 4.5e10 at α = 1e7, whose round-off the filter amplified). As α → ∞, W → B⁺: Udwadia–Kalaba
    (ERRATA 2).
    """

    alpha: float = 1e7
    xi: float = 1.0
    omega: float = 10.0
    name: ClassVar[str] = "penalty"
    parameters: ClassVar[tuple[str, ...]] = ("alpha", "xi", "omega")
    stabilisation: ClassVar[tuple[str, ...]] = ("xi", "omega")  # the parameters check_stability judges
    baumgarte_names: ClassVar[tuple[str, str]] = ("xi*omega", "omega")  # what (χ, φ) of baumgarte() are
    kernel: ClassVar[int | None] = 0

    def baumgarte(self) -> tuple[float, float] | None:
        return (self.xi * self.omega, self.omega)

    def coefficients(self) -> tuple[float, float, float]:
        """The compiled kernels' (c1, c2, c3) = (2ξω, ω², α) of eq 10."""
        return float(2.0 * self.xi * self.omega), float(self.omega**2), float(self.alpha)

    def stiffness(self) -> float:
        """The stabilisation's stiffness k of Φ̈ + … + kΦ = 0: ω² (eq 10)."""
        return float(self.omega**2)

    def _regularised(self, B: np.ndarray) -> np.ndarray:
        """I/α + BBᵀ (n × n)."""
        return np.eye(B.shape[0]) * (1.0 / self.alpha) + B @ B.T

    def gen_inverse(self, B: np.ndarray) -> np.ndarray:
        """W = Bᵀ(I/α + BBᵀ)⁻¹ (s × n), the Tikhonov-regularised B⁺."""
        return np.linalg.solve(self._regularised(B), B).T

    def dynamics(self, robot: Robot, q: np.ndarray, qd: np.ndarray, f: np.ndarray) -> Dynamics:
        w = _minv_sqrt(robot)
        Pq = phi_q(robot, q)
        D = phi_q_dot(robot, qd, q) + (2.0 * self.xi * self.omega) * Pq
        B = Pq * w  # Φ_q M^{-1/2}
        W = self.gen_inverse(B)  # (s, n)
        qdd_free = f * (w * w)
        b = -(D @ qd) - self.omega**2 * phi(robot, q) - Pq @ qdd_free
        qdd = qdd_free + w * (W @ b)
        lam = -np.linalg.solve(self._regularised(B), b)  # α(Φ_q q̈ + D q̇ + ω²Φ), eq 8
        A_vv = -(w[:, None] * (W @ D))
        return Dynamics(qdd, lam, A_vv)


@dataclass(frozen=True)
class UdwadiaKalaba:
    """Udwadia–Kalaba with Baumgarte stabilisation, eq 18 (with ERRATA 3–5).

    q̈ = M⁻¹f + M^{−½} B⁺ b,  b = −Φ̇_q q̇ − 2χΦ_q q̇ − φ²Φ − Φ_q M⁻¹ f,  B = Φ_q M^{−½} (eq 16),
    λ = −(BBᵀ)⁺ b = −(B⁺)ᵀ B⁺ b,  A_vv = M⁻¹Ĉ = −M^{−½} B⁺ (Φ̇_q + 2χΦ_q).
    B⁺ by SVD (numpy.linalg.pinv), as the paper's MATLAB ``pinv``.
    """

    chi: float = 1e3
    phi: float = 1e3
    name: ClassVar[str] = "uk"
    parameters: ClassVar[tuple[str, ...]] = ("chi", "phi")
    stabilisation: ClassVar[tuple[str, ...]] = ("chi", "phi")
    baumgarte_names: ClassVar[tuple[str, str]] = ("chi", "phi")
    kernel: ClassVar[int | None] = 1

    def baumgarte(self) -> tuple[float, float] | None:
        return (self.chi, self.phi)

    def coefficients(self) -> tuple[float, float, float]:
        """The compiled kernels' (c1, c2, c3) = (2χ, φ², 0) of eq 18."""
        return float(2.0 * self.chi), float(self.phi**2), 0.0

    def stiffness(self) -> float:
        """The stabilisation's stiffness k of Φ̈ + … + kΦ = 0: φ² (eq 18)."""
        return float(self.phi**2)

    def gen_inverse(self, B: np.ndarray) -> np.ndarray:
        """B⁺ (s × n), by SVD."""
        return np.linalg.pinv(B)

    def dynamics(self, robot: Robot, q: np.ndarray, qd: np.ndarray, f: np.ndarray) -> Dynamics:
        w = _minv_sqrt(robot)
        Pq = phi_q(robot, q)
        D = phi_q_dot(robot, qd, q) + (2.0 * self.chi) * Pq
        B = Pq * w  # Φ_q M^{-1/2}
        Bp = self.gen_inverse(B)  # (s, n)
        qdd_free = f * (w * w)
        b = -(D @ qd) - self.phi**2 * phi(robot, q) - Pq @ qdd_free
        y = Bp @ b
        qdd = qdd_free + w * y
        lam = -(Bp.T @ y)
        A_vv = -(w[:, None] * (Bp @ D))
        return Dynamics(qdd, lam, A_vv)


@dataclass(frozen=True)
class UdwadiaKalabaPhohomsiri(UdwadiaKalaba):
    """Udwadia–Kalaba–Phohomsiri, eq 20 (ERRATA 6): B⁺ replaced by N Bᵀ, N = (BᵀB + VVᵀ)⁻¹.

    V is an orthonormal basis of null(B) (from the SVD of B, as MATLAB's ``null``). N Bᵀ = B⁺
    exactly, so EKF-UK and EKF-UKP agree to round-off.
    """

    name: ClassVar[str] = "ukp"
    kernel: ClassVar[int | None] = 2

    def gen_inverse(self, B: np.ndarray) -> np.ndarray:
        """N Bᵀ = (BᵀB + VVᵀ)⁻¹ Bᵀ (s × n), V an orthonormal basis of null(B)."""
        n, s = B.shape
        _, sv, vt = np.linalg.svd(B)
        rank = int(np.sum(sv > sv[0] * max(n, s) * np.finfo(float).eps)) if sv.size else 0
        V = vt[rank:].T  # (s, s - rank)
        return np.linalg.solve(B.T @ B + V @ V.T, B.T)


def ideal_multipliers(robot: Robot, q: np.ndarray, qd: np.ndarray, f: np.ndarray) -> np.ndarray:
    """λ of the ideal constraints at (q, q̇): the multipliers that keep Φ̈ = 0, without stabilisation.

    λ = (Φ_q M⁻¹ Φ_qᵀ)⁺ (Φ_q M⁻¹ f + Φ̇_q q̇), i.e. Udwadia–Kalaba with χ = φ = 0. The formulations'
    own λ include their constraint-stabilisation forces (Baumgarte φ²Φ, penalty αω²Φ), which are
    numerical, not cable forces: off the manifold (after a Kalman correction) φ²Φ with φ = 1e3 easily
    exceeds the physical tension. Cable tensions are reported from this λ.
    """
    minv = 1.0 / robot.mass_diag
    Pq = phi_q(robot, q)
    G = (Pq * minv) @ Pq.T
    rhs = Pq @ (minv * f) + phi_q_dot(robot, qd, q) @ qd
    return np.linalg.lstsq(G, rhs, rcond=None)[0]


FORMULATIONS = {
    "projection": Projection,
    "penalty": Penalty,
    "uk": UdwadiaKalaba,
    "ukp": UdwadiaKalabaPhohomsiri,
}
