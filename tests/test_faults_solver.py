"""Solver faults injected into real closed-loop runs in SUMO (issue 8).

OSQP limited to one iteration, bounds made infeasible (crossed, or consistent row by
row but contradictory), NaN in the cost: the MPC's fallback steers, every failed step
is counted in the metrics, K = ``max_consecutive_failures`` failures in a row end the
run with ``qp_failed``, and no faulty step is ever recorded as ``solved`` (OSQP 1.1.3
accepts bad updates silently and can return a stale "solved"; the wrapper refuses
them, and the MPC must not solve the previous step's data instead).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from predcomp.control import mpc as mpc_mod
from predcomp.control import qp as qp_mod
from predcomp.scenario import load_scenario
from predcomp.sim.cosim import run_scenario

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
SCENARIO = f"""
name = "solver_faults"
road_type = "motorway_straight"
net = "{NET}"
duration_s = 3.0
[ego]
speed_mps = 25.0
route = ["approach", "main", "exit"]
start_lane = 1
start_pos_m = 20.0
[reference]
maneuver = "lane_change"
start_s_m = 10.0
length_m = 60.0
"""
K = mpc_mod.MpcConfig().max_consecutive_failures


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("solver") / "solver_faults.toml"
    path.write_text(SCENARIO)
    return load_scenario(path)


@pytest.fixture(scope="module")
def clean(scenario):
    result = run_scenario(scenario, "mpc")
    assert result.outcome.status == "completed"
    assert set(result.trace["qp_status"]) == {"solved"}
    return result


def _inject(monkeypatch, corrupt, steps: set[int]) -> None:
    """Apply ``corrupt(kwargs)`` to every QP solve the MPC makes on the given control steps
    (all its calls of the step: first solve and any retry), counting steps from 0."""
    step_of = {"k": -1}
    orig_step = mpc_mod.PathTrackingMpc.step
    orig_solve = qp_mod.QpSolver.solve

    def step(self, *args, **kwargs):
        step_of["k"] += 1
        return orig_step(self, *args, **kwargs)

    def solve(self, **kwargs):
        if step_of["k"] in steps:
            kwargs = corrupt(self, dict(kwargs))
        return orig_solve(self, **kwargs)

    monkeypatch.setattr(mpc_mod.PathTrackingMpc, "step", step)
    monkeypatch.setattr(qp_mod.QpSolver, "solve", solve)


def nan_cost(solver, kw):
    """A NaN in the linear cost the MPC passes (its first solve of a step passes q, a retry
    passes only bounds: the wrapper then still holds the refused step's predecessor)."""
    if kw.get("q") is not None:
        q = np.array(kw["q"])
        q[0] = math.nan
        kw["q"] = q
    return kw


def crossed_bounds(solver, kw):
    l = np.array(solver._l if kw.get("l") is None else kw["l"])
    u = np.array(solver._u if kw.get("u") is None else kw["u"])
    l[0], u[0] = 1.0, -1.0  # Δu_0 in [1, -1]
    kw["l"], kw["u"] = l, u
    return kw


def contradictory_bounds(solver, kw):
    """Every row has l <= u, but Δu_0 >= 1 rad contradicts Δu_0 <= 1 mrad: primal infeasible."""
    l = np.array(solver._l if kw.get("l") is None else kw["l"])
    u = np.array(solver._u if kw.get("u") is None else kw["u"])
    l[0], u[0] = -1e-3, 1e-3   # row 0: Δu_0
    nc = mpc_mod.MpcConfig().control_horizon_steps
    l[nc], u[nc] = 1.0, np.inf  # row nc: Δu_0 - s_u <= ...; here >= 1
    l[3 * nc], u[3 * nc] = 0.0, 0.0  # the steering-bound slack s_u pinned to 0
    kw["l"], kw["u"] = l, u
    return kw


FAULTS = {"nan_cost": nan_cost, "crossed_bounds": crossed_bounds,
          "contradictory_bounds": contradictory_bounds}
EXPECTED_STATUS = {"nan_cost": {"invalid_data"}, "crossed_bounds": {"invalid_data"},
                   "contradictory_bounds": {"primal_infeasible", "primal_infeasible_inaccurate"}}


def test_max_iter_one_falls_back_counts_and_ends_after_k_failures(scenario):
    # OSQP at one iteration (DAQP, the default, solves these QPs in a few iterations)
    sc = dataclasses.replace(scenario, mpc=dataclasses.replace(scenario.mpc, qp_solver="osqp", osqp_max_iter=1))
    result = run_scenario(sc, "mpc")
    tr = result.trace
    assert result.outcome.status == "qp_failed"
    assert "max_iter" in result.outcome.reason
    assert len(tr) == K  # the K-th consecutive failure ends the run
    assert tr["qp_fallback"].all() and result.metrics["qp_fail_count"] == K
    assert tr["mpc_degraded"].all() and result.metrics["mpc_degraded_steps"] == K  # a fallback is degraded
    assert set(tr["qp_status"]) == {"max_iter_reached"}  # finite but wrong: never "solved"
    assert np.isfinite(tr["steer_cmd_rad"]).all()


@pytest.mark.parametrize("fault", FAULTS)
def test_a_few_faulty_steps_use_the_fallback_and_the_run_goes_on(scenario, clean, monkeypatch, fault):
    faulty = {20, 21, 22}
    _inject(monkeypatch, FAULTS[fault], faulty)
    result = run_scenario(scenario, "mpc")
    tr = result.trace
    assert result.outcome.status == "completed", result.outcome.reason
    assert result.metrics["qp_fail_count"] == len(faulty)
    bad = tr.index[tr["qp_fallback"]]
    assert set(bad) == faulty
    assert set(tr.index[tr["mpc_degraded"]]) == faulty and result.metrics["mpc_degraded_steps"] == len(faulty)
    # never a stale "solved": the faulty steps carry the fault's own status
    assert set(tr.loc[sorted(faulty), "qp_status"]) <= EXPECTED_STATUS[fault]
    # the fallback shifts the previous plan: the steering stays continuous and finite
    steer = tr["steer_mpc_rad"].to_numpy()
    assert np.isfinite(steer).all()
    rate_max = scenario.mpc.steer_rate_max_radps * scenario.control_period_s
    assert np.abs(np.diff(steer)).max() <= rate_max + 1e-9
    # before the fault the run is the clean one, bit for bit
    before = slice(0, min(faulty))
    assert np.array_equal(tr["steer_cmd_rad"].to_numpy()[before],
                          clean.trace["steer_cmd_rad"].to_numpy()[before])


@pytest.mark.parametrize("fault", FAULTS)
def test_k_consecutive_faulty_steps_end_the_run_with_qp_failed(scenario, monkeypatch, fault):
    start = 15
    _inject(monkeypatch, FAULTS[fault], set(range(start, start + 3 * K)))
    result = run_scenario(scenario, "mpc")
    tr = result.trace
    assert result.outcome.status == "qp_failed"
    assert len(tr) == start + K
    assert result.metrics["qp_fail_count"] == K
    assert result.metrics["status"] == "qp_failed" and result.metrics["reason"] == result.outcome.reason
    assert not tr["qp_fallback"].iloc[:start].any() and tr["qp_fallback"].iloc[start:].all()
    assert "solved" not in set(tr["qp_status"].iloc[start:])


def test_fallback_count_is_consecutive_not_total(scenario, monkeypatch):
    # K - 1 failures, one good step, K - 1 failures: 2K - 2 fallbacks, no qp_failed
    faulty = set(range(10, 10 + K - 1)) | set(range(10 + K, 10 + 2 * K - 1))
    _inject(monkeypatch, nan_cost, faulty)
    result = run_scenario(scenario, "mpc")
    assert result.outcome.status == "completed"
    assert result.metrics["qp_fail_count"] == 2 * K - 2


def test_clean_run_has_no_degraded_step(clean):
    assert not clean.trace["mpc_degraded"].any()
    assert clean.metrics["mpc_degraded_steps"] == 0


def test_envelope_dropped_steps_are_degraded_not_fallbacks(scenario, monkeypatch):
    # a step that solved only without the slip envelope (`MpcResult.envelope_dropped`) is
    # degraded but used no fallback: the trace and the metrics tell the two apart
    dropped = {5, 6, 30}
    step_of = {"k": -1}
    orig_step = mpc_mod.PathTrackingMpc.step

    def step(self, *args, **kwargs):
        step_of["k"] += 1
        res = orig_step(self, *args, **kwargs)
        if step_of["k"] in dropped:
            res = dataclasses.replace(res, envelope_dropped=True, degraded=True)
        return res

    monkeypatch.setattr(mpc_mod.PathTrackingMpc, "step", step)
    result = run_scenario(scenario, "mpc")
    tr = result.trace
    assert result.outcome.status == "completed", result.outcome.reason
    assert set(tr.index[tr["mpc_degraded"]]) == dropped
    assert not tr["qp_fallback"].any() and result.metrics["qp_fail_count"] == 0
    assert result.metrics["mpc_degraded_steps"] == len(dropped)
