"""Conditions no training run resembles, run as a new user would: the model files `predcomp reproduce` wrote, the shipped settings.

Held back from every tuning and selection, and checked last: another friction (the half DLC
at 60 km/h on a wet road, μ 0.7: the MPC's envelope takes the road's friction, as a scenario
with ``[road] mu = 0.7`` gives it), another speed (the half DLC at 100 km/h, above every
training DLC's 55–90 km/h) and another car (the half DLC at 75 km/h on ``textbook_sedan``,
whose training runs nothing here used, with the default sedan's models). Each condition on
``--runs`` perturbations (speed ±0.5 %, start ±2 m; `predcomp.experiments.robust`), every
controller at its family's shipped settings, paired with ``mpc`` on the same run; prints the
median RMS over the manoeuvre and the median, 10th and 90th percentile of the paired RMS
reduction (+ = better), and the unstable runs.

    OMP_NUM_THREADS=1 python benchmarks/held_back.py --models RESULTS --runs 10 --workers 2

``RESULTS`` is a `predcomp reproduce` folder (its ``elm.npz`` and ``elm-dynamics.npz``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from dynamics_perturbed import REPO, family  # noqa: E402

from predcomp.experiments import robust  # noqa: E402
from predcomp.experiments.runs import with_mpc  # noqa: E402
from predcomp.learning.estimators import load_model  # noqa: E402
from predcomp.scenario import load_scenario  # noqa: E402

HALF = REPO / "scenarios" / "paper_dlc_half_75kmh.toml"
#: name -> (condition, road friction or None)
HELD_BACK = {
    "half_dlc_60kmh_mu07": (robust.Condition("half_dlc_60kmh_mu07", "held back", HALF, 0.5, 60.0), 0.7),
    "half_dlc_100kmh": (robust.Condition("half_dlc_100kmh", "held back", HALF, 0.5, 100.0), None),
    "half_dlc_75kmh_textbook_sedan": (robust.Condition("half_dlc_75kmh_textbook_sedan", "held back", HALF,
                                                       vehicle="textbook_sedan"), None),
}
CONTROLLERS = ("mpc", "mpc+elm", "mpc+elm-dynamics", "mpc-true")


def scenario(name: str, p: robust.Perturbation):
    condition, mu = HELD_BACK[name]
    sc = robust.condition_scenario(condition, p, load_scenario(condition.scenario))
    if mu is not None:
        sc = dataclasses.replace(sc, mu=mu, mpc=dataclasses.replace(sc.mpc, friction_mu=mu))
    return dataclasses.replace(sc, settings=None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, required=True, help="a `predcomp reproduce` folder")
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--conditions", default=",".join(HELD_BACK))
    args = parser.parse_args()
    models = {m.kind: m for m in (load_model(args.models / "elm.npz"), load_model(args.models / "elm-dynamics.npz"))}
    tasks = []
    for name in args.conditions.split(","):
        for p in robust.perturbations(args.runs, 0):
            sc = scenario(name, p)
            for ctrl in CONTROLLERS:
                tasks.append((name, p.index, ctrl, with_mpc(sc, family(ctrl)), models))
    df = pd.DataFrame(robust.map_tasks(robust.run_task, tasks, args.workers, print, "runs"))
    key = "rms_lat_err_m"  # over the manoeuvre window (`predcomp.experiments.runs.maneuver_metrics`)
    for name, part in df.groupby("condition", sort=False):
        base = part[part.controller == "mpc"].set_index("run")[key]
        print(f"== {name}: mpc RMS median {base.median():.4f} m")
        for ctrl, cp in part.groupby("controller", sort=False):
            if ctrl == "mpc":
                continue
            red = 100 * (base - cp.set_index("run")[key]) / base
            print(f"{ctrl:18s} RMS median {cp[key].median():.4f} m  vs mpc {red.median():+.1f} % "
                  f"[p10 {np.percentile(red, 10):+.1f}, p90 {np.percentile(red, 90):+.1f}]  "
                  f"unstable {int((~cp['stable'].astype(bool)).sum())}")


if __name__ == "__main__":
    main()
