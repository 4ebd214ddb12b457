"""The MPC's prediction with a learned lateral-dynamics residual, weighted by its uncertainty and its record.

`LearnedLateral` is the lateral model of `predcomp.control.ltv_mpc.LtvMpc` for
``mpc+elm-dynamics``: the MPC's own Euler step F_d of its (mismatched) bicycle plus
``w_k g r(x_k, u_k)`` on the lateral-velocity and yaw-rate rows, r the ELM of
`predcomp.learning.dynamics`, evaluated and linearised (its analytic Jacobian) at every
step of the plan, so it enters through the same per-step matrices as the true-model
ceiling. g is the model's selected gain; ``w_k = trust · min(1, leverage_ref / leverage_k)``:
the ridge posterior's leverage ``hᵀ(HᵀH + I/C)⁻¹h`` shrinks it where the data were thin,
and the online trust ``clip(1 - EWMA|e1|² / EWMA|e0|², 0, 1)`` (e0 = x_next - F_d, e1 =
e0 - r, realised one-step errors of the lateral rows, normalised by the residual's scale)
fades it where it has not been helping lately (and, where the model names the MPC its gain
was checked against, blends the command towards that MPC's:
`predcomp.control.controllers.TrustBlendStack`). This module also computes the training
targets ``x_next - F_d(x, u)`` from a trace (`residual_targets`).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pandas as pd

from predcomp.control.ltv_mpc import _nominal_step, _set_row
from predcomp.control.mpc import MpcConfig, slip_speed_floor_mps
from predcomp.control.prediction_model import _D, _NZ, _R, _VY, _model_kernel
from predcomp.errors import UsageError
from predcomp.learning.dynamics import INPUTS, DynamicsResidual, source_run
from predcomp.vehicle.bicycle import BicycleParams

#: Time constant of the online trust's averages, s.
TRUST_TAU_S = 1.0


@numba.njit(cache=True)
def _nominal_lateral_next(pv, lag, vx, vxt, vy, r, delta, u, dt):
    """(vy, r) after one Euler step of the MPC's bicycle (F_d's lateral rows)."""
    Ac, Bc, _ = _model_kernel(pv[0], pv[1], pv[2], pv[3], pv[4], pv[5], pv[6], lag, vx, vxt, 0.0, vy, 0.0, 0.0, 0.0)
    dvy = Ac[_VY, _VY] * vy + Ac[_VY, _R] * r + Ac[_VY, _D] * delta + Bc[_VY] * u
    dr = Ac[_R, _VY] * vy + Ac[_R, _R] * r + Ac[_R, _D] * delta + Bc[_R] * u
    return vy + dt * dvy, r + dt * dr


@numba.njit(cache=True)
def _inputs(vxt, vy, r, delta, x):
    """The residual's inputs (`predcomp.learning.dynamics.INPUTS`) into x: vy / vx, r / vx, δ."""
    x[0] = vy / vxt
    x[1] = r / vxt
    x[2] = delta


@numba.njit(cache=True)
def _elm(W, bias, beta, in_mean, in_scale, out_mean, out_scale, cov, x, res, jac):
    """The odd residual ``(f(x) - f(-x)) / 2`` (`predcomp.learning.dynamics.DynamicsResidual.predict`)
    into res, its Jacobian into jac (2, 3); returns the larger leverage of x and -x (``cov``: the
    upper Cholesky factor of the posterior covariance; an empty one skips the leverage, 0)."""
    nin = x.shape[0]
    xm = -x
    r2 = np.empty(2)
    j2 = np.empty((2, nin))
    lev = _elm_raw(W, bias, beta, in_mean, in_scale, out_mean, out_scale, cov, x, res, jac)
    lev_m = _elm_raw(W, bias, beta, in_mean, in_scale, out_mean, out_scale, cov, xm, r2, j2)
    for o in range(2):
        res[o] = 0.5 * (res[o] - r2[o])
        for i in range(nin):
            jac[o, i] = 0.5 * (jac[o, i] + j2[o, i])
    return max(lev, lev_m)


