"""The paper reproduction: collect, train, test in closed loop, compare with the paper.

This module owns the end-to-end chain behind ``predcomp collect`` and ``predcomp
reproduce``: `collect` runs scenarios with one controller (the mismatched MPC
alone by default) and returns one row per control step — run, scenario and seed,
the trace's columns (state, reference, true one-step predictive error) and the
estimator features derived from them (`predcomp.learning.features`); `reproduce` then
collects the shipped training scenarios (double lane change, constant turn and
straight at several speeds, never the 75 km/h test runs), compares ELM, BP and
ridge on both splits (`predcomp.learning.training`), fits the deployed models (written
beside the results: ``elm.npz``, ``bp.npz``, ``linear.npz``, the residual stack's
``elm-residual.npz``, the invariant ``elm-invariant.npz`` / ``linear-invariant.npz`` and
the learned-dynamics stack's residual for the default vehicle, ``elm-dynamics.npz``, which
``predcomp run --controller mpc+elm-dynamics --model elm-dynamics.npz`` takes), measures
their estimation accuracy on the two 75 km/h test runs (paper Fig. 5), sweeps the
feedforward gain on a training scenario (never a test run), runs both DLC
variants with every controller, and writes ``paper_comparison.json``,
``paper_comparison.md``, the run folders and the figures (paper Fig. 5-8,
`predcomp.experiments.figures`, drawn from the written CSVs only).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from predcomp.shipped import shipped_root
from predcomp.control.compensator import DEFAULT_INJECTION_GAIN, DEFAULT_LIMIT_RAD
from predcomp.control.controllers import DYNAMICS_KIND
from predcomp.errors import UsageError
from predcomp.experiments import dynamics, loop_gain, residual, robust, tuning
from predcomp.experiments.regime import REGIME_GRID, regime_map, regime_markdown
from predcomp.experiments.results import write_atomic, write_run
from predcomp.experiments.runs import collect, maneuver_metrics, run_metrics
from predcomp.learning.features import FEATURE_SETS, TARGETS, trace_features
from predcomp.learning.training import (
    TrainSettings,
    compare,
    dataset,
    evaluate,
    fit_final,
    fit_kind,
    format_table,
)
from predcomp.scenario import Scenario, load_scenario, load_scenarios

logger = logging.getLogger(__name__)

REPO = shipped_root()  # the checkout, or the installed package data
TRAINING_DIR = REPO / "scenarios" / "training"
TEST_SCENARIOS = {"": REPO / "scenarios" / "paper_dlc_75kmh.toml",
                  "half_": REPO / "scenarios" / "paper_dlc_half_75kmh.toml"}
GENERALISATION_SCENARIO = REPO / "scenarios" / "motorway_curve.toml"
SWEEP_SCENARIO = "train_dlc_075_70kmh"
CLOSED_LOOP = ("mpc", "mpc-ideal", "mpc-true", "mpc+elm", "mpc+bp", "mpc+linear", "mpc+elm-model",
               "mpc+linear-model", "mpc+elm-residual", "mpc+elm-dynamics", "mpc+oracle", "mpc+oracle-model")
#: Compensator settings of the reproduction, chosen with the true error (oracle) on the
#: training scenarios and validation DLCs at other speeds / amplitudes, never on the test
#: runs (`predcomp.control.compensator` module doc), for the MPC with its default weights:
#: model-derived Kp, feedforward limit 0.05 rad, injection gain 1.0 (the slip gates are
#: `compensator.FEEDFORWARD_GATE` / `INJECTION_GATE`). With the MPC tuned
#: (`ReproduceSettings.tune_mpc`) the gains kp_scale and injection_gain and both gates'
#: onsets are re-selected for it (`predcomp.experiments.tuning.select_compensation`).
SELECTED = {"kind": "p", "kp": None, "ki": 0.0, "kd": 0.0, "limit_rad": DEFAULT_LIMIT_RAD,
            "injection_gain": DEFAULT_INJECTION_GAIN}
KP_MULTIPLES = (-1.0, 0.0, 0.5, 1.0, 2.0)
# The paper's reported figures (Jiang et al. §V; no numbers for RMS / max are given).
PAPER = {"x80_reduction_m": 0.15, "x80_reduction_pct": 30.0, "n_samples": 1250, "n_test": 250,
         "hidden_nodes": 55}


def _pct(new: float, old: float) -> float:
    return 100.0 * (old - new) / old if old and math.isfinite(old) and math.isfinite(new) else math.nan


@dataclass(frozen=True)
class ReproduceSettings:
    """What `reproduce` runs.

    Attributes
    ----------
    training
        Training scenario files / folders.
    tests
        Variant prefix ("" paper DLC, "half_") -> test scenario file.
    controllers
        Closed-loop controllers run on every test scenario.
    generalisation
        A scenario on another road (feature-set transfer check), or None.
    sweep_scenario
        Training scenario (run name) for the feedforward gain sweep, or None.
    train
        Estimator training settings (paper feature set for the reproduction).
    figures
        Draw the figures (matplotlib).
    compensator
        `CompensatorSpec` fields set on every closed-loop and sweep run (`SELECTED`);
        None keeps each scenario's own ``[compensator]``.
    regime_grid
        (DLC amplitude, km/h) points of the regime map (`predcomp.experiments.regime`); () for none.
    robust_conditions
        Conditions run as perturbed sets (`predcomp.experiments.robust`); None: `default_conditions`,
        () for none.
    robust_runs
        Perturbed runs per condition.
    workers
        Spawned processes for the perturbed runs and the tuning.
    tune_mpc
        Tune the MPC's weights and horizon on the training runs first (`predcomp.experiments.tuning`),
        separately for the mismatched MPC and ``mpc-ideal``; False keeps each scenario's.
    tuning_grid
        The grid searched (None: `predcomp.experiments.tuning.GRID`).
    settings_file
        A settings file (`predcomp.control.settings`) whose values replace the tuning.
    """

    training: tuple[Path, ...] = (TRAINING_DIR,)
    tests: tuple[tuple[str, Path], ...] = tuple(TEST_SCENARIOS.items())
    controllers: tuple[str, ...] = CLOSED_LOOP
    generalisation: Path | None = GENERALISATION_SCENARIO
    sweep_scenario: str | None = SWEEP_SCENARIO
    train: TrainSettings = dataclasses.field(default_factory=TrainSettings)
    figures: bool = True
    compensator: dict | None = dataclasses.field(default_factory=lambda: dict(SELECTED))
    regime_grid: tuple[tuple[float, float], ...] = REGIME_GRID
    robust_conditions: tuple | None = None
    robust_runs: int = 10
    workers: int = 2
    tune_mpc: bool = True
    tuning_grid: dict | None = None
    settings_file: Path | None = None


def reproduce(out_dir: Path, settings: ReproduceSettings | None = None, progress=None) -> dict:
    """Run the whole chain and write the reproduction into ``out_dir`` (with every model file
    it fitted, the default vehicle's learned-dynamics residual as ``elm-dynamics.npz``).

    Parameters
    ----------
    out_dir
        Results folder (created).
    settings
        What to run (defaults: the shipped scenarios, every controller).
    progress
        Optional callable receiving one line per stage (the CLI prints them).

    Returns
    -------
    dict
        The content of ``paper_comparison.json``.
    """
    from predcomp.learning.dynamics import save_dynamics
    from predcomp.learning.estimators import save_model
    from predcomp.sim.cosim import run_scenario

    s = settings or ReproduceSettings()
    say = progress or (lambda line: logger.info("%s", line))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    chosen: dict[str, dict] = {"mpc": {}, "mpc-ideal": {}, dynamics.STACK: {}, tuning.CEILING: {}}
    compensation = dict(s.compensator) if s.compensator is not None else None

    def with_spec(sc: Scenario) -> Scenario:
        sc = tuning.with_mpc(sc, chosen["mpc"])
        if compensation is None:
            return sc
        return dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, **compensation))

    def for_controller(sc: Scenario, ctrl: str, family: dict | None = None) -> Scenario:
        # every MPC at the tuned `mpc`'s weights and horizons, `mpc-ideal` included (a ceiling
        # tuned on its own bounds nothing; its own tuning stays in the tuning table), but the
        # learned-dynamics stack and its ceiling `mpc-true` at the stack's own (``family``:
        # another vehicle's)
        family = chosen.get(ctrl.removesuffix("+prbs")) if family is None else family
        return tuning.with_mpc(sc, family) if ctrl in (dynamics.STACK, tuning.CEILING) and family else sc

    # the chain chooses (or reads from ``s.settings_file``) its own settings and applies them
    # itself: no settings file is in force in its runs
    raw_training = [dataclasses.replace(sc, settings=None) for sc in load_scenarios(list(s.training))]
    raw_tests = {prefix: dataclasses.replace(load_scenario(path), settings=None) for prefix, path in s.tests}
    names = {sc.name for sc in raw_training}
    leaked = [sc.name for sc in raw_tests.values() if sc.name in names]
    if leaked:
        raise UsageError(f"test scenario(s) {', '.join(leaked)} are also training scenarios")
    tuning_table = compensation_table = pd.DataFrame()
    if s.settings_file is not None:  # the settings of a file instead of tuning
        from predcomp.control.settings import load_settings

        given = load_settings(s.settings_file)
        chosen.update({f: given.family(f) for f in chosen})
        if compensation is not None:
            compensation.update({k: v for name, values in given.stacks for k, v in values})
        say(f"settings: {s.settings_file}")
    elif s.tune_mpc:  # the first step: `predcomp tune`'s
        tuned_settings, tuning_table, compensation_table = tuning.tune_settings(
            raw_training, s.workers, s.tuning_grid, say)
        chosen.update({f: tuned_settings.family(f) for f in chosen})
        if compensation is not None:
            compensation.update({k: v for name, values in tuned_settings.stacks for k, v in values})
        else:
            compensation_table = pd.DataFrame()
        for family, overrides in chosen.items():
            say(f"tune: {family} takes {', '.join(f'{k} = {v:g}' for k, v in overrides.items()) or 'its defaults'}")
        if compensation is not None:
            say(f"tune: compensation takes {', '.join(f'{k} = {v:g}' for k, v in compensation.items() if isinstance(v, float))}")
    training = [with_spec(sc) for sc in raw_training]
    tests = {prefix: with_spec(sc) for prefix, sc in raw_tests.items()}
    say(f"collect: {len(training)} training scenarios with mpc")
    train_df, _ = collect(training)
    write_atomic(out / "train_data.csv", train_df.to_csv(index=False, float_format="%.9g"))
    say(f"collect: {len(tests)} test runs with mpc (never used for training or selection)")
    test_df, _ = collect(list(tests.values()))
    write_atomic(out / "test_data.csv", test_df.to_csv(index=False, float_format="%.9g"))

    say("train: ELM / BP / linear, random and whole-run splits")
    comparison = compare(train_df, s.train)
    fitted = fit_final(train_df, s.train)
    models = {k: f.model for k, f in fitted.items()}
    for kind, model in models.items():
        save_model(out / f"{kind}.npz", model)
    residual_table, models[residual.KIND], dagger_history = residual.dagger(training, train_df, s.train,
                                                                          progress=say)
    save_model(out / f"{residual.KIND}.npz", models[residual.KIND])
    dyn_model = _dynamics(training, s.train.seed, say, chosen[dynamics.STACK])
    save_dynamics(out / f"{DYNAMICS_KIND}.npz", dyn_model)
    closed_models = {**models, DYNAMICS_KIND: dyn_model}  # the estimation rows below are the error estimators'
    inv_settings = dataclasses.replace(s.train, feature_set="invariant")
    inv_models = {k: f.model for k, f in fit_final(train_df, inv_settings, kinds=("elm", "linear")).items()}
    for kind, model in inv_models.items():
        save_model(out / f"{kind}-invariant.npz", model)

    result: dict = {"n_train_samples": int(comparison.n_rows), "n_train_runs": comparison.n_runs,
                    "feature_set": s.train.feature_set, "residual_dagger": dagger_history}
    by = {(r["split"], r["kind"]): r for r in comparison.rows}
    for kind in ("elm", "bp", "linear"):
        if ("random", kind) in by:
            result[f"{kind}_test_rmse_m"] = by[("random", kind)]["test_rmse_m"]
            result[f"{kind}_test_r2"] = by[("random", kind)]["test_r2"]
        if ("runwise", kind) in by:
            result[f"{kind}_runwise_heldout_r2"] = by[("runwise", kind)]["test_r2"]
    result["elm_train_s"] = fitted["elm"].train_s
    result["bp_train_s"] = fitted["bp"].train_s
    result["linear_train_s"] = fitted["linear"].train_s
    # the paper's comparison is between equal networks: the ELM at BP's size too
    ds = dataset(train_df, s.train.feature_set)
    paper_size = fit_kind("elm", ds.x, ds.y, ds.runs, dataclasses.replace(s.train, hidden_nodes=55),
                          ds.feature_names, ds.target_names)
    result["elm55_train_s"] = paper_size.train_s
    result["elm_hidden_nodes"] = fitted["elm"].choices["hidden_nodes"]
    result["elm_c"] = fitted["elm"].choices["c"]

    # estimation accuracy on the test runs (collected with the MPC alone, paper Fig. 5)
    estimation_rows = []
    for prefix, sc in tests.items():
        part = test_df[test_df["run"] == sc.name]
        y = part[list(TARGETS)].to_numpy(dtype=float)
        x_all = {kind: trace_features(part, m.feature_names) for kind, m in models.items()}
        ok = np.all(np.isfinite(y), axis=1)
        for xk in x_all.values():
            ok &= np.all(np.isfinite(xk), axis=1)
        x_of = {kind: xk[ok] for kind, xk in x_all.items()}
        est = pd.DataFrame({"time_s": part["time_s"].to_numpy()[ok],
                            "maneuver_x_m": part["maneuver_x_m"].to_numpy()[ok],
                            "true_pred_err_lat_m": y[ok, 0]})
        for kind, model in models.items():
            m = evaluate(model, x_of[kind], y[ok])[TARGETS[0]]
            result[f"{prefix}{kind}_runwise_r2"] = m["r2"]
            result[f"{prefix}{kind}_runwise_rmse_m"] = m["rmse"]
            est[f"{kind}_pred_err_lat_m"] = model.predict(x_of[kind])[:, 0]
            estimation_rows.append({"variant": prefix or "paper_", "kind": kind, **m})
        write_atomic(out / f"{prefix}estimation.csv", est.to_csv(index=False, float_format="%.9g"))

    # feature-set transfer: a run on a road the estimator never saw
    if s.generalisation is not None:
        gen_sc = load_scenario(s.generalisation)
        say(f"generalisation: {gen_sc.name} (another road) with mpc")
        gen_df, _ = collect([gen_sc])
        for fs, ms in (("paper", models), ("invariant", inv_models)):
            x = trace_features(gen_df, FEATURE_SETS[fs])
            y = gen_df[list(TARGETS)].to_numpy(dtype=float)
            ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
            for kind in ("elm", "linear"):
                m = evaluate(ms[kind], x[ok], y[ok])[TARGETS[0]]
                result[f"other_road_{kind}_{fs}_r2"] = m["r2"]
                result[f"other_road_{kind}_{fs}_rmse_m"] = m["rmse"]

    # feedforward gain sweep on a training scenario (not a test run)
    sweep_rows = []
    if s.sweep_scenario is not None:
        sweep_sc = next((sc for sc in training if sc.name == s.sweep_scenario), None)
        if sweep_sc is not None:
            say(f"sweep: Kp multiples of the model gain on {sweep_sc.name}")
            for mult in KP_MULTIPLES:
                for ctrl in ("mpc+oracle", "mpc+elm"):
                    sc = _with_kp_multiple(sweep_sc, mult)
                    sweep_rows.append({"kp_multiple": mult, "controller": ctrl,
                                       **run_metrics(sc, ctrl, models)})

    # closed loop on the test scenarios
    runs_rows = []
    for prefix, sc in tests.items():
        for ctrl in s.controllers:
            say(f"closed loop: {sc.name} with {ctrl}")
            r = run_scenario(for_controller(sc, ctrl), ctrl, estimators=closed_models)
            write_run(out / "runs" / f"{sc.name}__{ctrl}", r.trace, r.metrics)
            runs_rows.append({"variant": prefix or "paper_", "scenario": sc.name, "controller": ctrl,
                              **maneuver_metrics(r.trace, sc, r.outcome.status)})
    runs = pd.DataFrame(runs_rows)
    # the paper stack's loop gain on steering along each test run (`predcomp.experiments.loop_gain`)
    gains = []
    for prefix, sc in tests.items():
        df = loop_gain.loop_gain_along(sc, "mpc+elm", models)
        gains.append(df.assign(variant=prefix or "paper_"))
        result[f"{prefix}loop_gain"] = loop_gain.by_lateral_acceleration(df)
    for prefix, sc in tests.items():
        for ctrl in ("mpc", "mpc-ideal"):
            f = out / "runs" / f"{sc.name}__{ctrl}" / "trace.csv"
            if f.is_file():
                t = pd.read_csv(f)
                result[f"{prefix}pred_err_lat_std_{ctrl.replace('-', '_')}_m"] = float(t["pred_err_lat_m"].std())
                result[f"{prefix}pred_err_yaw_rate_std_{ctrl.replace('-', '_')}_radps"] = float(
                    t["pred_err_yaw_rate_radps"].std())
    for prefix, sc in tests.items():
        v = runs[runs["scenario"] == sc.name].set_index("controller")
        if "mpc" not in v.index:
            continue
        base = v.loc["mpc"]
        result[f"{prefix}lat_err_x80_mpc_m"] = base["lat_err_x80_m"]
        result[f"{prefix}rms_lat_err_mpc_m"] = base["rms_lat_err_m"]
        result[f"{prefix}max_lat_err_mpc_m"] = base["max_abs_lat_err_m"]
        result[f"{prefix}peak_steer_mpc_rad"] = base["peak_steer_rad"]
        if "mpc+elm" in v.index:
            elm = v.loc["mpc+elm"]
            result[f"{prefix}lat_err_x80_elm_m"] = elm["lat_err_x80_m"]
            result[f"{prefix}x80_reduction_pct"] = _pct(abs(elm["lat_err_x80_m"]), abs(base["lat_err_x80_m"]))
            result[f"{prefix}rms_lat_err_elm_m"] = elm["rms_lat_err_m"]
            result[f"{prefix}max_lat_err_elm_m"] = elm["max_abs_lat_err_m"]
            result[f"{prefix}rms_reduction_pct"] = _pct(elm["rms_lat_err_m"], base["rms_lat_err_m"])
            result[f"{prefix}max_reduction_pct"] = _pct(elm["max_abs_lat_err_m"], base["max_abs_lat_err_m"])
            result[f"{prefix}peak_steer_elm_rad"] = elm["peak_steer_rad"]
            result[f"{prefix}elm_stable"] = bool(elm["stable"])
        if "mpc+elm-model" in v.index:
            mod = v.loc["mpc+elm-model"]
            result[f"{prefix}rms_reduction_model_pct"] = _pct(mod["rms_lat_err_m"], base["rms_lat_err_m"])
            result[f"{prefix}max_reduction_model_pct"] = _pct(mod["max_abs_lat_err_m"],
                                                              base["max_abs_lat_err_m"])
            result[f"{prefix}elm_model_stable"] = bool(mod["stable"])
        if "mpc+oracle" in v.index:
            result[f"{prefix}rms_reduction_oracle_pct"] = _pct(v.loc["mpc+oracle", "rms_lat_err_m"],
                                                               base["rms_lat_err_m"])
        if "mpc+oracle-model" in v.index:
            result[f"{prefix}rms_reduction_oracle_model_pct"] = _pct(v.loc["mpc+oracle-model", "rms_lat_err_m"],
                                                                     base["rms_lat_err_m"])
        result[f"{prefix}all_stable"] = bool(v["stable"].all())
    # beside the two test runs: where the compensation helps, and how far one run can be trusted
    base = tests.get("half_", next(iter(tests.values()), None))
    regime = (regime_map(base, list(tests.values()), models, s.regime_grid, progress=say, adjust=for_controller)
              if base is not None and s.regime_grid else pd.DataFrame())
    result["dynamics"] = {"gain": dyn_model.gain, "hidden_nodes": dyn_model.n_hidden, "c": dyn_model.c,
                          **dyn_model.meta}
    robust_rows, conditions, by_vehicle = _robust(s, training, {"paper": train_df, "residual": residual_table,
                                                                "dynamics": dyn_model}, say, with_spec,
                                                  for_controller, chosen[dynamics.STACK])
    if by_vehicle:
        result["dynamics_by_vehicle"] = by_vehicle
    result["mpc_settings"] = {family: {k: getattr(tuning.with_mpc(next(iter(tests.values())), v).mpc, k)
                                       for k in tuning.GRID} for family, v in chosen.items()} if tests else {}
    if not robust_rows.empty:
        result["robust"] = robust.summarise(robust_rows)
        result["robust_targets"] = robust.targets(result["robust"], conditions)
        result["learned_dynamics_targets"] = robust.dynamics_targets(result["robust"], conditions)
        result["robust_perturbations"] = {"runs": s.robust_runs, "speed_spread_pct": 100 * robust.SPEED_SPREAD,
                                          "start_spread_m": robust.START_SPREAD_M,
                                          "estimator_seeds": "seed x 1000 + run index"}
    result["targets"] = _targets(result)
    result["wall_s"] = time.perf_counter() - t_start

    write_atomic(out / "runs.csv", runs.to_csv(index=False, float_format="%.6g"))
    write_atomic(out / "estimator_comparison.csv",
                 comparison.table().to_csv(index=False, float_format="%.6g"))
    result["compensation_settings"] = compensation
    for name, table in (("regime.csv", regime), ("robust.csv", robust_rows), ("mpc_tuning.csv", tuning_table),
                        ("compensation_tuning.csv", compensation_table),
                        ("loop_gain.csv", pd.concat(gains, ignore_index=True) if gains else pd.DataFrame())):
        if not table.empty:
            write_atomic(out / name, table.to_csv(index=False, float_format="%.6g"))
    if "robust" in result:
        write_atomic(out / "readme_table.md", _settings_line(result.get("mpc_settings", {})) + " "
                     + _compensation_line(compensation) + "\n\n"
                     + robust.markdown_table(result["robust"], conditions) + "\n")
        write_atomic(out / "gap_table.md", robust.gap_table(result["robust"], conditions) + "\n")
    if sweep_rows:
        write_atomic(out / "kp_sweep.csv", pd.DataFrame(sweep_rows).to_csv(index=False, float_format="%.6g"))
    write_json(out / "paper_comparison.json", result)
    figure_files: list[str] = []
    if s.figures:
        from predcomp.experiments.figures import draw_all

        say("figures")
        figure_files = draw_all(out, [(prefix, sc.name) for prefix, sc in tests.items()])
    report = markdown(result, comparison.rows, runs, sweep_rows, estimation_rows, figure_files, regime, conditions)
    if not tuning_table.empty:
        from predcomp.control.mpc import MpcConfig

        defaults = {k: getattr(MpcConfig(), k) for k in tuning.GRID}
        report += "\n".join(tuning.markdown(tuning_table, chosen, defaults)) + "\n"
    if not compensation_table.empty:
        report += "\n".join(tuning.compensation_markdown(compensation_table, compensation)) + "\n"
    write_atomic(out / "paper_comparison.md", report)
    return result


def _settings_line(settings: dict[str, dict]) -> str:
    """The MPC settings the runs used, one sentence (`tests/test_reproduce.py` reads it back)."""
    def text(family: str) -> str:
        return ", ".join(f"{k} = {v:g}" for k, v in settings.get(family, {}).items())
    return (f"MPC settings (tuned on the training runs): `mpc` and every compensated stack {text('mpc')}; "
            f"`mpc-ideal` {text('mpc')}. `{dynamics.STACK}` and its ceiling `{tuning.CEILING}` "
            f"{text(dynamics.STACK) or text('mpc')}: a ceiling shares the weights and horizons of what it "
            f"bounds (the tuning's own choice for `mpc-ideal`: {text('mpc-ideal') or 'its defaults'}).")


def _compensation_line(compensation: dict | None) -> str:
    """The compensator settings the runs used, one sentence (`tests/test_reproduce.py` reads it back)."""
    if not compensation:
        return ""
    keys = ("kp_scale", "injection_gain", "gate_onset", "injection_gate_onset", "limit_rad")
    return ("Compensation (selected on the training DLCs with the true error): "
            + ", ".join(f"{k} = {compensation[k]:g}" for k in keys if compensation.get(k) is not None) + ".")


def _robust(s: ReproduceSettings, training: list[Scenario], default_tables: dict,
            say, with_spec, for_controller, family: dict | None = None) -> tuple[pd.DataFrame, tuple, dict]:
    """The perturbed runs of every robust condition; other vehicles get their own training
    tables (the MPC alone, then the residual stack's DAgger and the learned-dynamics stack's
    residual, with its own MPC settings and gain, `_vehicle_dynamics`). Returns the rows, the
    conditions and per other vehicle the stack's MPC settings and gain."""
    from predcomp.vehicle.vehicles import DEFAULT_PRESET

    conditions = robust.default_conditions() if s.robust_conditions is None else tuple(s.robust_conditions)
    if not conditions:
        return pd.DataFrame(), conditions, {}
    tables = {DEFAULT_PRESET: default_tables}
    families: dict[str, dict] = {}
    for name in sorted({c.vehicle for c in conditions if c.vehicle and c.vehicle != DEFAULT_PRESET}):
        say(f"collect: {len(training)} training scenarios with mpc on {name}")
        on_vehicle = [robust.on_vehicle(sc, name) for sc in training]
        paper, _ = collect(on_vehicle)
        aggregated, _, _ = residual.dagger(on_vehicle, paper, s.train, progress=say)
        model, families[name] = _vehicle_dynamics(on_vehicle, s.train.seed, say, family, s.workers)
        tables[name] = {"paper": paper, "residual": aggregated, "dynamics": model}
    runs = robust.perturbations(s.robust_runs, s.train.seed)
    rows = robust.run_conditions(conditions, tables, s.train, runs, s.workers, say,
                                 adjust=lambda sc, ctrl: for_controller(with_spec(sc), ctrl,
                                                                        families.get(sc.ego.vehicle)))
    by_vehicle = {n: {"mpc_settings": families[n], "gain": tables[n]["dynamics"].gain} for n in families}
    return rows, conditions, by_vehicle


def _dynamics(training: list[Scenario], seed: int, say, family: dict | None):
    """The learned-dynamics stack's residual on these training runs, its gain selected at its MPC
    settings ``family`` (`predcomp.experiments.dynamics`: dithered data, DAgger, the gain with
    zero among the candidates)."""
    model, _ = dynamics.train(training, seed, progress=say, family=family)
    return dynamics.select_gain(training, model, progress=say, family=family)[0]


def _vehicle_dynamics(training: list[Scenario], seed: int, say, family: dict | None, workers: int):
    """On another vehicle's training runs: the residual (its DAgger at the default vehicle's
    stack settings ``family``), then the stack's own MPC settings tuned there as `predcomp tune`
    tunes them on the default vehicle (`mpc`'s when no setting leaves every run at least as
    good as `mpc`; then gain 0 is `mpc` itself), then its gain at those settings. Another car
    needs other settings: the default sedan's may leave no harmless gain, and gain 0 at them
    is not `mpc`. Returns the model and the settings ({}: `mpc`'s)."""
    model, _ = dynamics.train(training, seed, progress=say, family=family)
    own = tuning.choose_mpc(dynamics.tune_family(training, model, workers, progress=say))[dynamics.STACK]
    say(f"dynamics: on this vehicle the stack takes {', '.join(f'{k} = {v:g}' for k, v in own.items()) or 'mpc settings'}")
    return dynamics.select_gain(training, model, progress=say, family=own)[0], own


def _with_kp_multiple(sc: Scenario, multiple: float) -> Scenario:
    """The scenario with Kp = multiple x the model gain (done through a negative-free
    spec: the stack multiplies the model gain when kp is None, so set kp per speed)."""
    from predcomp.control.compensator import model_gain
    from predcomp.vehicle.bicycle import apply_mismatch
    from predcomp.vehicle.vehicles import bicycle_params

    model = apply_mismatch(bicycle_params(sc.ego.vehicle_params), sc.mismatch)
    kp = multiple * model_gain(model, sc.ego.speed_mps, sc.control_period_s)
    return dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, kp=kp))


