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
- the gain and the slip gate's onset (`select_gain`): every pair of `GAINS` (zero among
  them) and `GATE_ONSETS` (None: no gate), each run on every training scenario without
  dither, paired with ``mpc``; the smallest geometric mean of the RMS ratio among the pairs
  with no training run worse than ``mpc`` (by more than `HARM_TOL`; gain zero when none
  qualifies). The gate is there because the tuned weights favour the nominal model's
  errors on the mild manoeuvres: the true-model ceiling ``mpc-true`` at those weights
  tracks `train_dlc_half_55kmh` 9 % worse than ``mpc``, while with every predicted input
  free (no move blocking) it tracks better than ``mpc-ideal`` and ``mpc`` on every DLC
  tried; the tuning keeps the move blocking (`predcomp.experiments.tuning.GRID`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable

import numpy as np
import pandas as pd

from predcomp.control.controllers import DYNAMICS_KIND
from predcomp.control.learned_dynamics import residual_targets
from predcomp.learning.dynamics import INPUTS, TARGETS, DynamicsResidual, fit_dynamics_residual
from predcomp.scenario import Scenario
from predcomp.vehicle.bicycle import apply_mismatch
from predcomp.vehicle.vehicles import bicycle_params

logger = logging.getLogger(__name__)

STACK = "mpc+elm-dynamics"
DAGGER_ITERATIONS = 1
GAINS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: Slip utilisations from which the residual acts (`DynamicsResidual.gate_onset`; None: everywhere).
GATE_ONSETS = (None, 0.25, 0.5, 0.75, 1.0)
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
          progress: Callable[[str], None] | None = None) -> tuple[DynamicsResidual, pd.DataFrame]:
    """Dithered data, then ``iterations`` DAgger rounds; the model (gain 1) and its rows."""
    say = progress or (lambda line: None)
    say(f"dynamics: mpc+prbs on {len(training)} training scenarios")
    rows = targets_of(training, "mpc+prbs")
    model = fit(rows, seed)
    for i in range(1, iterations + 1):
        say(f"dynamics: DAgger {i}, {STACK}+prbs on {len(training)} training scenarios")
        more = targets_of(training, f"{STACK}+prbs", {DYNAMICS_KIND: model}, suffix=f"@dagger{i}")
        rows = pd.concat([rows, more], ignore_index=True)
        model = fit(rows, seed)
    return model, rows


def select_gain(training: list[Scenario], model: DynamicsResidual, gains: tuple[float, ...] = GAINS,
                progress: Callable[[str], None] | None = None, harm_reference: str = "mpc",
                onsets: tuple[float | None, ...] = GATE_ONSETS) -> tuple[DynamicsResidual, pd.DataFrame]:
    """The model with the selected gain and gate onset, and the table of every pair's training RMS ratios.

    ``harm_reference="mpc"``: a run is worse when it is worse than ``mpc`` (the rule as
    stated). ``"ceiling"``: worse than both ``mpc`` and the true-model ceiling ``mpc-true`` at
    the same weights (where a perfect model tracks worse than ``mpc``, the weights, not the
    model, make the difference; measured on `train_dlc_half_55kmh`: ceiling +9 % RMS).
    """
    from predcomp.experiments.runs import run_metrics

    say = progress or (lambda line: None)
    if 0.0 not in gains:
        raise ValueError("the gain candidates must include 0")
    if harm_reference not in ("mpc", "ceiling"):
        raise ValueError(f"harm_reference must be 'mpc' or 'ceiling', got {harm_reference!r}")
    base = {sc.name: run_metrics(sc, "mpc", {})["rms_lat_err_m"] for sc in training}
    bound = dict(base) if harm_reference == "mpc" else {
        sc.name: max(base[sc.name], run_metrics(sc, "mpc-true", {})["rms_lat_err_m"]) for sc in training}
    pairs = [(float(g), o) for g in gains for o in (onsets if g != 0.0 else (None,))]  # gain 0: one run
    rows = []
    for g, onset in pairs:
        est = {DYNAMICS_KIND: dataclasses.replace(model, gain=g, gate_onset=onset)}
        for sc in training:
            rms = run_metrics(sc, STACK, est)["rms_lat_err_m"]
            rows.append({"gain": g, "gate_onset": onset, "run": sc.name, "rms_lat_err_m": rms,
                         "mpc_rms_lat_err_m": base[sc.name], "bound_rms_lat_err_m": bound[sc.name],
                         "ratio": rms / base[sc.name] if base[sc.name] > 0 else math.nan})
    table = pd.DataFrame(rows)
    table["worse"] = (table["rms_lat_err_m"] - table["bound_rms_lat_err_m"]
                      > np.maximum(HARM_TOL * table["bound_rms_lat_err_m"], HARM_FLOOR_M))
    best, best_geo, summary = (0.0, None), math.inf, []
    for g, onset in pairs:  # in order: the first of equals wins (gain 0 first)
        part = table[(table["gain"] == g) & (table["gate_onset"].isna() if onset is None else table["gate_onset"] == onset)]
        ratio = part["ratio"].dropna()
        geo = float(np.exp(np.mean(np.log(ratio)))) if len(ratio) else math.inf
        worse = int(part["worse"].sum())
        summary.append(f"{g:g}/{'none' if onset is None else f'{onset:g}'}: {geo:.3f} ({worse} worse)")
        if worse == 0 and geo < best_geo:
            best, best_geo = (g, onset), geo
    say(f"dynamics: gain {best[0]:g}, gate onset {best[1]} (geometric mean of the RMS ratio to mpc per "
        "gain/onset: " + ", ".join(summary) + ")")
    return dataclasses.replace(model, gain=best[0], gate_onset=best[1] if best[0] else None), table
