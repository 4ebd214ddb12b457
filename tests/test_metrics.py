"""Metrics from a trace, and the atomic result files."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from predcomp.experiments.results import metrics_json, read_metrics, write_atomic, write_run
from predcomp.sim.metrics import (
    interaction_metrics,
    min_time_to_collision_s,
    tracking_metrics,
    value_at_station,
)
from predcomp.sim.records import TRACE_COLUMNS


def synthetic_trace(n=101, dt=0.05) -> pd.DataFrame:
    t = np.arange(n) * dt
    data = {c: np.zeros(n) for c in TRACE_COLUMNS}
    data.update(time_s=t, s_m=20.0 * t, maneuver_x_m=20.0 * t - 30.0, vx_mps=np.full(n, 20.0),
                lat_err_m=0.1 * np.sin(t), steer_cmd_rad=0.01 * t, qp_fallback=np.zeros(n, bool),
                controller_ms=np.linspace(0.1, 1.1, n), lead_gap_m=np.full(n, np.nan),
                lead_speed_mps=np.full(n, np.nan), lane_change_dir=np.zeros(n, int))
    data["qp_status"] = ["solved"] * n
    data["ref_edge_id"] = data["sumo_edge_id"] = ["e"] * n
    data["speed_limited_by"] = ["cruise"] * n
    for c in ("gap_any_m", "ttc_any_s"):
        data[c] = np.full(n, np.inf)
    for c in ("decel_behind_mps2", "emergency_decel_behind_mps2"):
        data[c] = np.full(n, np.nan)
    data["off_road_overhang_m"] = np.full(n, -1.0)
    return pd.DataFrame(data)


def test_rms_max_and_rate_match_hand_computation():
    trace = synthetic_trace()
    m = tracking_metrics(trace, 0.05)
    err = trace["lat_err_m"].to_numpy()
    assert m["rms_lat_err_m"] == pytest.approx(math.sqrt(np.mean(err**2)))
    assert m["max_abs_lat_err_m"] == pytest.approx(np.abs(err).max())
    assert m["rms_steer_rate_radps"] == pytest.approx(0.01)  # steer ramps at 0.01 rad/s
    assert m["distance_m"] == pytest.approx(100.0)
    assert m["controller_p50_ms"] == pytest.approx(0.6)
    assert m["min_gap_m"] == math.inf and m["min_ttc_s"] == math.inf


def test_station_value_interpolates_and_never_extrapolates():
    x = np.array([70.0, 75.0, 85.0])
    y = np.array([0.0, 1.0, 3.0])
    assert value_at_station(x, y, 80.0) == pytest.approx(2.0)
    assert math.isnan(value_at_station(x, y, 90.0))
    trace = synthetic_trace()
    assert math.isnan(tracking_metrics(trace, 0.05)["lat_err_at_x80_m"])
    x80 = tracking_metrics(trace, 0.05, station_x_m=50.0)["lat_err_at_x80_m"]
    assert x80 == pytest.approx(0.1 * math.sin(4.0), abs=1e-3)  # X = 50 m at t = 4 s


def test_time_to_collision_only_when_closing():
    gap = np.array([30.0, 20.0, 10.0])
    assert min_time_to_collision_s(gap, np.array([20.0, 20, 20]), np.array([10.0, 10, 10])) == 1.0
    assert min_time_to_collision_s(gap, np.array([10.0, 10, 10]), np.array([20.0, 20, 20])) == math.inf
    overlap = np.array([10.0, -2.0])  # a collision step has no time to collision
    assert min_time_to_collision_s(overlap, np.array([20.0, 20]), np.array([10.0, 10])) == 1.0


def test_metrics_json_is_strict_json():
    text = metrics_json({"a": math.nan, "b": math.inf, "c": np.float64(1.5), "d": np.int64(3)})
    assert json.loads(text) == {"a": None, "b": "inf", "c": 1.5, "d": 3}


def test_write_run_is_complete_and_leaves_no_temporary_files(tmp_path):
    trace = synthetic_trace(5)
    write_run(tmp_path / "run", trace, {"status": "completed", "x": math.nan})
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["metrics.json", "trace.csv"]
    assert read_metrics(tmp_path / "run") == {"status": "completed", "x": None}
    assert len(pd.read_csv(tmp_path / "run" / "trace.csv")) == 5


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    write_atomic(target, "old\n")

    def broken_fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("os.fsync", broken_fsync)
    with pytest.raises(OSError):
        write_atomic(target, "new\n")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_interaction_metrics_from_hand_made_columns():
    trace = synthetic_trace(n=10)
    empty = interaction_metrics(trace)
    assert empty["traffic_limited_share"] == 0.0 and empty["min_gap_any_m"] == math.inf
    assert empty["max_decel_caused_mps2"] == 0.0 and empty["ego_conflicts"] == 0
    assert empty["max_off_road_overhang_m"] == -1.0
    trace.loc[[2, 3, 4], "speed_limited_by"] = "traffic"
    trace.loc[5, "gap_any_m"] = 7.4
    trace.loc[6, "ttc_any_s"] = 1.8
    trace.loc[[5, 6], "decel_behind_mps2"] = [2.0, 4.5]
    trace.loc[6, "emergency_decel_behind_mps2"] = 7.0  # SUMO's warning beats the measured 4.5
    trace.loc[[6, 8], "conflicts_started"] = [1, 2]
    trace.loc[7, "off_road_overhang_m"] = 0.16
    m = interaction_metrics(trace)
    assert m["traffic_limited_share"] == pytest.approx(0.3)
    assert m["min_gap_any_m"] == 7.4 and m["min_ttc_any_s"] == 1.8
    assert m["max_decel_caused_mps2"] == 7.0 and m["emergency_brakes_caused"] == 1
    assert m["ego_conflicts"] == 3 and m["max_off_road_overhang_m"] == 0.16
    assert math.isnan(interaction_metrics(trace.iloc[:0])["traffic_limited_share"])


def test_maneuver_window_metrics_have_names_of_their_own():
    import numpy as np
    import pandas as pd

    from predcomp.sim.metrics import maneuver_window_metrics

    x = np.arange(-20.0, 120.0, 1.0)  # the manoeuvre from X = 0 to 80 m, then 40 m after it
    e = np.where((x >= 0) & (x <= 80), 0.1, 0.01)
    steer = np.where(x > 80, 0.02 * np.sin(x), 0.0)  # oscillation after the manoeuvre
    trace = pd.DataFrame({"maneuver_x_m": x, "lat_err_m": e, "steer_cmd_rad": steer})
    m = maneuver_window_metrics(trace, 0.05, 80.0)
    assert m["maneuver_rms_lat_err_m"] == pytest.approx(0.1) and m["maneuver_max_abs_lat_err_m"] == pytest.approx(0.1)
    assert 0.035 < m["post_maneuver_steer_p2p_rad"] <= 0.04 and m["post_maneuver_rms_steer_rate_radps"] > 0.1
    none = maneuver_window_metrics(trace, 0.05, None)
    assert all(np.isnan(v) for v in none.values())
    never = maneuver_window_metrics(trace.assign(maneuver_x_m=np.nan), 0.05, 80.0)
    assert np.isnan(never["maneuver_rms_lat_err_m"])
