"""The residual stack's estimator: road-frame features with the steering angle, trained by DAgger.

``mpc+elm-residual`` (`predcomp.control.controllers`) injects the estimated one-step error
of every predicted state into the MPC's prediction (offset-free MPC; learning-based
MPC as in Kabzan et al. 2019 and Hewing et al. 2019) instead of adding ``Kp e_hat``
to the steering command: the optimiser plans around the residual, so the estimate
cannot act as a positive feedback gain on the steering (the paper's ``u = u_m +
Kp e_hat`` is one, through the error's dependence on the road-wheel angle). This
module owns how its estimator is trained:

- features: the ``invariant`` set (no global X / Y / heading, so it transfers
  across roads; with the road-wheel angle and the last command, which drive the
  error most);
- data aggregation (DAgger, Ross, Gordon & Bagnell 2011): fit on the MPC-only
  training runs, run the residual stack itself on the same training scenarios,
  add those rows, refit; `DAGGER_ITERATIONS` times, so the estimator has seen the
  states of the loop it runs in, not only those of the MPC alone.

Only training scenarios are run here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import pandas as pd

from predcomp.scenario import Scenario

STACK = "mpc+elm-residual"
KIND = "elm-residual"
FEATURE_SET = "invariant"
DAGGER_ITERATIONS = 2


def settings_for(train_settings):
    """The residual estimator's training settings: the invariant features, same seed and grids."""
    return dataclasses.replace(train_settings, feature_set=FEATURE_SET)


def fit(table: pd.DataFrame, train_settings):
    """The residual ELM fitted on ``table`` (hyper-parameters chosen on whole-run folds)."""
    from predcomp.learning.training import fit_final

    model = fit_final(table, settings_for(train_settings), kinds=("elm",))["elm"].model
    # saved, the file says which stack's estimator it is (`predcomp.learning.estimators.role_of`)
    return dataclasses.replace(model, meta={**model.meta, "role": KIND})


def dagger(training: list[Scenario], mpc_table: pd.DataFrame, train_settings,
           iterations: int = DAGGER_ITERATIONS, progress: Callable[[str], None] | None = None
           ) -> tuple[pd.DataFrame, object, list[dict]]:
    """Aggregate the residual stack's own training runs into its data, ``iterations`` times.

    Returns
    -------
    table, model, history
        The aggregated table (MPC-only rows first, then each iteration's, ``run``
        suffixed ``@dagger<i>``), the final model, and per iteration the rows added
        and the stack's mean RMS lateral error over the training runs.
    """
    from predcomp.experiments.runs import collect

    say = progress or (lambda line: None)
    table = mpc_table
    model = fit(table, train_settings)
    history = []
    for i in range(1, iterations + 1):
        say(f"dagger: iteration {i}, {STACK} on {len(training)} training scenarios")
        rows, metrics = collect(training, controller=STACK, estimators={KIND: model})
        rows = rows.assign(run=rows["run"].astype(str) + f"@dagger{i}")
        table = pd.concat([table, rows], ignore_index=True)
        model = fit(table, train_settings)
        history.append({"iteration": i, "rows_added": int(len(rows)), "rows_total": int(len(table)),
                        "mean_rms_lat_err_m": float(pd.Series([m["rms_lat_err_m"] for m in metrics]).mean())})
    return table, model, history
