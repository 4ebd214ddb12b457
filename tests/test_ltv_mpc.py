"""The per-step (LTV) condensing, the true-model ceiling's linearisation and its prediction."""

from __future__ import annotations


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


SEDAN = preset("d_class_sedan")
LAT = TrueLateral(SEDAN, 1.0)


@pytest.mark.parametrize("alpha", [-0.15, -0.03, 0.0, 0.01, 0.05, 0.2])
def test_lateral_force_slope_is_the_magic_formula_and_its_derivative(alpha):
    tp, fz = SEDAN.tyre.packed(), 4000.0
    f, s = lateral_force_slope(alpha, fz, 0.9, tp)
    assert f == pytest.approx(combined_forces(0.0, alpha, fz, 0.9, tp)[1], rel=1e-12, abs=1e-9)
    h = 1e-6
    fd = (lateral_force_slope(alpha + h, fz, 0.9, tp)[0] - lateral_force_slope(alpha - h, fz, 0.9, tp)[0]) / (2 * h)
    assert s == pytest.approx(fd, rel=1e-6, abs=1e-3)


@pytest.mark.parametrize("comp", [0.0, 2.6e-6, -0.9e-6])
def test_axle_force_solves_the_compliance_loop(comp):
    tp = SEDAN.tyre.packed()
    for alpha0 in (-0.06, 0.004, 0.03):
        f, slope = _axle_force(alpha0, comp, 4000.0, 1.0, tp)
        assert f == pytest.approx(2.0 * lateral_force_slope(alpha0 - comp * f, 4000.0, 1.0, tp)[0], rel=1e-9)
        h = 1e-6
        fd = (_axle_force(alpha0 + h, comp, 4000.0, 1.0, tp)[0] - _axle_force(alpha0 - h, comp, 4000.0, 1.0, tp)[0])
        assert slope == pytest.approx(fd / (2 * h), rel=1e-5)


def test_true_lateral_jacobian_matches_finite_differences():
    jac, tmp = np.empty((2, 3)), np.empty((2, 3))
    x0 = np.array([0.4, 0.25, 0.05])  # vy, r, δ: about 0.6 g on the sedan at 21 m/s
    f0 = np.array(_true_lateral(LAT.tv, LAT.tp, 20.8, 20.8, *x0, jac))
    assert abs(f0[0]) > 0.5  # a point with lateral acceleration, not the trivial zero
    for j in range(3):
        h = np.zeros(3)
        h[j] = 1e-6
        fd = (np.array(_true_lateral(LAT.tv, LAT.tp, 20.8, 20.8, *(x0 + h), tmp))
              - np.array(_true_lateral(LAT.tv, LAT.tp, 20.8, 20.8, *(x0 - h), tmp))) / 2e-6
        assert jac[:, j] == pytest.approx(fd, rel=1e-5, abs=1e-6)


def _plan(ubar, z0, lag=True):
    mpc = LtvMpc(bicycle_params(SEDAN), CFG, LAT)
    n = ubar.size
    Ad, Bd, hz, zbar = np.zeros((n, _NZ, _NZ)), np.zeros((n, _NZ)), np.zeros((n, _NZ)), np.zeros((n + 1, _NZ))
    kappa = np.full(n + 1, 0.01)
    _plan_true(np.array(mpc._pvals), lag, 20.8, 20.8, 0.0, z0, ubar, kappa, CFG.dt_s, LAT.tv, LAT.tp, Ad, Bd, hz,
               zbar)
    return Ad, Bd, hz, zbar, kappa


def test_plan_linearisation_matches_finite_differences_of_the_model_step():
    z0 = np.array([0.0, 0.0, 0.0, 0.2, 0.02, 0.3, 0.2, 0.04])
    ubar = np.linspace(0.04, 0.07, 6)
    Ad, Bd, hz, zbar, kappa = _plan(ubar, z0)

    def step(z, u):  # one step from z with the model itself: the first step of a plan from z
        return _plan(np.array([u]), z)[3][1]

    for k in range(ubar.size):
        z, u = zbar[k], ubar[k]
        assert Ad[k] @ z + Bd[k] * u + hz[k] == pytest.approx(zbar[k + 1], rel=1e-12, abs=1e-12)
        for j in (_VY, _R, _D):
            h = np.zeros(_NZ)
            h[j] = 1e-6
            fd = (step(z + h, u) - step(z - h, u)) / 2e-6
            assert Ad[k][[_VY, _R], j] == pytest.approx(fd[[_VY, _R]], rel=1e-5, abs=1e-7)
        fd_u = (step(z, u + 1e-6) - step(z, u - 1e-6)) / 2e-6
        assert Bd[k] == pytest.approx(fd_u, rel=1e-6, abs=1e-9)


def test_ltv_mpc_needs_the_path_frame_and_euler():
    with pytest.raises(UsageError, match="euler"):
        LtvMpc(bicycle_params(SEDAN), MpcConfig(discretisation="zoh"), LAT)


def _run_half_dlc(controller: str) -> dict[str, float]:
    from predcomp.control.controllers import make_controller
    from predcomp.road.course import build_course
    from predcomp.road.road import ReferencePath
    from predcomp.sim.driver import EgoDriver
    from predcomp.vehicle.bicycle import ModelMismatch

    s = np.linspace(0.0, 400.0, 801)
    lane = ReferencePath.from_curve(s, s, np.zeros_like(s), np.zeros_like(s), np.zeros_like(s))
    stack = make_controller(controller, bicycle_params(SEDAN), ModelMismatch(cg_shift_m=0.25,
                            cornering_stiffness_scale=1.3), CFG, vehicle=SEDAN, mu=1.0)
    course = build_course(lane, "double_lane_change", 30.0, amplitude_scale=0.5, mu=1.0)
    driver = EgoDriver(course, SEDAN, stack, 1.0, CFG.dt_s, 75.0 / 3.6, 0.0, CFG.horizon_steps)
    rows = []
    for _ in range(200):
        row, outcome = driver.step()
        rows.append(row)
        if outcome is not None:
            break
    get = {k: np.array([r[k] for r in rows], dtype=float) for k in ("lat_err_m", "pred_err_lat_m",
                                                                    "pred_err_yaw_rate_radps")}
    return {"rms_m": float(np.sqrt(np.mean(get["lat_err_m"] ** 2))), "steps": len(rows),
            **{k: float(np.sqrt(np.nanmean(get[k] ** 2))) for k in ("pred_err_lat_m", "pred_err_yaw_rate_radps")}}


def test_the_ceiling_predicts_a_dlc_far_better_than_the_mismatched_mpc():
    """Half DLC at 75 km/h (about 0.6 g), both at the same weights and horizon. Measured here: one-step
    lateral error 0.13x, yaw-rate error 0.05x the mismatched MPC's; RMS tracking error 0.6x."""
    mpc, ceiling = _run_half_dlc("mpc"), _run_half_dlc("mpc-true")
    assert ceiling["steps"] == mpc["steps"] == 200
    assert ceiling["pred_err_lat_m"] < 0.3 * mpc["pred_err_lat_m"]
    assert ceiling["pred_err_yaw_rate_radps"] < 0.2 * mpc["pred_err_yaw_rate_radps"]
    assert ceiling["rms_m"] < 0.8 * mpc["rms_m"]
