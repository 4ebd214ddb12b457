"""Tests of predcomp.control.mpc and its model (predcomp.control.prediction_model) against an
independent simulation of the linear bicycle model.

The simulation below is written from the textbook equations (Rajamani 2012 §2.3,
linear tyres, per-axle stiffness, first-order steering lag) and integrated with
RK4, independently of the MPC's own linearisation / discretisation code.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from predcomp.control.mpc import MpcConfig, MpcResult, PathTrackingMpc, PredictionDisturbance
from predcomp.control.prediction_model import (
    continuous_model,
    discretise,
    lateral_prediction_error_m,
    prediction_error,
)
from predcomp.errors import UsageError
from predcomp.road.course import Course, HorizonReference, build_course
from predcomp.road.road import ReferencePath
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState

PARAMS = BicycleParams(1723.0, 4175.0, 1.232, 1.468, 133800.0, 125400.0, steer_lag_s=0.08)
SPEED = 20.0


# ---------------------------------------------------------------- independent model
def _deriv(p: BicycleParams, x: np.ndarray, u: float, vx: float) -> np.ndarray:
    """x = (X, Y, yaw, vy, r, delta); linear tyres, small steering angle."""
    _, _, yaw, vy, r, d = x
    ff = p.cornering_stiffness_front_npr * (d - (vy + p.cg_to_front_m * r) / vx)
    fr = p.cornering_stiffness_rear_npr * (p.cg_to_rear_m * r - vy) / vx
    return np.array([
        vx * math.cos(yaw) - vy * math.sin(yaw),
        vx * math.sin(yaw) + vy * math.cos(yaw),
        r,
        -vx * r + (ff + fr) / p.mass_kg,
        (p.cg_to_front_m * ff - p.cg_to_rear_m * fr) / p.yaw_inertia_kgm2,
        (u - d) / p.steer_lag_s if p.steer_lag_s > 0 else 0.0,
    ])


def simulate(p: BicycleParams, x: np.ndarray, u: float, dt: float, vx: float = SPEED, n: int = 20) -> np.ndarray:
    """RK4 over dt with the command held. Without lag delta is set to u."""
    x = x.copy()
    if p.steer_lag_s == 0:
        x[5] = u
    h = dt / n
    for _ in range(n):
        k1 = _deriv(p, x, u, vx)
        k2 = _deriv(p, x + 0.5 * h * k1, u, vx)
        k3 = _deriv(p, x + 0.5 * h * k2, u, vx)
        k4 = _deriv(p, x + h * k3, u, vx)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def to_state(x: np.ndarray, vx: float = SPEED) -> VehicleState:
    return VehicleState(x[0], x[1], x[2], vx, x[3], x[4], x[5])


# ---------------------------------------------------------------- reference paths
def straight_path(heading: float = 0.0, length: float = 400.0):
    s = np.linspace(0.0, length, 2001)
    return s, s * math.cos(heading), s * math.sin(heading), np.full_like(s, heading), np.zeros_like(s)


def circle_path(radius: float, left: bool = True, arc: float = math.pi):
    """Circular arc starting at the origin heading +x; left turn: centre (0, R). Not a
    closed loop: a global projection near the start would be ambiguous on one."""
    sign = 1.0 if left else -1.0
    th = np.linspace(0.0, arc, 4001)
    s = radius * th
    x = radius * np.sin(th)
    y = sign * radius * (1.0 - np.cos(th))
    return s, x, y, sign * th, np.full_like(s, sign / radius)


_COURSES: dict[int, tuple[tuple, Course]] = {}


def course_of(path) -> Course:
    """The loop's own reference sampler (`Course.horizon`) on a (s, x, y, heading, curvature) path."""
    hit = _COURSES.get(id(path))
    if hit is None or hit[0] is not path:
        hit = (path, build_course(ReferencePath.from_curve(*path), "lane_centre", 0.0))
        _COURSES[id(path)] = hit
    return hit[1]


def horizon(path, state: VehicleState, steps: int, dt: float) -> HorizonReference:
    course = course_of(path)
    s0, _ = course.path.project(state.x_m, state.y_m)  # global projection (paths here do not loop)
    return course.horizon(state, s0, steps, dt)[0]


def ref_for(path, state: VehicleState, cfg: MpcConfig) -> HorizonReference:
    return horizon(path, state, cfg.horizon_steps, cfg.dt_s)


def run_closed_loop(mpc: PathTrackingMpc, path, x0: np.ndarray, steps: int, plant: BicycleParams = PARAMS):
    x = x0.copy()
    out = []
    for _ in range(steps):
        st_ = to_state(x)
        ref = ref_for(path, st_, mpc.config)
        res = mpc.step(st_, ref)
        out.append((ref.lateral_error_m, res.steer_rad, res))
        x = simulate(plant, x, res.steer_rad, mpc.config.dt_s)
    return x, out


