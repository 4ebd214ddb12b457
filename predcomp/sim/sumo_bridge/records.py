"""The bridge's value types: the SUMO start options and the records it hands out (pure).

`SumoOptions` (how SUMO is started), what the bridge reports (`Neighbour`, `NearbyVehicle`,
`EgoObservation`, `CollisionRecord`, `StepReport`, `VehicleSnapshot`), the error for an
invalid ego state SUMO returns (`InvalidEgoState`), and the bridge's private book-keeping of
the ego (`_EgoState`). Nothing here talks to SUMO.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from predcomp.errors import SumoError, UsageError

_COLLISION_ACTIONS = ("none", "warn", "teleport", "remove")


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
    gui_quit_on_end
        With ``gui``: sumo-gui quits when the simulation is closed (``--quit-on-end``);
        False leaves its window open until the user closes it (`SumoBridge.wait_for_window`).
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
    gui_quit_on_end: bool = True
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
        if not isinstance(self.gui_quit_on_end, bool):
            problems.append(f"gui_quit_on_end: must be True or False, got {self.gui_quit_on_end!r}")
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
            args += ["--start", "true"] + (["--quit-on-end", "true"] if self.gui_quit_on_end else [])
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
