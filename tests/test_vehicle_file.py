"""Vehicle files (predcomp.vehicle.vehicle_file): presets with overrides, validated like scenarios."""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
from pathlib import Path

import pytest

from predcomp.cli import main
from predcomp.errors import ScenarioError, UsageError, VehicleFileError
from predcomp.experiments.batch_plan import plan_batch
from predcomp.scenario import load_scenario, load_scenarios, scenario_files
from predcomp.vehicle import vehicle_file as vf
from predcomp.vehicle.tire import TyreParams
from predcomp.vehicle.vehicle_file import TYRE_BOUNDS, VEHICLE_BOUNDS, load_vehicle
from predcomp.vehicle.vehicles import (
    DEFAULT_PRESET,
    PRESET_NAMES,
    VehicleParams,
    bicycle_params,
    describe,
    preset,
)

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "scenarios" / "vehicles" / "example_stiff_sedan.toml"
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
BASE = DEFAULT_PRESET


def _scenario_text(vehicle: str, extra: str = "") -> str:
    return (f'road_type = "motorway_straight"\nnet = "{NET}"\nduration_s = 3.0\n{extra}'
            f'[ego]\nvehicle = "{vehicle}"\nroute = ["approach", "main", "exit"]\nstart_lane = 1\n'
            f'start_pos_m = 20.0\n')


def _toml_value(value) -> str:
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    return repr(float(value))


