"""Sensor models of the simulator: motor angle (encoder or resolver) and motor effort (current or torque).

Each model turns true values plus a row of standard-normal draws (the simulator draws them all up
front from one seeded generator, so a seed reproduces a log bit for bit) into what a drive reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Encoder:
    """Incremental encoder with ``ppr`` pulses per revolution read in 4× (quadrature) decoding.

    Paper §4.2: 150 ppr → 600 counts/rev, step 2π/600 rad. The reading is the true angle rounded to the
    nearest count (the robot is assumed homed, so count 0 is θ = 0); quantisation is the only error.
    """

    ppr: int = 150

    @property
    def step(self) -> float:
        """Angle of one count, 2π/(4 ppr) rad."""
        return 2.0 * np.pi / (4 * self.ppr)

    def measure(self, theta: np.ndarray, z: np.ndarray) -> np.ndarray:
        del z  # an encoder has no noise besides quantisation
        return self.step * np.round(theta / self.step)

    def describe(self) -> dict[str, object]:
        return {"kind": "encoder", "ppr": self.ppr, "counts_per_rev": 4 * self.ppr, "step_rad": self.step}


@dataclass(frozen=True)
class Resolver:
    """Resolver with a resolver-to-digital converter of ``bits`` bits and Gaussian noise ``noise`` (rad, 1σ).

    Paper §5.1: "high-resolution and low-noise". Defaults: 16 bits (step 2π/65536 = 9.6e-5 rad) and
    noise 5e-5 rad added before the conversion, so a reading is step · round((θ + noise·z)/step).
    """

    bits: int = 16
    noise: float = 5e-5

    @property
    def step(self) -> float:
        return 2.0 * np.pi / 2**self.bits

    def measure(self, theta: np.ndarray, z: np.ndarray) -> np.ndarray:
        return self.step * np.round((theta + self.noise * z) / self.step)

    def describe(self) -> dict[str, object]:
        return {"kind": "resolver", "bits": self.bits, "step_rad": self.step, "noise_rad": self.noise}


AngleSensor = Encoder | Resolver


@dataclass(frozen=True, eq=False)
class CurrentSensor:
    """Drive-reported motor current: commanded torque / k_t plus Gaussian noise ``noise`` (A, 1σ)."""

    torque_constant: np.ndarray  # (n,) N m/A
    noise: float = 0.01
    kind = "current"

    def measure(self, tau: np.ndarray, z: np.ndarray) -> np.ndarray:
        return tau / self.torque_constant + self.noise * z

    def describe(self) -> dict[str, object]:
        return {"kind": "current", "noise_A": self.noise,
                "torque_constant_Nm_per_A": [float(k) for k in self.torque_constant]}


@dataclass(frozen=True)
class TorqueSensor:
    """Drive-reported torque (used when the robot file gives no torque constant): τ + noise (N m, 1σ)."""

    noise: float = 0.003
    kind = "torque"

    def measure(self, tau: np.ndarray, z: np.ndarray) -> np.ndarray:
        return tau + self.noise * z

    def describe(self) -> dict[str, object]:
        return {"kind": "torque", "noise_Nm": self.noise}


EffortSensor = CurrentSensor | TorqueSensor
