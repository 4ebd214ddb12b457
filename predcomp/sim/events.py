"""Scripted traffic events: a leader that brakes (``lead_brake``) and a faster neighbour
that cuts in ahead of the ego (``cut_in``).

Each event is one vehicle with its own vType (`event_vtype`), inserted once the ego is
on its route and driven step by step through `predcomp.sim.sumo_bridge.SumoBridge`
only; it records what SUMO made of it (`EventSample`, the event's ``record``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from predcomp.errors import SumoError
from predcomp.road.road import NetInfo
from predcomp.scenario import TrafficEvent
from predcomp.sim.demand import CAR, VehicleTypeSpec

if TYPE_CHECKING:
    from predcomp.sim.sumo_bridge import EgoObservation, SumoBridge, VehicleSnapshot

logger = logging.getLogger(__name__)

#: SUMO's default speed mode (all checks on: safe speed, accel, decel, right of way, red lights).
SPEED_MODE_DEFAULT = 31
#: Lane-change mode 0: the vehicle makes no lane changes of its own.
LANE_CHANGE_MODE_NONE = 0
#: How hard a cut-in vehicle brakes once in the ego's lane, m/s^2 (a comfortable 2 m/s^2).
CUT_IN_BRAKE_MPS2 = 2.0


def event_vtype(index: int, event: TrafficEvent) -> VehicleTypeSpec:
    """The vType of an event's vehicle: a car that can brake at the event's rate.

    Its decel (and emergency decel) are raised to ``decel_mps2`` so SUMO's speed mode
    lets it brake that hard; no driver imperfection, so it holds commanded speeds.
    """
    decel = max(CAR.decel_mps2, event.decel_mps2 if event.kind == "lead_brake" else 0.0)
    return replace(CAR, type_id=f"event{index}", share=0.0, decel_mps2=decel,
                   emergency_decel_mps2=max(CAR.emergency_decel_mps2, decel), sigma=0.0,
                   speed_factor_sd=0.0, color="1,0,0")


def _smoothstep5(u: float) -> tuple[float, float]:
    """Quintic 0->1 blend with zero slope and curvature at both ends, and its derivative."""
    u = min(max(u, 0.0), 1.0)
    return 10 * u**3 - 15 * u**4 + 6 * u**5, 30 * u**2 - 60 * u**3 + 30 * u**4


@dataclass
class EventSample:
    """One step of an event vehicle as SUMO had it (before the step's commands).

    ``gap_m``: its rear minus the ego's front bumper along the ego's route, m.
    """

    time_s: float
    speed_mps: float
    accel_mps2: float
    gap_m: float
    lane_index: int
    ego_lane_index: int
    ego_speed_mps: float


class _Event:
    """Common part of the scripted events: one vehicle, a phase and its samples."""

    def __init__(self, index: int, spec: TrafficEvent, net: NetInfo, ego_route: tuple[str, ...]):
        self.index = index
        self.spec = spec
        self.vehicle_id = f"event{index}_{spec.kind}"
        self.type_id = f"event{index}"
        self.length_m = CAR.length_m
        self.net = net
        self.ego_route = ego_route
        self.phase = "pending"
        self.samples: list[EventSample] = []
        self.record: dict[str, float | str] = {"kind": spec.kind, "vehicle_id": self.vehicle_id}

    # ---- geometry along the ego's route --------------------------------------------------

    def _route_from(self, edge_id: str) -> tuple[str, ...] | None:
        if edge_id not in self.ego_route:
            return None
        return self.ego_route[self.ego_route.index(edge_id):]

    def _locate(self, route: tuple[str, ...], lane: int, pos_m: float) -> tuple[str, int, float, tuple[str, ...]]:
        """(edge, lane, pos, remaining route) of a lane position that may run past the edge."""
        lanes = self.net.follow_lanes(list(route), min(lane, self.net.edges[route[0]].lane_count - 1))
        lanes[0] = lane
        k = 0
        while k + 1 < len(route) and pos_m > self.net.edges[route[k]].lane_lengths_m[min(lanes[k], self.net.edges[route[k]].lane_count - 1)]:
            pos_m -= self.net.edges[route[k]].lane_lengths_m[min(lanes[k], self.net.edges[route[k]].lane_count - 1)]
            k += 1
        edge = route[k]
        n = self.net.edges[edge].lane_count
        return edge, min(lanes[k], n - 1), min(pos_m, self.net.edges[edge].lane_lengths_m[min(lanes[k], n - 1)]), route[k:]

    def _clear(self, sim: SumoBridge, edge_id: str, lane: int, lo_m: float, hi_m: float, protect: set[str]) -> int:
        """Remove background vehicles whose front is within [lo, hi] on a lane (events need room)."""
        removed = 0
        for vid, pos in sim.lane_vehicles(f"{edge_id}_{lane}"):
            if vid not in protect and lo_m <= pos <= hi_m:
                sim.remove_vehicle(vid)
                removed += 1
        if removed:
            logger.info("%s: removed %d background vehicle(s) from %s_%d [%.0f, %.0f] m to make room",
                        self.vehicle_id, removed, edge_id, lane, lo_m, hi_m)
        return removed

    def _gap(self, sim: SumoBridge, obs: EgoObservation, me: VehicleSnapshot) -> float:
        """Its rear minus the ego's front along the ego's route, m (NaN when not computable)."""
        if not me.lane_id or not obs.on_road:
            return math.nan
        if me.edge_id == obs.edge_id:
            return me.lane_pos_m - me.length_m - obs.lane_pos_m
        ahead = sim.driving_distance(sim.ego_id or "", me.edge_id, me.lane_pos_m)
        if math.isfinite(ahead):
            return ahead - me.length_m
        behind = sim.driving_distance(self.vehicle_id, obs.edge_id, obs.lane_pos_m)
        return -behind - me.length_m if math.isfinite(behind) else math.nan

    def _sample(self, sim: SumoBridge, obs: EgoObservation) -> VehicleSnapshot | None:
        if not sim.has_vehicle(self.vehicle_id):
            if self.phase not in ("pending", "inserting"):
                logger.info("%s left the simulation at t=%.2f s", self.vehicle_id, obs.time_s)
                self.phase = "gone"
            return None
        me = sim.vehicle_state(self.vehicle_id)
        gap = self._gap(sim, obs, me)
        self.samples.append(EventSample(obs.time_s, me.speed_mps, me.accel_mps2, gap, me.lane_index,
                                        obs.lane_index, obs.speed_mps))
        return me

    # ---- hooks ----------------------------------------------------------------------------

    def step(self, sim: SumoBridge, obs: EgoObservation) -> None:
        if self.phase == "gone":
            return
        if self.phase == "pending":
            if not obs.on_road or self._route_from(obs.edge_id) is None:
                return  # ego inside a junction or off its route: try again next step
            self.insert(sim, obs)
            self.phase = "inserting"
            return
        me = self._sample(sim, obs)
        if me is None:
            return
        if self.phase == "inserting":
            self.phase = "before_onset"
            self.configure(sim, me)
        self.advance(sim, obs, me)

    def insert(self, sim: SumoBridge, obs: EgoObservation) -> None:
        raise NotImplementedError

    def configure(self, sim: SumoBridge, me: VehicleSnapshot) -> None:
        raise NotImplementedError

    def advance(self, sim: SumoBridge, obs: EgoObservation, me: VehicleSnapshot) -> None:
        raise NotImplementedError


class LeadBrake(_Event):
    """A leader inserted ``gap_m`` ahead of the ego in its lane at the ego's speed.

    It holds that speed (lane changes off, SUMO's safety checks on) until ``onset_s``,
    then brakes linearly at ``decel_mps2`` for ``duration_s`` (SUMO ``slowDown``; its
    vType's decel is raised to ``decel_mps2`` so SUMO really brakes that hard), or until
    it stands still. Afterwards ``after = "hold"`` keeps the reached speed to the end of
    the run, ``"resume"`` returns to the speed it had before, at its vType's accel.
    """

    def insert(self, sim: SumoBridge, obs: EgoObservation) -> None:
        route = self._route_from(obs.edge_id)
        if route is None:  # pragma: no cover - checked by step
            return
        v0 = obs.speed_mps
        edge, lane, pos, rest = self._locate(route, obs.lane_index, obs.lane_pos_m + self.spec.gap_m + self.length_m)
        protect = {self.vehicle_id, sim.ego_id or ""}
        # Room: the ego's lane from the ego up to the leader and one second beyond it.
        if edge == obs.edge_id:
            self._clear(sim, edge, lane, obs.lane_pos_m, pos + v0 * 1.0 + 5.0, protect)
        else:
            self._clear(sim, obs.edge_id, obs.lane_index, obs.lane_pos_m, math.inf, protect)
            self._clear(sim, edge, lane, 0.0, pos + v0 * 1.0 + 5.0, protect)
        sim.add_vehicle(self.vehicle_id, rest, lane, pos, v0, self.type_id)
        self.v0 = v0
        self.record.update(inserted_s=obs.time_s, start_speed_mps=v0)
        logger.info("lead_brake: %s inserted %.1f m ahead of the ego on %s_%d at %.2f m/s",
                    self.vehicle_id, self.spec.gap_m, edge, lane, v0)

    def configure(self, sim: SumoBridge, me: VehicleSnapshot) -> None:
        sim.set_lane_change_mode(self.vehicle_id, LANE_CHANGE_MODE_NONE)
        sim.set_speed_mode(self.vehicle_id, SPEED_MODE_DEFAULT)
        sim.set_vehicle_speed(self.vehicle_id, self.v0)
        self.record["start_gap_m"] = self.samples[-1].gap_m

    def advance(self, sim: SumoBridge, obs: EgoObservation, me: VehicleSnapshot) -> None:
        t = obs.time_s
        eps = 1e-6
        if self.phase == "before_onset" and t >= self.spec.onset_s - eps:
            a = self.spec.decel_mps2
            v_end = max(me.speed_mps - a * self.spec.duration_s, 0.0)
            brake_s = (me.speed_mps - v_end) / a
            sim.slow_down(self.vehicle_id, v_end, brake_s)
            self.t_onset, self.t_end, self.v_end = t, t + brake_s, v_end
            self.phase = "braking"
            self.record.update(onset_s=t, onset_speed_mps=me.speed_mps, onset_gap_m=self.samples[-1].gap_m,
                               target_speed_mps=v_end, braking_s=brake_s)
            logger.info("lead_brake: %s brakes at %.2f m/s^2 from %.2f to %.2f m/s at t=%.2f s",
                        self.vehicle_id, a, me.speed_mps, v_end, t)
        elif self.phase == "braking" and t >= self.t_end - eps:
            hold = self.spec.after == "hold"
            sim.set_vehicle_speed(self.vehicle_id, self.v_end if hold else self.v0)
            self.phase = "after"
            self.record["achieved_decel_mps2"] = self.achieved_decel_mps2()

    def achieved_decel_mps2(self) -> float:
        """Deceleration SUMO realised during the braking, m/s^2 (least-squares slope)."""
        if not hasattr(self, "t_onset"):
            return math.nan
        pts = [(s.time_s, s.speed_mps) for s in self.samples if self.t_onset < s.time_s <= self.t_end + 1e-6]
        if len(pts) < 3:
            return math.nan
        t, v = np.array(pts).T
        return float(-np.polyfit(t, v, 1)[0])


class CutIn(_Event):
    """A faster neighbour that cuts in ahead of the ego.

    It is inserted in the adjacent lane (``side`` of the ego) behind or alongside the
    ego, ``speed_delta_mps`` faster than the ego, placed so that — with the gap growing
    at ``speed_delta_mps`` — its rear ends ``gap_m`` ahead of the ego's front bumper at
    ``onset_s + duration_s``; a proportional correction on top of the speed difference
    (time constant 1 s, at most half the speed difference either way) keeps it on that
    schedule if the ego changes speed. At ``onset_s`` it moves over into the ego's lane
    along a quintic lateral profile lasting ``duration_s`` (placed exactly by moveToXY,
    speed mode 0); then it stays in the ego's lane with SUMO's safety checks back on and
    lane changes off, and brakes at `CUT_IN_BRAKE_MPS2` to ``speed_delta_mps`` below the
    ego's speed, which it holds: the ego has to respond (a cut-in that drives away ahead
    never touched it; UN R157's cut-in tests have the cutting vehicle slower than the ego).
    """

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.sign = 1 if self.spec.side == "left" else -1

    def planned_gap_m(self, t: float) -> float:
        """Rear-of-cut-in minus ego-front gap the schedule wants at time t, m."""
        s = self.spec
        return s.gap_m - s.speed_delta_mps * max(s.onset_s + s.duration_s - t, 0.0)

    def _speed_cmd(self, obs: EgoObservation, gap: float) -> float:
        dv = self.spec.speed_delta_mps
        corr = 0.0 if not math.isfinite(gap) else (self.planned_gap_m(obs.time_s) - gap) / 1.0
        return max(obs.speed_mps + dv + min(max(corr, -0.5 * dv), 0.5 * dv), 0.0)

    def insert(self, sim: SumoBridge, obs: EgoObservation) -> None:
        route = self._route_from(obs.edge_id)
        if route is None:  # pragma: no cover - checked by step
            return
        src = obs.lane_index + self.sign
        if not 0 <= src < obs.lane_count:
            raise SumoError(f"cut_in: the ego is on lane {obs.lane_index} of {obs.edge_id} "
                            f"({obs.lane_count} lanes): no lane on its {self.spec.side}")
        dt = sim.options.step_length_s
        v = obs.speed_mps + self.spec.speed_delta_mps
        gap0 = self.planned_gap_m(obs.time_s + dt)
        front = obs.lane_pos_m + obs.speed_mps * dt + gap0 + self.length_m
        if front < self.length_m + 0.5:
            logger.warning("cut_in: the schedule puts %s behind the start of %s; inserting it at the "
                           "edge start (it will end further ahead than gap_m)", self.vehicle_id, obs.edge_id)
            front = self.length_m + 0.5
        edge, lane, pos, rest = self._locate(route, src, front)
        protect = {self.vehicle_id, sim.ego_id or ""}
        self._clear(sim, edge, lane, pos - self.length_m - v * 1.0 - 5.0, pos + v * 1.0 + 5.0, protect)
        sim.add_vehicle(self.vehicle_id, rest, lane, pos, v, self.type_id)
        self.record.update(inserted_s=obs.time_s, start_gap_m=gap0, start_speed_mps=v)
        logger.info("cut_in: %s inserted on %s_%d at %.1f m (gap %.1f m) at %.2f m/s",
                    self.vehicle_id, edge, lane, pos, gap0, v)

    def configure(self, sim: SumoBridge, me: VehicleSnapshot) -> None:
        sim.set_lane_change_mode(self.vehicle_id, LANE_CHANGE_MODE_NONE)
        sim.set_speed_mode(self.vehicle_id, SPEED_MODE_DEFAULT)

    def advance(self, sim: SumoBridge, obs: EgoObservation, me: VehicleSnapshot) -> None:
        t = obs.time_s
        dt = sim.options.step_length_s
        gap = self.samples[-1].gap_m
        eps = 1e-6
        if self.phase == "before_onset":
            if t < self.spec.onset_s - eps:
                sim.set_vehicle_speed(self.vehicle_id, self._speed_cmd(obs, gap))
                return
            widths = self.net.edges[me.edge_id].lane_widths_m if me.edge_id in self.net.edges else None
            if widths is None or not obs.on_road:
                return  # in a junction: start the manoeuvre on the next edge
            target = obs.lane_index if me.edge_id == obs.edge_id else me.lane_index - self.sign
            self.lat0 = self.sign * 0.5 * (widths[target] + widths[me.lane_index]) + me.lateral_offset_m
            # The target lane is fixed at the onset (lat0 is measured from it): the ego may
            # change lanes meanwhile (a DLC), and SUMO flips the cut-in's own lane index when
            # it crosses the line, so neither can name the target lane later.
            self.target_edge, self.target_lane = me.edge_id, target
            self.pos_m = me.lane_pos_m
            self.t_onset = t
            self.phase = "manoeuvre"
            sim.set_speed_mode(self.vehicle_id, 0)
            # Room where it ends: the ego's lane from the ego to its end position and 1 s beyond.
            far = obs.lane_pos_m + self.spec.gap_m + 2 * self.length_m + obs.speed_mps * 1.0 + 5.0
            self._clear(sim, obs.edge_id, obs.lane_index, obs.lane_pos_m, far, {self.vehicle_id, sim.ego_id or ""})
            self.record.update(onset_s=t, onset_gap_m=gap, onset_speed_mps=me.speed_mps)
            logger.info("cut_in: %s moves into the ego's lane at t=%.2f s (gap %.1f m)", self.vehicle_id, t, gap)
        if self.phase == "manoeuvre":
            T = self.spec.duration_s
            u = (t + dt - self.t_onset) / T
            if me.edge_id.startswith(":") or me.edge_id not in self.net.edges:
                sim.set_vehicle_speed(self.vehicle_id, self._speed_cmd(obs, gap))
                return  # junction: SUMO carries it over; the profile continues after it
            v = self._speed_cmd(obs, gap)
            route = self._route_from(me.edge_id) or (me.edge_id,)
            target_lane = self._target_lane_on(me.edge_id)
            if u >= 1.0 - 1e-9 or not 0 <= target_lane < self.net.edges[me.edge_id].lane_count:
                self._finish(sim, me, v, obs)
                return
            q, dq = _smoothstep5(u)
            lat = self.lat0 * (1.0 - q)
            lat_rate = -self.lat0 * dq / T
            # SUMO's lane position of the car; it is placed exactly, so its own plan is the
            # fallback when SUMO has it between lanes for a step (no lane position).
            here = me.lane_pos_m if math.isfinite(me.lane_pos_m) else self.pos_m
            edge, lane, pos, _ = self._locate(route, target_lane, here + v * dt)
            self.pos_m = pos
            x, y, yaw = sim.lane_point(edge, lane, pos, lat)
            yaw += math.atan2(lat_rate, max(v, 0.1))
            sim.move_vehicle(self.vehicle_id, x, y, yaw, v, edge_id=edge, lane_index=lane)
        elif self.phase == "settling":
            self.record.update(end_s=t, end_gap_m=gap, end_lane_index=me.lane_index,
                               end_ego_lane_index=obs.lane_index,
                               end_in_ego_lane=float(me.lane_index == obs.lane_index and me.edge_id == obs.edge_id))
            self.phase = "after"
        if self.phase == "after" and not self.holding and t >= self.t_hold - eps:
            sim.set_vehicle_speed(self.vehicle_id, self.v_end)  # hold it (slowDown alone lets go)
            self.holding = True

    def _target_lane_on(self, edge_id: str) -> int:
        """The onset's target lane carried along the ego's route onto ``edge_id`` (-1: not on it)."""
        if edge_id == self.target_edge:
            return self.target_lane
        route = self._route_from(self.target_edge)
        if route is None or edge_id not in route:
            return -1
        route = route[:route.index(edge_id) + 1]
        return self.net.follow_lanes(list(route), self.target_lane)[-1]

    def _finish(self, sim: SumoBridge, me: VehicleSnapshot, v: float, obs: EgoObservation) -> None:
        sim.set_speed_mode(self.vehicle_id, SPEED_MODE_DEFAULT)
        self.v_end = max(obs.speed_mps - self.spec.speed_delta_mps, 0.0)
        brake_s = max((v - self.v_end) / CUT_IN_BRAKE_MPS2, sim.options.step_length_s)
        sim.slow_down(self.vehicle_id, self.v_end, brake_s)
        self.t_hold, self.holding = obs.time_s + brake_s, False
        self.phase = "settling"
        self.record.update(end_speed_mps=v, held_speed_mps=self.v_end)


_EVENT_CLASSES = {"lead_brake": LeadBrake, "cut_in": CutIn}
