"""Surrounding traffic of a run: SUMO demand files and scripted events.

This module owns the traffic context of a scenario. `plan_traffic` turns the
``[traffic]`` table into a `TrafficPlan`: a ``traffic.rou.xml`` in the run's work
directory (vehicle types, background vehicles already on the road at t = 0 and the
inflow at every entry of the net that leads onto the ego's road, at
``density_vphpl`` vehicles per hour per lane, randomised from the run seed with
``numpy.random.default_rng(seed)``), and the event hooks the co-simulation loop calls
once after the ego departed (`TrafficPlan.on_start`) and every step before SUMO
advances (`TrafficPlan.on_step`): a leader that brakes (``lead_brake``) and a faster
neighbour that cuts in ahead of the ego (``cut_in``). The demand itself is planned by
pure functions (`demand_routes`, `density_demand`) on the net's static facts; only
`write_routes` does I/O, and the events talk to SUMO only through
`predcomp.sim.sumo_bridge.SumoBridge`.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from predcomp.errors import SumoError, UsageError
from predcomp.road.road import NetInfo, edge_info, read_net
from predcomp.scenario import Scenario, TrafficEvent

if TYPE_CHECKING:
    from predcomp.sim.sumo_bridge import EgoObservation, SumoBridge, VehicleSnapshot

logger = logging.getLogger(__name__)

ROUTE_FILE_NAME = "traffic.rou.xml"
#: Farthest an entry's route may run off the ego's route before joining it, m: the
#: background traffic fills a corridor around the ego, not a whole foreign net.
CORRIDOR_M = 1000.0
#: SUMO's default speed mode (all checks on: safe speed, accel, decel, right of way, red lights).
SPEED_MODE_DEFAULT = 31
#: Lane-change mode 0: the vehicle makes no lane changes of its own.
LANE_CHANGE_MODE_NONE = 0
#: How hard a cut-in vehicle brakes once in the ego's lane, m/s^2 (a comfortable 2 m/s^2).
CUT_IN_BRAKE_MPS2 = 2.0


# --------------------------------------------------------------------------------------
# Vehicle types and demand parameters
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleTypeSpec:
    """One SUMO vType of the background traffic mix.

    Parameters
    ----------
    type_id
        SUMO vType id.
    vclass
        SUMO vehicle class.
    share
        Fraction of the vehicles drawn from this type (the mix's shares sum to 1).
    length_m, width_m, min_gap_m
        Dimensions and standstill gap, m.
    max_speed_mps
        Top speed, m/s.
    accel_mps2, decel_mps2, emergency_decel_mps2
        Comfortable acceleration, deceleration and the emergency limit, m/s^2.
    sigma
        Krauss driver imperfection in [0, 1].
    tau_s
        Desired time headway of the car-following model, s.
    speed_factor_sd
        Standard deviation of the desired-speed factor (multiplier on the lane speed
        limit); SUMO draws it per vehicle from ``normc(1, sd, 0.2, 2)`` with the run's
        ``--seed``.
    color
        RGB colour in sumo-gui.
    """

    type_id: str
    vclass: str
    share: float
    length_m: float
    width_m: float
    min_gap_m: float
    max_speed_mps: float
    accel_mps2: float
    decel_mps2: float
    emergency_decel_mps2: float
    sigma: float = 0.5
    tau_s: float = 1.0
    speed_factor_sd: float = 0.1
    color: str = "1,1,0"

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise UsageError(f"vType {self.type_id}: share must be in [0, 1], got {self.share}")
        for name in ("length_m", "width_m", "max_speed_mps", "accel_mps2", "decel_mps2", "tau_s"):
            if not getattr(self, name) > 0:
                raise UsageError(f"vType {self.type_id}: {name} must be > 0, got {getattr(self, name)}")
        if self.emergency_decel_mps2 < self.decel_mps2:
            raise UsageError(f"vType {self.type_id}: emergency_decel_mps2 must be >= decel_mps2")

    @property
    def speed_factor(self) -> str:
        """SUMO's speed-factor distribution string."""
        return f"normc(1.0,{self.speed_factor_sd:g},0.2,2.0)"

    def desired_speed_mps(self, lane_speed_mps: float) -> float:
        """Mean desired speed on a lane with the given limit, m/s (speed factor mean 1)."""
        return min(self.max_speed_mps, lane_speed_mps)

    def xml_attrs(self) -> dict[str, str]:
        """Attributes of the ``<vType>`` element."""
        return {
            "id": self.type_id, "vClass": self.vclass, "length": f"{self.length_m:g}",
            "width": f"{self.width_m:g}", "minGap": f"{self.min_gap_m:g}",
            "maxSpeed": f"{self.max_speed_mps:g}", "accel": f"{self.accel_mps2:g}",
            "decel": f"{self.decel_mps2:g}", "emergencyDecel": f"{self.emergency_decel_mps2:g}",
            "sigma": f"{self.sigma:g}", "tau": f"{self.tau_s:g}",
            "speedFactor": self.speed_factor, "color": self.color,
        }  # fmt: skip


# The background mix: ~90 % cars, ~10 % heavy vehicles. Car values are SUMO's passenger
# defaults (accel 2.6, decel 4.5, emergencyDecel 9, sigma 0.5, tau 1, minGap 2.5; SUMO
# docs "Vehicle Type Parameter Defaults") with a 4.5 m car; the speed-factor spread
# normc(1, 0.1) is SUMO's default. Trucks: EU articulated HGV, 16.5 m x 2.55 m (Directive
# 96/53/EC maxima), speed limiter 90 km/h (Directive 92/6/EEC); coach 12 m, limiter
# 100 km/h (Directive 2002/85/EC). Heavy-vehicle accel/decel: SUMO's truck/coach defaults.
CAR = VehicleTypeSpec("car", "passenger", 0.90, 4.5, 1.8, 2.5, 55.56, 2.6, 4.5, 9.0)
TRUCK = VehicleTypeSpec("truck", "truck", 0.08, 16.5, 2.55, 2.5, 25.0, 1.0, 4.0, 7.0,
                        speed_factor_sd=0.05, color="0.6,0.6,0.6")
COACH = VehicleTypeSpec("coach", "coach", 0.02, 12.0, 2.55, 2.5, 27.78, 2.0, 4.0, 7.0,
                        speed_factor_sd=0.05, color="0,0.6,1")
DEFAULT_MIX = (CAR, TRUCK, COACH)


@dataclass(frozen=True)
class DemandParams:
    """How background traffic is generated.

    Parameters
    ----------
    mix
        Vehicle types with their shares.
    min_headway_s
        Shift of the headway distribution, s: time headways are ``h_min + Exp`` with mean
        ``3600 / density_vphpl`` (shifted negative exponential, Cowan 1975 model M2),
        space headways at t = 0 the same times the lane's mean desired speed.
    lead_headway_s
        ``(lo, hi)``: the time headway at the ego's speed of the leader placed ahead of
        the ego in its lane and of the follower behind it, drawn uniformly, s.
    side_clear_m
        Longitudinal clearance to the ego in the other lanes, m (no spawn overlapping
        the ego's length; side by side in another lane is allowed).
    lane_speed_step
        With a flow speed ratio: how much faster (slower) the mean desired speed of each
        lane left (right) of the ego's start lane is, as a fraction of the ego lane's.
    min_lane_speed_fraction
        Floor of a lane's mean desired speed, as a fraction of the ego lane's.
    desired_speed_clip_sd
        Per-vehicle desired speeds are the lane mean times ``N(1, speed_factor_sd)``
        truncated at this many standard deviations.
    """

    mix: tuple[VehicleTypeSpec, ...] = DEFAULT_MIX
    min_headway_s: float = 1.0
    # The "realistic time headways, 1-3 s": motorway car-following headways
    # cluster between 1 and 2 s with a tail to 3 s and beyond (Brackstone & McDonald,
    # "Driver headway: how close is too close on a motorway?", Ergonomics 50(8), 2007);
    # uniform over the range is an assumption. 1 s is also SUMO's tau, so Krauss
    # drivers are safe at the lower end.
    lead_headway_s: tuple[float, float] = (1.0, 3.0)
    side_clear_m: float = 5.0
    # Assumed (no measured source here): about 10 km/h between adjacent motorway lanes
    # at 100-120 km/h, lane speeds rising from right to left; 8 % of the ego lane's
    # speed per lane.
    lane_speed_step: float = 0.08
    min_lane_speed_fraction: float = 0.5
    desired_speed_clip_sd: float = 2.0

    def __post_init__(self) -> None:
        if not self.mix:
            raise UsageError("DemandParams.mix must not be empty")
        total = sum(t.share for t in self.mix)
        if abs(total - 1.0) > 1e-9:
            raise UsageError(f"DemandParams.mix: shares must sum to 1, got {total:g}")
        if len({t.type_id for t in self.mix}) != len(self.mix):
            raise UsageError("DemandParams.mix: type ids must be unique")
        if not self.min_headway_s > 0:
            raise UsageError(f"DemandParams.min_headway_s must be > 0, got {self.min_headway_s}")
        lo, hi = self.lead_headway_s
        if not 0 < lo <= hi:
            raise UsageError(f"DemandParams.lead_headway_s must be 0 < lo <= hi, got {self.lead_headway_s}")
        if not 0 <= self.lane_speed_step < 1:
            raise UsageError(f"DemandParams.lane_speed_step must be in [0, 1), got {self.lane_speed_step}")

    def mean_desired_speed_mps(self, lane_speed_mps: float) -> float:
        """Space-mean desired speed of the mix on a lane with the given limit, m/s.

        The shares are shares of the flow, so the density is ``k = sum_i q_i / v_i`` and
        the speed that turns the flow into it is the flow-weighted harmonic mean
        ``1 / sum_i (share_i / v_i)`` (space-mean speed, Wardrop 1952).
        """
        return 1.0 / sum(t.share / t.desired_speed_mps(lane_speed_mps) for t in self.mix)


@dataclass(frozen=True)
class FlowSpeeds:
    """Desired speeds of the background flow relative to the ego (a ``flow_speed_ratio``).

    The flow in the ego's start lane index wants ``ratio * ego_speed_mps`` on average;
    each lane further left ``lane_speed_step`` of that more, each further right less
    (slower right lanes), never above the edge's speed limit. Every vehicle draws its
    own desired speed around its lane's mean (`draw_mps`); it is written as its own
    vType's maxSpeed with speedFactor 1, so SUMO drives ``min(desired, lane limit)``:
    it still slows for the lower limits of curve edges.
    """

    ego_speed_mps: float
    ratio: float
    ego_lane: int
    params: DemandParams

    def lane_mean_mps(self, lane: int, limit_mps: float) -> float:
        """Mean desired speed of lane ``lane`` (0 = rightmost) under a limit, m/s."""
        p = self.params
        factor = max(1.0 + p.lane_speed_step * (lane - self.ego_lane), p.min_lane_speed_fraction)
        return min(self.ratio * self.ego_speed_mps * factor, limit_mps)

    def draw_mps(self, vtype: VehicleTypeSpec, lane: int, limit_mps: float,
                 rng: np.random.Generator) -> float:
        """One vehicle's desired speed, m/s: its lane's mean times a truncated N(1, sd)."""
        c = self.params.desired_speed_clip_sd
        factor = 1.0 + vtype.speed_factor_sd * float(np.clip(rng.standard_normal(), -c, c))
        return round(min(self.lane_mean_mps(lane, limit_mps) * factor, vtype.max_speed_mps), 1)


# --------------------------------------------------------------------------------------
# Demand planning (pure)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannedVehicle:
    """One background vehicle of the route file.

    Parameters
    ----------
    vehicle_id, type_id, route_id
        Ids in the route file.
    depart_s
        Departure time, s.
    lane_index
        Departure lane, 0 = rightmost.
    depart_pos
        SUMO departPos: a front-bumper position in m, or ``"base"`` (enter at the lane start).
    depart_speed
        SUMO departSpeed (``"max"``: the fastest safe speed up to its desired speed).
    edge_id
        Departure edge (the route's first edge).
    desired_speed_mps
        Its own desired speed, m/s (written as a vType ``<type_id>@<speed>`` with that
        maxSpeed); None: its type's speed-factor distribution on the lane limit.
    """

    vehicle_id: str
    type_id: str
    route_id: str
    depart_s: float
    lane_index: int
    depart_pos: str
    depart_speed: str
    edge_id: str
    desired_speed_mps: float | None = None

    @property
    def vtype_id(self) -> str:
        """The vType the route file gives it."""
        if self.desired_speed_mps is None:
            return self.type_id
        return f"{self.type_id}@{self.desired_speed_mps:.1f}"


@dataclass(frozen=True)
class Demand:
    """Background traffic: routes, vehicles and the numbers they were drawn from.

    Parameters
    ----------
    routes
        ``(route_id, edges)`` pairs.
    vehicles
        Every vehicle, sorted by departure time.
    prefilled
        Number of vehicles placed on the road at t = 0.
    expected_prefilled
        Expected number at t = 0 from the density: sum over filled lanes of
        ``length * density / (3600 * mean desired speed)`` (q = k v).
    inflow_lanes
        ``(edge_id, lane_index)`` of the entry lanes the inflow uses.
    """

    routes: tuple[tuple[str, tuple[str, ...]], ...]
    vehicles: tuple[PlannedVehicle, ...]
    prefilled: int
    expected_prefilled: float
    inflow_lanes: tuple[tuple[str, int], ...]


def demand_routes(net: NetInfo, ego_route: Sequence[str]) -> tuple[tuple[str, ...], ...]:
    """Routes the background traffic drives: the ego's route, then one per other entry.

    An entry is an edge no other edge leads to (a source at the net's fringe). Each
    entry that reaches the ego's last edge gets its shortest such route (fewest
    edges), if that route runs at most `CORRIDOR_M` on edges off the ego's route (the
    traffic is a corridor around the ego, not the whole net) and every edge of it has a
    lane cars may use; other entries carry no traffic.

    Parameters
    ----------
    net
        Static facts of the net.
    ego_route
        The ego's route edges.

    Returns
    -------
    tuple of tuple of str
        Routes; the first one is the ego's route.
    """
    ego_route = tuple(ego_route)
    if not ego_route:
        raise UsageError("demand_routes: the ego route is empty")
    fed = {s for e in net.edges.values() for s in e.successors}
    entries = sorted(e for e in net.edges if e not in fed and e != ego_route[0])
    target = ego_route[-1]
    routes = [ego_route]
    on_route = set(ego_route)
    for entry in entries:
        path = _shortest_path(net, entry, target)
        if path is None or path in routes:
            continue
        off_m = sum(net.edges[e].lane_lengths_m[0] for e in path if e not in on_route)
        drivable = all(any(net.edges[e].allows(i, CAR.vclass) for i in range(net.edges[e].lane_count))
                       for e in path)
        if off_m <= CORRIDOR_M and drivable:
            routes.append(path)
    return tuple(routes)


def _shortest_path(net: NetInfo, start: str, goal: str) -> tuple[str, ...] | None:
    prev: dict[str, str | None] = {start: None}
    queue = deque([start])
    while queue:
        cur = queue.popleft()
        if cur == goal:
            path = [cur]
            while prev[path[-1]] is not None:
                path.append(prev[path[-1]])  # type: ignore[arg-type]
            return tuple(reversed(path))
        for nxt in net.edges[cur].successors:
            if nxt not in prev:
                prev[nxt] = cur
                queue.append(nxt)
    return None


def _continuing_lanes(net: NetInfo, route: Sequence[str], k: int) -> list[int]:
    """Lanes of ``route[k]`` that cars may use with a connection to ``route[k + 1]`` (every
    car lane on the last edge): service lanes, shoulders and bus lanes carry no demand."""
    info = net.edges[route[k]]
    lanes = range(info.lane_count) if k + 1 >= len(route) else [
        i for i, succ in enumerate(info.lane_successors) if any(te == route[k + 1] for te, _ in succ)]
    return [i for i in lanes if info.allows(i, CAR.vclass)]


def _allowed_type(mix: Sequence[VehicleTypeSpec], info, lane: int, vtype: VehicleTypeSpec) -> VehicleTypeSpec:
    """``vtype``, or the mix's first type the lane allows where it does not (a car lane
    closed to trucks gets a car instead)."""
    if info.allows(lane, vtype.vclass):
        return vtype
    return next((t for t in mix if info.allows(lane, t.vclass)), vtype)


def _ego_lane_window(net: NetInfo, ego_route: Sequence[str], ego_lane: int) -> dict[str, tuple[int, float]]:
    """Per ego-route edge: the lane the ego drives there and the edge's start in route distance."""
    lanes = net.follow_lanes(list(ego_route), ego_lane)
    out: dict[str, tuple[int, float]] = {}
    offset = 0.0
    for edge_id, lane in zip(ego_route, lanes):
        out.setdefault(edge_id, (lane, offset))
        offset += net.edges[edge_id].lane_lengths_m[lane]
    return out


def density_demand(
    net: NetInfo,
    ego_route: Sequence[str],
    ego_lane: int,
    ego_pos_m: float,
    ego_speed_mps: float,
    ego_length_m: float,
    density_vphpl: float,
    duration_s: float,
    rng: np.random.Generator,
    params: DemandParams = DemandParams(),
    flow_speed_ratio: float | None = None,
) -> Demand:
    """Plan the background traffic of a ``density`` context (pure).

    Every lane of every edge the demand routes use is filled at t = 0 with vehicles at
    the density that carries ``density_vphpl`` at the lane's mean desired speed
    (k = q / v), except lanes that end before the route goes on (acceleration lanes).
    Every entry lane then receives an inflow of ``density_vphpl`` over
    ``[0, duration_s)``. Time headways are shifted negative exponential (Cowan 1975, M2)
    with shift ``params.min_headway_s``; space headways at t = 0 are those headways
    times the lane's mean desired speed.

    Around the ego: in its lane a leader and a follower sit at time headways drawn from
    ``params.lead_headway_s`` at the ego's speed (the rest of the lane's pre-fill keeps
    at least the minimum spacing to them); in the other lanes nobody overlaps the ego's
    length (``params.side_clear_m``), so vehicles beside and behind it are where the
    density puts them.

    Parameters
    ----------
    net
        Static facts of the net.
    ego_route, ego_lane, ego_pos_m
        The ego's route, start lane and front-bumper start position on the first edge, m.
    ego_speed_mps, ego_length_m
        Ego start (cruise) speed, m/s, and length, m.
    density_vphpl
        Flow per lane, vehicles per hour per lane (> 0).
    duration_s
        Inflow duration, s.
    rng
        Source of randomness (vehicle types, positions, arrival times, desired speeds).
    params
        Mix, headway and lane-speed parameters.
    flow_speed_ratio
        Mean desired speed of the flow in the ego's lane over the ego's cruise speed
        (`FlowSpeeds`); None: every vehicle aims for the lane limit times its type's
        SUMO speed-factor distribution.

    Returns
    -------
    Demand
        Routes and vehicles, sorted by departure.
    """
    if not density_vphpl > 0:
        raise UsageError(f"density_demand: density_vphpl must be > 0, got {density_vphpl}")
    if not duration_s > 0:
        raise UsageError(f"density_demand: duration_s must be > 0, got {duration_s}")
    if flow_speed_ratio is not None and not flow_speed_ratio > 0:
        raise UsageError(f"density_demand: flow_speed_ratio must be > 0, got {flow_speed_ratio}")
    routes = demand_routes(net, ego_route)
    route_ids: dict[tuple[str, ...], str] = {}

    def route_id(edges: tuple[str, ...]) -> str:
        if edges not in route_ids:
            route_ids[edges] = f"r{len(route_ids)}"
        return route_ids[edges]

    flow = (FlowSpeeds(ego_speed_mps, flow_speed_ratio, ego_lane, params)
            if flow_speed_ratio is not None else None)

    def lane_mean_mps(lane: int, limit_mps: float) -> float:
        if flow is None:
            return params.mean_desired_speed_mps(limit_mps)
        return params.mean_desired_speed_mps(flow.lane_mean_mps(lane, limit_mps))

    def desired(vtype: VehicleTypeSpec, lane: int, limit_mps: float) -> float | None:
        return None if flow is None else flow.draw_mps(vtype, lane, limit_mps, rng)

    shares = np.array([t.share for t in params.mix])
    max_len = max(t.length_m for t in params.mix) + max(t.min_gap_m for t in params.mix) + 1.0
    rate_vps = density_vphpl / 3600.0
    mean_headway_s = 1.0 / rate_vps
    if mean_headway_s <= params.min_headway_s:
        raise UsageError(f"density_vphpl {density_vphpl:g} needs headways below min_headway_s "
                         f"{params.min_headway_s:g} s")
    ego_lanes = _ego_lane_window(net, ego_route, ego_lane)
    lo, hi = params.lead_headway_s
    lead_gap_m = ego_speed_mps * float(rng.uniform(lo, hi))  # leader's rear to the ego's front
    rear_gap_m = ego_speed_mps * float(rng.uniform(lo, hi))  # ego's rear to the follower's front
    v_ego_lane = lane_mean_mps(ego_lane, net.edges[ego_route[0]].speed_mps)
    ego_lane_space_m = max(v_ego_lane * params.min_headway_s, max_len)
    neighbours = _ego_lane_neighbours(net, ego_route, ego_lanes, ego_pos_m, ego_length_m,
                                      lead_gap_m, rear_gap_m, params, rng)
    # The pre-fill of the ego's lane keeps the minimum spacing to the ego and to them.
    keep_out = _ego_lane_keep_out(neighbours, ego_lanes, ego_pos_m, ego_length_m, ego_lane_space_m)

    vehicles: list[PlannedVehicle] = []
    expected = 0.0
    seen: set[str] = set()
    # Lowest front position placed per (edge, lane): the headway to the first vehicle of
    # the edge downstream carries over across the junction.
    last_pos: dict[tuple[str, int], float] = {}
    for route in routes:  # pre-fill downstream first, so leaders are inserted before followers
        for k in range(len(route) - 1, -1, -1):
            edge_id = route[k]
            if edge_id in seen:
                continue
            seen.add(edge_id)
            rest = route[k:]
            rid = route_id(rest)
            info = net.edges[edge_id]
            for lane in _continuing_lanes(net, rest, 0):
                v_mean = lane_mean_mps(lane, info.speed_mps)
                mean_space = v_mean * mean_headway_s  # k = q / v: mean space headway = v / q
                min_space = max(v_mean * params.min_headway_s, max_len)
                if mean_space <= min_space:
                    logger.warning("edge %s: %g veh/h/lane exceeds what fits at %.1f m/s; placing at "
                                   "the minimum spacing %.1f m", edge_id, density_vphpl, v_mean, min_space)
                length = info.lane_lengths_m[lane]
                expected += length / mean_space
                pos = length - 1.0 - rng.uniform(0.0, mean_space)
                downstream = [last_pos[(te, tl)] for te, tl in info.lane_successors[lane]
                              if (te, tl) in last_pos and k + 1 < len(route) and te == route[k + 1]]
                if downstream:  # keep at least min_space to the first vehicle past the junction
                    pos = min(pos, length + min(downstream) - min_space)
                n = 0
                while True:
                    vtype = _allowed_type(params.mix, info, lane, params.mix[int(rng.choice(len(params.mix), p=shares))])
                    if pos < vtype.length_m + 0.5:
                        break
                    if not _in_ego_zone(edge_id, lane, pos, vtype.length_m, ego_lanes, ego_pos_m,
                                        keep_out, ego_length_m, params.side_clear_m):
                        vehicles.append(PlannedVehicle(
                            f"pre.{edge_id}.{lane}.{n}", vtype.type_id, rid, 0.0, lane,
                            f"{pos:.2f}", "max", edge_id, desired(vtype, lane, info.speed_mps)))
                        n += 1
                    last_pos[(edge_id, lane)] = pos
                    pos -= min_space + rng.exponential(max(mean_space - min_space, 1e-6))
    for vtype, edge_id, pos, name in neighbours:
        info = net.edges[edge_id]
        lane = ego_lanes[edge_id][0]
        vehicle = PlannedVehicle(
            f"pre.{name}", vtype.type_id, route_id(tuple(ego_route[ego_route.index(edge_id):])), 0.0,
            lane, f"{pos:.2f}", "max", edge_id, desired(vtype, lane, info.speed_mps))
        # SUMO inserts in file order and refuses a vehicle that its already inserted
        # follower could not brake for: it goes before the first one behind it on its lane.
        behind = [i for i, v in enumerate(vehicles)
                  if v.edge_id == edge_id and v.lane_index == lane and float(v.depart_pos) < pos]
        vehicles.insert(behind[0] if behind else len(vehicles), vehicle)
    prefilled = len(vehicles)

    inflow_lanes: list[tuple[str, int]] = []
    for route in routes:
        entry = route[0]
        rid = route_id(route)
        limit = net.edges[entry].speed_mps
        for lane in _continuing_lanes(net, route, 0):
            inflow_lanes.append((entry, lane))
            t = rng.uniform(0.0, mean_headway_s)
            n = 0
            while t < duration_s:
                vtype = _allowed_type(params.mix, net.edges[entry], lane,
                                      params.mix[int(rng.choice(len(params.mix), p=shares))])
                vehicles.append(PlannedVehicle(f"in.{entry}.{lane}.{n}", vtype.type_id, rid,
                                               round(t, 3), lane, "base", "max", entry,
                                               desired(vtype, lane, limit)))
                n += 1
                t += params.min_headway_s + rng.exponential(mean_headway_s - params.min_headway_s)
    vehicles.sort(key=lambda v: v.depart_s)  # stable: the pre-fill order is kept at t = 0
    return Demand(
        routes=tuple((rid, edges) for edges, rid in route_ids.items()),
        vehicles=tuple(vehicles), prefilled=prefilled, expected_prefilled=expected,
        inflow_lanes=tuple(inflow_lanes),
    )


def _ego_lane_neighbours(net: NetInfo, ego_route: Sequence[str], ego_lanes: dict[str, tuple[int, float]],
                         ego_pos_m: float, ego_length_m: float, lead_gap_m: float, rear_gap_m: float,
                         params: DemandParams, rng: np.random.Generator
                         ) -> list[tuple[VehicleTypeSpec, str, float, str]]:
    """The leader and the follower of the ego in its lane: ``(type, edge, front pos, name)``.

    The leader's rear is ``lead_gap_m`` ahead of the ego's front, the follower's front
    ``rear_gap_m`` behind the ego's rear, along the ego's route; one that does not fit
    on the route (before its start or past its end) is left out.
    """
    shares = np.array([t.share for t in params.mix])
    out = []
    for name, sign in (("lead", 1), ("follow", -1)):
        vtype = params.mix[int(rng.choice(len(params.mix), p=shares))]
        if sign > 0:
            front = ego_pos_m + lead_gap_m + vtype.length_m
        else:
            front = ego_pos_m - ego_length_m - rear_gap_m
        where = _on_ego_lanes(net, ego_route, ego_lanes, front, vtype.length_m)
        if where is None:
            logger.info("traffic: no room for the ego's %s on its route (front at %.1f m)", name, front)
            continue
        out.append((vtype, where[0], where[1], name))
    return out


def _on_ego_lanes(net: NetInfo, ego_route: Sequence[str], ego_lanes: dict[str, tuple[int, float]],
                  route_pos_m: float, length_m: float) -> tuple[str, float] | None:
    """(edge, front pos) of a front-bumper route distance on the ego's lanes (None: no room)."""
    for edge_id in ego_route:
        lane, offset = ego_lanes[edge_id]
        pos = route_pos_m - offset
        if 0.0 <= pos <= net.edges[edge_id].lane_lengths_m[lane]:
            return (edge_id, pos) if pos >= length_m + 0.5 else None
    return None


def _ego_lane_keep_out(neighbours: list[tuple[VehicleTypeSpec, str, float, str]],
                       ego_lanes: dict[str, tuple[int, float]], ego_pos_m: float,
                       ego_length_m: float, min_space_m: float) -> tuple[float, float]:
    """Front positions in the ego's lane, relative to the ego's front, left to the pre-fill.

    ``(behind, ahead)``: the lane's pre-fill puts no front in ``(-behind, ahead)``: it
    keeps ``min_space_m`` (front to front) beyond the placed leader and follower, or
    beyond the ego where one is missing.
    """
    ahead, behind = min_space_m, ego_length_m + min_space_m
    for vtype, edge_id, pos, name in neighbours:
        d = ego_lanes[edge_id][1] + pos - ego_pos_m
        if name == "lead":
            ahead = d + min_space_m
        else:
            behind = -d + min_space_m
    return behind, ahead


def _in_ego_zone(edge_id: str, lane: int, front_pos_m: float, length_m: float,
                 ego_lanes: dict[str, tuple[int, float]], ego_pos_m: float,
                 keep_out: tuple[float, float], ego_length_m: float, side_clear_m: float) -> bool:
    """Whether a pre-filled vehicle there would start too close to the ego or its neighbours."""
    if edge_id not in ego_lanes:
        return False
    ego_lane, offset = ego_lanes[edge_id]
    d = offset + front_pos_m - ego_pos_m  # its front relative to the ego's front, route distance
    if lane == ego_lane:
        behind, ahead = keep_out
        return -behind < d < ahead
    return -(ego_length_m + side_clear_m) < d < length_m + side_clear_m


def event_vtype(index: int, event: TrafficEvent) -> VehicleTypeSpec:
    """The vType of an event's vehicle: a car that can brake at the event's rate.

    Its decel (and emergency decel) are raised to ``decel_mps2`` so SUMO's speed mode
    lets it brake that hard; no driver imperfection, so it holds commanded speeds.
    """
    decel = max(CAR.decel_mps2, event.decel_mps2 if event.kind == "lead_brake" else 0.0)
    return replace(CAR, type_id=f"event{index}", share=0.0, decel_mps2=decel,
                   emergency_decel_mps2=max(CAR.emergency_decel_mps2, decel), sigma=0.0,
                   speed_factor_sd=0.0, color="1,0,0")


def desired_speed_vtypes(base: Sequence[VehicleTypeSpec], demand: Demand) -> list[VehicleTypeSpec]:
    """One vType per (type, desired speed) the demand's vehicles use.

    A copy of the base type with maxSpeed = the desired speed and no speed-factor
    spread: SUMO then aims for ``min(desired, lane limit)`` (vType maxSpeed caps the
    speed-factor-scaled lane speed; SUMO docs, "Vehicle Type Parameters"), so the
    desired speed is the vehicle's own and curve edges still slow it down.
    """
    by_id = {t.type_id: t for t in base}
    out: dict[str, VehicleTypeSpec] = {}
    for v in demand.vehicles:
        if v.desired_speed_mps is None or v.vtype_id in out:
            continue
        if v.type_id not in by_id:
            raise UsageError(f"vehicle {v.vehicle_id}: unknown vType {v.type_id!r}")
        out[v.vtype_id] = replace(by_id[v.type_id], type_id=v.vtype_id,
                                  max_speed_mps=max(v.desired_speed_mps, 0.1), speed_factor_sd=0.0)
    return sorted(out.values(), key=lambda t: t.type_id)


def write_routes(path: Path, vtypes: Sequence[VehicleTypeSpec], demand: Demand | None) -> Path:
    """Write vTypes and the demand as a SUMO route file.

    Parameters
    ----------
    path
        Output ``.rou.xml``.
    vtypes
        Vehicle types to define.
    demand
        Background vehicles, or None for types only.

    Returns
    -------
    Path
        ``path``.
    """
    root = ET.Element("routes")
    root.append(ET.Comment(" generated by predcomp.sim.traffic "))
    vtypes = [*vtypes, *(desired_speed_vtypes(vtypes, demand) if demand is not None else ())]
    for vt in vtypes:
        attrs = vt.xml_attrs()
        if vt.speed_factor_sd == 0.0:
            attrs["speedFactor"] = "1"
        ET.SubElement(root, "vType", attrs)
    if demand is not None:
        for rid, edges in demand.routes:
            ET.SubElement(root, "route", {"id": rid, "edges": " ".join(edges)})
        for v in demand.vehicles:
            ET.SubElement(root, "vehicle", {
                "id": v.vehicle_id, "type": v.vtype_id, "route": v.route_id,
                "depart": f"{v.depart_s:.3f}", "departLane": str(v.lane_index),
                "departPos": v.depart_pos, "departSpeed": v.depart_speed,
            })  # fmt: skip
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)
    return path


