"""The ego's rigid-body state as the plant reports it and every controller takes it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleState:
    """Ego state at the CG in the world frame (SUMO's: x east, y north, m).

    Attributes
    ----------
    x_m, y_m
        CG position, m.
    yaw_rad
        Heading, rad, counter-clockwise from +x.
    vx_mps, vy_mps
        Body-frame longitudinal / lateral (left positive) velocity, m/s.
    yaw_rate_radps
        Yaw rate, rad/s, counter-clockwise positive.
    steer_rad
        Actual road-wheel angle (the plant's actuator state), rad, left positive.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    steer_rad: float

    @classmethod
    def from_mapping(cls, values: dict[str, float]) -> VehicleState:
        """Build from a mapping holding at least this class's field names
        (e.g. ``dict(zip(plant.STATE_NAMES, x))``)."""
        return cls(**{f: float(values[f]) for f in cls.__dataclass_fields__})

    def as_array(self) -> np.ndarray:
        """(x_m, y_m, yaw_rad, vx_mps, vy_mps, yaw_rate_radps, steer_rad) as an array."""
        return np.array([self.x_m, self.y_m, self.yaw_rad, self.vx_mps, self.vy_mps,
                         self.yaw_rate_radps, self.steer_rad])
