"""The co-simulation loop in real SUMO (libsumo from the wheels)."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.experiments.results import METRICS_FILE, TRACE_FILE, write_run
from predcomp.scenario import load_scenario
from predcomp.sim.cosim import run_scenario
from predcomp.sim.records import TIMING_COLUMNS, TRACE_COLUMNS

pytestmark = pytest.mark.sumo
REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "scenarios"


def scenario_file(tmp_path: Path, base: str, replace: dict[str, str] | None = None,
                  append: str = "") -> Path:
    """A copy of a shipped scenario with some lines replaced (net made absolute)."""
    text = (SCENARIOS / f"{base}.toml").read_text()
    text = text.replace('net = "sumo_nets/', f'net = "{REPO}/sumo_nets/')
    for old, new in (replace or {}).items():
        if old not in text:
            raise ValueError(f"{old!r} not in {base}.toml")
        text = text.replace(old, new)
    path = tmp_path / f"{base}.toml"
    path.write_text(text + append)
    return path


def test_curve_tracked_with_bounded_error_and_sumo_agrees(tmp_path):
    sc = load_scenario(scenario_file(tmp_path, "exit_loop_ramp",
                                     {"duration_s = 40.0": "duration_s = 30.0"}))
    result = run_scenario(sc, "mpc")
    m, trace = result.metrics, result.trace
    assert m["status"] == "completed", m["reason"]
    assert len(trace) == sc.steps
    assert m["max_abs_lat_err_m"] < 0.2
    # the ego really went round the R = 60 m loop (heading turned by more than 90 degrees)
    assert np.ptp(np.unwrap(trace["yaw_rad"])) > math.pi / 2
    # sublane model on: SUMO's position of the ego matches the plant's to < 1 cm
    assert sc.sumo.lateral_resolution_m is not None
    assert m["max_sumo_pos_err_m"] < 0.01


def test_scripted_lane_change_ends_in_target_lane(tmp_path):
    sc = load_scenario(scenario_file(tmp_path, "motorway_lane_change"))
    result = run_scenario(sc, "mpc")
    assert result.metrics["status"] == "completed"
    last = result.trace.iloc[-1]
    # the ego started in lane 0 and the reference moved one lane width left
    assert abs(last["lat_err_m"]) < 0.05
    lane_width = 3.75
    assert last["y_m"] - result.trace.iloc[0]["y_m"] == pytest.approx(lane_width, abs=0.1)


def test_same_seed_gives_identical_trace(tmp_path):
    """Two runs here, on the same machine: bit-identical (another CPU's kernels may differ)."""
    sc = load_scenario(scenario_file(tmp_path, "motorway_lane_change",
                                     {"duration_s = 15.0": "duration_s = 8.0"}))
    a = run_scenario(sc, "mpc", seed=7).trace.drop(columns=list(TIMING_COLUMNS))
    b = run_scenario(sc, "mpc", seed=7).trace.drop(columns=list(TIMING_COLUMNS))
    pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_mismatched_mpc_tracks_worse_than_ideal(tmp_path):
    # at the same weights: the built-in ones (no settings file)
    sc = replace(load_scenario(scenario_file(tmp_path, "paper_dlc_half_75kmh")), settings=None)
    ideal = run_scenario(sc, "mpc-ideal").metrics
    mismatched = run_scenario(sc, "mpc").metrics
    assert ideal["status"] == mismatched["status"] == "completed"
    assert mismatched["rms_lat_err_m"] > 1.5 * ideal["rms_lat_err_m"]
    # the true one-step predictive error is logged, in the world frame and laterally
    assert np.isfinite(run_scenario(sc, "mpc").trace["pred_err_lat_m"]).all()


def test_leaving_the_road_ends_run_with_outcome_and_files(tmp_path):
    # a lane change to the right out of the rightmost lane (the validator refuses this
    # in a file, so the scenario is changed in memory) takes the ego off the road
    sc = load_scenario(scenario_file(tmp_path, "motorway_lane_change"))
    sc = replace(sc, reference=replace(sc.reference, direction="right"))
    result = run_scenario(sc, "mpc")
    out = tmp_path / "run"
    write_run(out, result.trace, result.metrics)
    assert result.metrics["status"] in ("off_road", "lost_path")
    metrics = json.loads((out / METRICS_FILE).read_text())
    assert metrics["status"] == result.metrics["status"] and metrics["reason"]
    trace = pd.read_csv(out / TRACE_FILE)
    assert list(trace.columns) == list(TRACE_COLUMNS)
    assert len(trace) == len(result.trace) < sc.steps


def test_cli_run_writes_files_and_summary(tmp_path, capsys):
    path = scenario_file(tmp_path, "motorway_curve", {"duration_s = 30.0": "duration_s = 2.0"})
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "motorway_curve" in text and "completed" in text
    metrics = json.loads((out / METRICS_FILE).read_text())
    for key in ("status", "reason", "scenario", "controller", "seed", "sim_time_s", "distance_m",
                "rms_lat_err_m", "max_abs_lat_err_m", "rms_heading_err_rad", "max_abs_steer_rad",
                "rms_steer_rate_radps", "lat_err_at_x80_m", "qp_fail_count", "controller_p50_ms",
                "controller_p99_ms", "wall_s", "realtime_factor", "min_gap_m", "min_ttc_s",
                "ego_collisions", "teleports", "max_sumo_pos_err_m"):
        assert key in metrics, key
    assert metrics["sim_time_s"] == pytest.approx(2.0)


def test_stanley_leaving_the_paper_dlc_road_ends_off_road(tmp_path):
    # issue 14: Stanley's CG reached y = -5.95 m, past the road edge at -5.625 m, and
    # the run said completed; its footprint's corner crosses the edge first
    sc = load_scenario(scenario_file(tmp_path, "paper_dlc_75kmh"))
    result = run_scenario(sc, "stanley")
    assert result.outcome.status == "off_road", result.outcome.reason
    assert "drivable lanes" in result.outcome.reason
    tr = result.trace
    assert 0.0 < tr["off_road_overhang_m"].iloc[-1] < 0.5  # one step past the edge
    assert (tr["off_road_overhang_m"].iloc[:-1] <= 0.0).all()
    assert tr["y_m"].iloc[-1] > -5.625  # the CG itself is still on the road
    # SUMO's lane of the ego beside the reference path's
    assert set(tr["sumo_lane_index"]) <= {0, 1, 2} and set(tr["ref_lane_index"]) == {1}


class _Obs:
    def __init__(self, leader):
        self.leader, self.time_s = leader, 0.0


def _session(stall_time_s=10.0):
    from types import SimpleNamespace

    from predcomp.sim.session import EgoSession

    # time_s: the trace clock the session quotes in reasons (the driver's)
    return EgoSession(None, SimpleNamespace(dt_s=0.1, time_s=0.0), stall_time_s=stall_time_s)


def test_standing_without_a_leader_stalls_after_the_stated_time():
    from predcomp.sim.sumo_bridge import NO_NEIGHBOUR

    s = _session(stall_time_s=2.0)
    ended = [s._stall(_Obs(NO_NEIGHBOUR), 0.2) for _ in range(25)]
    first = next(i for i, e in enumerate(ended) if e is not None)
    assert first == 20  # 21 steps of 0.1 s: the first time above 2 s
    assert ended[first].status == "stalled" and "2.1 s" in ended[first].reason


def test_waiting_behind_a_standing_leader_is_not_stalled():
    from predcomp.sim.sumo_bridge import Neighbour

    s = _session(stall_time_s=1.0)
    queue = Neighbour("lead", 3.0, 0.0)
    assert all(s._stall(_Obs(queue), 0.0) is None for _ in range(100))
    moving = Neighbour("lead", 3.0, 5.0)  # the leader drives off and the ego stays: stalled
    assert any(s._stall(_Obs(moving), 0.0) is not None for _ in range(20))
    with pytest.raises(ValueError, match="stall_time_s"):
        _session(stall_time_s=0.0)


def test_speed_limited_by_names_the_binding_limit():
    from types import SimpleNamespace

    from predcomp.sim.driver import EgoDriver

    course = SimpleNamespace(speed_limit_at=lambda s: 15.0, base_s=lambda s: s)
    me = SimpleNamespace(course=course, cruise_speed_mps=20.0, s_m=0.0)
    f = EgoDriver.speed_target_and_limit
    assert f(me, math.inf) == (15.0, "curvature")
    assert f(me, 12.0) == (12.0, "traffic")
    assert f(me, 30.0, -1.0) == (15.0, "traffic")  # the car-following model asks to brake
    me.cruise_speed_mps = 10.0
    assert f(me, 30.0, 0.5) == (10.0, "cruise")
