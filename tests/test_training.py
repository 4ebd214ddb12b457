"""Training: splits, selection on validation only, comparison table, feature shift per run, CLI."""

import math

import numpy as np
import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.errors import UsageError
from predcomp.learning.estimators import BpSettings, load_model
from predcomp.learning.features import FEATURE_SETS, PREVIOUS_COLUMNS, TARGETS, trace_features
from predcomp.learning.training import (
    TrainSettings,
    compare,
    dataset,
    fit_final,
    random_split,
    regression_metrics,
    run_split,
)

FAST = TrainSettings(hidden_grid=(20, 40), c_grid=(1.0, 1e2, 1e4), folds=3,
                     bp=BpSettings(max_epochs=20, patience_epochs=5))


def synthetic_table(n_runs=5, n=120, seed=0):
    """A collected-data-like table whose targets are smooth functions of the features."""
    rng = np.random.default_rng(seed)
    frames = []
    cols = set(FEATURE_SETS["paper"]) | set(FEATURE_SETS["invariant"])
    raw = [c for c in cols if not c.startswith("prev_")] + list(PREVIOUS_COLUMNS.values())
    for r in range(n_runs):
        t = np.linspace(0, 6, n)
        d = {c: np.sin(t * (1 + 0.1 * k) + r) * (1 + 0.2 * r) for k, c in enumerate(sorted(raw))}
        df = pd.DataFrame(d)
        df["pred_err_lat_m"] = 1e-3 * np.tanh(df["vy_mps"] + 0.5 * df["yaw_rate_radps"])
        df["pred_err_yaw_rad"] = 1e-4 * df["x_m"] ** 2
        df["pred_err_vy_mps"] = 1e-2 * df["yaw_rad"] * df["vx_mps"]
        df["pred_err_yaw_rate_radps"] = 1e-2 * np.sin(df["y_m"])
        df.insert(0, "run", f"run{r}")
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def test_random_split_is_a_disjoint_20_percent():
    tr, te = random_split(1250, 0.2, np.random.default_rng(0))
    assert te.size == 250 and tr.size == 1000  # the paper's 1250 / 250
    assert not set(tr) & set(te) and set(tr) | set(te) == set(range(1250))


def test_run_split_holds_out_whole_runs():
    runs = np.repeat(np.array(["a", "b", "c", "d", "e"]), 10)
    tr, te = run_split(runs, 0.2, np.random.default_rng(1))
    assert set(runs[tr]).isdisjoint(set(runs[te])) and len(set(runs[te])) == 1
    tr, te = run_split(runs, 0.2, np.random.default_rng(1), ("b", "d"))
    assert set(runs[te]) == {"b", "d"}
    with pytest.raises(UsageError, match="not in the data"):
        run_split(runs, 0.2, np.random.default_rng(1), ("zz",))
    with pytest.raises(UsageError, match="at least two runs"):
        run_split(np.array(["a"] * 5), 0.2, np.random.default_rng(1))


def test_previous_columns_are_shifted_within_each_run():
    df = synthetic_table(n_runs=2, n=5)
    x = trace_features(df, ("prev_slip_ratio_fl", "prev_steer_cmd_rad"))
    assert x[1, 0] == df["slip_ratio_fl"].iloc[0]
    assert x[5, 0] == 0.0  # first row of the second run: run-start default, not run 1's last row
    assert x[5, 1] == df["steer_actual_rad"].iloc[5]


def test_regression_metrics():
    y = np.array([1.0, 2.0, 3.0])
    m = regression_metrics(y, y + np.array([0.1, -0.1, 0.0]))
    assert m["rmse"] == pytest.approx(np.sqrt(0.02 / 3)) and m["mae"] == pytest.approx(0.2 / 3)
    assert m["r2"] == pytest.approx(1 - 0.02 / 2)


def test_dataset_drops_non_finite_rows():
    df = synthetic_table(n_runs=2)
    df.loc[3, "pred_err_lat_m"] = np.nan
    df.loc[7, "vx_mps"] = np.inf
    assert dataset(df, "paper").dropped == 2


