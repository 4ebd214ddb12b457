"""The feedforward compensator's loop gain on steering, measured along a run.

The paper's compensation ``u = u_m + Kp e_hat`` is feedback on steering wherever
the one-step error depends on the road-wheel angle delta (the MPC's model has a
stiffer front tyre than the plant): the loop gain is ``Kp de/ddelta`` times the
fade weight. This module owns measuring it at every step of a run, by central
differences, for

- the true error (what a perfect estimator would feed back): the plant's true
  next state and the MPC model's one-step prediction, both from the current state
  with delta moved by +-h, for the MPC's output of the step;
- the stack's own estimator: its prediction with the steering features
  (``steer_actual_rad``) moved by +-h. An estimator without them (the paper's
  features) has no direct gain; its feedback runs through the next state.

It drives the ego without SUMO (`predcomp.sim.driver.make_driver`, free flow) and
changes nothing in the run: the probes are pure evaluations.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd

from predcomp.scenario import Scenario
from predcomp.vehicle.plant import ISTEER

STEP_RAD = 1e-4
LAT_ACCEL_BANDS_G = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 2.0))


def loop_gain_along(scenario: Scenario, controller: str = "mpc+elm", estimators: dict | None = None,
                    h_rad: float = STEP_RAD) -> pd.DataFrame:
    """One row per step of a feedforward stack's run: the loop gains and the lateral acceleration.

    Columns: ``time_s``, ``kp_rad_per_m``, ``weight`` (the fade), ``de_ddelta_true_m_per_rad``,
    ``loop_gain_true``, ``loop_gain_estimator``, ``lat_accel_g``.
    """
    from predcomp.control.compensator import model_gain
    from predcomp.control.controllers import CompensatedStack, error_components, model_one_step
    from predcomp.learning.features import feature_matrix
    from predcomp.sim.driver import make_driver

    driver = make_driver(scenario, controller, estimators=estimators)
    stack = driver.controller
    if not isinstance(stack, CompensatedStack) or stack.mode != "feedforward":
        raise ValueError(f"{controller} is not a feedforward compensated stack")
    rows: list[dict] = []
    step = stack.step

    def true_error(state, ref, u: float, d_delta: float) -> float:
        driver.state[ISTEER] += d_delta  # the true_next closure reads this very array
        try:
            nxt = stack._context.true_next(u)
        finally:
            driver.state[ISTEER] -= d_delta
        if nxt is None:
            return math.nan
        moved = dataclasses.replace(state, steer_rad=state.steer_rad + d_delta)
        pred = model_one_step(stack.mpc, moved, ref, u, stack.error_reference)
        return error_components(nxt, pred, ref)["pred_err_lat_m"]

    def estimate(d_delta: float) -> float:
        est = stack.estimator
        inputs = dict(stack._context.inputs)
        inputs["steer_actual_rad"] = inputs["steer_actual_rad"] + d_delta
        return float(est.predict_one(feature_matrix(inputs, est.feature_names))[0][0])

    def probed(state, ref):
        out = step(state, ref)
        kp = stack.spec.kp if stack.spec.kp is not None else stack.spec.kp_scale * model_gain(
            stack.mpc.params, state.vx_mps, stack.mpc.config.dt_s)
        u = out.steer_mpc_rad
        de_true = (true_error(state, ref, u, h_rad) - true_error(state, ref, u, -h_rad)) / (2.0 * h_rad)
        de_est = 0.0
        est = stack.estimator
        if est is not None and "steer_actual_rad" in est.feature_names:
            de_est = (estimate(h_rad) - estimate(-h_rad)) / (2.0 * h_rad)
        rows.append({"kp_rad_per_m": kp, "weight": out.comp_gate, "de_ddelta_true_m_per_rad": de_true,
                     "loop_gain_true": kp * de_true * out.comp_gate,
                     "loop_gain_estimator": kp * de_est * out.comp_gate})
        return out

    stack.step = probed
    times, accel = [], []
    for _ in range(scenario.steps):
        row, outcome = driver.step()
        times.append(row["time_s"])
        accel.append(abs(row["lat_accel_mps2"]) / 9.81)
        if outcome is not None:
            break
    df = pd.DataFrame(rows[:len(times)])
    df.insert(0, "time_s", times[:len(df)])
    df["lat_accel_g"] = accel[:len(df)]
    return df


def by_lateral_acceleration(df: pd.DataFrame) -> list[dict]:
    """Median loop gains per lateral-acceleration band (steps with the compensation on)."""
    out = []
    on = df[df["weight"] > 0.0]
    for lo, hi in LAT_ACCEL_BANDS_G:
        part = on[(on["lat_accel_g"] >= lo) & (on["lat_accel_g"] < hi)]
        out.append({"band_g": f"{lo:g}-{hi:g}", "steps": int(len(part)),
                    "loop_gain_true_median": float(np.median(part["loop_gain_true"])) if len(part) else None,
                    "loop_gain_true_max": float(part["loop_gain_true"].max()) if len(part) else None,
                    "loop_gain_estimator_median": float(np.median(part["loop_gain_estimator"]))
                    if len(part) else None})
    return out
