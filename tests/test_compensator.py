"""Compensator: model gain vs bicycle theory, saturation, PID, gating, injection; the
compensated stacks in the loop (bit-equality with the MPC at Kp = 0, features online =
offline, MPC memory = its own output). No SUMO: the ego driver runs on its own."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from predcomp.control.compensator import (
    FeedforwardCompensator,
    FeedforwardSettings,
    gate_weight,
    injection,
    lateral_accel_gain,
    model_gain,
    shrink_estimate,
)
from predcomp.errors import UsageError
from predcomp.learning.elm import Standardiser
from predcomp.learning.estimators import LinearRegressor, make_model
from predcomp.learning.features import FEATURE_SETS, TARGETS, trace_features
from predcomp.scenario import load_scenario
from predcomp.sim.driver import make_driver
from predcomp.sim.records import TIMING_COLUMNS
from predcomp.vehicle.bicycle import BicycleParams

REPO = Path(__file__).resolve().parents[1]
HALF = REPO / "scenarios" / "paper_dlc_half_75kmh.toml"
CAR = BicycleParams(mass_kg=1500.0, yaw_inertia_kgm2=2500.0, cg_to_front_m=1.2, cg_to_rear_m=1.5,
                    cornering_stiffness_front_npr=1.2e5, cornering_stiffness_rear_npr=1.4e5)


def steady_state_ay(p: BicycleParams, vx: float, delta: float) -> float:
    """Independent reference: solve the linear bicycle's steady state (Rajamani 2012
    eq. 2.31, dvy = dr = 0) for vy, r, then a_y = vx r."""
    m, iz, a, b, cf, cr = (p.mass_kg, p.yaw_inertia_kgm2, p.cg_to_front_m, p.cg_to_rear_m,
                           p.cornering_stiffness_front_npr, p.cornering_stiffness_rear_npr)
    A = np.array([[-(cf + cr) / (m * vx), -vx + (b * cr - a * cf) / (m * vx)],
                  [(b * cr - a * cf) / (iz * vx), -(a * a * cf + b * b * cr) / (iz * vx)]])
    B = np.array([cf / m, a * cf / iz])
    vy, r = np.linalg.solve(A, -B * delta)
    return vx * r


@pytest.mark.parametrize("vx", [10.0, 20.8333, 30.0])
def test_lateral_gain_matches_the_bicycle_steady_state(vx):
    assert lateral_accel_gain(CAR, vx) == pytest.approx(steady_state_ay(CAR, vx, 0.01) / 0.01, rel=1e-9)


def test_model_gain_cancels_a_one_step_error_and_is_negative():
    dt, vx, e = 0.05, 20.8333, 0.004
    kp = model_gain(CAR, vx, dt)
    assert kp < 0
    # constant a_y = G u_c over T moves the car 0.5 a_y T^2: exactly -e
    assert 0.5 * lateral_accel_gain(CAR, vx) * (kp * e) * dt ** 2 == pytest.approx(-e, rel=1e-12)
    assert model_gain(CAR, 0.0, dt) == model_gain(CAR, 3.0, dt)  # speed floor, finite
    with pytest.raises(UsageError):
        model_gain(CAR, vx, 0.0)


@settings(max_examples=50, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(-1e3, 1e3), st.floats(1e-4, 0.1))
def test_feedforward_is_saturated(e, kp, limit):
    comp = FeedforwardCompensator(FeedforwardSettings(limit_rad=limit, ki_rad_per_ms=50.0,
                                                      kd_rad_s_per_m=1.0), 0.05)
    for _ in range(5):
        u = comp.step(e, kp)
        assert abs(u) <= limit


def test_p_and_pid_values_and_no_windup():
    p = FeedforwardCompensator(FeedforwardSettings(limit_rad=1.0), 0.05)
    assert p.step(0.0, -7.0) == 0.0
    assert p.step(0.01, -7.0) == pytest.approx(-0.07)
    assert p.step(math.nan, -7.0) == 0.0
    pid = FeedforwardCompensator(FeedforwardSettings(limit_rad=0.01, ki_rad_per_ms=10.0), 0.05)
    for _ in range(1000):
        u = pid.step(0.1, 0.0)  # integral alone would grow without bound
    assert u == pytest.approx(0.01)
    assert pid._integral * 10.0 <= 0.01 + 10.0 * 0.1 * 0.05  # stopped growing at the limit
    assert pid.step(-0.1, 0.0) < 0.01  # unwinds at once
    d = FeedforwardCompensator(FeedforwardSettings(limit_rad=1.0, kd_rad_s_per_m=0.5), 0.05)
    d.step(0.0, 0.0)
    assert d.step(0.01, 0.0) == pytest.approx(0.5 * 0.01 / 0.05)


def test_gate_weight_fades_outside_the_envelope():
    assert gate_weight(0.0) == 1.0
    assert gate_weight(0.5) == pytest.approx(0.5)
    assert gate_weight(3.0) == 0.0
    assert gate_weight(math.nan) == 0.0


def test_injection_scales_every_component():
    e = {"pred_err_lat_m": 0.01, "pred_err_yaw_rad": 0.002, "pred_err_vy_mps": 0.05,
         "pred_err_yaw_rate_radps": -0.03}
    d = injection(e, 0.5)
    assert (d.lateral_m, d.heading_rad, d.vy_mps, d.yaw_rate_radps) == (0.005, 0.001, 0.025, -0.015)
    assert injection({}, 0.5).lateral_m == 0.0
    with pytest.raises(UsageError):
        injection(e, 1.5)


def constant_model(value: float, feature_set: str = "paper", spread: float = 1e6):
    """A 'linear' estimator predicting the constant ``value`` for every target, with a
    training envelope ``spread`` wide around zero."""
    names = FEATURE_SETS[feature_set]
    xs = Standardiser(np.zeros(len(names)), np.ones(len(names)))
    ys = Standardiser(np.zeros(len(TARGETS)), np.ones(len(TARGETS)))
    reg = LinearRegressor(np.zeros((len(names), len(TARGETS))), np.full(len(TARGETS), value), 0.0)
    x = np.array([np.full(len(names), -spread), np.full(len(names), spread)])
    return make_model("elm", feature_set, names, TARGETS, xs, ys, reg, x, {})


def drive(scenario, controller, steps=120, estimators=None):
    driver = make_driver(scenario, controller, estimators=estimators)
    rows = []
    for _ in range(steps):
        row, outcome = driver.step()
        rows.append(row)
        assert outcome is None
    import pandas as pd

    return pd.DataFrame(rows), driver


def comparable(df):
    return df.drop(columns=[*TIMING_COLUMNS, "pred_err_hat_m", "comp_gate"])


def test_mpc_elm_with_kp_zero_equals_mpc_bit_for_bit():
    sc = load_scenario(HALF)
    sc0 = dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, kp=0.0))
    base, _ = drive(sc, "mpc")
    comp, _ = drive(sc0, "mpc+elm", estimators={"elm": constant_model(0.01)})
    assert comp["pred_err_hat_m"].abs().max() == pytest.approx(0.01)  # the estimate was there
    assert (comp["steer_comp_rad"] == 0.0).all()
    assert comparable(base).equals(comparable(comp))


def test_zero_estimate_gives_exactly_the_mpc_output():
    sc = load_scenario(HALF)
    base, _ = drive(sc, "mpc", steps=80)
    comp, _ = drive(sc, "mpc+elm", steps=80, estimators={"elm": constant_model(0.0)})
    assert np.array_equal(comp["steer_cmd_rad"], comp["steer_mpc_rad"])
    assert comparable(base).equals(comparable(comp))


def test_compensation_acts_and_mpc_memory_keeps_its_own_output():
    sc = load_scenario(HALF)
    df, driver = drive(sc, "mpc+oracle", steps=100)
    comp = df["steer_comp_rad"].to_numpy()
    assert np.abs(comp).max() > 1e-4 and np.abs(comp).max() <= sc.compensator.limit_rad
    # stop on a step where the compensation acts: the MPC's memory is its own output, not the command
    last_active = int(np.nonzero(comp)[0][-1])
    df_k, driver_k = drive(sc, "mpc+oracle", steps=last_active + 1)
    assert df_k["steer_mpc_rad"].iloc[-1] != df_k["steer_cmd_rad"].iloc[-1]
    assert driver_k.controller.mpc.previous_input_rad == df_k["steer_mpc_rad"].iloc[-1]
    # the oracle's estimate is the error that then happened (same plant, same command u_m)
    hat, true = df["pred_err_hat_m"].to_numpy(), df["pred_err_lat_m"].to_numpy()
    assert np.corrcoef(hat[10:], true[10:])[0, 1] > 0.9


def test_gating_counts_steps_outside_the_envelope():
    sc = load_scenario(HALF)
    narrow = constant_model(0.01, spread=1e-9)  # every real state is outside
    df, driver = drive(sc, "mpc+elm", steps=40, estimators={"elm": narrow})
    assert driver.controller.gated_steps == 40
    assert (df["comp_gate"] == 0.0).all() and (df["steer_comp_rad"] == 0.0).all()


def test_online_features_equal_the_offline_features_of_the_trace():
    sc = load_scenario(HALF)
    seen = []
    model = constant_model(0.0, "invariant")
    driver = make_driver(sc, "mpc+linear", estimators={"linear": dataclasses.replace(model, kind="linear")})
    stack = driver.controller
    original = stack.observe

    def spy(ctx):
        seen.append(dict(ctx.inputs))
        original(ctx)

    stack.observe = spy
    rows = [driver.step()[0] for _ in range(90)]
    import pandas as pd

    trace = pd.DataFrame(rows)
    for fs, names in FEATURE_SETS.items():
        offline = trace_features(trace, names)
        online = np.array([[s[n] for n in names] for s in seen], dtype=float)
        assert np.array_equal(offline, online), fs


def test_compensated_stack_without_model_is_a_usage_error():
    sc = load_scenario(HALF)
    with pytest.raises(UsageError, match="needs a trained elm model"):
        make_driver(sc, "mpc+elm")


def _one_step_case():
    from predcomp.control.controllers import make_controller
    from predcomp.vehicle.vehicles import bicycle_params

    sc = load_scenario(HALF)
    driver = make_driver(sc, "mpc")
    for _ in range(70):  # into the first lane change: lateral acceleration, curvature
        driver.step()
    from predcomp.sim.driver import _state_of

    state = _state_of(driver.state)
    ref, _ = driver.course.horizon(state, driver.s_m, sc.mpc.horizon_steps, sc.control_period_s)
    ideal = make_controller("mpc-ideal", bicycle_params(sc.ego.vehicle_params), sc.mismatch, sc.mpc)
    return driver, state, ref, ideal


def test_qp_reference_is_the_mpc_own_prediction_and_model_reference_is_exact():
    from predcomp.control.controllers import model_one_step
    from predcomp.control.prediction_model import prediction_error

    driver, state, ref, ideal = _one_step_case()
    r = ideal.mpc.step(state, ref)
    qp = model_one_step(ideal.mpc, state, ref, r.steer_rad, "qp")
    assert np.allclose(prediction_error(qp, r.predicted_next), 0.0, atol=1e-12)
    exact = model_one_step(ideal.mpc, state, ref, r.steer_rad, "model")
    # independent reference: integrate the same linear model finely (RK4, 200 sub-steps)
    from predcomp.control.prediction_model import continuous_model

    e_psi0 = (ref.heading_error_rad + math.pi) % (2 * math.pi) - math.pi
    Ac, Bc, Ec = continuous_model(ideal.mpc.params, state, lag=True, path_heading_error_rad=e_psi0,
                                  lateral_error_m=ref.lateral_error_m,
                                  curvature0_1pm=float(ref.curvature_1pm[0]), min_speed_mps=1.0)
    w = np.array([1.0, float(ref.curvature_1pm[0])])
    z = np.array([0, 0, 0, ref.lateral_error_m, e_psi0, state.vy_mps, state.yaw_rate_radps, state.steer_rad])
    f = lambda z_: Ac @ z_ + Bc * r.steer_rad + Ec @ w  # noqa: E731
    h = 0.05 / 200
    for _ in range(200):
        k1 = f(z); k2 = f(z + h / 2 * k1); k3 = f(z + h / 2 * k2); k4 = f(z + h * k3)  # noqa: E702
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert exact.y_m - state.y_m == pytest.approx(z[1], abs=1e-9)
    assert exact.yaw_rate_radps == pytest.approx(z[6], abs=1e-9)


def test_euler_reference_error_is_its_truncation_and_the_exact_one_is_not():
    """The Euler step misses 0.5 T^2 a of the step; with the plant's true parameters
    the exact model step's lateral error is a fraction of it (the diagnosis)."""
    from predcomp.control.controllers import error_components, model_one_step

    driver, state, ref, ideal = _one_step_case()
    r = ideal.mpc.step(state, ref)
    x0 = driver.state
    nxt = driver.plant.step(x0, r.steer_rad, state.vx_mps, 0.05)
    from predcomp.sim.driver import _state_of

    actual = _state_of(nxt.state)
    e_qp = error_components(actual, model_one_step(ideal.mpc, state, ref, r.steer_rad, "qp"), ref)
    e_model = error_components(actual, model_one_step(ideal.mpc, state, ref, r.steer_rad, "model"), ref)
    half_at2 = 0.5 * 0.05 ** 2 * nxt.outputs["lat_accel_mps2"]
    assert abs(half_at2) > 1e-3  # the case has lateral acceleration
    assert e_qp["pred_err_lat_m"] == pytest.approx(half_at2, rel=0.3)
    assert abs(e_model["pred_err_lat_m"]) < 0.3 * abs(e_qp["pred_err_lat_m"])


