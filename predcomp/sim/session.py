"""One predcomp-driven ego inside a running SUMO: the per-step protocol (`EgoSession`).

Shared by the loop (`predcomp.sim.cosim.run_scenario`) and by a user's loop
(`predcomp.sim.plugin`): read SUMO's view of the ego, advance the `predcomp.sim.driver.EgoDriver`,
push its pose into SUMO (front bumper, exact position, plant speed), and after SUMO's step
check its report. The session owns what needs SUMO: the following speed behind the leaders
that count, the trace's interaction columns, and the SUMO-side outcomes (off road, route end,
stall, collision). `taken_over_driver` builds the driver for a vehicle SUMO already drives.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pandas as pd

from predcomp.errors import SumoError
from predcomp.road.course import Course, lane_blend_offsets
from predcomp.road.reference import OffsetSum
from predcomp.road.road import is_junction_gap
from predcomp.scenario import Scenario
from predcomp.sim.driver import EgoDriver, make_driver, where
from predcomp.sim.interaction import ConflictTracker, Follower, footprint_lanes, nearby_contacts
from predcomp.sim.records import TRACE_COLUMNS, Outcome
from predcomp.sim.tactics import (
    DEFAULT_DECEL_MPS2,
    following_accel_mps2,
    lane_entries_m,
    lane_entries_now_m,
    leaders_to_follow,
    safe_following_speed_mps,
)
from predcomp.vehicle import plant as plant_mod

EGO_ID = "ego"
# An ego slower than this, m/s, ...
STALL_SPEED_MPS = 0.5
# ... for longer than this, s, without a standing leader closer than STALL_QUEUE_GAP_M
# in its lane (a queue it waits in) has stalled (e.g. stuck before a forced lane change).
STALL_TIME_S = 10.0
STALL_QUEUE_GAP_M = 20.0
# SUMO calls an ego pushed past its last lane's end off the road, not arrived: within
# this slack of the course's end (beyond the bumper's reach of one step), m, that is `route_end`.
ROUTE_END_SLACK_M = 2.0
# SUMO finds no lane for the ego's front bumper in a junction gap (a net without internal
# links); it may keep failing while the bumper is within this distance beyond either end
# of the gap's connector, m, before SUMO's view counts as off the road.
JUNCTION_GAP_MARGIN_M = 5.0
# How far ahead (time at the ego's speed) a lane the planned path enters makes that
# lane's vehicles count for car following, s.
FOLLOW_LOOKAHEAD_S = 4.0


class EgoSession:
    """One predcomp-driven ego inside a running SUMO: the per-step protocol of the loop.

    Each step: `drive` (read SUMO's view of the ego, advance the driver, push the new
    pose), then SUMO steps, then `check` (collisions, teleports, arrival). Rows and
    counters accumulate here; any outcome ends the session.

    Times in outcome reasons are on the trace's clock (``time_s``: 0 at the run's start,
    or at the take-over in plugin mode), at the end of the step the outcome happened in.
    """

    def __init__(self, sim, driver: EgoDriver, ego_id: str = EGO_ID, stall_time_s: float = STALL_TIME_S):
        if not (isinstance(stall_time_s, (int, float)) and stall_time_s > 0):
            raise ValueError(f"stall_time_s must be a number > 0, got {stall_time_s!r}")
        self.sim = sim
        self.driver = driver
        self.ego_id = ego_id
        self.stall_time_s = float(stall_time_s)
        self._stalled_steps = 0  # steps the ego has stood still without a queue ahead
        self.rows: list[dict] = []
        self._conflicts = ConflictTracker()
        # per row: SUMO's time of the observation and the ids of the vehicles directly behind
        self._row_times_s: list[float] = []
        self._behind_ids: list[frozenset[str]] = []
        # sumo_unplaced_steps: steps SUMO had no lane for the ego in a junction gap (driven on)
        self.counters = {"ego_collisions": 0, "teleports": 0, "sumo_collisions": 0, "sumo_unplaced_steps": 0}
        self._gaps: tuple[object, np.ndarray] = (None, np.zeros((0, 2)))  # (lane path, gap intervals)
        self.ego_s = 0.0  # wall time in plant + controller + course, s
        self.push_s = 0.0  # wall time pushing the ego's pose into SUMO (moveToXY + setSpeed), s
        # (course, lane-end blends, manoeuvre + lane-change offsets) of the planned path
        self._offset: tuple[Course | None, OffsetSum, OffsetSum] = (None, OffsetSum(()), OffsetSum(()))

    def drive(self, obs) -> Outcome | None:
        """Advance the ego one step from SUMO's observation ``obs`` and push its new pose."""
        driver, sim = self.driver, self.sim
        driver.consider_scripted(obs)
        driver.consider_lane_change(obs)
        follow, accel = self.following(obs)
        t0 = time.perf_counter()
        row, ended = driver.step(follow, accel)
        self.ego_s += time.perf_counter() - t0
        row["sumo_pos_err_m"] = obs.push_error_m
        row["lead_gap_m"] = obs.leader.gap_m if obs.leader.present else math.nan
        row["lead_speed_mps"] = obs.leader.speed_mps if obs.leader.present else math.nan
        row["sumo_edge_id"] = obs.edge_id if obs.on_road else ""
        row["sumo_lane_index"] = obs.lane_index if obs.on_road else -1
        behind = self._interaction(obs, row)
        self.rows.append(row)
        self._row_times_s.append(obs.time_s)
        self._behind_ids.append(behind)
        if ended is not None:
            return ended
        if not obs.on_road:
            if self._at_route_end(row["vx_mps"]):
                return Outcome("route_end", f"the ego reached the end of its route at "
                                            f"t = {driver.time_s:.2f} s")
            if not self._in_junction_gap():
                return Outcome("off_road", f"SUMO has the ego off the road at t = {driver.time_s:.2f} s, "
                                           f"{where(row)}, footprint overhang "
                                           f"{row['off_road_overhang_m']:+.2f} m")
            self.counters["sumo_unplaced_steps"] += 1
        stalled = self._stall(obs, row["vx_mps"])
        if stalled is not None:
            return stalled
        t0 = time.perf_counter()
        sim.push_ego(*driver.front_bumper_pose())
        self.push_s += time.perf_counter() - t0
        if sim.options.gui and driver.predicted_path_xy_m is not None:  # a user's controller's plan
            sim.show_path(driver.predicted_path_xy_m)
        return None

    def _at_route_end(self, speed_mps: float) -> bool:
        """True when the front bumper is at (or within one step of) the end of the course:
        SUMO reports a vehicle pushed past its last lane's end as off the road, not arrived."""
        driver = self.driver
        remaining_m = float(driver.course.path.s_m[-1]) - driver.s_m
        return remaining_m < driver.cg_to_front_bumper_m + max(speed_mps, 0.0) * driver.dt_s + ROUTE_END_SLACK_M

    def _in_junction_gap(self) -> bool:
        """True while the front bumper (SUMO's position) is on a junction the net has no
        internal lanes for, or within `JUNCTION_GAP_MARGIN_M` beyond either end of its
        connector: SUMO has no lane to map the ego to there (the driver's own drivable-area
        check still applies)."""
        driver = self.driver
        lane_path = driver.course.lane_path
        if self._gaps[0] is not lane_path:
            edges = np.asarray([is_junction_gap(str(e)) for e in lane_path.edge_id])
            # runs of gap samples: [first s, last s] of each
            change = np.flatnonzero(np.diff(np.concatenate([[0], edges.astype(int), [0]])))
            spans = np.column_stack([lane_path.s_m[change[0::2]], lane_path.s_m[change[1::2] - 1]]) \
                if change.size else np.zeros((0, 2))
            self._gaps = (lane_path, spans)
        bumper_s_m = driver.course.base_s(driver.s_m) + driver.cg_to_front_bumper_m
        spans = self._gaps[1]
        return bool(np.any((spans[:, 0] - JUNCTION_GAP_MARGIN_M <= bumper_s_m)
                           & (bumper_s_m <= spans[:, 1] + JUNCTION_GAP_MARGIN_M)))

    def _stall(self, obs, speed_mps: float) -> Outcome | None:
        """The `stalled` outcome once the ego has stood still too long outside a queue."""
        leader = obs.leader
        queued = (leader.present and leader.gap_m < STALL_QUEUE_GAP_M
                  and not (math.isfinite(leader.speed_mps) and leader.speed_mps >= STALL_SPEED_MPS))
        self._stalled_steps = self._stalled_steps + 1 if speed_mps < STALL_SPEED_MPS and not queued else 0
        stalled_s = self._stalled_steps * self.driver.dt_s
        if stalled_s > self.stall_time_s + 1e-9:  # counted in steps: no float drift
            return Outcome("stalled", f"the ego stood still (below {STALL_SPEED_MPS:g} m/s) for "
                                      f"{stalled_s:.1f} s without a standing leader within "
                                      f"{STALL_QUEUE_GAP_M:g} m in its lane, at t = {self.driver.time_s:.2f} s")
        return None

    def _interaction(self, obs, row: dict) -> frozenset[str]:
        """Fill the row's interaction columns from SUMO's nearby vehicles; return the ids
        of the vehicles directly behind the ego (nearest per lane its footprint overlaps).

        The ego's footprint is the plant's (CG pose of the row, SUMO's length and width);
        the others' are SUMO's (front bumper, angle, length, width).
        """
        driver = self.driver
        v = driver.vehicle
        x, y, yaw = row["x_m"], row["y_m"], row["yaw_rad"]
        c, s = math.cos(yaw), math.sin(yaw)
        centre_ahead_m = driver.cg_to_front_bumper_m - 0.5 * v.length_m  # CG to footprint centre
        ego_x, ego_y = x + centre_ahead_m * c, y + centre_ahead_m * s
        ego_vx, ego_vy = row["vx_mps"] * c - row["vy_mps"] * s, row["vx_mps"] * s + row["vy_mps"] * c
        gap_any, ttc_any = math.inf, math.inf
        behind: dict[int, tuple[float, Follower]] = {}
        if obs.nearby:
            table = np.array([(nb.front_bumper_x_m, nb.front_bumper_y_m, math.cos(nb.yaw_rad), math.sin(nb.yaw_rad),
                               nb.length_m, nb.width_m, nb.speed_mps) for nb in obs.nearby])
            contacts = nearby_contacts(ego_x, ego_y, c, s, v.length_m, v.width_m, ego_vx, ego_vy, table)
            gap_any, ttc_any = float(contacts[:, 0].min()), float(contacts[:, 1].min())
            for nb, (gap, _, ds) in zip(obs.nearby, contacts.tolist()):  # ds: its centre along the ego's heading
                if ds < 0.0 and (nb.lane_offset not in behind or ds > behind[nb.lane_offset][0]):
                    behind[nb.lane_offset] = (ds, Follower(nb.vehicle_id, nb.lane_offset, gap, nb.speed_mps,
                                                           nb.accel_mps2))
        # the footprint's lanes: SUMO's lateral offset is the front bumper's; the centre is
        # half a length behind it, turned by the heading to the lane
        dpsi = driver.heading_to_lane_rad
        lat_centre = (obs.lateral_offset_m if obs.on_road else 0.0) - 0.5 * v.length_m * math.sin(dpsi)
        half_span = 0.5 * v.width_m * abs(math.cos(dpsi)) + 0.5 * v.length_m * abs(math.sin(dpsi))
        lanes = footprint_lanes(lat_centre, half_span, driver.course.lane_width_at(driver.course.base_s(driver.s_m)))
        followers = [f for d, (_, f) in sorted(behind.items()) if d in lanes]
        decels = [-f.accel_mps2 for f in followers if math.isfinite(f.accel_mps2)]
        row["gap_any_m"] = gap_any
        row["ttc_any_s"] = ttc_any
        row["decel_behind_mps2"] = max(decels) if decels else math.nan
        row["emergency_decel_behind_mps2"] = math.nan  # filled by attribute_emergency_brakes
        row["conflicts_started"] = (self._conflicts.step(obs.edge_id, obs.lane_index, lanes, row["vx_mps"],
                                                         followers) if obs.on_road else 0)
        return frozenset(f.vehicle_id for f in followers)

    def attribute_emergency_brakes(self, events) -> int:
        """Put SUMO's emergency-braking warnings ``(time_s, vehicle_id, decel_mps2)`` of
        vehicles that were directly behind the ego (at the warning's step or the one
        before) into the trace column emergency_decel_behind_mps2; returns how many."""
        if not self.rows:
            return 0
        times = np.asarray(self._row_times_s)
        n = 0
        for time_s, vid, decel in events:
            k = int(np.searchsorted(times, time_s - 1e-6))  # the row observed at the warning's time
            if k >= len(self.rows):
                k = len(self.rows) - 1
            if vid not in self._behind_ids[k] and not (k > 0 and vid in self._behind_ids[k - 1]):
                continue
            old = self.rows[k]["emergency_decel_behind_mps2"]
            self.rows[k]["emergency_decel_behind_mps2"] = decel if not math.isfinite(old) else max(old, decel)
            n += 1
        return n

    def following(self, obs) -> tuple[float, float]:
        """(safe speed, m/s; acceleration demand, m/s^2) behind every leader that counts.

        The leaders are `tactics.leaders_to_follow` for the lanes the ego's planned path
        enters within `FOLLOW_LOOKAHEAD_S` (its course's offsets and the lane-centre
        path's own lane blends); each leader's deceleration is its SUMO vType's
        (`SumoBridge.vehicle_decel_mps2`). ``(inf, inf)`` when none. While the driver is
        `EgoDriver.evading`, its own-lane leader does not count.
        """
        if not obs.on_road:
            return math.inf, math.inf
        driver = self.driver
        speed = float(driver.state[plant_mod.IVX])
        base = driver.course.base_s(driver.s_m)
        if self._offset[0] is not driver.course:  # a new lane change: a new course
            self._offset = (driver.course, OffsetSum(lane_blend_offsets(driver.course.lane_path)),
                            OffsetSum(driver.course.offsets))
        lat0 = obs.lateral_offset_m if math.isfinite(obs.lateral_offset_m) else 0.0
        width, half = driver.course.lane_width_at(base), 0.5 * driver.vehicle.width_m
        if self._offset[1].parts or self._offset[2].parts:
            ahead = np.linspace(0.0, max(speed, 1.0) * FOLLOW_LOOKAHEAD_S + driver.vehicle.length_m, 41)
            blend = self._offset[1].value(base + ahead)
            d = blend + self._offset[2].value(base + ahead)
            left, right = lane_entries_m(ahead, lat0 + d - d[0], width, half)
            # the ending lane's blend: a forced merge, with gap acceptance (yield)
            yield_left, yield_right = lane_entries_m(ahead, lat0 + blend - blend[0], width, half)
        else:  # lane keeping (the common case, on the hot path): no offset to evaluate, the
            # look-ahead is its first station (0 m) and the blend is the same (zero) path
            left, right = lane_entries_now_m(lat0, width, half)
            yield_left, yield_right = left, right
        follow = accel = math.inf
        evading = driver.evading(base)
        for nb in leaders_to_follow(obs, speed, left, right, driver.vehicle.length_m,
                                    yield_left_entry_m=yield_left, yield_right_entry_m=yield_right):
            if evading and nb.vehicle_id == obs.leader.vehicle_id:
                continue  # the obstacle the swerve avoids
            try:
                decel = self.sim.vehicle_decel_mps2(nb.vehicle_id)
            except SumoError:  # left the simulation in between: SUMO's passenger default
                decel = DEFAULT_DECEL_MPS2
            v_lead = nb.speed_mps if math.isfinite(nb.speed_mps) else 0.0
            v_safe = safe_following_speed_mps(nb.gap_m, v_lead, leader_decel_mps2=decel)
            follow = min(follow, v_safe)
            accel = min(accel, following_accel_mps2(nb.gap_m, speed, v_lead, driver.dt_s,
                                                    leader_decel_mps2=decel))
        return follow, accel

    def check(self, report) -> Outcome | None:
        """Account for SUMO's step report; an ego collision or arrival ends the session."""
        self.counters["teleports"] += report.teleports
        self.counters["sumo_collisions"] += len(report.collisions)
        if report.new_ego_collision:
            self.counters["ego_collisions"] += 1
        if report.ego_collision:
            c = next(c for c in report.collisions if c.involves_ego)
            other = c.victim_id if c.collider_id == self.ego_id else c.collider_id
            return Outcome("collision", f"ego collided with '{other}' ({c.kind}) at "
                                        f"t = {self.driver.time_s:.2f} s")
        if report.ego_arrived:
            return Outcome("route_end", f"the ego reached the end of its route at "
                                        f"t = {self.driver.time_s:.2f} s")
        return None

    def trace(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows, columns=list(TRACE_COLUMNS))


def taken_over_driver(sim, scenario: Scenario, controller: Any,
                      estimators: dict | None = None) -> EgoDriver | None:
    """The driver for an adopted vehicle once SUMO has it on a normal edge, else None.

    The course starts on the vehicle's current edge and lane; the plant starts at
    SUMO's pose and speed of the vehicle.
    """
    from predcomp.sim.sumo_bridge import InvalidEgoState

    if not sim.ego_present:
        return None
    try:
        obs = sim.ego_observation()
    except InvalidEgoState:
        return None  # not placed yet in SUMO's results: take it over on the next step
    if not obs.on_road or obs.edge_id.startswith(":"):
        return None  # on a junction: wait for the next edge of its route
    route = sim.ego_route()
    pose = (obs.front_bumper_x_m, obs.front_bumper_y_m, obs.yaw_rad, obs.speed_mps)
    return make_driver(scenario, controller, route=route[route.index(obs.edge_id):],
                       start_lane=obs.lane_index, start_pose=pose, estimators=estimators)
