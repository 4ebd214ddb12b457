"""SUMO's view of the ego, a part of `SumoBridge`: its observation, follow speed and braking.

`_Observation` reads the ego's subscriptions into an `EgoObservation` (leader, neighbours,
footprints; cached until the next step), asks SUMO's car-following model for the ego's
safe speed, and reports the emergency-braking warnings and vehicle decelerations the
co-simulation loop attributes to the ego.
"""

from __future__ import annotations

import math
from typing import Any

from predcomp.errors import SumoError
from predcomp.sim.sumo_bridge.base import _BridgeBase
from predcomp.sim.sumo_bridge.conventions import (
    _VAR_ANGLE,
    _VAR_LANE_ID,
    _VAR_LANE_INDEX,
    _VAR_LANEPOSITION,
    _VAR_LANEPOSITION_LAT,
    _VAR_LEADER,
    _VAR_POSITION,
    _VAR_ROAD_ID,
    _VAR_SPEED,
    INVALID_DOUBLE_VALUE,
    INVALID_INT_VALUE,
    _finite,
    nav_deg_to_yaw,
)
from predcomp.sim.sumo_bridge.neighbours import classify_neighbours, nearby_vehicles
from predcomp.sim.sumo_bridge.records import (
    NO_NEIGHBOUR,
    EgoObservation,
    InvalidEgoState,
    Neighbour,
    _EgoState,
)


class _Observation(_BridgeBase):
    """`SumoBridge`'s observation methods (a mixin; see predcomp.sim.sumo_bridge.bridge)."""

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

    # ---- lane geometry (cached) --------------------------------------------------------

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
