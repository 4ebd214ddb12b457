"""`predcomp bench`'s timing of the ego's own per-step cost, without SUMO: the MPC step in
a closed loop on the nonlinear plant (the paper's DLC), the same QP re-formulated and
solved through cvxpy, the MPC per QP backend side by side, and the plant's RK4 substep.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

#: State fields of `predcomp.vehicle.state.VehicleState`, in order.
FIELDS = ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "steer_rad")
#: QP states (e_y, e_psi, vy, r, delta) in predcomp.control.prediction_model's full model (path frame, lag).
QP_STATES = [3, 4, 5, 6, 7]


# ------------------------------------------------------------------------------ MPC

def dlc_course(scale: float):
    """The paper's DLC (X = 0 at x = 30 m) on a straight lane along +x, as the loop builds it."""
    from predcomp.road.course import build_course
    from predcomp.road.road import ReferencePath

    s = np.linspace(0.0, 400.0, 801)
    lane = ReferencePath.from_curve(s, s, np.zeros_like(s), np.zeros_like(s), np.zeros_like(s))
    return build_course(lane, "double_lane_change", 30.0, amplitude_scale=scale)


def cvxpy_step(cp: Any, params, cfg, state, ref, u_prev: float, solver: str = "OSQP") -> tuple[float, float]:
    """The MPC's QP, re-formulated and solved through cvxpy; returns (first Δu rad, seconds).

    The PythonRobotics pattern: state and input variables, one equality constraint per
    predicted step, built from independently assembled matrices and solved from scratch.
    """
    from predcomp.control.mpc import slip_limits_rad
    from predcomp.control.prediction_model import continuous_model, discretise

    t0 = time.perf_counter()
    e_psi0 = (ref.heading_error_rad + np.pi) % (2 * np.pi) - np.pi
    Ac, Bc, Ec = continuous_model(params, state, lag=True, path_heading_error_rad=e_psi0,
                                  lateral_error_m=ref.lateral_error_m, curvature0_1pm=float(ref.curvature_1pm[0]),
                                  min_speed_mps=cfg.min_speed_mps)
    Ad, Bd, Ed = discretise(Ac, Bc, Ec, cfg.dt_s, cfg.discretisation)
    i = QP_STATES
    n = len(i)
    At = np.zeros((n + 1, n + 1))
    At[:n, :n] = Ad[np.ix_(i, i)]
    At[:n, n] = Bd[i]
    At[n, n] = 1.0
    Bt = np.r_[Bd[i], 1.0]
    xi0 = np.r_[ref.lateral_error_m, e_psi0, state.vy_mps, state.yaw_rate_radps, state.steer_rad, u_prev]
    np_, nc = cfg.horizon_steps, cfg.control_horizon_steps
    xi = cp.Variable((n + 1, np_ + 1))
    du = cp.Variable(nc)
    s = cp.Variable()
    cons = [xi[:, 0] == xi0, cp.abs(du) <= cfg.steer_rate_max_radps * cfg.dt_s, s >= 0]
    cost = 0
    for k in range(np_):
        h = np.r_[Ed[i, 0] + Ed[i, 1] * ref.curvature_1pm[k], 0.0]
        cons.append(xi[:, k + 1] == At @ xi[:, k] + (Bt * du[k] if k < nc else 0) + h)
        cost += 0.5 * cfg.q_lateral * cp.square(xi[0, k + 1]) + 0.5 * cfg.q_heading * cp.square(xi[1, k + 1])
    u_path = u_prev + cp.cumsum(du)
    cons += [u_path <= cfg.steer_max_rad + s, u_path >= -cfg.steer_max_rad - s]
    cost += 0.5 * cfg.r_steer_rate * cp.sum_squares(du) + 0.5 * cfg.slack_weight * cp.square(s) + cfg.slack_weight * s
    if cfg.slip_envelope:
        # |alpha_f|, |alpha_r| <= the envelope's limits at the checked steps, one slack per axle
        a, b = params.cg_to_front_m, params.cg_to_rear_m
        lim_f, lim_r = slip_limits_rad(params, cfg)
        vxt = max(abs(state.vx_mps), cfg.min_speed_mps)
        se = cp.Variable(2)
        cons.append(se >= 0)
        steps = sorted(set(range(0, np_, cfg.envelope_stride_steps)) | {np_ - 1})
        for j in steps:
            x_j = xi[:, j + 1]
            alpha_f = x_j[4] - (x_j[2] + a * x_j[3]) / vxt  # Rajamani 2012 eq. 2.23
            alpha_r = (b * x_j[3] - x_j[2]) / vxt  # Rajamani 2012 eq. 2.24
            cons += [cp.abs(alpha_f) / lim_f <= 1 + se[0], cp.abs(alpha_r) / lim_r <= 1 + se[1]]
        cost += 0.5 * cfg.envelope_slack_weight * cp.sum_squares(se) + cfg.envelope_slack_weight * cp.sum(se)
    prob = cp.Problem(cp.Minimize(cost), cons)
    with warnings.catch_warnings():  # "solution may be inaccurate": the Δu difference shows it
        warnings.simplefilter("ignore", UserWarning)
        if solver == "OSQP":
            prob.solve(solver=cp.OSQP, eps_abs=cfg.osqp_eps, eps_rel=cfg.osqp_eps, max_iter=cfg.osqp_max_iter,
                       warm_start=False)
        else:  # interior point: an accurate reference for the agreement check
            prob.solve(solver=solver)
    return float(du.value[0]), time.perf_counter() - t0


