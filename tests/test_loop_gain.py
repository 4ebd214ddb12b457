"""Tests of predcomp.experiments.loop_gain: the feedforward's loop gain on steering, against its mechanism."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from predcomp.experiments.loop_gain import by_lateral_acceleration, loop_gain_along
from predcomp.learning.elm import Standardiser
from predcomp.learning.estimators import LinearRegressor, make_model
from predcomp.learning.features import FEATURE_SETS, TARGETS
from predcomp.scenario import load_scenario
from predcomp.vehicle.bicycle import ModelMismatch

HALF = Path(__file__).resolve().parents[1] / "scenarios" / "paper_dlc_half_75kmh.toml"


def linear_model(feature_set: str, coeffs: dict[str, float]):
    """A linear estimator e_lat = sum coeff * feature (identity standardisers, wide envelope)."""
    names = FEATURE_SETS[feature_set]
    w = np.zeros((len(names), len(TARGETS)))
    for name, c in coeffs.items():
        w[names.index(name), 0] = c
    xs = Standardiser(np.zeros(len(names)), np.ones(len(names)))
    ys = Standardiser(np.zeros(len(TARGETS)), np.ones(len(TARGETS)))
    x = np.array([np.full(len(names), -1e6), np.full(len(names), 1e6)])
    return make_model("elm", feature_set, names, TARGETS, xs, ys, LinearRegressor(w, np.zeros(len(TARGETS)), 0.0),
                      x, {})


def test_estimator_gain_is_kp_times_its_steering_slope():
    sc = load_scenario(HALF)
    df = loop_gain_along(sc, "mpc+elm", {"elm": linear_model("invariant", {"steer_actual_rad": 0.01})})
    on = df[df["weight"] > 0]
    assert len(on) > 100
    np.testing.assert_allclose(on["loop_gain_estimator"], on["kp_rad_per_m"] * 0.01 * on["weight"], rtol=1e-6)
    # the paper's features have no steering angle: no direct gain
    paper = loop_gain_along(sc, "mpc+elm", {"elm": linear_model("paper", {"vy_mps": 0.01})})
    assert (paper["loop_gain_estimator"] == 0.0).all()


def test_true_error_gain_comes_from_what_the_model_leaves_out():
    """Measured median loop gain of the true error on the half DLC: 0.43 with the scenario's
    mismatch; 0.24 with none (the model has no tyre relaxation); 0.002 with none and the plant's
    relaxation and compliance removed as well. At the model-derived gain: no settings file (the
    shipped one takes a quarter of it, kp_scale 0.25)."""
    sc = dataclasses.replace(load_scenario(HALF), settings=None)
    zero = {"elm": linear_model("paper", {})}
    mismatched = loop_gain_along(sc, "mpc+elm", zero)["loop_gain_true"].median()
    exact = dataclasses.replace(sc, mismatch=ModelMismatch(0.0, 1.0))
    relaxed = loop_gain_along(exact, "mpc+elm", zero)["loop_gain_true"].median()
    v = sc.ego.vehicle_params
    rigid = dataclasses.replace(v, compliance_steer_front_deg_per_kn=0.0, compliance_steer_rear_deg_per_kn=0.0,
                                tyre=dataclasses.replace(v.tyre, relaxation_length_lat_m=0.0,
                                                         relaxation_length_long_m=0.0))
    plain = loop_gain_along(dataclasses.replace(exact, ego=dataclasses.replace(sc.ego, vehicle_params=rigid)),
                            "mpc+elm", zero)["loop_gain_true"].median()
    assert 0.38 < mismatched < 0.48
    assert 0.20 < relaxed < 0.28
    assert abs(plain) < 0.01
    bands = by_lateral_acceleration(loop_gain_along(sc, "mpc+elm", zero))
    assert [b["band_g"] for b in bands] == ["0-0.2", "0.2-0.4", "0.4-0.6", "0.6-2"]
    assert sum(b["steps"] for b in bands) > 150


def test_only_feedforward_stacks_have_a_loop_gain():
    with pytest.raises(ValueError, match="not a feedforward"):
        loop_gain_along(load_scenario(HALF), "mpc+elm-model", {"elm": linear_model("paper", {})})
