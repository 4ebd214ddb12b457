"""Plant faults in real closed-loop runs in SUMO (issue 8).

A NaN (or inf) steering command, and a physical spin-out (an SUV on ice at 30 m/s
with a 0.1 rad sine steer at 0.5 Hz forced onto the controller's output): the plant's
divergence guard ends the run with ``plant_diverged`` and its reason, the files are
complete strict JSON / CSV, and no non-finite value ever reaches SUMO (SUMO accepts
NaN silently, so every ``moveToXY`` / ``setSpeed`` call of the run is recorded).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.control import controllers as controllers_mod
from predcomp.scenario import load_scenario
from predcomp.sim.cosim import run_scenario

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
BASE = f"""
road_type = "motorway_straight"
net = "{NET}"
duration_s = {{duration}}
[ego]
vehicle = "{{vehicle}}"
speed_mps = {{speed}}
route = ["approach", "main", "exit"]
start_lane = 1
start_pos_m = 20.0
[road]
surface = "{{surface}}"
"""


def _scenario(tmp_path: Path, name: str, *, duration=3.0, vehicle="d_class_sedan", speed=25.0,
              surface="dry"):
    path = tmp_path / f"{name}.toml"
    path.write_text(BASE.format(duration=duration, vehicle=vehicle, speed=speed, surface=surface))
    return load_scenario(path)


@pytest.fixture
def sumo_calls(monkeypatch):
    """Every (x, y, angle) moveToXY and every setSpeed value the run sends to libsumo."""
    import libsumo  # a dependency: a missing one must fail, not skip
    calls: dict[str, list] = {"move": [], "speed": []}
    move, set_speed = libsumo.vehicle.moveToXY, libsumo.vehicle.setSpeed

    def spy_move(vid, edge, lane, x, y, angle=-1073741824.0, keep_route=1, *rest):
        calls["move"].append((x, y, angle))
        return move(vid, edge, lane, x, y, angle, keep_route, *rest)

    def spy_speed(vid, speed):
        calls["speed"].append(speed)
        return set_speed(vid, speed)

    monkeypatch.setattr(libsumo.vehicle, "moveToXY", spy_move)
    monkeypatch.setattr(libsumo.vehicle, "setSpeed", spy_speed)
    return calls


def _force_steer(monkeypatch, steer_of_step) -> None:
    """Replace the MPC stack's steering command at control step k by ``steer_of_step(k)``
    (None keeps the controller's own)."""
    orig = controllers_mod.MpcStack.step
    k = {"n": -1}

    def step(self, state, ref):
        out = orig(self, state, ref)
        k["n"] += 1
        forced = steer_of_step(k["n"])
        return out if forced is None else dataclasses.replace(out, steer_cmd_rad=forced)

    monkeypatch.setattr(controllers_mod.MpcStack, "step", step)


def _all_finite(calls) -> bool:
    return all(math.isfinite(v) for c in calls["move"] for v in c) and all(
        math.isfinite(v) for v in calls["speed"])


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_command_ends_the_run_and_never_reaches_sumo(tmp_path, monkeypatch, sumo_calls, bad):
    sc = _scenario(tmp_path, "nan_cmd")
    _force_steer(monkeypatch, lambda k: bad if k == 20 else None)
    result = run_scenario(sc, "mpc")
    assert result.outcome.status == "plant_diverged"
    assert "non-finite" in result.outcome.reason and "t = 1.05 s" in result.outcome.reason
    assert len(result.trace) == 21
    assert len(sumo_calls["move"]) == 21  # the start pose and steps 0..19: none after the fault
    assert _all_finite(sumo_calls)
    # the plant kept its last finite state: positions in the trace are finite throughout
    assert np.isfinite(result.trace[["x_m", "y_m", "yaw_rad", "vx_mps"]].to_numpy()).all()


def test_spin_out_on_ice_ends_with_the_guards_reason(tmp_path, monkeypatch, sumo_calls):
    sc = _scenario(tmp_path, "ice_spin", duration=8.0, vehicle="rwd_rear_biased", speed=30.0, surface="ice")
    _force_steer(monkeypatch, lambda k: 0.1 * math.sin(2.0 * math.pi * 0.5 * (k + 1) * sc.control_period_s))
    result = run_scenario(sc, "mpc")
    tr = result.trace
    assert result.outcome.status == "plant_diverged"
    assert "spin-out" in result.outcome.reason
    assert len(tr) < sc.steps
    # it really spun: the body slip grew far beyond anything a tracking car shows
    beta = np.arctan2(tr["vy_mps"], tr["vx_mps"]).abs()
    assert beta.iloc[-1] > 0.3
    assert _all_finite(sumo_calls)
    # the footprint gap and TTC are inf by definition when no vehicle is near / closing
    finite = tr.drop(columns=["ref_edge_id", "sumo_edge_id", "speed_limited_by", "gap_any_m", "ttc_any_s"])
    assert np.isfinite(finite.select_dtypes("number").fillna(0.0).to_numpy()).all()


def test_spin_out_run_writes_complete_files_via_the_cli(tmp_path, monkeypatch, sumo_calls):
    (tmp_path / "ice.toml").write_text(BASE.format(duration=8.0, vehicle="rwd_rear_biased", speed=30.0,
                                                   surface="ice"))
    _force_steer(monkeypatch, lambda k: 0.1 * math.sin(2.0 * math.pi * 0.5 * (k + 1) * 0.05))
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "ice.toml"), "--out", str(out)]) == 0
    assert main(["run", str(tmp_path / "ice.toml"), "--out", str(tmp_path / "strict"), "--strict"]) == 1
    metrics = json.loads((out / "metrics.json").read_text())  # strict JSON: NaN are null
    assert metrics["status"] == "plant_diverged" and "spin-out" in metrics["reason"]
    trace = pd.read_csv(out / "trace.csv")
    assert len(trace) == round(metrics["sim_time_s"] / 0.05)