def test_compare_fills_both_splits_and_the_elm_fits():
    c = compare(synthetic_table(), FAST)
    t = c.table()
    assert set(zip(t["split"], t["kind"])) == {(s, k) for s in ("random", "runwise")
                                              for k in ("elm", "bp", "linear")}
    assert np.all(np.isfinite(t[["test_rmse_m", "test_mae_m", "test_r2", "train_s"]].to_numpy()))
    elm = t[(t.split == "random") & (t.kind == "elm")].iloc[0]
    assert elm["test_r2"] > 0.95 and elm["n_test"] == round(0.2 * c.n_rows)


def test_choices_never_depend_on_the_test_rows():
    df = synthetic_table()
    base = compare(df, FAST, kinds=("elm", "linear"))
    poisoned = df.copy()
    test_run = base.test_runs[0]
    rows = poisoned["run"] == test_run
    poisoned.loc[rows, list(TARGETS)] = 1e3 * np.random.default_rng(5).normal(size=(rows.sum(), len(TARGETS)))
    other = compare(poisoned, FAST, kinds=("elm", "linear"))
    for a, b in zip(base.rows, other.rows):
        if a["split"] == "runwise":
            assert {k: v for k, v in a.items() if k.startswith("choice")} == \
                   {k: v for k, v in b.items() if k.startswith("choice")}
            assert b["test_rmse_m"] > 100 * a["test_rmse_m"]  # the test rows did change


def test_fit_final_is_reproducible_with_the_seed():
    df = synthetic_table(n_runs=3)
    a = fit_final(df, FAST, kinds=("elm",))["elm"].model
    b = fit_final(df, FAST, kinds=("elm",))["elm"].model
    x = trace_features(df, a.feature_names)
    assert np.array_equal(a.predict(x), b.predict(x))
    assert a.meta["data_hash"] == b.meta["data_hash"] and a.meta["seed"] == 0


def test_cli_train_writes_models_and_comparison(tmp_path, capsys):
    data = tmp_path / "data.csv"
    synthetic_table(n_runs=3, n=60).to_csv(data, index=False)
    out = tmp_path / "model.npz"
    assert main(["train", str(data), "--out", str(out), "--features", "invariant", "--hidden", "20",
                 "--C", "1", "100"]) == 0
    text = capsys.readouterr().out
    assert "| random | elm |" in text and "| runwise | bp |" in text
    m = load_model(out, "invariant")
    assert m.kind == "elm" and m.meta["hidden_nodes"] == 20 and m.meta["c"] in (1.0, 100.0)
    assert load_model(tmp_path / "model-bp.npz").kind == "bp"
    assert (tmp_path / "model-comparison.md").is_file()


def test_cli_train_bad_input_exits_2(tmp_path, capsys):
    assert main(["train", str(tmp_path / "none.csv"), "--out", str(tmp_path / "m.npz")]) == 2
    assert "data file not found" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["train", str(bad), "--out", str(tmp_path / "m.npz")]) == 2
    assert "lacks column" in capsys.readouterr().err


def test_heldout_residual_is_the_noise_the_fit_cannot_explain():
    # a linear target plus white noise of 0.2 mm std: the fit's residual on the folds it
    # did not see is at least the noise (hand value 0.2 mm) plus what fitting 3 folds of
    # whole runs with 20+ inputs adds out of sample (measured 0.225 mm for the ridge fit)
    df = synthetic_table(n_runs=5)
    rng = np.random.default_rng(4)
    df["pred_err_lat_m"] = 1e-3 * df["vy_mps"] + rng.normal(0.0, 2e-4, len(df))
    linear = fit_final(df, FAST, kinds=("linear",))["linear"].model
    assert 2e-4 <= linear.meta["heldout_rmse"]["pred_err_lat_m"] < 2.5e-4
    elm = fit_final(df, FAST, kinds=("elm",))["elm"].model
    rmse = elm.meta["heldout_rmse"]
    assert set(rmse) == set(TARGETS) and all(math.isfinite(v) and v >= 0 for v in rmse.values())
    assert 2e-4 <= rmse["pred_err_lat_m"] < 3e-4  # the ELM cannot beat the noise either (measured 0.211 mm)


def test_folds_keep_a_run_and_its_dagger_rows_together():
    from predcomp.learning.training import _folds

    runs = np.array(["a", "b", "c", "a@dagger1", "b@dagger1", "c@dagger2"] * 5)
    for train, val in _folds(len(runs), runs, 3, np.random.default_rng(0)):
        base = lambda idx: {r.split("@")[0] for r in runs[idx]}  # noqa: E731
        assert base(train).isdisjoint(base(val))
