"""predcomp: learning-compensated MPC path tracking in SUMO co-simulation.

SUMO supplies road geometry and traffic; an external nonlinear vehicle plant moves
the ego; a linear time-varying MPC with a deliberately mismatched bicycle model
steers it, and a learned estimate of the MPC's one-step predictive error feeds a
feedforward compensator (Jiang et al.).

The subpackages follow the data flow: `road` (net → reference path and course),
`vehicle` (tyres, presets, the plant), `control` (MPC, baselines, compensator),
`learning` (features, ELM, estimators, training), `sim` (SUMO bridge, traffic, the
co-simulation loop, plugin mode) and `experiments` (batches, report, the paper's
reproduction, benchmarks). The names below are the stable public API, importable from
here (``from predcomp import run_scenario``) or from the module that defines them.
Importing `predcomp` itself loads nothing heavy: each name is imported on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: public name -> the module that defines it
PUBLIC = {
    # scenario files
    "Scenario": "predcomp.scenario",
    "load_scenario": "predcomp.scenario",
    "load_scenarios": "predcomp.scenario",
    # errors every entry point raises
    "PredcompError": "predcomp.errors",
    "UsageError": "predcomp.errors",
    "ScenarioError": "predcomp.errors",
    "SumoError": "predcomp.errors",
    # road
    "ReferencePath": "predcomp.road.road",
    "Course": "predcomp.road.course",
    "HorizonReference": "predcomp.road.course",
    # vehicle
    "VehicleParams": "predcomp.vehicle.vehicles",
    "preset": "predcomp.vehicle.vehicles",
    "Plant": "predcomp.vehicle.plant",
    "VehicleState": "predcomp.vehicle.state",
    # control
    "MpcConfig": "predcomp.control.mpc",
    "PathTrackingMpc": "predcomp.control.mpc",
    "SteeringController": "predcomp.control.external",
    "SteeringCommand": "predcomp.control.external",
    "ControllerSetup": "predcomp.control.external",
    "Estimator": "predcomp.control.external",
    # learning
    "ElmRegressor": "predcomp.learning.elm",
    "EstimatorModel": "predcomp.learning.estimators",
    "load_model": "predcomp.learning.estimators",
    # co-simulation
    "SumoBridge": "predcomp.sim.sumo_bridge",
    "SumoOptions": "predcomp.sim.sumo_bridge",
    "run_scenario": "predcomp.sim.cosim",
    "RunResult": "predcomp.sim.cosim",
    "Outcome": "predcomp.sim.records",
    "EgoDriver": "predcomp.sim.driver",
    "TakeOver": "predcomp.sim.plugin",
    # experiments
    "plan_batch": "predcomp.experiments.batch_plan",
    "run_batch": "predcomp.experiments.batch",
}

__all__ = ["__version__", *PUBLIC]


def __getattr__(name: str) -> Any:
    # PEP 562: import the defining module on first use (keeps `import predcomp` cheap)
    if name not in PUBLIC:
        raise AttributeError(f"module 'predcomp' has no attribute {name!r}")
    value = getattr(importlib.import_module(PUBLIC[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