# --------------------------------------------------------------------------------------
# Scripted events
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# The plan
# --------------------------------------------------------------------------------------


@dataclass
class TrafficPlan:
    """Demand files for SUMO's start and the hooks of the scripted events.

    Parameters
    ----------
    route_files, additional_files
        Files to pass to `SumoBridge.start` (all inside the work directory).
    events
        The scripted events (`LeadBrake`, `CutIn`), in scenario order.
    demand
        The background traffic that was written, or None.
    """

    route_files: tuple[Path, ...] = ()
    additional_files: tuple[Path, ...] = ()
    events: list[_Event] = field(default_factory=list)
    demand: Demand | None = None

    def on_start(self, sim: SumoBridge) -> None:
        """Called once after the ego is in the simulation: inserts the event vehicles."""
        if not self.events:
            return
        obs = sim.ego_observation()
        for event in self.events:
            event.step(sim, obs)

    def on_step(self, sim: SumoBridge, obs: EgoObservation) -> None:
        """Called every step before SUMO advances: runs the events' schedules."""
        for event in self.events:
            event.step(sim, obs)

    def summary(self) -> dict[str, float | str]:
        """Flat facts about the traffic of the run (for metrics): ``event<i>_<kind>_<fact>``."""
        out: dict[str, float | str] = {}
        if self.demand is not None:
            out["traffic_prefilled"] = self.demand.prefilled
            out["traffic_planned_vehicles"] = len(self.demand.vehicles)
        for ev in self.events:
            prefix = f"event{ev.index}_{ev.spec.kind}_"
            for key, value in ev.record.items():
                if key not in ("kind", "vehicle_id"):
                    out[prefix + key] = value
        return out


