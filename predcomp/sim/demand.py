"""Background traffic of a ``density`` context: vehicle types, the demand plan and its route file.

The demand is planned by pure functions on the net's static facts: `demand_routes`
(the ego's route and one per entry of the net that leads onto it) and
`density_demand` (vehicles already on the road at t = 0 and the inflow at every entry,
at ``density_vphpl`` vehicles per hour per lane, randomised from the caller's
``numpy.random.Generator``); only `write_routes` does I/O (the ``.rou.xml`` SUMO loads).
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from predcomp.errors import UsageError
from predcomp.road.road import NetInfo

logger = logging.getLogger(__name__)

#: Farthest an entry's route may run off the ego's route before joining it, m: the
#: background traffic fills a corridor around the ego, not a whole foreign net.
CORRIDOR_M = 1000.0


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
    root.append(ET.Comment(" generated by predcomp.sim.demand "))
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
