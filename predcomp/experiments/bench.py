"""Performance measurements of the whole product, side by side in one run (`predcomp bench`).

This module owns the measuring code the benchmark scripts (``benchmarks/bench_*.py``)
and ``predcomp bench`` share: the MPC step in a closed loop on the nonlinear plant (and
the same QP re-formulated through cvxpy every step), the plant's RK4 substep, the
co-simulation loop in free flow and in dense traffic against bare SUMO stepping the same
demand, ELM and BP training and ELM prediction, and a batch on one and on two worker
processes. `run_bench` runs them all with BLAS pinned to one thread (threadpoolctl) and
returns a flat dict of the headline keys plus the details and the machine; `format_table`
renders it for the CLI, which prints it and writes it as JSON. Everything here measures
wall time, so numbers depend on the machine and its load: they are reported, never
asserted.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import platform
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]
#: Shipped free-flow scenarios the loop's real-time factor is taken on.
FREE_FLOW = ("motorway_curve", "rural_sbend", "exit_loop_ramp", "paper_dlc_half_75kmh")
DENSE = "traffic/motorway_dense"
#: Parts of the loop's per-step cost split (metrics ``<part>_step_ms``); the rest of a
#: step (``other_step_ms``) is the session's tactics and interaction bookkeeping.
PARTS = ("sumo", "observe", "push", "reference", "controller", "plant", "bookkeeping")
#: State fields of `predcomp.vehicle.state.VehicleState`, in order.
FIELDS = ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "steer_rad")
#: QP states (e_y, e_psi, vy, r, delta) in predcomp.control.prediction_model's full model (path frame, lag).
QP_STATES = [3, 4, 5, 6, 7]
#: Headline keys of `run_bench`, in table order, with their targets (issue 8).
TARGETS: dict[str, str] = {
    "controller_step_p50_ms": "", "controller_step_p99_ms": "<= 4 x p50 and <= 2",
    "controller_step_p999_ms": "", "degraded_step_share": "", "solver_share": "",
    "cvxpy_rebuild_ratio": ">= 50", "plant_substep_us": "", "plant_sim_second_ms": "",
    "realtime_factor_free_flow": ">= 100", "realtime_factor_dense": "",
    "overhead_vs_bare_sumo_dense": "<= 1.3", "extra_step_ms_dense": "", "loop_overhead_ratio": "<= 1.5",
    "extra_step_ms_100_veh": "", "extra_step_ms_1000_veh": "", "extra_step_growth": "<= 1.2", "elm_train_ms": "",
    "sklearn_mlp_train_ms": "", "elm_vs_sklearn_mlp_train_ratio": ">= 100",
    "elm_test_rmse_mm": "", "sklearn_mlp_test_rmse_mm": ">= elm_test_rmse_mm", "elm_predict_us": "", "batch_speedup_2_workers": ">= 1.8",
}


@dataclass(frozen=True)
class BenchSettings:
    """How much `run_bench` measures (the defaults take about 2-3 minutes on 2 cores).

    Attributes
    ----------
    mpc_repeats
        Closed-loop DLC runs of the MPC pooled for its step latency.
    cvxpy_steps
        Control steps (spread over one run) the same QP is also solved through cvxpy.
    cvxpy_solver
        Solver behind cvxpy: ``"OSQP"`` (the same solver: the ratio is the cost of
        re-formulating) or ``"CLARABEL"`` (an accurate interior point).
    plant_sim_s, plant_repeats
        Simulated time per plant run, s, and runs (best kept).
    cosim_repeats
        Runs per free-flow scenario and interleaved loop / bare-SUMO pairs in dense
        traffic (best kept).
    free_flow
        Shipped scenarios (names under ``scenarios/``) of the free-flow figure.
    elm_samples, hidden_nodes
        Training rows (the paper: 1250, 250 of them held out) and hidden nodes (55).
    bp_max_epochs
        BP epoch limit (early stopping usually ends it first).
    batch_runs, batch_duration_s
        Runs of the batch timed with one and with two workers, and their length, s
        (long enough that the workers' start-up, about 1 s of imports and JIT cache
        loads each, is a small part of the batch).
    batch_repeats
        Interleaved timings of each worker count (best kept: on a shared 2-core
        machine one timing of the 2-worker batch varied by ±10 %).
    """

    mpc_repeats: int = 3
    cvxpy_steps: int = 30
    cvxpy_solver: str = "OSQP"
    plant_sim_s: float = 5.0
    plant_repeats: int = 5
    cosim_repeats: int = 3
    free_flow: tuple[str, ...] = FREE_FLOW
    elm_samples: int = 1250
    hidden_nodes: int = 55
    bp_max_epochs: int = 1500
    batch_runs: int = 24
    batch_duration_s: float = 40.0
    batch_repeats: int = 2
    growth_sim_s: float = 20.0
    growth_repeats: int = 2

    @classmethod
    def quick(cls) -> BenchSettings:
        """A few seconds of everything (CI: every key is produced, the figures are rough)."""
        return cls(mpc_repeats=1, cvxpy_steps=3, plant_sim_s=1.0, plant_repeats=2, cosim_repeats=1,
                   free_flow=("paper_dlc_half_75kmh",), elm_samples=400, bp_max_epochs=30,
                   batch_runs=4, batch_duration_s=2.0, batch_repeats=1, growth_sim_s=2.0, growth_repeats=1)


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


# ------------------------------------------------------------------------------ loop

def shipped(name: str):
    """A shipped scenario by its name under ``scenarios/`` (e.g. ``traffic/motorway_dense``)."""
    from predcomp.scenario import load_scenario

    return load_scenario(REPO / "scenarios" / f"{name}.toml")


def bare_sumo_loop_s(sc, seed: int) -> float:
    """Wall time of SUMO alone stepping the scenario's traffic for its duration (no ego), s."""
    from predcomp.sim.sumo_bridge import SumoBridge, SumoOptions
    from predcomp.sim.traffic import plan_traffic

    with tempfile.TemporaryDirectory() as work:
        plan = plan_traffic(sc, Path(work), seed)
        options = SumoOptions(step_length_s=sc.control_period_s, seed=seed,
                              lateral_resolution_m=sc.sumo.lateral_resolution_m)
        with SumoBridge.start(sc.net_file, options, route_files=plan.route_files,
                              additional_files=plan.additional_files) as sim:
            t0 = time.perf_counter()
            for _ in range(sc.steps):
                sim.step()
            return time.perf_counter() - t0


