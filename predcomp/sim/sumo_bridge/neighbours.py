"""Sorting the ego's context subscription into neighbour slots and footprints (pure).

`classify_neighbours` fills the follower and adjacent-lane slots of an `EgoObservation`;
`nearby_vehicles` gives every subscribed vehicle's footprint. Both work on the raw
``{vehicle_id: {var_id: value}}`` results, so they need no running SUMO.
"""

from __future__ import annotations

import math
from typing import Any

from predcomp.sim.sumo_bridge.conventions import (
    _VAR_ACCELERATION,
    _VAR_ANGLE,
    _VAR_LANE_INDEX,
    _VAR_LANEPOSITION,
    _VAR_LENGTH,
    _VAR_POSITION,
    _VAR_ROAD_ID,
    _VAR_SPEED,
    _VAR_WIDTH,
    INVALID_DOUBLE_VALUE,
    INVALID_INT_VALUE,
    _finite,
    nav_deg_to_yaw,
)
from predcomp.sim.sumo_bridge.records import NearbyVehicle, Neighbour


def classify_neighbours(
    ego_edge_id: str,
    ego_lane_index: int,
    ego_lane_pos_m: float,
    ego_xy_m: tuple[float, float],
    ego_yaw_rad: float,
    ego_lateral_offset_m: float,
    ego_length_m: float,
    lane_width_m: float,
    others: dict[str, dict[int, Any]],
) -> dict[str, Neighbour]:
    """Sort context-subscription results into follower and adjacent-lane slots (pure).

    On the ego's edge the lane index and the lane positions decide (exact along the
    road); on another edge (ahead across a junction, behind on the previous edge) the
    front-bumper displacement projected on the ego's heading decides, and the lateral
    lane offset is rounded to whole lane widths (approximate in tight curves).

    Parameters
    ----------
    ego_edge_id, ego_lane_index, ego_lane_pos_m
        Where SUMO has the ego (front bumper), m.
    ego_xy_m
        Ego front bumper, m.
    ego_yaw_rad
        Ego heading, rad CCW from +x.
    ego_lateral_offset_m
        Ego offset from its lane centre, m, left positive.
    ego_length_m
        Ego length, m (for followers' gaps).
    lane_width_m
        Width of the ego's lane, m.
    others
        ``{vehicle_id: {var_id: value}}`` with speed, position, length, road id, lane
        index and lane position.

    Returns
    -------
    dict
        Keys ``follower``, ``left_leader``, ``left_follower``, ``right_leader``,
        ``right_follower``; the nearest vehicle of each slot (missing slots absent).
    """
    best: dict[str, tuple[float, Neighbour]] = {}
    cos_y, sin_y = math.cos(ego_yaw_rad), math.sin(ego_yaw_rad)
    for vid, var in others.items():
        length = var.get(_VAR_LENGTH)
        speed = var.get(_VAR_SPEED)
        if not _finite(length) or not _finite(speed):
            continue
        road = var.get(_VAR_ROAD_ID, "")
        lane_index = var.get(_VAR_LANE_INDEX, INVALID_INT_VALUE)
        lane_pos = var.get(_VAR_LANEPOSITION, INVALID_DOUBLE_VALUE)
        if road == ego_edge_id and lane_index != INVALID_INT_VALUE and _finite(lane_pos):
            d_lane = int(lane_index) - ego_lane_index
            ds = float(lane_pos) - ego_lane_pos_m
        else:
            pos = var.get(_VAR_POSITION)
            if pos is None or not (_finite(pos[0]) and _finite(pos[1])):
                continue
            dx, dy = pos[0] - ego_xy_m[0], pos[1] - ego_xy_m[1]
            ds = dx * cos_y + dy * sin_y  # longitudinal, ego frame
            lat = -dx * sin_y + dy * cos_y + ego_lateral_offset_m  # from the ego lane centre
            d_lane = round(lat / lane_width_m) if lane_width_m > 0 else 0
        if d_lane not in (-1, 0, 1):
            continue
        ahead = ds >= 0.0
        if d_lane == 0 and ahead:
            continue  # the same-lane leader comes from SUMO's getLeader
        gap = ds - float(length) if ahead else -ds - ego_length_m
        side = {1: "left_", -1: "right_", 0: ""}[d_lane]
        slot = side + ("leader" if ahead else "follower")
        if slot not in best or abs(ds) < best[slot][0]:
            best[slot] = (abs(ds), Neighbour(vid, gap, float(speed)))
    return {slot: nb for slot, (_, nb) in best.items()}


def nearby_vehicles(
    ego_edge_id: str,
    ego_lane_index: int,
    ego_xy_m: tuple[float, float],
    ego_yaw_rad: float,
    ego_lateral_offset_m: float,
    lane_width_m: float,
    others: dict[str, dict[int, Any]],
    ego_id: str = "",
) -> tuple[NearbyVehicle, ...]:
    """The context-subscription results as footprints (pure; vehicles with an invalid
    position, angle, size or speed are left out), sorted by id (deterministic order).

    Parameters are those of `classify_neighbours`, and ``ego_id``: SUMO's context
    subscription includes the ego itself, which is left out.
    """
    out = []
    cos_y, sin_y = math.cos(ego_yaw_rad), math.sin(ego_yaw_rad)
    for vid in sorted(others):
        if vid == ego_id:
            continue
        var = others[vid]
        pos, angle = var.get(_VAR_POSITION), var.get(_VAR_ANGLE)
        length, width, speed = var.get(_VAR_LENGTH), var.get(_VAR_WIDTH), var.get(_VAR_SPEED)
        if pos is None or not (_finite(pos[0]) and _finite(pos[1]) and _finite(angle) and _finite(length)
                               and _finite(width) and _finite(speed)):
            continue
        accel = var.get(_VAR_ACCELERATION)
        lane_index = var.get(_VAR_LANE_INDEX, INVALID_INT_VALUE)
        if var.get(_VAR_ROAD_ID, "") == ego_edge_id and lane_index != INVALID_INT_VALUE:
            d_lane = int(lane_index) - ego_lane_index
        else:
            dx, dy = pos[0] - ego_xy_m[0], pos[1] - ego_xy_m[1]
            lat = -dx * sin_y + dy * cos_y + ego_lateral_offset_m
            d_lane = round(lat / lane_width_m) if lane_width_m > 0 else 0
        out.append(NearbyVehicle(
            str(vid), float(pos[0]), float(pos[1]), nav_deg_to_yaw(float(angle)), float(length), float(width),
            float(speed), float(accel) if _finite(accel) else math.nan, d_lane,
        ))  # fmt: skip
    return tuple(out)
