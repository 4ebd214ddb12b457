"""End to end in SUMO on short scenarios: collect, train, run --model, a small reproduce."""

import json
from pathlib import Path

import pandas as pd
import pytest
import readme_table  # tests/ helper: the README's robust table

from predcomp.cli import main
from predcomp.experiments import robust
from predcomp.experiments.regime import REGIME_CONTROLLERS
from predcomp.experiments.reproduce import ReproduceSettings, reproduce
from predcomp.learning.estimators import BpSettings
from predcomp.learning.features import RUN_COLUMNS, TARGETS
from predcomp.learning.training import TrainSettings

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"


def scenario(folder: Path, name: str, speed_mps: float, duration_s: float, scale: float | None,
             extra: str = "") -> Path:
    ref = (f'[reference]\nmaneuver = "double_lane_change"\nstart_s_m = 30.0\n'
           f'amplitude_scale = {scale}\nstation_x_m = 80.0\n') if scale else ""
    path = folder / f"{name}.toml"
    path.write_text(f'road_type = "motorway_straight"\nnet = "{NET}"\nduration_s = {duration_s}\n'
                    f'[ego]\nspeed_mps = {speed_mps}\nroute = ["approach", "main", "exit"]\n'
                    f'start_lane = 1\nstart_pos_m = 20.0\n{ref}'
                    f'[mpc.mismatch]\ncg_shift_m = 0.25\ncornering_stiffness_scale = 1.3\n{extra}')
    return path


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    train = root / "training"
    train.mkdir()
    scenario(train, "t_half_60", 16.6667, 10.0, 0.5)
    scenario(train, "t_straight", 20.8333, 3.0, None)
    scenario(train, "t_075_70", 19.4444, 8.0, 0.75)
    tests = root / "tests"
    tests.mkdir()
    return root, train, {"": scenario(tests, "test_full", 20.8333, 8.0, 1.0),
                         "half_": scenario(tests, "test_half", 20.8333, 8.0, 0.5)}


@pytest.fixture(scope="module")
def small_reproduce(folders):
    """A small reproduce on the short scenarios: (its folder, its result)."""
    root, train, tests = folders
    out = root / "out"
    settings = ReproduceSettings(
        training=(train,), tests=tuple(tests.items()),
        controllers=("mpc", "mpc+elm", "mpc+elm-model", "mpc+oracle"), generalisation=None,
        sweep_scenario="t_075_70",
        train=TrainSettings(hidden_grid=(25, 55), folds=2, bp=BpSettings(max_epochs=15, patience_epochs=5)),
        regime_grid=((0.25, 50.0),), robust_runs=2, workers=1,
        tuning_grid={"r_steer_rate": (50.0, 200.0), "horizon_steps": (25,)},
        robust_conditions=(robust.Condition("half_perturbed", "test", tests["half_"]),))
    return out, reproduce(out, settings)


