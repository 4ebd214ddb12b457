"""Regression: the Euler MPC model at low speed (OSQP "non_cvx" behind a stopping leader).

At 1.5 m/s the Euler-discretised lateral model had a pole 1 + T*lambda/vx far outside the
unit circle; its powers over the horizon made the QP cost matrix ~1e32 and OSQP reported
the problem non-convex (rural_sbend, lead_brake context). The speed floor of the slip
terms (`predcomp.control.mpc.slip_speed_floor_mps`) keeps the model stable.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from predcomp.control.mpc import MpcConfig, PathTrackingMpc, slip_speed_floor_mps
from predcomp.control.prediction_model import continuous_model
from predcomp.road.course import build_course
from predcomp.road.road import ReferencePath
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState

PARAMS = BicycleParams(1723.0, 4175.0, 1.232, 1.468, 133800.0, 125400.0, steer_lag_s=0.08)
# the batch's MPC model: cornering stiffness x 1.3 (scenario mismatch)
STIFF = dataclasses.replace(PARAMS, cornering_stiffness_front_npr=1.3 * 133800.0,
                            cornering_stiffness_rear_npr=1.3 * 125400.0)


def _lateral_poles(p: BicycleParams, vx: float, cfg: MpcConfig) -> np.ndarray:
    """Euler poles of the (vy, r) block at speed vx with the controller's floor."""
    st = VehicleState(0.0, 0.0, 0.0, vx, 0.0, 0.0, 0.0)
    Ac, _, _ = continuous_model(p, st, lag=False, path_heading_error_rad=0.0, lateral_error_m=0.0,
                                curvature0_1pm=0.0, min_speed_mps=slip_speed_floor_mps(p, cfg))
    block = Ac[5:7, 5:7]  # (vy, r)
    return np.linalg.eigvals(np.eye(2) + cfg.dt_s * block)


def test_floor_is_where_the_euler_pole_reaches_minus_one():
    cfg = MpcConfig()
    floor = slip_speed_floor_mps(STIFF, cfg)
    # independent: the stiffer of the two decoupled modes bounds lambda_min from below
    m, iz, a, b = STIFF.mass_kg, STIFF.yaw_inertia_kgm2, STIFF.cg_to_front_m, STIFF.cg_to_rear_m
    cf, cr = STIFF.cornering_stiffness_front_npr, STIFF.cornering_stiffness_rear_npr
    diag_max = max((cf + cr) / m, (a * a * cf + b * b * cr) / iz)
    assert floor >= 0.5 * cfg.dt_s * diag_max - 1e-9
    # at the floor (minus the tiny kinematic -vx coupling) the most negative pole is ~ -1
    poles = _lateral_poles(STIFF, floor, cfg)
    assert min(poles.real) == pytest.approx(-1.0, abs=0.05)
    # ZOH is exact and stable: no floor beyond min_speed_mps
    assert slip_speed_floor_mps(STIFF, MpcConfig(discretisation="zoh")) == MpcConfig().min_speed_mps


@pytest.mark.parametrize("vx", [0.3, 1.5, 3.0])
def test_low_speed_poles_stay_in_the_unit_circle(vx):
    poles = _lateral_poles(STIFF, vx, MpcConfig())
    assert np.all(np.abs(poles) <= 1.0 + 0.02)


def test_unchanged_above_the_floor():
    cfg = MpcConfig()
    vx = 2.0 * slip_speed_floor_mps(STIFF, cfg)
    st = VehicleState(0.0, 0.0, 0.0, vx, 0.0, 0.0, 0.0)
    kw = dict(lag=True, path_heading_error_rad=0.0, lateral_error_m=0.0, curvature0_1pm=0.0)
    a1, _, _ = continuous_model(STIFF, st, min_speed_mps=cfg.min_speed_mps, **kw)
    a2, _, _ = continuous_model(STIFF, st, min_speed_mps=slip_speed_floor_mps(STIFF, cfg), **kw)
    np.testing.assert_array_equal(a1, a2)


def test_mpc_solves_at_walking_speed_on_a_curve():
    """The failing case: ~1.5 m/s on a gentle curve with a small tracking error."""
    radius = 120.0
    th = np.linspace(0.0, 1.0, 2001)
    path = ReferencePath.from_curve(radius * th, radius * np.sin(th), radius * (1 - np.cos(th)), th,
                                    np.full_like(th, 1.0 / radius))
    course = build_course(path, "lane_centre", 0.0)
    mpc = PathTrackingMpc(STIFF, MpcConfig())
    statuses = []
    for vx in (6.0, 4.0, 2.6, 1.5, 1.2, 0.8):
        st = VehicleState(5.0, 0.12, 0.05, vx, 0.01, vx / radius, 0.02)
        s0, _ = course.path.project(st.x_m, st.y_m)
        ref, _ = course.horizon(st, s0, mpc.config.horizon_steps, mpc.config.dt_s)
        res = mpc.step(st, ref)
        statuses.append(res.qp_status)
        assert math.isfinite(res.steer_rad)
    assert statuses == ["solved"] * len(statuses), statuses