def _to_toml(data: dict) -> str:
    """A flat-or-one-level-nested dict as TOML (what `vehicle show --json` gives)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def _problems(path: Path) -> list[str]:
    with pytest.raises(VehicleFileError) as info:
        load_vehicle(path)
    return info.value.problems


# ------------------------------------------------------------------ the bounds table


def test_every_dataclass_field_has_a_bounds_entry():
    vehicle_fields = {f.name for f in dataclasses.fields(VehicleParams)}
    covered = set(VEHICLE_BOUNDS) | set(vf.VEHICLE_TEXT_KEYS) | set(vf.VEHICLE_TABLE_KEYS)
    assert vehicle_fields - covered == set(), "add bounds to predcomp/vehicle/vehicle_file.py VEHICLE_BOUNDS"
    assert covered - vehicle_fields == set(), "bounds for a field VehicleParams no longer has"
    tyre_fields = {f.name for f in dataclasses.fields(TyreParams)}
    assert tyre_fields - set(TYRE_BOUNDS) == set(), "add bounds to predcomp/vehicle/vehicle_file.py TYRE_BOUNDS"
    assert set(TYRE_BOUNDS) - tyre_fields == set()


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_is_within_the_bounds(name):
    v = preset(name)
    outside = [k for k, b in VEHICLE_BOUNDS.items() if not b.contains(getattr(v, k))]
    outside += [f"tyre.{k}" for k, b in TYRE_BOUNDS.items() if not b.contains(getattr(v.tyre, k))]
    assert outside == []


def test_a_field_without_bounds_is_refused_not_passed_unchecked(tmp_path, monkeypatch):
    monkeypatch.delitem(VEHICLE_BOUNDS, "mass_kg")
    f = tmp_path / "car.toml"
    f.write_text(f'base = "{BASE}"\nmass_kg = 1500\n')
    problems = _problems(f)
    assert problems == [f"{f}: mass_kg: cannot be set from a vehicle file: predcomp.vehicle.vehicle_file has "
                        f"no bounds for it (a bug; please report)"]


def test_post_init_error_becomes_a_problem_of_the_file(tmp_path, monkeypatch):
    monkeypatch.setitem(VEHICLE_BOUNDS, "mass_kg", vf.Bound())  # let a negative mass past the table
    monkeypatch.setitem(TYRE_BOUNDS, "nominal_load_n", vf.Bound())
    f = tmp_path / "car.toml"
    f.write_text(f'base = "{BASE}"\nmass_kg = -5\n[tyre]\nnominal_load_n = -1\n')
    problems = _problems(f)
    assert len(problems) == 1 and problems[0].startswith(f"{f}: tyre: invalid TyreParams: nominal_load_n")
    f.write_text(f'base = "{BASE}"\nmass_kg = -5\n')
    problems = _problems(f)
    assert len(problems) == 1 and problems[0].startswith(f"{f}: (top level): invalid VehicleParams")
    assert "mass_kg must be finite and > 0" in problems[0]


# ------------------------------------------------------------------ reading


def test_preset_name_gives_the_preset():
    assert load_vehicle(BASE) == preset(BASE)
    assert load_vehicle(BASE.replace("_", "-")) == preset(BASE)


def test_unknown_preset_suggests_names_and_files():
    with pytest.raises(VehicleFileError) as info:
        load_vehicle("sedan")
    msg = str(info.value)
    assert "unknown vehicle 'sedan'" in msg and "did you mean" in msg and "vehicle .toml file" in msg
    assert isinstance(info.value, UsageError) and isinstance(info.value, ScenarioError)


def test_overrides_land_in_vehicle_params_and_the_rest_is_the_base(tmp_path):
    f = tmp_path / "my_car.toml"
    f.write_text(f'base = "{BASE}"\nmass_kg = 1500\nsteer_max_rad = 0.5\n'
                 f'[tyre]\nlat_shape_c = 1.4\nrelaxation_length_lat_m = 0.25\n')
    v, b = load_vehicle(f), preset(BASE)
    assert (v.mass_kg, v.steer_max_rad) == (1500.0, 0.5)
    assert isinstance(v.mass_kg, float)
    assert (v.tyre.lat_shape_c, v.tyre.relaxation_length_lat_m) == (1.4, 0.25)
    assert v.tyre.nominal_load_n == b.tyre.nominal_load_n
    same = {f.name for f in dataclasses.fields(VehicleParams)} - {"name", "source", "mass_kg", "steer_max_rad", "tyre"}
    assert all(getattr(v, k) == getattr(b, k) for k in same)
    assert v.name == "my_car"  # the file stem
    assert v.source == f"custom vehicle file {f}, based on {b.name}: {b.source}"


def test_name_and_source_can_be_given(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text(f'base = "{BASE}"\nname = "racer"\nsource = "my measurements"\n')
    v = load_vehicle(f)
    assert (v.name, v.source) == ("racer", "my measurements")


def test_every_problem_at_once_with_file_and_dotted_key(tmp_path):
    f = tmp_path / "my_car.toml"
    f.write_text(f'base = "{BASE}"\nmass_kg = -3\nsteer_max_rad = 1.5\nsteer_rate_max_radps = 20\n'
                 f'drive_front_fraction = 1.2\n[tyre]\nlat_shape_c = 2.5\nlat_curvature_e = 1.0\n'
                 f'relaxation_length_long_m = 4\nnominal_load_n = 0\n')
    assert _problems(f) == [
        f"{f}: mass_kg: must be > 0, got -3",
        f"{f}: drive_front_fraction: must be <= 1, got 1.2",
        f"{f}: steer_rate_max_radps: must be <= 10, got 20",
        f"{f}: steer_max_rad: must be <= 1.2, got 1.5",
        f"{f}: tyre.nominal_load_n: must be > 0, got 0",
        f"{f}: tyre.lat_shape_c: must be < 2, got 2.5",
        f"{f}: tyre.lat_curvature_e: must be < 1, got 1",
        f"{f}: tyre.relaxation_length_long_m: must be <= 3, got 4",
    ]


def test_unknown_keys_get_a_hint(tmp_path):
    f = tmp_path / "car.toml"
    f.write_text(f'base = "{BASE}"\nmass_kgg = 1500\nlat_shape_c = 1.3\nwheelbase_m = 2.7\n'
                 f'[tyre]\nlat_shap_c = 1.3\nsteer_lag_s = 0.1\n')
    problems = _problems(f)
    assert f"{f}: mass_kgg: unknown key (did you mean 'mass_kg'?)" in problems
    assert f"{f}: tyre.lat_shap_c: unknown key (did you mean 'lat_shape_c'?)" in problems
    assert any(p.startswith(f"{f}: lat_shape_c: unknown key here; it is a tyre parameter") for p in problems)
    assert any(p.startswith(f"{f}: tyre.steer_lag_s: unknown key here; it is a vehicle parameter")
               for p in problems)
    assert any(p.startswith(f"{f}: wheelbase_m: unknown key here; it is derived") for p in problems)
    assert len(problems) == 5


def test_missing_and_unknown_base(tmp_path):
    f = tmp_path / "car.toml"
    f.write_text("mass_kg = 1500\n")
    assert _problems(f) == [f"{f}: base: required key is missing: the preset the file starts from "
                            f"({', '.join(PRESET_NAMES)})"]
    f.write_text(f'base = "{BASE}x"\n')
    (p,) = _problems(f)
    assert p.startswith(f"{f}: base: must be a preset name, got '{BASE}x' (did you mean '{BASE}'?)")


def test_bad_types(tmp_path):
    f = tmp_path / "car.toml"
    f.write_text('base = 3\nmass_kg = "heavy"\ntyre = 2\n')
    assert _problems(f) == [
        f"{f}: base: must be a non-empty string, got integer 3",
        f"{f}: mass_kg: must be a number, got string 'heavy'",
        f"{f}: tyre: must be a table, got integer",
    ]


def test_derived_block_is_rejected(tmp_path):
    f = tmp_path / "car.toml"
    f.write_text(f'base = "{BASE}"\n[derived]\nwheelbase_m = 2.7\n')
    assert _problems(f) == [f"{f}: derived: is output only (`predcomp vehicle show` computes it from the "
                            f"parameters); remove it"]


def test_body_dimensions_are_cross_checked(tmp_path):
    f = tmp_path / "car.toml"
    f.write_text(f'base = "{BASE}"\nlength_m = 2.0\ntrack_front_m = 2.9\n')
    problems = _problems(f)
    assert any(p.startswith(f"{f}: length_m: the wheelbase") for p in problems)
    assert any(p.startswith(f"{f}: track_front_m: must not exceed width_m") for p in problems)


def test_missing_file_names_the_tried_paths(tmp_path):
    with pytest.raises(VehicleFileError) as info:
        load_vehicle("cars/none.toml", relative_to=tmp_path / "scenario.toml")
    msg = str(info.value)
    assert "vehicle file 'cars/none.toml' not found; tried" in msg and str(tmp_path / "cars" / "none.toml") in msg


def test_syntax_error_and_empty_file(tmp_path):
    f = tmp_path / "car.toml"
    f.write_text("base = \n")
    (p,) = _problems(f)
    assert p.startswith(f"{f}: TOML syntax error")
    f.write_text("\n")
    assert _problems(f) == [f"{f}: file is empty"]


def test_the_shipped_example_loads():
    v = load_vehicle(EXAMPLE)
    b = preset(BASE)
    assert v.name == "example_stiff_sedan"
    assert v.tyre.lat_stiffness_peak_per_rad == 30.0 != b.tyre.lat_stiffness_peak_per_rad
    assert v.steer_rate_max_radps == 0.7 and v.mass_kg == b.mass_kg


# ------------------------------------------------------------------ scenarios


def test_scenario_with_a_vehicle_file(tmp_path):
    cars = tmp_path / "vehicles"
    cars.mkdir()
    (cars / "car.toml").write_text(f'base = "{BASE}"\nmass_kg = 1500\n')
    scen = tmp_path / "s.toml"
    scen.write_text(_scenario_text("vehicles/car.toml"))
    sc = load_scenario(scen)
    assert sc.ego.vehicle == str((cars / "car.toml").resolve())
    assert sc.ego.vehicle_file == (cars / "car.toml").resolve()
    assert sc.ego.vehicle_params.mass_kg == 1500.0
    assert pickle.loads(pickle.dumps(sc)) == sc  # batch workers get scenarios pickled
    # folder expansion skips vehicles/: only the scenario is loaded
    assert [s.name for s in load_scenarios([tmp_path])] == ["s"]
    assert scenario_files([tmp_path])[0] == [scen]


def test_preset_scenario_records_the_name():
    sc = load_scenario(REPO / "scenarios" / "paper_dlc_75kmh.toml")
    assert sc.ego.vehicle in PRESET_NAMES and sc.ego.vehicle_file is None
    assert sc.ego.vehicle_params == preset(sc.ego.vehicle)


def test_vehicle_file_problems_come_with_the_scenarios_prefixed(tmp_path):
    (tmp_path / "car.toml").write_text(f'base = "{BASE}"\nmass_kg = 0\n[tyre]\nlat_shape_c = 2.5\n')
    scen = tmp_path / "s.toml"
    scen.write_text(_scenario_text("car.toml", extra="seed = -1\n"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(scen)
    assert info.value.problems == [
        f"{scen}: seed: must be >= 0, got -1",
        f"{scen}: ego.vehicle: car.toml: mass_kg: must be > 0, got 0",
        f"{scen}: ego.vehicle: car.toml: tyre.lat_shape_c: must be < 2, got 2.5",
    ]


def test_missing_vehicle_file_in_a_scenario(tmp_path):
    scen = tmp_path / "s.toml"
    scen.write_text(_scenario_text("nope.toml"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(scen)
    (p,) = info.value.problems
    assert p.startswith(f"{scen}: ego.vehicle: vehicle file 'nope.toml' not found; tried {tmp_path / 'nope.toml'}")


def test_sweep_over_vehicles(tmp_path):
    (tmp_path / "car.toml").write_text(f'base = "{BASE}"\nmass_kg = 1500\n')
    (tmp_path / "bad.toml").write_text(f'base = "{BASE}"\nmass_kg = -1\n')
    scen = tmp_path / "s.toml"
    scen.write_text(_scenario_text(BASE) + f'[sweep]\nego.vehicle = ["{BASE}", "car.toml"]\n')
    plan = plan_batch([scen], ["mpc"], ["free"], [1])
    masses = sorted(r.scenario.ego.vehicle_params.mass_kg for r in plan.runs)
    assert masses == sorted([preset(BASE).mass_kg, 1500.0])
    scen.write_text(_scenario_text(BASE) + f'[sweep]\nego.vehicle = ["{BASE}", "bad.toml"]\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(scen)
    assert info.value.problems == [f"{scen}: sweep.ego.vehicle[1] = 'bad.toml': ego.vehicle: bad.toml: "
                                   f"mass_kg: must be > 0, got -1"]


def test_batch_run_ids_change_when_the_vehicle_file_changes(tmp_path):
    car = tmp_path / "car.toml"
    car.write_text(f'base = "{BASE}"\nmass_kg = 1500\n')
    scen = tmp_path / "s.toml"
    scen.write_text(_scenario_text("car.toml"))
    ids = [r.run_id for r in plan_batch([scen], ["mpc"], ["free"], [1]).runs]
    assert ids == [r.run_id for r in plan_batch([scen], ["mpc"], ["free"], [1]).runs]
    assert plan_batch([scen], ["mpc"], ["free"], [1]).runs[0].spec["files"]["vehicle"]
    car.write_text(f'base = "{BASE}"\nmass_kg = 1501\n')
    assert [r.run_id for r in plan_batch([scen], ["mpc"], ["free"], [1]).runs] != ids


def test_the_mpc_model_is_derived_from_the_resolved_vehicle(tmp_path):
    from predcomp.sim.driver import make_driver
    from predcomp.vehicle.bicycle import apply_mismatch

    scen = tmp_path / "s.toml"
    scen.write_text(_scenario_text(str(EXAMPLE), extra="[mpc.mismatch]\ncornering_stiffness_scale = 1.3\n"))
    sc = load_scenario(scen)
    driver = make_driver(sc, "mpc")
    assert driver.vehicle == load_vehicle(EXAMPLE)
    expected = apply_mismatch(bicycle_params(load_vehicle(EXAMPLE)), sc.mismatch)
    assert driver.controller.mpc.params == expected
    assert expected != apply_mismatch(bicycle_params(preset(BASE)), sc.mismatch)


# ------------------------------------------------------------------ CLI


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_cli_show_json_round_trips(name, tmp_path, capsys):
    assert main(["vehicle", "show", name, "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    del shown["derived"]
    f = tmp_path / "again.toml"
    f.write_text(_to_toml({"base": name, **shown}))
    assert load_vehicle(f) == preset(name)
    # and `vehicle show FILE --json` prints the same (name and source come from the file)
    assert main(["vehicle", "show", str(f), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again == describe(preset(name))


def test_cli_show_file_and_its_errors(tmp_path, capsys):
    assert main(["vehicle", "show", str(EXAMPLE)]) == 0
    assert "example_stiff_sedan" in capsys.readouterr().out
    bad = tmp_path / "my_car.toml"
    bad.write_text(f'base = "{BASE}"\n[tyre]\nlat_shape_c = 2.5\n')
    assert main(["vehicle", "show", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"{bad}: tyre.lat_shape_c: must be < 2, got 2.5"


def test_cli_maneuver_with_a_vehicle_file(tmp_path, capsys):
    out = tmp_path / "step.csv"
    rc = main(["maneuver", "step-steer", "--vehicle", str(EXAMPLE), "--speed-mps", "15", "--duration-s", "1",
               "--out", str(out)])
    assert rc == 0 and out.is_file()
    assert "example_stiff_sedan" in capsys.readouterr().out
    assert main(["maneuver", "step-steer", "--vehicle", str(tmp_path / "none.toml"), "--speed-mps", "15",
                 "--out", str(out)]) == 2
    assert "not found; tried" in capsys.readouterr().err


def test_vehicle_folder_does_not_break_validate_of_shipped_scenarios(capsys):
    assert main(["validate", str(REPO / "scenarios")]) == 0
    assert "example_stiff_sedan" not in capsys.readouterr().out
    assert not math.isnan(load_vehicle(EXAMPLE).mass_kg)


def test_a_vehicle_file_given_as_a_scenario_says_so(capsys):
    assert main(["validate", str(EXAMPLE)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"{EXAMPLE}: (top level): this is a vehicle file (it has base, no road_type), not a "
                   f"scenario: name it in a scenario's ego.vehicle; `predcomp vehicle show FILE` checks it")
