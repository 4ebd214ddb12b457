"""Tests of predcomp.control.baselines against geometric identities and a kinematic model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from predcomp.control.baselines import DEFAULT_YAW_DAMPING_S, PurePursuit, Stanley, stanley_spectral_radius
from predcomp.errors import UsageError
from predcomp.road.course import HorizonReference, build_course
from predcomp.road.road import ReferencePath
from predcomp.vehicle import vehicles
from predcomp.vehicle.state import VehicleState

NP, DT = 25, 0.05


def straight(heading: float = 0.0):
    s = np.linspace(0.0, 500.0, 2001)
    return s, s * math.cos(heading), s * math.sin(heading), np.full_like(s, heading), np.zeros_like(s)


def circle(radius: float, left: bool = True):
    sign = 1.0 if left else -1.0
    th = np.linspace(-0.5, math.pi, 8001)  # an arc, not a closed loop (global projection)
    return radius * th, radius * np.sin(th), sign * radius * (1 - np.cos(th)), sign * th, np.full_like(th, sign / radius)


_COURSES: dict[int, tuple] = {}


def horizon(path, state: VehicleState, steps: int, dt: float) -> HorizonReference:
    """The loop's reference sampler (`Course.horizon`) on a (s, x, y, heading, curvature) path."""
    hit = _COURSES.get(id(path))
    if hit is None or hit[0] is not path:  # the path is kept alive in the cache: ids stay unique
        hit = _COURSES[id(path)] = (path, build_course(ReferencePath.from_curve(*path), "lane_centre", 0.0))
    course = hit[1]
    s0, _ = course.path.project(state.x_m, state.y_m)
    return course.horizon(state, s0, steps, dt)[0]


def ref(path, state: VehicleState) -> HorizonReference:
    return horizon(path, state, NP, DT)


@pytest.mark.parametrize("ctrl", [PurePursuit(2.7, cg_to_rear_m=1.5), Stanley(2.0, cg_to_front_m=1.2)])
def test_on_path_straight_gives_zero(ctrl):
    s = VehicleState(50.0, 0.0, 0.0, 15.0, 0.0, 0.0, 0.0)
    assert ctrl.step(s, ref(straight(), s)) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("ctrl", [PurePursuit(2.7, cg_to_rear_m=1.5), Stanley(2.0, cg_to_front_m=1.2)])
@pytest.mark.parametrize("offset", [0.8, -0.8])
def test_offset_steers_back(ctrl, offset):
    s = VehicleState(50.0, offset, 0.0, 15.0, 0.0, 0.0, 0.0)
    assert np.sign(ctrl.step(s, ref(straight(), s))) == -np.sign(offset)


@pytest.mark.parametrize("left", [True, False])
def test_pure_pursuit_on_a_circle_gives_the_circle_curvature(left):
    """Rear axle on the circle, heading tangent: the pursuit arc is the circle itself,
    so δ = atan(L / R) (Coulter 1992) up to the chord error of the sampled path."""
    radius, wheelbase, b = 60.0, 2.7, 1.5
    pp = PurePursuit(wheelbase, lookahead_gain_s=0.8, min_lookahead_m=5.0, cg_to_rear_m=b)
    th = 0.4
    sign = 1.0 if left else -1.0
    rx, ry = radius * math.sin(th), sign * radius * (1 - math.cos(th))
    yaw = sign * th
    s = VehicleState(rx + b * math.cos(yaw), ry + b * math.sin(yaw), yaw, 15.0, 0.0, 0.0, 0.0)
    delta = pp.step(s, ref(circle(radius, left), s))
    assert delta == pytest.approx(sign * math.atan(wheelbase / radius), rel=2e-3)


