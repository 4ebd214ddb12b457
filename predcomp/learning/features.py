"""Estimator inputs and targets: the named feature sets, built one way for training and online.

This module owns what the predictive-error estimator sees and what it predicts.
A *feature set* is a tuple of column names (`FEATURE_SETS`); `step_inputs` turns
what is known at control step k — the trace row's state and reference columns at
k and the plant measurements of the step before (the trace's plant outputs are
end-of-step values, i.e. they describe step k+1, so using them at k would leak
the future) — into a mapping of those names; `feature_matrix` picks a set's
columns from it. The same two functions build training matrices from trace
DataFrames (`trace_features`, whole columns at once) and the per-step vector in
the co-simulation loop (scalars), so training and online features cannot
diverge. `TARGETS` are the components of the one-step predictive error
``e = actual - predicted`` that the estimator learns (path-frame lateral position,
heading, lateral velocity, yaw rate: what `predcomp.control.mpc.PredictionDisturbance`
can take).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np
import pandas as pd

from predcomp.errors import UsageError

logger = logging.getLogger(__name__)

#: Trace columns known at step k (state at k, reference projection at k).
CURRENT_COLUMNS: tuple[str, ...] = (
    "x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "steer_actual_rad",
    "ref_curvature_1pm", "lat_err_m", "heading_err_rad",
)
#: Feature name -> trace column of the *previous* row (plant outputs at the end of
#: step k-1 = at the start of step k; the command sent at k-1).
PREVIOUS_COLUMNS: dict[str, str] = {
    "prev_slip_ratio_fl": "slip_ratio_fl",
    "prev_slip_ratio_fr": "slip_ratio_fr",
    "prev_lat_accel_mps2": "lat_accel_mps2",
    "prev_steer_cmd_rad": "steer_cmd_rad",
}

FEATURE_SETS: dict[str, tuple[str, ...]] = {
    # paper §II-B: X, Y, heading, yaw rate, vx, vy, slip ratio of the two front wheels
    "paper": ("x_m", "y_m", "yaw_rad", "yaw_rate_radps", "vx_mps", "vy_mps",
              "prev_slip_ratio_fl", "prev_slip_ratio_fr"),
    # road-frame quantities only: no global position or heading, so they transfer across roads
    "invariant": ("vx_mps", "vy_mps", "yaw_rate_radps", "steer_actual_rad", "prev_steer_cmd_rad",
                  "ref_curvature_1pm", "lat_err_m", "heading_err_rad", "prev_lat_accel_mps2",
                  "prev_slip_ratio_fl", "prev_slip_ratio_fr"),
}

#: The estimator's outputs, trace column names (primary first: the compensated one).
TARGETS: tuple[str, ...] = (
    "pred_err_lat_m", "pred_err_yaw_rad", "pred_err_vy_mps", "pred_err_yaw_rate_radps",
)
#: Columns a collected data file carries besides the trace's (which run a row came from).
RUN_COLUMNS: tuple[str, ...] = ("run", "scenario", "seed")


def feature_names(feature_set: str) -> tuple[str, ...]:
    """The column names of a feature set.

    Raises
    ------
    UsageError
        For an unknown set.
    """
    if feature_set not in FEATURE_SETS:
        raise UsageError(f"unknown feature set '{feature_set}'; choose one of "
                         f"{', '.join(FEATURE_SETS)}")
    return FEATURE_SETS[feature_set]


def step_inputs(current: Mapping, previous: Mapping | None) -> dict:
    """Everything a feature can use at step k, by feature name.

    Works on scalars (one step, in the loop) and on equal-length arrays / Series
    (whole traces) alike.

    Parameters
    ----------
    current
        Values of `CURRENT_COLUMNS` at step k (a trace row, or the columns).
    previous
        The trace row (or shifted columns) of step k-1, holding the columns named
        in `PREVIOUS_COLUMNS`; None at the first step of a run. Missing / NaN
        previous values (run start) take the at-rest defaults: zero slip and
        lateral acceleration, previous command = the current actual steering angle.

    Returns
    -------
    dict
        Feature name -> value (or array).
    """
    out = {name: current[name] for name in CURRENT_COLUMNS}
    steer = current["steer_actual_rad"]
    for name, column in PREVIOUS_COLUMNS.items():
        default = steer if name == "prev_steer_cmd_rad" else 0.0
        value = None if previous is None else previous[column]
        if value is None:
            out[name] = default
        elif np.ndim(value) == 0:
            out[name] = default if not np.isfinite(value) else value
        else:
            v = np.asarray(value, dtype=float)
            out[name] = np.where(np.isfinite(v), v, np.asarray(default, dtype=float))
    return out


def feature_matrix(inputs: Mapping, names: tuple[str, ...] | list[str]) -> np.ndarray:
    """Stack the named inputs: shape (len(names),) for one step, (n, len(names)) for columns.

    Raises
    ------
    UsageError
        If a name is not an input (`step_inputs`).
    """
    missing = [n for n in names if n not in inputs]
    if missing:
        raise UsageError(f"unknown feature(s) {', '.join(missing)}; known: {', '.join(inputs)}")
    return np.stack([np.asarray(inputs[n], dtype=float) for n in names], axis=-1)


def trace_features(trace: pd.DataFrame, names: tuple[str, ...] | list[str]) -> np.ndarray:
    """The feature matrix of a trace (or a collected data file with several runs).

    The previous-step columns are shifted within each run (``run`` column; the
    whole table is one run without it), so the first row of every run gets the
    same run-start defaults as the first online step.

    Returns
    -------
    numpy.ndarray
        Shape (len(trace), len(names)).
    """
    needed = set(CURRENT_COLUMNS) | set(PREVIOUS_COLUMNS.values())
    missing = sorted(needed - set(trace.columns))
    if missing:
        raise UsageError(f"trace/data table lacks column(s) {', '.join(missing)}")
    prev_cols = list(PREVIOUS_COLUMNS.values())
    if "run" in trace.columns:
        previous = trace.groupby("run", sort=False)[prev_cols].shift(1)
    else:
        previous = trace[prev_cols].shift(1)
    current = {c: trace[c].to_numpy(dtype=float) for c in CURRENT_COLUMNS}
    prev = {c: previous[c].to_numpy(dtype=float) for c in prev_cols}
    return feature_matrix(step_inputs(current, prev), names)


def trace_targets(trace: pd.DataFrame, names: tuple[str, ...] = TARGETS) -> np.ndarray:
    """The target matrix (true one-step predictive error), shape (len(trace), len(names))."""
    missing = [n for n in names if n not in trace.columns]
    if missing:
        raise UsageError(f"trace/data table lacks target column(s) {', '.join(missing)}")
    return trace[list(names)].to_numpy(dtype=float)