def _targets(r: dict) -> dict:
    """Which of the issue's targets were reached (measured values beside them)."""
    def best(prefix: str, what: str) -> float:
        vals = [r.get(f"{prefix}{what}_reduction_pct"), r.get(f"{prefix}{what}_reduction_model_pct")]
        vals = [v for v in vals if v is not None and math.isfinite(v)]
        return max(vals) if vals else math.nan

    half_rms, half_max = best("half_", "rms"), best("half_", "max")
    elm_pair = (r.get("half_rms_reduction_pct", math.nan), r.get("half_max_reduction_pct", math.nan))
    mod_pair = (r.get("half_rms_reduction_model_pct", math.nan), r.get("half_max_reduction_model_pct", math.nan))
    half_ok = any(min(p) >= 40.0 for p in (elm_pair, mod_pair) if all(math.isfinite(v) for v in p))
    return {
        "half_dlc_rms_and_max_minus_40pct": {"reached": half_ok, "best_rms_pct": half_rms,
                                             "best_max_pct": half_max},
        "paper_dlc_rms_minus_25pct_stable": {
            "reached": bool(best("", "rms") >= 25.0 and r.get("all_stable", False)),
            "best_rms_pct": best("", "rms"), "all_controllers_stable": r.get("all_stable")},
        "elm_random_r2_ge_0.95_and_rmse_below_bp": {
            "reached": bool(r.get("elm_test_r2", 0) >= 0.95
                            and r.get("elm_test_rmse_m", math.inf) < r.get("bp_test_rmse_m", -math.inf)),
            "elm_test_r2": r.get("elm_test_r2"), "elm_test_rmse_m": r.get("elm_test_rmse_m"),
            "bp_test_rmse_m": r.get("bp_test_rmse_m")},
        "elm_train_100x_faster_than_bp": {
            "reached": bool(r["bp_train_s"] >= 100.0 * r["elm55_train_s"]),
            "speedup_same_size_55": r["bp_train_s"] / r["elm55_train_s"] if r["elm55_train_s"] > 0 else math.inf,
            "speedup_selected_elm": r["bp_train_s"] / r["elm_train_s"] if r["elm_train_s"] > 0 else math.inf},
    }


