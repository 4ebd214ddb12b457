"""Controller settings files: reading, writing, applying, and the shipped file's provenance."""

import dataclasses
import io
from pathlib import Path

import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.control.compensator import CompensatorSpec
from predcomp.control.mpc import MpcConfig
from predcomp.control.settings import (
    DEFAULT_SETTINGS_FILE,
    ControllerSettings,
    dumps,
    load_settings,
    resolve,
)
from predcomp.errors import ScenarioError
from predcomp.experiments.tuning import choose_compensation, choose_mpc, settings_text
from predcomp.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
SPEC = CompensatorSpec(kind="p", kp=None, ki=0.0, kd=0.0, limit_rad=0.05, injection_gain=1.0)
SETTINGS = ControllerSettings.build(
    {"mpc": {"r_steer_rate": 800.0, "horizon_steps": 35}, "mpc-ideal": {"r_steer_rate": 100.0, "horizon_steps": 35}},
    {"mpc+elm": {"kp_scale": 0.25, "gate_onset": 1.5}, "mpc+elm-model": {"injection_gate_onset": 0.5}})


def test_resolve_applies_family_and_stack_values():
    cfg, comp, record = resolve(SETTINGS, "mpc+elm", MpcConfig(), SPEC)
    assert (cfg.r_steer_rate, cfg.horizon_steps, comp.kp_scale, comp.gate_onset) == (800.0, 35, 0.25, 1.5)
    assert "mpc.r_steer_rate=800" in record["settings_values"]
    ideal, comp_ideal, _ = resolve(SETTINGS, "mpc-ideal", MpcConfig(), SPEC)
    assert ideal.r_steer_rate == 100.0 and comp_ideal == SPEC
    # a stack added later (no code here) runs with the mismatched MPC's family
    new, _, _ = resolve(SETTINGS, "mpc+elm-dynamics", MpcConfig(), SPEC)
    assert new.r_steer_rate == 800.0
    geo, _, rec = resolve(SETTINGS, "stanley", MpcConfig(), SPEC)
    assert geo == MpcConfig() and rec["settings_values"] == ""


def test_a_key_the_scenario_sets_wins():
    cfg, comp, record = resolve(SETTINGS, "mpc+elm", MpcConfig(r_steer_rate=200.0), SPEC,
                                frozenset({"mpc.r_steer_rate", "compensator.kp_scale"}))
    assert cfg.r_steer_rate == 200.0 and cfg.horizon_steps == 35 and comp.kp_scale == SPEC.kp_scale
    assert "mpc.r_steer_rate=200 (scenario)" in record["settings_values"]


def test_control_horizon_is_kept_within_a_shorter_horizon():
    short = ControllerSettings.build({"mpc": {"horizon_steps": 8}})
    cfg, _, _ = resolve(short, "mpc", MpcConfig(control_horizon_steps=10), SPEC)
    assert cfg.horizon_steps == 8 and cfg.control_horizon_steps == 8


