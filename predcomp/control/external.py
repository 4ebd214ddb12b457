"""Controllers and estimators brought from outside predcomp: the public protocols and their
adapters to the loop's controller stacks.

A user's steering controller (`SteeringController`) gets, every control period, the ego's
state, the horizon reference and the time, and returns a road-wheel steering command
(a float, or a `SteeringCommand` that can also carry its one-step prediction and its
predicted path). A factory builds one per run from a `ControllerSetup` (the vehicle's and
the MPC's parameters the scenario resolved). `ExternalStack` adapts such a controller to
the `ControlOutput` the loop records. A user's estimator (`Estimator`: features in,
predicted one-step error out, optionally an uncertainty) is adapted by `ExternalEstimator`
to what the compensated stacks call.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from predcomp.control.controllers import ControlOutput
from predcomp.control.mpc import MpcConfig
from predcomp.errors import UsageError
from predcomp.road.course import HorizonReference
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState


@dataclass(frozen=True)
class SteeringCommand:
    """What a `SteeringController` may return instead of a bare float.

    Attributes
    ----------
    steer_rad
        Road-wheel steering command for the plant's actuator, rad (left positive).
    predicted_next
        The controller's own prediction of the state one control period ahead (world
        frame), or None. With it the trace's ``pred_err_*`` columns hold
        ``actual - predicted_next``, as for the MPC stacks.
    predicted_path_xy_m
        The controller's predicted CG path, shape (n, 2), world frame, m, or None; drawn
        in sumo-gui (``gui``) and kept on the driver
        (`predcomp.sim.driver.EgoDriver.predicted_path_xy_m`).
    """

    steer_rad: float
    predicted_next: VehicleState | None = None
    predicted_path_xy_m: np.ndarray | None = None


@runtime_checkable
class SteeringController(Protocol):
    """A lateral controller predcomp can drive the ego with.

    ``name`` labels the runs (the ``controller`` column). ``step`` is called once per
    control period with the ego's state at the CG (`VehicleState`, SI units), the
    reference sampled at the MPC's predicted stations (`HorizonReference`: station k
    is where the ego is expected after k periods) and the run's time, s (0 at the
    start or the take-over). It returns the steering command in rad, or a
    `SteeringCommand`. A non-finite command holds the actuator where it is.
    """

    name: str

    def step(self, state: VehicleState, ref: HorizonReference, time_s: float) -> float | SteeringCommand: ...


@dataclass(frozen=True)
class ControllerSetup:
    """What a controller factory receives (``factory(setup, **arguments)``).

    Attributes
    ----------
    plant_model
        The plant's linearised single-track parameters (the vehicle the scenario drives).
    mpc_model
        The same with the scenario's ``[mpc.mismatch]`` applied (what the ``mpc`` stack uses).
    mpc
        The scenario's MPC settings: ``dt_s`` (the control period, s), ``horizon_steps``
        (stations in the reference: ``horizon_steps + 1``), ``steer_max_rad``,
        ``steer_rate_max_radps``.
    scenario_name
        The scenario's name.
    """

    plant_model: BicycleParams
    mpc_model: BicycleParams
    mpc: MpcConfig
    scenario_name: str

    @property
    def dt_s(self) -> float:
        """The control period, s."""
        return self.mpc.dt_s

    @property
    def steer_max_rad(self) -> float:
        """The road-wheel angle bound, rad."""
        return self.mpc.steer_max_rad


ControllerFactory = Callable[..., SteeringController]


class ExternalStack:
    """A `SteeringController` as one of the loop's controller stacks.

    Times each call, turns a float or `SteeringCommand` into a `ControlOutput` and holds
    the actuator where it is when the command is not finite; an exception of the user's
    ``step`` becomes a `UsageError` naming the controller and the time (a batch records it
    as the run's ``error`` row).
    """

    def __init__(self, controller: SteeringController, name: str | None = None):
        if not callable(getattr(controller, "step", None)):
            raise UsageError(f"controller {controller!r} has no step(state, ref, time_s) method")
        self.controller = controller
        self.name = name or str(getattr(controller, "name", type(controller).__name__))
        self.time_s = 0.0
        self.predicted_path_xy_m: np.ndarray | None = None

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput:
        t0 = time.perf_counter()
        try:
            out = self.controller.step(state, ref, self.time_s)
        except Exception as exc:  # the user's code: one line naming it, not predcomp's traceback
            raise UsageError(f"controller {self.name!r} raised {type(exc).__name__} at t = {self.time_s:.2f} s: "
                             f"{exc}") from exc
        elapsed = time.perf_counter() - t0
        if isinstance(out, SteeringCommand):
            steer, predicted, self.predicted_path_xy_m = out.steer_rad, out.predicted_next, out.predicted_path_xy_m
        else:
            steer, predicted = out, None
        try:
            steer = float(steer)
        except (TypeError, ValueError) as exc:
            raise UsageError(f"controller {self.name!r}: step() must return a float or a SteeringCommand, "
                             f"got {type(out).__name__}") from exc
        if not math.isfinite(steer):
            steer = state.steer_rad
        return ControlOutput(steer_cmd_rad=steer, steer_mpc_rad=steer, steer_comp_rad=0.0,
                             predicted_next=predicted, qp_status="none", fallback=False, failed=False,
                             reason="", controller_s=elapsed)


@runtime_checkable
class Estimator(Protocol):
    """A predictive-error estimator the compensated stacks (``mpc+elm`` and the others) accept.

    ``feature_names`` are names of `predcomp.learning.features.step_inputs` (e.g.
    ``vx_mps``, ``vy_mps``, ``yaw_rate_radps``, ``steer_actual_rad``, ``lat_err_m``, or
    the ``prev_*`` of the last step); ``target_names`` a subset of
    `predcomp.learning.features.TARGETS` (``pred_err_lat_m`` is the one the feedforward
    uses). ``predict`` maps features (n, f) to the predicted one-step error
    ``actual - predicted`` (n, t) in the targets' units. An estimator may also have
    ``predict_std`` (same shapes): its uncertainty; then the compensator does not act on
    the part of each estimate below ``compensator.estimate_floor_scale`` times it.
    """

    feature_names: Sequence[str]
    target_names: Sequence[str]

    def predict(self, features: np.ndarray) -> np.ndarray: ...


class ExternalEstimator:
    """An `Estimator` with the interface the compensated stacks call (as
    `predcomp.learning.estimators.EstimatorModel`): ``predict_one`` returns the estimate and
    an envelope excess of 0 (a user's estimator has no training envelope here), and
    ``noise_floor`` the last uncertainty by target."""

    def __init__(self, estimator: Estimator, kind: str):
        from predcomp.learning.features import TARGETS

        names = tuple(str(n) for n in getattr(estimator, "feature_names", ()))
        targets = tuple(str(n) for n in getattr(estimator, "target_names", ()))
        problems = []
        if not callable(getattr(estimator, "predict", None)):
            problems.append("has no predict(features) method")
        if not names:
            problems.append("has no feature_names")
        unknown = [t for t in targets if t not in TARGETS]
        if not targets or unknown:
            problems.append(f"target_names must be a non-empty subset of {', '.join(TARGETS)}, got {list(targets)}")
        if problems:
            raise UsageError(f"estimator {estimator!r}: " + "; ".join(problems))
        self.estimator = estimator
        self.kind = kind
        self.feature_names = names
        self.target_names = targets
        self.meta: dict = {}
        self._std = getattr(estimator, "predict_std", None)
        self.noise_floor: dict[str, float] | None = None

    def predict_one(self, x: np.ndarray) -> tuple[np.ndarray, float]:
        row = np.asarray(x, dtype=float)[None, :]
        y = np.asarray(self.estimator.predict(row), dtype=float).reshape(-1)
        if y.size != len(self.target_names):
            raise UsageError(f"estimator {self.estimator!r}: predict returned {y.size} values per row, "
                             f"expected {len(self.target_names)} ({', '.join(self.target_names)})")
        if self._std is not None:
            std = np.asarray(self._std(row), dtype=float).reshape(-1)
            self.noise_floor = dict(zip(self.target_names, np.abs(std).tolist()))
        return y, 0.0


def as_estimators(estimators: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """``estimators`` with every object that is not a predcomp model wrapped in `ExternalEstimator`
    (predcomp's error estimators have ``predict_one``; its dynamics residual is passed as it is)."""
    from predcomp.learning.dynamics import DynamicsResidual

    if estimators is None:
        return None
    return {kind: est if callable(getattr(est, "predict_one", None)) or isinstance(est, DynamicsResidual)
            else ExternalEstimator(est, kind) for kind, est in estimators.items()}


__all__ = [
    "ControllerFactory", "ControllerSetup", "Estimator", "ExternalEstimator", "ExternalStack",
    "SteeringCommand", "SteeringController", "as_estimators",
]