@dataclass(frozen=True)
class MpcTiming:
    """Per-step wall times of the MPC in the closed loop, s, and the cvxpy comparison."""

    total_s: np.ndarray
    solve_s: np.ndarray
    build_s: np.ndarray
    iterations: np.ndarray
    cvxpy_s: np.ndarray
    cvxpy_du_diff_rad: np.ndarray
    cvxpy_note: str
    steps_per_run: int
    degraded: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=bool))
    lateral_error_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))


def mpc_closed_loop(scale: float = 1.0, horizon_steps: int = 25, repeats: int = 3, cvxpy_steps: int = 0,
                    cvxpy_solver: str = "OSQP", speed_mps: float = 75.0 / 3.6,
                    qp_solver: str | None = None) -> MpcTiming:
    """Time `PathTrackingMpc.step` on the paper's DLC, driving the nonlinear plant (no SUMO).

    Parameters
    ----------
    scale
        DLC amplitude scale (1 = paper, 0.5 = half).
    horizon_steps
        Prediction horizon Np.
    repeats
        Closed-loop runs pooled (the first 5 steps of each are skipped: JIT, factorisation).
    cvxpy_steps
        Steps of the first run, spread evenly, at which the same QP is also solved through
        cvxpy (0: none; cvxpy missing: none, with the reason in ``cvxpy_note``).
    cvxpy_solver
        ``"OSQP"`` or another cvxpy solver name.
    speed_mps
        Speed, m/s.
    qp_solver
        The MPC's QP backend (`predcomp.control.mpc.MpcConfig.qp_solver`); None: the default.

    Returns
    -------
    MpcTiming
        Per step (pooled, first 5 of each run skipped): times, iterations, the degraded
        flag; and the lateral error of every step of the last run, m.
    """
    from predcomp.control.mpc import MpcConfig, PathTrackingMpc
    from predcomp.vehicle import plant as plantmod
    from predcomp.vehicle import vehicles
    from predcomp.vehicle.state import VehicleState

    cp = None
    note = "not requested"
    if cvxpy_steps > 0:
        try:
            import cvxpy as cp  # optional: the `bench` extra
            note = f"cvxpy {cp.__version__}, solver {cvxpy_solver}, {cvxpy_steps} steps"
        except ImportError:
            note = "cvxpy is not installed (pip install 'predcomp[bench]')"
    veh = vehicles.preset("d_class_sedan")
    params = vehicles.bicycle_params(veh)
    cfg = MpcConfig(horizon_steps=horizon_steps)
    if qp_solver is not None:
        cfg = dataclasses.replace(cfg, qp_solver=qp_solver)
    course = dlc_course(scale)
    idx = [plantmod.STATE_NAMES.index(f) for f in FIELDS]
    n_steps = int(180.0 / speed_mps / cfg.dt_s)
    cvx_at = set(np.linspace(5, n_steps - 1, cvxpy_steps).round().astype(int).tolist()) if cp else set()
    totals, solves, builds, iters, cvx_s, du_diff, degraded = [], [], [], [], [], [], []
    for rep in range(repeats):
        lat_err = []
        mpc = PathTrackingMpc(params, cfg)
        plant = plantmod.Plant(veh)
        x = plant.initial_state(0.0, 0.0, 0.0, speed_mps)
        s_hint = 0.0
        for k in range(n_steps):
            state = VehicleState(*(float(x[j]) for j in idx))
            ref, s_hint = course.horizon(state, s_hint, cfg.horizon_steps, cfg.dt_s)
            u_prev = mpc.previous_input_rad
            res = mpc.step(state, ref)
            lat_err.append(ref.lateral_error_m)
            if k >= 5:
                degraded.append(res.degraded)
                totals.append(res.total_s)
                solves.append(res.solve_s)
                builds.append(res.build_s)
                iters.append(res.iterations)
            if cp is not None and rep == 0 and k in cvx_at:
                up = state.steer_rad if u_prev is None else u_prev
                up = min(max(up, -cfg.steer_max_rad), cfg.steer_max_rad)
                du0, dt_cvx = cvxpy_step(cp, params, cfg, state, ref, up, cvxpy_solver)
                cvx_s.append(dt_cvx)
                du_diff.append(abs(du0 - float(res.du_sequence_rad[0])))
            x = plant.step(x, res.steer_rad, speed_mps, cfg.dt_s).state
    return MpcTiming(np.array(totals), np.array(solves), np.array(builds), np.array(iters),
                     np.array(cvx_s), np.array(du_diff), note, n_steps, np.array(degraded, dtype=bool),
                     np.array(lat_err))