# ---------------------------------------------------------------- basic behaviour
@pytest.mark.parametrize("frame", ["path", "global"])
@pytest.mark.parametrize("model", ["lag", "paper"])
def test_zero_error_on_straight_gives_zero_steering(frame, model):
    params = PARAMS if model == "lag" else dataclasses.replace(PARAMS, steer_lag_s=0.0)
    cfg = MpcConfig(frame=frame, model=model)
    mpc = PathTrackingMpc(params, cfg)
    state = VehicleState(10.0, 0.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    for _ in range(3):
        res = mpc.step(state, ref_for(straight_path(), state, cfg))
        assert res.ok and res.status == "solved"
        assert abs(res.steer_rad) < 1e-6
        np.testing.assert_allclose(res.du_sequence_rad, 0.0, atol=1e-6)


@pytest.mark.parametrize("frame", ["path", "global"])
@pytest.mark.parametrize("left", [True, False])
def test_steering_sign_follows_the_curve(left, frame):
    cfg = MpcConfig(frame=frame)
    mpc = PathTrackingMpc(PARAMS, cfg)
    path = circle_path(80.0, left=left, arc=1.2)
    state = VehicleState(0.0, 0.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    res = mpc.step(state, ref_for(path, state, cfg))
    assert res.ok
    assert (res.steer_rad > 1e-3) if left else (res.steer_rad < -1e-3)


@pytest.mark.parametrize("offset", [0.5, -0.5])
def test_lateral_offset_steers_back_towards_the_path(offset):
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    state = VehicleState(10.0, offset, 0.0, SPEED, 0.0, 0.0, 0.0)  # left of a +x path if offset > 0
    res = mpc.step(state, ref_for(straight_path(), state, cfg))
    assert res.ok
    assert np.sign(res.steer_rad) == -np.sign(offset)


def test_rotated_straight_path_gives_the_same_steering_as_axis_aligned():
    """Path frame: the controller is invariant to a rigid rotation of the world."""
    cfg = MpcConfig()
    h = 2.3
    a = PathTrackingMpc(PARAMS, cfg).step(
        VehicleState(10.0, 0.4, 0.05, SPEED, 0.1, 0.02, 0.01),
        ref_for(straight_path(), VehicleState(10.0, 0.4, 0.05, SPEED, 0.1, 0.02, 0.01), cfg))
    c, s = math.cos(h), math.sin(h)
    rs = VehicleState(10.0 * c - 0.4 * s, 10.0 * s + 0.4 * c, 0.05 + h, SPEED, 0.1, 0.02, 0.01)
    b = PathTrackingMpc(PARAMS, cfg).step(rs, ref_for(straight_path(h), rs, cfg))
    assert a.ok and b.ok
    assert b.steer_rad == pytest.approx(a.steer_rad, abs=1e-5)


def test_steady_state_circle_matches_understeer_gradient():
    """On a circle with a perfect linear plant the loop settles at zero lateral error and
    the steady-state steering δ = (L + K vx²) κ (Gillespie 1992 eq. 6-15)."""
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    radius = 150.0
    path = circle_path(radius, left=True)
    x, out = run_closed_loop(mpc, path, np.zeros(6), steps=240)
    lat = np.array([o[0] for o in out])
    steer = np.array([o[1] for o in out])
    expected = (PARAMS.wheelbase_m + PARAMS.understeer_gradient_s2pm * SPEED**2) / radius
    assert abs(lat[-40:]).max() < 0.01
    assert steer[-40:].mean() == pytest.approx(expected, rel=0.01)


# ---------------------------------------------------------------- prediction
@pytest.mark.parametrize("frame", ["path", "global"])
def test_zoh_one_step_prediction_matches_the_exact_linear_model(frame):
    cfg = MpcConfig(discretisation="zoh", frame=frame)
    mpc = PathTrackingMpc(PARAMS, cfg)
    x = np.array([30.0, 0.5, 0.1, 0.3, 0.05, 0.02])
    state = to_state(x)
    res = mpc.step(state, ref_for(circle_path(100.0), state, cfg))
    xn = simulate(PARAMS, x, res.steer_rad, cfg.dt_s, n=200)
    p = res.predicted_next
    # lateral dynamics and lag are linear: exact; kinematics linearised about yaw: O((r T)^2)
    np.testing.assert_allclose([p.vy_mps, p.yaw_rate_radps, p.steer_rad, p.yaw_rad], xn[[3, 4, 5, 2]], atol=1e-9)
    np.testing.assert_allclose([p.x_m, p.y_m], xn[:2], atol=1e-4)
    assert p.vx_mps == SPEED


def test_euler_discretisation_error_is_second_order_per_step():
    """Local (one-step) error of A = I + T Ac is O(T^2); ZOH is exact for the linear part."""
    x = np.array([0.0, 0.0, 0.0, 0.3, 0.05, 0.02])
    state = to_state(x)
    u = 0.03
    errs = {}
    for method in ("euler", "zoh"):
        for dt in (0.04, 0.02):
            Ac, Bc, Ec = continuous_model(PARAMS, state, lag=True, path_heading_error_rad=0.0,
                                          lateral_error_m=0.0, curvature0_1pm=0.0, min_speed_mps=1.0)
            Ad, Bd, Ed = discretise(Ac, Bc, Ec, dt, method)
            z0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, x[3], x[4], x[5]])
            zn = Ad @ z0 + Bd * u + Ed @ np.array([1.0, 0.0])
            xn = simulate(PARAMS, x, u, dt, n=200)
            errs[method, dt] = np.abs(zn[[5, 6, 7]] - xn[[3, 4, 5]]).max()
    assert 3.5 < errs["euler", 0.04] / errs["euler", 0.02] < 4.5
    assert errs["zoh", 0.04] < 1e-9 and errs["zoh", 0.02] < 1e-9


