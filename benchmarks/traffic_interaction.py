"""How much the traffic contexts of a finished batch touch the ego (issue 14's targets).

Reads what a batch wrote: ``metrics.csv`` (``same_as_free``, ``traffic_limited_share``,
``ego_conflicts``, ``emergency_brakes_caused``, ``maneuver_wait_s``, ``status``) and, for
the time spent crawling, ``runs/<id>/trace.csv``. Prints per context:

- ``same_as_free``: runs whose ego trace equals the free-flow run of the same scenario,
  controller and seed (set by the batch);
- ``traffic_limited_median``: median share of the run in which traffic set the speed
  target;
- ``below_1mps_max``: the largest share of a run's time with ``vx_mps < 1``;
- ``past_feature_min_m``: how far the ego got, at least, beyond the start of the road's
  characteristic part (`predcomp.experiments.contexts.feature_start_m`; NaN on roads without one);
- conflicts and emergency brakes the ego caused, and the scripted manoeuvres that waited.

Usage::

    predcomp evaluate --out OUT        # or any batch with a free context
    python benchmarks/traffic_interaction.py OUT
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="batch results folder")
    ap.add_argument("--scenarios", type=Path, default=Path("scenarios"),
                    help="folder of the batch's scenario files (for the characteristic part)")
    args = ap.parse_args()
    from predcomp.experiments.contexts import feature_start_m
    from predcomp.scenario import load_scenario

    runs = pd.read_csv(args.out / "metrics.csv")
    runs = runs[runs["context"] != "free"].copy()
    features: dict[str, float] = {}
    below, past = [], []
    for r in runs.itertuples():
        trace = pd.read_csv(args.out / "runs" / r.run_id / "trace.csv", usecols=["s_m", "vx_mps"])
        if r.scenario not in features:
            path = args.scenarios / f"{r.scenario}.toml"
            features[r.scenario] = feature_start_m(load_scenario(path)) if path.exists() else np.nan
        below.append(float(np.mean(trace["vx_mps"].to_numpy() < 1.0)) if len(trace) else np.nan)
        driven = float(trace["s_m"].iloc[-1] - trace["s_m"].iloc[0]) if len(trace) else 0.0
        past.append(driven - features[r.scenario])
    runs["below_1mps"], runs["past_feature_m"] = below, past
    runs["same_as_free"] = runs["same_as_free"].map({True: True, "True": True, False: False, "False": False})
    runs["waited"] = runs["maneuver_wait_s"].fillna(0.0) > 0.0
    summary = runs.groupby("context").agg(
        runs=("run_id", "size"), same_as_free=("same_as_free", "sum"),
        traffic_limited_median=("traffic_limited_share", "median"), below_1mps_max=("below_1mps", "max"),
        past_feature_min_m=("past_feature_m", "min"), conflicts=("ego_conflicts", "sum"),
        emergency_brakes=("emergency_brakes_caused", "sum"), waited=("waited", "sum"),
        not_completed=("status", lambda s: int((s != "completed").sum())))
    pd.set_option("display.width", 200)
    print(summary.to_string(float_format="%.3f"))
    same = int(runs["same_as_free"].sum())
    print(f"\nnon-free runs identical to their free run: {same} of {len(runs)} ({100 * same / len(runs):.1f} %)")
    print("outcomes of the non-free runs:", runs["status"].value_counts().to_dict())


if __name__ == "__main__":
    main()
