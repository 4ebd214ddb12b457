"""The bicycle model `predcomp.control.mpc.PathTrackingMpc` predicts with.

The paper's 3-DOF bicycle with linear tyres and small angles (Jiang et al. eq. (2)), with an
optional first-order steering-lag state, in world and path-frame coordinates at once
(`continuous_model`: linearised at the current state with analytic Jacobians); its
discretisation by Euler, as the paper does, or by exact zero-order hold (`discretise`); the
exact one-step solution of the linear model (`_exact_step`); and the error
``e = actual - predicted`` of a one-step prediction, the quantity the estimator learns
(`prediction_error`, `lateral_prediction_error_m`). Separate from the controller because
the trace's prediction errors (`predcomp.sim.driver`), the controller stacks' exact one-step
model (`predcomp.control.controllers.model_one_step`) and the benchmarks use it without a QP.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import scipy.linalg

from predcomp.scalar import wrap_angle_rad
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState

# Index of each variable in the full model state z used to build every sub-model.
# X, Y, PSI are deviations from the current world pose; EY, EPSI are path-frame errors.
_X, _Y, _PSI, _EY, _EPSI, _VY, _R, _D = range(8)
_NZ = 8
_NW = 2  # exogenous inputs w = [1 (affine term of the linearisation), path curvature]


def lateral_prediction_error_m(actual: VehicleState, predicted: VehicleState, path_heading_rad: float) -> float:
    """Signed lateral component of ``e = actual - predicted`` in the path frame, m.

    Parameters
    ----------
    actual, predicted
        The state reached and the MPC's prediction of it (world frame).
    path_heading_rad
        Path tangent direction at the point of interest, rad CCW from +x.

    Returns
    -------
    float
        Projection of the CG position error on the path's left normal
        (``-sin h, cos h``): positive when the car ended up left of the prediction.
    """
    ex = actual.x_m - predicted.x_m
    ey = actual.y_m - predicted.y_m
    return -math.sin(path_heading_rad) * ex + math.cos(path_heading_rad) * ey


def prediction_error(actual: VehicleState, predicted: VehicleState) -> np.ndarray:
    """Full one-step predictive error ``actual - predicted`` (world frame).

    Returns
    -------
    numpy.ndarray
        (dx_m, dy_m, dyaw_rad wrapped to (-pi, pi], dvy_mps, dyaw_rate_radps).
    """
    dyaw = _wrap(actual.yaw_rad - predicted.yaw_rad)
    return np.array([actual.x_m - predicted.x_m, actual.y_m - predicted.y_m, dyaw,
                     actual.vy_mps - predicted.vy_mps, actual.yaw_rate_radps - predicted.yaw_rate_radps])


def _wrap(angle):
    """Wrap an angle (scalar or array), rad, to [-pi, pi)."""
    if type(angle) is float:  # the per-step scalar: Python's % is numpy's mod, without its overhead
        return wrap_angle_rad(angle)
    out = np.mod(np.asarray(angle, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    return float(out) if out.ndim == 0 else out


@numba.njit(cache=True)
def _model_kernel(m, iz, a, b, cf, cr, tau, lag, vx, vxt, yaw, vy0, ep0, ey0, kappa0):
    """`continuous_model` on plain floats (compiled)."""
    Ac = np.zeros((_NZ, _NZ))
    Bc = np.zeros(_NZ)
    Ec = np.zeros((_NZ, _NW))
    s, c = math.sin(yaw), math.cos(yaw)
    # World kinematics, paper eq. (2): dX = vx cos(yaw) - vy sin(yaw), dY = vx sin(yaw) + vy cos(yaw),
    # linearised about (yaw, vy0); affine terms make the model exact at the point.
    Ac[_X, _PSI] = -vx * s - vy0 * c
    Ac[_X, _VY] = -s
    Ec[_X, 0] = vx * c  # f0 - J z0 with the yaw deviation 0: (vx c - vy0 s) - (-s) vy0
    Ac[_Y, _PSI] = vx * c - vy0 * s
    Ac[_Y, _VY] = c
    Ec[_Y, 0] = vx * s
    Ac[_PSI, _R] = 1.0
    # Path-frame kinematics (Rajamani 2012 §2.5, no small-angle on e_psi):
    # de_y = vx sin(e_psi) + vy cos(e_psi);  de_psi = r - kappa * ds,
    # ds = (vx cos e_psi - vy sin e_psi) / (1 - kappa e_y) frozen at the current state.
    se, ce = math.sin(ep0), math.cos(ep0)
    Ac[_EY, _EPSI] = vx * ce - vy0 * se
    Ac[_EY, _VY] = ce
    Ec[_EY, 0] = (vx * se + vy0 * ce) - Ac[_EY, _EPSI] * ep0 - ce * vy0
    Ac[_EPSI, _R] = 1.0
    denom = max(1.0 - kappa0 * ey0, 0.1)
    Ec[_EPSI, 1] = -(vx * ce - vy0 * se) / denom
    # Lateral dynamics, paper eq. (2) with per-axle stiffness (Cf = 2 C_cf) and small angles:
    # m dvy = -m vx r + Cf (δ - (vy + a r)/vx) + Cr (b r - vy)/vx
    # Iz dr = a Cf (δ - (vy + a r)/vx) - b Cr (b r - vy)/vx
    Ac[_VY, _VY] = -(cf + cr) / (m * vxt)
    Ac[_VY, _R] = -vx + (b * cr - a * cf) / (m * vxt)
    Ac[_R, _VY] = (b * cr - a * cf) / (iz * vxt)
    Ac[_R, _R] = -(a * a * cf + b * b * cr) / (iz * vxt)
    if lag:
        # first-order actuator: dδ = (u - δ) / tau
        Ac[_VY, _D] = cf / m
        Ac[_R, _D] = a * cf / iz
        Ac[_D, _D] = -1.0 / tau
        Bc[_D] = 1.0 / tau
    else:
        Bc[_VY] = cf / m
        Bc[_R] = a * cf / iz
    return Ac, Bc, Ec


def continuous_model(
    params: BicycleParams, state: VehicleState, *, lag: bool, path_heading_error_rad: float,
    lateral_error_m: float, curvature0_1pm: float, min_speed_mps: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linearisation of the MPC model at the current state, continuous time.

    The full state is z = (X, Y, yaw, e_y, e_psi, vy, r, δ) with X, Y, yaw as
    deviations from the current pose; exogenous input w = (1, κ).
    ``dz/dt ≈ Ac z + Bc u + Ec w`` (exact at the linearisation point).

    Returns
    -------
    Ac (8, 8), Bc (8,), Ec (8, 2)
        In SI units. Without ``lag`` the δ row is zero and u acts on vy, r directly.
    """
    m, iz = params.mass_kg, params.yaw_inertia_kgm2
    a, b = params.cg_to_front_m, params.cg_to_rear_m
    cf, cr = params.cornering_stiffness_front_npr, params.cornering_stiffness_rear_npr
    vx = state.vx_mps
    vxt = max(abs(vx), min_speed_mps)  # speed in the tyre slip terms (1/vx)
    yaw, vy0 = state.yaw_rad, state.vy_mps
    ep0 = path_heading_error_rad

    ey0, kappa0 = lateral_error_m, curvature0_1pm
    return _model_kernel(m, iz, a, b, cf, cr, params.steer_lag_s, lag, vx, vxt, yaw, vy0, ep0, ey0, kappa0)


