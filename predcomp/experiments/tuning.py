"""A fair baseline: the MPC's weights and horizon tuned on the training manoeuvres only.

This module owns the tuning procedures of the reproduction, all on training
scenarios only. First the baselines: every combination of `GRID` (steering-rate
weight and prediction horizon) runs on every training scenario, once for the
mismatched MPC (``mpc``, the model the compensated stacks build on) and once for
the MPC with the plant's own parameters (``mpc-ideal``); each is given the
combination with the smallest geometric mean of the RMS lateral error over the
training runs (every run weighs the same: a plain mean is ruled by the
full-amplitude DLCs, whose errors are ten times the others') among those that kept
every run stable. The test conditions are never run here. `tune` returns the table of every combination and
the choice; `predcomp.experiments.reproduce` applies the choice to every run of that controller
family (the compensated stacks share the mismatched MPC's). Then the compensation
for that tuned MPC (`select_compensation`): the feedforward gain as a multiple of
the model-derived gain and the injection gain, then each one's slip gate onset,
each chosen with the true error (oracle: the ceiling of each structure, free of
estimation error) on the training double lane changes, by the smallest mean RMS
lateral error.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pandas as pd

from predcomp.experiments.runs import setting_grid, with_mpc
from predcomp.scenario import Scenario

#: The weights searched: steering-rate weight (1/rad^2 per step), horizon and control horizon
#: (steps; a control horizon longer than the horizon is the horizon: every predicted input
#: free, no move blocking); the lateral / heading weights stay at their defaults (only the
#: ratios matter).
GRID: dict[str, tuple] = {"r_steer_rate": (50.0, 100.0, 200.0, 400.0, 800.0, 1600.0, 3200.0, 6400.0),
                          "horizon_steps": (15, 25, 35, 50), "control_horizon_steps": (10, 50)}
FAMILIES = ("mpc", "mpc-ideal")
#: The true-model ceiling: it runs at the learned-dynamics stack's settings.
CEILING = "mpc-true"
#: Compensation settings searched (`select_compensation`), none of them 0: the stacks stay
#: what they are (the paper's u = u_m + Kp e_hat with a gain), only their gains are chosen.
KP_SCALES = (0.125, 0.25, 0.5, 1.0, 2.0)
INJECTION_GAINS = (0.25, 0.5, 0.75, 1.0)
#: Slip gate onsets searched, in units of the envelope's slip limit (`predcomp.control.compensator`).
GATE_ONSETS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)


def tune(training: list[Scenario], workers: int = 2, grid: dict[str, tuple] | None = None,
         progress: Callable[[str], None] | None = None) -> tuple[pd.DataFrame, dict[str, dict]]:
    """Run the grid on the training scenarios for both families.

    Returns
    -------
    table, chosen
        One row per (family, combination): its settings, mean and max RMS lateral error
        over the training runs, unstable runs; and per family the chosen overrides.
    """
    from predcomp.experiments.robust import map_tasks, run_task

    say = progress or (lambda line: None)
    g = grid or GRID
    keys = list(g)
    combos = setting_grid(g)
    tasks = [(f"{family}|{i}", j, family, with_mpc(sc, combo), None)
             for family in FAMILIES for i, combo in enumerate(combos) for j, sc in enumerate(training)]
    tasks.sort(key=lambda t: -t[3].duration_s)
    say(f"tune: {len(combos)} MPC settings x {len(training)} training runs x {len(FAMILIES)} models")
    rows = pd.DataFrame(map_tasks(run_task, tasks, workers, say, "tune"))
    out = []
    for family in FAMILIES:
        for i, combo in enumerate(combos):
            part = rows[rows["condition"] == f"{family}|{i}"]
            unstable = int((~part["stable"].astype(bool)).sum())
            rms = part["rms_lat_err_m"].to_numpy(dtype=float)
            gmean = float(np.exp(np.mean(np.log(np.maximum(rms, 1e-9)))))
            out.append({"family": family, **combo, "gmean_rms_lat_err_m": gmean,
                        "mean_rms_lat_err_m": float(rms.mean()), "max_rms_lat_err_m": float(rms.max()),
                        "unstable_runs": unstable})
    table = pd.DataFrame(out)
    return table, choose_mpc(table, keys)


def choose_mpc(table: pd.DataFrame, keys: list[str] | None = None) -> dict[str, dict]:
    """Per family of ``table`` (`tune`'s and `predcomp.experiments.dynamics.tune_family`'s rows),
    the setting with the smallest geometric mean RMS among those with no unstable run and no
    run worse than ``mpc`` (``worse_runs``, where the table has it), the first of equals in
    the table's order. The learned-dynamics stack with no such setting takes ``mpc``'s, and
    its ceiling ``mpc-true`` always takes the stack's: only the model differs."""
    from predcomp.experiments.dynamics import STACK

    keys = keys or list(GRID)
    chosen: dict[str, dict] = {}
    for family in dict.fromkeys([*FAMILIES, *table["family"]]):
        best, best_cost = None, math.inf
        part = table[table["family"] == family]
        harmless = part["worse_runs"].fillna(0) == 0 if "worse_runs" in part else pd.Series(True, part.index)
        searched = [k for k in keys if k in part and part[k].notna().all()]  # a grid may search fewer keys
        for i in range(len(part)):
            cost = float(part["gmean_rms_lat_err_m"].iloc[i])
            if int(part["unstable_runs"].iloc[i]) == 0 and harmless.iloc[i] and cost < best_cost:
                best = {k: (int(part[k].iloc[i]) if k.endswith("_steps") else float(part[k].iloc[i]))
                        for k in searched}
                best_cost = cost
        chosen[family] = best or {}
    if STACK in chosen:
        chosen[STACK] = chosen[STACK] or dict(chosen.get("mpc", {}))
        chosen[CEILING] = dict(chosen[STACK])
    return chosen


