"""Single runs for the paper chain: stacked training traces and manoeuvre metrics.

`collect` runs scenarios and stacks their traces with every feature set's columns (the
estimators' training data); `maneuver_metrics` reduces one run to the reproduction's
figures (RMS / max lateral error over the manoeuvre, error at the report station, peak
steering and lateral acceleration, stability). `reproduce`, `regime`, `robust` and
`residual` all run through here.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math

import numpy as np
import pandas as pd

from predcomp.errors import UsageError
from predcomp.learning.features import PREVIOUS_COLUMNS, RUN_COLUMNS, trace_features
from predcomp.road.reference import DoubleLaneChange
from predcomp.scenario import Scenario
from predcomp.sim.cosim import run_scenario
from predcomp.sim.metrics import value_at_station
from predcomp.vehicle.vehicles import GRAVITY_MPS2

logger = logging.getLogger(__name__)

# Lateral error over the last second beyond which a run counts as unstable, m.
UNSTABLE_TAIL_M = 0.5


def with_mpc(sc: Scenario, overrides: dict) -> Scenario:
    """``sc`` with its MPC settings replaced (the control horizon kept within the horizon)."""
    if not overrides:
        return sc
    cfg = dataclasses.replace(sc.mpc, **overrides)
    if cfg.control_horizon_steps > cfg.horizon_steps:
        cfg = dataclasses.replace(cfg, control_horizon_steps=cfg.horizon_steps)
    return dataclasses.replace(sc, mpc=cfg)


def setting_grid(grid: dict[str, tuple], fixed: dict | None = None, defaults: dict | None = None) -> list[dict]:
    """Every MPC setting of ``grid`` over ``fixed`` (keys it still lacks from ``defaults``), as
    `with_mpc` runs it: a control horizon beyond the horizon is the horizon, so the settings
    that run alike appear once, in the grid's order."""
    combos: list[dict] = []
    for values in itertools.product(*grid.values()):
        combo = {**(fixed or {}), **dict(zip(grid, values))}
        for k, v in (defaults or {}).items():
            combo.setdefault(k, v)
        if "control_horizon_steps" in combo and "horizon_steps" in combo:
            combo["control_horizon_steps"] = min(combo["control_horizon_steps"], combo["horizon_steps"])
        if combo not in combos:
            combos.append(combo)
    return combos


def collect(scenarios: list[Scenario], controller: str = "mpc", seed: int | None = None,
            estimators: dict | None = None) -> tuple[pd.DataFrame, list[dict]]:
    """Run each scenario once and stack the traces, one row per control step.

    Returns
    -------
    table, metrics
        The table has `RUN_COLUMNS` (run = scenario name), the trace columns and the
        feature columns of every feature set; metrics are the runs' metrics.
    """
    frames, metrics = [], []
    for sc in scenarios:
        result = run_scenario(sc, controller, seed=seed, estimators=estimators)
        if result.outcome.status != "completed":
            logger.warning("%s (%s): %s", sc.name, controller, result.outcome.reason)
        t = result.trace.copy()
        for i, (name, value) in enumerate(zip(RUN_COLUMNS, (sc.name, sc.name, result.metrics["seed"]))):
            t.insert(i, name, value)
        frames.append(t)
        metrics.append(result.metrics)
    if not frames:
        raise UsageError("collect: no scenarios given")
    table = pd.concat(frames, ignore_index=True)
    extra = [n for n in PREVIOUS_COLUMNS if n not in table.columns]
    feats = trace_features(table, extra)
    for j, name in enumerate(extra):
        table[name] = feats[:, j]
    return table, metrics


def maneuver_metrics(trace: pd.DataFrame, scenario: Scenario, status: str) -> dict:
    """RMS / max lateral error over the manoeuvre, error at the report station, peak steer.

    The manoeuvre is X in [0, end of the DLC or lane change]; lane keeping has no
    manoeuvre, its statistics are over the whole run. ``stable`` is False when the
    run did not complete or the lateral error in its last second exceeds
    `UNSTABLE_TAIL_M`.
    """
    ref = scenario.reference
    x = trace["maneuver_x_m"].to_numpy(dtype=float)
    e = trace["lat_err_m"].to_numpy(dtype=float)
    if ref.maneuver == "lane_centre":
        inside = np.isfinite(e)
    else:
        end = DoubleLaneChange(0.0, ref.amplitude_scale).end_s_m if ref.maneuver == "double_lane_change" \
            else ref.length_m
        inside = np.isfinite(x) & (x >= 0.0) & (x <= end) & np.isfinite(e)
    ei = e[inside]
    steer = trace["steer_cmd_rad"].to_numpy(dtype=float)[inside]
    tail_n = max(1, round(1.0 / scenario.control_period_s))
    tail = float(np.nanmax(np.abs(e[-tail_n:]))) if e.size else math.nan
    x80 = value_at_station(x, e, ref.station_x_m) if ref.station_x_m is not None else math.nan
    return {
        "rms_lat_err_m": float(np.sqrt(np.mean(ei ** 2))) if ei.size else math.nan,
        "max_abs_lat_err_m": float(np.max(np.abs(ei))) if ei.size else math.nan,
        "lat_err_x80_m": x80,
        "peak_steer_rad": float(np.max(np.abs(steer))) if steer.size else math.nan,
        "peak_lat_accel_g": peak_lat_accel_g(trace["lat_accel_mps2"].to_numpy(dtype=float)[inside]),
        "tail_max_abs_lat_err_m": tail,
        "stable": bool(status == "completed" and tail <= UNSTABLE_TAIL_M),
        "status": status,
        "gated_steps": int((trace["comp_gate"].to_numpy(dtype=float) < 1.0).sum()),
    }


def run_metrics(scenario: Scenario, controller: str, estimators: dict) -> dict:
    """`maneuver_metrics` of one run of ``controller`` on ``scenario`` (nothing written)."""
    r = run_scenario(scenario, controller, estimators=estimators)
    return maneuver_metrics(r.trace, scenario, r.outcome.status)


def peak_lat_accel_g(lat_accel_mps2) -> float:
    """Largest |a_y| in units of g (NaN-safe)."""
    s = pd.Series(lat_accel_mps2, dtype=float).abs()
    return float(s.max() / GRAVITY_MPS2) if s.notna().any() else math.nan