def test_slip_gate_weight_and_utilisation():
    from predcomp.control.compensator import SlipGate, slip_utilisation

    g = SlipGate(1.0, 1.5)
    assert g.weight(0.0) == 1.0 and g.weight(1.0) == 1.0 and g.weight(1.5) == 0.0
    assert g.weight(1.25) == pytest.approx(0.5) and g.weight(math.nan) == 0.0
    with pytest.raises(UsageError):
        SlipGate(1.0, 1.0)
    # pure yaw rate r at vx: alpha_r = b r / vx, alpha_f = -a r / vx
    rho = slip_utilisation(CAR, (0.1, 0.05), 20.0, 0.0, 0.4, 0.0)
    assert rho == pytest.approx(max(1.2 * 0.4 / 20.0 / 0.1, 1.5 * 0.4 / 20.0 / 0.05))


def test_oracle_injection_runs_and_logs_the_model_error():
    sc = load_scenario(HALF)
    sc = dataclasses.replace(sc, duration_s=3.0)
    driver = make_driver(sc, "mpc+oracle-model")
    rows = [driver.step()[0] for _ in range(60)]
    gates = np.array([r["comp_gate"] for r in rows])
    assert np.all((gates >= 0.0) & (gates <= 1.0))
    est = np.array([r["pred_err_hat_m"] for r in rows])
    assert np.isfinite(est).all() and np.abs(est).max() > 0.0