def test_pure_pursuit_goal_point_is_at_lookahead_distance():
    pp = PurePursuit(2.7, lookahead_gain_s=1.0, min_lookahead_m=3.0, cg_to_rear_m=1.5)
    s = VehicleState(20.0, 0.7, 0.05, 12.0, 0.0, 0.0, 0.0)
    gx, gy = pp.goal_point(s, ref(straight(), s))
    rx, ry = s.x_m - 1.5 * math.cos(s.yaw_rad), s.y_m - 1.5 * math.sin(s.yaw_rad)
    assert math.hypot(gx - rx, gy - ry) == pytest.approx(12.0, rel=1e-9)
    assert gy == pytest.approx(0.0, abs=1e-12) and gx > rx


def test_pure_pursuit_extends_beyond_a_short_horizon():
    pp = PurePursuit(2.7, lookahead_gain_s=3.0, min_lookahead_m=3.0, cg_to_rear_m=1.5)
    s = VehicleState(20.0, 0.5, 0.0, 10.0, 0.0, 0.0, 0.0)  # L_d = 30 m > horizon length 12.5 m
    r = ref(straight(), s)
    gx, gy = pp.goal_point(s, r)
    assert gx > r.x_m[-1] and gy == pytest.approx(0.0, abs=1e-9)


def test_stanley_static_law():
    st = Stanley(k_gain=1.5, cg_to_front_m=1.2, softening_mps=1.0)
    e, v = 0.4, 10.0
    s = VehicleState(50.0 - 1.2, e, 0.0, v, 0.0, 0.0, 0.0)  # front axle at x = 50 m, left of the path
    assert st.step(s, ref(straight(), s)) == pytest.approx(-math.atan(1.5 * e / (1.0 + v)), abs=1e-12)
    s = VehicleState(50.0 - 1.2 * math.cos(0.1), -1.2 * math.sin(0.1), 0.1, v, 0.0, 0.0, 0.0)
    assert st.step(s, ref(straight(), s)) == pytest.approx(-0.1, abs=1e-9)


def test_stanley_cross_track_error_decays_at_rate_k():
    """Front-axle kinematic model (Thrun 2006 §9.2): with k_soft = 0 the error obeys
    ė = -v sin(atan(k e / v)) → e(t) = e0 exp(-k t) for small e."""
    k, v, a, L = 1.0, 10.0, 1.2, 2.7
    st = Stanley(k_gain=k, cg_to_front_m=a, softening_mps=0.0, steer_max_rad=1.0)
    xf, yf, yaw = 0.0, 0.05, 0.0
    dt, t_end = 0.001, 2.0
    path = straight()
    for _ in range(int(round(t_end / dt))):
        s = VehicleState(xf - a * math.cos(yaw), yf - a * math.sin(yaw), yaw, v, 0.0, 0.0, 0.0)
        d = st.step(s, horizon(path, s, 3, 0.2))
        xf += v * math.cos(yaw + d) * dt
        yf += v * math.sin(yaw + d) * dt
        yaw += v * math.sin(d) / L * dt
    assert yf == pytest.approx(0.05 * math.exp(-k * t_end), rel=0.02)


def test_stanley_yaw_damping_term_sign():
    st = Stanley(k_gain=1.0, cg_to_front_m=1.2, yaw_damping_gain_s=0.5)
    s = VehicleState(48.8, 0.0, 0.0, 10.0, 0.0, 0.2, 0.0)  # yawing left on a straight path
    assert st.step(s, ref(straight(), s)) == pytest.approx(-0.1, abs=1e-9)


def test_outputs_are_saturated_and_params_validated():
    s = VehicleState(50.0, 4.0, 0.0, 5.0, 0.0, 0.0, 0.0)  # path inside the 5 m look-ahead circle
    assert PurePursuit(2.7, steer_max_rad=0.3).step(s, ref(straight(), s)) == pytest.approx(-0.3)
    assert Stanley(5.0, steer_max_rad=0.3).step(s, ref(straight(), s)) == pytest.approx(-0.3)
    with pytest.raises(UsageError):
        PurePursuit(0.0)
    with pytest.raises(UsageError):
        Stanley(k_gain=-1.0)