def choose_compensation(table: pd.DataFrame) -> dict:
    """Per compensation setting, the value of ``table`` (`select_compensation`'s) with the
    smallest mean RMS among those with no unstable run."""
    chosen: dict = {}
    for key in dict.fromkeys(table["setting"]) if not table.empty else ():
        ok = table[(table["setting"] == key) & (table["unstable_runs"] == 0)]
        if not ok.empty:
            chosen[key] = float(ok.loc[ok["mean_rms_lat_err_m"].idxmin(), "value"])
    return chosen


def settings_from(mpc_chosen: dict[str, dict], compensation: dict, limit_rad: float | None = None):
    """The `predcomp.control.settings.ControllerSettings` of a tuning: each family's MPC
    choice, and per compensated stack the chosen keys of its mode (feedforward: ``kp_scale``,
    ``gate_onset`` and the feedforward ``limit_rad``; injection: ``injection_gain``,
    ``injection_gate_onset``)."""
    from predcomp.control.controllers import COMPENSATED
    from predcomp.control.settings import MODE_KEYS, ControllerSettings

    values = dict(compensation)
    if limit_rad is not None:
        values.setdefault("limit_rad", float(limit_rad))
    stacks = {name: {k: values[k] for k in MODE_KEYS[mode] if k in values}
              for name, (_, mode) in COMPENSATED.items()}
    # the mismatched MPC's family (`mpc-ideal` shares it, so that only the model differs: tuned
    # on its own it bounds nothing, and its own choice stays in the tuning table), and the
    # learned-dynamics stack's with its ceiling `mpc-true`
    families = {f: {k: (int(v) if k.endswith("_steps") else float(v)) for k, v in c.items()}
                for f, c in mpc_chosen.items() if c and f != "mpc-ideal"}
    return ControllerSettings.build(families, {n: v for n, v in stacks.items() if v})