def plan_traffic(scenario: Scenario, workdir: Path, seed: int) -> TrafficPlan:
    """The traffic plan of ``scenario``; files are written into ``workdir`` only.

    Contexts: ``"none"`` (an empty plan), ``"density"`` (background traffic at
    ``density_vphpl``, plus any ``[[traffic.events]]`` on top) and ``"events"`` (the
    scripted event vehicles on an otherwise empty road).

    Parameters
    ----------
    scenario
        A validated scenario.
    workdir
        Existing or new directory for the demand file (``traffic.rou.xml``).
    seed
        Run seed: the Python-side randomness uses ``numpy.random.default_rng(seed)``.

    Returns
    -------
    TrafficPlan
        Files and event hooks for `predcomp.sim.cosim.run_scenario`.

    Raises
    ------
    UsageError
        The context cannot be built on this net (e.g. a cut-in without a lane beside the ego).
    """
    spec = scenario.traffic
    if spec.context == "none" and not spec.events:
        return TrafficPlan()
    if spec.context not in ("density", "events"):
        raise UsageError(f"unknown traffic context {spec.context!r}")
    net = edge_info(read_net(scenario.net_file))
    ego = scenario.ego
    route = tuple(ego.route)
    for i, ev in enumerate(spec.events):
        if ev.kind == "cut_in":
            src = ego.start_lane + (1 if ev.side == "left" else -1)
            if not 0 <= src < net.edges[route[0]].lane_count:
                raise UsageError(f"{scenario.source}: traffic.events[{i}].side: no lane {ev.side} of "
                                 f"the ego's start lane {ego.start_lane} on '{route[0]}'")
    demand = None
    if spec.context == "density":
        rng = np.random.default_rng(seed)
        demand = density_demand(net, route, ego.start_lane, ego.start_pos_m, ego.speed_mps,
                                ego.vehicle_params.length_m, spec.density_vphpl,
                                scenario.duration_s, rng, flow_speed_ratio=spec.flow_speed_ratio)
    vtypes = [*DEFAULT_MIX] if demand is not None else []
    vtypes += [event_vtype(i, ev) for i, ev in enumerate(spec.events)]
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    path = write_routes(workdir / ROUTE_FILE_NAME, vtypes, demand)
    events = [_EVENT_CLASSES[ev.kind](i, ev, net, route) for i, ev in enumerate(spec.events)]
    if demand is not None:
        logger.info("traffic: %d vehicles on the road at t=0 (expected %.1f), %d in total, %s",
                    demand.prefilled, demand.expected_prefilled, len(demand.vehicles), path)
    return TrafficPlan(route_files=(path,), events=events, demand=demand)
