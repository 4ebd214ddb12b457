"""The learned-dynamics stack's model: excited data on the training runs, DAgger, and its gain.

``mpc+elm-dynamics`` (`predcomp.control.learned_dynamics`) predicts with the MPC's Euler step
plus a learned residual of the lateral rows. This module owns how that residual is trained,
on training scenarios only:

- data: every training scenario run with a PRBS steering dither on the MPC's command
  (``mpc+prbs``: ±0.75°, held 0.2-0.5 s), so the residual's dependence on the steering is
  identifiable; targets ``x_next - F_d(x, u)`` against each scenario's own mismatched model
  (`predcomp.control.learned_dynamics.residual_targets`);
- DAgger (`DAGGER_ITERATIONS`): the dithered stack itself on the same scenarios, its rows
  added (``<run>@dagger<i>``, grouped with ``<run>`` in the folds), refit;
- its own MPC settings (`tune_family`, `predcomp tune`'s last step): `FAMILY_GRID` at gain 1
  on the training scenarios, the smallest geometric mean RMS among the settings with no
  unstable run and no run worse than ``mpc`` (else ``mpc``'s). A better model needs other
  settings: the tuned ``mpc`` blocks the moves after 10 of its 35 predicted steps (the
  input held from there), which suits its mismatched model, and with that blocking the
  true-model ceiling ``mpc-true`` tracks the milder DLCs worse than ``mpc``; with every
  predicted input free it tracks every DLC better than ``mpc`` and ``mpc-ideal``
  (`benchmarks/dynamics_perturbed.py --control-horizon 35`). ``mpc-true`` runs at the
  stack's settings, so that only the model differs;
- the gain (`select_gain`): `GAINS`, zero among them, each run on every training scenario
  without dither at the stack's settings, paired with ``mpc`` at its own; the smallest
  geometric mean of the RMS ratio among the gains with no training run worse than ``mpc``
  (by more than `HARM_TOL`; zero when none qualifies). The model names that ``mpc``'s
  settings as its baseline (`with_baseline`): the stack blends its command towards it as
  its online trust fades, in the selection's runs as in every later one.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable

import numpy as np
import pandas as pd

from predcomp.control.controllers import BASELINE_FIELDS, BASELINE_KEY, DYNAMICS_KIND
from predcomp.control.settings import resolve as resolve_settings
from predcomp.control.learned_dynamics import residual_targets
from predcomp.learning.dynamics import INPUTS, TARGETS, DynamicsResidual, fit_dynamics_residual
from predcomp.experiments.runs import setting_grid, with_mpc
from predcomp.scenario import Scenario
from predcomp.vehicle.bicycle import apply_mismatch
from predcomp.vehicle.vehicles import bicycle_params

logger = logging.getLogger(__name__)

STACK = "mpc+elm-dynamics"
DAGGER_ITERATIONS = 1
GAINS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: The stack's own MPC settings searched (`tune_family`): `predcomp.experiments.tuning.GRID`'s
#: steering-rate weights and control horizons, at the tuned ``mpc``'s horizon.
FAMILY_GRID: dict[str, tuple] = {"r_steer_rate": (200.0, 400.0, 800.0, 1600.0, 3200.0),
                                 "control_horizon_steps": (10, 50)}
#: A training run counts as worse than ``mpc`` past this share of its RMS error (and 0.1 mm).
HARM_TOL = 0.02
HARM_FLOOR_M = 1e-4


def targets_of(scenarios: list[Scenario], controller: str, estimators: dict | None = None,
               suffix: str = "") -> pd.DataFrame:
    """Run each scenario with ``controller`` and return its residual training rows."""
    from predcomp.experiments.runs import collect

    parts = []
    for sc in scenarios:
        table, _ = collect([sc], controller=controller, estimators=estimators)
        params = apply_mismatch(bicycle_params(sc.ego.vehicle_params), sc.mismatch)
        rows = residual_targets(table, params, sc.mpc)
        parts.append(rows.assign(run=rows["run"] + suffix))
    return pd.concat(parts, ignore_index=True)


def fit(rows: pd.DataFrame, seed: int = 0) -> DynamicsResidual:
    """The residual ELM on training rows (`targets_of`)."""
    return fit_dynamics_residual(rows[list(INPUTS)].to_numpy(float), rows[list(TARGETS)].to_numpy(float),
                                 rows["run"].to_numpy(), seed=seed)


def train(training: list[Scenario], seed: int = 0, iterations: int = DAGGER_ITERATIONS,
          progress: Callable[[str], None] | None = None,
          family: dict | None = None) -> tuple[DynamicsResidual, pd.DataFrame]:
    """Dithered data, then ``iterations`` DAgger rounds; the model (gain 1) and its rows.
    ``family``: the stack's MPC settings for its DAgger runs (None: the scenarios' own)."""
    say = progress or (lambda line: None)
    say(f"dynamics: mpc+prbs on {len(training)} training scenarios")
    rows = targets_of(training, "mpc+prbs")
    model = fit(rows, seed)
    own = [with_mpc(sc, family or {}) for sc in training]
    for i in range(1, iterations + 1):
        say(f"dynamics: DAgger {i}, {STACK}+prbs on {len(training)} training scenarios")
        more = targets_of(own, f"{STACK}+prbs", {DYNAMICS_KIND: model}, suffix=f"@dagger{i}")
        rows = pd.concat([rows, more], ignore_index=True)
        model = fit(rows, seed)
    return model, rows


def with_baseline(model: DynamicsResidual, scenario: Scenario) -> DynamicsResidual:
    """``model`` naming as its baseline the MPC that ``scenario`` runs as ``mpc`` (its settings
    file's, else its own): the stack blends its command towards that MPC's as its trust fades
    (`predcomp.control.controllers.TrustBlendStack`), and its runs are compared with it."""
    mpc = resolve_settings(scenario.settings, "mpc", scenario.mpc, scenario.compensator, scenario.explicit)[0]
    return dataclasses.replace(model, meta={**model.meta, BASELINE_KEY: {k: getattr(mpc, k) for k in BASELINE_FIELDS}})


def worse_than(rms_m: pd.Series, reference_m: pd.Series) -> pd.Series:
    """Runs worse than the reference by more than `HARM_TOL` of its RMS error (and `HARM_FLOOR_M`)."""
    return rms_m - reference_m > np.maximum(HARM_TOL * reference_m, HARM_FLOOR_M)


def tune_family(training: list[Scenario], model: DynamicsResidual, workers: int = 2,
                grid: dict[str, tuple] | None = None,
                progress: Callable[[str], None] | None = None) -> pd.DataFrame:
    """The stack at gain 1 on every training scenario for each setting of ``grid`` (`FAMILY_GRID`,
    the horizon the scenarios' own), and ``mpc`` as they are; one row per setting: the geometric
    mean, mean and max RMS, unstable runs and runs worse than ``mpc`` (`worse_than`).
    `predcomp.experiments.tuning.choose_mpc` picks from it."""
    from predcomp.experiments.robust import map_tasks, run_task

    say = progress or (lambda line: None)
    combos = setting_grid(grid or FAMILY_GRID, {"horizon_steps": int(training[0].mpc.horizon_steps)},
                          {"control_horizon_steps": training[0].mpc.control_horizon_steps})
    est = {DYNAMICS_KIND: dataclasses.replace(with_baseline(model, training[0]), gain=1.0)}
    tasks = [("mpc", j, "mpc", sc, None) for j, sc in enumerate(training)]
    tasks += [(str(i), j, STACK, with_mpc(sc, combo), est) for i, combo in enumerate(combos)
              for j, sc in enumerate(training)]
    say(f"tune: {len(combos)} settings of {STACK} x {len(training)} training runs")
    rows = pd.DataFrame(map_tasks(run_task, tasks, workers, say, "tune"))
    base = rows[rows["condition"] == "mpc"].set_index("run")["rms_lat_err_m"]
    out = []
    for i, combo in enumerate(combos):
        part = rows[rows["condition"] == str(i)].set_index("run")
        rms = part["rms_lat_err_m"]
        out.append({"family": STACK, **combo, "gmean_rms_lat_err_m": float(np.exp(np.mean(np.log(np.maximum(rms.to_numpy(float), 1e-9))))),
                    "mean_rms_lat_err_m": float(rms.mean()), "max_rms_lat_err_m": float(rms.max()),
                    "unstable_runs": int((~part["stable"].astype(bool)).sum()),
                    "worse_runs": int(worse_than(rms, base.loc[rms.index]).sum())})
    return pd.DataFrame(out)


def select_gain(training: list[Scenario], model: DynamicsResidual, gains: tuple[float, ...] = GAINS,
                progress: Callable[[str], None] | None = None,
                family: dict | None = None) -> tuple[DynamicsResidual, pd.DataFrame]:
    """The model with the selected gain, and the table of every gain's training RMS ratios.

    ``family``: the stack's MPC settings (None: the scenarios' own); ``mpc`` runs the
    scenarios as they are. A run is worse when it is worse than ``mpc`` (`worse_than`).
    """
    from predcomp.experiments.runs import run_metrics

    say = progress or (lambda line: None)
    if 0.0 not in gains:
        raise ValueError("the gain candidates must include 0")
    base = {sc.name: run_metrics(sc, "mpc", {})["rms_lat_err_m"] for sc in training}
    model = with_baseline(model, training[0])
    rows = []
    for g in gains:
        est = {DYNAMICS_KIND: dataclasses.replace(model, gain=float(g))}
        for sc in training:
            rms = run_metrics(with_mpc(sc, family or {}), STACK, est)["rms_lat_err_m"]
            rows.append({"gain": g, "run": sc.name, "rms_lat_err_m": rms, "mpc_rms_lat_err_m": base[sc.name],
                         "ratio": rms / base[sc.name] if base[sc.name] > 0 else math.nan})
    table = pd.DataFrame(rows)
    table["worse"] = worse_than(table["rms_lat_err_m"], table["mpc_rms_lat_err_m"])
    summary = table.groupby("gain").agg(geo_mean=("ratio", lambda r: float(np.exp(np.mean(np.log(r.dropna()))))),
                                        worst=("ratio", "max"), worse_runs=("worse", "sum"))
    ok = summary[summary["worse_runs"] == 0]
    chosen = float(ok["geo_mean"].idxmin()) if not ok.empty else 0.0
    say(f"dynamics: gain {chosen:g} (geometric mean of the RMS ratio to mpc per gain: "
        + ", ".join(f"{g:g}: {v:.3f} (worst {w:.3f}, {n} worse)" for g, v, w, n in summary.itertuples()) + ")")
    return dataclasses.replace(model, gain=chosen), table
