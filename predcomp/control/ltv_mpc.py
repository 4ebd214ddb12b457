"""The MPC with one linearised model per predicted step, and the lateral dynamics it predicts with.

`LtvMpc` is `predcomp.control.mpc.PathTrackingMpc` whose QP predicts with
``z_{k+1} = A_k z_k + B_k u_k + d_k``, one model per horizon step, linearised along the
previous plan shifted by one step (real-time iteration, Diehl et al. 2005): the previous
optimal input sequence shifted, rolled out from the current state through the model
itself, so that ``d_k = F(z̄_k, ū_k) - A_k z̄_k - B_k ū_k`` and the condensed prediction at
the shifted plan is the model's own rollout. Condensing with the transition products
(`predcomp.control.condensing._assemble_ltv`). The model F is the MPC's own Euler step of
its bicycle (`predcomp.control.prediction_model`, the QP's discretisation) with the
lateral-velocity and yaw-rate rows given by a lateral model: `TrueLateral`, the plant's
single-track with its Magic Formula tyres (the ceiling: what a perfectly learned dynamics
model could reach), or a learned residual on the nominal rows
(`predcomp.control.learned_dynamics`). Path frame and Euler only.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from predcomp.control.condensing import _assemble_ltv
from predcomp.control.mpc import MpcConfig, PathTrackingMpc, PredictionDisturbance
from predcomp.control.prediction_model import _D, _EPSI, _EY, _NZ, _PSI, _R, _VY, _X, _Y, _model_kernel
from predcomp.errors import UsageError
from predcomp.road.course import HorizonReference
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState
from predcomp.vehicle.tire import lateral_force_slope
from predcomp.vehicle.vehicles import VehicleParams

_RK4_SUBSTEPS = 4  # of the reported one-step prediction (`TrueLateral.one_step`)


@numba.njit(cache=True)
def _nominal_step(pv, lag, vx, vxt, yaw0, z, kappa, dt, Ad, Bd, hz):
    """The MPC's Euler step of its bicycle linearised at z (`_model_kernel` there), in place:
    ``z+ ≈ Ad z + Bd u + hz``, exact at z for every row but the world ones (X, Y, yaw are
    linearised at the current pose; only the first step's are used)."""
    Ac, Bc, Ec = _model_kernel(pv[0], pv[1], pv[2], pv[3], pv[4], pv[5], pv[6], lag, vx, vxt, yaw0, z[_VY],
                               z[_EPSI], z[_EY], kappa)
    for i in range(_NZ):
        for j in range(_NZ):
            Ad[i, j] = dt * Ac[i, j]
        Ad[i, i] += 1.0
        Bd[i] = dt * Bc[i]
        hz[i] = dt * (Ec[i, 0] + Ec[i, 1] * kappa)


@numba.njit(cache=True)
def _set_row(Ad, Bd, hz, z, u, row, nxt, jac, jac_u):
    """Row ``row`` of the affine model through (z, u) with value ``nxt`` and Jacobians
    ``jac`` (over z) and ``jac_u``."""
    acc = 0.0
    for j in range(_NZ):
        Ad[row, j] = jac[j]
        acc += jac[j] * z[j]
    Bd[row] = jac_u
    hz[row] = nxt - acc - jac_u * u


@numba.njit(cache=True)
def _axle_force(alpha0, comp, fz, mu, tp):
    """Axle lateral force F of two tyres at load fz each, with compliance steer
    ``alpha = alpha0 - comp F`` (Newton on ``F = 2 Fy(alpha0 - comp F)``), and dF/dalpha0."""
    f, s = lateral_force_slope(alpha0, fz, mu, tp)
    f *= 2.0
    if comp != 0.0:
        for _ in range(8):
            g, gs = lateral_force_slope(alpha0 - comp * f, fz, mu, tp)
            step = (f - 2.0 * g) / (1.0 + comp * 2.0 * gs)
            f -= step
            if abs(step) < 1e-9 * (1.0 + abs(f)):
                break
    g, gs = lateral_force_slope(alpha0 - comp * f, fz, mu, tp)
    return f, 2.0 * gs / (1.0 + comp * 2.0 * gs)


@numba.njit(cache=True)
def _true_lateral(tv, tp, vx, vxt, vy, r, delta, jac):
    """Single-track lateral dynamics with Magic Formula axle forces (Rajamani 2012 eq. 2.27 with
    Fy(alpha), small slip angles): ``m (dvy + vx r) = Ff cos δ + Fr``, ``Iz dr = a Ff cos δ - b Fr``;
    returns (dvy, dr) and writes their Jacobian over (vy, r, δ) in ``jac`` (2, 3).
    tv = (m, Iz, a, b, front compliance rad/N, rear compliance rad/N, front tyre load N,
    rear tyre load N, road friction)."""
    m, iz, a, b = tv[0], tv[1], tv[2], tv[3]
    af = delta - (vy + a * r) / vxt
    ar = (b * r - vy) / vxt
    ff, kf = _axle_force(af, tv[4], tv[6], tv[8], tp)
    fr, kr = _axle_force(ar, -tv[5], tv[7], tv[8], tp)  # the rear wheels steer into the turn
    cd, sd = math.cos(delta), math.sin(delta)
    dff = (-kf / vxt, -a * kf / vxt, kf)
    dfr = (-kr / vxt, b * kr / vxt, 0.0)
    for j in range(3):
        jac[0, j] = (dff[j] * cd + dfr[j]) / m
        jac[1, j] = (a * dff[j] * cd - b * dfr[j]) / iz
    jac[0, 1] -= vx
    jac[0, 2] -= ff * sd / m
    jac[1, 2] -= a * ff * sd / iz
    return (ff * cd + fr) / m - vx * r, (a * ff * cd - b * fr) / iz


@numba.njit(cache=True)
def _plan_true(pv, lag, vx, vxt, yaw0, z0, ubar, kappa, dt, tv, tp, Ad, Bd, hz, zbar):
    """Roll the shifted plan ``ubar`` out from z0 through the MPC's Euler step with the true
    lateral rows, linearising every step on the way (Ad, Bd, hz, zbar in place)."""
    n = ubar.shape[0]
    jac3 = np.empty((2, 3))
    jac = np.empty(_NZ)
    for a in range(_NZ):
        zbar[0, a] = z0[a]
    for k in range(n):
        z = zbar[k]
        u = ubar[k]
        _nominal_step(pv, lag, vx, vxt, yaw0, z, kappa[k], dt, Ad[k], Bd[k], hz[k])
        delta = z[_D] if lag else u
        fvy, fr = _true_lateral(tv, tp, vx, vxt, z[_VY], z[_R], delta, jac3)
        for o in range(2):
            row = _VY if o == 0 else _R
            for j in range(_NZ):
                jac[j] = 0.0
            jac[row] = 1.0
            jac[_VY] += dt * jac3[o, 0]
            jac[_R] += dt * jac3[o, 1]
            ju = 0.0
            if lag:
                jac[_D] += dt * jac3[o, 2]
            else:
                ju = dt * jac3[o, 2]
            _set_row(Ad[k], Bd[k], hz[k], z, u, row, z[row] + dt * (fvy if o == 0 else fr), jac, ju)
        for a in range(_NZ):
            acc = hz[k, a] + Bd[k, a] * u
            for c in range(_NZ):
                acc += Ad[k, a, c] * z[c]
            zbar[k + 1, a] = acc


@numba.njit(cache=True)
def _true_deriv(tv, tp, lag, tau, vx, vxt, yaw0, kappa0, z, u, out):
    """dz/dt of the single-track with Magic Formula tyres and exact kinematics (curvature held)."""
    jac3 = np.empty((2, 3))
    yaw = yaw0 + z[_PSI]
    out[_X] = vx * math.cos(yaw) - z[_VY] * math.sin(yaw)
    out[_Y] = vx * math.sin(yaw) + z[_VY] * math.cos(yaw)
    out[_PSI] = z[_R]
    se, ce = math.sin(z[_EPSI]), math.cos(z[_EPSI])
    out[_EY] = vx * se + z[_VY] * ce
    out[_EPSI] = z[_R] - kappa0 * (vx * ce - z[_VY] * se) / max(1.0 - kappa0 * z[_EY], 0.1)
    delta = z[_D] if lag else u
    out[_VY], out[_R] = _true_lateral(tv, tp, vx, vxt, z[_VY], z[_R], delta, jac3)
    out[_D] = (u - z[_D]) / tau if lag else 0.0


@numba.njit(cache=True)
def _rk4(tv, tp, lag, tau, vx, vxt, yaw0, kappa0, z0, u, dt, substeps, out):
    """Classical RK4 of `_true_deriv` over dt in ``substeps`` pieces, from z0 into out."""
    h = dt / substeps
    z = z0.copy()
    k1, k2, k3, k4, tmp = np.empty(_NZ), np.empty(_NZ), np.empty(_NZ), np.empty(_NZ), np.empty(_NZ)
    for _ in range(substeps):
        _true_deriv(tv, tp, lag, tau, vx, vxt, yaw0, kappa0, z, u, k1)
        tmp[:] = z + 0.5 * h * k1
        _true_deriv(tv, tp, lag, tau, vx, vxt, yaw0, kappa0, tmp, u, k2)
        tmp[:] = z + 0.5 * h * k2
        _true_deriv(tv, tp, lag, tau, vx, vxt, yaw0, kappa0, tmp, u, k3)
        tmp[:] = z + h * k3
        _true_deriv(tv, tp, lag, tau, vx, vxt, yaw0, kappa0, tmp, u, k4)
        z += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    out[:] = z


class TrueLateral:
    """The plant's own lateral dynamics, single-track: Magic Formula axle forces at the static
    loads (two tyres per axle, pure lateral slip, the road's friction), compliance steer,
    cos δ on the front force. Left out, being what a single-track cannot have: load transfer,
    tyre relaxation, combined slip, the double track's geometry.

    Parameters
    ----------
    vehicle
        The plant's parameters (mass, inertia, axle positions, tyre, compliance).
    mu
        Road friction the plant runs on.
    """

    def __init__(self, vehicle: VehicleParams, mu: float):
        if not (math.isfinite(mu) and mu > 0.0):
            raise UsageError(f"road friction must be finite and > 0, got {mu}")
        fz_f, fz_r = vehicle.static_axle_loads_n
        self.vehicle = vehicle
        self.tv = np.array([vehicle.mass_kg, vehicle.yaw_inertia_kgm2, vehicle.cg_to_front_m, vehicle.cg_to_rear_m,
                            vehicle.compliance_steer_front_rad_per_n, vehicle.compliance_steer_rear_rad_per_n,
                            0.5 * fz_f, 0.5 * fz_r, float(mu)])
        self.tp = vehicle.tyre.packed()

    def plan(self, pv: np.ndarray, lag: bool, vx: float, vxt: float, yaw0: float, z0: np.ndarray,
             ubar: np.ndarray, kappa: np.ndarray, dt_s: float, Ad: np.ndarray, Bd: np.ndarray, hz: np.ndarray,
             zbar: np.ndarray) -> None:
        """Roll out and linearise along the plan (`_plan_true`); arrays filled in place."""
        _plan_true(pv, lag, vx, vxt, yaw0, z0, ubar, kappa, dt_s, self.tv, self.tp, Ad, Bd, hz, zbar)

    def one_step(self, pv: np.ndarray, lag: bool, vx: float, vxt: float, yaw0: float, z0: np.ndarray, u: float,
                 kappa0: float, dt_s: float) -> np.ndarray:
        """The model's exact one-step solution (RK4, nonlinear kinematics, curvature held), z after dt_s."""
        out = np.empty(_NZ)
        _rk4(self.tv, self.tp, lag, pv[6], vx, vxt, yaw0, kappa0, z0, u, dt_s, _RK4_SUBSTEPS, out)
        return out


class LtvMpc(PathTrackingMpc):
    """`PathTrackingMpc` predicting with one model per horizon step along the shifted previous plan.

    Parameters
    ----------
    model
        The nominal bicycle (`TrueLateral` replaces its lateral rows; a learned residual adds to them).
    config
        Structure and tuning; ``frame="path"`` and ``discretisation="euler"`` only.
    lateral
        The lateral model: has ``plan(...)`` and ``one_step(...)`` like `TrueLateral`.
    """

    def __init__(self, model: BicycleParams, config: MpcConfig, lateral) -> None:
        if config.frame != "path" or config.discretisation != "euler":
            raise UsageError("the per-step (LTV) MPC needs frame = 'path' and discretisation = 'euler', got "
                             f"{config.frame!r} / {config.discretisation!r}")
        super().__init__(model, config)
        self.lateral = lateral
        n, nc = config.horizon_steps, config.control_horizon_steps
        self._Ad_seq = np.zeros((n, _NZ, _NZ))
        self._Bd_seq = np.zeros((n, _NZ))
        self._hz_seq = np.zeros((n, _NZ))
        self._zbar = np.zeros((n + 1, _NZ))
        self._ubar = np.zeros(n)
        self._inc = np.zeros(n)
        self._Th = np.zeros((n, nc, 2))
        self._yf = np.zeros((n, 2))

    def shifted_plan(self, u_prev: float) -> np.ndarray:
        """Inputs of the previous plan shifted by one step, rad: ``ū_k = u_prev + Σ_{i=1..k+1} Δu_i``."""
        nc = self.config.control_horizon_steps
        inc = self._inc
        inc[:] = 0.0
        inc[:nc - 1] = self._du_seq[1:nc]
        np.cumsum(inc, out=self._ubar)
        self._ubar += u_prev
        return self._ubar

    def _build(self, state: VehicleState, ref: HorizonReference, e_psi0: float,
               disturbance: PredictionDisturbance | None, u_prev: float) -> None:
        if disturbance is not None:
            raise UsageError("the per-step (LTV) MPC takes no injected disturbance: its model is the lateral model")
        cfg = self.config
        z0 = self._z0(state, ref, e_psi0)
        vx = state.vx_mps
        ubar = self.shifted_plan(u_prev)
        self.lateral.plan(np.array(self._pvals), self._lag, vx, max(abs(vx), self.slip_speed_floor_mps),
                          state.yaw_rad, z0, ubar, ref.curvature_1pm, cfg.dt_s, self._Ad_seq, self._Bd_seq,
                          self._hz_seq, self._zbar)
        _assemble_ltv(self._Ad_seq, self._Bd_seq, self._hz_seq, z0, self._qp_idx, self._world_idx, u_prev,
                      self._y_ref, self._qw, cfg.r_steer_rate, cfg.control_horizon_steps, self._P_rows, self._P_cols,
                      self._slack_w, self._Cc, self._env_c, self._env_pos, self._env_ai, self._env_aj, self._env_eo,
                      self._q_buf, self._Px_buf, self._Ax_buf, self._Tc, self._fc, self._zw_buf, self._bw_buf,
                      self._Th, self._yf)
        self._z0_plan = z0

    def _rollout_plan(self, inputs_rad: np.ndarray, with_disturbance: bool) -> np.ndarray:
        """The last step's per-step models rolled out over ``inputs_rad``: z[k+1] = A_k z[k] + B_k u[k] + d_k
        (no injected disturbance here: ``with_disturbance`` changes nothing)."""
        n = len(inputs_rad)
        z = np.empty((n + 1, _NZ))
        z[0] = self._z0_plan
        for k in range(n):
            z[k + 1] = self._Ad_seq[k] @ z[k] + self._Bd_seq[k] * inputs_rad[k] + self._hz_seq[k]
        return z

    def one_step(self, state: VehicleState, ref: HorizonReference, steer_rad: float) -> VehicleState:
        """The lateral model's one-step prediction of the state after ``dt_s`` with ``steer_rad`` held, world frame."""
        e_psi0 = (ref.heading_error_rad + math.pi) % (2.0 * math.pi) - math.pi
        z0 = self._z0(state, ref, e_psi0)
        vx = state.vx_mps
        z1 = self.lateral.one_step(np.array(self._pvals), self._lag, vx, max(abs(vx), self.slip_speed_floor_mps),
                                   state.yaw_rad, z0, float(steer_rad), float(ref.curvature_1pm[0]), self.config.dt_s)
        return VehicleState(
            x_m=state.x_m + float(z1[_X]), y_m=state.y_m + float(z1[_Y]), yaw_rad=state.yaw_rad + float(z1[_PSI]),
            vx_mps=vx, vy_mps=float(z1[_VY]), yaw_rate_radps=float(z1[_R]),
            steer_rad=float(z1[_D]) if self._lag else float(steer_rad),
        )
