"""Closed loop, no SUMO: the controller stacks steering the nonlinear plant through double lane changes.

Everything runs through the co-simulation's own pieces — `predcomp.sim.driver.EgoDriver`
(plant + controller stack + course, one call per control step) and a
`predcomp.road.course.build_course` course: the paper's double-lane-change function
(DESIGN.md §6, `predcomp.road.reference.DoubleLaneChange`) on a synthetic straight lane
along +x. The "ideal" MPC uses the plant's own linearised parameters
(`vehicles.bicycle_params`); the mismatched one shifts the CG 0.25 m forward and
scales both cornering stiffnesses by 1.3 (paper §III-C).

The full-amplitude DLC at 75 km/h asks ≈ 1.2 g on μ = 1: beyond the tyres. There the
controller may track badly, but it must stay stable and settle on the final straight
(`test_full_dlc_settles_after_the_manoeuvre`); the same holds at 85 km/h, a speed the
controller settings were not looked at with.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from predcomp.control.controllers import make_controller
from predcomp.control.mpc import MpcConfig
from predcomp.road.course import build_course
from predcomp.road.reference import DoubleLaneChange
from predcomp.road.road import ReferencePath
from predcomp.sim.driver import EgoDriver
from predcomp.vehicle import vehicles
from predcomp.vehicle.bicycle import ModelMismatch

SPEED_MPS = 75.0 / 3.6
DLC_START_M = 30.0  # X = 0 of the DLC, m along the straight lane; the CG starts at 0
DURATION_S = 12.0
SETTLE_BAND_M = 0.3
SETTLE_WITHIN_S = 3.0
MISMATCH = ModelMismatch(cg_shift_m=0.25, cornering_stiffness_scale=1.3)


def straight_lane(length_m: float = 500.0) -> ReferencePath:
    s = np.linspace(0.0, length_m, int(length_m / 0.5) + 1)
    return ReferencePath.from_curve(s, s, np.zeros_like(s), np.zeros_like(s), np.zeros_like(s))


@functools.lru_cache(maxsize=None)
def run_dlc(controller: str, scale: float, speed_mps: float = SPEED_MPS, model: str = "lag",
            discretisation: str = "euler") -> dict[str, float]:
    """One run of `controller` through the DLC (amplitude ``scale``); summary figures."""
    veh = vehicles.preset("d_class_sedan")
    cfg = MpcConfig(model=model, discretisation=discretisation)
    stack = make_controller(controller, vehicles.bicycle_params(veh), MISMATCH, cfg)
    course = build_course(straight_lane(), "double_lane_change", DLC_START_M, amplitude_scale=scale, mu=1.0)
    driver = EgoDriver(course, veh, stack, 1.0, cfg.dt_s, speed_mps, 0.0, cfg.horizon_steps)
    rows, outcome = [], None
    for _ in range(int(round(DURATION_S / cfg.dt_s))):
        row, outcome = driver.step()
        rows.append(row)
        if outcome is not None:
            break
    t = np.array([r["time_s"] for r in rows])
    x = np.array([r["maneuver_x_m"] for r in rows])
    lat = np.array([r["lat_err_m"] for r in rows])
    steer = np.array([r["steer_actual_rad"] for r in rows])
    pred = np.array([r["pred_err_lat_m"] for r in rows])
    x_end = DoubleLaneChange(0.0, scale).end_s_m  # X where the manoeuvre has ended, m
    during = (x >= 0.0) & (x <= x_end)
    after = x > x_end
    # settling: the first time after which |e| stays inside the band until the end of the run
    outside = np.flatnonzero(np.abs(lat) >= SETTLE_BAND_M)
    t_in = t[outside[-1] + 1] if outside.size and outside[-1] + 1 < t.size else (t[0] if not outside.size else math.inf)
    return {
        "status": outcome.status if outcome is not None else "completed",
        "rms_m": float(np.sqrt(np.mean(lat[during] ** 2))),
        "max_m": float(np.abs(lat).max()),
        "at80_m": float(np.interp(80.0, x, lat)),
        "peak_steer_rad": float(np.abs(steer).max()),
        "pred_lat_rms_m": (float(np.sqrt(np.nanmean(pred[during] ** 2))) if np.isfinite(pred[during]).any()
                           else math.nan),  # baselines have no model, so no prediction
        "fallbacks": int(sum(bool(r["qp_fallback"]) for r in rows)),
        "settle_s": float(t_in - t[after][0]) if after.any() else math.inf,
        "after_max_m": float(np.abs(lat[after]).max()) if after.any() else math.inf,
        "end_x_m": float(x[-1]),
    }


def test_half_dlc_ideal_model_tracks_closely():
    m = run_dlc("mpc-ideal", 0.5)
    assert m["status"] == "completed" and m["fallbacks"] == 0 and m["end_x_m"] > 200.0
    # ≈ 0.5 g manoeuvre: a linear-tyre model with the true parameters is nearly exact
    assert m["rms_m"] < 0.05
    assert m["max_m"] < 0.15


def test_half_dlc_mismatched_model_tracks_visibly_worse():
    ideal, mm = run_dlc("mpc-ideal", 0.5), run_dlc("mpc", 0.5)
    assert mm["status"] == "completed" and mm["fallbacks"] == 0
    assert mm["rms_m"] > 2.0 * ideal["rms_m"]
    assert mm["max_m"] > 2.0 * ideal["max_m"]
    assert abs(mm["at80_m"]) > abs(ideal["at80_m"])
    # the MPC's own one-step predictive error (the estimator's target) grows with the mismatch
    # (the ideal model's residual is Euler discretisation + tyre nonlinearity)
    assert mm["pred_lat_rms_m"] > ideal["pred_lat_rms_m"]


@pytest.mark.parametrize("controller", ["mpc-ideal", "mpc"])
@pytest.mark.parametrize("speed_kmh", [75.0, 85.0])
def test_full_dlc_settles_after_the_manoeuvre(controller, speed_kmh):
    """Near the friction limit the MPC may cut corners, but it must not diverge: never
    lost (|e| <= 5 m), and back inside ±0.3 m within 3 s after the DLC has ended, for good."""
    m = run_dlc(controller, 1.0, speed_kmh / 3.6)
    assert m["status"] == "completed", m
    assert m["end_x_m"] > 200.0
    assert m["settle_s"] <= SETTLE_WITHIN_S, m
    assert m["max_m"] < 5.0


def test_full_dlc_near_limit_ideal_beats_mismatched():
    ideal, mm = run_dlc("mpc-ideal", 1.0), run_dlc("mpc", 1.0)
    # beyond the tyres even the ideal linear model cuts corners, but less than the mismatched one
    assert ideal["rms_m"] < 1.0
    assert mm["rms_m"] > 1.2 * ideal["rms_m"]
    # the envelope keeps the front tyres near their linear range: no steering beyond ≈ 2× the
    # steady-state steering of a 1 g turn on this course's tightest DLC radius
    assert ideal["peak_steer_rad"] < 0.25


def test_paper_model_without_lag_tracks_worse_than_lag_model():
    lag, paper = run_dlc("mpc-ideal", 0.5, model="lag"), run_dlc("mpc-ideal", 0.5, model="paper")
    assert paper["rms_m"] > lag["rms_m"]


@pytest.mark.parametrize("controller", ["stanley", "pure-pursuit"])
def test_geometric_baselines_are_stable_on_the_half_dlc(controller):
    m = run_dlc(controller, 0.5)
    assert m["status"] == "completed" and m["settle_s"] <= SETTLE_WITHIN_S, m
    assert m["peak_steer_rad"] < 0.2


def _table() -> str:  # pragma: no cover - used by benchmarks/bench_mpc.py --tracking
    rows = []
    for scale in (1.0, 0.5):
        for ctrl in ("mpc-ideal", "mpc"):
            m = run_dlc(ctrl, scale)
            rows.append(f"{scale:4.1f}  {ctrl:10s}  {m['status']:10s} {m['rms_m']:.3f}  {m['max_m']:.3f}  "
                        f"{m['at80_m']:+.3f}  {m['peak_steer_rad']:.3f}  {m['pred_lat_rms_m']:.4f}  "
                        f"{m['settle_s']:.2f}")
    return "\n".join(rows)


if __name__ == "__main__":  # pragma: no cover
    print("scale controller  status     rms_m  max_m  at80_m  peak_steer_rad  pred_lat_rms_m  settle_s")
    print(_table())