def _f(v, fmt: str = ".3f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, fmt)


def markdown(r: dict, comparison_rows: list[dict], runs: pd.DataFrame, sweep_rows: list[dict],
             estimation_rows: list[dict], figures: list[str], regime: pd.DataFrame | None = None,
             conditions: tuple = ()) -> str:
    """The human report: paper vs ours, estimator table, closed-loop table, the perturbed
    conditions, regime map, sweep, figures."""
    lines = ["# Paper reproduction: Jiang et al., learned predictive-error compensation", "",
             "Measured by `predcomp reproduce`. Training data: the mismatched MPC alone on "
             f"the shipped training scenarios ({r['n_train_runs']} runs, {r['n_train_samples']} samples; "
             f"the paper: {PAPER['n_samples']} samples). Test runs: the two 75 km/h DLC scenarios, "
             "never used for training, hyper-parameter choice or gain tuning.", "",
             "## Paper vs ours (paper DLC at 75 km/h, and the half-amplitude variant)", "",
             "| quantity | paper | ours: paper DLC | ours: half DLC |", "|---|---|---|---|",
             f"| lateral error at X = 80 m, MPC (m) | – | {_f(r.get('lat_err_x80_mpc_m'))} | "
             f"{_f(r.get('half_lat_err_x80_mpc_m'))} |",
             f"| lateral error at X = 80 m, MPC + ELM (m) | – | {_f(r.get('lat_err_x80_elm_m'))} | "
             f"{_f(r.get('half_lat_err_x80_elm_m'))} |",
             f"| reduction of \\|e\\| at X = 80 m | 0.15 m, ≈ 30 % | {_f(r.get('x80_reduction_pct'), '.1f')} % | "
             f"{_f(r.get('half_x80_reduction_pct'), '.1f')} % |",
             f"| RMS lateral error over the manoeuvre, MPC → MPC + ELM (m) | not given | "
             f"{_f(r.get('rms_lat_err_mpc_m'))} → {_f(r.get('rms_lat_err_elm_m'))} "
             f"({_f(r.get('rms_reduction_pct'), '.1f')} %) | {_f(r.get('half_rms_lat_err_mpc_m'))} → "
             f"{_f(r.get('half_rms_lat_err_elm_m'))} ({_f(r.get('half_rms_reduction_pct'), '.1f')} %) |",
             f"| max lateral error reduction, MPC + ELM | not given | {_f(r.get('max_reduction_pct'), '.1f')} % | "
             f"{_f(r.get('half_max_reduction_pct'), '.1f')} % |",
             f"| RMS / max reduction, MPC + ELM injection | (not in the paper) | "
             f"{_f(r.get('rms_reduction_model_pct'), '.1f')} % / {_f(r.get('max_reduction_model_pct'), '.1f')} % | "
             f"{_f(r.get('half_rms_reduction_model_pct'), '.1f')} % / "
             f"{_f(r.get('half_max_reduction_model_pct'), '.1f')} % |",
             f"| RMS reduction with the true error (oracle): feedforward / injection | (not in the paper) | "
             f"{_f(r.get('rms_reduction_oracle_pct'), '.1f')} % / {_f(r.get('rms_reduction_oracle_model_pct'), '.1f')} % | "
             f"{_f(r.get('half_rms_reduction_oracle_pct'), '.1f')} % / "
             f"{_f(r.get('half_rms_reduction_oracle_model_pct'), '.1f')} % |",
             f"| peak steering MPC → MPC + ELM (rad) | reduced | {_f(r.get('peak_steer_mpc_rad'), '.4f')} → "
             f"{_f(r.get('peak_steer_elm_rad'), '.4f')} | {_f(r.get('half_peak_steer_mpc_rad'), '.4f')} → "
             f"{_f(r.get('half_peak_steer_elm_rad'), '.4f')} |",
             f"| ELM estimation R² on the test run (MPC-only data, Fig. 5) | \"well-fit\" | "
             f"{_f(r.get('elm_runwise_r2'))} | {_f(r.get('half_elm_runwise_r2'))} |",
             f"| BP estimation R² on the test run | worse than ELM | {_f(r.get('bp_runwise_r2'))} | "
             f"{_f(r.get('half_bp_runwise_r2'))} |",
             f"| linear estimation R² on the test run | (not in the paper) | {_f(r.get('linear_runwise_r2'))} | "
             f"{_f(r.get('half_linear_runwise_r2'))} |", "",
             "The lateral error at X = 80 m and the peak steering are the paper's two figures; "
             "they are reported but are not targets (a wrong-sign gain can improve both while RMS "
             "and max get worse). RMS and max are over the manoeuvre (X from 0 to the end of the DLC).",
             "",
             "The predictive error e is `actual − exact one-step solution of the MPC's linearised model` "
             "(`controllers.model_one_step`), not `actual − the QP's Euler step`: the Euler step's lateral error "
             "is its own truncation 0.5·T²·a_y, as large with the plant's true parameters. Std of the lateral "
             f"one-step error on the half DLC: MPC {_f(1e3 * r.get('half_pred_err_lat_std_mpc_m', math.nan), '.2f')} mm, "
             f"MPC with the true parameters {_f(1e3 * r.get('half_pred_err_lat_std_mpc_ideal_m', math.nan), '.2f')} mm; "
             f"of the yaw-rate error {_f(r.get('half_pred_err_yaw_rate_std_mpc_radps'), '.4f')} vs "
             f"{_f(r.get('half_pred_err_yaw_rate_std_mpc_ideal_radps'), '.4f')} rad/s. Compensator settings "
             f"(chosen with the oracle on training and validation manoeuvres, not the test runs): "
             f"{', '.join(f'{k} = {v}' for k, v in SELECTED.items())}; slip gates in `predcomp.control.compensator`.",
             "", "## Targets", "", "| target | reached | measured |", "|---|---|---|"]
    for name, t in r["targets"].items():
        measured = ", ".join(f"{k} = {_f(v, '.3g') if isinstance(v, float) else v}"
                             for k, v in t.items() if k != "reached")
        lines.append(f"| {name} | {'yes' if t['reached'] else '**no**'} | {measured} |")
    lines += ["", "## Estimators (training data, both splits)", "",
              f"Feature set `{r['feature_set']}`; target: one-step lateral predictive error "
              f"`pred_err_lat_m`; ELM hidden nodes chosen on validation: {r['elm_hidden_nodes']} "
              f"(C = {r['elm_c']:g}); train time = the final fit only (BP: {r['bp_train_s']:.2f} s with 55 "
              f"hidden nodes and early stopping; ELM with the same 55 nodes: {1e3 * r['elm55_train_s']:.1f} ms, "
              f"selected ELM: {1e3 * r['elm_train_s']:.1f} ms).", "",
              format_table(comparison_rows), "",
              "Estimation on the two test runs (models fitted on all training runs):", "",
              "| variant | estimator | RMSE (mm) | MAE (mm) | R² |", "|---|---|---|---|---|"]
    for e in estimation_rows:
        lines.append(f"| {e['variant'].rstrip('_')} | {e['kind']} | {1e3 * e['rmse']:.3f} | "
                     f"{1e3 * e['mae']:.3f} | {e['r2']:.3f} |")
    if any(k.startswith("other_road_") for k in r):
        lines += ["", "Another road (motorway curve, never in training), R² of the lateral error:", "",
                  "| estimator | paper features (global X, Y, heading) | invariant features |",
                  "|---|---|---|"]
        for kind in ("elm", "linear"):
            lines.append(f"| {kind} | {_f(r.get(f'other_road_{kind}_paper_r2'))} | "
                         f"{_f(r.get(f'other_road_{kind}_invariant_r2'))} |")
    lines += ["", "## Closed loop (75 km/h test runs)", "",
              "| variant | controller | status | stable | RMS e_y (m) | max \\|e_y\\| (m) | e_y at X = 80 m (m) "
              "| peak steer (rad) | faded steps (envelope or slip gate) |", "|---|---|---|---|---|---|---|---|---|"]
    for _, row in runs.iterrows():
        lines.append(f"| {row['variant'].rstrip('_')} | {row['controller']} | {row['status']} | "
                     f"{'yes' if row['stable'] else 'no'} | {row['rms_lat_err_m']:.4f} | "
                     f"{row['max_abs_lat_err_m']:.4f} | {_f(row['lat_err_x80_m'], '+.4f')} | "
                     f"{row['peak_steer_rad']:.4f} | {row['gated_steps']} |")
    if any(k.endswith("loop_gain") for k in r):
        lines += ["", "## Loop gain of the feedforward on steering (`mpc+elm`, test runs)", "",
                  "Kp·∂e/∂δ × fade weight per step (`predcomp.experiments.loop_gain`), medians by lateral acceleration: "
                  "positive is positive feedback. The true error's (what a perfect estimator feeds back) and "
                  "the estimator's own (0 for features without the steering angle).", "",
                  "| run | \\|a_y\\| band (g) | steps | true error: median | max | estimator: median |",
                  "|---|---|---|---|---|---|"]
        for prefix in ("", "half_"):
            for b in r.get(f"{prefix}loop_gain", []):
                lines.append(f"| {prefix.rstrip('_') or 'paper'} | {b['band_g']} | {b['steps']} | "
                             f"{_f(b['loop_gain_true_median'])} | {_f(b['loop_gain_true_max'])} | "
                             f"{_f(b['loop_gain_estimator_median'])} |")
    if "robust" in r:
        pert = r["robust_perturbations"]
        lines += ["", "## Results that hold: medians over perturbed runs", "",
                  f"Each condition run {pert['runs']} times: speed within ±{pert['speed_spread_pct']:g} %, start "
                  f"position within ±{pert['start_spread_m']:g} m, estimators retrained with another seed "
                  "(the same perturbations for every controller: reductions are paired). Cells: median RMS "
                  "reduction against the MPC alone [10th, 90th percentile], + = better; every run counts, "
                  "unstable ones with their error. All stacks in `paper_comparison.json` → `robust`.", "",
                  robust.markdown_table(r["robust"], conditions,
                                        ("mpc-ideal", "mpc-true", "mpc+elm", "mpc+bp", "mpc+linear",
                                         "mpc+elm-model", "mpc+linear-model", "mpc+elm-residual",
                                         "mpc+elm-dynamics", "mpc+oracle", "mpc+oracle-model")),
                  "", "| target (medians) | reached | measured |", "|---|---|---|"]
        for name, t in r["robust_targets"].items():
            measured = ", ".join(f"{k} = {_f(v, '.3g') if isinstance(v, float) else v}"
                                 for k, v in t.items() if k != "reached")
            lines.append(f"| {name} | {'yes' if t['reached'] else '**no**'} | {measured} |")
    if regime is not None:
        lines += regime_markdown(regime)
    if sweep_rows:
        lines += ["", "## Feedforward gain sweep (training scenario, not a test run)", "",
                  "Kp = multiple × the model-derived gain −2/(T²·G_ay); limit as configured.", "",
                  "| Kp multiple | controller | RMS e_y (m) | max \\|e_y\\| (m) | stable |", "|---|---|---|---|---|"]
        for w in sweep_rows:
            lines.append(f"| {w['kp_multiple']:+g} | {w['controller']} | {w['rms_lat_err_m']:.4f} | "
                         f"{w['max_abs_lat_err_m']:.4f} | {'yes' if w['stable'] else 'no'} |")
    if figures:
        lines += ["", "## Figures (paper Fig. 5-8 equivalents)", ""]
        lines += [f"![{Path(f).stem}]({f})" for f in figures]
    lines += ["", f"Wall time of the reproduction: {r['wall_s']:.0f} s.", ""]
    return "\n".join(lines)


def _clean(value):
    """JSON-able copy: numpy scalars to Python, NaN -> None, ±inf -> "inf"/"-inf"."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def write_json(path: Path, data: dict) -> None:
    """Strict JSON (NaN -> null) written atomically."""
    write_atomic(Path(path), json.dumps(_clean(data), indent=2, allow_nan=False) + "\n")


def read_data(path: str | Path) -> pd.DataFrame:
    """A table written by ``predcomp collect``.

    Raises
    ------
    UsageError
        If the file is missing, unreadable or lacks the run / target columns.
    """
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"data file not found: {path} (write one with `predcomp collect`)")
    try:
        table = pd.read_csv(path)
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise UsageError(f"{path}: not a readable CSV ({exc})") from None
    missing = [c for c in ("run", *TARGETS) if c not in table.columns]
    if missing:
        raise UsageError(f"{path}: lacks column(s) {', '.join(missing)}; is it a "
                         "`predcomp collect` file?")
    return table


def train_files(data: str | Path, out: str | Path, settings: TrainSettings) -> tuple[str, list[Path], dict]:
    """``predcomp train``: compare on both splits, fit the final models, write them.

    Writes ``out`` (the ELM), ``<stem>-bp.npz``, ``<stem>-linear.npz`` and
    ``<stem>-comparison.md`` / ``.csv`` beside it.

    Returns
    -------
    table_markdown, files_written, final_choices
    """
    from predcomp.learning.estimators import save_model

    out = Path(out)
    if out.suffix != ".npz":
        raise UsageError(f"--out {out}: the model file must end in .npz")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: folder {out.parent} does not exist")
    table = read_data(data)
    comparison = compare(table, settings)
    fitted = fit_final(table, settings)
    stem = out.with_suffix("")
    written = [save_model(out, fitted["elm"].model),
               save_model(Path(f"{stem}-bp.npz"), fitted["bp"].model),
               save_model(Path(f"{stem}-linear.npz"), fitted["linear"].model)]
    md = format_table(comparison.rows)
    header = (f"Estimator comparison on {data}: {comparison.n_rows} rows from {comparison.n_runs} runs "
              f"({comparison.dropped} dropped: non-finite), feature set `{settings.feature_set}`, "
              f"seed {settings.seed}; whole-run test runs: {', '.join(comparison.test_runs) or '–'}.\n\n")
    write_atomic(Path(f"{stem}-comparison.md"), header + md + "\n")
    write_atomic(Path(f"{stem}-comparison.csv"), comparison.table().to_csv(index=False, float_format="%.6g"))
    written += [Path(f"{stem}-comparison.md"), Path(f"{stem}-comparison.csv")]
    return header + md, written, {k: f.choices for k, f in fitted.items()}