def tune_settings(training: list[Scenario], workers: int = 2, grid: dict[str, tuple] | None = None,
                  progress: Callable[[str], None] | None = None) -> tuple[object, pd.DataFrame, pd.DataFrame]:
    """`predcomp tune`: the baselines (`tune`), then the compensation for the tuned MPC
    (`select_compensation`), then the learned-dynamics stack's own MPC settings at gain 1 with
    a residual trained at the tuned MPC's (`predcomp.experiments.dynamics.tune_family`), as
    settings.

    The training scenarios run with their own values only (no settings file in force), so
    the grid's values are what runs.

    Returns
    -------
    settings, mpc_table, compensation_table
    """
    from predcomp.control.compensator import DEFAULT_LIMIT_RAD

    from predcomp.experiments import dynamics

    training = [dataclasses.replace(sc, settings=None) for sc in training]
    mpc_table, mpc_chosen = tune(training, workers, grid, progress)
    tuned = [with_mpc(sc, mpc_chosen.get("mpc", {})) for sc in training]
    comp_table, compensation = select_compensation(tuned, workers, progress)
    model, _ = dynamics.train(tuned, progress=progress)
    family_grid = None if grid is None else {k: v for k, v in grid.items() if k in dynamics.FAMILY_GRID}
    mpc_table = pd.concat([mpc_table, dynamics.tune_family(tuned, model, workers, family_grid, progress)],
                          ignore_index=True)
    return settings_from(choose_mpc(mpc_table), compensation, DEFAULT_LIMIT_RAD), mpc_table, comp_table


def markdown(table: pd.DataFrame, chosen: dict[str, dict], defaults: dict) -> list[str]:
    """The tuning table: mean RMS over the training runs per setting, the choice marked."""
    keys = [k for k in GRID if k in table]
    lines = ["", "## Baseline tuning (training manoeuvres only)", "",
             "Every setting on every training run; each family takes the smallest geometric mean of "
             "the runs' RMS lateral error among the settings with no unstable run (the learned-dynamics "
             "stack, at gain 1: and no run worse than `mpc`; `mpc-true` takes its setting). Defaults before "
             f"tuning: {', '.join(f'{k} = {defaults[k]:g}' for k in keys)}.", "",
             "| family | " + " | ".join(keys) + " | geometric mean RMS (m) | mean RMS (m) | max RMS (m) | "
             "unstable | worse than `mpc` | chosen |", "|---|" + "---|" * (len(keys) + 6)]
    for _, r in table.iterrows():
        mark = "**yes**" if all(chosen.get(r["family"], {}).get(k) == r[k] for k in keys if pd.notna(r[k])) else ""
        worse = "" if pd.isna(r.get("worse_runs", math.nan)) else f"{int(r['worse_runs'])}"
        lines.append(f"| {r['family']} | " + " | ".join(f"{r[k]:g}" for k in keys)
                     + f" | {r['gmean_rms_lat_err_m']:.4f} | {r['mean_rms_lat_err_m']:.4f} | "
                     f"{r['max_rms_lat_err_m']:.4f} | {r['unstable_runs']} | {worse} | {mark} |")
    return lines


def select_compensation(training: list[Scenario], workers: int = 2,
                        progress: Callable[[str], None] | None = None) -> tuple[pd.DataFrame, dict]:
    """Feedforward ``kp_scale`` and ``gate_onset`` (with ``mpc+oracle``), injection
    ``injection_gain`` and ``injection_gate_onset`` (with ``mpc+oracle-model``) on the
    training double lane changes: first the gains under the default gates, then each
    gate's onset under the chosen gains.

    Returns
    -------
    table, chosen
        One row per (setting, value): mean RMS lateral error over the training DLCs and
        unstable runs; the chosen ``{"kp_scale": .., "injection_gain": .., ...}``.
    """
    from predcomp.experiments.robust import map_tasks, run_task

    say = progress or (lambda line: None)
    dlcs = [sc for sc in training if sc.reference.maneuver == "double_lane_change"]
    if not dlcs:
        return pd.DataFrame(), {}
    stages = ([("kp_scale", v, "mpc+oracle") for v in KP_SCALES]
              + [("injection_gain", v, "mpc+oracle-model") for v in INJECTION_GAINS],
              [("gate_onset", v, "mpc+oracle") for v in GATE_ONSETS]
              + [("injection_gate_onset", v, "mpc+oracle-model") for v in GATE_ONSETS])
    chosen: dict = {}
    tables = []
    for grid in stages:
        tasks = [(f"{key}|{value:g}", j, ctrl,
                  dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, **chosen, **{key: value})),
                  None)
                 for key, value, ctrl in grid for j, sc in enumerate(dlcs)]
        say(f"tune: compensation, {len(grid)} settings x {len(dlcs)} training DLCs (oracle)")
        rows = pd.DataFrame(map_tasks(run_task, tasks, workers, say, "tune compensation"))
        out = []
        for key, value, ctrl in grid:
            part = rows[rows["condition"] == f"{key}|{value:g}"]
            out.append({"setting": key, "value": value, "controller": ctrl,
                        "mean_rms_lat_err_m": float(part["rms_lat_err_m"].mean()),
                        "unstable_runs": int((~part["stable"].astype(bool)).sum())})
        table = pd.DataFrame(out)
        chosen.update(choose_compensation(table))
        tables.append(table)
    return pd.concat(tables, ignore_index=True), chosen