@numba.njit(cache=True)
def _euler(Ac, Bc, Ec, dt_s):
    """Paper §III-C: A = I + T Ac, B = T Bc (and E = T Ec)."""
    return np.eye(Ac.shape[0]) + dt_s * Ac, dt_s * Bc, dt_s * Ec


def discretise(
    Ac: np.ndarray, Bc: np.ndarray, Ec: np.ndarray, dt_s: float, method: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discretise ``dz = Ac z + Bc u + Ec w`` with u, w held over the step.

    ``"euler"``: paper §III-C, A = I + T Ac, B = T Bc. ``"zoh"``: exact,
    ``expm([[Ac, Bc, Ec], [0, 0, 0]] T)`` (Van Loan 1978).
    """
    n = Ac.shape[0]
    if method == "euler":
        return np.eye(n) + dt_s * Ac, dt_s * Bc, dt_s * Ec
    k = 1 + Ec.shape[1]
    return _zoh(Ac, Bc, Ec, dt_s, np.zeros((n + k, n + k)))


def _zoh(Ac, Bc, Ec, dt_s, M):
    """`discretise` ``"zoh"`` with the Van Loan matrix built in ``M`` ((n+1+nw) square,
    zero below row n; overwritten)."""
    n = Ac.shape[0]
    M[:n, :n] = Ac
    M[:n, n] = Bc
    M[:n, n + 1:] = Ec
    np.multiply(M, dt_s, out=M)  # the same products as M * dt_s, without a temporary
    Md = scipy.linalg.expm(M)
    return Md[:n, :n], Md[:n, n].copy(), Md[:n, n + 1:]


@numba.njit(cache=True)
def _exact_step(Ac, Bc, Ec, z0, u, w, dt_s, out):
    """Exact solution after ``dt_s`` of ``dz = Ac z + Bc u + Ec w`` (u, w held) from z0, in ``out``.

    The action of the Van Loan exponential of `discretise` ``"zoh"`` on (z0, u, w)
    without forming it (Al-Mohy & Higham 2011 idea, plain form): the step is cut into
    2^s pieces h with ``|Ac h|_inf <= 0.5`` and each is the Taylor series
    ``z + sum_k h^k / k! Ac^(k-1) (Ac z + f)``, f = Bc u + Ec w, summed until a term
    no longer changes the sum (roundoff level, like the Padé of scipy's expm).
    """
    n = Ac.shape[0]
    f = np.empty(n)
    norm = 0.0
    for a in range(n):
        acc = Bc[a] * u
        row = 0.0
        for c in range(w.shape[0]):
            acc += Ec[a, c] * w[c]
        for c in range(n):
            row += abs(Ac[a, c])
        f[a] = acc
        norm = max(norm, row)
    if not math.isfinite(norm) or norm * dt_s > 2.0 ** 19:  # not a vehicle model: no answer
        out[:] = np.nan
        return
    pieces = 1
    h = dt_s
    while norm * h > 0.5:
        h *= 0.5
        pieces *= 2
    z = z0.copy()
    term = np.empty(n)
    nxt = np.empty(n)
    for _ in range(pieces):
        for a in range(n):
            acc = f[a]
            for c in range(n):
                acc += Ac[a, c] * z[c]
            term[a] = h * acc
            out[a] = z[a] + term[a]
        for k in range(2, 60):
            changed = False
            for a in range(n):
                acc = 0.0
                for c in range(n):
                    acc += Ac[a, c] * term[c]
                nxt[a] = acc * h / k
            for a in range(n):
                term[a] = nxt[a]
                new = out[a] + term[a]
                if new != out[a]:
                    changed = True
                out[a] = new
            if not changed:
                break
        for a in range(n):
            z[a] = out[a]


def rollout(Ad: np.ndarray, Bd: np.ndarray, Ed: np.ndarray, z0: np.ndarray, dz: np.ndarray,
            curvature_1pm: np.ndarray, inputs_rad: np.ndarray) -> np.ndarray:
    """The discretised model's states over a horizon: ``z[k+1] = Ad z[k] + Bd u[k] + Ed (1, κ[k]) + dz``.

    Parameters
    ----------
    Ad, Bd, Ed
        Discrete model (`discretise`), (8, 8), (8,), (8, 2).
    z0
        Initial full state (X, Y, yaw deviations, e_y, e_psi, vy, r, δ), SI units.
    dz
        Additive per-step disturbance on z (`predcomp.control.mpc.PredictionDisturbance`), (8,).
    curvature_1pm
        Path curvature of each step (at least ``len(inputs_rad)`` values), 1/m.
    inputs_rad
        Input of each step, rad.

    Returns
    -------
    numpy.ndarray
        (len(inputs_rad) + 1, 8): z0 then the state after each step.
    """
    n = len(inputs_rad)
    z = np.empty((n + 1, z0.size))
    z[0] = z0
    for k in range(n):
        z[k + 1] = Ad @ z[k] + Bd * inputs_rad[k] + Ed[:, 0] + Ed[:, 1] * curvature_1pm[k] + dz
    return z
