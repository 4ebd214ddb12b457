"""Tracking and safety metrics of one run, computed from its trace alone.

A pure function of the per-step trace table (the columns `predcomp run` writes to
trace.csv), so metrics can be recomputed from files and never depend on live
objects. Quantities are over the whole run unless named otherwise: the manoeuvre
window's carry ``maneuver_`` in their names, those after it ``post_maneuver_``.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd


def _rms(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(values**2))) if values.size else math.nan


def _max_abs(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.max(np.abs(values))) if values.size else math.nan


def value_at_station(station_m: np.ndarray, values: np.ndarray, at_m: float) -> float:
    """Linear interpolation of ``values`` at ``at_m`` along a monotone station.

    NaN when the run never reached the station (no extrapolation).
    """
    ok = np.isfinite(station_m) & np.isfinite(values)
    station_m, values = station_m[ok], values[ok]
    if station_m.size < 2 or not station_m[0] <= at_m <= station_m[-1]:
        return math.nan
    return float(np.interp(at_m, station_m, values))


def min_time_to_collision_s(gap_m: np.ndarray, ego_speed_mps: np.ndarray,
                            lead_speed_mps: np.ndarray) -> float:
    """Smallest gap / closing speed over the steps where the ego closes in on a positive
    gap (else inf); overlapping steps are collisions, counted elsewhere, not a TTC."""
    closing = ego_speed_mps - lead_speed_mps
    ok = np.isfinite(gap_m) & np.isfinite(closing) & (closing > 1e-3) & (gap_m > 0)
    if not ok.any():
        return math.inf
    return float(np.min(gap_m[ok] / closing[ok]))


def tracking_metrics(trace: pd.DataFrame, dt_s: float, station_x_m: float | None = None) -> dict:
    """Metrics of one run from its trace.

    Parameters
    ----------
    trace
        One row per control step with at least the columns lat_err_m,
        heading_err_rad, steer_cmd_rad, vx_mps, s_m, qp_fallback, mpc_degraded, controller_ms,
        sumo_pos_err_m, lead_gap_m, lead_speed_mps, maneuver_x_m, lane_change_dir.
    dt_s
        Control period, s (for the steering rate).
    station_x_m
        Distance after the manoeuvre start at which the lateral error is reported
        (the paper's X = 80 m), or None.

    Returns
    -------
    dict
        Flat mapping of metric name (units in the name) to a float or int.
    """
    if dt_s <= 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    col = {name: trace[name].to_numpy(dtype=float) for name in (
        "lat_err_m", "heading_err_rad", "steer_cmd_rad", "vx_mps", "s_m", "controller_ms",
        "sumo_pos_err_m", "lead_gap_m", "lead_speed_mps", "maneuver_x_m")}
    steer_rate = np.diff(col["steer_cmd_rad"]) / dt_s
    timing = col["controller_ms"][np.isfinite(col["controller_ms"])]
    s = col["s_m"][np.isfinite(col["s_m"])]
    gaps = col["lead_gap_m"][np.isfinite(col["lead_gap_m"])]
    return {
        "sim_time_s": float(len(trace) * dt_s),
        "distance_m": float(s[-1] - s[0]) if s.size else 0.0,
        "rms_lat_err_m": _rms(col["lat_err_m"]),
        "max_abs_lat_err_m": _max_abs(col["lat_err_m"]),
        "rms_heading_err_rad": _rms(col["heading_err_rad"]),
        "max_abs_steer_rad": _max_abs(col["steer_cmd_rad"]),
        "rms_steer_rate_radps": _rms(steer_rate),
        "lat_err_at_x80_m": (value_at_station(col["maneuver_x_m"], col["lat_err_m"], station_x_m)
                             if station_x_m is not None else math.nan),
        "qp_fail_count": int(trace["qp_fallback"].astype(bool).sum()),
        # steps the MPC degraded to stay within its bound (envelope dropped or fallback)
        "mpc_degraded_steps": int(trace["mpc_degraded"].astype(bool).sum()),
        "controller_p50_ms": float(np.percentile(timing, 50)) if timing.size else math.nan,
        "controller_p99_ms": float(np.percentile(timing, 99)) if timing.size else math.nan,
        "min_gap_m": float(gaps.min()) if gaps.size else math.inf,
        "min_ttc_s": min_time_to_collision_s(col["lead_gap_m"], col["vx_mps"],
                                             col["lead_speed_mps"]),
        "max_sumo_pos_err_m": _max_abs(col["sumo_pos_err_m"]),
        "lane_changes": int((trace["lane_change_dir"] != 0).sum()),
    }


def maneuver_window_metrics(trace: pd.DataFrame, dt_s: float, end_m: float | None) -> dict:
    """Metrics over the scripted manoeuvre's window and after it, from the trace.

    Parameters
    ----------
    trace
        One row per control step with lat_err_m, steer_cmd_rad and maneuver_x_m (the
        distance after the manoeuvre's start).
    dt_s
        Control period, s.
    end_m
        The manoeuvre's length (X at its end), m; None: the run has no manoeuvre.

    Returns
    -------
    dict
        ``maneuver_rms_lat_err_m`` and ``maneuver_max_abs_lat_err_m``: over X in [0, end]
        (the window the paper and `predcomp reproduce` report), and the steering after it,
        X > end: ``post_maneuver_steer_p2p_rad`` (peak to peak of the command) and
        ``post_maneuver_rms_steer_rate_radps`` (a settled car steers little: large values
        are an oscillation). NaN without a manoeuvre, or where the run never got there.
    """
    nan = math.nan
    out = {"maneuver_rms_lat_err_m": nan, "maneuver_max_abs_lat_err_m": nan,
           "post_maneuver_steer_p2p_rad": nan, "post_maneuver_rms_steer_rate_radps": nan}
    if end_m is None or trace.empty:
        return out
    x = trace["maneuver_x_m"].to_numpy(dtype=float)
    e = trace["lat_err_m"].to_numpy(dtype=float)
    steer = trace["steer_cmd_rad"].to_numpy(dtype=float)
    inside = np.isfinite(x) & (x >= 0.0) & (x <= end_m)
    if inside.any():
        out["maneuver_rms_lat_err_m"] = _rms(e[inside])
        out["maneuver_max_abs_lat_err_m"] = _max_abs(e[inside])
    after = np.isfinite(x) & (x > end_m) & np.isfinite(steer)
    if after.sum() >= 2:
        idx = np.flatnonzero(after)
        out["post_maneuver_steer_p2p_rad"] = float(np.ptp(steer[idx]))
        rate = np.diff(steer[idx]) / dt_s
        out["post_maneuver_rms_steer_rate_radps"] = _rms(rate[np.diff(idx) == 1])
    return out


def _finite_min(values: np.ndarray, empty: float) -> float:
    values = values[np.isfinite(values)]
    return float(values.min()) if values.size else empty


def interaction_metrics(trace: pd.DataFrame) -> dict:
    """How the ego and the traffic around it interacted, from the trace.

    Parameters
    ----------
    trace
        One row per control step with the columns speed_limited_by, gap_any_m,
        ttc_any_s, decel_behind_mps2, emergency_decel_behind_mps2, conflicts_started
        and off_road_overhang_m (`predcomp.sim.records.TRACE_COLUMNS`).

    Returns
    -------
    dict
        ``traffic_limited_share`` (share of steps whose speed target traffic set; NaN
        for an empty trace), ``min_gap_any_m`` / ``min_ttc_any_s`` (ego footprint vs
        every nearby vehicle; inf when none was near or closing),
        ``max_decel_caused_mps2`` (strongest braking of a vehicle directly behind the
        ego: SUMO's acceleration of the step or its emergency-braking warning; 0 when
        none braked), ``emergency_brakes_caused`` (steps with such a warning),
        ``ego_conflicts`` (lane entries that broke the safe-braking rule,
        `predcomp.sim.interaction`) and ``max_off_road_overhang_m`` (how far the footprint
        reached beyond the drivable lanes, m; <= 0 inside; NaN when unknown).
    """
    n = len(trace)
    limited = trace["speed_limited_by"].astype(str).to_numpy()
    decel = trace["decel_behind_mps2"].to_numpy(dtype=float)
    emergency = trace["emergency_decel_behind_mps2"].to_numpy(dtype=float)
    braking = np.concatenate([decel[np.isfinite(decel)], emergency[np.isfinite(emergency)]])
    overhang = trace["off_road_overhang_m"].to_numpy(dtype=float)
    overhang = overhang[np.isfinite(overhang)]
    return {
        "traffic_limited_share": float(np.mean(limited == "traffic")) if n else math.nan,
        "min_gap_any_m": _finite_min(trace["gap_any_m"].to_numpy(dtype=float), math.inf),
        "min_ttc_any_s": _finite_min(trace["ttc_any_s"].to_numpy(dtype=float), math.inf),
        "max_decel_caused_mps2": float(max(braking.max(), 0.0)) if braking.size else (0.0 if n else math.nan),
        "emergency_brakes_caused": int(np.isfinite(emergency).sum()),
        "ego_conflicts": int(trace["conflicts_started"].to_numpy(dtype=float)[np.isfinite(
            trace["conflicts_started"].to_numpy(dtype=float))].sum()),
        "max_off_road_overhang_m": float(overhang.max()) if overhang.size else math.nan,
    }