def compensation_markdown(table: pd.DataFrame, chosen: dict) -> list[str]:
    """The compensation selection as a table (training DLCs, oracle)."""
    lines = ["", "## Compensation settings for the tuned MPC (training DLCs, true error)", "",
             "| setting | value | controller | mean RMS (m) | unstable | chosen |", "|---|---|---|---|---|---|"]
    for _, r in table.iterrows():
        mark = "**yes**" if chosen.get(r["setting"]) == r["value"] else ""
        lines.append(f"| {r['setting']} | {r['value']:g} | {r['controller']} | {r['mean_rms_lat_err_m']:.4f} | "
                     f"{r['unstable_runs']} | {mark} |")
    return lines


def settings_text(mpc_table: pd.DataFrame, compensation_table: pd.DataFrame, training: str,
                  command: str) -> str:
    """The settings file a tuning writes, from its two tables (as `write_tuned` records them):
    the choices (`choose_mpc`, `choose_compensation`) serialised with a header naming the
    command and the training scenarios."""
    from predcomp.control.compensator import DEFAULT_LIMIT_RAD
    from predcomp.control.settings import dumps

    settings = settings_from(choose_mpc(mpc_table), choose_compensation(compensation_table), DEFAULT_LIMIT_RAD)
    header = ["Controller settings chosen on the training scenarios only (`predcomp tune`).",
              "families: the MPC's weights and horizon (`mpc`: the mismatched MPC, every stack built on",
              "it, and the ceilings mpc-ideal and mpc-true, which share them so that only the model",
              "differs; mpc-ideal's own tuning is in the table beside this file). stacks: each",
              "compensated stack's gains and slip-gate onsets, selected with the true error on the",
              "training double lane changes.",
              "Regenerate with the command below; the tables it chose from are beside this file."]
    return dumps(settings, header, {"written_by": command, "training": training})


def write_tuned(out, training: list[Scenario], training_label: str, workers: int = 2,
                progress: Callable[[str], None] | None = None) -> list:
    """`predcomp tune`: tune on ``training``, write the settings file ``out`` and the tables
    it chose from beside it (``<stem>-mpc_tuning.csv``, ``<stem>-compensation_tuning.csv``).

    Returns
    -------
    list of Path
        The files written (the tables first, the settings file last).
    """
    import io
    from pathlib import Path

    from predcomp.experiments.results import write_atomic

    out = Path(out)
    _, mpc_table, comp_table = tune_settings(training, workers, progress=progress)
    stem = out.with_suffix("")
    texts = {Path(f"{stem}-mpc_tuning.csv"): mpc_table.to_csv(index=False, float_format="%.6g"),
             Path(f"{stem}-compensation_tuning.csv"): comp_table.to_csv(index=False, float_format="%.6g")}
    for path, text in texts.items():
        write_atomic(path, text)
    # the choice from the tables as recorded, so the file is reproducible from them
    recorded = [pd.read_csv(io.StringIO(text)) for text in texts.values()]
    command = f"predcomp tune --out {out.as_posix()} --training {training_label}"
    write_atomic(out, settings_text(*recorded, training_label, command))
    return [*texts, out]
