"""benchmarks/foreign_routes.py's summary (issue 16's no-harm target), on hand-made rows."""

import importlib.util
import math
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location(
    "foreign_routes", Path(__file__).resolve().parents[1] / "benchmarks" / "foreign_routes.py")
bench = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(bench)


def row(route: str, mpc_m: float, elm_m: float, gated: float = 0.0, status: str = "completed") -> dict:
    return {"route": route, "speed_mps": 10.0, "start_pos_m": 20.0, "status_mpc": "completed",
            "status_elm": status, "rms_mpc_m": mpc_m, "rms_elm_m": elm_m,
            "change_pct": 100.0 * (elm_m - mpc_m) / mpc_m, "gated_share": gated}


def test_medians_per_route_then_over_routes():
    rows = [row("a", 0.010, 0.011), row("a", 0.010, 0.013),        # +10 %, +30 %: median +20 %
            row("b", 0.030, 0.0294, gated=0.5),                    # -2 %
            row("c", 0.001, 0.002), row("c", 0.001, 0.001),        # +100 %, 0 %: median +50 %
            row("d", 0.020, 0.040, status="off_road"),             # not in the medians
            {"route": "e", "speed_mps": 10.0, "start_pos_m": 20.0, "skipped": "route too short"}]
    s = bench.summarise(rows)
    assert s["per_route_median_change_pct"]["a"] == pytest.approx(20.0)
    assert s["per_route_median_change_pct"]["c"] == pytest.approx(50.0)
    assert math.isnan(s["per_route_median_change_pct"]["e"])
    # over routes a, b, c (d did not complete, e was skipped): median of 20, -2, 50
    assert s["median_change_pct_over_routes"] == pytest.approx(20.0)
    assert s["per_route_median_change_mm"]["a"] == pytest.approx(2.0)
    # the report's 2 cm rule keeps only route b's run
    assert s["runs_mpc_rms_ge_0.02m"] == 1
    assert s["median_change_pct_over_routes_mpc_rms_ge_0.02m"] == pytest.approx(-2.0)
    # three runs harmed by more than 2 %, all of them with no step outside the envelope
    assert s["harmed_runs_over_2pct"] == 3 and s["harmed_runs_entirely_in_envelope"] == 3
    assert s["not_completed"] == [("d", 10.0, 20.0, "completed", "off_road")]