def test_stanley_linear_loop_is_unstable_at_speed_without_yaw_damping():
    """Thrun's law (k_yaw = 0) with the 80 ms steering lag sampled at 0.05 s: on the nearly
    neutral textbook sedan the linear closed loop loses stability above ≈ 23 m/s — what the
    motorway runs showed; the understeering default sedan stays stable, the oversteering
    rear-biased car goes unstable from ≈ 27.5 m/s."""
    p = vehicles.bicycle_params(vehicles.preset("textbook_sedan"))
    assert stanley_spectral_radius(p, 15.0, 0.05, yaw_damping_gain_s=0.0) < 1.0
    assert stanley_spectral_radius(p, 30.0, 0.05, yaw_damping_gain_s=0.0) > 1.0
    rwd = vehicles.bicycle_params(vehicles.preset("rwd_rear_biased"))
    assert stanley_spectral_radius(rwd, 25.0, 0.05, yaw_damping_gain_s=0.0) < 1.0
    assert stanley_spectral_radius(rwd, 30.0, 0.05, yaw_damping_gain_s=0.0) > 1.0
    sedan = vehicles.bicycle_params(vehicles.preset("d_class_sedan"))
    assert max(stanley_spectral_radius(sedan, v, 0.05, yaw_damping_gain_s=0.0) for v in (20.0, 30.0, 40.0)) < 1.0
    # without the actuator lag and in continuous time the kinematic law is stable at any speed:
    # the lag and the hold are what destabilise it
    no_lag = dataclasses.replace(p, steer_lag_s=0.0)
    assert stanley_spectral_radius(no_lag, 30.0, 1e-3, yaw_damping_gain_s=0.0) < 1.0


@pytest.mark.parametrize("name", vehicles.PRESET_NAMES)
def test_stanley_default_gains_are_stable_for_every_preset_and_speed(name):
    p = vehicles.bicycle_params(vehicles.preset(name))
    radii = [stanley_spectral_radius(p, v, 0.05) for v in np.linspace(3.0, 40.0, 38)]
    assert max(radii) < 0.97
    # and the chosen gain is near the minimax one (within 0.02 of the best on a grid)
    best = min(max(stanley_spectral_radius(p, v, 0.05, yaw_damping_gain_s=k) for v in np.linspace(3.0, 40.0, 38))
               for k in np.arange(0.0, 0.31, 0.02))
    assert max(radii) < best + 0.02
    assert Stanley().yaw_damping_gain_s == DEFAULT_YAW_DAMPING_S


def test_stanley_spectral_radius_matches_a_simulation():
    """The analysis is the loop: simulate the same sampled linear system and compare the
    per-step decay of the error with the spectral radius."""
    p = vehicles.bicycle_params(vehicles.preset("d_class_sedan"))
    v, dt = 25.0, 0.05
    rho = stanley_spectral_radius(p, v, dt)
    m, iz, a, b = p.mass_kg, p.yaw_inertia_kgm2, p.cg_to_front_m, p.cg_to_rear_m
    cf, cr, tau = p.cornering_stiffness_front_npr, p.cornering_stiffness_rear_npr, p.steer_lag_s
    st = Stanley(cg_to_front_m=a, steer_max_rad=10.0)
    path = straight()
    x = np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])  # X, e_y, psi, vy, r, delta
    h = 1e-3
    norms = []
    for _ in range(200):
        s = VehicleState(x[0], x[1], x[2], v, x[3], x[4], x[5])
        u = st.step(s, horizon(path, s, 3, 0.2))
        for _ in range(int(round(dt / h))):  # Euler at 1 ms, command held (zero-order hold)
            _, y, psi, vy, r, d = x
            ff = cf * (d - (vy + a * r) / v)
            fr = cr * (b * r - vy) / v
            x = x + h * np.array([v * math.cos(psi) - vy * math.sin(psi), v * math.sin(psi) + vy * math.cos(psi),
                                  r, -v * r + (ff + fr) / m, (a * ff - b * fr) / iz, (u - d) / tau])
        norms.append(abs(x[1]) + abs(x[2]) * 10.0)
    rate = (norms[-1] / norms[99]) ** (1.0 / 100.0)
    assert rate == pytest.approx(rho, abs=0.01)
