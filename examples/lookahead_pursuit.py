"""A user's controller for predcomp: pure pursuit with a speed-scheduled look-ahead.

Run it like a built-in stack, by import path (from the folder holding ``examples/``)::

    predcomp run scenarios/rural_sbend.toml --out out/pursuit \
        --controller "examples.lookahead_pursuit:make_controller(lookahead_s=0.9)"
    predcomp batch scenarios/rural_sbend.toml --out out/batch --contexts free,light \
        --controllers "mpc,examples.lookahead_pursuit:make_controller(lookahead_s=0.9)"
    predcomp report out/batch

or from Python: ``run_scenario(scenario, controller=make_controller)``.

The goal point is the first reference station at least ``L_d = max(min_lookahead_m,
lookahead_s * vx)`` from the rear axle; the arc through it has curvature
``2 sin(alpha) / L_d`` (Coulter 1992) and the kinematic bicycle turns that into the
road-wheel angle ``atan(L * curvature)``. The predicted path is that arc over the horizon.
"""

from __future__ import annotations

import math

import numpy as np

from predcomp import ControllerSetup, HorizonReference, SteeringCommand, VehicleState


class LookaheadPursuit:
    """Pure pursuit on predcomp's horizon reference (see the module docstring)."""

    def __init__(self, setup: ControllerSetup, lookahead_s: float = 0.9, min_lookahead_m: float = 6.0,
                 name: str = "lookahead-pursuit"):
        if not (lookahead_s >= 0.0 and min_lookahead_m > 0.0):
            raise ValueError(f"lookahead_s must be >= 0 and min_lookahead_m > 0, got {lookahead_s}, "
                             f"{min_lookahead_m}")
        self.name = name
        self.wheelbase_m = setup.plant_model.wheelbase_m
        self.cg_to_rear_m = setup.plant_model.cg_to_rear_m
        self.steer_max_rad = setup.steer_max_rad
        self.dt_s = setup.dt_s
        self.lookahead_s = lookahead_s
        self.min_lookahead_m = min_lookahead_m

    def step(self, state: VehicleState, ref: HorizonReference, time_s: float) -> SteeringCommand:
        """Steering command (rad) and the predicted arc for this control period."""
        rx = state.x_m - self.cg_to_rear_m * math.cos(state.yaw_rad)
        ry = state.y_m - self.cg_to_rear_m * math.sin(state.yaw_rad)
        lookahead_m = max(self.min_lookahead_m, self.lookahead_s * state.vx_mps)
        dist = np.hypot(ref.x_m - rx, ref.y_m - ry)
        ahead = np.flatnonzero(dist >= lookahead_m)
        i = int(ahead[0]) if ahead.size else ref.x_m.size - 1
        alpha = math.atan2(ref.y_m[i] - ry, ref.x_m[i] - rx) - state.yaw_rad
        curvature_1pm = 2.0 * math.sin(alpha) / max(float(dist[i]), 1e-6)
        steer = float(np.clip(math.atan(self.wheelbase_m * curvature_1pm), -self.steer_max_rad,
                              self.steer_max_rad))
        # the CG on the arc over the horizon (one point per station)
        s = state.vx_mps * self.dt_s * np.arange(ref.x_m.size)
        heading = state.yaw_rad + curvature_1pm * s
        if abs(curvature_1pm) > 1e-9:
            px = state.x_m + (np.sin(heading) - math.sin(state.yaw_rad)) / curvature_1pm
            py = state.y_m - (np.cos(heading) - math.cos(state.yaw_rad)) / curvature_1pm
        else:
            px, py = state.x_m + s * math.cos(state.yaw_rad), state.y_m + s * math.sin(state.yaw_rad)
        return SteeringCommand(steer_rad=steer, predicted_path_xy_m=np.column_stack([px, py]))


def make_controller(setup: ControllerSetup, lookahead_s: float = 0.9,
                    min_lookahead_m: float = 6.0) -> LookaheadPursuit:
    """The factory ``--controller examples.lookahead_pursuit:make_controller(...)`` names."""
    return LookaheadPursuit(setup, lookahead_s=lookahead_s, min_lookahead_m=min_lookahead_m)