@numba.njit(cache=True)
def _elm_raw(W, bias, beta, in_mean, in_scale, out_mean, out_scale, cov, x, res, jac):
    """f(x) (SI) of the ELM into res, ∂f/∂x into jac (2, n); returns the leverage hᵀ (UᵀU) h (``cov`` = U)."""
    nh, nin = W.shape
    h = np.empty(nh)
    s = np.empty(nin)
    for i in range(nin):
        s[i] = (x[i] - in_mean[i]) / in_scale[i]
    for o in range(2):
        res[o] = 0.0
        for i in range(nin):
            jac[o, i] = 0.0
    for j in range(nh):
        a = bias[j]
        for i in range(nin):
            a += W[j, i] * s[i]
        hj = 0.5 * (1.0 + math.tanh(0.5 * a))  # the logistic function, as `elm.hidden_output`
        h[j] = hj
        d = hj * (1.0 - hj)
        for o in range(2):
            res[o] += beta[j, o] * hj
            for i in range(nin):
                jac[o, i] += beta[j, o] * d * W[j, i]
    for o in range(2):
        res[o] = out_mean[o] + out_scale[o] * res[o]
        for i in range(nin):
            jac[o, i] *= out_scale[o] / in_scale[i]
    if cov.shape[0] == 0:
        return 0.0
    v = np.dot(cov, h)  # hᵀ cov h = |Uh|² with cov = UᵀU (``cov`` holds U): one BLAS gemv, the plan's largest cost
    return float(np.dot(v, v))


@numba.njit(cache=True)
def _plan_learned(pv, lag, vx, vxt, yaw0, z0, ubar, kappa, dt, W, bias, beta, in_mean, in_scale, out_mean,
                  out_scale, cov, lev_ref, weight, Ad, Bd, hz, zbar, w_out):
    """`predcomp.control.ltv_mpc._plan_true` with F_d + w_k r in place of the true lateral rows."""
    n = ubar.shape[0]
    res = np.empty(2)
    jr = np.empty((2, 3))
    x = np.empty(3)
    jac = np.empty(_NZ)
    for a in range(_NZ):
        zbar[0, a] = z0[a]
    for k in range(n):
        z = zbar[k]
        u = ubar[k]
        _nominal_step(pv, lag, vx, vxt, yaw0, z, kappa[k], dt, Ad[k], Bd[k], hz[k])
        delta = z[_D] if lag else u
        _inputs(vxt, z[_VY], z[_R], delta, x)
        lev = _elm(W, bias, beta, in_mean, in_scale, out_mean, out_scale, cov, x, res, jr)
        w = weight * min(1.0, lev_ref / max(lev, 1e-300))
        w_out[k] = w
        if w != 0.0:
            for o in range(2):
                row = _VY if o == 0 else _R
                nxt = hz[k, row] + Bd[k, row] * u
                for j in range(_NZ):
                    jac[j] = Ad[k, row, j]
                    nxt += Ad[k, row, j] * z[j]
                jac[_VY] += w * jr[o, 0] / vxt  # through the inputs vy / vx, r / vx, δ
                jac[_R] += w * jr[o, 1] / vxt
                ju = Bd[k, row]
                if lag:
                    jac[_D] += w * jr[o, 2]
                else:
                    ju += w * jr[o, 2]
                _set_row(Ad[k], Bd[k], hz[k], z, u, row, nxt + w * res[o], jac, ju)
        for a in range(_NZ):
            acc = hz[k, a] + Bd[k, a] * u
            for c in range(_NZ):
                acc += Ad[k, a, c] * z[c]
            zbar[k + 1, a] = acc


