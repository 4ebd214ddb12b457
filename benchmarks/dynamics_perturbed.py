"""The learned-dynamics stack against the ceilings: training, gain selection, perturbed runs.

Trains ``mpc+elm-dynamics``'s residual on the shipped training scenarios of a vehicle preset
(`predcomp.experiments.dynamics`: PRBS-dithered data, one DAgger round) and selects its gain,
then runs each condition on ``--runs`` perturbations (speed ±0.5 %, start ±2 m;
`predcomp.experiments.robust`) with ``mpc``, ``mpc-ideal``, ``mpc-true`` and the stack, each at
its family's shipped settings (``mpc`` and ``mpc-ideal`` at ``mpc``'s, the stack and its ceiling
``mpc-true`` at the stack's), and prints per controller the median, min and max RMS error,
the median max error, the paired RMS reduction against ``mpc`` and the gap closed to
``mpc-true``.

    OMP_NUM_THREADS=1 python benchmarks/dynamics_perturbed.py --vehicle d_class_sedan \\
        --conditions half_dlc_75kmh,paper_dlc_75kmh,half_dlc_65kmh,half_dlc_60kmh --runs 10

``--model FILE`` (a pickle this script wrote with ``--save``) skips the training.
``--control-horizon N`` runs every controller with N free predicted inputs (N >= the horizon:
none blocked), and ``--controllers`` picks the controllers (the stack left out: no training),
e.g. the models at ``mpc``'s weights without its move blocking:

    python benchmarks/dynamics_perturbed.py --controllers mpc,mpc-ideal,mpc-true --control-horizon 35 \\
        --conditions half_dlc_75kmh,paper_dlc_75kmh,half_dlc_65kmh,half_dlc_60kmh
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pandas as pd  # noqa: E402

from predcomp.control.settings import DEFAULT_SETTINGS_FILE, load_settings  # noqa: E402
from predcomp.experiments import dynamics, robust  # noqa: E402
from predcomp.experiments.tuning import with_mpc  # noqa: E402
from predcomp.scenario import load_scenario, load_scenarios  # noqa: E402

SETTINGS = load_settings(DEFAULT_SETTINGS_FILE)
#: The tuned MPC weights and horizons (the shipped settings' `mpc` family: r 800, N 35, Nc 10)
TUNED = SETTINGS.family("mpc")


def family(controller: str) -> dict:
    """The shipped settings of ``controller``'s family (the scenarios run without the settings
    file, so that an override here is what runs)."""
    return SETTINGS.family(SETTINGS.family_of(controller))
REPO = Path(__file__).resolve().parents[1]
CONTROLLERS = ("mpc", "mpc-ideal", "mpc-true", "mpc+elm-dynamics")


def conditions(vehicle: str) -> dict[str, robust.Condition]:
    half, full = REPO / "scenarios" / "paper_dlc_half_75kmh.toml", REPO / "scenarios" / "paper_dlc_75kmh.toml"
    veh = None if vehicle == "d_class_sedan" else vehicle
    return {"half_dlc_75kmh": robust.Condition("half_dlc_75kmh", "test", half, vehicle=veh),
            "paper_dlc_75kmh": robust.Condition("paper_dlc_75kmh", "test", full, vehicle=veh),
            "half_dlc_65kmh": robust.Condition("half_dlc_65kmh", "band", half, 0.5, 65.0, vehicle=veh),
            "half_dlc_60kmh": robust.Condition("half_dlc_60kmh", "band", half, 0.5, 60.0, vehicle=veh)}


def trained_model(args: argparse.Namespace, stack_family: dict):
    """The stack's model: ``--model``'s pickle, else trained and selected here at the stack's
    settings (``--save`` keeps it)."""
    if args.model is not None:
        model = pickle.loads(args.model.read_bytes())
    else:
        training = [robust.on_vehicle(with_mpc(dataclasses.replace(sc, settings=None), TUNED), args.vehicle)
                    for sc in load_scenarios(sorted((REPO / "scenarios" / "training").glob("*.toml")))]
        model, _ = dynamics.train(training, progress=print, family=stack_family)
        model, table = dynamics.select_gain(training, model, progress=print, family=stack_family)
        print(table.to_string())
        if args.save is not None:
            args.save.write_bytes(pickle.dumps(model))
    return model if args.gain is None else dataclasses.replace(model, gain=args.gain)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicle", default="d_class_sedan")
    parser.add_argument("--conditions", default="half_dlc_75kmh,paper_dlc_75kmh,half_dlc_65kmh")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--gain", type=float, default=None, help="use this gain instead of the selected one")
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--save", type=Path, default=None)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--control-horizon", type=int, default=None)
    parser.add_argument("--controllers", default=",".join(CONTROLLERS))
    args = parser.parse_args()
    controllers = args.controllers.split(",")
    override = {} if args.control_horizon is None else {"control_horizon_steps": args.control_horizon}
    model = None
    if "mpc+elm-dynamics" in controllers:
        model = trained_model(args, {**family("mpc+elm-dynamics"), **override})
        print(f"gain {model.gain:g}, gate onset {model.gate_onset}, hidden {model.n_hidden}, C {model.c:g}, "
              f"held-out R^2 {model.meta['heldout_r2']}")
    table = conditions(args.vehicle)
    tasks = []
    for name in args.conditions.split(","):
        c = table[name]
        base = load_scenario(c.scenario)
        for p in robust.perturbations(args.runs, 0):
            sc = dataclasses.replace(robust.condition_scenario(c, p, base), settings=None)
            for ctrl in controllers:
                tasks.append((name, p.index, ctrl, with_mpc(sc, {**family(ctrl), **override}),
                              {"elm-dynamics": model} if ctrl == "mpc+elm-dynamics" else None))
    df = pd.DataFrame(robust.map_tasks(robust.run_task, tasks, args.workers, print, "runs"))
    for name, part in df.groupby("condition", sort=False):
        b = part[part.controller == "mpc"].set_index("run")["rms_lat_err_m"]
        ceiling = part[part.controller == "mpc-true"]["rms_lat_err_m"].median()
        print(f"== {name} ({args.vehicle})")
        for ctrl, cp in part.groupby("controller", sort=False):
            cp = cp.set_index("run")
            rms = cp["rms_lat_err_m"]
            red = 100 * (b - rms) / b
            gap = (b.median() - rms.median()) / (b.median() - ceiling) if b.median() > ceiling else float("nan")
            print(f"{ctrl:18s} RMS median {rms.median():.4f} [{rms.min():.4f}, {rms.max():.4f}]  max median "
                  f"{cp['max_abs_lat_err_m'].median():.4f}  vs mpc {red.median():+.1f} % [{red.min():+.1f}, "
                  f"{red.max():+.1f}]  gap closed {gap:+.2f}  unstable {int((~cp['stable'].astype(bool)).sum())}")


if __name__ == "__main__":
    main()
