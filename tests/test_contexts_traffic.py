"""Tests of the traffic contexts' fitting to a road (predcomp.experiments.contexts) and of the
``[traffic] flow_speed_ratio`` key: the lead_brake event placed before each road's
characteristic part, stop-and-go instead of a stop, and the flows' speed ratios."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from predcomp.errors import ScenarioError
from predcomp.experiments.contexts import CONTEXTS, apply_context, feature_start_m, parse_context
from predcomp.scenario import load_scenario, scenario_problems

REPO = Path(__file__).resolve().parents[1]
ROADS = REPO / "scenarios"


def _with_context(name: str, context: str, seed: int = 1):
    path = ROADS / f"{name}.toml"
    data = tomllib.loads(path.read_text())
    sc = load_scenario(path)
    out = apply_context(data, sc, parse_context(context), seed)
    scenario, problems = scenario_problems(path, out)
    assert not problems, problems
    return scenario


@pytest.mark.parametrize("name, start_m", [
    ("constant_radius", 101.9), ("exit_loop_ramp", 125.8), ("motorway_curve", 320.5),
    ("rural_sbend", 153.4), ("paper_dlc_75kmh", 30.0), ("motorway_lane_change", 100.0),
])
def test_feature_start_is_the_curve_or_the_manoeuvre(name, start_m):
    # Curve starts measured on the shipped nets (first |curvature| >= 2e-4 1/m ahead of
    # the ego); manoeuvre starts are the files' reference.start_s_m.
    assert feature_start_m(load_scenario(ROADS / f"{name}.toml")) == pytest.approx(start_m, abs=0.5)


@pytest.mark.parametrize("name", ["constant_radius", "exit_loop_ramp", "motorway_curve", "rural_sbend"])
def test_lead_brake_braking_ends_where_the_ego_reaches_the_curve(name):
    sc = _with_context(name, "lead_brake")
    ev = sc.traffic.events[0]
    v = sc.ego.speed_mps
    assert ev.after == "resume"
    assert ev.decel_mps2 == 6.0
    assert ev.duration_s == pytest.approx(0.7 * v / 6.0, abs=1e-3)  # down to 30 % of the ego's speed
    at_curve_s = feature_start_m(sc) / v
    assert abs(ev.onset_s + ev.duration_s - at_curve_s) <= 0.5 + sc.control_period_s  # the jitter


def test_lead_brake_on_the_dlc_starts_early_but_not_before_1_s_less_jitter():
    onsets = {_with_context("paper_dlc_75kmh", "lead_brake", seed).traffic.events[0].onset_s
              for seed in range(1, 6)}
    assert all(0.5 - 1e-9 <= t <= 1.5 + 1e-9 for t in onsets)  # DLC at 1.44 s: onset clamps to 1 s
    assert len(onsets) > 1  # seeds still differ


def test_density_contexts_carry_their_flow_speed_ratio():
    assert _with_context("paper_dlc_75kmh", "dense").traffic.flow_speed_ratio == 0.9
    assert _with_context("paper_dlc_75kmh", "light").traffic.flow_speed_ratio == \
        CONTEXTS["light"].flow_speed_ratio
    assert _with_context("paper_dlc_75kmh", "dense+lead_brake").traffic.flow_speed_ratio == 0.9
    assert _with_context("paper_dlc_75kmh", "lead_brake").traffic.flow_speed_ratio is None


@pytest.mark.parametrize("table, message", [
    ('context = "density"\ndensity_vphpl = 1000\nflow_speed_ratio = -1',
     "traffic.flow_speed_ratio: must be > 0"),
    ('context = "density"\ndensity_vphpl = 1000\nflow_speed_ratio = "fast"',
     "traffic.flow_speed_ratio: must be a number"),
    ('context = "events"\nflow_speed_ratio = 1.0\n[[traffic.events]]\nkind = "lead_brake"',
     "traffic.flow_speed_ratio: applies to context 'density' only"),
])
def test_bad_flow_speed_ratio_names_the_key(tmp_path, table, message):
    text = (ROADS / "paper_dlc_75kmh.toml").read_text().split("[traffic]")[0]
    text = text.replace('net = "sumo_nets', f'net = "{REPO.as_posix()}/sumo_nets')
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n[traffic]\n" + table + "\n")
    with pytest.raises(ScenarioError, match=message):
        load_scenario(path)


@pytest.mark.sumo
@pytest.mark.parametrize("name", ["constant_radius", "exit_loop_ramp"])
def test_lead_brake_keeps_the_ego_rolling_into_the_curve(name):
    # Issue 14: the braking-and-holding leader stopped the ego at t ~ 9 s for 77 % of the
    # run on these two roads. Now: at most 10 % below 1 m/s, and the curve is driven.
    from predcomp.sim.cosim import run_scenario

    sc = _with_context(name, "lead_brake")
    result = run_scenario(sc, "mpc")
    tr = result.trace
    assert result.outcome.status == "completed"
    assert np.mean(tr["vx_mps"] < 1.0) <= 0.10
    assert tr["s_m"].iloc[-1] - tr["s_m"].iloc[0] > feature_start_m(sc) + 100.0
    # it did slow the ego (measured: 15 -> 6.9 m/s on constant_radius; on exit_loop_ramp
    # only 11 -> 10.5 m/s: 40 m is 3.6 s at 11 m/s, the leader is back up before the ego closes in)
    assert tr["lead_gap_m"].notna().any() and tr["vx_mps"].min() < sc.ego.speed_mps - 0.3