def free_flow_loop(names: tuple[str, ...] = FREE_FLOW, repeats: int = 3, controller: str = "mpc") -> list[dict]:
    """Per shipped scenario, the metrics of the run with the best loop real-time factor."""
    from predcomp.sim.cosim import run_scenario

    rows = []
    for name in names:
        sc = shipped(name)
        runs = [run_scenario(sc, controller).metrics for _ in range(repeats)]
        best = max(runs, key=lambda m: m["loop_realtime_factor"])
        loop_ms = 1e3 * sc.control_period_s / best["loop_realtime_factor"]  # a whole step
        parts = {f"{p}_step_ms": best[f"{p}_step_ms"] for p in PARTS}
        rows.append({"scenario": name, "status": best["status"], "realtime_factor": best["realtime_factor"],
                     "loop_realtime_factor": best["loop_realtime_factor"], "loop_step_ms": loop_ms,
                     **parts, "other_step_ms": loop_ms - sum(parts.values())})
    return rows


def dense_vs_bare(name: str = DENSE, repeats: int = 3, controller: str = "mpc") -> dict[str, Any]:
    """Our loop in dense traffic against bare SUMO stepping the same demand, interleaved.

    Both run in this process with the same SUMO options and seed; the best of each is kept.
    """
    from predcomp.sim.cosim import run_scenario

    sc = shipped(name)
    ours, bare, status = [], [], ""
    for _ in range(repeats):
        m = run_scenario(sc, controller).metrics
        status = m["status"]
        ours.append(sc.duration_s / m["loop_realtime_factor"])
        bare.append(bare_sumo_loop_s(sc, sc.seed))
    sim_s = sc.duration_s
    # the ratio depends on how busy SUMO is; our own cost per step does not (much)
    extra_ms = 1e3 * (min(ours) - min(bare)) / sc.steps
    return {"scenario": name, "status": status, "sim_s": sim_s, "loop_s": min(ours), "bare_sumo_s": min(bare),
            "realtime_factor": sim_s / min(ours), "overhead_vs_bare_sumo": min(ours) / min(bare),
            "bare_sumo_step_ms": 1e3 * min(bare) / sc.steps, "extra_step_ms": extra_ms}


