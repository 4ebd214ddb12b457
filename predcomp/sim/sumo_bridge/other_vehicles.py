"""The traffic vehicles, a part of `SumoBridge`: list, add, read, command and remove them.

`_OtherVehicles` serves scripted traffic (predcomp.sim.traffic): every vehicle but the ego,
which is moved with `push_ego` only (`_check_other` refuses it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

from predcomp.errors import SumoError, UsageError
from predcomp.sim.sumo_bridge.base import _BridgeBase
from predcomp.sim.sumo_bridge.conventions import _finite, nav_deg_to_yaw, yaw_to_nav_deg
from predcomp.sim.sumo_bridge.records import VehicleSnapshot

logger = logging.getLogger(__name__)


class _OtherVehicles(_BridgeBase):
    """`SumoBridge`'s methods for the vehicles other than the ego (a mixin; see
    predcomp.sim.sumo_bridge.bridge)."""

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