def test_small_reproduce_writes_the_comparison(small_reproduce):
    out, result = small_reproduce
    data = json.loads((out / "paper_comparison.json").read_text())
    required = ["elm_test_rmse_m", "bp_test_rmse_m", "linear_test_rmse_m", "elm_test_r2",
                "elm_runwise_r2", "elm_train_s", "bp_train_s"]
    per_variant = ["lat_err_x80_mpc_m", "lat_err_x80_elm_m", "x80_reduction_pct", "rms_lat_err_mpc_m",
                   "rms_lat_err_elm_m", "rms_reduction_pct", "max_reduction_pct", "peak_steer_mpc_rad",
                   "peak_steer_elm_rad", "rms_reduction_model_pct", "max_reduction_model_pct"]
    for key in required + per_variant + ["half_" + k for k in per_variant + ["elm_runwise_r2"]]:
        assert key in data, key
        assert data[key] is not None, key
    assert data["elm_test_r2"] > 0.9  # training data, random split
    assert data == json.loads(json.dumps(data))  # strict JSON
    md = (out / "paper_comparison.md").read_text()
    assert "| paper | mpc+elm |" in md and "0.15 m, ≈ 30 %" in md and "Kp multiple" in md
    for f in ("fig5_estimation.png", "half_fig6-8_trajectory.png", "half_fig6-8_steering.png"):
        assert (out / "figures" / f).stat().st_size > 1000
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 2 * 4 and set(runs["controller"]) == {"mpc", "mpc+elm", "mpc+elm-model", "mpc+oracle"}
    assert result["targets"].keys() >= {"elm_train_100x_faster_than_bp"}
    # the regime map (one point, every regime controller) and the perturbed runs
    regime = pd.read_csv(out / "regime.csv")
    assert len(regime) == len(REGIME_CONTROLLERS) and set(regime["speed_kmh"]) == {50.0} and regime["peak_lat_accel_g"].gt(0).all()
    rows = pd.read_csv(out / "robust.csv")
    assert len(rows) == 2 * len(robust.CONTROLLERS) and set(rows["run"]) == {0, 1}
    # paired runs: every controller of a perturbation ran at the same (perturbed) speed
    assert rows.groupby("run")["peak_lat_accel_g"].nunique().max() > 1
    entry = data["robust"]["half_perturbed"]
    assert set(entry) == set(robust.CONTROLLERS)
    for ctrl in robust.COMPENSATED:
        assert {"rms_reduction_median_pct", "rms_reduction_p10_pct", "rms_reduction_p90_pct",
                "max_reduction_median_pct", "runs", "unstable_runs"} <= set(entry[ctrl])
        assert entry[ctrl]["runs"] == 2
        assert entry[ctrl]["rms_reduction_p10_pct"] <= entry[ctrl]["rms_reduction_median_pct"] \
            <= entry[ctrl]["rms_reduction_p90_pct"]
    assert "## Where compensation helps" in md and "## Results that hold" in md
    table = (out / "readme_table.md").read_text()
    assert table.startswith("MPC settings (tuned on the training runs): `mpc`") and "| condition | group | runs |" in table
    # the baseline tuning ran on the training runs only, for both families, then the
    # learned-dynamics stack's own settings (the same two weights), which its ceiling shares
    tuning_rows = pd.read_csv(out / "mpc_tuning.csv")
    assert len(tuning_rows) == 3 * 2 and set(tuning_rows["family"]) == {"mpc", "mpc-ideal", "mpc+elm-dynamics"}
    assert data["mpc_settings"]["mpc-true"] == data["mpc_settings"]["mpc+elm-dynamics"]
    for family in ("mpc", "mpc-ideal"):
        part = tuning_rows[(tuning_rows["family"] == family) & (tuning_rows["unstable_runs"] == 0)]
        best = part.loc[part["mean_rms_lat_err_m"].idxmin(), "r_steer_rate"]
        assert data["mpc_settings"][family]["r_steer_rate"] == best
    assert "## Baseline tuning (training manoeuvres only)" in md
    # the paper stack's loop gain on steering, per lateral-acceleration band, for both test runs
    assert [b["band_g"] for b in data["half_loop_gain"]] == ["0-0.2", "0.2-0.4", "0.4-0.6", "0.6-2"]
    assert data["half_loop_gain"][0]["loop_gain_true_median"] > 0  # positive feedback
    assert set(pd.read_csv(out / "loop_gain.csv")["variant"]) == {"paper_", "half_"}
    # the test runs never reach training
    train_runs = set(pd.read_csv(out / "train_data.csv", usecols=["run"])["run"])
    assert train_runs == {"t_half_60", "t_straight", "t_075_70"}


def test_cli_collect_train_run_with_model(folders, tmp_path, capsys):
    _, train, tests = folders
    data = tmp_path / "data.csv"
    # the built-in defaults (no settings file), the conditions the floor below was measured in
    assert main(["collect", str(train / "t_half_60.toml"), str(train / "t_straight.toml"),
                 "--out", str(data), "--settings", "none"]) == 0
    table = pd.read_csv(data)
    assert list(table.columns[:3]) == list(RUN_COLUMNS)
    assert set(table["run"]) == {"t_half_60", "t_straight"} and len(table) == 200 + 60
    assert table[list(TARGETS)].notna().all().all() and "prev_slip_ratio_fl" in table
    model = tmp_path / "m.npz"
    assert main(["train", str(data), "--out", str(model), "--hidden", "30"]) == 0
    capsys.readouterr()
    out = tmp_path / "run"
    assert main(["run", str(tests["half_"]), "--controller", "mpc+elm", "--model", str(model),
                 "--out", str(out), "--settings", "none"]) == 0
    trace = pd.read_csv(out / "trace.csv")
    assert trace["pred_err_hat_m"].notna().all() and (trace["pred_err_hat_m"] != 0).all()
    assert (trace["steer_comp_rad"] != 0).any()
    # two runs: each validation fold's fit never saw the other manoeuvre, so the model's
    # held-out residual (its noise floor) is larger than its estimates here (measured 0.80
    # mm against at most 0.66 mm): with the floor on, the compensation does not act
    from predcomp.learning.estimators import load_model

    floor = load_model(model).meta["heldout_rmse"]["pred_err_lat_m"]
    assert trace["pred_err_hat_m"].abs().max() < floor
    floored = scenario(tmp_path, "test_half_floor", 20.8333, 8.0, 0.5,
                       "[compensator]\nestimate_floor_scale = 1.0\n")
    assert main(["run", str(floored), "--controller", "mpc+elm", "--model", str(model),
                 "--out", str(tmp_path / "run1"), "--settings", "none"]) == 0
    assert (pd.read_csv(tmp_path / "run1" / "trace.csv")["steer_comp_rad"] == 0).all()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["controller"] == "mpc+elm" and "comp_gated_steps" in metrics
    assert metrics["settings_file"] == "none" and metrics["settings_values"] == ""


