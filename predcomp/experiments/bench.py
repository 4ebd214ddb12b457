"""Performance measurements of the whole product, side by side in one run (`predcomp bench`).

The measuring code the benchmark scripts (``benchmarks/bench_*.py``) and ``predcomp
bench`` share lives in one module per measured subject: the MPC step in a closed loop on
the nonlinear plant (and the same QP re-formulated through cvxpy every step) and the
plant's RK4 substep (`predcomp.experiments.bench_control`), the co-simulation loop in
free flow and in dense traffic against bare SUMO stepping the same demand, and the
plugin loop on a generated city of growing size (`predcomp.experiments.bench_loop`), ELM
and BP training and ELM prediction (`predcomp.experiments.bench_estimators`), and a batch
on one and on two worker processes (`predcomp.experiments.bench_batch`). `run_bench` here
runs them all with BLAS pinned to one thread (threadpoolctl) and returns a flat dict of
the headline keys plus the details and the machine; `format_table` renders it for the
CLI, which prints it and writes it as JSON. Everything here measures wall time, so
numbers depend on the machine and its load: they are reported, never asserted.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from predcomp.experiments.bench_batch import batch_speedup
from predcomp.experiments.bench_control import _p, dynamics_step, mpc_closed_loop, mpc_solver_comparison, plant_cost
from predcomp.experiments.bench_estimators import estimator_cost
from predcomp.experiments.bench_loop import (
    FREE_FLOW,
    GROWTH_VEHICLES,
    dense_vs_bare,
    free_flow_loop,
    network_growth,
)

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
    "dynamics_step_p50_ms": "", "dynamics_step_p99_ms": "<= 1", "dynamics_step_p999_ms": "",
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

        say("controller step with the learned dynamics in the prediction (mpc+elm-dynamics, paper DLC)")
        ds = dynamics_step(repeats=s.mpc_repeats)
        for q in ("p50", "p99", "p999"):
            out[f"dynamics_step_{q}_ms"] = ds["mpc+elm-dynamics"][f"{q}_ms"]
        details["dynamics"] = ds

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


__all__ = ["TARGETS", "BenchSettings", "format_table", "machine", "run_bench"]