class LearnedLateral:
    """F_d plus the weighted learned residual, for `predcomp.control.ltv_mpc.LtvMpc`.

    Parameters
    ----------
    model
        The fitted residual (its ``gain`` multiplies everything).
    dt_s
        Control period, s (the trust's averaging).
    """

    def __init__(self, model: DynamicsResidual, dt_s: float):
        self.model = model
        m = model
        self._arrays = (np.ascontiguousarray(m.weights), np.ascontiguousarray(m.biases), np.ascontiguousarray(m.beta),
                        m.inputs.mean.astype(float), m.inputs.scale.astype(float), m.outputs.mean.astype(float),
                        m.outputs.scale.astype(float), np.ascontiguousarray(np.linalg.cholesky(m.cov).T))
        self._alpha = min(1.0, dt_s / TRUST_TAU_S)
        self._norm = 1.0 / m.outputs.scale ** 2
        self._no_cov = np.zeros((0, 0))  # `_elm` without the leverage
        self._jac = np.empty((2, 3))
        self.w_horizon = np.zeros(0)
        self.reset()

    def reset(self) -> None:
        """Trust back to its held-out value; no step remembered."""
        self._e0 = float(np.sum(self.model.nominal_ms * self._norm))
        self._e1 = float(np.sum(self.model.residual_ms * self._norm))
        self._last: tuple | None = None

    @property
    def trust(self) -> float:
        """``clip(1 - EWMA|e1|² / EWMA|e0|², 0, 1)``."""
        return min(1.0, max(0.0, 1.0 - self._e1 / self._e0)) if self._e0 > 0.0 else 0.0

    def plan(self, pv, lag, vx, vxt, yaw0, z0, ubar, kappa, dt_s, Ad, Bd, hz, zbar) -> None:
        """Roll out and linearise along the plan (`_plan_learned`); arrays filled in place."""
        if self.w_horizon.size != ubar.size:
            self.w_horizon = np.zeros(ubar.size)
        _plan_learned(pv, lag, vx, vxt, yaw0, z0, ubar, kappa, dt_s, *self._arrays, self.model.leverage_ref,
                      self.model.gain * self.trust, Ad, Bd, hz, zbar, self.w_horizon)

    def one_step(self, pv, lag, vx, vxt, yaw0, z0, u, kappa0, dt_s) -> np.ndarray:
        """The QP's own one-step prediction (F_d + w r, `_plan_learned` over one step)."""
        Ad, Bd, hz, zbar = np.zeros((1, _NZ, _NZ)), np.zeros((1, _NZ)), np.zeros((1, _NZ)), np.zeros((2, _NZ))
        _plan_learned(pv, lag, vx, vxt, yaw0, z0, np.array([u]), np.array([kappa0, kappa0]), dt_s, *self._arrays,
                      self.model.leverage_ref, self.model.gain * self.trust, Ad, Bd, hz, zbar, np.zeros(1))
        return zbar[1].copy()

    def observe(self, pv, lag, vxt, dt_s, vx, vy, r, delta) -> None:
        """Update the trust with the one-step errors realised since the remembered step."""
        if self._last is not None:
            vx0, vy0, r0, d0, u0, vxt0 = self._last
            nvy, nr = _nominal_lateral_next(pv, lag, vx0, vxt0, vy0, r0, d0, u0, dt_s)
            e0 = np.array([vy - nvy, r - nr])
            res = np.empty(2)
            x = np.empty(3)
            _inputs(vxt0, vy0, r0, d0 if lag else u0, x)
            _elm(*self._arrays[:7], self._no_cov, x, res, self._jac)
            e1 = e0 - res
            a = self._alpha
            self._e0 += a * (float(np.sum(e0 * e0 * self._norm)) - self._e0)
            self._e1 += a * (float(np.sum(e1 * e1 * self._norm)) - self._e1)
        self._last = None

    def remember(self, vx, vy, r, delta, u, vxt) -> None:
        """The state and input of this step, for the next `observe`."""
        self._last = (vx, vy, r, delta, u, vxt)


def residual_targets(table: pd.DataFrame, params: BicycleParams, config: MpcConfig) -> pd.DataFrame:
    """Training rows of the residual from a trace table (`predcomp.experiments.runs.collect`).

    Each row of a run with its successor: `INPUTS` of the step, and the realised
    ``x_next - F_d(x, u)`` of (vy, r) with F_d the MPC's Euler step of ``params`` (the
    input u is the command applied, dither included). Rows whose successor is missing
    (last of a run, non-finite) are dropped. Columns: ``run`` (the source run kept),
    `INPUTS`, ``res_vy_mps``, ``res_yaw_rate_radps``.
    """
    need = ("run", "vx_mps", "vy_mps", "yaw_rate_radps", "steer_actual_rad", "steer_cmd_rad")
    missing = [c for c in need if c not in table.columns]
    if missing:
        raise UsageError(f"residual targets: table lacks {', '.join(missing)}")
    lag = config.model == "lag"
    pv = np.array([params.mass_kg, params.yaw_inertia_kgm2, params.cg_to_front_m, params.cg_to_rear_m,
                   params.cornering_stiffness_front_npr, params.cornering_stiffness_rear_npr,
                   params.steer_lag_s if lag else 1.0])
    floor = slip_speed_floor_mps(params, config)
    out = []
    for run, part in table.groupby("run", sort=False):
        v = part[list(need[1:])].to_numpy(dtype=float)
        for k in range(len(v) - 1):
            vx, vy, r, d, u = v[k]
            nxt = v[k + 1]
            if not (np.all(np.isfinite(v[k])) and np.all(np.isfinite(nxt))):
                continue
            vxt = max(abs(vx), floor)
            nvy, nr = _nominal_lateral_next(pv, lag, vx, vxt, vy, r, d, u, config.dt_s)
            out.append((str(run), vy / vxt, r / vxt, d if lag else u, nxt[1] - nvy, nxt[2] - nr))
    cols = ["run", *INPUTS, "res_vy_mps", "res_yaw_rate_radps"]
    df = pd.DataFrame(out, columns=cols)
    df["source"] = df["run"].map(source_run)
    return df
