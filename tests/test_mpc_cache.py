"""The linearisation cache of `PathTrackingMpc.discrete_model` (issue 8 performance).

`PathTrackingMpc.step` keeps the model it built and `model_one_step` reuses it when
asked at the same point. Reuse must never change a number: every check below compares
bit for bit against the model built from scratch (`continuous_model` + `discretise`,
the public functions the cache stands in for) or against a fresh controller.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from predcomp.control.controllers import model_one_step
from predcomp.control.mpc import MpcConfig, PathTrackingMpc
from predcomp.control.prediction_model import continuous_model, discretise
from predcomp.errors import UsageError
from predcomp.road.course import HorizonReference
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState

PARAMS = BicycleParams(1723.0, 4175.0, 1.232, 1.468, 133800.0, 125400.0, steer_lag_s=0.08)


def _case(cfg: MpcConfig, ey: float = 0.3, vy: float = 0.05, kappa: float = 0.01,
          vx: float = 20.0) -> tuple[VehicleState, HorizonReference]:
    """A state beside a left-hand arc of curvature ``kappa`` (reference from the arc's geometry)."""
    n = cfg.horizon_steps + 1
    s = vx * cfg.dt_s * np.arange(n)
    heading = kappa * s
    x = np.sin(heading) / kappa
    y = (1.0 - np.cos(heading)) / kappa
    state = VehicleState(x_m=0.0, y_m=ey, yaw_rad=0.02, vx_mps=vx, vy_mps=vy, yaw_rate_radps=0.2,
                         steer_rad=0.01)
    ref = HorizonReference(x, y, heading, np.full(n, kappa), lateral_error_m=ey, heading_error_rad=0.02)
    return state, ref


def _scratch(mpc: PathTrackingMpc, state: VehicleState, ref: HorizonReference, method: str):
    e_psi0 = (ref.heading_error_rad + math.pi) % (2.0 * math.pi) - math.pi
    Ac, Bc, Ec = continuous_model(mpc.params, state, lag=mpc.config.model == "lag",
                                  path_heading_error_rad=e_psi0, lateral_error_m=ref.lateral_error_m,
                                  curvature0_1pm=float(ref.curvature_1pm[0]),
                                  min_speed_mps=mpc.slip_speed_floor_mps)
    return discretise(Ac, Bc, Ec, mpc.config.dt_s, method)


def _discrete(mpc: PathTrackingMpc, state: VehicleState, ref: HorizonReference, method: str):
    e_psi0 = (ref.heading_error_rad + math.pi) % (2.0 * math.pi) - math.pi
    return mpc.discrete_model(state, path_heading_error_rad=e_psi0, lateral_error_m=ref.lateral_error_m,
                              curvature0_1pm=float(ref.curvature_1pm[0]), method=method)


def _same(a, b) -> bool:
    return all(x.shape == y.shape and x.tobytes() == y.tobytes() for x, y in zip(a, b))


@pytest.mark.parametrize("disc", ["euler", "zoh"])
def test_cached_model_after_step_is_the_scratch_model_bit_for_bit(disc):
    cfg = MpcConfig(discretisation=disc)
    mpc = PathTrackingMpc(PARAMS, cfg)
    state, ref = _case(cfg)
    mpc.step(state, ref)
    for method in ("euler", "zoh"):  # the step's own method (cached) and the other one (built on demand)
        assert _same(_discrete(mpc, state, ref, method), _scratch(mpc, state, ref, method))


def test_a_different_point_is_not_served_from_the_cache():
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    state, ref = _case(cfg)
    mpc.step(state, ref)
    other_state, other_ref = _case(cfg, ey=-0.2, vy=-0.03, kappa=-0.02, vx=25.0)
    got = _discrete(mpc, other_state, other_ref, "zoh")
    assert _same(got, _scratch(mpc, other_state, other_ref, "zoh"))
    assert not _same(got, _scratch(mpc, state, ref, "zoh"))
    # one bit of one input (here the sign of a zero lateral velocity) is a different point
    pos, _ = _case(cfg, vy=0.0)
    neg = VehicleState(pos.x_m, pos.y_m, pos.yaw_rad, pos.vx_mps, -0.0, pos.yaw_rate_radps, pos.steer_rad)
    a = _discrete(mpc, pos, ref, "zoh")
    b = _discrete(mpc, neg, ref, "zoh")
    assert a is not b
    assert _same(b, _scratch(mpc, neg, ref, "zoh"))


@pytest.mark.parametrize("reference", ["model", "qp"])
def test_model_one_step_after_step_equals_a_fresh_controllers(reference):
    cfg = MpcConfig()
    used = PathTrackingMpc(PARAMS, cfg)
    fresh = PathTrackingMpc(PARAMS, cfg)  # never stepped: nothing cached
    state, ref = _case(cfg)
    r = used.step(state, ref)
    got = model_one_step(used, state, ref, r.steer_rad, reference)
    want = model_one_step(fresh, state, ref, r.steer_rad, reference)
    assert (np.array(list(vars(got).values()), dtype=float).tobytes()
            == np.array(list(vars(want).values()), dtype=float).tobytes())
    # the "qp" reference with Euler is the MPC's own one-step prediction (same numbers)
    if reference == "qp":
        assert np.allclose(np.array(list(vars(got).values())),
                           np.array(list(vars(r.predicted_next).values())), rtol=0, atol=1e-12)


def test_non_finite_inputs_still_give_nan_prediction_and_unknown_method_is_refused():
    cfg = MpcConfig()
    mpc = PathTrackingMpc(PARAMS, cfg)
    state, ref = _case(cfg)
    bad = VehicleState(state.x_m, state.y_m, state.yaw_rad, state.vx_mps, math.nan, state.yaw_rate_radps,
                       state.steer_rad)
    p = model_one_step(mpc, bad, ref, 0.0)
    assert math.isnan(p.x_m) and math.isnan(p.vy_mps) and p.vx_mps == state.vx_mps
    # finite terms whose sum overflows are still a valid point (the fast check falls through)
    huge = VehicleState(1e308, 1e308, state.yaw_rad, state.vx_mps, state.vy_mps, state.yaw_rate_radps,
                        state.steer_rad)
    assert math.isfinite(model_one_step(mpc, huge, ref, 0.0).vy_mps)
    with pytest.raises(UsageError, match="discretisation"):
        _discrete(mpc, state, ref, "rk4")