def test_prediction_error_helpers():
    pred = VehicleState(0.0, 0.0, 0.1, 20.0, 0.0, 0.0, 0.0)
    actual = VehicleState(1.0, 2.0, 0.1 + 2 * math.pi - 0.05, 20.0, 0.3, -0.1, 0.0)
    np.testing.assert_allclose(prediction_error(actual, pred), [1.0, 2.0, -0.05, 0.3, -0.1], atol=1e-12)
    assert lateral_prediction_error_m(actual, pred, 0.0) == pytest.approx(2.0)
    assert lateral_prediction_error_m(actual, pred, math.pi / 2) == pytest.approx(-1.0)  # left of +y is -x


def test_zero_disturbance_hook_changes_nothing_and_nonzero_shifts_prediction():
    cfg = MpcConfig()
    # 0.1 m left of the R = 100 m circle, on its heading and yaw rate: a first move off the rate bound
    x = np.array([30.0, 100.0 - math.sqrt(100.0**2 - 30.0**2) + 0.1, 0.3, 0.1, SPEED / 100.0, 0.04])
    state = to_state(x)
    ref = ref_for(circle_path(100.0), state, cfg)
    a = PathTrackingMpc(PARAMS, cfg).step(state, ref)
    b = PathTrackingMpc(PARAMS, cfg).step(state, ref, PredictionDisturbance())
    assert a.steer_rad == b.steer_rad
    assert a.predicted_next == b.predicted_next
    c = PathTrackingMpc(PARAMS, cfg).step(state, ref, PredictionDisturbance(lateral_m=0.01))
    # a leftward model disturbance: predicted further left, the MPC steers more to the right
    assert c.steer_rad < a.steer_rad
    # the predicted pose moves along the path normal at the projection (path heading ~0 here)
    h = float(ref.heading_rad[0])
    dpos = np.array([c.predicted_next.x_m - a.predicted_next.x_m, c.predicted_next.y_m - a.predicted_next.y_m])
    model_part = np.array([-math.sin(h), math.cos(h)]) * 0.01
    # beyond the disturbance itself the prediction differs only through the (different) steering,
    # whose one-step effect on position is tiny (lag + integration)
    np.testing.assert_allclose(dpos, model_part, atol=2e-4)


# ---------------------------------------------------------------- constraints
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    ey=st.floats(-4.0, 4.0), epsi=st.floats(-0.4, 0.4), vy=st.floats(-1.0, 1.0), r=st.floats(-0.5, 0.5),
    delta=st.floats(-0.6, 0.6), u_prev=st.floats(-0.7, 0.7),
)
def test_constraints_hold_on_random_initial_errors(ey, epsi, vy, r, delta, u_prev):
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    mpc._u_prev = u_prev  # an out-of-bounds memory is clamped into the feasible set
    state = VehicleState(10.0, ey, epsi, SPEED, vy, r, delta)
    res = mpc.step(state, ref_for(straight_path(), state, cfg))
    assert res.ok, res.reason
    tol = 1e-6
    du_max = cfg.steer_rate_max_radps * cfg.dt_s
    u_clamped = min(max(u_prev, -cfg.steer_max_rad), cfg.steer_max_rad)
    assert abs(res.steer_rad) <= cfg.steer_max_rad + tol
    assert abs(res.steer_rad - u_clamped) <= du_max + tol
    seq = res.du_sequence_rad
    assert np.all(np.abs(seq) <= du_max + cfg.osqp_eps)  # up to OSQP's primal tolerance
    # the whole planned input trajectory stays within the (soft) bound up to OSQP tolerance
    assert np.all(np.abs(u_clamped + np.cumsum(seq)) <= cfg.steer_max_rad + 1e-3)


