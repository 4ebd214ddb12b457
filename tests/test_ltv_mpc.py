"""The per-step (LTV) condensing, the true-model ceiling's linearisation and its prediction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from predcomp.control.condensing import _assemble, _assemble_ltv
from predcomp.control.ltv_mpc import LtvMpc, TrueLateral, _axle_force, _plan_true, _true_lateral
from predcomp.control.mpc import MpcConfig, PathTrackingMpc
from predcomp.control.prediction_model import _D, _NZ, _R, _VY
from predcomp.errors import UsageError
from predcomp.vehicle.state import VehicleState
from predcomp.vehicle.tire import combined_forces, lateral_force_slope
from predcomp.vehicle.vehicles import bicycle_params, preset

CFG = MpcConfig(horizon_steps=35, control_horizon_steps=10, r_steer_rate=800.0)


def _qp_data(mpc: PathTrackingMpc):
    return (mpc._q_buf.copy(), mpc._Px_buf.copy(), mpc._Ax_buf.copy(), mpc._Tc.copy(), mpc._fc.copy(),
            mpc._zw_buf.copy(), mpc._bw_buf.copy())


def _assemble_both(mpc: PathTrackingMpc, Ad, Bd, Ed, z0, kappa, u_prev):
    """The constant-model kernel and the per-step kernel with every step's model equal."""
    np_ = mpc.config.horizon_steps
    nc = mpc.config.control_horizon_steps
    dz = np.zeros(_NZ)
    args = (mpc._qp_idx, mpc._world_idx, u_prev, mpc._y_ref, mpc._qw, mpc.config.r_steer_rate, nc, mpc._P_rows,
            mpc._P_cols, mpc._slack_w, mpc._Cc, mpc._env_c, mpc._env_pos, mpc._env_ai, mpc._env_aj, mpc._env_eo)
    _assemble(Ad, Bd, Ed, z0, dz, kappa, *args, mpc._q_buf, mpc._Px_buf, mpc._Ax_buf, mpc._Tc, mpc._fc,
              mpc._zw_buf, mpc._bw_buf)
    lti = _qp_data(mpc)
    hz = np.array([Ed[:, 0] + Ed[:, 1] * kappa[k] for k in range(np_)])
    Th, yf = np.zeros((np_, nc, 2)), np.zeros((np_, 2))
    _assemble_ltv(np.repeat(Ad[None], np_, 0), np.repeat(Bd[None], np_, 0), hz, z0, *args, mpc._q_buf,
                  mpc._Px_buf, mpc._Ax_buf, mpc._Tc, mpc._fc, mpc._zw_buf, mpc._bw_buf, Th, yf)
    return lti, _qp_data(mpc), Th, yf


def test_per_step_condensing_with_equal_models_is_the_constant_model_condensing():
    mpc = PathTrackingMpc(bicycle_params(preset("d_class_sedan")), CFG)
    state = VehicleState(0.0, 0.0, 0.1, 20.8, 0.3, 0.2, 0.03)
    Ad, Bd, Ed = mpc.discrete_model(state, path_heading_error_rad=0.02, lateral_error_m=0.1, curvature0_1pm=0.004,
                                    method="euler")
    mpc._env_c[2] = state.vx_mps
    z0 = np.array([0.0, 0.0, 0.0, 0.1, 0.02, 0.3, 0.2, 0.03])
    kappa = np.linspace(0.004, -0.01, CFG.horizon_steps + 1)
    lti, ltv, _, _ = _assemble_both(mpc, Ad, Bd, Ed, z0, kappa, 0.05)
    for a, b in zip(lti, ltv):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12 * (1.0 + np.abs(a).max()))
    assert np.abs(lti[3]).max() > 0.0  # the envelope's response is there to compare


def test_condensed_prediction_is_the_step_by_step_rollout():
    rng = np.random.default_rng(3)
    mpc = PathTrackingMpc(bicycle_params(preset("d_class_sedan")), CFG)
    np_, nc = CFG.horizon_steps, CFG.control_horizon_steps
    Ad = np.repeat(np.eye(_NZ)[None], np_, 0) + 0.05 * rng.normal(size=(np_, _NZ, _NZ))
    Bd = rng.normal(size=(np_, _NZ))
    hz = 0.1 * rng.normal(size=(np_, _NZ))
    z0 = rng.normal(size=_NZ)
    u_prev = 0.02
    mpc._env_c[2] = 20.0
    Th, yf = np.zeros((np_, nc, 2)), np.zeros((np_, 2))
    _assemble_ltv(Ad, Bd, hz, z0, mpc._qp_idx, mpc._world_idx, u_prev, mpc._y_ref, mpc._qw, CFG.r_steer_rate, nc,
                  mpc._P_rows, mpc._P_cols, mpc._slack_w, mpc._Cc, mpc._env_c, mpc._env_pos, mpc._env_ai, mpc._env_aj,
                  mpc._env_eo, mpc._q_buf, mpc._Px_buf, mpc._Ax_buf, mpc._Tc, mpc._fc, mpc._zw_buf, mpc._bw_buf, Th, yf)
    du = 0.01 * rng.normal(size=nc)
    idx = mpc._qp_idx  # the QP's states (e_y, e_psi, vy, r, δ): the world rows do not enter
    x, u = z0[idx], u_prev
    for k in range(np_):
        u = u + (du[k] if k < nc else 0.0)
        x = Ad[k][np.ix_(idx, idx)] @ x + Bd[k][idx] * u + hz[k][idx]
        y = yf[k] + du @ Th[k]
        assert y == pytest.approx(x[:2], rel=1e-10, abs=1e-10)
        c = mpc._fc[k] + du @ mpc._Tc[k]
        assert c == pytest.approx(mpc._Cc @ np.r_[x, u], rel=1e-10, abs=1e-10)
