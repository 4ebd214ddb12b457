"""The learned lateral-dynamics residual: its ELM, Jacobian, posterior variance, targets, trust and plan."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from predcomp.control.controllers import DitherStack, make_controller
from predcomp.control.learned_dynamics import (
    LearnedLateral, _elm, _nominal_lateral_next, residual_targets)
from predcomp.control.ltv_mpc import LtvMpc, _nominal_step
from predcomp.control.mpc import MpcConfig
from predcomp.control.prediction_model import _D, _NZ, _R, _VY
from predcomp.errors import UsageError
from predcomp.learning.dynamics import INPUTS, MIRROR, fit_dynamics_residual, source_run
from predcomp.learning.elm import hidden_output
from predcomp.vehicle.bicycle import ModelMismatch, apply_mismatch
from predcomp.vehicle.state import VehicleState
from predcomp.vehicle.vehicles import bicycle_params, preset

CFG = MpcConfig(horizon_steps=35, r_steer_rate=800.0)
SEDAN = preset("d_class_sedan")
MODEL = apply_mismatch(bicycle_params(SEDAN), ModelMismatch(cg_shift_m=0.25, cornering_stiffness_scale=1.3))


def _synthetic(n: int = 600, seed: int = 1):
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(-0.03, 0.03, n), rng.uniform(-0.02, 0.02, n), rng.uniform(-0.05, 0.05, n)])
    y = np.column_stack([0.02 * np.tanh(50 * x[:, 0]) - 0.3 * x[:, 2], 0.01 * np.sin(80 * x[:, 1]) + 20.0 * x[:, 2] ** 3])
    runs = np.array(["a", "b", "c", "d", "a@dagger1", "b@dagger1"])[np.arange(n) % 6]
    return x, y, runs


@pytest.fixture(scope="module")
def fitted():
    x, y, runs = _synthetic()
    return fit_dynamics_residual(x, y, runs, hidden_grid=(20, 40), c_grid=(1.0, 100.0, 1e4)), x, y


def test_the_residual_is_odd_in_the_lateral_states(fitted):
    model = fitted[0]
    x = np.array([[0.01, -0.005, 0.02], [0.0, 0.0, 0.0]])
    assert model.predict(x * MIRROR) == pytest.approx(-model.predict(x), abs=1e-15)
    assert model.predict(x[1]) == pytest.approx(np.zeros(2), abs=1e-15)  # exactly zero driving straight


def test_source_run_strips_the_dagger_suffix_only():
    assert source_run("train_dlc_60kmh@dagger2") == "train_dlc_60kmh"
    assert source_run("a@daggerx") == "a@daggerx" and source_run("plain") == "plain"


def test_a_run_and_its_dagger_copies_are_one_group():
    x, y, _ = _synthetic(60)
    with pytest.raises(UsageError, match="two source runs"):
        fit_dynamics_residual(x, y, np.array(["a", "a@dagger1", "a@dagger2"])[np.arange(60) % 3])


def test_the_fit_learns_a_smooth_residual(fitted):
    model, x, y = fitted
    assert np.all(np.asarray(model.meta["heldout_r2"]) > 0.9)
    assert np.sqrt(np.mean((model.predict(x) - y) ** 2, axis=0)) == pytest.approx(0.0, abs=0.3 * y.std(axis=0).max())


def test_jacobian_matches_finite_differences_and_the_compiled_kernel(fitted):
    model = fitted[0]
    x0 = np.array([0.005, -0.0025, 0.01])
    jac = model.jacobian(x0)
    for i in range(3):
        h = np.zeros(3)
        h[i] = 1e-7
        fd = (model.predict(x0 + h) - model.predict(x0 - h)) / (2 * h[i])
        assert jac[:, i] == pytest.approx(fd, rel=1e-5, abs=1e-8)
    res, jk = np.empty(2), np.empty((2, 3))
    lev = _elm(model.weights, model.biases, model.beta, model.inputs.mean, model.inputs.scale, model.outputs.mean,
               model.outputs.scale, np.linalg.cholesky(model.cov).T, x0, res, jk)
    assert res == pytest.approx(model.predict(x0), rel=1e-10, abs=1e-12)
    assert jk == pytest.approx(jac, rel=1e-10, abs=1e-12)
    # through the Cholesky factor of the inverse of a Gram matrix with C = 1e4: 2.1e-5 apart here
    assert lev == pytest.approx(float(model.leverage(x0)[0]), rel=5e-5)


def test_variance_is_the_ridge_posterior(fitted):
    model, x, _ = fitted
    both = np.r_[x, x * MIRROR]  # the fit sees every row and its mirror image
    h = hidden_output(model.inputs.transform(both), model.weights, model.biases)
    gram = h.T @ h + np.eye(model.n_hidden) / model.c
    assert model.cov @ gram == pytest.approx(np.eye(model.n_hidden), abs=1e-6)
    far = np.array([[0.3, 0.2, 0.4]])  # far outside the data: the posterior widens
    v_in, v_far = model.variance(x[:1]), model.variance(far)
    assert v_in[0] == pytest.approx(model.noise_var * model.outputs.scale ** 2 * (1 + model.leverage(x[:1])[0]))
    assert np.all(v_far > 2 * v_in) and model.weight(far)[0] < 0.5 and model.weight(x[:1])[0] == 1.0


def test_targets_of_a_trace_of_the_nominal_model_are_zero():
    pv = np.array([MODEL.mass_kg, MODEL.yaw_inertia_kgm2, MODEL.cg_to_front_m, MODEL.cg_to_rear_m,
                   MODEL.cornering_stiffness_front_npr, MODEL.cornering_stiffness_rear_npr, MODEL.steer_lag_s])
    rows, vy, r, d = [], 0.0, 0.0, 0.0
    for k in range(40):
        u = 0.03 * math.sin(0.3 * k)
        rows.append({"run": "a", "vx_mps": 20.0, "vy_mps": vy, "yaw_rate_radps": r, "steer_actual_rad": d,
                     "steer_cmd_rad": u})
        vy, r = _nominal_lateral_next(pv, True, 20.0, 20.0, vy, r, d, u, CFG.dt_s)
        d += CFG.dt_s * (u - d) / MODEL.steer_lag_s
    t = residual_targets(pd.DataFrame(rows), MODEL, CFG)
    assert len(t) == 39 and list(t.columns[1:4]) == list(INPUTS)
    assert np.abs(t[["res_vy_mps", "res_yaw_rate_radps"]].to_numpy()).max() < 1e-12
    assert np.abs(t["steer_actual_rad"]).max() > 0.01  # the trace did steer


def _plan(model, z0, ubar):
    n = ubar.size
    lat = LearnedLateral(model, CFG.dt_s)
    mpc = LtvMpc(MODEL, CFG, lat)
    Ad, Bd, hz, zbar = np.zeros((n, _NZ, _NZ)), np.zeros((n, _NZ)), np.zeros((n, _NZ)), np.zeros((n + 1, _NZ))
    lat.plan(np.array(mpc._pvals), True, 20.0, 20.0, 0.0, z0, ubar, np.full(n + 1, 0.005), CFG.dt_s, Ad, Bd, hz, zbar)
    return Ad, Bd, hz, zbar, np.array(mpc._pvals), lat


def test_plan_linearisation_matches_finite_differences(fitted):
    model = dataclasses.replace(fitted[0], leverage_ref=1e300)  # the weight constant: a smooth model
    z0 = np.array([0.0, 0.0, 0.0, 0.1, 0.01, 0.1, -0.05, 0.01])
    ubar = np.linspace(0.01, 0.02, 4)
    Ad, Bd, hz, zbar, _, _ = _plan(model, z0, ubar)
    for k in range(ubar.size):
        z, u = zbar[k], ubar[k]
        assert Ad[k] @ z + Bd[k] * u + hz[k] == pytest.approx(zbar[k + 1], rel=1e-12, abs=1e-12)
        for j in (_VY, _R, _D):
            h = np.zeros(_NZ)
            h[j] = 1e-6
            fd = (_plan(model, z + h, np.array([u]))[3][1] - _plan(model, z - h, np.array([u]))[3][1]) / 2e-6
            assert Ad[k][[_VY, _R], j] == pytest.approx(fd[[_VY, _R]], rel=1e-5, abs=1e-8)


def test_gain_zero_is_the_nominal_model(fitted):
    model = dataclasses.replace(fitted[0], gain=0.0)
    z0 = np.array([0.0, 0.0, 0.0, 0.1, 0.01, 0.1, -0.05, 0.01])
    Ad, Bd, hz, _, pv, _ = _plan(model, z0, np.full(1, 0.01))
    A0, B0, h0 = np.zeros((_NZ, _NZ)), np.zeros(_NZ), np.zeros(_NZ)
    _nominal_step(pv, True, 20.0, 20.0, 0.0, z0, 0.005, CFG.dt_s, A0, B0, h0)
    assert np.array_equal(Ad[0], A0) and np.array_equal(Bd[0], B0) and np.array_equal(hz[0], h0)


def test_trust_rises_where_the_residual_helps_and_fades_where_it_does_not(fitted):
    model = fitted[0]
    pv = _plan(model, np.zeros(_NZ), np.zeros(1))[4]
    x = np.array([20.0, 0.2, 0.1, 0.02])  # vx, vy, r, δ
    inputs = np.array([x[1] / x[0], x[2] / x[0], x[3]])  # the residual's: vy / vx, r / vx, δ

    def feed(lat, truth_has_residual: bool, steps: int = 100) -> float:
        for _ in range(steps):
            lat.remember(*x, 0.02, 20.0)
            vy, r = _nominal_lateral_next(pv, True, 20.0, 20.0, x[1], x[2], x[3], 0.02, CFG.dt_s)
            res = model.predict(inputs) if truth_has_residual else np.zeros(2)
            lat.observe(pv, True, 20.0, CFG.dt_s, 20.0, vy + res[0], r + res[1], x[3])
        return lat.trust

    assert feed(LearnedLateral(model, CFG.dt_s), True) > 0.99
    assert feed(LearnedLateral(model, CFG.dt_s), False) == 0.0


def test_the_dither_is_a_held_binary_sequence_on_the_command():
    inner = make_controller("mpc", bicycle_params(SEDAN), ModelMismatch(), CFG)
    stack = DitherStack("mpc+prbs", inner, CFG.dt_s, amplitude_rad=0.01, hold_s=(0.2, 0.5), seed=3)

    stack.inner = type("Inner", (), {"step": lambda self, s, r: dataclasses.replace(_fake(), steer_cmd_rad=0.1)})()
    signs = [stack.step(None, None).steer_cmd_rad - 0.1 for _ in range(400)]
    assert set(np.round(signs, 12)) == {0.01, -0.01}
    runs, n = [], 1
    for a, b in zip(signs, signs[1:]):
        if a == b:
            n += 1
        else:
            runs.append(n)
            n = 1
    # a hold of 0.2-0.5 s is 4-10 steps; two holds of one sign in a row make longer runs
    assert min(runs) >= 4 and 10 <= max(runs)


def _fake():
    from predcomp.control.controllers import ControlOutput

    return ControlOutput(steer_cmd_rad=0.0, steer_mpc_rad=0.0, steer_comp_rad=0.0, predicted_next=None,
                         qp_status="none", fallback=False, failed=False, reason="", controller_s=0.0)


def test_the_learned_stack_needs_its_model():
    with pytest.raises(UsageError, match="elm-dynamics"):
        make_controller("mpc+elm-dynamics", bicycle_params(SEDAN), ModelMismatch(), CFG)


def _straight_ref(n: int, ey: float):
    from predcomp.road.course import HorizonReference

    x = np.arange(n) * 1.0
    return HorizonReference(x, np.zeros(n), np.zeros(n), np.full(n, 0.002), lateral_error_m=ey, heading_error_rad=0.01)


@pytest.mark.parametrize("trust", [0.0, 0.3, 1.0])
def test_the_learned_stack_blends_towards_its_baseline_as_its_trust_fades(fitted, monkeypatch, trust):
    """At trust 0 the command is the baseline MPC's (the settings its gain was checked against),
    at trust 1 the learned stack's, in between their mix."""
    from predcomp.control.controllers import BASELINE_KEY, TrustBlendStack

    base = {"r_steer_rate": 800.0, "horizon_steps": 35, "control_horizon_steps": 10}
    cfg = dataclasses.replace(CFG, r_steer_rate=400.0, control_horizon_steps=35)
    model = dataclasses.replace(fitted[0], meta={**fitted[0].meta, BASELINE_KEY: base})
    monkeypatch.setattr(LearnedLateral, "trust", property(lambda self: trust))
    state = VehicleState(0.0, 0.0, 0.0, 20.0, 0.1, 0.05, 0.01)
    ref = _straight_ref(cfg.horizon_steps + 1, 0.02)  # small: no step at the rate limit
    mismatch = ModelMismatch(cg_shift_m=0.25, cornering_stiffness_scale=1.3)
    stack = make_controller("mpc+elm-dynamics", bicycle_params(SEDAN), mismatch, cfg,
                            estimators={"elm-dynamics": model})
    assert isinstance(stack, TrustBlendStack)
    alone = make_controller("mpc+elm-dynamics", bicycle_params(SEDAN), mismatch, cfg,
                            estimators={"elm-dynamics": fitted[0]})  # no baseline named: the stack alone
    baseline = make_controller("mpc", bicycle_params(SEDAN), mismatch, dataclasses.replace(CFG, **base))
    u_alone, u_base = alone.step(state, ref).steer_cmd_rad, baseline.step(state, ref).steer_cmd_rad
    assert abs(u_alone - u_base) > 1e-4  # the two differ, so the mix is seen
    assert stack.step(state, ref).steer_cmd_rad == pytest.approx(trust * u_alone + (1 - trust) * u_base, abs=1e-12)


def test_a_malformed_baseline_in_the_model_is_a_usage_error(fitted):
    from predcomp.control.controllers import BASELINE_KEY

    model = dataclasses.replace(fitted[0], meta={BASELINE_KEY: {"r_steer_rate": -1.0}})
    with pytest.raises(UsageError, match="baseline_mpc"):
        make_controller("mpc+elm-dynamics", bicycle_params(SEDAN), ModelMismatch(), CFG,
                        estimators={"elm-dynamics": model})
