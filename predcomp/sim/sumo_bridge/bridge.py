"""The bridge to SUMO: starting, stepping and closing a simulation, and the ego's two-way link.

This module owns everything that touches libsumo or TraCI (it is the only module that
imports them, and it does so lazily inside functions, so the numerical core imports
without SUMO). It starts SUMO with deliberately chosen, recorded options, adds or adopts
the externally driven ego vehicle, pushes the plant's pose into SUMO every step
(`moveToXY` on the front bumper + `setSpeed`), and reads back SUMO's view of the ego and
its surroundings (leader, followers and neighbours in the adjacent lanes) through
subscriptions. Every backend exception and every invalid value SUMO returns is turned
into :class:`predcomp.errors.SumoError` with a readable reason; the frame and unit
conventions (SUMO world frame, yaw in rad counter-clockwise from +x vs. SUMO's
navigational degrees) are converted here and nowhere else.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import re
import shutil
import socket
import subprocess
import tempfile
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from predcomp.errors import SumoError, UsageError

logger = logging.getLogger(__name__)

#: SUMO's marker for "no value" in double getters (traci.constants.INVALID_DOUBLE_VALUE).
INVALID_DOUBLE_VALUE = -1073741824.0
#: SUMO's marker for "no value" in integer getters (traci.constants.INVALID_INT_VALUE).
INVALID_INT_VALUE = -1073741824

_BACKENDS = ("libsumo", "traci")
_COLLISION_ACTIONS = ("none", "warn", "teleport", "remove")
#: SUMO steps between two reads of its message log (forwarded to logging; also on failure / close).
LOG_FORWARD_STEPS = 20

# TraCI variable ids (traci/constants.py, SUMO 1.28); copied so the dataclasses and the
# pure helpers below need no SUMO import.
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
#: SUMO's warning when a vehicle brakes at its emergency deceleration (MSVehicle.cpp, 1.28):
#: "Vehicle 'v' performs emergency braking on lane 'l' with decel=7.00, wished=4.00,
#: severity=1.00, time=3.30."
_EMERGENCY_BRAKING = re.compile(
    r"Vehicle '(?P<id>[^']+)' performs emergency braking[^\n]*?decel=(?P<decel>-?\d+(?:\.\d+)?)"
    r"[^\n]*?time=(?P<time>-?\d+(?:\.\d+)?)"
)
_SIM_VARS = (
    _VAR_TIME,
    _VAR_DEPARTED_VEHICLES_IDS,
    _VAR_ARRIVED_VEHICLES_IDS,
    _VAR_TELEPORT_STARTING_VEHICLES_NUMBER,
    _VAR_COLLIDING_VEHICLES_NUMBER,
)

# The one live libsumo bridge of this process (libsumo holds one simulation per process;
# a second libsumo.start silently replaces the first). A weak reference, so a bridge that
# was dropped without close() does not block the process forever.
_libsumo_owner: weakref.ReferenceType[SumoBridge] | None = None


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


# --------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------


class InvalidEgoState(SumoError):
    """SUMO reported the ego's position, angle or speed as INVALID_DOUBLE_VALUE (seen in
    the step a vehicle departs after an earlier simulation in the same process)."""


@dataclass(frozen=True)
class SumoOptions:
    """How SUMO is started; every field ends up on the recorded command line.

    Parameters
    ----------
    step_length_s
        SUMO step = control period, s (``--step-length``).
    seed
        SUMO's random seed (``--seed``); never ``--random``.
    lateral_resolution_m
        Sublane resolution, m (``--lateral-resolution``); ``None`` = sublane model off.
        With it off, vehicles belong to exactly one lane: traffic in the target lane does
        not see the ego until its centre crosses the lane border.
    collision_action
        ``--collision.action``: ``"warn"`` (default: collisions are counted, nobody is
        removed), ``"none"``, ``"teleport"`` or ``"remove"``.
    time_to_teleport_s
        ``--time-to-teleport``, s; -1 = never teleport jammed vehicles.
    gui
        Run ``sumo-gui`` (only with the ``traci`` backend) to watch the run.
    extra_args
        Further SUMO options appended verbatim (e.g. ``("--delay", "50")``).
    context_range_m
        Neighbour search range up- and downstream of the ego, m (leader look-ahead too).
    """

    step_length_s: float = 0.05
    seed: int = 42
    lateral_resolution_m: float | None = 0.5
    collision_action: str = "warn"
    time_to_teleport_s: float = -1
    gui: bool = False
    extra_args: tuple[str, ...] = ()
    context_range_m: float = 150.0

    def __post_init__(self) -> None:
        problems: list[str] = []
        if not (isinstance(self.step_length_s, (int, float)) and math.isfinite(self.step_length_s)) or not (
            0.0 < self.step_length_s <= 1.0
        ):
            problems.append(f"step_length_s: must be in (0, 1] s, got {self.step_length_s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**31:
            problems.append(f"seed: must be an integer in [0, 2**31), got {self.seed!r}")
        if self.lateral_resolution_m is not None and not (
            isinstance(self.lateral_resolution_m, (int, float))
            and math.isfinite(self.lateral_resolution_m)
            and self.lateral_resolution_m > 0.0
        ):
            problems.append(f"lateral_resolution_m: must be > 0 m or None, got {self.lateral_resolution_m!r}")
        if self.collision_action not in _COLLISION_ACTIONS:
            problems.append(f"collision_action: must be one of {_COLLISION_ACTIONS}, got {self.collision_action!r}")
        if not (isinstance(self.time_to_teleport_s, (int, float)) and math.isfinite(self.time_to_teleport_s)):
            problems.append(f"time_to_teleport_s: must be a finite number, got {self.time_to_teleport_s!r}")
        if not isinstance(self.extra_args, tuple) or not all(isinstance(a, str) for a in self.extra_args):
            problems.append(f"extra_args: must be a tuple of strings, got {self.extra_args!r}")
        if not (
            isinstance(self.context_range_m, (int, float))
            and math.isfinite(self.context_range_m)
            and self.context_range_m > 0.0
        ):
            problems.append(f"context_range_m: must be > 0 m, got {self.context_range_m!r}")
        if problems:
            raise UsageError("invalid SUMO options:\n" + "\n".join(problems))

    def sumo_args(self) -> list[str]:
        """SUMO command-line options for these settings (no binary, no input files).

        Returns
        -------
        list of str
            Options in the order they are passed to SUMO.
        """
        args = [
            "--step-length", repr(float(self.step_length_s)),
            "--seed", str(self.seed),
            "--collision.action", self.collision_action,
            "--collision.check-junctions", "true",
            "--time-to-teleport", repr(float(self.time_to_teleport_s)),
            "--no-step-log", "true",
        ]  # fmt: skip
        if self.lateral_resolution_m is not None:
            args += ["--lateral-resolution", repr(float(self.lateral_resolution_m))]
        if self.gui:
            args += ["--start", "true", "--quit-on-end", "true"]
        return args + list(self.extra_args)


@dataclass(frozen=True)
class Neighbour:
    """One surrounding vehicle as seen from the ego (or its absence).

    Parameters
    ----------
    vehicle_id
        SUMO id; ``""`` when there is none in range.
    gap_m
        Bumper-to-bumper gap along the road, m: leader's rear minus ego's front bumper for
        vehicles ahead, ego's rear minus follower's front bumper for vehicles behind.
        Negative = longitudinal overlap (side by side). ``inf`` when there is none.
    speed_mps
        Its speed, m/s; NaN when there is none.
    """

    vehicle_id: str = ""
    gap_m: float = math.inf
    speed_mps: float = math.nan

    @property
    def present(self) -> bool:
        """True when a vehicle occupies this slot."""
        return self.vehicle_id != ""


NO_NEIGHBOUR = Neighbour()


@dataclass(frozen=True)
class NearbyVehicle:
    """One vehicle of the ego's context subscription (leader and follower in the ego's
    lane and the two adjacent lanes, within the context range), as SUMO has it.

    Parameters
    ----------
    vehicle_id
        SUMO id.
    front_bumper_x_m, front_bumper_y_m
        Front-bumper centre, world frame, m.
    yaw_rad
        Heading, rad CCW from +x.
    length_m, width_m
        Dimensions, m.
    speed_mps
        Speed, m/s.
    accel_mps2
        SUMO's acceleration over the last step, m/s^2 (negative = braking); NaN if unknown.
    lane_offset
        Its lane relative to the ego's lane (+1 = left): from the lane indices on the
        ego's edge, else its lateral displacement rounded to lane widths (as
        `classify_neighbours` does).
    """

    vehicle_id: str
    front_bumper_x_m: float
    front_bumper_y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    speed_mps: float
    accel_mps2: float
    lane_offset: int


@dataclass(frozen=True)
class EgoObservation:
    """SUMO's view of the ego after the last step (read from subscriptions).

    Positions are the centre of the **front bumper** (SUMO's vehicle position), world
    frame, m. Lane quantities are NaN / -1 / ``""`` when the ego is off the road.

    Parameters
    ----------
    time_s
        Simulation time of the observation, s.
    front_bumper_x_m, front_bumper_y_m
        SUMO's position of the ego, m.
    angle_nav_deg
        SUMO's angle, navigational degrees (0 = north, clockwise).
    yaw_rad
        The same angle as yaw, rad CCW from +x.
    speed_mps
        SUMO's speed of the ego, m/s.
    edge_id, lane_id
        Edge (road) and lane ids SUMO has the ego on (``lane_id == ""`` off road).
    lane_index
        Lane index on the edge, 0 = rightmost; -1 off road.
    lane_count
        Number of lanes of ``edge_id``; 0 off road.
    lane_pos_m
        Front-bumper position along the lane, m.
    lateral_offset_m
        Lateral offset of the ego from its lane's centre line, m, positive = left.
    on_road
        False when SUMO does not place the ego on any lane.
    push_error_m
        Distance between SUMO's position and the last pushed front-bumper position, m;
        NaN when nothing has been pushed yet.
    leader, follower
        Same-lane vehicle ahead (SUMO's ``getLeader``) / behind.
    left_leader, left_follower, right_leader, right_follower
        Nearest vehicles ahead / behind in the adjacent lanes.
    nearby
        Every vehicle of the context subscription with its footprint (`NearbyVehicle`).
    """

    time_s: float
    front_bumper_x_m: float
    front_bumper_y_m: float
    angle_nav_deg: float
    yaw_rad: float
    speed_mps: float
    edge_id: str
    lane_id: str
    lane_index: int
    lane_count: int
    lane_pos_m: float
    lateral_offset_m: float
    on_road: bool
    push_error_m: float
    leader: Neighbour = NO_NEIGHBOUR
    follower: Neighbour = NO_NEIGHBOUR
    left_leader: Neighbour = NO_NEIGHBOUR
    left_follower: Neighbour = NO_NEIGHBOUR
    right_leader: Neighbour = NO_NEIGHBOUR
    right_follower: Neighbour = NO_NEIGHBOUR
    nearby: tuple[NearbyVehicle, ...] = ()


@dataclass(frozen=True)
class CollisionRecord:
    """One collision SUMO reported in a step.

    Parameters
    ----------
    collider_id, victim_id
        Vehicle ids (the collider is the one that ran into the victim).
    kind
        SUMO's collision type (e.g. ``"collision"``, ``"frontal"``, ``"junction"``).
    lane_id
        Lane where it happened.
    pos_m
        Position along that lane, m.
    involves_ego
        True when the ego is collider or victim.
    """

    collider_id: str
    victim_id: str
    kind: str
    lane_id: str
    pos_m: float
    involves_ego: bool


@dataclass(frozen=True)
class StepReport:
    """What happened in one SUMO step.

    Parameters
    ----------
    time_s
        Simulation time after the step, s.
    collisions
        Collisions reported in this step. With ``collision.action = warn`` an overlap
        that lasts is reported again every step; ``new_ego_collision`` marks the first.
    ego_collision
        True when any collision of this step involves the ego.
    new_ego_collision
        True when the ego collided with a vehicle it had not collided with before.
    teleports
        Vehicles that started a teleport in this step.
    departed_ids, arrived_ids
        Vehicles inserted / removed in this step.
    ego_present
        Whether the ego is in the simulation after the step.
    ego_arrived
        True when the ego left the simulation in this step (end of route).
    """

    time_s: float
    collisions: tuple[CollisionRecord, ...] = ()
    ego_collision: bool = False
    new_ego_collision: bool = False
    teleports: int = 0
    departed_ids: tuple[str, ...] = ()
    arrived_ids: tuple[str, ...] = ()
    ego_present: bool = False
    ego_arrived: bool = False


@dataclass(frozen=True)
class VehicleSnapshot:
    """SUMO's state of one (non-ego) vehicle, for scripted traffic.

    Parameters
    ----------
    vehicle_id
        SUMO id.
    front_bumper_x_m, front_bumper_y_m
        Front-bumper centre (SUMO's vehicle position), world frame, m.
    yaw_rad
        Heading, rad CCW from +x.
    speed_mps
        Speed, m/s.
    accel_mps2
        Acceleration over the last step, m/s^2 (negative = braking).
    edge_id, lane_id
        Edge and lane SUMO has the vehicle on (``lane_id == ""`` off road).
    lane_index
        Lane index on the edge, 0 = rightmost; -1 off road.
    lane_pos_m
        Front-bumper position along the lane, m.
    lateral_offset_m
        Offset from the lane centre, m, positive = left.
    length_m, width_m
        Vehicle dimensions, m.
    """

    vehicle_id: str
    front_bumper_x_m: float
    front_bumper_y_m: float
    yaw_rad: float
    speed_mps: float
    accel_mps2: float
    edge_id: str
    lane_id: str
    lane_index: int
    lane_pos_m: float
    lateral_offset_m: float
    length_m: float
    width_m: float


@dataclass
class _EgoState:
    """Mutable book-keeping for the ego inside the bridge (not part of the API)."""

    ego_id: str
    length_m: float | None = None
    width_m: float | None = None
    min_gap_m: float = 2.5
    max_speed_mps: float | None = None
    adopted: bool = False  # True: a foreign vehicle we take over when it departs
    present: bool = False
    subscribed: bool = False
    last_push: tuple[float, float] | None = None
    collided_with: set[str] = field(default_factory=set)


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def sumo_binary(gui: bool = False) -> Path:
    """Locate the ``sumo`` (or ``sumo-gui``) executable.

    Looks in the eclipse-sumo wheel, then ``$SUMO_HOME/bin``, then ``PATH``.

    Parameters
    ----------
    gui
        Look for ``sumo-gui`` instead of ``sumo``.

    Returns
    -------
    Path
        The executable.

    Raises
    ------
    SumoError
        If it is nowhere to be found.
    """
    name = "sumo-gui" if gui else "sumo"
    candidates: list[Path] = []
    try:
        import sumo as sumo_wheel  # eclipse-sumo wheel

        candidates.append(Path(sumo_wheel.SUMO_HOME) / "bin" / name)
    except (ImportError, AttributeError):
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "bin" / name)
    for cand in candidates:
        if cand.is_file() and os.access(cand, os.X_OK):
            return cand
    found = shutil.which(name)
    if found:
        return Path(found)
    raise SumoError(f"cannot find the '{name}' executable (install the eclipse-sumo wheel: pip install eclipse-sumo)")


def _finite(value: Any) -> bool:
    """True for a finite number that is not SUMO's INVALID_DOUBLE_VALUE."""
    t = type(value)
    if t is not float and t is not int:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            return False
    return math.isfinite(value) and value != INVALID_DOUBLE_VALUE


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("localhost", 0))
        return int(s.getsockname()[1])


def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0] if text.count("\n") > 5 else text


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


def parse_emergency_braking(text: str) -> list[tuple[float, str, float]]:
    """SUMO's emergency-braking warnings in a message-log text: ``(time_s, vehicle_id, decel_mps2)``."""
    out = []
    for m in _EMERGENCY_BRAKING.finditer(text):
        try:
            out.append((float(m.group("time")), m.group("id"), float(m.group("decel"))))
        except ValueError:
            continue  # a malformed number: not a warning we can use
    return out


# --------------------------------------------------------------------------------------
# The bridge
# --------------------------------------------------------------------------------------


class SumoBridge:
    """One running SUMO simulation with one externally driven ego vehicle.

    Create with :meth:`start`; use as a context manager or call :meth:`close`
    (idempotent). With the ``libsumo`` backend only one bridge may be live per process.

    Typical loop::

        with SumoBridge.start(net, SumoOptions()) as sim:
            sim.add_ego("ego", ["e0", "e1"], 1, 50.0, 20.0, 4.6, 1.8)
            sim.push_ego(x_fb, y_fb, yaw, v)   # place it exactly before it departs
            while ...:
                rep = sim.step()
                obs = sim.ego_observation()
                ... controller, plant ...
                sim.push_ego(x_fb, y_fb, yaw, v)
    """

    def __init__(self, api: Any, backend: str, cmd: list[str], options: SumoOptions, *, _token: object) -> None:
        if _token is not _START_TOKEN:
            raise UsageError("create a SumoBridge with SumoBridge.start(...)")
        self._api = api
        self._backend = backend
        self._cmd = list(cmd)
        self._options = options
        self._closed = False
        self._process: subprocess.Popen[bytes] | None = None
        self._tmpdir: Path | None = None
        self._log_fh: io.TextIOWrapper | None = None
        # (time_s, vehicle_id, decel_mps2) of SUMO's emergency-braking warnings read so far
        self._emergency_brakes: list[tuple[float, str, float]] = []
        self._steps_since_log = 0
        self._errors: tuple[type[BaseException], ...] = ()
        self._ego: _EgoState | None = None
        self._time_s = 0.0
        self._lane_widths: dict[str, float] = {}
        self._lane_counts: dict[str, int] = {}
        self._decel_cache: dict[str, float] = {}  # vehicle id -> vType decel, m/s^2
        self._teleports_total = 0
        self._collisions_total = 0
        self._obs_cache: EgoObservation | None = None
        self._attached = False  # True: the caller owns and steps the simulation (attach)

    # ---- lifecycle -------------------------------------------------------------------

    @classmethod
    def start(
        cls,
        net_file: Path | str | None,
        options: SumoOptions | None = None,
        route_files: Sequence[Path | str] = (),
        additional_files: Sequence[Path | str] = (),
        sumocfg: Path | str | None = None,
        backend: str | None = None,
    ) -> SumoBridge:
        """Start SUMO.

        Parameters
        ----------
        net_file
            SUMO network (``.net.xml``); may be ``None`` when ``sumocfg`` names one.
        options
            Start options; defaults to ``SumoOptions()``.
        route_files, additional_files
            Demand and additional files (``-r``, ``-a``).
        sumocfg
            A SUMO configuration to load (``-c``); the files above are added to it.
        backend
            ``"libsumo"`` (fast, in-process, one per process) or ``"traci"`` (a SUMO
            subprocess over a socket; needed for ``gui``). ``None``: traci when
            ``options.gui`` else libsumo.

        Returns
        -------
        SumoBridge
            The running simulation at time 0.

        Raises
        ------
        SumoError
            A file is missing, SUMO refused to start, or a libsumo bridge is already live.
        UsageError
            Inconsistent arguments (no net and no config, gui with libsumo).
        """
        options = SumoOptions() if options is None else options
        if not isinstance(options, SumoOptions):
            raise UsageError(f"options must be a SumoOptions, got {type(options).__name__}")
        if backend is None:
            backend = "traci" if options.gui else "libsumo"
        if backend not in _BACKENDS:
            raise UsageError(f"backend must be one of {_BACKENDS}, got {backend!r}")
        if options.gui and backend == "libsumo":
            raise UsageError("gui=True needs backend='traci' (libsumo cannot drive sumo-gui)")
        if net_file is None and sumocfg is None:
            raise UsageError("give a net file or a .sumocfg")

        inputs: list[str] = []
        missing: list[str] = []

        def _check(p: Path | str, what: str) -> str:
            path = Path(p)
            if not path.is_file():
                missing.append(f"{what} not found: {path}")
            return str(path.resolve())

        if sumocfg is not None:
            inputs += ["-c", _check(sumocfg, "SUMO configuration")]
        if net_file is not None:
            inputs += ["-n", _check(net_file, "net file")]
        if route_files:
            inputs += ["-r", ",".join(_check(p, "route file") for p in route_files)]
        if additional_files:
            inputs += ["-a", ",".join(_check(p, "additional file") for p in additional_files)]
        if missing:
            raise SumoError("cannot start SUMO: " + "; ".join(missing))

        global _libsumo_owner
        if backend == "libsumo":
            owner = _libsumo_owner() if _libsumo_owner is not None else None
            if owner is not None and not owner._closed:
                raise SumoError(
                    "a libsumo simulation is already running in this process (libsumo holds one per "
                    "process): close it first, or use backend='traci' / separate processes"
                )

        tmpdir = Path(tempfile.mkdtemp(prefix="predcomp_sumo_"))
        user_logs = any(a in ("--error-log", "-l", "--log", "--message-log") for a in options.extra_args)
        log_args = [] if user_logs else ["--error-log", str(tmpdir / "sumo_messages.log")]
        binary = sumo_binary(gui=options.gui)
        cmd = [str(binary), *inputs, *options.sumo_args(), *log_args]
        try:
            if backend == "libsumo":
                bridge = cls._start_libsumo(cmd, options)
            else:
                bridge = cls._start_traci(cmd, options)
        except BaseException:
            shutil.rmtree(tmpdir, ignore_errors=True)
            raise
        bridge._tmpdir = tmpdir
        if log_args:
            with contextlib.suppress(OSError):
                bridge._log_fh = open(log_args[1], encoding="utf-8", errors="replace")  # noqa: SIM115
        bridge._forward_sumo_messages()
        try:
            with bridge._translate("subscribe to simulation variables"):
                bridge._api.simulation.subscribe(list(_SIM_VARS))
        except BaseException:
            bridge.close()
            raise
        logger.info("SUMO started (%s): %s", backend, " ".join(cmd))
        return bridge

    @classmethod
    def attach(cls, api: Any, options: SumoOptions | None = None) -> SumoBridge:
        """Wrap a simulation that the caller started and steps (plugin use in a user's loop).

        Parameters
        ----------
        api
            The running connection: the ``libsumo`` or ``traci`` module (after its
            ``start``), or a ``traci.Connection``.
        options
            Only ``context_range_m`` matters here; the step length is read from SUMO.

        Returns
        -------
        SumoBridge
            A bridge whose :meth:`after_step` must be called after each of the caller's
            ``simulationStep()``; :meth:`step` is refused and :meth:`close` leaves SUMO running.
        """
        backend = "libsumo" if getattr(api, "__name__", "") == "libsumo" else "traci"
        errors = cls._backend_errors(api)
        try:
            step_s = float(api.simulation.getDeltaT())
            options = options or SumoOptions(step_length_s=step_s)
            bridge = cls(api, backend, [], options, _token=_START_TOKEN)
            bridge._errors = errors
            bridge._attached = True
            api.simulation.subscribe(list(_SIM_VARS))
        except errors as exc:
            raise SumoError(f"cannot attach to the running simulation: {_describe(exc)}") from None
        return bridge

    @classmethod
    def _start_libsumo(cls, cmd: list[str], options: SumoOptions) -> SumoBridge:
        global _libsumo_owner
        try:
            import libsumo
        except ImportError as exc:
            raise SumoError(f"libsumo is not installed ({exc}); pip install libsumo") from exc
        errors = cls._backend_errors(libsumo)
        with contextlib.suppress(*errors):
            if libsumo.simulation.isLoaded():
                raise SumoError(
                    "a libsumo simulation is already loaded in this process (started outside predcomp, "
                    "or by a bridge that was never closed); close it first"
                )
        try:
            libsumo.start(cmd)
        except errors as exc:
            with contextlib.suppress(*errors):
                libsumo.close()
            raise SumoError(f"SUMO (libsumo) failed to start: {_describe(exc)}") from None
        bridge = cls(libsumo, "libsumo", cmd, options, _token=_START_TOKEN)
        bridge._errors = errors
        _libsumo_owner = weakref.ref(bridge)
        return bridge

    @classmethod
    def _start_traci(cls, cmd: list[str], options: SumoOptions) -> SumoBridge:
        try:
            import traci
        except ImportError as exc:
            raise SumoError(f"traci is not installed ({exc}); pip install traci") from exc
        errors = cls._backend_errors(traci)
        port = _free_port()
        full = [*cmd, "--remote-port", str(port)]
        try:
            proc = subprocess.Popen(full, stdout=subprocess.DEVNULL)  # noqa: S603 - our own argv
        except OSError as exc:
            raise SumoError(f"cannot run {cmd[0]}: {exc}") from None
        chatter = io.StringIO()
        try:
            with contextlib.redirect_stdout(chatter):  # traci.connect prints its retries
                conn = traci.connect(port, numRetries=200, proc=proc, waitBetweenRetries=0.05)
        except errors as exc:
            if proc.poll() is None:
                proc.kill()
            rc = proc.wait()
            raise SumoError(
                f"SUMO (traci) failed to start (exit code {rc}): {_describe(exc)}; see SUMO's message above"
            ) from None
        logger.debug("traci connect: %s", chatter.getvalue().strip())
        bridge = cls(conn, "traci", cmd, options, _token=_START_TOKEN)
        bridge._errors = errors
        bridge._process = proc
        return bridge

    @staticmethod
    def _backend_errors(module: Any) -> tuple[type[BaseException], ...]:
        errs: list[type[BaseException]] = []
        for name in ("TraCIException", "FatalTraCIError"):
            cls_ = getattr(module, name, None) or getattr(getattr(module, "exceptions", None), name, None)
            if isinstance(cls_, type) and issubclass(cls_, BaseException):
                errs.append(cls_)
        try:  # traci's own classes (libsumo's import replaces traci.exceptions.TraCIException)
            import traci.exceptions as te

            errs += [te.TraCIException, te.FatalTraCIError]
        except ImportError:
            pass
        errs.append(OSError)  # socket failures (traci)
        return tuple(dict.fromkeys(errs))

    def close(self) -> None:
        """Close the simulation (idempotent). Leaves no SUMO running.

        An attached bridge (`attach`) only lets go of the simulation: the caller owns it.
        """
        if self._closed:
            return
        self._closed = True
        if self._attached:
            return
        global _libsumo_owner
        try:
            if self._backend == "libsumo":
                try:
                    self._api.close()
                except self._errors as exc:
                    logger.warning("libsumo close reported: %s", _describe(exc))
            else:
                try:
                    self._api.close(wait=False)
                except self._errors as exc:
                    logger.warning("traci close reported: %s", _describe(exc))
                if self._process is not None:
                    try:
                        self._process.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        logger.warning("SUMO did not exit after close; killing pid %d", self._process.pid)
                        self._process.kill()
                        self._process.wait()
        finally:
            if self._backend == "libsumo" and _libsumo_owner is not None and _libsumo_owner() is self:
                _libsumo_owner = None
            self._forward_sumo_messages()
            if self._log_fh is not None:
                self._log_fh.close()
                self._log_fh = None
            if self._tmpdir is not None:
                shutil.rmtree(self._tmpdir, ignore_errors=True)
                self._tmpdir = None
            logger.info("SUMO closed (%s)", self._backend)

    def __enter__(self) -> SumoBridge:
        return self

    def __del__(self) -> None:
        # A bridge dropped without close() must not leave SUMO running (or libsumo loaded).
        if not getattr(self, "_closed", True):
            with contextlib.suppress(Exception):
                self.close()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---- small queries ---------------------------------------------------------------

    @property
    def backend(self) -> str:
        """``"libsumo"`` or ``"traci"``."""
        return self._backend

    @property
    def options(self) -> SumoOptions:
        """The options SUMO was started with."""
        return self._options

    @property
    def raw_api(self) -> Any:
        """The backend itself (the ``libsumo`` module or a ``traci`` connection).

        An escape hatch for a user's own TraCI-style calls next to the bridge (plugin
        mode, benchmarks). Calls made through it bypass the bridge's checks and error
        translation; do not move the ego through it.
        """
        self._check_open()
        return self._api

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def ego_id(self) -> str | None:
        """Id of the ego (added or adopted), or None."""
        return None if self._ego is None else self._ego.ego_id

    @property
    def ego_present(self) -> bool:
        """True while the ego is in the simulation under our control."""
        return self._ego is not None and self._ego.present

    @property
    def teleports_total(self) -> int:
        """Teleports started since the start."""
        return self._teleports_total

    @property
    def collisions_total(self) -> int:
        """Collision records SUMO reported since the start (all vehicles)."""
        return self._collisions_total

    @property
    def ego_collision_partners(self) -> frozenset[str]:
        """Ids of the vehicles the ego has collided with so far."""
        return frozenset() if self._ego is None else frozenset(self._ego.collided_with)

    def command_line(self) -> list[str]:
        """The exact SUMO command line used (binary first), for recording in results.

        Returns
        -------
        list of str
            A copy of the argument vector (traci adds ``--remote-port`` on top).
        """
        return list(self._cmd)

    def time_s(self) -> float:
        """Current simulation time, s."""
        self._check_open()
        return self._time_s

    def vehicle_count(self) -> int:
        """Number of vehicles currently in the simulation (ego included)."""
        self._check_open()
        with self._translate("count vehicles"):
            return int(self._api.vehicle.getIDCount())

    # ---- ego -------------------------------------------------------------------------

    def add_ego(
        self,
        ego_id: str,
        route_edges: Sequence[str],
        depart_lane: int,
        depart_pos_m: float,
        speed_mps: float,
        length_m: float,
        width_m: float,
        *,
        min_gap_m: float = 2.5,
        max_speed_mps: float = 100.0,
        vclass: str = "passenger",
        color: tuple[int, int, int, int] = (255, 0, 255, 255),
    ) -> None:
        """Add a new ego vehicle with its own vType, driven by predcomp.

        The ego gets the full route (so it never vanishes at the end of a one-edge route
        and is seen at junctions), speed mode 0 and lane-change mode 0 (SUMO never
        overrides the pushed motion). It departs in the next :meth:`step`; call
        :meth:`push_ego` before that step to place it exactly (this also bypasses SUMO's
        insertion safety checks), otherwise SUMO inserts it at ``depart_pos_m`` when
        that is safe.

        Parameters
        ----------
        ego_id
            Vehicle id (must not exist yet).
        route_edges
            Edge ids of the whole route, in driving order.
        depart_lane
            Lane index to depart on, 0 = rightmost.
        depart_pos_m
            Front-bumper position along the first edge, m.
        speed_mps
            Departure speed, m/s.
        length_m, width_m
            Vehicle dimensions from the plant preset, m.
        min_gap_m
            Standstill gap SUMO's traffic keeps to the ego and that the ego's own
            follow-speed computation assumes, m.
        max_speed_mps
            vType max speed, m/s (kept high so SUMO never clamps the pushed speed).
        vclass
            SUMO vehicle class (lane permissions).
        color
            RGBA colour in sumo-gui.

        Raises
        ------
        SumoError
            SUMO rejected the route or the vehicle.
        UsageError
            Bad arguments, or an ego already exists.
        """
        self._check_open()
        if self._ego is not None:
            raise UsageError(f"the bridge already has an ego ({self._ego.ego_id!r}); one ego per bridge")
        problems = []
        if not isinstance(ego_id, str) or not ego_id:
            problems.append("ego_id must be a non-empty string")
        edges = list(route_edges)
        if not edges or not all(isinstance(e, str) and e for e in edges):
            problems.append("route_edges must be a non-empty sequence of edge ids")
        for name, val, rule in (
            ("depart_pos_m", depart_pos_m, "any"),
            ("speed_mps", speed_mps, ">= 0"),
            ("min_gap_m", min_gap_m, ">= 0"),
            ("length_m", length_m, "> 0"),
            ("width_m", width_m, "> 0"),
            ("max_speed_mps", max_speed_mps, "> 0"),
        ):
            ok = _finite(val) and (rule == "any" or (val >= 0 if rule == ">= 0" else val > 0))
            if not ok:
                problems.append(f"{name} must be a finite number{'' if rule == 'any' else ' ' + rule}, got {val!r}")
        if isinstance(depart_lane, bool) or not isinstance(depart_lane, int) or depart_lane < 0:
            problems.append(f"depart_lane must be a lane index >= 0, got {depart_lane!r}")
        if problems:
            raise UsageError("add_ego: " + "; ".join(problems))
        type_id, route_id = f"{ego_id}__predcomp_type", f"{ego_id}__predcomp_route"
        api = self._api
        with self._translate(f"add the ego {ego_id!r} on route {edges}"):
            if ego_id in api.vehicle.getIDList():
                raise SumoError(f"a vehicle {ego_id!r} already exists; use adopt_ego to take it over")
            api.vehicletype.copy("DEFAULT_VEHTYPE", type_id)
            api.vehicletype.setVehicleClass(type_id, vclass)
            api.vehicletype.setLength(type_id, float(length_m))
            api.vehicletype.setWidth(type_id, float(width_m))
            api.vehicletype.setMinGap(type_id, float(min_gap_m))
            api.vehicletype.setMaxSpeed(type_id, float(max_speed_mps))
            api.vehicletype.setColor(type_id, color)
            api.route.add(route_id, edges)
            api.vehicle.add(
                ego_id,
                route_id,
                typeID=type_id,
                depart="now",
                departLane=str(depart_lane),
                departPos=repr(float(depart_pos_m)),
                departSpeed=repr(float(speed_mps)),
            )
            api.vehicle.setSpeedMode(ego_id, 0)
            api.vehicle.setLaneChangeMode(ego_id, 0)
        self._ego = _EgoState(
            ego_id, float(length_m), float(width_m), float(min_gap_m), float(max_speed_mps), adopted=False
        )
        logger.info("ego %r added on route %s (lane %d, pos %.2f m)", ego_id, edges, depart_lane, depart_pos_m)

    def adopt_ego(
        self, ego_id: str, *, length_m: float | None = None, width_m: float | None = None, max_speed_mps: float = 100.0
    ) -> bool:
        """Take over an existing (or future) vehicle of the loaded scenario (plugin mode).

        If the vehicle is already running it is taken over now, otherwise when it departs
        (in :meth:`step`). Taking over sets speed mode 0, lane-change mode 0, a high max
        speed and, when given, the plant's length and width.

        Parameters
        ----------
        ego_id
            Id of a vehicle in the loaded demand.
        length_m, width_m
            Plant dimensions, m; ``None`` keeps the vehicle's own.
        max_speed_mps
            Vehicle max speed, m/s (high, so SUMO never clamps the pushed speed).

        Returns
        -------
        bool
            True when taken over now, False when waiting for its departure.
        """
        self._check_open()
        if self._ego is not None:
            raise UsageError(f"the bridge already has an ego ({self._ego.ego_id!r}); one ego per bridge")
        if not isinstance(ego_id, str) or not ego_id:
            raise UsageError("adopt_ego: ego_id must be a non-empty string")
        for name, val in (("length_m", length_m), ("width_m", width_m), ("max_speed_mps", max_speed_mps)):
            if val is not None and (not _finite(val) or val <= 0):
                raise UsageError(f"adopt_ego: {name} must be > 0, got {val!r}")
        self._ego = _EgoState(ego_id, length_m, width_m, max_speed_mps=max_speed_mps, adopted=True)
        with self._translate("list vehicles"):
            running = ego_id in self._api.vehicle.getIDList()
        if running:
            self._take_over()
            self._obs_cache = None
        else:
            logger.info("waiting for vehicle %r to depart to take it over", ego_id)
        return running

    def ego_route(self) -> tuple[str, ...]:
        """Edge ids of the ego's current route (for building the reference path)."""
        ego = self._require_ego_present()
        with self._translate("read the ego's route"):
            return tuple(self._api.vehicle.getRoute(ego.ego_id))

    def push_ego(
        self, front_bumper_x_m: float, front_bumper_y_m: float, yaw_rad: float, speed_mps: float, *, keep_route: int = 2
    ) -> None:
        """Put the ego where the plant is; applied in the next :meth:`step`.

        ``moveToXY(id, "", -1, x, y, angle_nav, keep_route)`` plus ``setSpeed``. SUMO
        applies the move after the other vehicles moved, so traffic reacts to the ego one
        step late; the speed is set explicitly because SUMO would otherwise infer it from
        the displacement (clamped to the lane limit).

        Parameters
        ----------
        front_bumper_x_m, front_bumper_y_m
            Front-bumper centre in the world frame, m.
        yaw_rad
            Heading, rad CCW from +x.
        speed_mps
            Plant speed, m/s (>= 0).
        keep_route
            moveToXY bitset: 2 = exact position, the lateral offset is kept (default);
            1 = map onto the route (snaps to the lane centre without the sublane model);
            4 = ignore permissions.

        Raises
        ------
        SumoError
            Non-finite or negative input (SUMO would accept NaN silently and corrupt its
            state), or SUMO rejected the move. Nothing is sent to SUMO in the first case.
        """
        self._check_open()
        if self._ego is None:
            raise SumoError("push_ego before add_ego/adopt_ego: there is no ego")
        values = (front_bumper_x_m, front_bumper_y_m, yaw_rad, speed_mps)
        if not all(_finite(v) for v in values):
            raise SumoError(
                f"refusing to push a non-finite ego state into SUMO: x={front_bumper_x_m!r} m, "
                f"y={front_bumper_y_m!r} m, yaw={yaw_rad!r} rad, speed={speed_mps!r} m/s"
            )
        if speed_mps < 0.0:
            raise SumoError(f"refusing a negative ego speed {speed_mps!r} m/s (SUMO reads it as 'release control')")
        if keep_route not in range(8):
            raise UsageError(f"keep_route must be a moveToXY bitset in 0..7, got {keep_route!r}")
        if self._ego.adopted and not self._ego.present:
            raise SumoError(f"the vehicle {self._ego.ego_id!r} to adopt has not departed yet; cannot push it")
        ego = self._ego.ego_id
        angle = yaw_to_nav_deg(float(yaw_rad))
        vehicle = self._api.vehicle
        try:  # hot path: plain try instead of the _translate context manager
            vehicle.moveToXY(ego, "", -1, float(front_bumper_x_m), float(front_bumper_y_m), angle, keep_route)
            vehicle.setSpeed(ego, float(speed_mps))
        except self._errors as exc:
            raise self._failure(f"move the ego {ego!r}", exc) from exc
        self._ego.last_push = (float(front_bumper_x_m), float(front_bumper_y_m))

    # ---- stepping --------------------------------------------------------------------

    def step(self) -> StepReport:
        """Advance SUMO by one step.

        Returns
        -------
        StepReport
            Time, collisions (with and without the ego), teleports, departures and arrivals.

        Raises
        ------
        SumoError
            SUMO failed (the simulation should then be closed).
        """
        self._check_open()
        if self._attached:
            raise UsageError("an attached bridge does not step SUMO: call after_step() after yours")
        try:
            self._api.simulationStep()
        except self._errors as exc:
            raise self._failure("advance the simulation", exc) from exc
        return self.after_step()

    def after_step(self) -> StepReport:
        """Read what happened in the step SUMO just made (called by :meth:`step`, or by the
        caller's loop after its own ``simulationStep()`` for an attached bridge)."""
        self._check_open()
        try:
            sim = self._api.simulation.getSubscriptionResults()
        except self._errors as exc:
            raise self._failure("advance the simulation", exc) from exc
        self._steps_since_log += 1
        if self._steps_since_log >= LOG_FORWARD_STEPS:  # a read is a syscall: not every step
            self._forward_sumo_messages()
        self._obs_cache = None
        time_s = sim.get(_VAR_TIME)
        if not _finite(time_s):
            raise SumoError(f"SUMO returned an invalid simulation time {time_s!r}")
        self._time_s = float(time_s)
        departed = tuple(sim.get(_VAR_DEPARTED_VEHICLES_IDS, ()))
        arrived = tuple(sim.get(_VAR_ARRIVED_VEHICLES_IDS, ()))
        teleports = int(sim.get(_VAR_TELEPORT_STARTING_VEHICLES_NUMBER, 0))
        n_colliding = int(sim.get(_VAR_COLLIDING_VEHICLES_NUMBER, 0))
        self._teleports_total += teleports
        if teleports:
            logger.warning("t=%.2f s: %d vehicle(s) started a teleport", self._time_s, teleports)

        ego = self._ego
        ego_arrived = False
        if ego is not None:
            if not ego.present and ego.ego_id in departed:
                self._take_over()
            elif ego.present and ego.ego_id in arrived:
                ego.present = False
                ego.subscribed = False
                ego_arrived = True
                logger.info("t=%.2f s: the ego %r left the simulation", self._time_s, ego.ego_id)

        collisions: tuple[CollisionRecord, ...] = ()
        ego_collision = new_ego_collision = False
        if n_colliding:
            collisions = self._read_collisions()
            self._collisions_total += len(collisions)
            for c in collisions:
                if c.involves_ego and ego is not None:
                    ego_collision = True
                    other = c.victim_id if c.collider_id == ego.ego_id else c.collider_id
                    if other not in ego.collided_with:
                        ego.collided_with.add(other)
                        new_ego_collision = True
                        logger.warning(
                            "t=%.2f s: ego collision with %r (%s) on %s at %.1f m",
                            self._time_s, other, c.kind, c.lane_id, c.pos_m,
                        )  # fmt: skip
        return StepReport(
            time_s=self._time_s,
            collisions=collisions,
            ego_collision=ego_collision,
            new_ego_collision=new_ego_collision,
            teleports=teleports,
            departed_ids=departed,
            arrived_ids=arrived,
            ego_present=ego is not None and ego.present,
            ego_arrived=ego_arrived,
        )

    def _read_collisions(self) -> tuple[CollisionRecord, ...]:
        ego_id = None if self._ego is None else self._ego.ego_id
        with self._translate("read collisions"):
            raw = self._api.simulation.getCollisions()
        out = []
        for c in raw:
            collider, victim = str(c.collider), str(c.victim)
            out.append(
                CollisionRecord(
                    collider_id=collider,
                    victim_id=victim,
                    kind=str(c.type),
                    lane_id=str(c.lane),
                    pos_m=float(c.pos),
                    involves_ego=ego_id is not None and ego_id in (collider, victim),
                )
            )
        return tuple(out)

    # ---- observation -----------------------------------------------------------------

    def ego_observation(self) -> EgoObservation:
        """SUMO's view of the ego and its surroundings after the last step.

        Returns
        -------
        EgoObservation
            Position, angle, lane, leader and neighbours (missing ones: ``gap_m = inf``).

        Raises
        ------
        SumoError
            The ego is not in the simulation, or SUMO returned an invalid position,
            angle or speed.
        """
        ego = self._require_ego_present()
        if self._obs_cache is not None:
            return self._obs_cache
        api = self._api
        try:
            res = api.vehicle.getSubscriptionResults(ego.ego_id)
            ctx = api.vehicle.getContextSubscriptionResults(ego.ego_id) or {}
        except self._errors as exc:
            raise self._failure("read the ego's subscriptions", exc) from exc
        if not res:
            raise SumoError(f"no subscription results for the ego {ego.ego_id!r} (not inserted yet?)")
        pos = res.get(_VAR_POSITION)
        angle = res.get(_VAR_ANGLE)
        speed = res.get(_VAR_SPEED)
        if pos is None or not (_finite(pos[0]) and _finite(pos[1])) or not _finite(angle) or not _finite(speed):
            raise InvalidEgoState(
                f"SUMO returned an invalid state for the ego {ego.ego_id!r}: position={pos!r}, "
                f"angle={angle!r}, speed={speed!r} (INVALID_DOUBLE_VALUE is {INVALID_DOUBLE_VALUE})"
            )
        x, y = float(pos[0]), float(pos[1])
        yaw = nav_deg_to_yaw(float(angle))
        edge_id = str(res.get(_VAR_ROAD_ID, ""))
        lane_id = str(res.get(_VAR_LANE_ID, ""))
        lane_index = res.get(_VAR_LANE_INDEX, INVALID_INT_VALUE)
        lane_pos = res.get(_VAR_LANEPOSITION, INVALID_DOUBLE_VALUE)
        lat = res.get(_VAR_LANEPOSITION_LAT, INVALID_DOUBLE_VALUE)
        on_road = bool(lane_id) and lane_index != INVALID_INT_VALUE and _finite(lane_pos) and _finite(lat)
        push_err = math.nan
        if ego.last_push is not None:
            push_err = math.hypot(x - ego.last_push[0], y - ego.last_push[1])
        if not on_road:
            obs = EgoObservation(
                self._time_s, x, y, float(angle), yaw, float(speed), edge_id, "", -1, 0,
                math.nan, math.nan, False, push_err,
            )  # fmt: skip
            self._obs_cache = obs
            return obs
        lane_index = int(lane_index)
        lane_count = self._lane_count(edge_id)
        leader = self._leader_from(res.get(_VAR_LEADER), ctx, ego)
        slots = classify_neighbours(
            edge_id, lane_index, float(lane_pos), (x, y), yaw, float(lat),
            ego.length_m or 5.0, self._lane_width(lane_id), ctx,
        )  # fmt: skip
        obs = EgoObservation(
            time_s=self._time_s,
            front_bumper_x_m=x,
            front_bumper_y_m=y,
            angle_nav_deg=float(angle),
            yaw_rad=yaw,
            speed_mps=float(speed),
            edge_id=edge_id,
            lane_id=lane_id,
            lane_index=lane_index,
            lane_count=lane_count,
            lane_pos_m=float(lane_pos),
            lateral_offset_m=float(lat),
            on_road=True,
            push_error_m=push_err,
            leader=leader,
            follower=slots.get("follower", NO_NEIGHBOUR),
            left_leader=slots.get("left_leader", NO_NEIGHBOUR),
            left_follower=slots.get("left_follower", NO_NEIGHBOUR),
            right_leader=slots.get("right_leader", NO_NEIGHBOUR),
            right_follower=slots.get("right_follower", NO_NEIGHBOUR),
            nearby=nearby_vehicles(edge_id, lane_index, (x, y), yaw, float(lat), self._lane_width(lane_id), ctx,
                                   ego.ego_id),
        )
        self._obs_cache = obs
        return obs

    def _leader_from(self, raw: Any, ctx: dict[str, dict[int, Any]], ego: _EgoState) -> Neighbour:
        # libsumo: ("", -1.0) when none; traci: None when none.
        if not raw or not raw[0]:
            return NO_NEIGHBOUR
        leader_id, dist = str(raw[0]), raw[1]
        if not _finite(dist):
            return NO_NEIGHBOUR
        # SUMO's leader distance runs from the ego's front bumper + minGap to the leader's
        # rear (TraCI docs, vehicle getLeader), so the bumper gap adds the minGap back.
        gap = float(dist) + ego.min_gap_m
        speed = ctx.get(leader_id, {}).get(_VAR_SPEED)
        if not _finite(speed):  # leader outside the context range: one getter
            with self._translate(f"read the speed of the leader {leader_id!r}"):
                speed = self._api.vehicle.getSpeed(leader_id)
            if not _finite(speed):
                speed = math.nan
        return Neighbour(leader_id, gap, float(speed))

    def follow_speed(
        self, speed_mps: float, gap_m: float, leader_speed_mps: float, leader_max_decel_mps2: float
    ) -> float:
        """SUMO's safe following speed for the ego (its car-following model, ``getFollowSpeed``).

        This is the speed SUMO's driver would choose for the *next step*: with the default
        Krauss model it is the safe speed ``-tau b + sqrt((tau b)^2 + v_l^2 + 2 b g)``
        (Krauss 1998), but never more than one step of acceleration above
        ``speed_mps`` nor, unless an emergency forces it, more than one step of braking
        at the vType's decel below it. Use it as a per-step speed cap, not as a
        steady-state target.

        Parameters
        ----------
        speed_mps
            Ego speed, m/s.
        gap_m
            Bumper-to-bumper gap to the leader, m (as in :attr:`Neighbour.gap_m`); the
            ego's minGap is subtracted before SUMO sees it, as SUMO does internally.
        leader_speed_mps
            Leader speed, m/s.
        leader_max_decel_mps2
            Leader's maximum deceleration (positive), m/s^2.

        Returns
        -------
        float
            Safe speed for the next step, m/s (>= 0).
        """
        ego = self._require_ego_present()
        vals = (speed_mps, gap_m, leader_speed_mps, leader_max_decel_mps2)
        if not all(_finite(v) for v in vals):
            raise SumoError(f"follow_speed: non-finite input {vals!r}")
        try:
            v = self._api.vehicle.getFollowSpeed(
                ego.ego_id,
                float(speed_mps),
                float(gap_m) - ego.min_gap_m,
                float(leader_speed_mps),
                float(leader_max_decel_mps2),
            )
        except self._errors as exc:
            raise self._failure("compute the follow speed", exc) from exc
        if not _finite(v):
            raise SumoError(f"SUMO returned an invalid follow speed {v!r}")
        return max(float(v), 0.0)

    def emergency_brakes(self) -> tuple[tuple[float, str, float], ...]:
        """SUMO's emergency-braking warnings so far: ``(time_s, vehicle_id, decel_mps2)``.

        Read from SUMO's message log (SUMO warns when a vehicle brakes at its vType's
        emergency deceleration; ``--emergencydecel.warning-threshold`` is SUMO's default
        1). SUMO buffers that log: the list is complete only after `close`; before, this
        call reads what SUMO flushed so far. Empty when the caller redirected SUMO's logs
        (``extra_args``).
        """
        self._forward_sumo_messages()
        return tuple(self._emergency_brakes)

    def vehicle_decel_mps2(self, vehicle_id: str) -> float:
        """A vehicle's deceleration ability as SUMO's car-following model uses it, m/s^2 (> 0).

        Its vType's ``decel`` (``vehicle.getDecel``): the leader deceleration Krauss's safe
        speed assumes (SUMO's own followers use it the same way). Read once per vehicle id
        and cached for the bridge's life (vTypes do not change during a run here).

        Raises
        ------
        SumoError
            SUMO does not know the vehicle, or returned an invalid value.
        """
        self._check_open()
        cache = self._decel_cache
        if vehicle_id in cache:
            return cache[vehicle_id]
        with self._translate(f"read the deceleration of {vehicle_id!r}"):
            decel = self._api.vehicle.getDecel(vehicle_id)
        if not _finite(decel) or not decel > 0:
            raise SumoError(f"SUMO returned an invalid deceleration {decel!r} for {vehicle_id!r}")
        cache[vehicle_id] = float(decel)
        return float(decel)

    # ---- other vehicles (scripted traffic) --------------------------------------------

    def _check_other(self, vehicle_id: Any, what: str) -> str:
        """Validate the id of a non-ego vehicle a caller wants to command."""
        self._check_open()
        if not isinstance(vehicle_id, str) or not vehicle_id:
            raise UsageError(f"{what}: vehicle_id must be a non-empty string, got {vehicle_id!r}")
        if self._ego is not None and vehicle_id == self._ego.ego_id:
            raise UsageError(f"{what}: {vehicle_id!r} is the ego; it is moved with push_ego only")
        return vehicle_id

    def vehicle_ids(self) -> tuple[str, ...]:
        """Ids of the vehicles currently in the simulation (ego included)."""
        self._check_open()
        with self._translate("list vehicles"):
            return tuple(self._api.vehicle.getIDList())

    def has_vehicle(self, vehicle_id: str) -> bool:
        """True when ``vehicle_id`` is on the road now (inserted, not yet arrived)."""
        if vehicle_id not in self.vehicle_ids():
            return False
        with self._translate(f"read the position of {vehicle_id!r}"):
            pos = self._api.vehicle.getPosition(vehicle_id)
        return _finite(pos[0]) and _finite(pos[1])

    def lane_point(
        self, edge_id: str, lane_index: int, pos_m: float, lateral_offset_m: float = 0.0
    ) -> tuple[float, float, float]:
        """World position and heading of a point given in lane coordinates.

        Parameters
        ----------
        edge_id, lane_index
            The lane (index 0 = rightmost).
        pos_m
            Position along the lane, m (SUMO lane position; clamped to the lane).
        lateral_offset_m
            Offset from the lane centre, m, positive = left.

        Returns
        -------
        tuple of float
            (x_m, y_m, yaw_rad): the point in the world frame and the lane's heading
            there (rad CCW from +x), from SUMO's own ``simulation.convert2D``.
        """
        self._check_open()
        vals = (pos_m, lateral_offset_m)
        if not all(_finite(v) for v in vals):
            raise UsageError(f"lane_point: non-finite input pos_m={pos_m!r}, lateral_offset_m={lateral_offset_m!r}")
        api = self._api
        lane_id = f"{edge_id}_{lane_index}"
        with self._translate(f"convert a position on lane {lane_id!r}"):
            length = float(api.lane.getLength(lane_id))
            p = min(max(float(pos_m), 0.0), length)
            p0, p1 = max(p - 0.5, 0.0), min(p + 0.5, length)
            x, y = api.simulation.convert2D(edge_id, p, int(lane_index))
            x0, y0 = api.simulation.convert2D(edge_id, p0, int(lane_index))
            x1, y1 = api.simulation.convert2D(edge_id, p1, int(lane_index))
        if not all(_finite(v) for v in (x, y, x0, y0, x1, y1)) or p1 <= p0:
            raise SumoError(f"SUMO returned an invalid position for {lane_id!r} at {pos_m!r} m")
        yaw = math.atan2(y1 - y0, x1 - x0)
        # left normal of the heading is (-sin, cos)
        return (float(x) - math.sin(yaw) * lateral_offset_m, float(y) + math.cos(yaw) * lateral_offset_m, yaw)

    def add_vehicle(
        self,
        vehicle_id: str,
        route_edges: Sequence[str],
        lane_index: int,
        pos_m: float,
        speed_mps: float,
        type_id: str = "DEFAULT_VEHTYPE",
        *,
        lateral_offset_m: float = 0.0,
        force: bool = True,
    ) -> None:
        """Add a traffic vehicle (not the ego); it is inserted in the next :meth:`step`.

        Parameters
        ----------
        vehicle_id
            New vehicle id.
        route_edges
            Its route; it starts on ``route_edges[0]``.
        lane_index
            Departure lane on the first edge, 0 = rightmost.
        pos_m
            Front-bumper position along that lane, m.
        speed_mps
            Departure speed, m/s.
        type_id
            A vType loaded from the demand files (or SUMO's ``DEFAULT_VEHTYPE``).
        lateral_offset_m
            Offset from the lane centre, m, left positive (only with ``force``).
        force
            Place it exactly there with ``moveToXY`` (bypasses SUMO's insertion checks,
            which would otherwise delay the insertion until the spot is safe, possibly
            forever for a spot close in front of the ego). Without it SUMO inserts the
            vehicle when its checks allow.

        Raises
        ------
        UsageError
            Bad arguments, or the id is the ego's.
        SumoError
            The id exists already, the type or route is unknown, or SUMO refused.
        """
        self._check_other(vehicle_id, "add_vehicle")
        edges = list(route_edges)
        problems = []
        if not edges or not all(isinstance(e, str) and e for e in edges):
            problems.append("route_edges must be a non-empty sequence of edge ids")
        if isinstance(lane_index, bool) or not isinstance(lane_index, int) or lane_index < 0:
            problems.append(f"lane_index must be an integer >= 0, got {lane_index!r}")
        if not _finite(pos_m) or pos_m < 0:
            problems.append(f"pos_m must be a finite number >= 0, got {pos_m!r}")
        if not _finite(speed_mps) or speed_mps < 0:
            problems.append(f"speed_mps must be a finite number >= 0, got {speed_mps!r}")
        if not _finite(lateral_offset_m):
            problems.append(f"lateral_offset_m must be finite, got {lateral_offset_m!r}")
        if problems:
            raise UsageError("add_vehicle: " + "; ".join(problems))
        api = self._api
        with self._translate(f"add the vehicle {vehicle_id!r} on route {edges}"):
            if vehicle_id in api.vehicle.getIDList() or vehicle_id in api.simulation.getPendingVehicles():
                raise SumoError(f"a vehicle {vehicle_id!r} already exists")
            route_id = f"{vehicle_id}__route"
            api.route.add(route_id, edges)
            api.vehicle.add(
                vehicle_id, route_id, typeID=type_id, depart="now", departLane=str(lane_index),
                departPos=repr(float(pos_m)), departSpeed=repr(float(speed_mps)),
            )  # fmt: skip
        if force:
            x, y, yaw = self.lane_point(edges[0], lane_index, float(pos_m), float(lateral_offset_m))
            with self._translate(f"place the vehicle {vehicle_id!r}"):
                api.vehicle.moveToXY(vehicle_id, edges[0], lane_index, x, y, yaw_to_nav_deg(yaw), 2)
        logger.debug("vehicle %r added on %s lane %d at %.2f m, %.2f m/s", vehicle_id, edges[0], lane_index, pos_m, speed_mps)

    def vehicle_state(self, vehicle_id: str) -> VehicleSnapshot:
        """SUMO's current state of a vehicle (any vehicle, the ego included; read only).

        Raises
        ------
        SumoError
            The vehicle is not in the simulation, or SUMO returned invalid values.
        """
        self._check_open()
        v = self._api.vehicle
        with self._translate(f"read the state of vehicle {vehicle_id!r}"):
            pos = v.getPosition(vehicle_id)
            if not (_finite(pos[0]) and _finite(pos[1])):
                # A vehicle added with a pending moveToXY is listed before it is on the road;
                # libsumo 1.28 segfaults on getRoadID for it, so stop here.
                raise SumoError(f"vehicle {vehicle_id!r} is not on the road (yet): position {pos!r}")
            angle = v.getAngle(vehicle_id)
            speed = v.getSpeed(vehicle_id)
            accel = v.getAcceleration(vehicle_id)
            lane_id = v.getLaneID(vehicle_id)
            snap = (v.getRoadID(vehicle_id), lane_id, v.getLaneIndex(vehicle_id), v.getLanePosition(vehicle_id),
                    v.getLateralLanePosition(vehicle_id), v.getLength(vehicle_id), v.getWidth(vehicle_id))
        if not (_finite(pos[0]) and _finite(pos[1]) and _finite(angle) and _finite(speed)):
            raise SumoError(f"SUMO returned an invalid state for {vehicle_id!r}: position={pos!r}, "
                            f"angle={angle!r}, speed={speed!r}")
        on_road = bool(lane_id) and _finite(snap[3])
        return VehicleSnapshot(
            vehicle_id=vehicle_id, front_bumper_x_m=float(pos[0]), front_bumper_y_m=float(pos[1]),
            yaw_rad=nav_deg_to_yaw(float(angle)), speed_mps=float(speed),
            accel_mps2=float(accel) if _finite(accel) else math.nan,
            edge_id=str(snap[0]), lane_id=str(lane_id) if on_road else "",
            lane_index=int(snap[2]) if on_road else -1,
            lane_pos_m=float(snap[3]) if on_road else math.nan,
            lateral_offset_m=float(snap[4]) if on_road and _finite(snap[4]) else math.nan,
            length_m=float(snap[5]), width_m=float(snap[6]),
        )  # fmt: skip

    def driving_distance(self, vehicle_id: str, edge_id: str, pos_m: float, lane_index: int = 0) -> float:
        """Distance along ``vehicle_id``'s route from its front bumper to a lane position, m.

        Negative when the position lies behind it on the same edge; NaN when the position
        is not on the rest of its route (SUMO's ``getDrivingDistance``).
        """
        self._check_open()
        if not _finite(pos_m):
            raise UsageError(f"driving_distance: pos_m must be finite, got {pos_m!r}")
        with self._translate(f"compute a driving distance for {vehicle_id!r}"):
            d = self._api.vehicle.getDrivingDistance(vehicle_id, edge_id, float(pos_m), int(lane_index))
        return float(d) if _finite(d) and d > -1e9 else math.nan

    def lane_vehicles(self, lane_id: str) -> tuple[tuple[str, float], ...]:
        """(vehicle id, front-bumper lane position in m) of the vehicles on a lane now."""
        self._check_open()
        v = self._api.vehicle
        with self._translate(f"list the vehicles on lane {lane_id!r}"):
            ids = self._api.lane.getLastStepVehicleIDs(lane_id)
            return tuple((str(i), float(v.getLanePosition(i))) for i in ids)

    def set_vehicle_speed(self, vehicle_id: str, speed_mps: float | None) -> None:
        """Command a vehicle's speed (``setSpeed``), m/s; ``None`` hands it back to SUMO's driver.

        How hard SUMO lets it accelerate or brake towards the speed depends on its speed
        mode (:meth:`set_speed_mode`) and its vType's accel/decel.
        """
        self._check_other(vehicle_id, "set_vehicle_speed")
        if speed_mps is not None and (not _finite(speed_mps) or speed_mps < 0):
            raise UsageError(f"set_vehicle_speed: speed_mps must be >= 0 or None, got {speed_mps!r}")
        with self._translate(f"set the speed of {vehicle_id!r}"):
            self._api.vehicle.setSpeed(vehicle_id, -1.0 if speed_mps is None else float(speed_mps))

    def slow_down(self, vehicle_id: str, speed_mps: float, duration_s: float) -> None:
        """Change a vehicle's speed linearly to ``speed_mps`` over ``duration_s`` (``slowDown``).

        After the duration SUMO's driver takes over again unless a speed is set.
        """
        self._check_other(vehicle_id, "slow_down")
        if not _finite(speed_mps) or speed_mps < 0 or not _finite(duration_s) or duration_s < 0:
            raise UsageError(f"slow_down: need speed_mps >= 0 and duration_s >= 0, got {speed_mps!r}, {duration_s!r}")
        with self._translate(f"slow down {vehicle_id!r}"):
            self._api.vehicle.slowDown(vehicle_id, float(speed_mps), float(duration_s))

    def change_lane(self, vehicle_id: str, lane_index: int, duration_s: float) -> None:
        """Ask SUMO to move a vehicle to lane ``lane_index`` and keep it there for ``duration_s``.

        SUMO's lane-change model performs the manoeuvre (with the sublane model at the
        vType's ``maxSpeedLat``) and may wait until it is safe, depending on the lane-change mode.
        """
        self._check_other(vehicle_id, "change_lane")
        if isinstance(lane_index, bool) or not isinstance(lane_index, int) or lane_index < 0:
            raise UsageError(f"change_lane: lane_index must be an integer >= 0, got {lane_index!r}")
        if not _finite(duration_s) or duration_s < 0:
            raise UsageError(f"change_lane: duration_s must be >= 0, got {duration_s!r}")
        with self._translate(f"change the lane of {vehicle_id!r}"):
            self._api.vehicle.changeLane(vehicle_id, lane_index, float(duration_s))

    def set_speed_mode(self, vehicle_id: str, mode: int) -> None:
        """Set SUMO's speed-mode bitset for a vehicle (0..63; 31 = SUMO's default, all checks on)."""
        self._check_other(vehicle_id, "set_speed_mode")
        if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < 64:
            raise UsageError(f"set_speed_mode: mode must be an integer in 0..63, got {mode!r}")
        with self._translate(f"set the speed mode of {vehicle_id!r}"):
            self._api.vehicle.setSpeedMode(vehicle_id, mode)

    def set_lane_change_mode(self, vehicle_id: str, mode: int) -> None:
        """Set SUMO's lane-change-mode bitset for a vehicle (0 = no lane changes of its own)."""
        self._check_other(vehicle_id, "set_lane_change_mode")
        if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < 4096:
            raise UsageError(f"set_lane_change_mode: mode must be an integer in 0..4095, got {mode!r}")
        with self._translate(f"set the lane-change mode of {vehicle_id!r}"):
            self._api.vehicle.setLaneChangeMode(vehicle_id, mode)

    def move_vehicle(
        self, vehicle_id: str, front_bumper_x_m: float, front_bumper_y_m: float, yaw_rad: float,
        speed_mps: float, *, edge_id: str = "", lane_index: int = -1, keep_route: int = 2,
    ) -> None:
        """Place a traffic vehicle exactly (``moveToXY`` + ``setSpeed``), applied in the next step.

        For scripted manoeuvres; combine with speed mode 0 so SUMO does not override the
        speed. Same conventions as :meth:`push_ego` (front bumper, yaw CCW from +x).
        """
        self._check_other(vehicle_id, "move_vehicle")
        values = (front_bumper_x_m, front_bumper_y_m, yaw_rad, speed_mps)
        if not all(_finite(x) for x in values) or speed_mps < 0:
            raise SumoError(f"refusing to move {vehicle_id!r} to a non-finite/negative state {values!r}")
        if keep_route not in range(8):
            raise UsageError(f"keep_route must be a moveToXY bitset in 0..7, got {keep_route!r}")
        v = self._api.vehicle
        try:
            v.moveToXY(vehicle_id, edge_id, int(lane_index), float(front_bumper_x_m), float(front_bumper_y_m),
                       yaw_to_nav_deg(float(yaw_rad)), keep_route)
            v.setSpeed(vehicle_id, float(speed_mps))
        except self._errors as exc:
            raise self._failure(f"move the vehicle {vehicle_id!r}", exc) from exc

    def remove_vehicle(self, vehicle_id: str) -> None:
        """Remove a traffic vehicle from the simulation now."""
        self._check_other(vehicle_id, "remove_vehicle")
        with self._translate(f"remove the vehicle {vehicle_id!r}"):
            self._api.vehicle.remove(vehicle_id)

    # ---- internals -------------------------------------------------------------------

    def _take_over(self) -> None:
        """Configure and subscribe the ego once it is in the simulation."""
        ego = self._ego
        if ego is None:
            raise SumoError("internal: take-over without an ego")
        api = self._api
        vid = ego.ego_id
        r = self._options.context_range_m
        with self._translate(f"take control of the ego {vid!r}"):
            if ego.adopted:
                api.vehicle.setSpeedMode(vid, 0)
                api.vehicle.setLaneChangeMode(vid, 0)
                if ego.length_m is not None:
                    api.vehicle.setLength(vid, float(ego.length_m))
                if ego.width_m is not None:
                    api.vehicle.setWidth(vid, float(ego.width_m))
                if ego.max_speed_mps is not None:
                    api.vehicle.setMaxSpeed(vid, float(ego.max_speed_mps))
                ego.length_m = float(api.vehicle.getLength(vid))
                ego.width_m = float(api.vehicle.getWidth(vid))
                ego.min_gap_m = float(api.vehicle.getMinGap(vid))
            leader_param: Any = float(r) if self._backend == "libsumo" else ("d", float(r))
            api.vehicle.subscribe(vid, list(_EGO_VARS), parameters={_VAR_LEADER: leader_param})
            api.vehicle.subscribeContext(vid, _CMD_GET_VEHICLE_VARIABLE, float(r) + 50.0, list(_CONTEXT_VARS))
            api.vehicle.addSubscriptionFilterLeadFollow([-1, 0, 1])
            api.vehicle.addSubscriptionFilterNoOpposite()
            api.vehicle.addSubscriptionFilterDownstreamDistance(float(r))
            api.vehicle.addSubscriptionFilterUpstreamDistance(float(r))
            if self._options.gui:
                with contextlib.suppress(*self._errors):
                    api.gui.trackVehicle("View #0", vid)
        ego.present = True
        ego.subscribed = True
        logger.info("t=%.2f s: ego %r is under predcomp control", self._time_s, vid)

    def _lane_width(self, lane_id: str) -> float:
        w = self._lane_widths.get(lane_id)
        if w is None:
            with self._translate(f"read the width of lane {lane_id!r}"):
                w = float(self._api.lane.getWidth(lane_id))
            self._lane_widths[lane_id] = w
        return w

    def _lane_count(self, edge_id: str) -> int:
        n = self._lane_counts.get(edge_id)
        if n is None:
            with self._translate(f"read the lane count of edge {edge_id!r}"):
                n = int(self._api.edge.getLaneNumber(edge_id))
            self._lane_counts[edge_id] = n
        return n

    def _check_open(self) -> None:
        if self._closed:
            raise SumoError("the SUMO simulation is closed")

    def _require_ego_present(self) -> _EgoState:
        self._check_open()
        if self._ego is None:
            raise SumoError("there is no ego: call add_ego or adopt_ego first")
        if not self._ego.present:
            raise SumoError(
                f"the ego {self._ego.ego_id!r} is not in the simulation at t={self._time_s:.2f} s "
                "(not departed yet, or it arrived / was removed)"
            )
        return self._ego

    @contextlib.contextmanager
    def _translate(self, what: str) -> Iterator[None]:
        """Turn backend exceptions into SumoError naming what we were doing."""
        try:
            yield
        except SumoError:
            raise
        except self._errors as exc:
            raise self._failure(what, exc) from exc

    def _failure(self, what: str, exc: BaseException) -> SumoError:
        """The SumoError for a backend exception raised while doing `what`."""
        self._forward_sumo_messages()
        return SumoError(f"SUMO ({self._backend}) failed to {what}: {_describe(exc)}")

    def _forward_sumo_messages(self) -> None:
        """Forward new lines of SUMO's message log (warnings, errors) to logging (every
        `LOG_FORWARD_STEPS` steps, on a failure and on close)."""
        self._steps_since_log = 0
        if self._log_fh is None:
            return
        try:
            text = self._log_fh.read()
        except (OSError, ValueError):
            return
        if not text:
            return
        self._emergency_brakes.extend(parse_emergency_braking(text))
        for line in text.splitlines():
            line = line.strip()
            if not line:
                continue
            if line.startswith("Error"):
                logger.error("SUMO: %s", line)
            elif line.startswith("Warning"):
                logger.warning("SUMO: %s", line)
            else:
                logger.info("SUMO: %s", line)


_START_TOKEN = object()
