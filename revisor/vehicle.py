"""Vehicle parameters and actuator limits, defined once for every role.

``VehicleParams`` is a vehicle's shape and actuators (what the maps, scenarios and simulated vehicles are
drawn for); ``Limits`` is the part of it the revision core needs (the bounds of ``u = [a, tan delta]``,
eq. (whole cbf)). Defaults: a full-size passenger car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

__all__ = ["Limits", "VehicleParams"]


@dataclass(frozen=True)
class Limits:
    """Actuator bounds of the ego (defaults: a full-size passenger car)."""

    accel_min_mps2: float = -6.0
    accel_max_mps2: float = 3.0
    steer_max_rad: float = 0.5


@dataclass(frozen=True)
class VehicleParams:
    """Shape and actuator limits of one vehicle. Defaults: a full-size passenger car."""

    length_m: float = 4.5
    width_m: float = 1.8
    wheelbase_m: float = 2.7
    accel_min_mps2: float = -6.0  # full braking
    accel_max_mps2: float = 3.0
    steer_max_rad: float = 0.5  # front wheel angle
    steer_rate_max_radps: float = 1.0
    speed_max_mps: float = 40.0
    actuator_tau_s: float = 0.1  # first-order lag of acceleration and steer

    @property
    def limits(self) -> Limits:
        """The actuator bounds the revision respects for this vehicle."""
        return Limits(self.accel_min_mps2, self.accel_max_mps2, self.steer_max_rad)

    def scaled(self, factor: float) -> VehicleParams:
        """The same vehicle at ``factor`` scale (lengths and, by Froude similarity, speeds scale)."""
        return replace(
            self,
            length_m=self.length_m * factor,
            width_m=self.width_m * factor,
            wheelbase_m=self.wheelbase_m * factor,
            speed_max_mps=self.speed_max_mps * math.sqrt(factor),
        )
