"""Linear time-varying MPC for lateral path tracking (Jiang et al. §III-C), on DAQP or OSQP.

This module owns the controller: its configuration (`MpcConfig`), the Δu-augmented
condensed QP (eqs. (4)–(6)) with soft steering bounds, the rate limit inside the QP and a
soft tyre envelope (each axle's predicted slip angle within its limit, `slip_limits_rad`:
without it the MPC steers into rear-axle saturation near the limit and diverges), the
fallback when the QP fails, and the MPC's one-step prediction of the next vehicle state
(`MpcResult.predicted_next`). Its model (`predcomp.control.prediction_model`) has by
default a steering-lag state (``model="lag"``) and a path-aligned frame with curvature
feed-forward (``frame="path"``), so any route geometry works; the paper's model as is
(``model="paper"``) and frame (``frame="global"``, paths roughly along +x) stay selectable
for the paper reproduction. The QP is set up once in `predcomp.control.qp`; only its
changed data (P, q, bounds, the envelope rows of A: `predcomp.control.condensing`) are
updated each step, its sparsity pattern never changes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import struct
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp

from predcomp.control.condensing import _all_finite, _assemble, _envelope_bounds, _envelope_misses, _shift
from predcomp.control.prediction_model import (
    _D,
    _EPSI,
    _EY,
    _NW,
    _NZ,
    _PSI,
    _R,
    _VY,
    _X,
    _Y,
    _euler,
    _model_kernel,
    _wrap,
    rollout,
    _zoh,
)
from predcomp.control.qp import QP_SOLVERS, QpResult, QpSettings, QpSolver
from predcomp.errors import UsageError
from predcomp.road.course import HorizonReference
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState
from predcomp.vehicle.vehicles import GRAVITY_MPS2

logger = logging.getLogger(__name__)

# Envelope rows are enforced where the predicted (normalised) slip reaches this share of
# the limit under no change or the previous plan; a solution that violates a loose row
# beyond _ENVELOPE_MISS_TOL triggers one more solve with every row enforced.
_ENVELOPE_MARGIN = 0.5
_ENVELOPE_MISS_TOL = 1e-3


@dataclass(frozen=True)
class MpcConfig:
    """Tuning and structure of `PathTrackingMpc` (SI units).

    Attributes
    ----------
    dt_s
        Controller sample time T, s.
    horizon_steps
        Prediction horizon Np (steps).
    control_horizon_steps
        Control horizon Nc <= Np; Δu = 0 after it (the input is held).
    q_lateral
        Weight on the lateral output (path: lateral error e_y; global: Y), 1/m².
    q_heading
        Weight on the heading output (path: heading error; global: yaw), 1/rad².
    r_steer_rate
        Weight on each steering increment Δu (rad per step), 1/rad².
    steer_max_rad
        Bound on the MPC's steering output |u| (road-wheel angle), rad (soft, slack).
    steer_rate_max_radps
        Bound on |Δu| / T, rad/s (hard; Δu = 0 always satisfies it).
    model
        ``"lag"``: bicycle + first-order steering actuator (needs
        ``BicycleParams.steer_lag_s > 0``); the input is the steering command.
        ``"paper"``: the paper's model as is; the input is the road-wheel angle.
    frame
        ``"path"``: states (e_y, e_psi, vy, r[, δ]) w.r.t. the reference, curvature
        feed-forward. ``"global"``: states (Y, yaw, vy, r[, δ]) as in the paper;
        tracks the reference's y and heading, so only for paths roughly along +x.
    discretisation
        ``"euler"`` (paper: A = I + T A_c, B = T B_c) or ``"zoh"`` (exact, matrix
        exponential; better conditioned at low speed). Under ZOH the path curvature of
        each predicted step is its mean over the step, and the envelope checks the rear
        axle from the second predicted step (see `PathTrackingMpc`).
    slack_weight
        Quadratic and linear weight of the steering-bound slack.
    slip_envelope
        Soft-bound the predicted slip angle of each axle over the horizon,
        ``|alpha| <= alpha_max`` (`slip_limits_rad`): past it the tyre gives little more
        force for more slip while the linear model promises it (near the limit an MPC
        without the bound steers into rear-axle saturation and diverges). Front:
        ``alpha_f = δ - (vy + a r)/vx``, rear: ``alpha_r = (b r - vy)/vx``
        (Rajamani 2012 eq. 2.23-2.24); the handling envelope of Beal & Gerdes 2013
        (IEEE TCST 21(4)) in slip-angle form.
    friction_mu
        Road friction the envelope assumes.
    envelope_slip_deg
        Slip angle limit of both axles on a μ = 1 road, deg; the limit is μ times it
        (a Magic Formula tyre's force curve scales in slip with μ: ``B_y = K_y / (C_y μ
        F_z)``). 3.0°: where a passenger-car tyre reaches 90 % of its peak force (the
        published MF 6.1 205/60R15 set, Pacejka 2012 App. 3, at the presets' static
        loads: 2.6-3.3°; its peak is at 5.0-6.2°). It does not depend on the model's
        (mismatched) stiffness. The peak itself (5.5°) was measured too loose: 19 of 32
        tuning combinations lost a training DLC and every paper-DLC run was unstable.
        None: the linear tyre's ``μ F_z / C`` of the MPC's own model, predcomp's former
        limit (1.35° on the default sedan's rear axle with the 1.3x stiffness mismatch,
        binding from 0.4 g).
    envelope_slack_weight
        Quadratic and linear weight of each axle's envelope slack (one slack per axle,
        shared by the horizon: the largest violation, in units of the limit, is
        penalised).
    envelope_stride_steps
        Check the envelope at predicted steps 1, 1 + stride, 1 + 2 stride, ... and the
        last (1 = every step; larger strides are cheaper, but the plan may then exceed
        the envelope between the checked steps).
    shift_warm_start
        Warm-start OSQP from the previous solution shifted by one step (primal and
        dual) instead of the unshifted previous iterate.
    max_consecutive_failures
        After this many consecutive QP failures the result status is ``"failed"``.
    osqp_max_iter, osqp_eps
        OSQP iteration limit and absolute = relative tolerance. 1e-4 (chosen on
        near-limit validation manoeuvres, not the paper DLC): fewer max-iteration
        failures than 1e-5; the first move then agrees with an interior-point solution
        of the same QP to a few 1e-6 rad (p50) and ~1e-2 rad at worst near the limit
        (`benchmarks/bench_mpc.py`).
    min_speed_mps
        Speed floor used in the tyre slip terms (1/vx) of the model, m/s.
    qp_solver
        QP backend (`predcomp.control.qp.QP_SOLVERS`). ``"daqp"`` (default): dense dual active
        set, exact to its 1e-6 tolerance; in the closed loop on the paper DLC at 75 km/h
        its step p99 was 0.17 ms against OSQP's 6.7 ms (OSQP's ADMM needs ~2300
        iterations on slip-envelope steps) with the same tracking (`benchmarks/bench_mpc.py`).
        ``"osqp"``: the former backend (``osqp_max_iter``, ``osqp_eps``); capping its
        iterations to bound the step (400) doubled the paper-DLC RMS error, so it is kept
        for comparison, not as a bounded controller. ``osqp_eps`` also scales the
        wrapper's constraint check under DAQP.
    daqp_max_iter
        DAQP's limit on active-set changes per solve: the bound of the step. The
        closed-loop DLCs needed at most 8 warm / 25 cold; at the limit the QP counts as
        failed (`MpcResult.degraded`): the same QP without the envelope, then the
        shifted previous plan.
    """

    dt_s: float = 0.05
    horizon_steps: int = 25
    control_horizon_steps: int = 10
    q_lateral: float = 10.0
    q_heading: float = 2.0
    r_steer_rate: float = 50.0
    steer_max_rad: float = 0.5
    steer_rate_max_radps: float = 0.5
    model: Literal["lag", "paper"] = "lag"
    frame: Literal["path", "global"] = "path"
    discretisation: Literal["euler", "zoh"] = "euler"
    slack_weight: float = 1e5
    slip_envelope: bool = True
    friction_mu: float = 1.0
    envelope_slip_deg: float | None = 3.0
    envelope_slack_weight: float = 1e3
    envelope_stride_steps: int = 1
    shift_warm_start: bool = True
    max_consecutive_failures: int = 10
    osqp_max_iter: int = 4000
    osqp_eps: float = 1e-4
    min_speed_mps: float = 1.0
    qp_solver: str = "daqp"
    daqp_max_iter: int = 100

    def __post_init__(self) -> None:
        p: list[str] = []
        if self.qp_solver not in QP_SOLVERS:
            p.append(f"qp_solver must be one of {', '.join(QP_SOLVERS)}, got {self.qp_solver!r}")
        if not self.dt_s > 0:
            p.append(f"dt_s must be > 0, got {self.dt_s}")
        if self.horizon_steps < 1:
            p.append(f"horizon_steps must be >= 1, got {self.horizon_steps}")
        if not 1 <= self.control_horizon_steps <= self.horizon_steps:
            p.append(f"control_horizon_steps must be in [1, horizon_steps={self.horizon_steps}], "
                     f"got {self.control_horizon_steps}")
        for name in ("q_lateral", "q_heading", "r_steer_rate", "slack_weight", "envelope_slack_weight"):
            if not getattr(self, name) >= 0:
                p.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.r_steer_rate > 0:
            p.append("r_steer_rate must be > 0 (keeps the QP strictly convex)")
        for name in ("steer_max_rad", "steer_rate_max_radps", "min_speed_mps", "osqp_eps", "friction_mu"):
            if not getattr(self, name) > 0:
                p.append(f"{name} must be > 0, got {getattr(self, name)}")
        if self.model not in ("lag", "paper"):
            p.append(f"model must be 'lag' or 'paper', got {self.model!r}")
        if self.frame not in ("path", "global"):
            p.append(f"frame must be 'path' or 'global', got {self.frame!r}")
        if self.discretisation not in ("euler", "zoh"):
            p.append(f"discretisation must be 'euler' or 'zoh', got {self.discretisation!r}")
        if self.envelope_slip_deg is not None and not 0.0 < self.envelope_slip_deg < 30.0:
            p.append(f"envelope_slip_deg must be in (0, 30), got {self.envelope_slip_deg}")
        if self.envelope_stride_steps < 1:
            p.append(f"envelope_stride_steps must be >= 1, got {self.envelope_stride_steps}")
        if self.max_consecutive_failures < 1:
            p.append(f"max_consecutive_failures must be >= 1, got {self.max_consecutive_failures}")
        if self.osqp_max_iter < 1:
            p.append(f"osqp_max_iter must be >= 1, got {self.osqp_max_iter}")
        if self.daqp_max_iter < 1:
            p.append(f"daqp_max_iter must be >= 1, got {self.daqp_max_iter}")
        if p:
            raise UsageError("MpcConfig: " + "; ".join(p))


@dataclass(frozen=True)
class PredictionDisturbance:
    """Additive per-step disturbance on the MPC's one-step model (offset-free hook).

    Added to every predicted step of the horizon and to `MpcResult.predicted_next`
    (i.e. an estimate of ``actual - predicted`` per step). All zeros = no effect.

    Attributes
    ----------
    lateral_m
        Along the path normal at the current projection (left positive), m per step.
    heading_rad, vy_mps, yaw_rate_radps
        On yaw / heading error, lateral velocity and yaw rate, per step.
    """

    lateral_m: float = 0.0
    heading_rad: float = 0.0
    vy_mps: float = 0.0
    yaw_rate_radps: float = 0.0


@dataclass(frozen=True)
class MpcResult:
    """One controller step.

    Attributes
    ----------
    steer_rad
        The MPC's output u_m, rad (lag model: steering command; paper model:
        road-wheel angle). The MPC's own input memory is this value.
    status
        ``"solved"``, ``"fallback"`` (QP failed, fallback used) or ``"failed"``
        (``max_consecutive_failures`` reached; the fallback is still applied —
        the loop should turn this into a run outcome).
    ok
        True iff the QP solution was used this step.
    reason
        Why the QP was not used ("" when ok).
    used_fallback
        True iff the output came from the fallback.
    consecutive_failures
        Consecutive steps without a usable QP solution, including this one.
    predicted_next
        The MPC model's one-step prediction of the state after ``dt_s`` with
        ``steer_rad`` applied, world frame (vx held constant).
    build_s, solve_s, total_s
        Time building the QP data, inside OSQP, and the whole step, s.
    iterations
        OSQP iterations.
    qp_status
        The QP wrapper's status string (``"solved"``, ``"max_iter_reached"``, ...,
        ``"not_run"`` when the input was rejected before the QP).
    du_sequence_rad
        The optimal (or fallback) increments Δu over the control horizon, rad.
    envelope_dropped
        True when the QP with the slip envelope did not converge and the output is the
        solution of the same QP without it (``ok`` stays True).
    degraded
        True when the output is not the solution of this step's full QP: the envelope
        was dropped or the fallback (the previous plan shifted) was used. The share of
        degraded steps is the price of the bounded step.
    """

    steer_rad: float
    status: str
    ok: bool
    reason: str
    used_fallback: bool
    consecutive_failures: int
    predicted_next: VehicleState
    build_s: float
    solve_s: float
    total_s: float
    iterations: int
    qp_status: str = "solved"
    du_sequence_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    envelope_dropped: bool = False
    degraded: bool = False


def slip_limits_rad(params: BicycleParams, config: MpcConfig) -> tuple[float, float]:
    """(front, rear) slip angle limits of the envelope, rad (`MpcConfig.envelope_slip_deg`)."""
    if config.envelope_slip_deg is not None:
        limit = config.friction_mu * math.radians(config.envelope_slip_deg)
        return limit, limit
    # the linear tyre's |C alpha| <= mu Fz per axle, with the model's own loads and stiffness
    fz_f = params.mass_kg * GRAVITY_MPS2 * params.cg_to_rear_m / params.wheelbase_m
    fz_r = params.mass_kg * GRAVITY_MPS2 * params.cg_to_front_m / params.wheelbase_m
    return (config.friction_mu * fz_f / params.cornering_stiffness_front_npr,
            config.friction_mu * fz_r / params.cornering_stiffness_rear_npr)


def slip_speed_floor_mps(params: BicycleParams, config: MpcConfig) -> float:
    """Speed floor of the tyre slip terms (1/vx) the MPC's model uses, m/s.

    ``config.min_speed_mps``, and with Euler discretisation at least the speed below
    which Euler's model is unstable. The lateral block of the model is ``M / vx``
    (``M = diag(1/m, 1/Iz) S``, S symmetric negative definite, so M has real negative
    eigenvalues λ_i), and Euler maps a pole λ/vx to ``1 + T λ/vx``, outside the unit
    circle below ``vx = T |λ_min| / 2``. The predicted states then grow like
    ``|1 + T λ/vx|^Np`` over the horizon: at 1.5 m/s and T = 0.05 s the QP's cost
    matrix reached 1e32 and lost positive semidefiniteness in floating point (OSQP
    status non_cvx). At the floor the pole is -1 (bounded); above it the model is
    unchanged. (The true pole ``exp(T λ/vx)`` tends to 0 at low speed; the floor only
    keeps Euler's stand-in bounded, it does not make the low-speed model accurate.)
    """
    floor = float(config.min_speed_mps)
    if config.discretisation != "euler":
        return floor
    m, iz = params.mass_kg, params.yaw_inertia_kgm2
    a, b = params.cg_to_front_m, params.cg_to_rear_m
    cf, cr = params.cornering_stiffness_front_npr, params.cornering_stiffness_rear_npr
    # vx * (lateral block of _model_kernel), without the -vx kinematic term
    M = np.array([[-(cf + cr) / m, (b * cr - a * cf) / m],
                  [(b * cr - a * cf) / iz, -(a * a * cf + b * b * cr) / iz]])
    lam_min = float(np.min(np.linalg.eigvals(M).real))
    return max(floor, 0.5 * config.dt_s * abs(lam_min))


_KEY = struct.Struct("6d")  # exact (bitwise) key of a linearisation point, see PathTrackingMpc.discrete_model


class PathTrackingMpc:
    """LTV-MPC lateral path-tracking controller (paper §III-C) on DAQP or OSQP (`MpcConfig.qp_solver`).

    Decision variables: z = (Δu_0 … Δu_{Nc-1}, s[, s_f, s_r]) with s >= 0 the slack of
    the soft steering bounds and s_f, s_r >= 0 those of the slip envelope. Cost (paper
    eq. (5)): ``Σ_{i=1..Np} |y_i - y_ref,i|²_Q + Σ_{j<Nc} R Δu_j² + ρ (s² + s)
    + ρ_e Σ_axle (s_a²/2 + s_a)``; constraints (eq. (5)): ``|Δu_j| <= rate_max T``
    (hard), ``u_min - s <= u_{-1} + Σ_{i<=j} Δu_i <= u_max + s``; ``u_{-1}`` is first
    clamped into [u_min, u_max] so Δu = 0, s = 0 is always feasible. Envelope
    (`MpcConfig.slip_envelope`): ``|alpha_a,i| / alpha_a,max <= 1 + s_a`` for both axles
    at the checked predicted steps; rows whose predicted value stays below half the
    limit are passed to OSQP as loose (infinite bounds) and all are enforced again if
    the solution crosses one. If OSQP does not converge with the envelope, the same QP
    without it is solved (`MpcResult.envelope_dropped`) before the fallback. With ZOH the
    rear axle is checked from the second predicted step (its slip at t+T is the current
    state's, O(T^2) and wrong-way in the input), and the exogenous curvature of each step
    is the mean of the stations' (ZOH holds it over the step).

    Parameters
    ----------
    model
        The MPC's own (possibly mismatched) bicycle parameters.
    config
        Structure and tuning.

    Raises
    ------
    UsageError
        If ``model="lag"`` and ``model.steer_lag_s <= 0``.
    """

    def __init__(self, model: BicycleParams, config: MpcConfig | None = None) -> None:
        self.params = model
        self.config = cfg = config if config is not None else MpcConfig()
        self._lag = cfg.model == "lag"
        if self._lag and not model.steer_lag_s > 0:
            raise UsageError(
                f"MpcConfig.model='lag' needs BicycleParams.steer_lag_s > 0, got {model.steer_lag_s}; "
                "use model='paper' for a model without actuator lag"
            )
        lateral = [_VY, _R] + ([_D] if self._lag else [])
        self._qp_idx = np.array(([_EY, _EPSI] if cfg.frame == "path" else [_Y, _PSI]) + lateral)
        self._world_idx = np.array([_X, _Y, _PSI] + lateral)
        self._nx = nx = self._qp_idx.size
        self._nxi = nxi = nx + 1  # augmented with the previous input (eq. (4))
        np_, nc = cfg.horizon_steps, cfg.control_horizon_steps
        self._du_max = cfg.steer_rate_max_radps * cfg.dt_s

        # constant QP structure; variables (Δu_0..Δu_{Nc-1}, s_u[, s_f, s_r])
        env = cfg.slip_envelope
        nco = 2 if env else 0  # constrained outputs: front and rear axle slip angle
        nv = nc + 1 + nco
        # predicted steps the envelope is checked at: every envelope_stride_steps-th and the last
        steps = sorted(set(range(0, np_, cfg.envelope_stride_steps)) | {np_ - 1})
        ns = len(steps)
        n_env_rows = 2 * nco * ns
        m_rows = 3 * nc + 1 + n_env_rows + nco
        L = np.tril(np.ones((nc, nc)))
        A = np.zeros((m_rows, nv))
        A[:nc, :nc] = np.eye(nc)
        A[nc:2 * nc, :nc] = L
        A[nc:2 * nc, nc] = -1.0
        A[2 * nc:3 * nc, :nc] = L
        A[2 * nc:3 * nc, nc] = 1.0
        A[3 * nc, nc] = 1.0
        r0 = 3 * nc + 1
        env_row, env_ri, env_ro, env_up = [], [], [], []
        for o in range(nco):
            for kk, i in enumerate(steps):
                for up in (1, 0):
                    r = r0 + 2 * (o * ns + kk) + (1 - up)
                    A[r, :min(i + 1, nc)] = 1.0  # placeholder: Theta_c values are set every step
                    A[r, nc + 1 + o] = -1.0 if up else 1.0
                    env_row.append(r)
                    env_ri.append(i)
                    env_ro.append(o)
                    env_up.append(up)
            A[r0 + n_env_rows + o, nc + 1 + o] = 1.0
        P0 = np.eye(nv)
        P0[:nc, :nc] = 1.0  # full upper pattern of the Δu block (values set every step)
        P0[:nc, :nc] += np.eye(nc)
        P_csc = sp.csc_matrix(np.triu(P0))
        P_rows, P_cols = P_csc.nonzero()
        order = np.lexsort((P_rows, P_cols))
        self._P_rows, self._P_cols = P_rows[order], P_cols[order]
        self._l = np.r_[np.full(nc, -self._du_max), np.full(nc, -np.inf), np.zeros(nc), 0.0,
                        np.tile([-np.inf, 0.0], nco * ns), np.zeros(nco)]
        self._u = np.r_[np.full(nc, self._du_max), np.zeros(nc), np.full(nc, np.inf), np.inf,
                        np.tile([0.0, np.inf], nco * ns), np.full(nco, np.inf)]
        self._slack_w = np.r_[cfg.slack_weight, np.full(nco, cfg.envelope_slack_weight)]
        q0 = np.zeros(nv)
        q0[nc:] = self._slack_w
        A_csc = sp.csc_matrix(A)
        qp_settings = QpSettings(max_iter=cfg.daqp_max_iter if cfg.qp_solver == "daqp" else cfg.osqp_max_iter,
                                 eps_abs=cfg.osqp_eps, eps_rel=cfg.osqp_eps, solver=cfg.qp_solver)
        self._qp = QpSolver(
            P_csc, q0, A_csc, self._l, self._u,
            qp_settings,
        )
        # the same QP without the envelope rows (constant A, a quarter of the rows: a far
        # cheaper KKT factorisation), for the steps on which no envelope row can matter
        self._m_rows = m_rows
        self._keep_rows = np.r_[np.arange(r0), np.arange(r0 + n_env_rows, m_rows)]
        self._qp_small = QpSolver(
            P_csc, q0, sp.csc_matrix(A[self._keep_rows]), self._l[self._keep_rows], self._u[self._keep_rows],
            qp_settings,
        ) if nco else None
        rows, cols = self._qp.P_pattern
        if not (np.array_equal(rows, self._P_rows) and np.array_equal(cols, self._P_cols)):
            raise RuntimeError("internal: P pattern order differs from the QP wrapper's")
        # the envelope entries of A in the wrapper's Ax order: Theta_c[i, o, j] = Gc[i - j, o]
        a_rows, a_cols = self._qp.A_pattern
        row_i = np.full(m_rows, -1)
        row_o = np.full(m_rows, -1)
        row_i[env_row], row_o[env_row] = env_ri, env_ro
        is_env = (row_i[a_rows] >= 0) & (a_cols < nc)
        self._env_pos = np.flatnonzero(is_env)
        self._env_ai, self._env_aj = row_i[a_rows][is_env], a_cols[is_env]
        self._env_eo = row_o[a_rows][is_env]
        if np.any(self._env_aj > self._env_ai):
            raise RuntimeError("internal: envelope entry above the diagonal of Theta_c")
        self._env_row, self._env_ri = np.array(env_row, dtype=np.int64), np.array(env_ri, dtype=np.int64)
        self._env_ro, self._env_up = np.array(env_ro, dtype=np.int64), np.array(env_up, dtype=np.int64)
        self._Ax_buf = A[a_rows, a_cols].astype(float)  # constant entries; envelope ones set per step
        self._Cc = np.zeros((nco, nxi))
        self._Tc = np.zeros((np_, nc, nco))  # envelope outputs' response to each Δu (Theta_c)
        self._fc = np.zeros((np_, nco))
        self._enabled = np.zeros((nco, np_), dtype=np.int64)
        self._step_mask = np.zeros((nco, np_), dtype=np.int64)  # checked (output, step) pairs
        self._step_mask[:, steps] = 1
        if nco and cfg.discretisation == "zoh":
            # ZOH: the rear axle from the second predicted step. Its slip at t+T is the current
            # state's: the input reaches it only through the lag and the tyre forces within the
            # step, O(T^2) and the wrong way (initial response of (b r - vy)/vx to steering: -0.037
            # of the limit per rad at 21 m/s). Past the limit (the plant's rear beyond the linear
            # tyre's mu Fz/C) the exact slack penalty chased that row with a full-rate steering pulse
            # away from the path: half DLC 75 km/h, mpc-ideal RMS 0.040 m (0.017 m without the row).
            # Under Euler the row does not depend on the input at all (B = T Bc reaches vy, r one
            # step later), so the shared slack just absorbs it.
            self._step_mask[1, 0] = 0
        self._zero_du = np.zeros(nc)
        # shifted warm start: step k's variable / row j is step k-1's j+1 (last one zero)
        x_src = np.r_[np.arange(1, nc), -1, np.arange(nc, nv)]
        y_src = np.r_[np.arange(1, nc), -1, np.arange(nc + 1, 2 * nc), -1, np.arange(2 * nc + 1, 3 * nc), -1, 3 * nc]
        for o in range(nco):  # envelope rows: one step later if the next step is checked too
            blk = r0 + 2 * o * ns
            y_src = (np.r_[y_src, np.arange(blk + 2, blk + 2 * ns), -1, -1] if cfg.envelope_stride_steps == 1
                     else np.r_[y_src, np.arange(blk, blk + 2 * ns)])
        y_src = np.r_[y_src, np.arange(r0 + n_env_rows, m_rows)]
        self._x_src, self._y_src = x_src.astype(np.int64), y_src.astype(np.int64)
        self._x0_buf, self._y0_buf = np.zeros(nv), np.zeros(m_rows)
        self._x_prev: np.ndarray | None = None
        self._y_prev: np.ndarray | None = None
        self.slip_limits_rad = slip_limits_rad(model, cfg)
        self._env_c = np.array([model.cg_to_front_m, model.cg_to_rear_m, 1.0, 1.0 / self.slip_limits_rad[0],
                                1.0 / self.slip_limits_rad[1], nx - 1 if self._lag else nx], dtype=float)
        self._q_buf = np.empty(nv)
        self._Px_buf = np.empty(rows.size)
        self._zw_buf = np.empty(self._world_idx.size)
        self._bw_buf = np.empty(self._world_idx.size)
        self._zero_dz = np.zeros(_NZ)
        p = model
        self._pvals = (float(p.mass_kg), float(p.yaw_inertia_kgm2), float(p.cg_to_front_m), float(p.cg_to_rear_m),
                       float(p.cornering_stiffness_front_npr), float(p.cornering_stiffness_rear_npr),
                       float(p.steer_lag_s) if self._lag else 1.0)
        self._euler = cfg.discretisation == "euler"
        self._vanloan = np.zeros((_NZ + 1 + _NW, _NZ + 1 + _NW))  # ZOH work matrix (_zoh)
        self.slip_speed_floor_mps = slip_speed_floor_mps(model, cfg)
        self._y_ref = np.zeros((np_, 2))
        self._kappa_buf = np.empty(np_)  # ZOH: mean curvature of each predicted step, 1/m
        self._qw = np.array([cfg.q_lateral, cfg.q_heading])
        self.reset()

    def reset(self) -> None:
        """Forget the input memory, the stored Δu sequence and the failure count."""
        self._u_prev: float | None = None
        self._du_seq = np.zeros(self.config.control_horizon_steps)
        self._fallback_left = 0
        self._failures = 0
        self._x_prev = self._y_prev = None
        self._lin_key: bytes | None = None  # linearisation cache (discrete_model)
        self._lin_cont: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._lin_disc: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._plan: tuple | None = None

    def discrete_model(
        self, state: VehicleState, *, path_heading_error_rad: float, lateral_error_m: float,
        curvature0_1pm: float, method: str,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This MPC's linearised model at a state, discretised with ``method`` (`prediction_model.discretise`).

        The same model as `prediction_model.continuous_model` with this MPC's parameters, lag flag and
        slip-speed floor. The last linearisation point is cached (compared bitwise; `step`
        fills it with its own), so asking again for the state `step` just used costs no
        rebuild; the result is the same bit for bit either way.

        Parameters
        ----------
        state
            Current ego state (vx_mps, yaw_rad, vy_mps are used).
        path_heading_error_rad, lateral_error_m, curvature0_1pm
            Path-frame linearisation point: heading error (rad, wrapped), lateral
            error (m), curvature at the current station (1/m).
        method
            ``"euler"`` or ``"zoh"``.

        Returns
        -------
        Ad (8, 8), Bd (8,), Ed (8, 2)
            Shared with the cache: do not modify.
        """
        if method not in ("euler", "zoh"):
            raise UsageError(f"discretisation must be 'euler' or 'zoh', got {method!r}")
        self.linearisation(state, path_heading_error_rad=path_heading_error_rad,
                           lateral_error_m=lateral_error_m, curvature0_1pm=curvature0_1pm)
        disc = self._lin_disc.get(method)
        if disc is None:
            Ac, Bc, Ec = self._lin_cont
            if method == "euler":
                disc = _euler(Ac, Bc, Ec, self.config.dt_s)
            else:
                disc = _zoh(Ac, Bc, Ec, self.config.dt_s, self._vanloan)
            self._lin_disc[method] = disc
        return disc

    def linearisation(
        self, state: VehicleState, *, path_heading_error_rad: float, lateral_error_m: float,
        curvature0_1pm: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This MPC's continuous linearised model (Ac, Bc, Ec) at a state (`prediction_model.continuous_model`
        with its parameters, lag flag and slip-speed floor), cached like `discrete_model`.

        Shared with the cache: do not modify.
        """
        vx = state.vx_mps
        key = _KEY.pack(vx, state.yaw_rad, state.vy_mps, path_heading_error_rad, lateral_error_m,
                        curvature0_1pm)
        if key != self._lin_key:
            self._lin_cont = _model_kernel(
                *self._pvals, self._lag, vx, max(abs(vx), self.slip_speed_floor_mps), state.yaw_rad,
                state.vy_mps, path_heading_error_rad, lateral_error_m, curvature0_1pm,
            )
            self._lin_key = key
            self._lin_disc = {}
        return self._lin_cont

    @property
    def previous_input_rad(self) -> float | None:
        """The MPC's input memory u_m(t-1) (its own output), rad; None after reset."""
        return self._u_prev

    def _check_inputs(self, state: VehicleState, ref: HorizonReference) -> str:
        if ref.size != self.config.horizon_steps + 1:
            raise UsageError(
                f"HorizonReference has {ref.size} samples, the MPC needs horizon_steps+1 = "
                f"{self.config.horizon_steps + 1}"
            )
        # fast path: a sum is finite iff every term is (barring overflow, which is flagged too)
        total = (state.x_m + state.y_m + state.yaw_rad + state.vx_mps + state.vy_mps + state.yaw_rate_radps
                 + state.steer_rad + ref.lateral_error_m + ref.heading_error_rad)
        if math.isfinite(total) and _all_finite(ref.x_m, ref.y_m, ref.heading_rad, ref.curvature_1pm):
            return ""
        bad = [f"state.{k}" for k, v in vars(state).items() if not math.isfinite(v)]
        for name in ("lateral_error_m", "heading_error_rad"):
            if not math.isfinite(getattr(ref, name)):
                bad.append(f"ref.{name}")
        for name in ("x_m", "y_m", "heading_rad", "curvature_1pm"):
            if not np.all(np.isfinite(getattr(ref, name))):
                bad.append(f"ref.{name}")
        return "non-finite input: " + (", ".join(bad) if bad else "overflow")

    def step(
        self, state: VehicleState, ref: HorizonReference, disturbance: PredictionDisturbance | None = None
    ) -> MpcResult:
        """Compute the steering output for the current state.

        Parameters
        ----------
        state
            Current ego state (world frame, CG; ``steer_rad`` = actual road-wheel angle).
        ref
            The reference sampled at the Np+1 predicted stations.
        disturbance
            Optional additive per-step model disturbance (see `PredictionDisturbance`).

        Returns
        -------
        MpcResult
            Never raises for numerical trouble (non-finite inputs, solver failures):
            those give the fallback and a status.

        Raises
        ------
        UsageError
            If ``ref`` does not have ``horizon_steps + 1`` samples.
        """
        t0 = time.perf_counter()
        cfg = self.config
        nc = cfg.control_horizon_steps
        umax = cfg.steer_max_rad
        problem = self._check_inputs(state, ref)
        u_prev_raw = self._u_prev if self._u_prev is not None else state.steer_rad
        if not math.isfinite(u_prev_raw):
            u_prev_raw = 0.0
        u_prev = min(max(u_prev_raw, -umax), umax)  # clamp into the feasible set
        qp_res: QpResult | None = None
        envelope_dropped = False
        build_s = 0.0
        zw = bw = None
        if not problem:
            e_psi0 = (ref.heading_error_rad + math.pi) % (2.0 * math.pi) - math.pi
            y_ref = self._y_ref  # path frame: the reference is the path itself (zeros)
            if cfg.frame == "global":
                y_ref[:, 0] = ref.y_m[1:] - state.y_m
                y_ref[:, 1] = _wrap(ref.heading_rad[1:] - state.yaw_rad)
            q, Px, Ax, zw, bw = self._q_buf, self._Px_buf, self._Ax_buf, self._zw_buf, self._bw_buf
            l, u = self._l, self._u
            Cc, Tc, fc = self._Cc, self._Tc, self._fc
            self._env_c[2] = max(abs(state.vx_mps), self.slip_speed_floor_mps)
            self._build(state, ref, e_psi0, disturbance, u_prev)
            u[nc:2 * nc] = umax - u_prev
            l[2 * nc:3 * nc] = -umax - u_prev
            x0 = y0 = None
            if cfg.shift_warm_start and self._x_prev is not None and self._y_prev is not None:
                x0, y0 = self._x0_buf, self._y0_buf
                _shift(self._x_prev, self._x_src, x0)
                _shift(self._y_prev, self._y_src, y0)
            if Cc.shape[0]:
                du_plan = x0[:nc] if x0 is not None else self._zero_du
                self._enabled[:] = 0
                _envelope_bounds(Tc, fc, self._zero_du, du_plan, _ENVELOPE_MARGIN, self._step_mask, self._enabled,
                                 self._env_row, self._env_ri, self._env_ro, self._env_up, l, u)
            build_s = time.perf_counter() - t0
            small = bool(Cc.shape[0]) and not self._enabled.any()
            if small:  # no envelope row can matter from here: the same optimum without them
                qp_res = self._solve_without_envelope(q, l, u, Px, x0, y0)
            else:
                qp_res = self._qp.solve(q=q, l=l, u=u, Px=Px, Ax=Ax if Cc.shape[0] else None, x0=x0, y0=y0)
            if Cc.shape[0] and qp_res.ok and _envelope_misses(
                    Tc, fc, qp_res.x[:nc], qp_res.x[nc + 1:], _ENVELOPE_MISS_TOL, self._step_mask, self._enabled):
                # a loose row turned out to matter: enforce every checked row (the full problem)
                # and solve again from here
                self._enabled[:] = self._step_mask
                _envelope_bounds(Tc, fc, self._zero_du, self._zero_du, _ENVELOPE_MARGIN, self._step_mask, self._enabled,
                                 self._env_row, self._env_ri, self._env_ro, self._env_up, l, u)
                first = qp_res
                if small:  # the full QP has not seen this step's cost and model yet
                    qp_res = self._qp.solve(q=q, l=l, u=u, Px=Px, Ax=Ax, x0=first.x, y0=first.y)
                else:
                    qp_res = self._qp.solve(l=l, u=u, x0=first.x, y0=first.y)
                qp_res = dataclasses.replace(qp_res, solve_s=qp_res.solve_s + first.solve_s,
                                             iterations=qp_res.iterations + first.iterations)
            if Cc.shape[0] and not qp_res.ok and qp_res.status != "invalid_data":
                # OSQP can stall on the envelope far outside it (ADMM on a stiff dense QP);
                # degrade to the problem without it before falling back. Not after refused
                # data: none of it was applied, and a retry passing only the bounds would
                # solve the previous step's cost and report a stale "solved".
                failed = qp_res
                self._enabled[:] = 0
                qp_res = self._solve_without_envelope(q, l, u, Px, x0, y0)
                qp_res = dataclasses.replace(qp_res, solve_s=qp_res.solve_s + failed.solve_s,
                                             iterations=qp_res.iterations + failed.iterations)
                envelope_dropped = qp_res.ok
                if envelope_dropped:
                    logger.debug("MPC: slip envelope dropped this step (%s)", failed.status)
            if not qp_res.ok:
                problem = f"QP {qp_res.status}: {qp_res.reason}"
        if qp_res is not None and qp_res.ok:
            # project onto the hard rate box: OSQP meets it only to its primal tolerance
            # (x is finite here, so min(max()) is np.clip's result without its Python wrapper)
            du_seq = np.minimum(np.maximum(qp_res.x[:nc], -self._du_max), self._du_max)
            self._x_prev, self._y_prev = qp_res.x, qp_res.y
            self._failures = 0
            self._fallback_left = nc - 1
            used_fallback = False
            status = "solved"
        else:
            self._x_prev = self._y_prev = None
            # Fallback: shift the previous optimal Δu sequence; once it is used up (or if
            # there was none) hold the previous output with zero rate (Autoware-style).
            self._failures += 1
            if self._fallback_left > 0:
                du_seq = np.r_[self._du_seq[1:], 0.0]
                self._fallback_left -= 1
            else:
                du_seq = np.zeros(nc)
            used_fallback = True
            status = "failed" if self._failures >= cfg.max_consecutive_failures else "fallback"
            logger.debug("MPC fallback (%d consecutive): %s", self._failures, problem)
        du0 = min(max(float(du_seq[0]), -self._du_max), self._du_max)
        u_m = min(max(u_prev + du0, -umax), umax)
        self._du_seq = du_seq
        self._u_prev = u_m
        # what `planned_states` rolls out (valid until the next step; nothing is copied)
        self._plan = (u_prev, du_seq) if zw is not None else None
        if zw is not None and bw is not None:
            # one step of the MPC's own discretised model, world frame (z_w = X, Y, yaw, vy, r[, δ])
            zn = zw + bw * u_m
            predicted = VehicleState(
                x_m=state.x_m + float(zn[0]), y_m=state.y_m + float(zn[1]),
                yaw_rad=state.yaw_rad + float(zn[2]), vx_mps=state.vx_mps, vy_mps=float(zn[3]),
                yaw_rate_radps=float(zn[4]), steer_rad=float(zn[5]) if self._lag else u_m,
            )
        else:
            nan = float("nan")
            predicted = VehicleState(nan, nan, nan, state.vx_mps, nan, nan, nan)
        total_s = time.perf_counter() - t0
        return MpcResult(
            steer_rad=u_m, status=status, ok=not used_fallback, reason=problem if used_fallback else "",
            used_fallback=used_fallback, consecutive_failures=self._failures, predicted_next=predicted,
            build_s=build_s, solve_s=qp_res.solve_s if qp_res is not None else 0.0, total_s=total_s,
            iterations=qp_res.iterations if qp_res is not None else 0,
            qp_status=qp_res.status if qp_res is not None else "not_run", du_sequence_rad=du_seq,
            envelope_dropped=envelope_dropped, degraded=used_fallback or envelope_dropped,
        )

    def planned_states(self, *, with_disturbance: bool = True, input_offset_rad: float = 0.0) -> np.ndarray | None:
        """The model states the last `step` predicts over its horizon (the plan, for display).

        Parameters
        ----------
        with_disturbance
            Keep the step's `PredictionDisturbance` (False: the model alone).
        input_offset_rad
            Added to every planned input (e.g. a feedforward compensation held), rad.

        Returns
        -------
        numpy.ndarray or None
            (Np + 1, 8) full states of this MPC's own prediction (`_rollout_plan`) for u_m(t-1)
            plus the cumulated planned increments, held after Nc, within the steering bound;
            None when the last step built no QP (rejected inputs) or after `reset`.
        """
        if self._plan is None:
            return None
        u_prev, du_seq = self._plan
        cfg = self.config
        u = np.empty(cfg.horizon_steps)
        u[:du_seq.size] = u_prev + np.cumsum(np.clip(du_seq, -self._du_max, self._du_max))
        u[du_seq.size:] = u[du_seq.size - 1]
        u = np.clip(u + input_offset_rad, -cfg.steer_max_rad, cfg.steer_max_rad)
        return self._rollout_plan(u, with_disturbance)

    def _rollout_plan(self, inputs_rad: np.ndarray, with_disturbance: bool) -> np.ndarray:
        """The last step's prediction model rolled out over ``inputs_rad`` (`planned_states`)."""
        Ad, Bd, Ed, z0, dz, kappa = self._plan_model
        return rollout(Ad, Bd, Ed, z0, dz if with_disturbance else self._zero_dz, kappa, inputs_rad)

    def _build(self, state: VehicleState, ref: HorizonReference, e_psi0: float,
               disturbance: PredictionDisturbance | None, u_prev: float) -> None:
        """This step's QP data (q, P, the envelope's A entries, Theta_c, its free response) and
        the world-frame one-step prediction (zw, bw), in the buffers; the model linearised at
        the current state, the same for every predicted step (`_assemble`)."""
        cfg = self.config
        Ad, Bd, Ed = self.discrete_model(state, path_heading_error_rad=e_psi0, lateral_error_m=ref.lateral_error_m,
                                         curvature0_1pm=float(ref.curvature_1pm[0]), method=cfg.discretisation)
        kappa = self._step_curvature(ref)
        z0 = self._z0(state, ref, e_psi0)
        dz = self._disturbance_vector(disturbance, float(ref.heading_rad[0]))
        _assemble(Ad, Bd, Ed, z0, dz, kappa, self._qp_idx, self._world_idx, u_prev, self._y_ref,
                  self._qw, cfg.r_steer_rate, cfg.control_horizon_steps, self._P_rows, self._P_cols, self._slack_w,
                  self._Cc, self._env_c, self._env_pos, self._env_ai, self._env_aj, self._env_eo, self._q_buf,
                  self._Px_buf, self._Ax_buf, self._Tc, self._fc, self._zw_buf, self._bw_buf)
        self._plan_model = (Ad, Bd, Ed, z0, dz, kappa)

    @staticmethod
    def _z0(state: VehicleState, ref: HorizonReference, e_psi0: float) -> np.ndarray:
        """The full model state z at the current step (world deviations zero)."""
        return np.array([0.0, 0.0, 0.0, ref.lateral_error_m, e_psi0, state.vy_mps, state.yaw_rate_radps,
                         state.steer_rad])

    def _step_curvature(self, ref: HorizonReference) -> np.ndarray:
        """Path curvature of each predicted step, 1/m: Euler's w_k = w(t_k) (left rectangle); ZOH
        holds w over the step, so w_k is the mean of stations k and k+1 (trapezoid). With kappa_k
        under ZOH the predicted path heading lagged half a step, and e_y over the horizon was off
        by 0.15 m on the half DLC at 75 km/h (0.004 m with the mean), against the exact linear model."""
        if self._euler:
            return ref.curvature_1pm
        kappa = self._kappa_buf
        np.add(ref.curvature_1pm[:-1], ref.curvature_1pm[1:], out=kappa)
        kappa *= 0.5
        return kappa

    def _solve_without_envelope(self, q, l, u, Px, x0, y0) -> QpResult:
        """This step's QP without the envelope rows (all data passed: never a stale solve);
        the dual is returned at full size, zero on the envelope rows (their bounds are
        infinite when none is enforced)."""
        keep = self._keep_rows
        res = self._qp_small.solve(q=q, l=l[keep], u=u[keep], Px=Px, x0=x0, y0=None if y0 is None else y0[keep])
        if res.y.size != keep.size:  # OSQP was not called (refused data): no dual
            return res
        y = np.zeros(self._m_rows)
        y[keep] = res.y
        return dataclasses.replace(res, y=y)

    def _disturbance_vector(self, d: PredictionDisturbance | None, h0: float) -> np.ndarray:
        if d is None:
            return self._zero_dz
        dz = np.zeros(_NZ)
        dz[_X] = -math.sin(h0) * d.lateral_m
        dz[_Y] = math.cos(h0) * d.lateral_m
        dz[_EY] = d.lateral_m
        dz[_PSI] = dz[_EPSI] = d.heading_rad
        dz[_VY] = d.vy_mps
        dz[_R] = d.yaw_rate_radps
        return dz