def test_qp_reference_is_the_mpc_own_prediction_at_walking_speed_too():
    # below the MPC's slip-term speed floor the reported prediction must use that floor,
    # as the QP does, or the logged error mixes in a different linearisation
    import dataclasses

    from predcomp.control.controllers import model_one_step
    from predcomp.control.prediction_model import prediction_error

    _, state, ref, ideal = _one_step_case()
    slow = dataclasses.replace(state, vx_mps=2.0)
    assert ideal.mpc.slip_speed_floor_mps > 2.0
    r = ideal.mpc.step(slow, ref)
    qp = model_one_step(ideal.mpc, slow, ref, r.steer_rad, "qp")
    assert np.allclose(prediction_error(qp, r.predicted_next), 0.0, atol=1e-12)


def test_residual_stack_injects_and_never_adds_to_the_command():
    """mpc+elm-residual acts through the MPC's prediction: u_c is 0 at every step, and a zero
    residual gives exactly the MPC alone."""
    sc = load_scenario(HALF)
    base, _ = drive(sc, "mpc", steps=80)
    zero, _ = drive(sc, "mpc+elm-residual", steps=80,
                    estimators={"elm-residual": constant_model(0.0, "invariant")})
    assert comparable(base).equals(comparable(zero))
    acting, _ = drive(sc, "mpc+elm-residual", steps=80,
                      estimators={"elm-residual": constant_model(0.002, "invariant")})
    assert (acting["steer_comp_rad"] == 0.0).all()
    assert np.array_equal(acting["steer_cmd_rad"], acting["steer_mpc_rad"])
    assert np.abs(acting["steer_mpc_rad"] - base["steer_mpc_rad"]).max() > 1e-4  # the injection acts
    # a model file of the stack (an ELM that sees the steering angle) is accepted under "elm";
    # one without the steering angle (the paper's features) is not
    from predcomp.control.controllers import make_controller
    from predcomp.vehicle.vehicles import bicycle_params

    model = bicycle_params(sc.ego.vehicle_params)
    stack = make_controller("mpc+elm-residual", model, sc.mismatch, sc.mpc,
                            estimators={"elm": constant_model(0.0, "invariant")})
    assert "steer_actual_rad" in stack.estimator.feature_names
    with pytest.raises(UsageError, match="needs a trained elm-residual model"):
        make_controller("mpc+elm-residual", model, sc.mismatch, sc.mpc,
                        estimators={"elm": constant_model(0.0, "paper")})


