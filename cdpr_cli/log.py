"""The one in-memory log type that every reader returns and every writer takes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

EffortKind = Literal["current", "torque"]


def frozen(a: np.ndarray) -> np.ndarray:
    """``a`` made read-only when it owns its data, so that :class:`Log` adopts it instead of copying it.

    For readers handing over arrays they just built: an hour-long log is not held twice while read.
    """
    if a.flags.owndata:
        a.setflags(write=False)
    return a


def _ro(a: np.ndarray | None, ndim: int) -> np.ndarray | None:
    if a is None:
        return None
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.owndata and not a.flags.writeable:
        arr = a  # already frozen by its owner (a reader's fresh array): nothing can change it, no copy needed
    else:
        arr = np.array(a, dtype=float)
    if arr.ndim != ndim:
        raise ValueError(f"expected a {ndim}-D array, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


TRUTH_FIELDS = ("p", "v", "theta", "omega", "tension")
# a rigid platform's truth besides TRUTH_FIELDS (p, v are then its frame origin's): a point mass has none
ORIENTATION_FIELDS = ("quaternion", "angular_velocity")
# the log columns of each truth field (CSV names; ``_i`` = one per motor)
TRUTH_COLUMNS = {"p": "true_x/y/z", "v": "true_vx/vy/vz", "theta": "true_theta_i", "omega": "true_omega_i",
                 "tension": "true_tension_i"}


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth carried by the log (simulated, or measured in part), one row per sample.

    A field is None when the log does not carry it (partial truth: e.g. positions and angles, no
    tensions); :attr:`missing` names those, and every present field is evaluated.
    """

    p: np.ndarray | None = None  # (N, 3) end-effector position, m
    v: np.ndarray | None = None  # (N, 3) end-effector velocity, m/s
    theta: np.ndarray | None = None  # (N, n) motor angles, rad
    omega: np.ndarray | None = None  # (N, n) motor speeds, rad/s
    tension: np.ndarray | None = None  # (N, n) cable tensions, N
    quaternion: np.ndarray | None = None  # (N, 4) rigid platform: orientation (qw, qx, qy, qz), unit, world frame
    angular_velocity: np.ndarray | None = None  # (N, 3) rigid platform: angular velocity, world frame, rad/s

    def __post_init__(self) -> None:
        for key in TRUTH_FIELDS + ORIENTATION_FIELDS:
            object.__setattr__(self, key, _ro(getattr(self, key), 2))
        if not self.present:
            raise ValueError("a Truth needs at least one field")

    @property
    def present(self) -> tuple[str, ...]:
        return tuple(k for k in TRUTH_FIELDS if getattr(self, k) is not None)

    @property
    def missing(self) -> tuple[str, ...]:
        return tuple(k for k in TRUTH_FIELDS if getattr(self, k) is None)

    @property
    def complete(self) -> bool:
        return not self.missing

    def slice(self, sl: slice | np.ndarray) -> Truth:
        keys = self.present + tuple(k for k in ORIENTATION_FIELDS if getattr(self, k) is not None)
        return Truth(**{k: getattr(self, k)[sl] for k in keys})


@dataclass(frozen=True, eq=False)
class Log:
    """Motor angles and efforts sampled at times ``t``.

    * ``t`` — (N,) seconds since ``t0_ns`` (float64); ``t0_ns`` — absolute time of t = 0 (ns since epoch,
      0 when unknown).
    * ``theta`` — (N, n) measured motor angles (rad); NaN marks a missing value.
    * ``effort`` — (N, n) motor currents (A) when ``effort_kind == "current"``, torques (N m) otherwise.
    * ``truth`` — ground truth when the log was simulated, else None.
    * ``motor_names`` — channel names in column order; ``robot_name``, ``source`` (file path),
      ``metadata`` (free-form strings, e.g. the simulator's settings or an embedded robot TOML).
    """

    t: np.ndarray
    theta: np.ndarray
    effort: np.ndarray
    effort_kind: EffortKind = "torque"
    t0_ns: int = 0
    truth: Truth | None = None
    motor_names: tuple[str, ...] = ()
    robot_name: str = ""
    source: str = ""
    metadata: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "t", _ro(self.t, 1))
        set_(self, "theta", _ro(self.theta, 2))
        set_(self, "effort", _ro(self.effort, 2))
        if self.effort_kind not in ("current", "torque"):
            raise ValueError(f"effort_kind must be 'current' or 'torque', not {self.effort_kind!r}")
        N, n = self.theta.shape
        if self.t.shape != (N,) or self.effort.shape != (N, n):
            raise ValueError(f"inconsistent shapes: t {self.t.shape}, theta {self.theta.shape}, "
                             f"effort {self.effort.shape}")
        if not self.motor_names:
            set_(self, "motor_names", tuple(f"motor{i + 1}" for i in range(n)))
        if len(self.motor_names) != n:
            raise ValueError(f"{len(self.motor_names)} motor names for {n} motors")
        set_(self, "t0_ns", int(self.t0_ns))
        set_(self, "metadata", dict(self.metadata))

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_motors(self) -> int:
        return int(self.theta.shape[1])

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.n_samples else 0.0

    @property
    def has_truth(self) -> bool:
        return self.truth is not None

    def slice(self, sl: slice | np.ndarray) -> Log:
        """A sub-log (rows ``sl``), truth included."""
        return Log(
            t=self.t[sl], theta=self.theta[sl], effort=self.effort[sl], effort_kind=self.effort_kind,
            t0_ns=self.t0_ns, truth=None if self.truth is None else self.truth.slice(sl),
            motor_names=self.motor_names, robot_name=self.robot_name, source=self.source,
            metadata=self.metadata,
        )