# ------------------------------------------------------------------------------ network size

GROWTH_VEHICLES = (100, 1000)


def grid_city(d: Path, vehicles: int, seed: int) -> tuple[Path, Path]:
    """A generated 12 x 12 grid city (150 m blocks, 2 lanes each way) with ``vehicles``
    random-walk cars inserted over the first 5 s and the ego ``ego`` on a straight row,
    written into ``d``: (its .sumocfg at 0.05 s steps, a scenario taking over ``ego``)."""
    import subprocess
    import xml.etree.ElementTree as ET

    from predcomp.road.nets import find_sumo_tool
    from predcomp.road.road import read_net

    net_file = d / "grid.net.xml"
    if not net_file.exists():
        subprocess.run([str(find_sumo_tool("netgenerate")), "--grid", "--grid.number", "12", "--grid.length", "150",
                        "--default.lanenumber", "2", "--default.speed", "13.89", "--no-turnarounds", "true",
                        "--tls.guess", "false", "-o", str(net_file)], check=True, capture_output=True)
    net = read_net(net_file)
    rng = np.random.default_rng(seed)
    edges = [e for e in net.getEdges() if not e.getID().startswith(":")]
    root = ET.Element("routes")
    ET.SubElement(root, "vType", id="car", accel="2.6", decel="4.5", sigma="0.5", length="4.5")
    row = [f"A{i}A{i + 1}" for i in range(11)]  # the ego's straight row along x = 0
    ET.SubElement(root, "vehicle", id="ego", type="car", depart="0", departPos="10", departSpeed="0",
                  departLane="0").append(ET.Element("route", edges=" ".join(row)))
    for i in range(vehicles):
        walk = [edges[int(rng.integers(len(edges)))]]
        for _ in range(12):
            out = [e for e in walk[-1].getOutgoing() if e.getToNode() != walk[-1].getFromNode()]
            if not out:
                break
            walk.append(out[int(rng.integers(len(out)))])
        v = ET.SubElement(root, "vehicle", id=f"bg{i}", type="car", depart=f"{5.0 * i / vehicles:.2f}",
                          departPos="random_free", departLane="free", departSpeed="max")
        v.append(ET.Element("route", edges=" ".join(e.getID() for e in walk)))
    routes = d / f"grid_{vehicles}.rou.xml"
    ET.ElementTree(root).write(routes)
    cfg = d / f"grid_{vehicles}.sumocfg"
    cfg.write_text(f'<configuration><input><net-file value="{net_file.name}"/><route-files '
                   f'value="{routes.name}"/></input><time><step-length value="0.05"/></time>'
                   '</configuration>')
    takeover = d / f"takeover_{vehicles}.toml"
    takeover.write_text(f'road_type = "other"\nsumocfg = "{cfg.name}"\nduration_s = 60.0\n'
                        '[ego]\ntake_over = "ego"\nspeed_mps = 12.0\n')
    return cfg, takeover


#: Steps of the growth loops left out of their timing: the ego departs at t = 0 and is taken
#: over within them, and the take-over's one-time cost (building its course) is not a step's.
GROWTH_WARMUP_STEPS = 20


def _growth_loop_s(task: tuple) -> tuple[float, int, str | None]:
    """Worker (a fresh spawned process: libsumo cannot run a second simulation after a
    take-over in the same process): (wall time of the steps after `GROWTH_WARMUP_STEPS`, s;
    vehicles running; ego outcome, ``late_take_over`` if it was not taken over by then)."""
    cfg, takeover, steps, seed = task
    import libsumo

    from predcomp.sim.plugin import TakeOver
    from predcomp.sim.sumo_bridge import sumo_binary

    libsumo.start([str(sumo_binary()), "-c", cfg, "--seed", str(seed), "--no-step-log", "true",
                   "--no-warnings", "true", "--collision.action", "none", "--time-to-teleport", "-1"])
    try:
        ego = TakeOver(libsumo, "ego", takeover) if takeover else None
        late = False
        t0 = time.perf_counter()
        for k in range(steps):
            if k == GROWTH_WARMUP_STEPS:
                late = ego is not None and ego.session is None
                t0 = time.perf_counter()
            libsumo.simulationStep()
            if ego is not None:
                ego.step()
                if ego.outcome:
                    break
        loop_s = time.perf_counter() - t0
        outcome = None if ego is None else ("late_take_over" if late else
                                            ego.outcome.status if ego.outcome else "running")
        return loop_s, int(libsumo.vehicle.getIDCount()), outcome
    finally:
        libsumo.close()