def mpc_solver_comparison(solvers: tuple[str, ...] = ("daqp", "osqp"), repeats: int = 3,
                          scales: tuple[float, ...] = (1.0, 0.5)) -> dict[str, Any]:
    """The MPC step per QP backend, side by side: runs interleaved (solver A, B, A, B, ...)
    so machine load hits all alike. Per scale and solver: p50/p99/p99.9/max of the step, ms,
    iterations p50/max, degraded share, lateral RMS/max error, m, and per scale the RMS
    and max of each solver's lateral-error trace minus the first solver's, m."""
    out: dict[str, Any] = {"statistic": "closed-loop DLC at 75 km/h, runs interleaved", "repeats": repeats}
    for scale in scales:
        runs: dict[str, list[MpcTiming]] = {name: [] for name in solvers}
        for _ in range(repeats):
            for name in solvers:
                runs[name].append(mpc_closed_loop(scale, repeats=1, qp_solver=name))
        per: dict[str, Any] = {}
        for name, ts in runs.items():
            t = np.concatenate([m.total_s for m in ts]) * 1e3
            it = np.concatenate([m.iterations for m in ts])
            deg = np.concatenate([m.degraded for m in ts])
            e = ts[-1].lateral_error_m
            per[name] = {"p50_ms": _p(t, 50), "p99_ms": _p(t, 99), "p999_ms": _p(t, 99.9), "max_ms": float(t.max()),
                         "iterations_p50": _p(it, 50), "iterations_max": int(it.max()),
                         "degraded_step_share": float(deg.mean()), "lateral_rms_m": float(np.sqrt(np.mean(e ** 2))),
                         "lateral_max_m": float(np.abs(e).max())}
        ref_err = runs[solvers[0]][-1].lateral_error_m
        for name in solvers[1:]:
            d = runs[name][-1].lateral_error_m - ref_err
            per[name][f"lateral_diff_vs_{solvers[0]}_rms_m"] = float(np.sqrt(np.mean(d ** 2)))
            per[name][f"lateral_diff_vs_{solvers[0]}_max_m"] = float(np.abs(d).max())
        out["paper_dlc" if scale == 1.0 else f"dlc_scale_{scale:g}"] = per
    return out


# ------------------------------------------------------------------------------ plant

def plant_seconds_per_sim_second(plant, dt_s: float, sim_s: float, speed_mps: float = 20.0) -> float:
    """Wall time per simulated second of `Plant.step` calls of ``dt_s`` (a mild steer), s."""
    x = plant.initial_state(0.0, 0.0, 0.0, speed_mps)
    n = int(round(sim_s / dt_s))
    t0 = time.perf_counter()
    for k in range(n):
        x = plant.step(x, 0.02 if k * dt_s > 0.5 else 0.0, speed_mps, dt_s).state
    return (time.perf_counter() - t0) / sim_s


def plant_cost(preset_name: str = "d_class_sedan", dt_s: float = 0.05, sim_s: float = 5.0,
               repeats: int = 5) -> dict[str, float]:
    """Best and median wall time of the plant per simulated second and per 1 ms RK4 substep.

    JIT compilation is excluded (one warm-up step).
    """
    from predcomp.vehicle.plant import Plant
    from predcomp.vehicle.vehicles import preset

    plant = Plant(preset(preset_name), substep_s=1e-3)
    plant.step(plant.initial_state(0, 0, 0, 20.0), 0.0, 20.0, dt_s)
    times = [plant_seconds_per_sim_second(plant, dt_s, sim_s) for _ in range(repeats)]
    substeps_per_s = plant.n_substeps(dt_s) / dt_s
    best, med = min(times), statistics.median(times)
    return {"dt_s": dt_s, "best_ms_per_sim_s": best * 1e3, "median_ms_per_sim_s": med * 1e3,
            "best_us_per_substep": best / substeps_per_s * 1e6,
            "median_us_per_substep": med / substeps_per_s * 1e6, "realtime_factor": 1.0 / best}


