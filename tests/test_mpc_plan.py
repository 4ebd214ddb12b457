"""The MPC's plan over its horizon (`PathTrackingMpc.planned_states`) and the paths the
controller stacks give for display (`plan_paths`, drawn by `predcomp.sim.watch`)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from predcomp.control.mpc import MpcConfig, PathTrackingMpc
from predcomp.scenario import load_scenario
from predcomp.sim.driver import make_driver
from predcomp.vehicle.state import VehicleState
from predcomp.road.course import build_course
from predcomp.road.road import ReferencePath
from predcomp.vehicle.bicycle import BicycleParams

REPO = Path(__file__).resolve().parents[1]
PARAMS = BicycleParams(1723.0, 4175.0, 1.232, 1.468, 133800.0, 125400.0, steer_lag_s=0.08)
SPEED = 20.0
# a left-turning R = 150 m arc from the origin, heading +x
_TH = np.linspace(0.0, 1.0, 2001)
CIRCLE = build_course(ReferencePath.from_curve(150.0 * _TH, 150.0 * np.sin(_TH), 150.0 * (1.0 - np.cos(_TH)),
                                               _TH, np.full_like(_TH, 1.0 / 150.0)), "lane_centre", 0.0)


def ref_for(state: VehicleState, cfg: MpcConfig):
    s0, _ = CIRCLE.path.project(state.x_m, state.y_m)
    return CIRCLE.horizon(state, s0, cfg.horizon_steps, cfg.dt_s)[0]


def _stepped(cfg: MpcConfig, params=PARAMS, offset_m: float = 0.05):
    mpc = PathTrackingMpc(params, cfg)
    # near steady cornering on the R = 150 m arc (yaw rate v / R), a little off the path
    state = VehicleState(0.0, offset_m, 0.0, SPEED, 0.0, SPEED / 150.0, 0.02)
    ref = ref_for(state, cfg)
    res = mpc.step(state, ref)
    assert res.ok
    return mpc, state, ref, res


@pytest.mark.parametrize("frame", ["path", "global"])
@pytest.mark.parametrize("model", ["lag", "paper"])
@pytest.mark.parametrize("discretisation", ["euler", "zoh"])
def test_planned_states_start_at_the_step_and_agree_with_its_one_step_prediction(frame, model, discretisation):
    params = PARAMS if model == "lag" else dataclasses.replace(PARAMS, steer_lag_s=0.0)
    cfg = MpcConfig(frame=frame, model=model, discretisation=discretisation)
    mpc, state, ref, res = _stepped(cfg, params)
    z = mpc.planned_states()
    assert z.shape == (cfg.horizon_steps + 1, 8)
    np.testing.assert_allclose(z[0, :3], 0.0)
    assert z[0, 3] == pytest.approx(ref.lateral_error_m)
    nxt = res.predicted_next
    np.testing.assert_allclose([state.x_m + z[1, 0], state.y_m + z[1, 1], state.yaw_rad + z[1, 2]],
                               [nxt.x_m, nxt.y_m, nxt.yaw_rad], atol=1e-9)
    np.testing.assert_allclose([z[1, 5], z[1, 6]], [nxt.vy_mps, nxt.yaw_rate_radps], atol=1e-9)


def _cost(mpc: PathTrackingMpc, du: np.ndarray) -> float:
    """The QP's cost (paper eq. 5) of the rollout of ``du`` (path frame: e_y, e_psi)."""
    plan = mpc._plan
    mpc._plan = (plan[0], du)  # (input memory u_m(t-1), planned increments)
    try:
        z = mpc.planned_states()
    finally:
        mpc._plan = plan
    cfg = mpc.config
    return float(cfg.q_lateral * np.sum(z[1:, 3] ** 2) + cfg.q_heading * np.sum(z[1:, 4] ** 2)
                 + cfg.r_steer_rate * np.sum(du ** 2))


@pytest.mark.parametrize("discretisation", ["euler", "zoh"])
def test_the_plan_is_the_optimum_of_its_own_rollout(discretisation):
    """The rollout is the QP's prediction: moving any planned increment raises the cost."""
    cfg = MpcConfig(discretisation=discretisation, slip_envelope=False)
    mpc, _, _, res = _stepped(cfg)
    du = res.du_sequence_rad
    assert np.all(np.abs(du) < 0.5 * cfg.steer_rate_max_radps * cfg.dt_s)  # the bounds do not act
    best = _cost(mpc, du)
    for j in range(du.size):
        for eps in (-1e-4, 1e-4):
            moved = du.copy()
            moved[j] += eps
            assert _cost(mpc, moved) > best
    # a model that is not the QP's (the input memory off by 1 mrad) is not optimal there
    plan = mpc._plan
    mpc._plan = (plan[0] + 1e-3, plan[1])
    shifted = mpc.planned_states()
    mpc._plan = plan
    assert np.max(np.abs(shifted[:, 3] - mpc.planned_states()[:, 3])) > 1e-4


