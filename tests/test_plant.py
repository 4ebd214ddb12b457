"""Tests of predcomp.vehicle.plant and predcomp.vehicle.vehicles: physics against theory, numerics, guard."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from predcomp.errors import UsageError
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.plant import (
    IALPHA,
    IKAPPA,
    IOMEGA,
    ISTEER,
    IVX,
    IVY,
    IX,
    IY,
    IYAW,
    IYAWRATE,
    N_STATE,
    OUTPUT_NAMES,
    STATE_NAMES,
    Plant,
    initial_state,
)
from predcomp.vehicle.vehicles import PRESET_NAMES, bicycle_params, describe, preset

SEDAN = preset("d_class_sedan")


def _run(plant: Plant, x: np.ndarray, steer, speed, duration_s: float, dt_s: float = 0.05):
    """Step the plant with steer(t) / speed(t); returns final state, last result, all results."""
    results = []
    for k in range(int(round(duration_s / dt_s))):
        t = k * dt_s
        r = plant.step(x, steer(t), speed(t), dt_s)
        results.append(r)
        x = r.state
    return x, results


# ------------------------------------------------------------------ vehicles


def test_presets_exist_and_default_is_the_sedan():
    assert PRESET_NAMES[0] == "d_class_sedan"
    assert {"d_class_sedan", "compact_car", "suv"} <= set(PRESET_NAMES)
    for name in PRESET_NAMES:
        v = preset(name)
        assert v.name == name
        assert len(v.source) > 80  # a real citation, not a placeholder
        info = describe(v)
        assert info["derived"]["axle_cornering_stiffness_front_npr"] > 0


def test_unknown_preset_suggests():
    with pytest.raises(UsageError, match="did you mean 'd_class_sedan'"):
        preset("d_class_sedn")
    assert preset("compact-car").name == "compact_car"


def test_bicycle_params_are_the_tyre_slope_at_static_load():
    textbook = bicycle_params(preset("textbook_sedan"))
    # the textbook preset is built to reproduce the source's per-tyre stiffnesses 66900 / 62700 N/rad
    assert textbook.cornering_stiffness_front_npr == pytest.approx(2 * 66900.0, rel=1e-9)
    assert textbook.cornering_stiffness_rear_npr == pytest.approx(2 * 62700.0, rel=1e-9)
    # the published-tyre presets: K_y / Fz = 21.92 /rad at the nominal (mean static) wheel load
    tyre = SEDAN.tyre
    assert tyre.cornering_stiffness_npr(tyre.nominal_load_n) == pytest.approx(21.92 * tyre.nominal_load_n, rel=1e-12)
    # slope of the tyre model itself (finite difference) at the static wheel load
    from predcomp.vehicle.tire import tyre_forces

    bp = bicycle_params(SEDAN)
    assert bp.steer_lag_s == SEDAN.steer_lag_s
    for axle, fz_axle, compliance, sign in ((0, SEDAN.static_axle_loads_n[0], SEDAN.compliance_steer_front_rad_per_n, 1),
                                            (1, SEDAN.static_axle_loads_n[1], SEDAN.compliance_steer_rear_rad_per_n, -1)):
        _, fy = tyre_forces(tyre, 0.0, np.array([-1e-7, 1e-7]), fz_axle / 2)
        c_tyres = 2 * (fy[1] - fy[0]) / 2e-7
        # compliance steer A: the axle is seen through C / (1 + C A) (front) or C / (1 - C A) (rear)
        expected = c_tyres / (1 + sign * c_tyres * compliance)
        got = (bp.cornering_stiffness_front_npr, bp.cornering_stiffness_rear_npr)[axle]
        assert got == pytest.approx(expected, rel=1e-6)
        assert compliance > 0 and abs(got / c_tyres - 1) > 0.02  # the compliance really acts


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_linear_steady_yaw_rate_matches_the_bicycle_model(name):
    """Steady yaw gain of a 0.3 deg step at 20 m/s vs V / (L + K V^2) of `bicycle_params` (compliance included).

    Measured -0.5 to -1.0 % (the plant's small lateral load transfer with load-degressive tyres).
    """
    from predcomp.vehicle.openloop import step_steer

    v = preset(name)
    bp = bicycle_params(v)
    df = step_steer(v, 20.0, math.radians(0.3), duration_s=6.0)
    r_ss, d_ss = df["yaw_rate_radps"].iloc[-50:].mean(), df["steer_rad"].iloc[-50:].mean()
    theory = 20.0 * d_ss / (bp.wheelbase_m + bp.understeer_gradient_s2pm * 20.0 ** 2)
    assert r_ss / theory - 1 == pytest.approx(-0.0075, abs=0.004)


def test_state_layout():
    assert len(STATE_NAMES) == N_STATE == len(set(STATE_NAMES))
    assert STATE_NAMES[:6] == ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps")
    assert STATE_NAMES[IOMEGA] == "omega_fl_radps" and STATE_NAMES[ISTEER] == "steer_rad"
    for key in ("lat_accel_mps2", "long_accel_mps2", "slip_ratio_fl", "slip_angle_rr_rad", "fz_fr_n"):
        assert key in OUTPUT_NAMES


# ------------------------------------------------------------------ physics vs theory


@pytest.mark.parametrize("name", PRESET_NAMES)
@pytest.mark.parametrize("speed", [10.0, 20.0, 30.0])
def test_linear_range_yaw_rate_gain_matches_bicycle_theory(name, speed):
    """r/delta = vx / (L + K vx^2), Gillespie 1992 eq. 6-15, with the preset's own stiffnesses."""
    v = preset(name)
    bp: BicycleParams = bicycle_params(v)
    plant = Plant(v)
    # small steer: about 1 m/s^2 lateral acceleration
    k_us = bp.understeer_gradient_s2pm
    delta = 1.0 * (bp.wheelbase_m + k_us * speed**2) / speed**2
    x, res = _run(plant, plant.initial_state(0, 0, 0, speed), lambda t: delta, lambda t: speed, 6.0)
    assert res[-1].ok
    vx = x[IVX]
    gain_plant = x[IYAWRATE] / x[ISTEER]
    gain_theory = vx / (bp.wheelbase_m + k_us * vx**2)
    assert gain_plant == pytest.approx(gain_theory, rel=0.05)
    # and it is steady
    assert abs(res[-1].state[IYAWRATE] - res[-11].state[IYAWRATE]) < 1e-3 * abs(x[IYAWRATE])


def test_lateral_relaxation_does_not_change_steady_state():
    speed, delta = 20.0, 0.01
    out = []
    rigid = dataclasses.replace(SEDAN, compliance_steer_front_deg_per_kn=0.0, compliance_steer_rear_deg_per_kn=0.0)
    for sigma in (0.0, 0.4, 1.0):
        v = dataclasses.replace(rigid, tyre=dataclasses.replace(rigid.tyre, relaxation_length_lat_m=sigma))
        plant = Plant(v)
        x, _ = _run(plant, plant.initial_state(0, 0, 0, speed), lambda t: delta, lambda t: speed, 5.0)
        out.append(x[IYAWRATE])
    assert out[1] == pytest.approx(out[0], rel=2e-3)
    assert out[2] == pytest.approx(out[0], rel=2e-3)


def test_straight_running_stays_straight_and_steady():
    for name in PRESET_NAMES:
        plant = Plant(preset(name))
        x0 = plant.initial_state(3.0, -2.0, 0.0, 25.0)
        x, res = _run(plant, x0, lambda t: 0.0, lambda t: 25.0, 5.0)
        assert all(r.ok for r in res)
        assert x[IY] == -2.0 and x[IYAW] == 0.0 and x[IVY] == 0.0 and x[IYAWRATE] == 0.0
        assert x[IVX] == pytest.approx(25.0, abs=0.01)  # initial_state is steady running
        assert x[IX] == pytest.approx(3.0 + 25.0 * 5.0, abs=0.05)


def test_steady_running_initial_state_has_small_derivative():
    plant = Plant(SEDAN)
    x0 = plant.initial_state(0, 0, 0, 30.0)
    out = plant.evaluate(x0, 0.0, 30.0)
    assert abs(out["long_accel_mps2"]) < 0.01
    assert out["lat_accel_mps2"] == 0.0


def test_mirror_symmetry():
    plant = Plant(SEDAN)
    x0 = plant.initial_state(0, 0, 0, 20.0)

    def steer(sign):
        return lambda t: sign * (0.05 if 0.5 <= t < 2.0 else -0.03 if t >= 2.0 else 0.0)

    xp, rp = _run(plant, x0, steer(+1), lambda t: 20.0, 4.0)
    xm, rm = _run(plant, x0, steer(-1), lambda t: 20.0, 4.0)
    assert abs(xp[IY]) > 1.0
    scale = np.abs(xp) + 1.0
    for i, sign in ((IX, 1), (IY, -1), (IYAW, -1), (IVX, 1), (IVY, -1), (IYAWRATE, -1), (ISTEER, -1)):
        assert abs(xm[i] - sign * xp[i]) <= 1e-9 * scale[i]
    for w, wm in (("fl", "fr"), ("rl", "rr")):
        assert rm[-1].outputs[f"fz_{w}_n"] == pytest.approx(rp[-1].outputs[f"fz_{wm}_n"], rel=1e-9)
        assert rm[-1].outputs[f"fy_{w}_n"] == pytest.approx(-rp[-1].outputs[f"fy_{wm}_n"], rel=1e-9)


def test_load_transfer_direction_and_totals():
    plant = Plant(SEDAN)
    x, res = _run(plant, plant.initial_state(0, 0, 0, 20.0), lambda t: 0.04, lambda t: 20.0, 4.0)
    o = res[-1].outputs
    # left turn: lateral acceleration to the left loads the right (outer) wheels
    assert o["lat_accel_mps2"] > 3.0
    assert o["fz_fr_n"] > o["fz_fl_n"] and o["fz_rr_n"] > o["fz_rl_n"]
    total = sum(o[f"fz_{w}_n"] for w in ("fl", "fr", "rl", "rr"))
    assert total == pytest.approx(SEDAN.mass_kg * 9.81, rel=1e-9)
    # transfer at steady state: m ay h, split over the tracks (ay lagged state has settled)
    dfz = (o["fz_fr_n"] - o["fz_fl_n"]) / 2 * SEDAN.track_front_m + (o["fz_rr_n"] - o["fz_rl_n"]) / 2 * SEDAN.track_rear_m
    assert dfz == pytest.approx(SEDAN.mass_kg * o["lat_accel_mps2"] * SEDAN.cg_height_m, rel=0.01)


def test_braking_to_standstill_and_reacceleration():
    plant = Plant(SEDAN)

    def target(t):
        return 20.0 if t < 1.0 else 0.0 if t < 12.0 else 15.0

    x, res = _run(plant, plant.initial_state(0, 0, 0, 20.0), lambda t: 0.0, target, 30.0)
    vx = np.array([r.state[IVX] for r in res])
    t = np.arange(1, len(res) + 1) * 0.05
    assert all(r.ok for r in res)
    assert np.all(np.isfinite([r.state for r in res]))
    stopped = vx[(t > 10.0) & (t < 12.0)]
    assert np.all(np.abs(stopped) < 0.01)  # stands still, does not creep or roll back
    assert vx.min() > -0.01
    # deceleration bounded by the controller limit (and tyres)
    assert np.diff(vx).min() / 0.05 > -SEDAN.max_decel_mps2 - 0.5
    assert vx[-1] == pytest.approx(15.0, abs=0.5)


@pytest.mark.parametrize("speed0", [0.0, 1e-3, 0.3])
def test_zero_and_near_zero_speed_starts_stay_finite(speed0):
    plant = Plant(preset("compact_car"))  # front drive: full lock under power does not spin it
    x0 = plant.initial_state(0, 0, 0, speed0)
    # full lock, standing start to 10 m/s
    x, res = _run(plant, x0, lambda t: 0.5, lambda t: 10.0, 8.0)
    assert all(r.ok for r in res), [r.reason for r in res if not r.ok][:1]
    states = np.array([r.state for r in res])
    assert np.all(np.isfinite(states))
    assert x[IVX] > 3.0
    for r in res:
        assert all(math.isfinite(val) for val in r.outputs.values())
    # standing still with a zero target stays still
    x, res = _run(plant, x0, lambda t: 0.2, lambda t: 0.0, 3.0)
    assert np.all(np.isfinite(x)) and abs(x[IVX]) < 0.35 and abs(x[IY]) < 0.2


# ------------------------------------------------------------------ actuator


def test_steering_rate_and_angle_limits():
    plant = Plant(SEDAN)
    x, res = _run(plant, plant.initial_state(0, 0, 0, 10.0), lambda t: 2.0, lambda t: 10.0, 3.0, dt_s=0.01)
    steer = np.array([0.0] + [r.state[ISTEER] for r in res])
    assert np.max(np.diff(steer)) / 0.01 <= SEDAN.steer_rate_max_radps * (1 + 1e-9)
    assert np.max(np.diff(steer)) / 0.01 > 0.9 * SEDAN.steer_rate_max_radps
    assert steer.max() <= SEDAN.steer_max_rad + 1e-9
    assert steer[-1] == pytest.approx(SEDAN.steer_max_rad, abs=1e-3)


def test_steering_first_order_lag():
    plant = Plant(SEDAN)
    small = 0.01  # well inside the rate limit: pure first-order lag
    x, res = _run(plant, plant.initial_state(0, 0, 0, 10.0), lambda t: small, lambda t: 10.0, 0.4, dt_s=0.01)
    for k in (4, 8, 16, 32):
        t = (k + 1) * 0.01
        assert res[k].state[ISTEER] == pytest.approx(small * (1 - math.exp(-t / SEDAN.steer_lag_s)), rel=1e-6)


def test_transport_delay_shifts_the_response():
    delay = 0.1
    vd = dataclasses.replace(SEDAN, steer_delay_s=delay)
    dt = 0.01

    def steer(t):
        return 0.02 if t >= 0.2 else 0.0

    _, r0 = _run(Plant(SEDAN), initial_state(SEDAN, 0, 0, 0, 15.0), steer, lambda t: 15.0, 1.5, dt)
    _, r1 = _run(Plant(vd), initial_state(vd, 0, 0, 0, 15.0), steer, lambda t: 15.0, 1.5, dt)
    s0 = np.array([r.state[ISTEER] for r in r0])
    s1 = np.array([r.state[ISTEER] for r in r1])
    shift = int(round(delay / dt))
    assert np.all(s1[: 20 + shift] == 0.0)
    np.testing.assert_allclose(s1[shift:], s0[:-shift], atol=1e-12)


# ------------------------------------------------------------------ numerics


def test_rk4_convergence_order():
    """Error vs a fine reference shrinks ~16x per halving of the substep (smooth regime)."""
    dt = 0.4
    errs = []
    ref = None
    for h in (1.25e-4, 1e-3, 2e-3, 4e-3):
        plant = Plant(SEDAN, substep_s=h)
        x = plant.initial_state(0, 0, 0, 20.0)
        for _ in range(2):
            x = plant.step(x, 0.02, 20.0, dt).state
        core = x[[IX, IY, IYAW, IVX, IVY, IYAWRATE, ISTEER, IOMEGA, IKAPPA, IALPHA]]
        if ref is None:
            ref = core
        else:
            errs.append(np.max(np.abs(core - ref) / (np.abs(ref) + 1e-3)))
    orders = [math.log2(errs[i + 1] / errs[i]) for i in range(2)]
    assert all(3.5 < o < 4.6 for o in orders), (errs, orders)


def test_same_input_twice_is_bitwise_identical():
    seq = [(0.03 * math.sin(0.3 * k), 20.0 - 0.1 * k) for k in range(60)]

    def run_once():
        plant = Plant(SEDAN)
        x = plant.initial_state(0, 0, 0, 20.0)
        states, outs = [], []
        for s, v in seq:
            r = plant.step(x, s, v, 0.05)
            x = r.state
            states.append(x.copy())
            outs.append(r.outputs)
        return np.array(states), outs

    s1, o1 = run_once()
    s2, o2 = run_once()
    assert np.array_equal(s1, s2)
    assert o1 == o2


def test_step_does_not_modify_its_input():
    plant = Plant(SEDAN)
    x = plant.initial_state(0, 0, 0, 20.0)
    keep = x.copy()
    plant.step(x, 0.05, 20.0, 0.05)
    assert np.array_equal(x, keep)


# ------------------------------------------------------------------ guard


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_command_is_refused_not_propagated(bad):
    plant = Plant(SEDAN)
    x = plant.initial_state(0, 0, 0, 20.0)
    r = plant.step(x, bad, 20.0, 0.05)
    assert not r.ok and "non-finite" in r.reason
    assert np.array_equal(r.state, x)
    assert all(math.isfinite(v) for v in r.outputs.values())
    r = plant.step(x, 0.0, bad, 0.05)
    assert not r.ok and np.array_equal(r.state, x)


def test_guard_returns_last_finite_state_on_spin():
    plant = Plant(SEDAN)
    x = plant.initial_state(0, 0, 0, 20.0)
    x[IYAWRATE] = 5.0  # beyond the 3 rad/s bound after the first substep
    r = plant.step(x, 0.0, 20.0, 0.05)
    assert not r.ok and "yaw rate" in r.reason
    assert np.all(np.isfinite(r.state))
    assert np.array_equal(r.state[:6], x[:6])


def test_physical_spin_out_ends_with_a_reason():
    # the oversteer-prone preset, snow (mu = 0.3), 30 m/s, 0.2 rad sine steer: the rear lets go
    from predcomp.vehicle.openloop import sine_steer

    df = sine_steer(preset("rwd_rear_biased"), 30.0, 0.2, freq_hz=0.5, mu=0.3)
    assert df.attrs["ok"] is False
    assert "spin-out" in df.attrs["reason"]
    assert np.all(np.isfinite(df.to_numpy()))


def test_invalid_arguments():
    with pytest.raises(ValueError, match="mu"):
        Plant(SEDAN, mu=0.0)
    with pytest.raises(ValueError, match="substep_s"):
        Plant(SEDAN, substep_s=0.0)
    plant = Plant(SEDAN)
    with pytest.raises(ValueError, match="shape"):
        plant.step(np.zeros(5), 0.0, 0.0, 0.05)
    with pytest.raises(ValueError, match="dt_s"):
        plant.step(plant.initial_state(0, 0, 0, 1.0), 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="speed_mps"):
        initial_state(SEDAN, 0, 0, 0, -1.0)
    with pytest.raises(ValueError, match="mass_kg"):
        dataclasses.replace(SEDAN, mass_kg=-1.0)


def test_front_bumper_position():
    from predcomp.vehicle.plant import front_bumper_xy

    x = initial_state(SEDAN, 10.0, 5.0, math.pi / 2, 0.0)
    bx, by = front_bumper_xy(SEDAN, x)
    assert bx == pytest.approx(10.0, abs=1e-12)
    assert by == pytest.approx(5.0 + SEDAN.cg_to_front_m + SEDAN.front_overhang_m)


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    steers=st.lists(st.floats(-0.7, 0.7), min_size=4, max_size=4),
    speeds=st.lists(st.floats(0.0, 45.0), min_size=4, max_size=4),
    speed0=st.floats(0.0, 45.0),
    mu=st.floats(0.1, 1.2),
)
def test_random_commands_never_produce_non_finite_state(steers, speeds, speed0, mu):
    """Any bounded command sequence either runs or stops with a reason; never NaN."""
    plant = Plant(SEDAN, mu=mu)
    x = plant.initial_state(0, 0, 0, speed0)
    for s, v in zip(steers, speeds):
        for _ in range(10):  # 0.5 s per command
            r = plant.step(x, s, v, 0.05)
            assert np.all(np.isfinite(r.state))
            assert all(math.isfinite(val) for val in r.outputs.values())
            if not r.ok:
                assert r.reason != "ok"
                return
            x = r.state