def test_run_without_or_with_a_wrong_model_exits_2(folders, small_reproduce, tmp_path, capsys):
    root, train, tests = folders
    assert main(["run", str(tests["half_"]), "--controller", "mpc+elm", "--out", str(tmp_path / "a")]) == 2
    assert "needs a trained elm model" in capsys.readouterr().err
    assert main(["run", str(tests["half_"]), "--controller", "mpc+elm", "--model",
                 str(tmp_path / "nope.npz"), "--out", str(tmp_path / "b")]) == 2
    assert "model file not found" in capsys.readouterr().err
    inv = small_reproduce[0] / "elm-invariant.npz"
    sc = scenario(tmp_path, "wrong_fs", 20.8333, 8.0, 0.5,
                  f'[estimator]\nmodel_file = "{inv}"\nfeatures = "paper"\n')
    assert main(["run", str(sc), "--controller", "mpc+elm", "--out", str(tmp_path / "c")]) == 2
    assert "trained on feature set 'invariant'" in capsys.readouterr().err


def test_regime_map_refuses_a_test_run_point(folders):
    from predcomp.errors import UsageError
    from predcomp.experiments.regime import regime_map
    from predcomp.scenario import load_scenario

    _, _, tests = folders
    half = load_scenario(tests["half_"])
    with pytest.raises(UsageError, match="is a test run"):
        regime_map(half, [half], {}, grid=((0.5, 75.0),), controllers=("mpc",))


def test_readme_robust_table_has_every_condition_and_the_generated_header():
    header, rows = readme_table.robust_rows()
    conditions = robust.default_conditions()
    generated = robust.markdown_table({c.name: {"mpc": {"runs": 1, "unstable_runs": 0, "rms_median_m": 0.0,
                                                        "rms_p10_m": 0.0, "rms_p90_m": 0.0}}
                                       for c in conditions}, conditions)
    assert header == generated.splitlines()[0]
    assert set(rows) == {c.name for c in conditions}


#: How far a rerun's median may sit from the README's (rounded) cell: half the cell's last
#: digit, plus what moved between numpy's X86_V2 and X86_V3 kernels. Measured on the eight
#: headline cells (`python tests/readme_table.py` at both levels): at most 5e-12 pp and
#: 4e-17 m, so the median over 10 perturbed runs is CPU-independent to far below a digit;
#: the margin is rounded up to 1e-6 pp / 1e-9 m.
RMS_TOL_M = 0.0005 + 1e-9
REDUCTION_TOL_PP = 0.5 + 1e-6


def test_readme_headline_cells_hold_on_a_rerun():
    """The README's headline cells (`readme_table.headline_cells`: the `mpc` RMS and the best
    learned stack on both test DLCs, the first band row and the first lane-keeping row),
    rerun with the shipped training runs, the table's settings and its 10 perturbations."""
    cells = readme_table.headline_cells()
    got = readme_table.rerun(cells)
    for c in cells:
        tol = RMS_TOL_M if c.controller == "mpc" else REDUCTION_TOL_PP
        assert abs(got[(c.condition, c.controller)] - c.median) <= tol, (c, got[(c.condition, c.controller)])


def test_another_vehicle_takes_mpcs_settings_when_no_setting_of_the_stack_is_harmless(monkeypatch):
    """On another car the stack's settings are tuned on that car's training runs; where none leaves
    every run no worse than `mpc`, the stack runs at `mpc`'s (then gain 0 is `mpc` itself), and
    its gain is selected at the settings it will run with."""
    from predcomp.experiments import dynamics
    from predcomp.experiments.reproduce import _vehicle_dynamics

    row = {"family": dynamics.STACK, "horizon_steps": 35, "control_horizon_steps": 35, "unstable_runs": 0,
           "gmean_rms_lat_err_m": 0.001, "mean_rms_lat_err_m": 0.001, "max_rms_lat_err_m": 0.002}
    table = pd.DataFrame([{**row, "r_steer_rate": 200.0, "worse_runs": 1}, {**row, "r_steer_rate": 400.0, "worse_runs": 3}])
    selected_at = []
    monkeypatch.setattr(dynamics, "train", lambda training, seed, progress, family: ("model", None))
    monkeypatch.setattr(dynamics, "tune_family", lambda training, model, workers, progress: table)
    monkeypatch.setattr(dynamics, "select_gain",
                        lambda training, model, progress, family: (selected_at.append(family) or "selected", None))
    assert _vehicle_dynamics([], 0, lambda line: None, {"r_steer_rate": 400.0}, 1) == ("selected", {})
    table.loc[1, "worse_runs"] = 0
    assert _vehicle_dynamics([], 0, lambda line: None, {"r_steer_rate": 400.0}, 1)[1] == \
        {"r_steer_rate": 400.0, "horizon_steps": 35, "control_horizon_steps": 35}
    assert selected_at == [{}, {"r_steer_rate": 400.0, "horizon_steps": 35, "control_horizon_steps": 35}]