def test_planned_states_options_and_their_absence():
    mpc = PathTrackingMpc(PARAMS, MpcConfig())
    assert mpc.planned_states() is None  # before the first step
    mpc, *_ = _stepped(MpcConfig())
    base = mpc.planned_states()
    np.testing.assert_allclose(mpc.planned_states(with_disturbance=False), base)  # no disturbance given
    left = mpc.planned_states(input_offset_rad=0.01)
    assert left[-1, 3] > base[-1, 3] + 0.05  # steering more to the left moves the path left
    mpc.reset()
    assert mpc.planned_states() is None


def _driven(controller: str, steps: int = 200):
    """The constant-radius scenario's ego driven without SUMO, ``steps`` steps: in the R = 100 m
    turn from about 9 s on."""
    scenario = load_scenario(REPO / "scenarios" / "constant_radius.toml")
    driver = make_driver(scenario, controller)
    rows = []
    for _ in range(steps):
        row, outcome = driver.step()
        assert outcome is None
        rows.append(row)
    return driver, rows[-1]


def _left_of(a_xy: np.ndarray, b_xy: np.ndarray, heading_rad: float) -> float:
    """How far point a is left of point b across ``heading_rad``, m."""
    d = a_xy - b_xy
    return float(-math.sin(heading_rad) * d[0] + math.cos(heading_rad) * d[1])


def test_mpc_stack_paths_are_the_reference_and_the_prediction_from_the_cg():
    driver, row = _driven("mpc")
    paths = driver.controller.plan_paths()
    assert set(paths) == {"reference", "prediction"}
    n = driver.horizon_steps + 1
    assert paths["reference"].shape == paths["prediction"].shape == (n, 2)
    np.testing.assert_allclose(paths["reference"][0], [row["ref_x_m"], row["ref_y_m"]])
    # path frame: station 0 moved by the lateral error is the CG
    np.testing.assert_allclose(paths["prediction"][0], [row["x_m"], row["y_m"]], atol=1e-3)
    # steady cornering: the MPC predicts it stays within centimetres of its reference
    assert np.max(np.linalg.norm(paths["prediction"] - paths["reference"], axis=1)) < 0.05


def test_feedforward_path_leaves_the_prediction_on_the_side_of_the_compensation():
    driver, row = _driven("mpc+oracle")
    paths = driver.controller.plan_paths()
    assert set(paths) == {"reference", "prediction", "compensated"}
    u_c = row["steer_comp_rad"]
    assert abs(u_c) > 1e-3  # the oracle compensates the mismatched MPC in the turn (0.0125 rad)
    dx, dy = paths["reference"][-1] - paths["reference"][-2]
    side = _left_of(paths["compensated"][-1], paths["prediction"][-1], math.atan2(dy, dx))
    assert np.sign(side) == np.sign(u_c) and abs(side) > 0.1  # 0.56 m measured
    np.testing.assert_allclose(paths["compensated"][0], paths["prediction"][0])  # both start at the CG


def test_injection_path_is_the_plan_without_the_injected_estimate():
    driver, _ = _driven("mpc+oracle-model")
    paths = driver.controller.plan_paths()
    assert set(paths) == {"reference", "prediction", "uncorrected"}
    gap = np.linalg.norm(paths["uncorrected"] - paths["prediction"], axis=1)
    assert gap[0] == pytest.approx(0.0, abs=1e-12)
    assert gap[-1] > 3e-3  # the estimate acts along the horizon (0.015 m measured)


def test_geometric_stack_has_only_the_reference():
    driver, _ = _driven("stanley", steps=3)
    assert set(driver.controller.plan_paths()) == {"reference"}


def test_the_per_step_mpcs_plan_is_its_own_linearised_prediction():
    """The true-model MPC's plan rolls out its per-step models: its first step is the step's
    own one-step prediction, and the QP's optimum is the rollout's (moving an increment costs)."""
    from predcomp.control.ltv_mpc import LtvMpc, TrueLateral
    from predcomp.vehicle.vehicles import preset

    cfg = MpcConfig(slip_envelope=False)
    mpc = LtvMpc(PARAMS, cfg, TrueLateral(preset("d_class_sedan"), 1.0))
    state = VehicleState(0.0, 0.05, 0.0, SPEED, 0.0, SPEED / 150.0, 0.02)
    ref = ref_for(state, cfg)
    for _ in range(2):  # the second step linearises along a real previous plan
        res = mpc.step(state, ref)
        assert res.ok
    z = mpc.planned_states()
    assert z.shape == (cfg.horizon_steps + 1, 8)
    nxt = res.predicted_next
    np.testing.assert_allclose([state.x_m + z[1, 0], state.y_m + z[1, 1], state.yaw_rad + z[1, 2]],
                               [nxt.x_m, nxt.y_m, nxt.yaw_rad], atol=1e-9)
    np.testing.assert_allclose([z[1, 5], z[1, 6]], [nxt.vy_mps, nxt.yaw_rate_radps], atol=1e-9)
    du = res.du_sequence_rad
    best = _cost(mpc, du)
    for j in range(du.size):
        moved = du.copy()
        moved[j] += 1e-4
        assert _cost(mpc, moved) > best