def test_shrink_estimate_is_a_soft_threshold_at_the_heldout_residual():
    floors = {"pred_err_lat_m": 4e-4, "pred_err_yaw_rad": 0.0}
    e = {"pred_err_lat_m": -1e-3, "pred_err_yaw_rad": 2e-5, "pred_err_vy_mps": 0.01}
    out = shrink_estimate(e, floors)
    assert out["pred_err_lat_m"] == pytest.approx(-6e-4)  # |e| - floor, sign kept
    assert out["pred_err_yaw_rad"] == 2e-5 and out["pred_err_vy_mps"] == 0.01  # no floor: unchanged
    assert shrink_estimate({"pred_err_lat_m": 3e-4}, floors)["pred_err_lat_m"] == 0.0  # within the noise
    assert shrink_estimate({"pred_err_lat_m": 1e-3}, floors, scale=2.0)["pred_err_lat_m"] == pytest.approx(2e-4)
    assert shrink_estimate(e, None) is e and shrink_estimate(e, floors, scale=0.0) is e


def test_an_estimate_within_the_estimators_noise_does_not_steer():
    sc = load_scenario(HALF)
    assert sc.compensator.estimate_floor_scale == 0.0  # opt-in
    sc = dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, estimate_floor_scale=1.0))
    quiet = dataclasses.replace(constant_model(0.01), meta={"heldout_rmse": {"pred_err_lat_m": 0.02}})
    df, _ = drive(sc, "mpc+elm", steps=40, estimators={"elm": quiet})
    assert (df["steer_comp_rad"] == 0.0).all()
    assert (df["pred_err_hat_m"] == 0.01).all()  # the trace keeps the estimator's own estimate
    # a floor of 4 mm: the 10 mm estimate acts as 6 mm would without a floor; scale 0: as 10 mm
    partial = dataclasses.replace(constant_model(0.01), meta={"heldout_rmse": {"pred_err_lat_m": 0.004}})
    df, _ = drive(sc, "mpc+elm", steps=30, estimators={"elm": partial})
    six, _ = drive(sc, "mpc+elm", steps=30, estimators={"elm": constant_model(0.006)})
    assert np.abs(df["steer_comp_rad"]).max() > 0
    assert np.array_equal(df["steer_comp_rad"], six["steer_comp_rad"])
    off = dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, estimate_floor_scale=0.0))
    df, _ = drive(off, "mpc+elm", steps=30, estimators={"elm": partial})
    ten, _ = drive(sc, "mpc+elm", steps=30, estimators={"elm": constant_model(0.01)})
    assert np.array_equal(df["steer_comp_rad"], ten["steer_comp_rad"])
