"""Tests of predcomp.vehicle.handling: the presets' validation figures, against their ranges and theory."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from predcomp.vehicle.handling import validate_vehicle, validation_markdown
from predcomp.vehicle.vehicles import GRAVITY_MPS2, PRESET_NAMES, bicycle_params, preset

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture(scope="module")
def results() -> dict[str, dict]:
    return {name: validate_vehicle(preset(name)) for name in PRESET_NAMES}


def _fig(result: dict, key: str) -> float | None:
    return next(f["value"] for f in result["figures"] if f["key"] == key)


def test_every_published_preset_meets_its_class_ranges(results):
    for name, r in results.items():
        out = [f["key"] for f in r["figures"] if f["verdict"] == "OUT"]
        if name == "textbook_sedan":
            # the paper's car, kept as published: tyres that peak beyond 10 deg, a slow yaw response
            assert set(out) == {"tyre_peak_slip_front_deg", "tyre_peak_slip_rear_deg", "yaw_response_time_s"}
        else:
            assert out == [], (name, out)
            assert r["all_ok"] is True


def test_understeer_signs_and_the_default_sedans_range(results):
    assert 1.5 <= _fig(results["d_class_sedan"], "understeer_0p1_0p4g_deg_per_g") <= 3.0
    for name in ("compact_car", "suv"):
        assert _fig(results[name], "understeer_0p1_0p4g_deg_per_g") > 1.0
    assert _fig(results["rwd_rear_biased"], "understeer_0p1_0p4g_deg_per_g") < 0.0  # oversteer-prone


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_measured_understeer_is_the_linear_model_plus_load_transfer(results, name):
    """ISO 4138 at 0.1-0.4 g against the bicycle model's K: lateral load transfer on load-degressive
    tyres, front-biased roll stiffness, adds understeer (measured +0.04 to +0.19 deg/g)."""
    k_linear = math.degrees(bicycle_params(preset(name)).understeer_gradient_s2pm * GRAVITY_MPS2)
    added = _fig(results[name], "understeer_0p1_0p4g_deg_per_g") - k_linear
    assert 0.02 < added < 0.25, (name, k_linear, added)
    # and it grows towards the limit (except for the neutral-to-oversteer car, nearly flat)
    assert _fig(results[name], "understeer_0p4_0p7g_deg_per_g") > _fig(results[name],
                                                                        "understeer_0p1_0p4g_deg_per_g")


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_low_frequency_yaw_gain_is_the_bicycle_models_steady_gain(results, name):
    """Sine sweep at 0.1 Hz vs V / (L + K V^2): measured 0.6-1.7 % below it (tyre lag)."""
    bp = bicycle_params(preset(name))
    v = 80.0 / 3.6
    steady = v / (bp.wheelbase_m + bp.understeer_gradient_s2pm * v ** 2)
    gain = _fig(results[name], "yaw_gain_steady_1ps")
    assert gain / steady - 1 == pytest.approx(0.0, abs=0.02), (gain, steady)
    # the phase at 0.1 Hz is a small lag
    assert -7.0 < results[name]["sweep"][0]["phase_deg"] < 0.0  # measured -1.7 to -5.9 deg


def test_axles_peak_later_than_their_tyres(results):
    """Load transfer spreads the axle's two tyres over the load curve: the axle peaks at larger slip."""
    for name, r in results.items():
        for axle in ("front", "rear"):
            assert _fig(r, f"axle_peak_slip_{axle}_deg") > _fig(r, f"tyre_peak_slip_{axle}_deg"), name


def test_readme_table_is_what_validate_writes(results):
    text = README.read_text()
    m = re.search(r"<!-- vehicle-validation:begin -->\n(.*?)\n<!-- vehicle-validation:end -->", text, re.S)
    assert m, "README lacks the vehicle validation table markers"
    assert m.group(1).strip() == validation_markdown([results[n] for n in PRESET_NAMES]).strip()


def test_cli_validate_json_file_and_strict(tmp_path, capsys):
    import json

    from predcomp.cli import main

    assert main(["vehicle", "validate", "compact_car", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["vehicle"] == "compact_car" and out["all_ok"] is True
    assert {f["key"] for f in out["figures"]} >= {"understeer_0p1_0p4g_deg_per_g", "yaw_response_time_s",
                                                  "peak_lat_accel_g", "yaw_resonance_hz"}
    # a vehicle file is held to its base preset's class
    car = tmp_path / "soft_car.toml"
    car.write_text('base = "d_class_sedan"\ncompliance_steer_front_deg_per_kn = 0.6\n')
    assert main(["vehicle", "validate", str(car), "--json", "--strict"]) == 1  # far too much understeer
    out = json.loads(capsys.readouterr().out)
    us = next(f for f in out["figures"] if f["key"] == "understeer_0p1_0p4g_deg_per_g")
    assert us["verdict"] == "OUT" and us["value"] > 3.0 and "class of d_class_sedan" in us["note"]
    assert main(["vehicle", "validate", "no_such_car"]) == 2
    assert "unknown vehicle" in capsys.readouterr().err