def network_growth(vehicles: tuple[int, ...] = GROWTH_VEHICLES, sim_s: float = 20.0, repeats: int = 2,
                   seed: int = 1) -> dict[str, Any]:
    """The plugin loop's extra cost per step over bare SUMO on the same generated city, for
    each number of background vehicles: does what predcomp queries grow with the network?

    Bare: the caller's loop steps SUMO and SUMO drives the ego. Plugin: the same loop with
    `predcomp.sim.plugin.TakeOver` driving the ego (MPC, plant, observation by subscription).
    Each loop runs in its own spawned process, interleaved, best of ``repeats``;
    ``extra_step_ms`` is (plugin - bare) / steps, over the steps after the take-over's
    warm-up (`GROWTH_WARMUP_STEPS`).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    out: dict[str, Any] = {}
    steps = int(round(sim_s / 0.05))
    timed = steps - GROWTH_WARMUP_STEPS
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="predcomp-grid-") as tmp:
        d = Path(tmp)
        for n in vehicles:
            cfg, takeover = grid_city(d, n, seed)
            bare, plugin, running, outcome = [], [], 0, None
            for _ in range(repeats):
                for mode in (None, str(takeover)):
                    with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                        loop_s, running, o = pool.submit(_growth_loop_s, (str(cfg), mode, steps, seed)).result()
                    (plugin if mode else bare).append(loop_s)
                    outcome = o if mode else outcome
            out[n] = {"vehicles_running": running, "ego": outcome, "bare_step_ms": 1e3 * min(bare) / timed,
                      "plugin_step_ms": 1e3 * min(plugin) / timed,
                      "extra_step_ms": 1e3 * (min(plugin) - min(bare)) / timed}
    return out


# ------------------------------------------------------------------------------ estimators

def training_rows(n: int, seed: int = 0):
    """``n`` rows (drawn without replacement) of real training data: the MPC's predictive
    error on four training scenarios (DLCs and constant turns), paper features; returns
    (x, y, feature names, target names)."""
    from predcomp.experiments.runs import collect
    from predcomp.learning.training import dataset

    names = ("train_dlc_60kmh", "train_turn_54kmh", "train_dlc_67kmh", "train_turn_40kmh")
    table, _ = collect([shipped(f"training/{name}") for name in names])
    data = dataset(table, "paper")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(data.x), size=min(n, len(data.x)), replace=False)
    return data.x[pick], data.y[pick], data.feature_names, data.target_names


#: ELM sizes the estimator benchmark chooses from on validation rows, and its regularisation.
ELM_SIZES = (55, 100, 200, 400)
ELM_C = 1e3


def estimator_cost(n_samples: int = 1250, hidden_nodes: int = 55, bp_max_epochs: int = 1500,
                   seed: int = 0, repeats: int = 5) -> dict[str, Any]:
    """ELM (eq. 10, best of ``repeats``) and BP (scikit-learn's MLPRegressor with
    ``hidden_nodes``, early-stopped Adam, once) training time on the same rows, their lateral
    test RMSE on the same held-out 20 % (the paper's 1250 / 250), and one ELM prediction.

    The last fifth of the training rows is the validation set of both: BP's early
    stopping, and the ELM's size (`ELM_SIZES`, chosen by validation RMSE, then refitted on
    all training rows). The test rows are used for nothing else."""
    from predcomp.learning.elm import Standardiser, fit_elm
    from predcomp.learning.estimators import BpSettings, fit_bp, make_model

    x, y, names, targets = training_rows(n_samples, seed)
    n_val = max(1, len(x) // 5)
    xs, ys = Standardiser.fit(x[n_val:]), Standardiser.fit(y[n_val:])
    z, t = xs.transform(x), ys.transform(y)
    zte, tte = z[:n_val], t[:n_val]  # the test rows
    ztr, ttr = z[n_val:], t[n_val:]
    n_es = max(1, len(ztr) // 5)  # BP's early-stopping rows, out of its training rows
    zva, tva = ztr[-n_es:], ttr[-n_es:]
    def val_mse(n_hidden: int) -> float:
        fit = fit_elm(ztr[:-n_es], ttr[:-n_es], n_hidden, ELM_C, np.random.default_rng([seed, 0]))
        return float(np.mean((fit.predict(zva) - tva) ** 2))
    elm_nodes = min(ELM_SIZES, key=val_mse)
    elm_s = []
    reg = None
    for r in range(repeats):
        t0 = time.perf_counter()
        reg = fit_elm(ztr, ttr, elm_nodes, ELM_C, np.random.default_rng([seed, r]))
        elm_s.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    bp = fit_bp(ztr[:-n_es], ttr[:-n_es], zva, tva, hidden_nodes, np.random.default_rng([seed, 2]),
                BpSettings(max_epochs=bp_max_epochs))
    bp_s = time.perf_counter() - t0
    lat = targets.index("pred_err_lat_m") if "pred_err_lat_m" in targets else 0

    def test_rmse_mm(pred: np.ndarray) -> float:
        err = ys.inverse(pred)[:, lat] - ys.inverse(tte)[:, lat]
        return float(np.sqrt(np.mean(err**2)) * 1e3)
    model = make_model("elm", "paper", names, targets, xs, ys, reg, x[n_val:], {})
    row = x[0].copy()
    model.predict_one(row)
    n_pred = 2000
    t0 = time.perf_counter()
    for _ in range(n_pred):
        model.predict_one(row)
    predict_s = (time.perf_counter() - t0) / n_pred
    return {"samples": int(len(x)), "held_out": int(n_val), "hidden_nodes": hidden_nodes, "elm_hidden_nodes": elm_nodes,
            "elm_train_ms": min(elm_s) * 1e3, "sklearn_mlp_train_ms": bp_s * 1e3, "bp_epochs": int(bp.epochs),
            "elm_test_rmse_mm": test_rmse_mm(reg.predict(zte)), "sklearn_mlp_test_rmse_mm": test_rmse_mm(bp.predict(zte)),
            "elm_predict_us": predict_s * 1e6}


# ------------------------------------------------------------------------------ batch

BATCH_SCENARIO = """
name = "bench_batch"
description = "predcomp bench: lane keeping at 90 km/h with the paper's model mismatch"
road_type = "motorway_straight"
net = "{net}"
duration_s = {duration_s}
[ego]
speed_mps = 25.0
route = ["approach", "main", "exit"]
start_lane = 1
start_pos_m = 20.0
[mpc.mismatch]
cg_shift_m = 0.25
cornering_stiffness_scale = 1.3
"""


def batch_speedup(runs: int = 24, duration_s: float = 40.0, workers: tuple[int, ...] = (1, 2),
                  repeats: int = 1) -> dict[str, Any]:
    """Wall time of the same batch (``runs`` free-flow MPC runs of `BATCH_SCENARIO`, seeds
    1..runs, ``duration_s`` each) on each number of local worker processes, process
    start-up included; a fresh output folder each time; ``repeats`` interleaved rounds,
    the best of each worker count kept."""
    from predcomp.experiments.batch import plan_batch, run_batch

    walls: dict[int, float] = {}
    with tempfile.TemporaryDirectory(prefix="predcomp-bench-") as work:
        d = Path(work)
        src = d / "scenarios"
        src.mkdir()
        (src / "bench.toml").write_text(BATCH_SCENARIO.format(
            net=REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml", duration_s=duration_s))
        plan = plan_batch([src], ["mpc"], ["free"], list(range(1, runs + 1)))
        all_walls: dict[int, list[float]] = {n: [] for n in workers}
        for r in range(max(1, repeats)):
            for n in workers:
                t0 = time.perf_counter()
                result = run_batch(plan, d / f"out{n}-{r}", executor="local", workers=n)
                all_walls[n].append(time.perf_counter() - t0)
                if result.failed:
                    logger.warning("bench batch with %d workers: %d runs failed", n, result.failed)
        walls = {n: min(v) for n, v in all_walls.items()}
    out: dict[str, Any] = {"runs": runs, "duration_s": duration_s, "wall_s": {str(k): v for k, v in walls.items()},
                           "all_wall_s": {str(k): v for k, v in all_walls.items()}}
    if 1 in walls and 2 in walls:
        out["speedup_2_workers"] = walls[1] / walls[2]
    return out


# ------------------------------------------------------------------------------ all together

def machine() -> dict[str, Any]:
    """The machine and the versions the numbers were measured with."""
    from importlib.metadata import PackageNotFoundError, version

    from predcomp import __version__

    info: dict[str, Any] = {"predcomp": __version__, "python": platform.python_version(),
                            "platform": platform.platform(), "machine": platform.machine(),
                            "cpu_count": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        info["load_average_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    versions = {}
    for name in ("libsumo", "eclipse-sumo", "numpy", "scipy", "osqp", "daqp", "numba", "pandas", "cvxpy",
                 "threadpoolctl"):
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    info["versions"] = versions
    return info


def _p(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else math.nan


def run_bench(settings: BenchSettings | None = None,
              progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Measure every headline key (`TARGETS`) in this process, BLAS pinned to one thread.

    Parameters
    ----------
    settings
        How much to measure (`BenchSettings.quick` for CI).
    progress
        Called with the name of each part before it runs.

    Returns
    -------
    dict
        The headline keys (floats; ``cvxpy_rebuild_ratio`` None without cvxpy, with
        ``cvxpy_rebuild_ratio_reason``), ``targets``, ``details`` per part, ``settings``,
        ``machine`` and ``wall_s``.
    """
    import osqp  # noqa: F401  (load every BLAS / OpenMP library before pinning them:
    import scipy.linalg  # noqa: F401  threadpoolctl limits only what is loaded)
    from threadpoolctl import threadpool_info, threadpool_limits

    from predcomp.control.mpc import MpcConfig
    from predcomp.sim import cosim  # noqa: F401
    try:
        import cvxpy  # noqa: F401
    except ImportError:
        pass

    s = settings or BenchSettings()
    say = progress or (lambda _msg: None)
    t_start = time.perf_counter()
    out: dict[str, Any] = {}
    details: dict[str, Any] = {}
    with threadpool_limits(limits=1):
        say("MPC step in the closed loop (paper DLC, 75 km/h) and the same QP through cvxpy")
        mt = mpc_closed_loop(repeats=s.mpc_repeats, cvxpy_steps=s.cvxpy_steps, cvxpy_solver=s.cvxpy_solver)
        total_ms = mt.total_s * 1e3
        out["controller_step_p50_ms"] = _p(total_ms, 50)
        out["controller_step_p99_ms"] = _p(total_ms, 99)
        out["controller_step_p999_ms"] = _p(total_ms, 99.9)
        out["degraded_step_share"] = float(mt.degraded.mean())
        out["solver_share"] = float(mt.solve_s.sum() / mt.total_s.sum())
        details["mpc"] = {"steps": int(total_ms.size), "repeats": s.mpc_repeats, "horizon_steps": 25,
                          "control_horizon_steps": 10, "max_ms": float(total_ms.max()),
                          "solve_p50_ms": _p(mt.solve_s * 1e3, 50), "build_p50_ms": _p(mt.build_s * 1e3, 50),
                          "iterations_p50": _p(mt.iterations, 50), "cvxpy": mt.cvxpy_note,
                          "qp_solver": MpcConfig().qp_solver}
        if mt.cvxpy_s.size:
            cvx_p50 = _p(mt.cvxpy_s * 1e3, 50)
            out["cvxpy_rebuild_ratio"] = cvx_p50 / out["controller_step_p50_ms"]
            details["mpc"].update(cvxpy_p50_ms=cvx_p50, cvxpy_steps=int(mt.cvxpy_s.size),
                                  cvxpy_du0_diff_p50_rad=_p(mt.cvxpy_du_diff_rad, 50),
                                  cvxpy_du0_diff_max_rad=float(mt.cvxpy_du_diff_rad.max()))
        else:
            out["cvxpy_rebuild_ratio"] = None
            out["cvxpy_rebuild_ratio_reason"] = mt.cvxpy_note

        say("MPC step per QP backend, side by side (DAQP, OSQP)")
        details["mpc_solvers"] = mpc_solver_comparison(repeats=s.mpc_repeats)

        say("plant RK4 substep")
        pc = plant_cost(sim_s=s.plant_sim_s, repeats=s.plant_repeats)
        out["plant_substep_us"] = pc["best_us_per_substep"]
        out["plant_sim_second_ms"] = pc["best_ms_per_sim_s"]
        details["plant"] = pc

        say("co-simulation loop in free flow")
        ff = free_flow_loop(s.free_flow, s.cosim_repeats)
        rtf = [r["loop_realtime_factor"] for r in ff]
        out["realtime_factor_free_flow"] = float(statistics.median(rtf))
        # a free-flow step's whole cost (the loop's wall time per step, not a sum of the timed
        # parts, which left out SUMO's moveToXY, the observation and the tactics) over what
        # the ego itself needs (controller + plant)
        out["loop_overhead_ratio"] = float(statistics.median(
            [r["loop_step_ms"] / (r["controller_step_ms"] + r["plant_step_ms"]) for r in ff]))
        details["free_flow"] = {"statistic": "median over scenarios of the best loop real-time factor",
                                "min": float(min(rtf)), "scenarios": ff}

        say("plugin loop vs bare SUMO on a generated city with 100 and 1000 vehicles")
        ng = network_growth(GROWTH_VEHICLES, s.growth_sim_s, s.growth_repeats)
        out["extra_step_ms_100_veh"] = ng[100]["extra_step_ms"]
        out["extra_step_ms_1000_veh"] = ng[1000]["extra_step_ms"]
        out["extra_step_growth"] = ng[1000]["extra_step_ms"] / ng[100]["extra_step_ms"]
        details["network_growth"] = ng

        say("co-simulation loop in dense traffic vs bare SUMO")
        dv = dense_vs_bare(repeats=s.cosim_repeats)
        out["realtime_factor_dense"] = dv["realtime_factor"]
        out["overhead_vs_bare_sumo_dense"] = dv["overhead_vs_bare_sumo"]
        out["extra_step_ms_dense"] = dv["extra_step_ms"]
        details["dense"] = dv

        say("ELM and BP (scikit-learn MLPRegressor) training, ELM prediction")
        ec = estimator_cost(s.elm_samples, s.hidden_nodes, s.bp_max_epochs)
        for key in ("elm_train_ms", "sklearn_mlp_train_ms", "elm_test_rmse_mm", "sklearn_mlp_test_rmse_mm"):
            out[key] = ec[key]
        out["elm_vs_sklearn_mlp_train_ratio"] = ec["sklearn_mlp_train_ms"] / ec["elm_train_ms"]
        out["elm_predict_us"] = ec["elm_predict_us"]
        details["estimators"] = ec

        say("batch on 1 and on 2 worker processes")
        bs = batch_speedup(s.batch_runs, s.batch_duration_s, repeats=s.batch_repeats)
        out["batch_speedup_2_workers"] = bs.get("speedup_2_workers", math.nan)
        details["batch"] = bs
        blas = [{k: v for k, v in lib.items() if k in ("internal_api", "num_threads", "version")}
                for lib in threadpool_info()]
    return {**out, "targets": dict(TARGETS), "details": details,
            "settings": dataclasses.asdict(s) | {"mode": "quick" if s == BenchSettings.quick() else "full"},
            "machine": machine() | {"blas_while_measuring": blas},
            "wall_s": time.perf_counter() - t_start}


def format_table(result: dict[str, Any]) -> str:
    """The headline keys as a Markdown table: key, value, target."""
    lines = ["| key | value | target |", "|---|---|---|"]
    for key, target in TARGETS.items():
        v = result.get(key)
        if v is None:
            text = f"n/a ({result.get(key + '_reason', 'not measured')})"
        elif isinstance(v, float) and abs(v) >= 100:
            text = f"{v:.0f}"
        elif isinstance(v, float):
            text = f"{v:.3g}"
        else:
            text = str(v)
        lines.append(f"| `{key}` | {text} | {target} |")
    return "\n".join(lines)


__all__ = [
    "BenchSettings", "FREE_FLOW", "MpcTiming", "TARGETS", "bare_sumo_loop_s", "batch_speedup", "cvxpy_step",
    "dense_vs_bare", "dlc_course", "estimator_cost", "format_table", "free_flow_loop", "machine",
    "mpc_closed_loop", "mpc_solver_comparison", "plant_cost", "plant_seconds_per_sim_second", "run_bench",
]
