"""The co-simulation loop: SUMO traffic and the external ego plant advance together.

`EgoDriver` owns one ego: its plant state, controller stack and course; one call
of `EgoDriver.step` per SUMO step reads what SUMO says about the ego's leader,
chooses the speed target, runs the controller, advances the plant and returns the
step's trace row. `run_scenario` wires it to a `SumoBridge`: per step it reads the
ego's surroundings, steps the driver, pushes the new pose into SUMO (front bumper,
exact position, plant speed) and steps SUMO, until the duration is over or an
outcome ends the run early (collision, off road, plant divergence, repeated QP
failure, SUMO error). The loop only produces records; `predcomp.experiments.results` writes them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from predcomp.control.controllers import COMPENSATED, Controller, StepContext, make_controller
from predcomp.control.prediction_model import lateral_prediction_error_m, prediction_error
from predcomp.errors import SumoError
from predcomp.learning.features import step_inputs
from predcomp.road.course import Course, build_course, lane_blend_offsets, lanes_left_of
from predcomp.road.drivable import DrivableSpan, drivable_span, footprint_overhang_m
from predcomp.road.reference import OffsetSum
from predcomp.road.road import edge_info, is_junction_gap, lane_centre_path, read_net
from predcomp.scalar import index_at, interp_at
from predcomp.scenario import Scenario
from predcomp.sim.interaction import ConflictTracker, Follower, footprint_lanes, nearby_contacts
from predcomp.sim.metrics import interaction_metrics, tracking_metrics
from predcomp.sim.tactics import (
    DEFAULT_DECEL_MPS2,
    LEFT,
    RIGHT,
    STAY,
    OvertakePolicy,
    decide,
    entry_gaps_ok,
    following_accel_mps2,
    lane_entries_m,
    lane_entries_now_m,
    leaders_to_follow,
    room_ahead_m,
    safe_following_speed_mps,
)
from predcomp.vehicle import plant as plant_mod
from predcomp.vehicle.state import VehicleState
from predcomp.vehicle.vehicles import VehicleParams, bicycle_params

logger = logging.getLogger(__name__)

EGO_ID = "ego"
# Lateral error beyond which the ego has lost the path for good.
LOST_PATH_LAT_ERR_M = 5.0
# How far the ego's footprint may reach beyond the drivable lanes (`predcomp.road.drivable`)
# before the run ends off road, m: none (a corner past the outer lane edge is off road).
OFF_ROAD_OVERHANG_M = 0.0
# An ego slower than this, m/s, ...
STALL_SPEED_MPS = 0.5
# ... for longer than this, s, without a standing leader closer than STALL_QUEUE_GAP_M
# in its lane (a queue it waits in) has stalled (e.g. stuck before a forced lane change).
STALL_TIME_S = 10.0
STALL_QUEUE_GAP_M = 20.0
# SUMO calls an ego pushed past its last lane's end off the road, not arrived: within
# this slack of the course's end (beyond the bumper's reach of one step), m, that is `route_end`.
ROUTE_END_SLACK_M = 2.0
# Which limit sets the speed target (trace column speed_limited_by): the ego's cruise
# speed, the road's curvature speed profile, or traffic (the safe following speed
# below both, or the car-following model asking to brake).
LIMIT_CRUISE, LIMIT_CURVATURE, LIMIT_TRAFFIC = "cruise", "curvature", "traffic"
# A postponed scripted manoeuvre is put back this long (at the ego's speed) beyond the
# MPC's preview, so the controller never sees it appear inside its horizon, s.
SCRIPTED_PREVIEW_MARGIN_S = 1.0
# How far ahead (time at the ego's speed) a lane the planned path enters makes that
# lane's vehicles count for car following, s.
FOLLOW_LOOKAHEAD_S = 4.0

TRACE_COLUMNS = (
    "time_s", "s_m", "maneuver_x_m", "x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps",
    "yaw_rate_radps", "speed_target_mps", "steer_cmd_rad", "steer_mpc_rad", "steer_comp_rad",
    "steer_actual_rad", "ref_x_m", "ref_y_m", "ref_heading_rad", "ref_curvature_1pm",
    "lat_err_m", "heading_err_rad", "pred_err_lat_m", "pred_err_hat_m", "pred_err_x_m",
    "pred_err_y_m", "pred_err_yaw_rad", "pred_err_vy_mps", "pred_err_yaw_rate_radps",
    "slip_ratio_fl", "slip_ratio_fr", "lat_accel_mps2", "qp_status", "qp_fallback",
    "mpc_degraded", "controller_ms", "sumo_pos_err_m", "lead_gap_m", "lead_speed_mps",
    # the reference path's edge and lane (what the ego is meant to drive on) ...
    "ref_edge_id", "ref_lane_index",
    # ... and SUMO's edge and lane of the ego after its moveToXY ("" / -1 off road)
    "sumo_edge_id", "sumo_lane_index",
    "lane_change_dir", "comp_gate", "speed_limited_by", "off_road_overhang_m",
    # the ego's footprint against every nearby vehicle (predcomp.sim.interaction)
    "gap_any_m", "ttc_any_s", "decel_behind_mps2", "emergency_decel_behind_mps2", "conflicts_started",
)
# Columns holding wall-clock measurements: the only ones that differ between two
# runs of the same scenario and seed.
TIMING_COLUMNS = ("controller_ms",)
# Columns that describe the traffic around the ego, not the ego: left out of the ego's
# trace hash (metrics key ego_trace_sha256), so a run whose ego drove exactly as in
# free flow hashes like its free-flow run.
TRAFFIC_VIEW_COLUMNS = ("lead_gap_m", "lead_speed_mps", "gap_any_m", "ttc_any_s", "decel_behind_mps2",
                        "emergency_decel_behind_mps2", "conflicts_started")


@dataclass(frozen=True)
class Outcome:
    """How a run ended: ``status`` is one word, ``reason`` a sentence."""

    status: str
    reason: str


COMPLETED = "completed"
#: Every way a run can end (the batch and the report count these).
OUTCOMES = (COMPLETED, "route_end", "collision", "off_road", "lost_path", "stalled", "plant_diverged",
            "qp_failed", "sumo_error", "no_ego")


@dataclass
class RunResult:
    """What `run_scenario` returns: the trace (one row per step) and the metrics."""

    trace: pd.DataFrame
    metrics: dict
    outcome: Outcome
    sumo_command: list[str] = field(default_factory=list)


def _state_of(x: np.ndarray) -> VehicleState:
    return VehicleState(
        x_m=float(x[plant_mod.IX]), y_m=float(x[plant_mod.IY]), yaw_rad=float(x[plant_mod.IYAW]),
        vx_mps=float(x[plant_mod.IVX]), vy_mps=float(x[plant_mod.IVY]),
        yaw_rate_radps=float(x[plant_mod.IYAWRATE]), steer_rad=float(x[plant_mod.ISTEER]),
    )


class EgoDriver:
    """Plant + controller stack + course of one ego, advanced once per SUMO step.

    Parameters
    ----------
    course
        Reference path and speed limits.
    vehicle
        Plant parameters.
    controller
        Lateral controller stack.
    mu
        Road friction.
    dt_s
        Control period = SUMO step, s.
    cruise_speed_mps
        Speed target in free flow, m/s.
    start_base_s_m
        CG start position along the lane-centre path, m.
    horizon_steps
        Number of predicted stations the controller needs (MPC Np).
    overtake
        Lane-change policy in traffic (None: keep the reference's lanes).
    home_lane
        Lane the ego returns to after overtaking.
    gap_acceptance
        ``"wait"``: the scripted manoeuvre is postponed until the lane it enters has safe
        gaps (`consider_scripted`); ``"forced"``: it starts where scripted.
    trigger_ttc_s
        Start the scripted manoeuvre when the time to collision with the leader drops to
        this, s (evasive), instead of where scripted; None: where scripted.
    """

    def __init__(self, course: Course, vehicle: VehicleParams, controller: Controller, mu: float,
                 dt_s: float, cruise_speed_mps: float, start_base_s_m: float, horizon_steps: int,
                 overtake: OvertakePolicy | None = None, home_lane: int = 0,
                 gap_acceptance: str = "forced", trigger_ttc_s: float | None = None):
        self.course = course
        self.vehicle = vehicle
        self.controller = controller
        self.plant = plant_mod.Plant(vehicle, mu=mu)
        self.dt_s = dt_s
        self.cruise_speed_mps = cruise_speed_mps
        self.horizon_steps = horizon_steps
        x, y, heading, _ = course.path.interpolate(start_base_s_m)
        self.state = self.plant.initial_state(float(x), float(y), float(heading), cruise_speed_mps)
        self.s_m = start_base_s_m
        self.time_s = 0.0
        self.cg_to_front_bumper_m = vehicle.cg_to_front_m + vehicle.front_overhang_m
        self.overtake = overtake
        self.home_lane = home_lane
        # no tactical lane change before the scripted manoeuvre (if any) is over
        self.busy_until_base_s_m = max((o.end_s_m for o in course.offsets), default=-math.inf)
        self._lane_change_dir = 0
        # lanes left of the lane-centre path's lane per path sample (None: not known, no
        # restriction on overtaking)
        self.lanes_left: np.ndarray | None = None
        # drivable lateral span along the lane-centre path (None: not known, no check)
        self.drivable: DrivableSpan | None = None
        # heading of the ego relative to the lane-centre path at the last step, rad
        self.heading_to_lane_rad = 0.0
        # the scripted manoeuvre's timing (`consider_scripted`)
        self.gap_acceptance = gap_acceptance
        self.trigger_ttc_s = trigger_ttc_s
        self._pending = None  # the scripted manoeuvre while taken out of the course
        self._waiting_since_s: float | None = None  # when the scripted manoeuvre was first postponed
        # time the manoeuvre started after its schedule, s (NaN: none, or never started)
        self.maneuver_wait_s = 0.0 if course.scripted is not None else math.nan
        self.maneuver_started = True if course.scripted is not None else None
        if trigger_ttc_s is not None and course.scripted is not None:
            self._pending, self.course = course.scripted, course.without_scripted()
            self.busy_until_base_s_m = math.inf
            self.maneuver_wait_s, self.maneuver_started = math.nan, False
        self._prev_row: dict | None = None  # last trace row (features of the next step)
        # wall time per part of `step`, s (the loop's cost split)
        self.cost_s = {"reference": 0.0, "controller": 0.0, "plant": 0.0, "bookkeeping": 0.0}

    def consider_scripted(self, obs) -> None:
        """Time the scripted manoeuvre in traffic from SUMO's view ``obs``.

        With ``gap_acceptance = "wait"``, from when the manoeuvre's start comes within
        the MPC's preview (plus `SCRIPTED_PREVIEW_MARGIN_S`) until it starts, every step
        checks the gaps of each lane its footprint will enter (`tactics.entry_gaps_ok`
        at the predicted entry); if they fail it is taken out of the course, and put
        back that far ahead on the first step on which they are safe and it still fits
        the road (and checked again until it starts). With ``trigger_ttc_s`` it starts
        right ahead of the ego once the time to collision with the leader drops to it
        (and, waiting, the gaps allow). A forced manoeuvre is never moved.
        """
        base_s = self.course.base_s(self.s_m)
        speed = max(float(self.state[plant_mod.IVX]), 0.1)
        preview_m = speed * (self.horizon_steps * self.dt_s + SCRIPTED_PREVIEW_MARGIN_S)
        if self._pending is None:
            m = self.course.scripted
            if (m is None or self.gap_acceptance == "forced" or base_s < m.start_s_m - preview_m
                    or base_s >= m.start_s_m or self._entry_ok(obs, self._entries(m, m.start_s_m), base_s, speed)):
                return  # nothing to time, not yet, already started, or safe
            self._pending, self.course = m, self.course.without_scripted()
            self.busy_until_base_s_m = math.inf
            if self._waiting_since_s is None:  # the wait counts from the first postponement
                self._waiting_since_s = self.time_s
            self.maneuver_started = False
            logger.info("t=%.2f s: %s postponed: the gaps of a lane it enters are not safe",
                        self.time_s, type(m).__name__)
            return
        m = self._pending
        if self.trigger_ttc_s is not None:
            lead = obs.leader
            closing = speed - lead.speed_mps if lead.present else 0.0
            if not (closing > 0.0 and lead.gap_m / closing <= self.trigger_ttc_s):
                return
            start = base_s + speed * self.dt_s
            self._waiting_since_s = self.time_s
        else:
            start = base_s + preview_m
        entries = self._entries(m, start)
        if not self._fits(m, start, entries):
            return
        if self.gap_acceptance == "wait" and not self._entry_ok(obs, entries, base_s, speed):
            return
        self.course, self._pending = self.course.with_scripted(m, start), None
        self.busy_until_base_s_m = self.course.scripted.end_s_m
        waited_from = self.time_s if self._waiting_since_s is None else self._waiting_since_s
        self.maneuver_wait_s, self.maneuver_started = self.time_s - waited_from, True
        logger.info("t=%.2f s: %s starts at s = %.0f m", self.time_s, type(m).__name__, start)

    def evading(self, base_s_m: float) -> bool:
        """True while a TTC-triggered (evasive) swerve is armed and fits the road here, or
        is under way: the ego steers around its leader instead of braking behind it."""
        if self.trigger_ttc_s is None:
            return False
        if self._pending is not None:
            return self._fits(self._pending, base_s_m, self._entries(self._pending, base_s_m))
        m = self.course.scripted
        return m is not None and base_s_m < m.end_s_m

    def _entries(self, m, start_base_s_m: float) -> list[tuple[float, int]]:
        """Where the footprint of the manoeuvre ``m`` moved to ``start_base_s_m`` first
        reaches each neighbouring lane: (base arc length, m; side, +1 left / -1 right)."""
        moved = dataclasses.replace(m, start_s_m=start_base_s_m)
        s = np.arange(start_base_s_m, moved.end_s_m + 1.0, 1.0)
        d = np.asarray(moved.value(s), dtype=float)
        reach = 0.5 * (self.course.lane_width_at(start_base_s_m) - self.vehicle.width_m)
        out = []
        for side, crossed in ((LEFT, d > reach), (RIGHT, d < -reach)):
            if np.any(crossed):
                out.append((float(s[int(np.argmax(crossed))]), side))
        return out

    def _entry_ok(self, obs, entries: list[tuple[float, int]], base_s_m: float, speed_mps: float) -> bool:
        """Whether every lane of ``entries`` (`_entries`) passes the gap rule at its entry."""
        for entry_s, side in entries:
            leader, follower = ((obs.left_leader, obs.left_follower) if side == LEFT
                                else (obs.right_leader, obs.right_follower))
            if not entry_gaps_ok(leader, follower, speed_mps, (entry_s - base_s_m) / speed_mps):
                return False
        return True

    def _fits(self, m, start_base_s_m: float, entries: list[tuple[float, int]]) -> bool:
        """Whether the manoeuvre moved to ``start_base_s_m`` ends on the route with each
        lane it enters there (``entries``, `_entries`) all along (left: `lanes_left`; right:
        the lane-centre path's lane index)."""
        end = dataclasses.replace(m, start_s_m=start_base_s_m).end_s_m
        lp = self.course.lane_path
        if end > lp.s_m[-1]:
            return False
        span = (lp.s_m >= start_base_s_m) & (lp.s_m <= end)
        for _, side in entries:
            if side == LEFT and self.lanes_left is not None and not np.all(self.lanes_left[span] >= 1):
                return False
            if side == RIGHT and not np.all(lp.lane_index[span] >= 1):
                return False
        return True

    def consider_lane_change(self, obs) -> int:
        """Apply the overtaking policy to SUMO's view ``obs``; start a lane change if wanted.

        Returns the direction started (`tactics.LEFT` / `RIGHT`) or `tactics.STAY`.
        """
        base_s = self.course.base_s(self.s_m)
        if self.overtake is None or base_s < self.busy_until_base_s_m:
            return STAY
        speed = float(self.state[plant_mod.IVX])
        left_room = must_return = None
        if self.lanes_left is not None:  # the route's lanes: overtake only where they go on
            lp = self.course.lane_path
            # lanes the ego's path is left of the lane-centre path (manoeuvre + lane changes)
            shift = sum(float(o.value(base_s)) for o in self.course.offsets)
            lanes = round(shift / self.course.lane_width_at(base_s))
            left_room = room_ahead_m(lp.s_m, self.lanes_left, base_s, lanes + 1)
            own_room = room_ahead_m(lp.s_m, self.lanes_left, base_s, lanes)
            must_return = lanes > 0 and own_room < 2.0 * self.overtake.lane_change_length_m(speed)
        direction = decide(obs, speed, self.cruise_speed_mps, self.home_lane, self.overtake,
                           left_room_m=math.inf if left_room is None else left_room,
                           must_return=bool(must_return))
        if direction != STAY:
            length = self.overtake.lane_change_length_m(speed)
            offset = direction * self.course.lane_width_at(base_s)
            self.course = self.course.with_lane_change(base_s, length, offset)
            self.busy_until_base_s_m = base_s + length + 2.0 * speed  # settle for 2 s
            self._lane_change_dir = direction
            logger.info("t=%.2f s: lane change %s over %.0f m", self.time_s,
                        "left" if direction == LEFT else "right", length)
        return direction

    def front_bumper_pose(self) -> tuple[float, float, float, float]:
        """(x_m, y_m, yaw_rad, speed_mps) of the front-bumper centre, SUMO's position."""
        st = _state_of(self.state)
        d = self.cg_to_front_bumper_m
        return (st.x_m + d * math.cos(st.yaw_rad), st.y_m + d * math.sin(st.yaw_rad),
                st.yaw_rad, math.hypot(st.vx_mps, st.vy_mps))

    def speed_target(self, follow_speed_mps: float) -> float:
        """Cruise speed capped by the road's curvature limit and the safe following speed."""
        return self.speed_target_and_limit(follow_speed_mps)[0]

    def speed_target_and_limit(self, follow_speed_mps: float, follow_accel_mps2: float = math.inf
                               ) -> tuple[float, str]:
        """The speed target (m/s) and which limit sets it (`LIMIT_CRUISE`, `LIMIT_CURVATURE`,
        `LIMIT_TRAFFIC`).

        Traffic sets it when the safe following speed is below the cruise and curvature
        limits, or when the car-following acceleration demand (an upper bound on the
        plant's speed controller) asks to brake; else the lower of cruise and curvature
        (cruise on a tie).
        """
        limit = self.course.speed_limit_at(self.course.base_s(self.s_m))
        own = min(self.cruise_speed_mps, limit)
        if follow_speed_mps < own or follow_accel_mps2 < 0.0:
            return min(own, follow_speed_mps), LIMIT_TRAFFIC
        return own, (LIMIT_CURVATURE if limit < self.cruise_speed_mps else LIMIT_CRUISE)

    def step(self, follow_speed_mps: float = math.inf,
             follow_accel_mps2: float = math.inf) -> tuple[dict, Outcome | None]:
        """Advance the ego by one control period.

        Parameters
        ----------
        follow_speed_mps
            Safe following speed behind the leader (SUMO's car-following model), m/s;
            inf without a leader.
        follow_accel_mps2
            Car-following acceleration demand (`tactics.following_accel_mps2`), an upper
            bound on the plant's speed controller, m/s^2; inf without a leader.

        Returns
        -------
        row, outcome
            The trace row of this step (state before the step, commands over it, the
            one-step predictive error realised at its end) and an `Outcome` when the
            step ends the run (plant divergence, QP failure, path lost), else None.
        """
        t0 = time.perf_counter()
        state = _state_of(self.state)
        ref, self.s_m = self.course.horizon(state, self.s_m, self.horizon_steps, self.dt_s)
        v_target, limited_by = self.speed_target_and_limit(follow_speed_mps, follow_accel_mps2)
        t1 = time.perf_counter()
        if getattr(self.controller, "wants_context", False):
            self.controller.observe(self._context(state, ref, v_target, follow_accel_mps2))
        ctrl = self.controller.step(state, ref)
        t2 = time.perf_counter()
        result = self.plant.step(self.state, ctrl.steer_cmd_rad, v_target, self.dt_s, follow_accel_mps2)
        t3 = time.perf_counter()
        out = result.outputs
        nxt = _state_of(result.state)
        nan = math.nan
        if ctrl.predicted_next is not None and result.ok:
            err = prediction_error(nxt, ctrl.predicted_next)
            err_lat = lateral_prediction_error_m(nxt, ctrl.predicted_next, float(ref.heading_rad[1]))
        else:
            err, err_lat = np.full(5, nan), nan
        x_station = (self.course.base_s(self.s_m) - self.course.maneuver_start_base_s_m
                     if self.course.maneuver_start_base_s_m is not None else nan)
        k = min(index_at(self.course.path.s_m, self.s_m), len(self.course.path.s_m) - 1)
        row = {
            "time_s": self.time_s, "s_m": self.s_m, "maneuver_x_m": x_station,
            "x_m": state.x_m, "y_m": state.y_m, "yaw_rad": state.yaw_rad,
            "vx_mps": state.vx_mps, "vy_mps": state.vy_mps, "yaw_rate_radps": state.yaw_rate_radps,
            "speed_target_mps": v_target, "steer_cmd_rad": ctrl.steer_cmd_rad,
            "steer_mpc_rad": ctrl.steer_mpc_rad, "steer_comp_rad": ctrl.steer_comp_rad,
            "steer_actual_rad": state.steer_rad, "ref_x_m": float(ref.x_m[0]),
            "ref_y_m": float(ref.y_m[0]), "ref_heading_rad": float(ref.heading_rad[0]),
            "ref_curvature_1pm": float(ref.curvature_1pm[0]),
            "lat_err_m": ref.lateral_error_m, "heading_err_rad": ref.heading_error_rad,
            "pred_err_lat_m": err_lat, "pred_err_hat_m": ctrl.pred_err_hat_m,
            "pred_err_x_m": float(err[0]), "pred_err_y_m": float(err[1]),
            "pred_err_yaw_rad": float(err[2]), "pred_err_vy_mps": float(err[3]),
            "pred_err_yaw_rate_radps": float(err[4]),
            "slip_ratio_fl": out["slip_ratio_fl"], "slip_ratio_fr": out["slip_ratio_fr"],
            "lat_accel_mps2": out["lat_accel_mps2"], "qp_status": ctrl.qp_status,
            "qp_fallback": ctrl.fallback, "mpc_degraded": ctrl.degraded, "controller_ms": 1e3 * ctrl.controller_s,
            "ref_edge_id": str(self.course.path.edge_id[k]),
            "ref_lane_index": int(self.course.path.lane_index[k]),
            "lane_change_dir": self._lane_change_dir, "comp_gate": ctrl.comp_gate,
            "speed_limited_by": limited_by, "off_road_overhang_m": self._overhang_m(state, ref),
        }
        self._lane_change_dir = 0
        self._prev_row = row
        self.cost_s["reference"] += t1 - t0
        self.cost_s["controller"] += t2 - t1
        self.cost_s["plant"] += t3 - t2
        self.cost_s["bookkeeping"] += time.perf_counter() - t3
        self.state = result.state
        self.time_s += self.dt_s
        if not result.ok:
            return row, Outcome("plant_diverged", f"plant: {result.reason} at t = {self.time_s:.2f} s")
        if ctrl.failed:
            return row, Outcome("qp_failed", f"MPC: QP failed {ctrl.reason} repeatedly "
                                             f"(at t = {self.time_s:.2f} s)")
        if row["off_road_overhang_m"] > OFF_ROAD_OVERHANG_M:
            return row, Outcome("off_road", f"the ego's footprint reaches {row['off_road_overhang_m']:.2f} m "
                                            f"beyond the drivable lanes' edge (net lane shapes and widths) "
                                            f"at t = {self.time_s:.2f} s")
        if abs(ref.lateral_error_m) > LOST_PATH_LAT_ERR_M:
            return row, Outcome("lost_path", f"lateral error {ref.lateral_error_m:.1f} m exceeds "
                                             f"{LOST_PATH_LAT_ERR_M:g} m at t = {self.time_s:.2f} s")
        return row, None

    def _overhang_m(self, state: VehicleState, ref) -> float:
        """How far the footprint reaches beyond the drivable lanes, m (NaN: span unknown)."""
        course = self.course
        base = course.base_s(self.s_m)
        lane_heading = interp_at(base, course.lane_path.s_m, course.lane_path.heading_rad)
        self.heading_to_lane_rad = (state.yaw_rad - lane_heading + math.pi) % (2.0 * math.pi) - math.pi
        if self.drivable is None:
            return math.nan
        # the CG's offset from the lane-centre path: the tracked path's own offset there
        # plus the CG's lateral error from the tracked path
        offset = interp_at(self.s_m, course.path.s_m, course.path.offset_m) + ref.lateral_error_m
        v = self.vehicle
        return footprint_overhang_m(self.drivable, base, offset, self.heading_to_lane_rad, self.cg_to_front_bumper_m,
                                    v.length_m - self.cg_to_front_bumper_m, v.width_m)

    def _context(self, state: VehicleState, ref, v_target: float,
                 follow_accel_mps2: float = math.inf) -> StepContext:
        """Features known at this step (`predcomp.learning.features.step_inputs`) and the
        plant's true next state per command (pure: the plant is not advanced)."""
        current = {
            "x_m": state.x_m, "y_m": state.y_m, "yaw_rad": state.yaw_rad, "vx_mps": state.vx_mps,
            "vy_mps": state.vy_mps, "yaw_rate_radps": state.yaw_rate_radps,
            "steer_actual_rad": state.steer_rad, "ref_curvature_1pm": float(ref.curvature_1pm[0]),
            "lat_err_m": ref.lateral_error_m, "heading_err_rad": ref.heading_error_rad,
        }
        x0, plant, dt = self.state, self.plant, self.dt_s

        def true_next(steer_cmd_rad: float) -> VehicleState | None:
            r = plant.step(x0, steer_cmd_rad, v_target, dt, follow_accel_mps2)
            return _state_of(r.state) if r.ok else None

        return StepContext(step_inputs(current, self._prev_row), true_next)


def course_for(scenario: Scenario, vehicle: VehicleParams, route: tuple[str, ...] | None = None,
               start_lane: int | None = None, cg_xy_m: tuple[float, float] | None = None
               ) -> tuple[Course, float]:
    """The scenario's course and the ego's CG start position along the lane centre, m.

    By default from the scenario's route, start lane and start position; a taken-over
    vehicle passes SUMO's ``route`` (from its current edge), lane and CG position.
    """
    net = read_net(scenario.net_file)
    ego = scenario.ego
    lane_path = lane_centre_path(net, list(route or ego.route),
                                 ego.start_lane if start_lane is None else start_lane)
    if cg_xy_m is None:
        start_base_s = ego.start_pos_m - (vehicle.cg_to_front_m + vehicle.front_overhang_m)
    else:
        start_base_s, _ = lane_path.project(*cg_xy_m)
    ref = scenario.reference
    width = float(lane_path.lane_width_m[0])
    course = build_course(
        lane_path, ref.maneuver, start_base_s + ref.start_s_m, length_m=ref.length_m,
        offset_m=width if ref.direction == "left" else -width,
        amplitude_scale=ref.amplitude_scale, mu=scenario.mu,
    )
    return course, start_base_s


def make_driver(scenario: Scenario, controller_name: str, *, route: tuple[str, ...] | None = None,
                start_lane: int | None = None,
                start_pose: tuple[float, float, float, float] | None = None,
                estimators: dict | None = None) -> EgoDriver:
    """The scenario's ego: plant (the resolved vehicle), controller stack and course.

    ``start_pose`` (front bumper x, y, yaw, speed, as SUMO reports them) with ``route``
    and ``start_lane`` places the ego where SUMO has a taken-over vehicle.
    """
    vehicle = scenario.ego.vehicle_params
    cg_xy = None
    if start_pose is not None:
        d = vehicle.cg_to_front_m + vehicle.front_overhang_m
        cg_xy = (start_pose[0] - d * math.cos(start_pose[2]), start_pose[1] - d * math.sin(start_pose[2]))
    course, start_base_s = course_for(scenario, vehicle, route, start_lane, cg_xy)
    if estimators is None and controller_name in COMPENSATED and scenario.estimator.model_file:
        from predcomp.learning.estimators import load_model

        model = load_model(scenario.estimator.model_file, scenario.estimator.features)
        estimators = {model.kind: model}
    controller = make_controller(controller_name, bicycle_params(vehicle), scenario.mismatch,
                                 scenario.mpc, estimators=estimators,
                                 compensator=scenario.compensator)
    driver = EgoDriver(course, vehicle, controller, scenario.mu, scenario.control_period_s,
                       scenario.ego.speed_mps, start_base_s, scenario.mpc.horizon_steps,
                       overtake=OvertakePolicy() if scenario.ego.overtake else None,
                       home_lane=scenario.ego.start_lane if start_lane is None else start_lane,
                       gap_acceptance=scenario.reference.gap_acceptance,
                       trigger_ttc_s=scenario.reference.trigger_ttc_s)
    if start_pose is not None and cg_xy is not None:
        driver.state = driver.plant.initial_state(cg_xy[0], cg_xy[1], start_pose[2], start_pose[3])
    net = read_net(scenario.net_file)
    driver.lanes_left = lanes_left_of(course.lane_path, edge_info(net))
    driver.drivable = drivable_span(course.lane_path, net)
    return driver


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
        self.counters = {"ego_collisions": 0, "teleports": 0, "sumo_collisions": 0}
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
                return Outcome("off_road", f"SUMO has the ego off the road at t = {driver.time_s:.2f} s")
        stalled = self._stall(obs, row["vx_mps"])
        if stalled is not None:
            return stalled
        t0 = time.perf_counter()
        sim.push_ego(*driver.front_bumper_pose())
        self.push_s += time.perf_counter() - t0
        return None

    def _at_route_end(self, speed_mps: float) -> bool:
        """True when the front bumper is at (or within one step of) the end of the course:
        SUMO reports a vehicle pushed past its last lane's end as off the road, not arrived."""
        driver = self.driver
        remaining_m = float(driver.course.path.s_m[-1]) - driver.s_m
        return remaining_m < driver.cg_to_front_bumper_m + max(speed_mps, 0.0) * driver.dt_s + ROUTE_END_SLACK_M

    def _in_junction_gap(self) -> bool:
        """True while the front bumper (SUMO's position) is on a junction the net has no
        internal lanes for: SUMO has no lane to map the ego to there (the driver's own
        drivable-span check still applies)."""
        driver = self.driver
        bumper_s_m = driver.course.base_s(driver.s_m) + driver.cg_to_front_bumper_m
        lane_path = driver.course.lane_path
        i = min(index_at(lane_path.s_m, bumper_s_m), len(lane_path.s_m) - 1)
        return is_junction_gap(str(lane_path.edge_id[i]))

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


def taken_over_driver(sim, scenario: Scenario, controller: str,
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


def _wait_for_take_over(sim, scenario: Scenario, controller: str,
                        estimators: dict | None = None) -> EgoDriver:
    """Adopt the scenario's vehicle and step SUMO until it can be driven (<= duration_s)."""
    vehicle = scenario.ego.vehicle_params
    sim.adopt_ego(scenario.ego.take_over, length_m=vehicle.length_m, width_m=vehicle.width_m)
    for _ in range(scenario.steps):
        driver = taken_over_driver(sim, scenario, controller, estimators)
        if driver is not None:
            return driver
        sim.step()
    raise _NoEgo(f"vehicle '{scenario.ego.take_over}' did not appear on the road within "
                 f"{scenario.duration_s:g} s")


def run_scenario(scenario: Scenario, controller: str = "mpc", *, seed: int | None = None,
                 gui: bool = False, backend: str | None = None,
                 estimators: dict | None = None, stall_time_s: float = STALL_TIME_S) -> RunResult:
    """Run one scenario with one controller stack in SUMO.

    Parameters
    ----------
    scenario
        A validated scenario (a new ego on its route, or plugin mode: a vehicle of a
        foreign ``.sumocfg`` taken over when it departs; the duration counts from then).
    controller
        Controller stack name (`predcomp.control.controllers.CONTROLLERS`).
    seed
        SUMO seed; the scenario's when None.
    gui
        Watch the run in sumo-gui (TraCI backend).
    backend
        ``"libsumo"`` or ``"traci"``; libsumo unless ``gui``.
    estimators
        Fitted estimators by kind (`predcomp.learning.estimators.EstimatorModel`) for the
        compensated stacks; else the scenario's ``[estimator] model_file``.
    stall_time_s
        How long the ego may stand still outside a queue before the run ends
        ``stalled``, s (`STALL_TIME_S`).

    Returns
    -------
    RunResult
        Trace and metrics; expected failures (collision, off road, divergence,
        repeated QP failure, SUMO errors) end the run early with their outcome.
    """
    from predcomp.sim.sumo_bridge import SumoBridge, SumoOptions
    from predcomp.sim.traffic import plan_traffic

    seed = scenario.seed if seed is None else seed
    driver = None if scenario.ego.take_over else make_driver(scenario, controller,
                                                             estimators=estimators)
    options = SumoOptions(step_length_s=scenario.control_period_s, seed=seed,
                          lateral_resolution_m=scenario.sumo.lateral_resolution_m, gui=gui)
    outcome = Outcome(COMPLETED, f"ran the full {scenario.duration_s:g} s")
    command: list[str] = []
    session: EgoSession | None = None
    sumo_s = observe_s = 0.0
    loop_s = math.nan  # wall time of the stepping loop alone (no start-up), s
    wall0 = time.perf_counter()
    sim = None
    workdir = tempfile.TemporaryDirectory(prefix="predcomp-run-")
    try:
        plan = plan_traffic(scenario, Path(workdir.name), seed)
        sim = SumoBridge.start(scenario.net_file, options, route_files=plan.route_files,
                               additional_files=plan.additional_files, sumocfg=scenario.sumocfg,
                               backend=backend)
        command = sim.command_line()
        if driver is None:
            driver = _wait_for_take_over(sim, scenario, controller, estimators)
        else:
            ego = scenario.ego
            sim.add_ego(EGO_ID, list(ego.route), ego.start_lane, ego.start_pos_m, ego.speed_mps,
                        driver.vehicle.length_m, driver.vehicle.width_m)
        sim.push_ego(*driver.front_bumper_pose())
        sim.step()
        plan.on_start(sim)
        session = EgoSession(sim, driver, scenario.ego.take_over or EGO_ID, stall_time_s=stall_time_s)
        loop0 = time.perf_counter()
        for _ in range(scenario.steps):
            t0 = time.perf_counter()
            obs = sim.ego_observation()
            observe_s += time.perf_counter() - t0
            plan.on_step(sim, obs)
            ended = session.drive(obs)
            if ended is None:
                t0 = time.perf_counter()
                report = sim.step()
                sumo_s += time.perf_counter() - t0
                ended = session.check(report)
            if ended is not None:
                outcome = ended
                break
        loop_s = time.perf_counter() - loop0
    except SumoError as exc:
        outcome = Outcome("sumo_error", str(exc))
    except _NoEgo as exc:
        outcome = Outcome("no_ego", str(exc))
    finally:
        if sim is not None:
            sim.close()
            if session is not None:
                # after close: SUMO flushes its message log (the warnings) when it ends
                session.attribute_emergency_brakes(sim.emergency_brakes())
        workdir.cleanup()
    wall_s = time.perf_counter() - wall0
    trace = session.trace() if session is not None else pd.DataFrame(columns=list(TRACE_COLUMNS))
    counters = session.counters if session is not None else {
        "ego_collisions": 0, "teleports": 0, "sumo_collisions": 0}
    steps = max(len(trace), 1)
    metrics = {
        "status": outcome.status, "reason": outcome.reason, "scenario": scenario.name,
        "road_type": scenario.road_type, "controller": controller, "seed": seed,
        **tracking_metrics(trace, scenario.control_period_s, scenario.reference.station_x_m),
        **interaction_metrics(trace),
        "ego_trace_sha256": ego_trace_sha256(trace),
        # the scripted manoeuvre in traffic: started how long after its schedule, s (NaN:
        # none or never), and whether it started at all (None: the scenario has none)
        "maneuver_wait_s": session.driver.maneuver_wait_s if session is not None else math.nan,
        "maneuver_started": session.driver.maneuver_started if session is not None else None,
        "wall_s": wall_s,
        "realtime_factor": (len(trace) * scenario.control_period_s / wall_s) if wall_s > 0 else math.nan,
        "loop_realtime_factor": len(trace) * scenario.control_period_s / loop_s if loop_s > 0 else math.nan,
        **counters,
        # steps on which the compensation was faded (features outside the training envelope)
        "comp_gated_steps": int((trace["comp_gate"].to_numpy(dtype=float) < 1.0).sum()),
        "sumo_step_ms": 1e3 * sumo_s / steps,
        # reading SUMO's view of the ego and pushing its pose back (SUMO's moveToXY mapping)
        "observe_step_ms": 1e3 * observe_s / steps,
        "push_step_ms": 1e3 * (session.push_s if session is not None else 0.0) / steps,
        "ego_step_ms": 1e3 * (session.ego_s if session is not None else 0.0) / steps,
        **{f"{part}_step_ms": 1e3 * cost / steps
           for part, cost in (driver.cost_s.items() if driver is not None else ())},
    }
    return RunResult(trace=trace, metrics=metrics, outcome=outcome, sumo_command=command)


def ego_trace_sha256(trace: pd.DataFrame) -> str:
    """sha256 of the trace's ego columns (all but `TIMING_COLUMNS` and
    `TRAFFIC_VIEW_COLUMNS`) as trace.csv writes them: equal for two runs whose ego
    drove, steered and was placed identically."""
    cols = [c for c in trace.columns if c not in TIMING_COLUMNS and c not in TRAFFIC_VIEW_COLUMNS]
    text = trace[cols].to_csv(index=False, float_format="%.9g")
    return hashlib.sha256(text.encode()).hexdigest()


class _NoEgo(Exception):
    """The vehicle to take over never appeared (a run outcome, not an error)."""
