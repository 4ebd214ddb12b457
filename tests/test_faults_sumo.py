"""SUMO faults in real runs (issue 8): SUMO closed or killed under the loop, the ego moved
off the network by someone else, a collision.

Each run ends with its outcome (never an exception), the process leaves no SUMO behind
(libsumo unloaded; no ``sumo`` child process for TraCI), and the next run in the same
process starts cleanly and gives the same trace as a run in a fresh state.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from predcomp.scenario import load_scenario
from predcomp.sim import sumo_bridge as bridge_mod
from predcomp.sim.cosim import run_scenario
from predcomp.sim.records import TIMING_COLUMNS

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
SCENARIO = f"""
name = "sumo_faults"
road_type = "motorway_straight"
net = "{NET}"
duration_s = 3.0
[ego]
speed_mps = 25.0
route = ["approach", "main", "exit"]
start_lane = 1
start_pos_m = 20.0
"""
FAULT_STEP = 20  # SumoBridge.step calls before the fault (1 start step + 19 loop steps)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("sumo_faults") / "sumo_faults.toml"
    path.write_text(SCENARIO)
    return load_scenario(path)


@pytest.fixture(scope="module")
def clean_trace(scenario):
    result = run_scenario(scenario, "mpc")
    assert result.outcome.status == "completed"
    return result.trace.drop(columns=list(TIMING_COLUMNS))


def _sumo_children() -> list[str]:
    """Command lines of live child processes of this process that run a SUMO binary."""
    me = str(os.getpid())
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmd = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if fields[1] == me and fields[0] != "Z" and "sumo" in cmd:
            found.append(cmd)
    return found


def _libsumo_loaded() -> bool:
    import libsumo

    try:
        return bool(libsumo.simulation.isLoaded())
    except Exception:  # libsumo raises when nothing is loaded on some versions
        return False


def _inject_at_step(monkeypatch, action, at: int = FAULT_STEP) -> None:
    """Run ``action(bridge)`` just before the ``at``-th call of SumoBridge.step."""
    orig = bridge_mod.SumoBridge.step
    n = {"calls": 0}

    def step(self):
        n["calls"] += 1
        if n["calls"] == at:
            action(self)
        return orig(self)

    monkeypatch.setattr(bridge_mod.SumoBridge, "step", step)


def _assert_clean_next_run(scenario, clean_trace, backend="libsumo"):
    assert not _sumo_children()
    assert not _libsumo_loaded()
    again = run_scenario(scenario, "mpc", backend=backend)
    assert again.outcome.status == "completed"
    pd.testing.assert_frame_equal(again.trace.drop(columns=list(TIMING_COLUMNS)), clean_trace)


def test_libsumo_closed_under_the_loop(scenario, clean_trace, monkeypatch):
    import libsumo

    _inject_at_step(monkeypatch, lambda sim: libsumo.close())
    result = run_scenario(scenario, "mpc")
    assert result.outcome.status == "sumo_error"
    assert "SUMO (libsumo) failed" in result.outcome.reason
    assert len(result.trace) == FAULT_STEP - 1
    assert result.metrics["status"] == "sumo_error"
    monkeypatch.undo()
    _assert_clean_next_run(scenario, clean_trace)


def test_traci_sumo_process_killed_under_the_loop(scenario, clean_trace, monkeypatch):
    seen: list[list[str]] = []

    def kill_sumo(sim):
        seen.append(_sumo_children())  # the probe sees the live SUMO before the kill
        sim._process.kill()

    _inject_at_step(monkeypatch, kill_sumo)
    result = run_scenario(scenario, "mpc", backend="traci")
    assert len(seen) == 1 and len(seen[0]) == 1
    assert result.outcome.status == "sumo_error"
    assert "SUMO (traci) failed" in result.outcome.reason
    assert len(result.trace) == FAULT_STEP - 1
    assert not _sumo_children()  # the killed SUMO was reaped, not left a zombie
    monkeypatch.undo()
    _assert_clean_next_run(scenario, clean_trace, backend="traci")


def test_ego_moved_off_the_network(scenario, clean_trace, monkeypatch):
    def teleport_far_away(sim):
        sim.raw_api.vehicle.moveToXY("ego", "", -1, 5000.0, 5000.0, 90.0, 2)

    _inject_at_step(monkeypatch, teleport_far_away)
    result = run_scenario(scenario, "mpc")
    assert result.outcome.status == "off_road", result.outcome.reason
    assert len(result.trace) == FAULT_STEP
    # the last row still records the plant's own pose, not SUMO's nonsense
    assert np.isfinite(result.trace[["x_m", "y_m"]].to_numpy()).all()
    assert result.trace["x_m"].max() < 1000.0
    monkeypatch.undo()
    _assert_clean_next_run(scenario, clean_trace)


def test_collision_ends_the_run_with_its_outcome(scenario, clean_trace, monkeypatch):
    def wall_ahead(sim):
        obs = sim.ego_observation()
        sim.add_vehicle("wall", [obs.edge_id, "main", "exit"], obs.lane_index, obs.lane_pos_m + 6.0, 0.0)
        sim.set_speed_mode("wall", 0)
        sim.set_vehicle_speed("wall", 0.0)

    _inject_at_step(monkeypatch, wall_ahead)
    result = run_scenario(scenario, "mpc")
    assert result.outcome.status == "collision", result.outcome.reason
    assert "'wall'" in result.outcome.reason
    assert result.metrics["ego_collisions"] == 1
    assert len(result.trace) < scenario.steps
    monkeypatch.undo()
    _assert_clean_next_run(scenario, clean_trace)


def test_ten_faulty_runs_in_a_row_leave_nothing_behind(scenario, clean_trace, monkeypatch):
    import libsumo

    for i in range(10):
        with monkeypatch.context() as m:
            _inject_at_step(m, lambda sim: libsumo.close(), at=5 + i)
            assert run_scenario(scenario, "mpc").outcome.status == "sumo_error"
    _assert_clean_next_run(scenario, clean_trace)