# ---------------------------------------------------------------- failures and fallback
@pytest.mark.parametrize("limit", [dict(qp_solver="osqp", osqp_max_iter=1), dict(qp_solver="daqp", daqp_max_iter=1)])
def test_max_iter_one_gives_fallback_never_stale_solved(limit):
    """The iteration limit bounds the step: at it the step falls back and is degraded."""
    cfg = MpcConfig(**limit, max_consecutive_failures=3)
    mpc = PathTrackingMpc(PARAMS, cfg)
    state = VehicleState(10.0, 1.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    ref = ref_for(straight_path(), state, cfg)
    statuses = []
    for _ in range(4):
        res = mpc.step(state, ref)
        statuses.append(res.status)
        assert not res.ok and res.used_fallback and res.degraded
        assert res.qp_status == "max_iter_reached"
        assert res.reason
        assert res.steer_rad == 0.0  # no previous plan: hold the initial steering with zero rate
    assert statuses == ["fallback", "fallback", "failed", "failed"]
    assert res.consecutive_failures == 4


def test_fallback_shifts_the_previous_plan_then_holds():
    cfg = MpcConfig(max_consecutive_failures=50)
    mpc = PathTrackingMpc(PARAMS, cfg)
    state = VehicleState(10.0, 1.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    ref = ref_for(straight_path(), state, cfg)
    first = mpc.step(state, ref)
    assert first.ok
    plan = first.du_sequence_rad.copy()
    bad = dataclasses.replace(state, vy_mps=float("nan"))
    u = first.steer_rad
    for k in range(1, cfg.control_horizon_steps + 2):
        res = mpc.step(bad, ref)
        assert res.used_fallback and not res.ok and res.status == "fallback"
        assert res.qp_status == "not_run" and "state.vy_mps" in res.reason
        du_max = cfg.steer_rate_max_radps * cfg.dt_s
        # the plan may exceed the rate bound by OSQP's tolerance; the output is clamped to it
        expected_du = float(np.clip(plan[k], -du_max, du_max)) if k < cfg.control_horizon_steps else 0.0
        assert res.steer_rad == pytest.approx(u + expected_du, abs=1e-12)
        u = res.steer_rad
        assert math.isnan(res.predicted_next.x_m)
    # recovery: a valid state solves again and resets the counter
    res = mpc.step(state, ref)
    assert res.ok and res.consecutive_failures == 0


def test_nan_in_reference_gives_fallback():
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    state = VehicleState(10.0, 0.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    ref = ref_for(straight_path(), state, cfg)
    curv = ref.curvature_1pm.copy()
    curv[5] = np.nan
    res = mpc.step(state, dataclasses.replace(ref, curvature_1pm=curv))
    assert res.used_fallback and "ref.curvature_1pm" in res.reason


def test_infeasible_bounds_in_the_qp_are_refused_not_solved():
    """Crossed bounds reaching the QP (here forced by a negative rate bound written into
    the controller's constant bound vectors) are refused before OSQP: fallback."""
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    nc = cfg.control_horizon_steps
    mpc._l[:nc], mpc._u[:nc] = 0.01, -0.01
    state = VehicleState(10.0, 1.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    res = mpc.step(state, ref_for(straight_path(), state, cfg))
    assert res.used_fallback and res.qp_status == "invalid_data" and "l > u" in res.reason


def test_warm_and_cold_solves_agree():
    # OSQP's dual tolerance is relative to |q| (~1e4 here) and the weakest direction of P is
    # ~R = 50: the first move is accurate to ~eps * 1e4 / 50, hence the tight eps
    cfg = MpcConfig(osqp_eps=1e-9, osqp_max_iter=20000)
    path = circle_path(120.0)
    warm = PathTrackingMpc(PARAMS, cfg)
    x = np.array([0.0, 0.3, 0.02, 0.0, 0.0, 0.0])
    for _ in range(30):
        st_ = to_state(x)
        ref = ref_for(path, st_, cfg)
        rw = warm.step(st_, ref)
        cold = PathTrackingMpc(PARAMS, cfg)
        cold._u_prev = warm_prev if _ else None  # same input memory as the warm controller
        rc = cold.step(st_, ref)
        assert rw.ok and rc.ok
        assert rw.steer_rad == pytest.approx(rc.steer_rad, abs=1e-5)
        warm_prev = rw.steer_rad
        x = simulate(PARAMS, x, rw.steer_rad, cfg.dt_s)


def test_config_and_reference_validation():
    with pytest.raises(UsageError, match="control_horizon_steps"):
        MpcConfig(horizon_steps=5, control_horizon_steps=6)
    with pytest.raises(UsageError, match="model"):
        MpcConfig(model="nonsense")
    with pytest.raises(UsageError, match="steer_lag_s"):
        PathTrackingMpc(dataclasses.replace(PARAMS, steer_lag_s=0.0), MpcConfig(model="lag"))
    with pytest.raises(UsageError, match="length"):
        HorizonReference(np.zeros(3), np.zeros(4), np.zeros(3), np.zeros(3), 0.0, 0.0)
    mpc = PathTrackingMpc(PARAMS, MpcConfig())
    state = VehicleState(10.0, 0.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    with pytest.raises(UsageError, match="horizon_steps"):
        mpc.step(state, horizon(straight_path(), state, 10, 0.05))


def test_memory_is_the_mpc_output_not_the_applied_command():
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    state = VehicleState(10.0, 1.0, 0.0, SPEED, 0.0, 0.0, 0.0)
    res = mpc.step(state, ref_for(straight_path(), state, cfg))
    assert mpc.previous_input_rad == res.steer_rad
    # the loop applies u_m + u_c to the plant; the plant's actual steering differs, memory does not
    state2 = dataclasses.replace(state, steer_rad=res.steer_rad + 0.05)
    res2 = mpc.step(state2, ref_for(straight_path(), state2, cfg))
    assert abs(res2.steer_rad - res.steer_rad) <= cfg.steer_rate_max_radps * cfg.dt_s + 1e-9
    mpc.reset()
    assert mpc.previous_input_rad is None


def test_course_horizon_on_a_circle():
    cfg = MpcConfig()
    radius = 50.0
    path = circle_path(radius)
    # CG 0.5 m outside the circle (to the right of a left-turning path), heading tangent + 0.1
    th = 0.3
    x, y = (radius + 0.5) * math.sin(th), radius - (radius + 0.5) * math.cos(th)
    state = VehicleState(x, y, th + 0.1, 10.0, 0.0, 0.0, 0.0)
    ref = ref_for(path, state, cfg)
    assert ref.lateral_error_m == pytest.approx(-0.5, abs=1e-3)
    assert ref.heading_error_rad == pytest.approx(0.1, abs=1e-3)
    spacing = np.hypot(np.diff(ref.x_m), np.diff(ref.y_m))
    np.testing.assert_allclose(spacing, 10.0 * cfg.dt_s, rtol=1e-3)
    np.testing.assert_allclose(ref.curvature_1pm, 1 / radius)


# ---------------------------------------------------------------- tyre slip envelope
def test_slip_limits_are_the_peak_slip_or_the_linear_tyre_friction_limits():
    """Default: mu x 3.0 deg (90 % of a tyre's peak force at mu = 1) on both axles, whatever the model's
    stiffness; "linear_tyre": |C alpha| <= mu Fz per axle with the model's own static axle loads,
    alpha = mu m g b / (L Cf)."""
    g = 9.81
    stiffer = dataclasses.replace(PARAMS, cornering_stiffness_front_npr=2 * PARAMS.cornering_stiffness_front_npr)
    for mu in (1.0, 0.4):
        for params in (PARAMS, stiffer):
            lf, lr = PathTrackingMpc(params, MpcConfig(friction_mu=mu)).slip_limits_rad
            assert lf == lr == pytest.approx(mu * math.radians(3.0), rel=1e-12)
        lf, lr = PathTrackingMpc(PARAMS, MpcConfig(friction_mu=mu, envelope_slip_deg=None)).slip_limits_rad
        assert lf == pytest.approx(mu * PARAMS.mass_kg * g * PARAMS.cg_to_rear_m
                                   / (PARAMS.wheelbase_m * PARAMS.cornering_stiffness_front_npr))
        assert lr == pytest.approx(mu * PARAMS.mass_kg * g * PARAMS.cg_to_front_m
                                   / (PARAMS.wheelbase_m * PARAMS.cornering_stiffness_rear_npr))
    with pytest.raises(UsageError, match="envelope_slip_deg"):
        MpcConfig(envelope_slip_deg=0.0)
    with pytest.raises(UsageError, match="friction_mu"):
        MpcConfig(friction_mu=0.0)
    with pytest.raises(UsageError, match="envelope_stride_steps"):
        MpcConfig(envelope_stride_steps=0)


def _planned_slip(cfg: MpcConfig, radius: float) -> tuple[np.ndarray, np.ndarray, MpcResult]:
    """The MPC's plan from rest on a circle entry, replayed on the independent linear model:
    normalised front / rear slip angles at each predicted step."""
    mpc = PathTrackingMpc(PARAMS, cfg)
    x = np.zeros(6)
    st_ = to_state(x)
    res = mpc.step(st_, ref_for(circle_path(radius), st_, cfg))
    u = st_.steer_rad + np.cumsum(res.du_sequence_rad)
    u = np.r_[u, np.full(cfg.horizon_steps - u.size, u[-1])]
    lf, lr = mpc.slip_limits_rad
    af, ar = [], []
    for k in range(cfg.horizon_steps):
        x = simulate(PARAMS, x, u[k], cfg.dt_s)
        af.append((x[5] - (x[3] + PARAMS.cg_to_front_m * x[4]) / SPEED) / lf)  # Rajamani 2012 eq. 2.23
        ar.append((PARAMS.cg_to_rear_m * x[4] - x[3]) / SPEED / lr)  # eq. 2.24
    return np.abs(af), np.abs(ar), res


@pytest.mark.parametrize("radius", [40.0, 30.0])
def test_plan_keeps_both_axles_inside_the_envelope_on_a_too_tight_circle(radius):
    """R = 40 m at 20 m/s asks 1.02 g: the linear model would plan slip beyond the 3.0 deg limit on
    both axles; with the envelope the plan stays at the limit (measured 1.064 / 0.920 of it at 40
    and at 30 m: Euler-vs-exact model error)."""
    cfg = MpcConfig(steer_rate_max_radps=2.0)
    af, ar, res = _planned_slip(cfg, radius)
    assert res.ok and not res.envelope_dropped
    assert af.max() < 1.1 and ar.max() < 1.0
    af0, ar0, res0 = _planned_slip(dataclasses.replace(cfg, slip_envelope=False), radius)
    assert res0.ok
    assert af0.max() > 1.5 and ar0.max() > 1.5


def test_loose_envelope_rows_do_not_change_the_solution(monkeypatch):
    """Rows far from the envelope are left loose for OSQP's sake; if the solution violates one,
    every row is enforced and the QP solved again — so the result equals the fully enforced QP."""
    import predcomp.control.mpc as mpc_mod

    cfg = MpcConfig(steer_rate_max_radps=2.0, osqp_eps=1e-7, osqp_max_iter=20000)
    full_margin = _planned_slip(cfg, 40.0)[2]
    monkeypatch.setattr(mpc_mod, "_ENVELOPE_MARGIN", 0.0)  # every row enforced from the start
    enforced = _planned_slip(cfg, 40.0)[2]
    monkeypatch.setattr(mpc_mod, "_ENVELOPE_MARGIN", 1e9)  # none at first: only the safety net
    net = _planned_slip(cfg, 40.0)[2]
    for r in (full_margin, net):
        assert r.ok
        np.testing.assert_allclose(r.du_sequence_rad, enforced.du_sequence_rad, atol=2e-4)


def test_envelope_is_inactive_in_gentle_driving():
    """At 0.2 g on a circle the envelope must not change the optimum (compared at a tight
    tolerance: at the default one OSQP's two approximate solutions differ by ~1e-3 rad in the
    later, weakly determined increments)."""
    cfg = MpcConfig(osqp_eps=1e-8, osqp_max_iter=20000)
    a = _planned_slip(cfg, 200.0)
    b = _planned_slip(dataclasses.replace(cfg, slip_envelope=False), 200.0)
    assert a[0].max() < 0.6  # measured 0.58 of the limit
    np.testing.assert_allclose(a[2].du_sequence_rad, b[2].du_sequence_rad, atol=1e-4)


def test_scenario_mpc_keys_reach_the_envelope(tmp_path):
    """[mpc] slip_envelope / friction_mu; the envelope's friction defaults to the road's."""
    from pathlib import Path

    from predcomp.scenario import load_scenario

    root = Path(__file__).resolve().parents[1]
    net = root / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
    base = (f'road_type = "motorway_straight"\nnet = "{net}"\nduration_s = 5.0\n'
            '[ego]\nroute = ["approach", "main", "exit"]\n')
    (tmp_path / "wet.toml").write_text(base + '[road]\nsurface = "wet"\n')
    (tmp_path / "off.toml").write_text(base + "[mpc]\nslip_envelope = false\nfriction_mu = 0.5\n")
    wet = load_scenario(tmp_path / "wet.toml").mpc
    off = load_scenario(tmp_path / "off.toml").mpc
    assert wet.slip_envelope and wet.friction_mu == pytest.approx(0.7)
    assert not off.slip_envelope and off.friction_mu == pytest.approx(0.5)
    assert PathTrackingMpc(PARAMS, wet).slip_limits_rad[0] == pytest.approx(
        0.7 * PathTrackingMpc(PARAMS, MpcConfig()).slip_limits_rad[0])
    (tmp_path / "deg.toml").write_text(base + "[mpc]\nenvelope_slip_deg = 2.5\n")
    (tmp_path / "lin.toml").write_text(base + '[mpc]\nenvelope_limit = "linear_tyre"\n')
    assert load_scenario(tmp_path / "deg.toml").mpc.envelope_slip_deg == 2.5
    assert load_scenario(tmp_path / "lin.toml").mpc.envelope_slip_deg is None
    from predcomp.errors import ScenarioError

    (tmp_path / "bad.toml").write_text(base + '[mpc]\nenvelope_limit = "peak"\n')
    with pytest.raises(ScenarioError, match="envelope_limit"):
        load_scenario(tmp_path / "bad.toml")


# ---------------------------------------------------------------- ZOH with curvature and the envelope
def _sine_path(amplitude_1pm: float = 0.004, wavelength_m: float = 120.0, length_m: float = 800.0):
    """Path whose curvature varies along it: kappa(s) = A sin(2 pi s / L) (heading and position
    integrated with the trapezoid rule on a 0.1 m grid)."""
    s = np.linspace(0.0, length_m, 8001)
    kappa = amplitude_1pm * np.sin(2.0 * math.pi * s / wavelength_m)
    ds = np.diff(s)
    heading = np.r_[0.0, np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)]
    x = np.r_[0.0, np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)]
    y = np.r_[0.0, np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)]
    return s, x, y, heading, kappa


def test_zoh_tracks_a_varying_curvature_as_well_as_euler_on_the_exact_linear_plant():
    """On the MPC's own linear model (RK4 plant) ZOH is the exact discretisation, so it must not
    track worse than Euler. It did (RMS 1.8x Euler's on the half DLC) while the curvature of
    step k was held at its value at station k: ZOH then predicted the path heading half a step
    late and e_y over the horizon 0.15 m off (2.7x Euler's RMS here; 1.06x with the step's mean
    curvature, which is used now: the rest is a closed-loop difference, not a model error).
    0.25 g peak: the envelope never binds."""
    path = _sine_path(0.006, 60.0)
    rms = {}
    for disc in ("euler", "zoh"):
        mpc = PathTrackingMpc(PARAMS, MpcConfig(discretisation=disc))
        _, out = run_closed_loop(mpc, path, np.zeros(6), 200)
        e = np.array([o[0] for o in out])
        assert all(o[2].ok for o in out)
        rms[disc] = float(np.sqrt(np.mean(e[40:] ** 2)))  # after the start transient
    assert rms["euler"] > 1e-3  # the path is not trivially tracked
    assert rms["zoh"] <= 1.25 * rms["euler"], rms


def test_zoh_envelope_leaves_the_rear_slip_of_the_first_step_alone():
    """Under ZOH the rear slip at t+T depends on the first increment only at O(T^2) and the wrong
    way (initial response of (b r - vy)/vx to a steering step); under Euler with the lag not at
    all. With the rear already past its limit that row cannot be met, and the exact slack penalty
    chased it with a full-rate pulse away from the path, so ZOH does not enforce it (the front row
    and the rear from step 2 stay)."""
    lf, lr = PathTrackingMpc(PARAMS, MpcConfig()).slip_limits_rad
    b = PARAMS.cg_to_rear_m
    r = 0.3  # rad/s; vy puts the rear at 1.5 x its limit: alpha_r = (b r - vy)/vx
    vy = b * r - 1.5 * lr * SPEED
    x = np.array([0.0, -0.2, 0.0, vy, r, 0.04])
    res = {}
    for disc in ("euler", "zoh"):
        mpc = PathTrackingMpc(PARAMS, MpcConfig(discretisation=disc))
        st_ = to_state(x)
        res[disc] = mpc.step(st_, ref_for(straight_path(), st_, mpc.config))
        assert res[disc].ok
        gc_rear0 = mpc._Tc[0, 0, 1] * lr  # d alpha_r(t+T) / d du_0, rad/rad
        fc_rear0 = mpc._fc[0, 1]
        assert fc_rear0 > 1.0  # the first step's rear slip is past the limit either way
        rear0_rows = [mpc._env_row[t] for t in range(mpc._env_row.size)
                      if mpc._env_ri[t] == 0 and mpc._env_ro[t] == 1]
        enforced = [bool(np.isfinite(mpc._l[rr]) or np.isfinite(mpc._u[rr])) for rr in rear0_rows]
        if disc == "euler":
            assert gc_rear0 == 0.0 and all(enforced)  # a constant row: the shared slack absorbs it
        else:
            # Rajamani 2012 eq. 2.24 differentiated at the step: sign of a b / Iz - 1 / m < 0
            assert gc_rear0 < 0.0 and abs(gc_rear0) < 0.01
            assert not any(enforced)


def test_zoh_envelope_tracks_the_half_dlc_no_worse_than_euler():
    """Closed loop without SUMO on the half-amplitude paper DLC at 75 km/h, the MPC with the
    plant's own parameters (the nonlinear plant's rear passes the linear limit there). Before the
    two fixes ZOH + envelope tracked with 0.074 m RMS against Euler + envelope's 0.018 m."""
    from pathlib import Path

    from predcomp.scenario import load_scenario
    from predcomp.sim.driver import make_driver

    root = Path(__file__).resolve().parents[1]
    sc = load_scenario(root / "scenarios" / "paper_dlc_half_75kmh.toml")
    rms = {}
    for disc in ("euler", "zoh"):
        s = dataclasses.replace(sc, mpc=dataclasses.replace(sc.mpc, discretisation=disc, slip_envelope=True))
        driver = make_driver(s, "mpc-ideal")
        errs = []
        for _ in range(s.steps):
            row, outcome = driver.step()
            assert outcome is None
            errs.append(row["lat_err_m"])
        rms[disc] = float(np.sqrt(np.mean(np.square(errs))))
    assert rms["euler"] > 0.005
    assert rms["zoh"] <= 1.1 * rms["euler"], rms


@pytest.mark.parametrize("vx_mps", [0.5, 3.0, 20.8, 45.0])
def test_exact_step_equals_the_formed_van_loan_exponential(vx_mps):
    """`_exact_step` (exponential action, used by `model_one_step`) against scipy's expm of
    `discretise` "zoh", from walking speed (|Ac T| >> 1: the step is split) to 160 km/h."""
    from predcomp.control.prediction_model import _exact_step

    rng = np.random.default_rng(7)
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    for _ in range(10):
        state = VehicleState(0.0, 0.0, rng.normal(), vx_mps, 0.3 * rng.normal(), 0.3 * rng.normal(),
                             0.05 * rng.normal())
        Ac, Bc, Ec = mpc.linearisation(state, path_heading_error_rad=0.1 * rng.normal(),
                                       lateral_error_m=rng.normal(), curvature0_1pm=0.01 * rng.normal())
        z0, u, w = rng.normal(size=Ac.shape[0]), 0.05 * rng.normal(), np.array([1.0, 0.01 * rng.normal()])
        Ad, Bd, Ed = discretise(Ac, Bc, Ec, cfg.dt_s, "zoh")
        want = Ad @ z0 + Bd * u + Ed @ w
        got = np.empty_like(want)
        _exact_step(Ac, Bc, Ec, z0, u, w, cfg.dt_s, got)
        assert np.max(np.abs(got - want)) <= 1e-12 * max(1.0, np.max(np.abs(want)))
    Ac = Ac.copy()
    Ac[0, 0] = np.inf  # no finite norm: NaN, not a hang or garbage
    _exact_step(Ac, Bc, Ec, z0, u, w, cfg.dt_s, got)
    assert np.isnan(got).all()


def _dlc_trace(monkeypatch_full: bool, monkeypatch, vehicle: str = "d_class_sedan") -> tuple[np.ndarray, np.ndarray, int]:
    """(lateral error, steering) of the mismatched MPC on the half DLC at 60 km/h, and how
    many solves went to the QP without the envelope rows."""
    from predcomp.control.controllers import make_controller
    from predcomp.sim.driver import EgoDriver
    from predcomp.vehicle import vehicles
    from predcomp.vehicle.bicycle import ModelMismatch

    veh = vehicles.preset(vehicle)
    cfg = MpcConfig()
    stack = make_controller("mpc", vehicles.bicycle_params(veh), ModelMismatch(0.25, 1.3), cfg)
    mpc = stack.mpc
    small_calls = {"n": 0}
    if monkeypatch_full:  # the pre-split behaviour: one QP, the envelope rows left loose
        monkeypatch.setattr(mpc, "_solve_without_envelope", lambda q, l, u, Px, x0, y0: mpc._qp.solve(
            q=q, l=l, u=u, Px=Px, Ax=mpc._Ax_buf, x0=x0, y0=y0))
    else:
        orig = mpc._qp_small.solve

        def counted(**kw):
            small_calls["n"] += 1
            return orig(**kw)
        monkeypatch.setattr(mpc._qp_small, "solve", counted)
    s = np.linspace(0.0, 400.0, 801)
    path = ReferencePath.from_curve(s, s, np.zeros_like(s), np.zeros_like(s), np.zeros_like(s))
    course = build_course(path, "double_lane_change", 30.0, amplitude_scale=0.5, mu=1.0)
    driver = EgoDriver(course, veh, stack, 1.0, cfg.dt_s, 60 / 3.6, 0.0, cfg.horizon_steps)
    rows = [driver.step()[0] for _ in range(160)]
    return (np.array([r["lat_err_m"] for r in rows]), np.array([r["steer_cmd_rad"] for r in rows]),
            small_calls["n"])


@pytest.mark.parametrize("vehicle, bound_m", [("textbook_sedan", 1e-4), ("d_class_sedan", 2e-3)])
def test_qp_without_envelope_rows_gives_the_full_qps_closed_loop(monkeypatch, vehicle, bound_m):
    """Steps on which no envelope row is enforced solve the QP without those rows (cheaper
    factorisation); the closed loop must match the single full QP to solver tolerance.

    Measured (OSQP eps 1e-4): 4e-5 m on the textbook sedan, 1.2e-3 m on the default sedan,
    whose difference grows smoothly through the loop (steering 1e-7 rad at the start,
    5e-4 rad around the second lane change) rather than at a switch between the QPs."""
    lat_full, steer_full, _ = _dlc_trace(True, monkeypatch, vehicle)
    lat, steer, small = _dlc_trace(False, monkeypatch, vehicle)
    assert small >= 100  # the cheap QP carried most of the 160 steps
    assert np.max(np.abs(lat - lat_full)) < bound_m
    assert np.max(np.abs(steer - steer_full)) < bound_m
    assert np.abs(lat).max() > 0.01  # the manoeuvre happened
