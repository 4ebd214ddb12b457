"""One ego's controller stack, plant and course, advanced one control period at a time (no SUMO).

`EgoDriver` owns one ego: its plant state, controller stack and course. One call of
`EgoDriver.step` per SUMO step takes the leader's safe following speed and acceleration
demand, chooses the speed target, runs the controller, advances the plant and returns the
step's trace row (and a `predcomp.sim.records.Outcome` when the ego diverged, the QP
failed repeatedly, it left the drivable lanes or lost the path). Its tactics
(`EgoDriver.consider_scripted`, `EgoDriver.consider_lane_change`) read SUMO's view as
an observation passed in; the driver never calls SUMO, so it also runs without it (the
closed-loop tests, `predcomp.experiments.loop_gain`). `make_driver` builds the scenario's
ego, `course_for` its course.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any

import numpy as np

from predcomp.control.controller_spec import build_stack, is_import_spec
from predcomp.control.controllers import COMPENSATED, DYNAMICS_STACKS, Controller, StepContext, make_controller
from predcomp.control.external import ControllerSetup, ExternalStack, as_estimators
from predcomp.control.mpc import MpcConfig
from predcomp.control.prediction_model import lateral_prediction_error_m, prediction_error
from predcomp.control.settings import resolve as resolve_settings
from predcomp.learning.features import step_inputs
from predcomp.road.course import Course, build_course, lanes_left_of
from predcomp.road.drivable import DrivableSpan, drivable_span, footprint_overhang_m
from predcomp.road.road import edge_info, lane_centre_path, read_net
from predcomp.scalar import index_at, interp_at
from predcomp.scenario import Scenario
from predcomp.sim.records import Outcome
from predcomp.sim.tactics import (
    LEFT,
    RIGHT,
    STAY,
    OvertakePolicy,
    decide,
    entry_gaps_ok,
    room_ahead_m,
)
from predcomp.vehicle import plant as plant_mod
from predcomp.vehicle.state import VehicleState
from predcomp.vehicle.vehicles import VehicleParams, bicycle_params

logger = logging.getLogger(__name__)

# Lateral error beyond which the ego has lost the path for good.
LOST_PATH_LAT_ERR_M = 5.0
# How far the ego's footprint may reach beyond the drivable area (`predcomp.road.drivable`)
# before the run ends off road, m: none (a corner past the outer lane edge is off road).
OFF_ROAD_OVERHANG_M = 0.0
# Which limit sets the speed target (trace column speed_limited_by): the ego's cruise
# speed, the road's curvature speed profile, or traffic (the safe following speed
# below both, or the car-following model asking to brake).
LIMIT_CRUISE, LIMIT_CURVATURE, LIMIT_TRAFFIC = "cruise", "curvature", "traffic"
# A postponed scripted manoeuvre is put back this long (at the ego's speed) beyond the
# MPC's preview, so the controller never sees it appear inside its horizon, s.
SCRIPTED_PREVIEW_MARGIN_S = 1.0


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

    def maneuver_outcome(self) -> tuple[bool | None, float]:
        """Whether the scripted manoeuvre started (None: the scenario has none) and how long
        after its schedule, s (NaN when it never started: postponed to the end, or the run
        ended before the ego reached it)."""
        if self.maneuver_started is None:
            return None, math.nan
        m = self.course.scripted
        started = bool(self.maneuver_started and self._pending is None and m is not None
                       and self.course.base_s(self.s_m) >= m.start_s_m)
        return started, (self.maneuver_wait_s if started else math.nan)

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

    @property
    def predicted_path_xy_m(self) -> np.ndarray | None:
        """The last predicted CG path (n, 2) a user's controller returned (`SteeringCommand`), m."""
        return getattr(self.controller, "predicted_path_xy_m", None)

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
        if isinstance(self.controller, ExternalStack):  # a user's controller gets the run's time
            self.controller.time_s = self.time_s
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
                                            f"beyond the drivable area (the net's drivable lanes, junctions "
                                            f"and connectors) at t = {self.time_s:.2f} s, {where(row)}")
        if abs(ref.lateral_error_m) > LOST_PATH_LAT_ERR_M:
            return row, Outcome("lost_path", f"lateral error {ref.lateral_error_m:.1f} m exceeds "
                                             f"{LOST_PATH_LAT_ERR_M:g} m at t = {self.time_s:.2f} s")
        return row, None

    def _overhang_m(self, state: VehicleState, ref) -> float:
        """How far the footprint reaches beyond the drivable area, m (NaN: span unknown)."""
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