def test_dumps_round_trips(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(dumps(SETTINGS, ["a header"], {"written_by": "test"}))
    back = load_settings(path)
    assert back.families == SETTINGS.families and back.stacks == SETTINGS.stacks and back.source == path


def test_bad_settings_files_name_file_and_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[families.mpc]\nr_steer_rate = -1.0\nhorizon = 3\n[stacks."mpc+elm"]\nkp_scale = 9.0\n')
    with pytest.raises(ScenarioError) as err:
        load_settings(path)
    text = str(err.value)
    assert "families.mpc.r_steer_rate" in text and "families.mpc.horizon" in text
    assert "did you mean 'horizon_steps'" in text and "stacks.mpc+elm.kp_scale" in text


def test_scenario_settings_key(tmp_path):
    src = (REPO / "scenarios" / "motorway_curve.toml").read_text()
    src = src.replace('net = "', f'net = "{REPO}/')
    (tmp_path / "s.toml").write_text(dumps(SETTINGS))
    for value, expected in (('"none"', None), ('"s.toml"', tmp_path / "s.toml")):
        f = tmp_path / "sc.toml"
        f.write_text(f"settings = {value}\n" + src)
        sc = load_scenario(f)
        assert (sc.settings.source if sc.settings else None) == expected
    f.write_text('settings = "missing.toml"\n' + src)
    with pytest.raises(ScenarioError, match="settings: file not found"):
        load_scenario(f)
    default = load_scenario(REPO / "scenarios" / "motorway_curve.toml")
    assert default.settings is not None and default.settings.source == DEFAULT_SETTINGS_FILE


def test_cli_settings_errors_exit_2(tmp_path, capsys):
    code = main(["run", str(REPO / "scenarios" / "motorway_curve.toml"), "--out", str(tmp_path / "o"),
                 "--settings", str(tmp_path / "nope.toml")])
    assert code == 2 and "settings file not found" in capsys.readouterr().err
    assert main(["tune", "--out", str(tmp_path / "x.txt")]) == 2


def test_shipped_settings_are_what_the_tuning_record_gives():
    """The committed file equals what `predcomp tune --out settings/tuned.toml` writes from the
    tables it recorded beside it (the fast path: the choice and the serialisation of the
    tuning's recorded result; the tuning itself runs 1200 SUMO runs, too slow for a test).
    Regenerate both with that command."""
    stem = DEFAULT_SETTINGS_FILE.with_suffix("")
    tables = [pd.read_csv(io.StringIO(Path(f"{stem}-{name}.csv").read_text()))
              for name in ("mpc_tuning", "compensation_tuning")]
    committed = DEFAULT_SETTINGS_FILE.read_text()
    expected = settings_text(*tables, "scenarios/training",
                             "predcomp tune --out settings/tuned.toml --training scenarios/training")
    assert committed == expected
    # and the recorded choice is the best stable row of each table
    chosen = choose_mpc(tables[0])
    mpc = tables[0][(tables[0]["family"] == "mpc") & (tables[0]["unstable_runs"] == 0)]
    best = mpc.loc[mpc["gmean_rms_lat_err_m"].idxmin()]
    assert chosen["mpc"] == {"r_steer_rate": float(best["r_steer_rate"]), "horizon_steps": int(best["horizon_steps"]),
                             "control_horizon_steps": int(best["control_horizon_steps"])}
    assert set(choose_compensation(tables[1])) == {"kp_scale", "injection_gain", "gate_onset", "injection_gate_onset"}
    # the learned-dynamics stack's own: its best row with no unstable run and no run worse than
    # mpc (at gain 1), shared by its ceiling
    stack = tables[0][(tables[0]["family"] == "mpc+elm-dynamics") & (tables[0]["unstable_runs"] == 0)
                      & (tables[0]["worse_runs"] == 0)]
    best = stack.loc[stack["gmean_rms_lat_err_m"].idxmin()]
    assert chosen["mpc+elm-dynamics"] == chosen["mpc-true"] == {
        "r_steer_rate": float(best["r_steer_rate"]), "horizon_steps": int(best["horizon_steps"]),
        "control_horizon_steps": int(best["control_horizon_steps"])}
    assert (tables[0]["family"] == "mpc+elm-dynamics").sum() > len(stack)  # the rule excluded some


def test_explicit_keys_come_from_the_file(tmp_path):
    src = (REPO / "scenarios" / "motorway_curve.toml").read_text().replace('net = "', f'net = "{REPO}/')
    f = tmp_path / "sc.toml"
    f.write_text(src + "\n[mpc]\nr_steer_rate = 300.0\n[compensator]\nkp_scale = 0.5\n")
    sc = load_scenario(f)
    assert {"mpc.r_steer_rate", "compensator.kp_scale"} <= sc.explicit
    cfg, comp, _ = resolve(sc.settings, "mpc+elm", sc.mpc, sc.compensator, sc.explicit)
    assert cfg.r_steer_rate == 300.0 and comp.kp_scale == 0.5
    assert dataclasses.replace(sc, settings=None).settings is None


def test_the_learned_dynamics_stack_without_a_harmless_setting_takes_mpcs():
    """No setting of the stack's own that leaves every training run no worse than `mpc`: it and
    its ceiling run at `mpc`'s; one harmless setting: that one, however good the others."""
    row = {"horizon_steps": 35, "unstable_runs": 0, "mean_rms_lat_err_m": 0.0, "max_rms_lat_err_m": 0.0}
    mpc = [{**row, "family": "mpc", "r_steer_rate": 800.0, "control_horizon_steps": 10, "gmean_rms_lat_err_m": 0.006}]
    stack = [{**row, "family": "mpc+elm-dynamics", "r_steer_rate": r, "control_horizon_steps": 35,
              "gmean_rms_lat_err_m": g, "worse_runs": w} for r, g, w in ((200.0, 0.001, 2), (400.0, 0.002, 1))]
    chosen = choose_mpc(pd.DataFrame(mpc + stack))
    assert chosen["mpc+elm-dynamics"] == chosen["mpc-true"] == chosen["mpc"]
    stack[1]["worse_runs"] = 0
    chosen = choose_mpc(pd.DataFrame(mpc + stack))
    assert chosen["mpc+elm-dynamics"] == chosen["mpc-true"] == {"r_steer_rate": 400.0, "horizon_steps": 35,
                                                                "control_horizon_steps": 35}


def test_a_dithered_stack_runs_with_its_stacks_family():
    shipped = load_settings(DEFAULT_SETTINGS_FILE)
    assert shipped.family_of("mpc+elm-dynamics+prbs") == shipped.family_of("mpc+elm-dynamics") == "mpc+elm-dynamics"
    assert shipped.family_of("mpc+prbs") == "mpc" and shipped.family_of("mpc-true") == "mpc-true"
