"""Tests of predcomp.experiments.robust without SUMO: conditions, perturbations, paired summaries, targets."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from predcomp.experiments import robust
from predcomp.scenario import load_scenario


def test_perturbations_are_reproducible_and_within_their_spread():
    a, b = robust.perturbations(10, 3), robust.perturbations(10, 3)
    assert a == b and len(a) == 10
    assert robust.perturbations(10, 4) != a
    for p in a:
        assert abs(p.speed_factor - 1.0) <= robust.SPEED_SPREAD
        assert abs(p.start_shift_m) <= robust.START_SPREAD_M
    assert len({p.estimator_seed for p in a}) == 10
    with pytest.raises(ValueError):
        robust.perturbations(0)


def test_default_conditions_cover_the_issue_and_avoid_training():
    conds = robust.default_conditions()
    names = {c.name for c in conds}
    assert {"paper_dlc_75kmh", "half_dlc_75kmh", "half_dlc_60kmh", "half_dlc_65kmh", "half_dlc_70kmh",
            "dlc075_60kmh"} <= names
    assert {c.vehicle for c in conds if c.group == "vehicle"} == {"compact_car", "suv", "rwd_rear_biased"}
    lane = {c.name for c in conds if c.group == "lane keeping"}
    assert {"constant_radius", "rural_sbend", "motorway_curve"} <= lane
    # no condition is a training run: (amplitude, km/h) of the training DLCs
    training = {(load_scenario(p).reference.amplitude_scale, round(load_scenario(p).ego.speed_mps * 3.6))
                for p in (robust.SCENARIOS / "training").glob("*.toml")
                if load_scenario(p).reference.maneuver == "double_lane_change"}
    for c in conds:
        if c.group in ("band", "test", "no envelope"):
            sc = load_scenario(c.scenario)
            key = (c.amplitude_scale or sc.reference.amplitude_scale,
                   round(c.speed_kmh if c.speed_kmh else sc.ego.speed_mps * 3.6))
            assert key not in training, c.name


def test_condition_scenario_applies_the_perturbation():
    c = next(c for c in robust.default_conditions() if c.name == "half_dlc_75kmh_suv")
    p = robust.Perturbation(3, 1.004, -1.5, 7)
    base = load_scenario(c.scenario)
    sc = robust.condition_scenario(c, p, base)
    assert sc.ego.speed_mps == pytest.approx(base.ego.speed_mps * 1.004, rel=1e-12)
    assert sc.ego.start_pos_m == pytest.approx(base.ego.start_pos_m - 1.5)
    assert sc.ego.vehicle == "suv" and sc.ego.vehicle_params.name == "suv"
    assert sc.name == "half_dlc_75kmh_suv__p3"
    band = next(c for c in robust.default_conditions() if c.name == "dlc075_60kmh")
    sc = robust.condition_scenario(band, p, load_scenario(band.scenario))
    assert sc.reference.amplitude_scale == 0.75 and sc.ego.speed_mps == pytest.approx(60 / 3.6 * 1.004)
    assert sc.mpc.slip_envelope
    bare = next(c for c in robust.default_conditions() if c.name == "half_dlc_75kmh_no_envelope")
    sc = robust.condition_scenario(bare, p, load_scenario(bare.scenario))
    assert bare.group == "no envelope" and not sc.mpc.slip_envelope
    assert sc.reference == robust.condition_scenario(
        next(c for c in robust.default_conditions() if c.name == "half_dlc_75kmh"), p).reference


def _rows(mpc: list[float], elm: list[float], stable_elm: list[bool] | None = None) -> pd.DataFrame:
    out = []
    for i, (m, e) in enumerate(zip(mpc, elm)):
        for ctrl, v, st in (("mpc", m, True), ("mpc+elm", e, True if stable_elm is None else stable_elm[i])):
            out.append({"condition": "half_dlc_75kmh", "run": i, "controller": ctrl, "rms_lat_err_m": v,
                        "max_abs_lat_err_m": 2 * v, "lat_err_x80_m": 0.1 * v, "peak_steer_rad": 0.1,
                        "peak_lat_accel_g": 0.6, "stable": st})
    return pd.DataFrame(out)


def test_summary_is_paired_per_run():
    # run 0: elm halves the error; run 1: elm doubles it; run 2: no change
    s = robust.summarise(_rows([0.10, 0.01, 0.05], [0.05, 0.02, 0.05], [True, False, True]))
    e = s["half_dlc_75kmh"]["mpc+elm"]
    assert e["runs"] == 3 and e["unstable_runs"] == 1 and e["beats_mpc_runs"] == 1
    assert e["rms_reduction_median_pct"] == pytest.approx(0.0)
    assert e["rms_reduction_p10_pct"] == pytest.approx(np.percentile([50.0, -100.0, 0.0], 10))
    assert e["rms_reduction_p90_pct"] == pytest.approx(np.percentile([50.0, -100.0, 0.0], 90))
    assert s["half_dlc_75kmh"]["mpc"]["rms_median_m"] == pytest.approx(0.05)
    # the same errors paired with other runs give another answer: the pairing is per run
    paired = robust.summarise(_rows([0.10, 0.01], [0.05, 0.02]))["half_dlc_75kmh"]["mpc+elm"]
    swapped = robust.summarise(_rows([0.10, 0.01], [0.02, 0.05]))["half_dlc_75kmh"]["mpc+elm"]
    assert paired["rms_median_m"] == swapped["rms_median_m"]
    assert paired["rms_reduction_median_pct"] == pytest.approx((50.0 - 100.0) / 2)
    assert swapped["rms_reduction_median_pct"] == pytest.approx((80.0 - 400.0) / 2)


def test_targets_read_the_medians_and_the_10th_percentile():
    conds = tuple(c for c in robust.default_conditions() if c.name == "half_dlc_75kmh")
    good = robust.summarise(_rows([0.10] * 10, [0.04] * 9 + [0.11]))
    t = robust.targets(good, conds)["half_dlc_median_rms_and_max_minus_40pct_p10_beats_mpc"]
    assert t["reached"] and t["stack"] == "mpc+elm" and t["rms_median_pct"] == pytest.approx(60.0)
    bad = robust.summarise(_rows([0.10] * 10, [0.04] * 8 + [0.11] * 2))  # p10 run worse than the MPC
    assert not robust.targets(bad, conds)["half_dlc_median_rms_and_max_minus_40pct_p10_beats_mpc"]["reached"]


def test_dynamics_targets_read_the_10th_percentile_and_the_gap_to_the_ceiling():
    conds = tuple(c for c in robust.default_conditions() if c.name in ("half_dlc_75kmh", "half_dlc_60kmh"))

    def rows(cond, mpc, stack, ceiling):
        out = []
        for i in range(10):
            for ctrl, v in (("mpc", mpc), ("mpc+elm-dynamics", stack[i]), ("mpc-true", ceiling)):
                out.append({"condition": cond, "run": i, "controller": ctrl, "rms_lat_err_m": v,
                            "max_abs_lat_err_m": 2 * v, "lat_err_x80_m": 0.1 * v, "peak_steer_rad": 0.1,
                            "peak_lat_accel_g": 0.6, "stable": True})
        return out

    # half DLC: -50 %, every run; band: the stack closes 0.5 of a 0.02 m gap, then one run 3 % worse
    band = [0.09] * 10
    s = robust.summarise(pd.DataFrame(rows("half_dlc_75kmh", 0.10, [0.05] * 10, 0.04)
                                      + rows("half_dlc_60kmh", 0.10, band, 0.08)))
    t = robust.dynamics_targets(s, conds)
    assert t["half_dlc_rms_and_max_40pct"]["reached"]
    assert t["no_harm_p10_minus_2pct"]["reached"]
    assert t["gap_closed_0.6_band_and_vehicle"]["gap_closed"]["half_dlc_60kmh"] == pytest.approx(0.5)
    assert not t["gap_closed_0.6_band_and_vehicle"]["reached"]
    s = robust.summarise(pd.DataFrame(rows("half_dlc_75kmh", 0.10, [0.05] * 10, 0.04)
                                      + rows("half_dlc_60kmh", 0.10, [0.103, 0.103] + [0.085] * 8, 0.08)))
    t = robust.dynamics_targets(s, conds)
    assert not t["no_harm_p10_minus_2pct"]["reached"]
    assert t["no_harm_p10_minus_2pct"]["rms_p10_pct"]["half_dlc_60kmh"] == pytest.approx(-3.0)