def where(row: dict) -> str:
    """Where a trace row has the ego, for an outcome's reason: its station along the path,
    the reference's edge and lane, its position and lateral error."""
    return (f"{row['s_m']:.1f} m along its path on edge {row['ref_edge_id']!r} lane {row['ref_lane_index']} "
            f"at ({row['x_m']:.1f}, {row['y_m']:.1f}), lateral error {row['lat_err_m']:.2f} m")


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


def make_controller_stack(scenario: Scenario, controller: Any,
                          estimators: dict | None = None) -> tuple[Controller, MpcConfig, dict]:
    """The controller stack a run of ``scenario`` drives with, the MPC configuration it runs
    and the settings record (`predcomp.control.settings.resolve`).

    ``controller`` is a built-in stack name (`predcomp.control.controllers.CONTROLLERS`), a
    ``module:factory(...)`` text (`predcomp.control.controller_spec`), a factory called with
    the scenario's `ControllerSetup`, or an object with ``step(state, ref, time_s)``
    (`predcomp.control.external.SteeringController`). ``estimators`` may hold predcomp
    models or objects of the `predcomp.control.external.Estimator` protocol. The settings
    file applies to the built-in stacks; a user's controller gets the scenario's own values.
    """
    vehicle = scenario.ego.vehicle_params
    if not isinstance(controller, str) or is_import_spec(controller):
        from predcomp.vehicle.bicycle import apply_mismatch

        _, _, record = resolve_settings(None, "", scenario.mpc, scenario.compensator)
        plant_model = bicycle_params(vehicle)
        setup = ControllerSetup(plant_model=plant_model, mpc_model=apply_mismatch(plant_model, scenario.mismatch),
                                mpc=scenario.mpc, scenario_name=scenario.name)
        return build_stack(controller, setup), scenario.mpc, record
    if (estimators is None and (controller in COMPENSATED or controller in DYNAMICS_STACKS)
            and scenario.estimator.model_file):
        from predcomp.learning.estimators import load_model

        model = load_model(scenario.estimator.model_file, scenario.estimator.features)
        estimators = {model.kind: model}  # a dynamics residual's kind: DYNAMICS_KIND
    mpc_config, compensator, record = resolve_settings(
        scenario.settings, controller, scenario.mpc, scenario.compensator, scenario.explicit)
    stack = make_controller(controller, bicycle_params(vehicle), scenario.mismatch, mpc_config,
                            estimators=as_estimators(estimators), compensator=compensator,
                            vehicle=vehicle, mu=scenario.mu)
    return stack, mpc_config, record


def make_driver(scenario: Scenario, controller_name: Any, *, route: tuple[str, ...] | None = None,
                start_lane: int | None = None,
                start_pose: tuple[float, float, float, float] | None = None,
                estimators: dict | None = None) -> EgoDriver:
    """The scenario's ego: plant (the resolved vehicle), controller stack and course.

    ``controller_name`` is anything `make_controller_stack` takes. ``start_pose`` (front
    bumper x, y, yaw, speed, as SUMO reports them) with ``route`` and ``start_lane`` places
    the ego where SUMO has a taken-over vehicle.
    """
    vehicle = scenario.ego.vehicle_params
    cg_xy = None
    if start_pose is not None:
        d = vehicle.cg_to_front_m + vehicle.front_overhang_m
        cg_xy = (start_pose[0] - d * math.cos(start_pose[2]), start_pose[1] - d * math.sin(start_pose[2]))
    course, start_base_s = course_for(scenario, vehicle, route, start_lane, cg_xy)
    controller, mpc_config, settings_record = make_controller_stack(scenario, controller_name, estimators)
    driver = EgoDriver(course, vehicle, controller, scenario.mu, scenario.control_period_s,
                       scenario.ego.speed_mps, start_base_s, mpc_config.horizon_steps,
                       overtake=OvertakePolicy() if scenario.ego.overtake else None,
                       home_lane=scenario.ego.start_lane if start_lane is None else start_lane,
                       gap_acceptance=scenario.reference.gap_acceptance,
                       trigger_ttc_s=scenario.reference.trigger_ttc_s)
    driver.settings_record = settings_record
    if start_pose is not None and cg_xy is not None:
        driver.state = driver.plant.initial_state(cg_xy[0], cg_xy[1], start_pose[2], start_pose[3])
    net = read_net(scenario.net_file)
    driver.lanes_left = lanes_left_of(course.lane_path, edge_info(net))
    driver.drivable = drivable_span(course.lane_path, net)
    return driver
