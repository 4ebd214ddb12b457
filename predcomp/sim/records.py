"""What a run records, shared by the driver, the SUMO session, the loop and the plugin.

The trace (one row per step): its columns, which of them are wall-clock timing or describe
the traffic rather than the ego, and the hash of the ego's columns (`ego_trace_sha256`);
and how a run ended (`Outcome`, one of `OUTCOMES`). Separate so that the driver
(`predcomp.sim.driver`) and the session (`predcomp.sim.session`) can end a run without
importing the loop (`predcomp.sim.cosim`) that imports them.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import pandas as pd

TRACE_COLUMNS = (
    "time_s", "s_m", "maneuver_x_m", "x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps",
    "yaw_rate_radps", "speed_target_mps", "steer_cmd_rad", "steer_mpc_rad", "steer_comp_rad",
    "steer_actual_rad", "ref_x_m", "ref_y_m", "ref_heading_rad", "ref_curvature_1pm",
    "lat_err_m", "heading_err_rad", "pred_err_lat_m", "pred_err_hat_m", "pred_err_x_m",
    "pred_err_y_m", "pred_err_yaw_rad", "pred_err_vy_mps", "pred_err_yaw_rate_radps",
    "slip_ratio_fl", "slip_ratio_fr", "lat_accel_mps2", "qp_status", "qp_fallback",
    "mpc_degraded", "controller_ms", "sumo_pos_err_m", "lead_gap_m", "lead_speed_mps",
    # the reference path's edge and lane (what the ego is meant to drive on) ...
    "ref_edge_id", "ref_lane_index",
    # ... and SUMO's edge and lane of the ego after its moveToXY ("" / -1 off road)
    "sumo_edge_id", "sumo_lane_index",
    "lane_change_dir", "comp_gate", "speed_limited_by", "off_road_overhang_m",
    # the ego's footprint against every nearby vehicle (predcomp.sim.interaction)
    "gap_any_m", "ttc_any_s", "decel_behind_mps2", "emergency_decel_behind_mps2", "conflicts_started",
)
# Columns holding wall-clock measurements: the only ones that differ between two
# runs of the same scenario and seed.
TIMING_COLUMNS = ("controller_ms",)
# Columns that describe the traffic around the ego, not the ego: left out of the ego's
# trace hash (metrics key ego_trace_sha256), so a run whose ego drove exactly as in
# free flow hashes like its free-flow run.
TRAFFIC_VIEW_COLUMNS = ("lead_gap_m", "lead_speed_mps", "gap_any_m", "ttc_any_s", "decel_behind_mps2",
                        "emergency_decel_behind_mps2", "conflicts_started")


@dataclass(frozen=True)
class Outcome:
    """How a run ended: ``status`` is one word, ``reason`` a sentence."""

    status: str
    reason: str


COMPLETED = "completed"
#: Every way a run can end (the batch and the report count these).
OUTCOMES = (COMPLETED, "route_end", "collision", "off_road", "lost_path", "stalled", "plant_diverged",
            "qp_failed", "sumo_error", "no_ego", "gui_closed")


def ego_trace_sha256(trace: pd.DataFrame) -> str:
    """sha256 of the trace's ego columns (all but `TIMING_COLUMNS` and
    `TRAFFIC_VIEW_COLUMNS`) as trace.csv writes them: equal for two runs whose ego
    drove, steered and was placed identically."""
    cols = [c for c in trace.columns if c not in TIMING_COLUMNS and c not in TRAFFIC_VIEW_COLUMNS]
    text = trace[cols].to_csv(index=False, float_format="%.9g")
    return hashlib.sha256(text.encode()).hexdigest()