def _p(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else math.nan


__all__ = [
    "FIELDS", "MpcTiming", "cvxpy_step", "dlc_course", "mpc_closed_loop", "mpc_solver_comparison",
    "plant_cost", "plant_seconds_per_sim_second",
]


# ------------------------------------------------------------------ learned dynamics

def _drive(controller, course, veh, cfg, speed_mps: float, seconds: float) -> list[dict]:
    """Rows of one closed-loop run of a controller stack through ``course`` (no SUMO)."""
    from predcomp.sim.driver import EgoDriver

    driver = EgoDriver(course, veh, controller, 1.0, cfg.dt_s, speed_mps, 0.0, cfg.horizon_steps)
    rows = []
    for _ in range(int(round(seconds / cfg.dt_s))):
        row, outcome = driver.step()
        rows.append(row)
        if outcome is not None:
            break
    return rows


def dynamics_step(repeats: int = 3, speed_mps: float = 75.0 / 3.6) -> dict[str, Any]:
    """The controller step of ``mpc+elm-dynamics`` (and of ``mpc-true``) on the paper's DLC, ms.

    The residual is fitted here on dithered runs (``mpc+prbs``) of the half and the full DLC
    (one hidden size and C: the cost, not the accuracy, is measured); the MPC at the shipped
    settings of the stack's family (``settings/tuned.toml``) with the paper's mismatch. Per stack: p50 / p99 / p99.9 / max of
    the whole stack's step (model rollout and linearisation, condensing, QP, trust), the
    first 5 steps of each run skipped.
    """
    import pandas as pd

    from predcomp.control.controllers import BASELINE_KEY, DYNAMICS_KIND, make_controller
    from predcomp.control.learned_dynamics import residual_targets
    from predcomp.control.mpc import MpcConfig
    from predcomp.control.settings import DEFAULT_SETTINGS_FILE, load_settings
    from predcomp.learning.dynamics import INPUTS, TARGETS, fit_dynamics_residual
    from predcomp.vehicle import vehicles
    from predcomp.vehicle.bicycle import ModelMismatch, apply_mismatch

    veh = vehicles.preset("d_class_sedan")
    params = vehicles.bicycle_params(veh)
    mismatch = ModelMismatch(cg_shift_m=0.25, cornering_stiffness_scale=1.3)
    shipped = load_settings(DEFAULT_SETTINGS_FILE)
    cfg = MpcConfig(**shipped.family(shipped.family_of("mpc+elm-dynamics")))
    seconds = 180.0 / speed_mps

    def stack(name: str, est=None):
        return make_controller(name, params, mismatch, cfg, estimators=est, vehicle=veh, mu=1.0)

    tables = []
    for scale in (0.5, 1.0):
        rows = _drive(stack("mpc+prbs"), dlc_course(scale), veh, cfg, speed_mps, seconds)
        tables.append(pd.DataFrame(rows).assign(run=f"dlc{scale:g}"))
    t = residual_targets(pd.concat(tables, ignore_index=True), apply_mismatch(params, mismatch), cfg)
    model = fit_dynamics_residual(t[list(INPUTS)].to_numpy(float), t[list(TARGETS)].to_numpy(float),
                                  t["run"].to_numpy(), hidden_grid=(80,), c_grid=(10.0,))
    # as deployed: blended with `mpc` at its shipped settings (`TrustBlendStack`), both QPs every step
    model = dataclasses.replace(model, meta={**model.meta, BASELINE_KEY: shipped.family("mpc")})
    out: dict[str, Any] = {"hidden_nodes": model.n_hidden, "horizon_steps": cfg.horizon_steps,
                           "control_horizon_steps": cfg.control_horizon_steps, "r_steer_rate": cfg.r_steer_rate}
    for name, est in (("mpc+elm-dynamics", {DYNAMICS_KIND: model}), ("mpc-true", None)):
        ms = []
        for _ in range(repeats):
            ms += [r["controller_ms"] for r in _drive(stack(name, est), dlc_course(1.0), veh, cfg, speed_mps,
                                                      seconds)[5:]]
        a = np.asarray(ms)
        out[name] = {"steps": int(a.size), "p50_ms": float(np.percentile(a, 50)),
                     "p99_ms": float(np.percentile(a, 99)), "p999_ms": float(np.percentile(a, 99.9)),
                     "max_ms": float(a.max())}
    return out
