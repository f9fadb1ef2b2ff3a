"""The robot description as the numerical core sees it (parsed from TOML by ``cdpr_cli.config``)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cdpr_cli.core.mechanics.pulleys import Pulleys


def _frozen(a: object, dtype: type = float) -> np.ndarray:
    arr = np.array(a, dtype=dtype)  # always a private copy
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Calibration:
    """The stated 1σ uncertainty of the geometry a robot file gives (the robot's ``[calibration]`` table):
    of every exit-point coordinate and of every l0 (m), independent. The filter carries it as a consider
    covariance (:mod:`cdpr_cli.core.estimators.consider`): the estimate is unchanged, its reported σ includes it."""

    exit_point: float = 0.0
    l0: float = 0.0


@dataclass(frozen=True, eq=False)
class Robot:
    """A point-mass cable-driven robot with ``n`` winch-driven cables, suspended or fully constrained.

    Suspended: every exit point above the end-effector; fully constrained: exit points around it, some
    cables pulling down.

    Generalised coordinates (paper §4.2): ``q = [p; theta]`` with ``s = 3 + n`` entries, where ``p`` is
    the end-effector position (m) and ``theta`` the motor angles (rad). Cable ``i`` has length
    ``l_i = l0_i + r_i theta_i`` (eq 3) and leaves the frame at ``exit_points[i]``; with ``pulleys`` (the robot
    file's optional ``pulley`` per cable, :mod:`cdpr_cli.core.mechanics.pulleys`) it leaves a swivelling pulley there
    instead,
    its length the wrapped arc plus the free segment. ``pulleys`` None: every exit point is fixed (the paper's model).
    """

    name: str
    mass: float
    exit_points: np.ndarray  # (n, 3) m
    winch_radius: np.ndarray  # (n,) m
    motor_inertia: np.ndarray  # (n,) kg m^2 (rotor + winch, reflected to the motor shaft)
    l0: np.ndarray  # (n,) m, cable length at theta = 0
    gravity: float = 9.81  # m/s^2, along -z
    home: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque_constant: np.ndarray | None = None  # (n,) N m/A, None when the file gives none
    coulomb_friction: np.ndarray | None = None  # (n,) N m
    viscous_friction: np.ndarray | None = None  # (n,) N m s/rad
    motor_names: tuple[str, ...] = ()
    angle_sign: np.ndarray | None = None  # (n,) +-1: logged angle = sign * theta + offset
    angle_offset: np.ndarray | None = None  # (n,) rad
    calibration: Calibration | None = None  # stated geometry uncertainty (None: the geometry is taken as exact)
    # the Coulomb level's cogging ripple F_C,i (1 + ρ_i sin(N_i θ_i + φ_i)) (the robot's ``[cogging]`` table):
    # relative amplitude ρ (n,), periods per revolution of θ N (n,), phase φ (n,) rad; ρ = 0: no ripple stated
    coulomb_ripple: np.ndarray | None = None
    cogging_periods: np.ndarray | None = None
    cogging_phase: np.ndarray | None = None
    pulleys: Pulleys | None = None  # swivelling exit pulleys (None: fixed exit points, eq 2)

    def __post_init__(self) -> None:
        n = len(self.exit_points)
        set_ = object.__setattr__
        set_(self, "exit_points", _frozen(self.exit_points).reshape(n, 3))
        for key in ("winch_radius", "motor_inertia", "l0"):
            set_(self, key, _frozen(np.broadcast_to(getattr(self, key), (n,))))
        set_(self, "home", _frozen(self.home).reshape(3))
        zeros = np.zeros(n)
        set_(self, "coulomb_friction", _frozen(zeros if self.coulomb_friction is None else self.coulomb_friction))
        set_(self, "viscous_friction", _frozen(zeros if self.viscous_friction is None else self.viscous_friction))
        set_(self, "angle_sign", _frozen(np.ones(n) if self.angle_sign is None else self.angle_sign))
        set_(self, "angle_offset", _frozen(zeros if self.angle_offset is None else self.angle_offset))
        for key in ("coulomb_ripple", "cogging_periods", "cogging_phase"):
            v = getattr(self, key)
            set_(self, key, _frozen(zeros if v is None else np.broadcast_to(v, (n,))))
        if self.torque_constant is not None:
            set_(self, "torque_constant", _frozen(np.broadcast_to(self.torque_constant, (n,))))
        if self.pulleys is not None and self.pulleys.n != n:
            raise ValueError(f"{self.pulleys.n} pulleys for {n} cables")
        if not self.motor_names:
            set_(self, "motor_names", tuple(f"motor{i + 1}" for i in range(n)))

    @property
    def n(self) -> int:
        """Number of cables (= motors = constraints)."""
        return len(self.exit_points)

    @property
    def s(self) -> int:
        """Number of redundant generalised coordinates, 3 + n."""
        return 3 + self.n

    @property
    def mass_diag(self) -> np.ndarray:
        """Diagonal of the constant mass matrix M (eq 41)."""
        return np.concatenate([np.full(3, self.mass), self.motor_inertia])

    @property
    def has_ripple(self) -> bool:
        """True when the robot file states a cogging ripple of the Coulomb level on some motor."""
        return bool(np.any(self.coulomb_ripple != 0) and np.any(self.coulomb_friction != 0))

    def coulomb_level(self, theta: np.ndarray) -> np.ndarray:
        """F_C(θ) = F̄_C (1 + ρ sin(N θ + φ)) at motor angles ``theta`` (..., n): the ripple of the
        Coulomb level with the motor's cogging (paper §5.4: 0.15–0.21 N m around 0.18)."""
        return self.coulomb_friction * (1.0 + self.coulomb_ripple * np.sin(self.cogging_periods * theta
                                                                            + self.cogging_phase))

    def geometry_sigma(self) -> np.ndarray | None:
        """1σ of the geometry parameters g = [a_1x, a_1y, a_1z, …, a_nz, l0_1 … l0_n] (4n,), or None when the
        robot states no calibration uncertainty (or a zero one): the order of
        :mod:`cdpr_cli.core.estimators.consider`."""
        c = self.calibration
        if c is None or (c.exit_point == 0.0 and c.l0 == 0.0):
            return None
        return np.concatenate([np.full(3 * self.n, float(c.exit_point)), np.full(self.n, float(c.l0))])

    def ripple_torque_sigma(self) -> np.ndarray | None:
        """1σ (n,) of the torque the compensation of a stated ripple may leave on each motor: ρ F̄_C/√2 (the ripple's
        RMS), None without a stated ripple. It is a bias, not white noise: the filter carries it as a consider
        parameter (:mod:`cdpr_cli.core.estimators.consider`), since an unobserved motor's angle is not known to the
        fraction of
        a ripple period that compensating it needs."""
        if not self.has_ripple:
            return None
        return self.coulomb_friction * self.coulomb_ripple / np.sqrt(2.0)

    def consider_sigma(self) -> np.ndarray | None:
        """1σ of the consider parameters: the geometry's 4n (:meth:`geometry_sigma`, zeros when unstated), then with a
        stated ripple one torque bias per motor (:meth:`ripple_torque_sigma`); None when neither is stated."""
        g, t = self.geometry_sigma(), self.ripple_torque_sigma()
        if t is None:
            return g
        return np.concatenate([np.zeros(4 * self.n) if g is None else g, t])

    def cable_lengths(self, theta: np.ndarray) -> np.ndarray:
        """Eq 3, l = l0 + r theta, for any leading shape of ``theta`` (..., n)."""
        return self.l0 + self.winch_radius * np.asarray(theta)

    def with_mass_scale(self, k: float) -> Robot:
        """The same robot with m and every J scaled by ``k`` (paper §4.5's 20 % mismatch: k = 1.2)."""
        return replace(self, mass=self.mass * k, motor_inertia=self.motor_inertia * k)

    def with_geometry(self, exit_points: np.ndarray, l0: np.ndarray) -> Robot:
        return replace(self, exit_points=exit_points, l0=l0)
