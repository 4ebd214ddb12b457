"""SUMO's conventions, without importing SUMO: TraCI ids, "no value" markers, frame conversions.

Holds the TraCI variable ids the bridge subscribes to (and the variable sets of its
subscriptions), SUMO's invalid-value markers with the check that rejects them, and the
conversions between SUMO's frame and predcomp's: SUMO places a vehicle by its front bumper
and measures angles in navigational degrees (0 = north, clockwise); predcomp uses the CG and
yaw in rad counter-clockwise from +x. These conversions live here and nowhere else.
"""

from __future__ import annotations

import math
from typing import Any

#: SUMO's marker for "no value" in double getters (traci.constants.INVALID_DOUBLE_VALUE).
INVALID_DOUBLE_VALUE = -1073741824.0
#: SUMO's marker for "no value" in integer getters (traci.constants.INVALID_INT_VALUE).
INVALID_INT_VALUE = -1073741824

# TraCI variable ids (traci/constants.py, SUMO 1.28); copied so the records and the
# pure helpers of this package need no SUMO import.
_VAR_SPEED = 0x40
_VAR_POSITION = 0x42
_VAR_ANGLE = 0x43
_VAR_LENGTH = 0x44
_VAR_WIDTH = 0x4D
_VAR_ROAD_ID = 0x50
_VAR_LANE_ID = 0x51
_VAR_LANE_INDEX = 0x52
_VAR_LANEPOSITION = 0x56
_VAR_LEADER = 0x68
_VAR_LANEPOSITION_LAT = 0xB8
_VAR_ACCELERATION = 0x72
_VAR_TIME = 0x66
_VAR_DEPARTED_VEHICLES_IDS = 0x74
_VAR_TELEPORT_STARTING_VEHICLES_NUMBER = 0x75
_VAR_ARRIVED_VEHICLES_IDS = 0x7A
_VAR_COLLIDING_VEHICLES_NUMBER = 0x80
_CMD_GET_VEHICLE_VARIABLE = 0xA4

_EGO_VARS = (
    _VAR_POSITION,
    _VAR_ANGLE,
    _VAR_SPEED,
    _VAR_ROAD_ID,
    _VAR_LANE_ID,
    _VAR_LANE_INDEX,
    _VAR_LANEPOSITION,
    _VAR_LANEPOSITION_LAT,
    _VAR_LEADER,
)
# angle, width and acceleration: the footprints and braking of the vehicles around the
# ego (predcomp.sim.interaction), read from the same subscription at no extra call
_CONTEXT_VARS = (_VAR_SPEED, _VAR_POSITION, _VAR_LENGTH, _VAR_ROAD_ID, _VAR_LANE_INDEX, _VAR_LANEPOSITION,
                 _VAR_ANGLE, _VAR_WIDTH, _VAR_ACCELERATION)
_SIM_VARS = (
    _VAR_TIME,
    _VAR_DEPARTED_VEHICLES_IDS,
    _VAR_ARRIVED_VEHICLES_IDS,
    _VAR_TELEPORT_STARTING_VEHICLES_NUMBER,
    _VAR_COLLIDING_VEHICLES_NUMBER,
)


def _finite(value: Any) -> bool:
    """True for a finite number that is not SUMO's INVALID_DOUBLE_VALUE."""
    t = type(value)
    if t is not float and t is not int:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            return False
    return math.isfinite(value) and value != INVALID_DOUBLE_VALUE


# --------------------------------------------------------------------------------------
# Frame conversions (pure)
# --------------------------------------------------------------------------------------


def yaw_to_nav_deg(yaw_rad: float) -> float:
    """Convert a yaw angle to SUMO's navigational angle.

    Parameters
    ----------
    yaw_rad
        Heading in rad, counter-clockwise from +x (east).

    Returns
    -------
    float
        Navigational angle in degrees, 0 = north (+y), clockwise, in [0, 360).
    """
    # SUMO docs, TraCI/Vehicle Value Retrieval "angle": 0 = north, clockwise.
    nav = (90.0 - math.degrees(yaw_rad)) % 360.0
    return 0.0 if nav == 360.0 else nav  # % can round up to 360.0 for tiny negatives


def nav_deg_to_yaw(nav_deg: float) -> float:
    """Convert SUMO's navigational angle to a yaw angle.

    Parameters
    ----------
    nav_deg
        Navigational angle in degrees, 0 = north (+y), clockwise.

    Returns
    -------
    float
        Heading in rad, counter-clockwise from +x, wrapped to [-pi, pi).
    """
    yaw = math.radians(90.0 - nav_deg)
    return (yaw + math.pi) % (2.0 * math.pi) - math.pi


def front_bumper_from_cg(
    x_m: float, y_m: float, yaw_rad: float, cg_to_front_bumper_m: float
) -> tuple[float, float]:
    """Front-bumper centre from the CG position (rigid body, planar).

    Parameters
    ----------
    x_m, y_m
        CG position in the world frame, m.
    yaw_rad
        Heading, rad CCW from +x.
    cg_to_front_bumper_m
        Longitudinal distance CG -> front bumper, m.

    Returns
    -------
    tuple of float
        (x_m, y_m) of the front-bumper centre, m.
    """
    return (x_m + cg_to_front_bumper_m * math.cos(yaw_rad), y_m + cg_to_front_bumper_m * math.sin(yaw_rad))


def cg_from_front_bumper(
    front_bumper_x_m: float, front_bumper_y_m: float, yaw_rad: float, cg_to_front_bumper_m: float
) -> tuple[float, float]:
    """CG position from the front-bumper centre (inverse of :func:`front_bumper_from_cg`).

    Parameters
    ----------
    front_bumper_x_m, front_bumper_y_m
        Front-bumper centre in the world frame, m.
    yaw_rad
        Heading, rad CCW from +x.
    cg_to_front_bumper_m
        Longitudinal distance CG -> front bumper, m.

    Returns
    -------
    tuple of float
        (x_m, y_m) of the CG, m.
    """
    return (
        front_bumper_x_m - cg_to_front_bumper_m * math.cos(yaw_rad),
        front_bumper_y_m - cg_to_front_bumper_m * math.sin(yaw_rad),
    )
