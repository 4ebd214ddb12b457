"""The ego's two-way link, a part of `SumoBridge`: add or adopt the ego, take control, push it.

`_EgoControl` adds a new ego (or adopts a vehicle of the loaded demand), takes control of
it once SUMO has it on the road (speed and lane-change mode 0, subscriptions; `_take_over`,
also called by `SumoBridge.after_step` when the ego departs), and pushes the plant's pose
into SUMO every step.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from typing import Any

from predcomp.errors import SumoError, UsageError
from predcomp.sim.sumo_bridge.base import _BridgeBase
from predcomp.sim.sumo_bridge.conventions import (
    _CMD_GET_VEHICLE_VARIABLE,
    _CONTEXT_VARS,
    _EGO_VARS,
    _VAR_LEADER,
    _finite,
    yaw_to_nav_deg,
)
from predcomp.sim.sumo_bridge.records import _EgoState

logger = logging.getLogger(__name__)


class _EgoControl(_BridgeBase):
    """`SumoBridge`'s ego methods (a mixin; see predcomp.sim.sumo_bridge.bridge)."""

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

    def show_path(self, xy_m: Sequence[Sequence[float]], polygon_id: str = "predcomp.predicted_path",
                  color: tuple[int, int, int, int] = (255, 0, 255, 255)) -> None:
        """Draw a path as an unfilled SUMO polygon (a line in sumo-gui), replacing the last one.

        Parameters
        ----------
        xy_m
            Points (n, 2) in the world frame, m; non-finite ones are left out, and a path
            of fewer than 2 points is not drawn.
        polygon_id, color
            The polygon's id and RGBA colour.
        """
        self._check_open()
        points = [(float(x), float(y)) for x, y in xy_m if _finite(x) and _finite(y)]
        if len(points) < 2:
            return
        drawn = self._drawn_polygons
        with self._translate(f"draw the polygon {polygon_id!r}"):
            if polygon_id in drawn:
                self._api.polygon.setShape(polygon_id, points)
            else:
                self._api.polygon.add(polygon_id, points, color, False, "predcomp", 10, 0.3)
                drawn.add(polygon_id)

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
