"""The lateral controller stacks a run can use, selected by name.

Every stack takes the ego state and the horizon reference and returns a
`ControlOutput`: the command for the plant, its parts (MPC output, compensation)
and the controller's own one-step prediction, so the loop can log the true
predictive error e = actual − predicted (the estimator's training target).
The prediction of the MPC stacks is `model_one_step`: by default the *exact*
one-step solution of the MPC's linearised model (``error_reference="model"``),
so e is the model's error and not the Euler truncation of the QP's own step
(``"qp"``, the paper-literal reference; `predcomp.control.compensator` has the
measurements behind the choice).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from predcomp.control.baselines import PurePursuit, Stanley
from predcomp.control.mpc import MpcConfig, MpcResult, PathTrackingMpc
from predcomp.control.prediction_model import _exact_step, lateral_prediction_error_m, prediction_error
from predcomp.errors import UsageError
from predcomp.learning.dynamics import KIND as DYNAMICS_KIND  # the learned-dynamics model's kind
from predcomp.road.course import HorizonReference
from predcomp.tomlcheck import did_you_mean
from predcomp.vehicle.bicycle import BicycleParams, ModelMismatch, apply_mismatch
from predcomp.vehicle.state import VehicleState

if TYPE_CHECKING:
    from predcomp.control.compensator import CompensatorSpec, SlipGate
    from predcomp.learning.estimators import EstimatorModel
    from predcomp.vehicle.vehicles import VehicleParams

# Learned-compensation stacks (issue 6): name -> (estimator kind, mode).
COMPENSATED = {
    "mpc+elm": ("elm", "feedforward"),  # the paper: u* = u_m + Kp e_hat
    "mpc+bp": ("bp", "feedforward"),
    "mpc+linear": ("linear", "feedforward"),
    "mpc+elm-model": ("elm", "injection"),  # e_hat injected into the MPC's prediction
    "mpc+linear-model": ("linear", "injection"),
    # road-frame features with the steering angle, trained on its own loop's data (DAgger),
    # injected into the prediction: no Kp e_hat on the command (`predcomp.experiments.residual`)
    "mpc+elm-residual": ("elm-residual", "injection"),
    "mpc+oracle": ("oracle", "feedforward"),  # the true error: the ceiling of compensation
    "mpc+oracle-model": ("oracle", "injection"),  # the true error injected: the ceiling of injection
}
#: Estimator kinds whose model files are of another kind, with the feature the model must
#: have: a model file of the residual stack is an ELM that sees the steering angle.
MODEL_FILE_KIND = {"elm-residual": ("elm", "steer_actual_rad")}
#: What the logged / learned one-step error is measured against (see `model_one_step`).
ERROR_REFERENCES = ("model", "qp")
#: MPCs predicting with one model per horizon step (`predcomp.control.ltv_mpc`): ``mpc-true`` with the
#: plant's own single-track lateral dynamics (the ceiling of a learned dynamics model).
#: ``mpc+elm-dynamics`` with the mismatched MPC's Euler step plus a learned lateral residual
#: (`predcomp.control.learned_dynamics`; its model is of kind ``"elm-dynamics"``).
LTV_STACKS = ("mpc-true", "mpc+elm-dynamics")
#: The stacks that predict with the learned residual: they need a model of kind `DYNAMICS_KIND`
#: (``--model FILE`` or ``[estimator] model_file``: `predcomp.learning.dynamics.save_dynamics`'s file).
DYNAMICS_STACKS = ("mpc+elm-dynamics", "mpc+elm-dynamics+prbs")
#: Data collection: a stack with a PRBS steering dither on its command (`DitherStack`).
DITHERED = ("mpc+prbs", "mpc+elm-dynamics+prbs")
CONTROLLERS = ("mpc", "mpc-ideal", "pure-pursuit", "stanley", *COMPENSATED, *LTV_STACKS, *DITHERED)


@dataclass(frozen=True)
class ControlOutput:
    """One step of a controller stack.

    Attributes
    ----------
    steer_cmd_rad
        Command sent to the plant's steering actuator, rad (left positive).
    steer_mpc_rad, steer_comp_rad
        The MPC's own output u_m and the compensation u_c (``steer_cmd = u_m + u_c``,
        paper eq. (12)); a baseline puts its output in ``steer_mpc_rad``.
    predicted_next
        The controller model's prediction of the state one step ahead, or None
        (baselines have no model).
    qp_status
        The QP's status (``"none"`` for baselines).
    fallback
        True when the MPC's QP failed and the fallback produced the output.
    degraded
        True when the MPC's step was degraded (`predcomp.control.mpc.MpcResult.degraded`: the
        slip envelope dropped, or the fallback used); False for baselines.
    failed
        True when the MPC reached its limit of consecutive failures (run outcome).
    reason
        Why the QP was not used ("" otherwise).
    controller_s
        Wall time of the whole stack, s.
    """

    steer_cmd_rad: float
    steer_mpc_rad: float
    steer_comp_rad: float
    predicted_next: VehicleState | None
    qp_status: str
    fallback: bool
    failed: bool
    reason: str
    controller_s: float
    pred_err_hat_m: float = math.nan
    comp_gate: float = math.nan
    degraded: bool = False


@dataclass(frozen=True)
class StepContext:
    """What the loop knows at step k beyond (state, ref), for compensated stacks.

    Attributes
    ----------
    inputs
        `predcomp.learning.features.step_inputs` of this step (every feature by name).
    true_next
        The plant's true state one step ahead for a command, rad (a pure
        `Plant.step` on the current state, no side effect); the oracle uses it.
    """

    inputs: Mapping[str, float]
    true_next: Callable[[float], VehicleState | None]


def model_one_step(mpc: PathTrackingMpc, state: VehicleState, ref: HorizonReference, steer_rad: float,
                   reference: str = "model") -> VehicleState:
    """The MPC model's prediction of the state one control period ahead, world frame.

    The same linearisation as the QP's (`predcomp.control.prediction_model.continuous_model` at the
    current state and path projection, input ``steer_rad`` held over the step, vx
    held), solved over one step either exactly (``"model"``: zero-order hold,
    `predcomp.control.prediction_model.discretise`) or with the QP's own discretisation (``"qp"``: with
    the default Euler step this equals `MpcResult.predicted_next` without a
    disturbance). With Euler the position update ``X+ = X + T v`` leaves out the
    ``0.5 T² a`` of the step, an error the MPC has even with the plant's true
    parameters; the exact step leaves only the model's own error.

    Parameters
    ----------
    mpc
        The controller (its parameters and configuration are used, not its memory).
    state, ref
        Current state and horizon reference (as given to `PathTrackingMpc.step`).
    steer_rad
        Input over the step, rad (lag model: the command; paper model: road-wheel angle).
    reference
        ``"model"`` or ``"qp"`` (`ERROR_REFERENCES`).

    Returns
    -------
    VehicleState
        NaN fields (except vx) when the inputs are not finite.
    """
    if reference not in ERROR_REFERENCES:
        raise UsageError(f"error reference must be one of {', '.join(ERROR_REFERENCES)}, got {reference!r}")
    cfg = mpc.config
    lag = cfg.model == "lag"
    e_psi0 = (ref.heading_error_rad + math.pi) % (2.0 * math.pi) - math.pi  # as in PathTrackingMpc.step
    kappa0 = float(ref.curvature_1pm[0])
    # fast path: a sum is finite iff every term is (an overflow to inf falls through to the full check)
    if not math.isfinite(state.x_m + state.y_m + state.yaw_rad + state.vx_mps + state.vy_mps
                         + state.yaw_rate_radps + state.steer_rad + ref.lateral_error_m + e_psi0 + kappa0
                         + steer_rad):
        values = (state.x_m, state.y_m, state.yaw_rad, state.vx_mps, state.vy_mps, state.yaw_rate_radps,
                  state.steer_rad, ref.lateral_error_m, e_psi0, kappa0, steer_rad)
        if not all(math.isfinite(v) for v in values):
            nan = math.nan
            return VehicleState(nan, nan, nan, state.vx_mps, nan, nan, nan)
    # the MPC's own linearisation (`continuous_model` with its low-speed floor of the slip
    # terms), reused from its last step when asked at the same point
    # full model state z = (X, Y, yaw deviations, e_y, e_psi, vy, r, δ), w = (1, κ0)
    z0 = np.array([0.0, 0.0, 0.0, ref.lateral_error_m, e_psi0, state.vy_mps, state.yaw_rate_radps,
                   state.steer_rad])
    w = np.array([1.0, kappa0])
    if reference == "model":  # the exact step, without forming the exponential (`mpc._exact_step`)
        Ac, Bc, Ec = mpc.linearisation(state, path_heading_error_rad=e_psi0, lateral_error_m=ref.lateral_error_m,
                                       curvature0_1pm=kappa0)
        z1 = np.empty(z0.size)
        _exact_step(Ac, Bc, Ec, z0, float(steer_rad), w, cfg.dt_s, z1)
    else:
        Ad, Bd, Ed = mpc.discrete_model(state, path_heading_error_rad=e_psi0, lateral_error_m=ref.lateral_error_m,
                                        curvature0_1pm=kappa0, method=cfg.discretisation)
        z1 = Ad @ z0 + Bd * steer_rad + Ed @ w
    return VehicleState(
        x_m=state.x_m + float(z1[0]), y_m=state.y_m + float(z1[1]), yaw_rad=state.yaw_rad + float(z1[2]),
        vx_mps=state.vx_mps, vy_mps=float(z1[5]), yaw_rate_radps=float(z1[6]),
        steer_rad=float(z1[7]) if lag else steer_rad,
    )


def error_components(actual: VehicleState, predicted: VehicleState, ref: HorizonReference) -> dict[str, float]:
    """``actual - predicted`` by target name (`predcomp.learning.features.TARGETS`), the loop's definition:
    lateral along the path's left normal at station 1, heading, lateral velocity, yaw rate."""
    err = prediction_error(actual, predicted)
    return {"pred_err_lat_m": lateral_prediction_error_m(actual, predicted, float(ref.heading_rad[1])),
            "pred_err_yaw_rad": float(err[2]), "pred_err_vy_mps": float(err[3]),
            "pred_err_yaw_rate_radps": float(err[4])}


def _reported_prediction(mpc: PathTrackingMpc, state: VehicleState, ref: HorizonReference, r: MpcResult,
                         reference: str) -> VehicleState:
    """The one-step prediction a stack reports (the loop logs ``actual - this``)."""
    if not math.isfinite(r.predicted_next.x_m):  # the MPC rejected its inputs
        return r.predicted_next
    return model_one_step(mpc, state, ref, r.steer_rad, reference)


#: Names of the paths `plan_paths` may return: the reference over the horizon, the MPC's
#: predicted path, and for a compensated stack the prediction with the feedforward's
#: compensation held (``compensated``) or, for an injecting stack, the MPC's model without
#: the injected estimate (``uncorrected``: the MPC's own prediction is the corrected one).
PLAN_PATHS = ("reference", "prediction", "compensated", "uncorrected")


def reference_xy(ref: HorizonReference) -> np.ndarray:
    """The horizon reference's stations, world frame, m: (Np + 1, 2)."""
    return np.column_stack((ref.x_m, ref.y_m))


def predicted_xy(mpc: PathTrackingMpc, states: np.ndarray, state: VehicleState,
                 ref: HorizonReference) -> np.ndarray:
    """Predicted CG positions of `PathTrackingMpc.planned_states`, world frame, m: (Np + 1, 2).

    In the path frame the QP predicts the lateral error at the reference's stations, so the
    point k is station k moved by the predicted e_y along the path's left normal; in the
    global frame it is the model's own world position.
    """
    if mpc.config.frame == "path":
        h, ey = ref.heading_rad, states[:, 3]  # z = (X, Y, yaw, e_y, ...)
        return np.column_stack((ref.x_m - np.sin(h) * ey, ref.y_m + np.cos(h) * ey))
    return np.column_stack((state.x_m + states[:, 0], state.y_m + states[:, 1]))


class Controller(Protocol):
    name: str

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput: ...

    def plan_paths(self) -> dict[str, np.ndarray]:
        """The last step's paths by name (`PLAN_PATHS`), world frame, (n, 2) m; empty
        before the first step."""
        ...


class MpcStack:
    """The LTV-MPC alone (paper §III), with its own (possibly defective) model.

    ``error_reference`` selects the reported one-step prediction (`model_one_step`).
    """

    def __init__(self, name: str, model: BicycleParams, config: MpcConfig, error_reference: str = "model"):
        if error_reference not in ERROR_REFERENCES:
            raise UsageError(f"error_reference must be one of {', '.join(ERROR_REFERENCES)}, "
                             f"got {error_reference!r}")
        self.name = name
        self.mpc = PathTrackingMpc(model, config)
        self.error_reference = error_reference
        self._last: tuple[VehicleState, HorizonReference] | None = None

    def plan_paths(self) -> dict[str, np.ndarray]:
        """The reference and the MPC's predicted path of the last step (`PLAN_PATHS`)."""
        if self._last is None:
            return {}
        state, ref = self._last
        out = {"reference": reference_xy(ref)}
        states = self.mpc.planned_states()
        if states is not None:
            out["prediction"] = predicted_xy(self.mpc, states, state, ref)
        return out

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput:
        t0 = time.perf_counter()
        self._last = (state, ref)
        r = self.mpc.step(state, ref)
        predicted = _reported_prediction(self.mpc, state, ref, r, self.error_reference)
        return ControlOutput(
            steer_cmd_rad=r.steer_rad, steer_mpc_rad=r.steer_rad, steer_comp_rad=0.0,
            predicted_next=predicted, qp_status=r.qp_status, fallback=r.used_fallback, degraded=r.degraded,
            failed=r.status == "failed", reason=r.reason, controller_s=time.perf_counter() - t0,
        )


class LtvStack:
    """An `predcomp.control.ltv_mpc.LtvMpc` alone; its reported prediction is its lateral model's
    one-step solution (``error_reference="model"``) or the QP's own step (``"qp"``)."""

    def __init__(self, name: str, mpc, error_reference: str = "model"):
        if error_reference not in ERROR_REFERENCES:
            raise UsageError(f"error_reference must be one of {', '.join(ERROR_REFERENCES)}, "
                             f"got {error_reference!r}")
        self.name = name
        self.mpc = mpc
        self.error_reference = error_reference

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput:
        t0 = time.perf_counter()
        lateral = self.mpc.lateral
        learned = hasattr(lateral, "observe")
        if learned:  # the online trust sees the one-step errors realised since the last step
            vxt = max(abs(state.vx_mps), self.mpc.slip_speed_floor_mps)
            lateral.observe(np.array(self.mpc._pvals), self.mpc._lag, vxt, self.mpc.config.dt_s, state.vx_mps,
                            state.vy_mps, state.yaw_rate_radps, state.steer_rad)
        r = self.mpc.step(state, ref)
        if learned and r.ok:
            lateral.remember(state.vx_mps, state.vy_mps, state.yaw_rate_radps, state.steer_rad, r.steer_rad, vxt)
        predicted = r.predicted_next
        if self.error_reference == "model" and math.isfinite(predicted.x_m):
            predicted = self.mpc.one_step(state, ref, r.steer_rad)
        return ControlOutput(
            steer_cmd_rad=r.steer_rad, steer_mpc_rad=r.steer_rad, steer_comp_rad=0.0,
            predicted_next=predicted, qp_status=r.qp_status, fallback=r.used_fallback, degraded=r.degraded,
            failed=r.status == "failed", reason=r.reason, controller_s=time.perf_counter() - t0,
        )


class TrustBlendStack:
    """The learned-dynamics stack with the MPC its gain was checked against beside it.

    Command ``τ·u_learned + (1 - τ)·u_baseline``, τ the residual's online trust
    (`predcomp.control.learned_dynamics.LearnedLateral.trust`, 0 where the learned term's
    realised one-step errors are no smaller than the nominal model's). The trust alone fades
    the term out but leaves the stack's own weights and control horizon, which without the
    term can track worse than the baseline's; with the blend a residual that does not fit the
    car falls back to the baseline itself. Each MPC keeps its own output as its input memory;
    the status and prediction reported are those of the one with the larger share.
    """

    def __init__(self, name: str, learned: LtvStack, baseline: MpcStack):
        self.name = name
        self.learned = learned
        self.baseline = baseline
        self.mpc = learned.mpc

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput:
        a = self.learned.step(state, ref)
        b = self.baseline.step(state, ref.first(self.baseline.mpc.config.horizon_steps + 1))
        tau = 0.0 if a.failed else 1.0 if b.failed else min(1.0, max(0.0, self.mpc.lateral.trust))
        u = tau * a.steer_cmd_rad + (1.0 - tau) * b.steer_cmd_rad
        main = a if tau >= 0.5 else b
        return dataclasses.replace(main, steer_cmd_rad=u, steer_mpc_rad=u, steer_comp_rad=0.0,
                                   failed=a.failed and b.failed, controller_s=a.controller_s + b.controller_s)


class DitherStack:
    """A stack with a pseudo-random binary steering dither on its command, for data collection.

    ``±amplitude_rad`` added to the command, its sign drawn anew after a hold drawn uniformly
    in ``hold_s`` (DESIGN.md §10: without it the steering is nearly a function of the state
    along the MPC's own trajectories, and a residual's input dependence is not identifiable).
    The inner stack keeps its own output as its input memory.
    """

    def __init__(self, name: str, inner, dt_s: float, amplitude_rad: float = math.radians(0.75),
                 hold_s: tuple[float, float] = (0.2, 0.5), seed: int = 0):
        if not (amplitude_rad >= 0.0 and 0.0 < hold_s[0] <= hold_s[1]):
            raise UsageError(f"dither: amplitude must be >= 0 and 0 < hold_min <= hold_max, got {amplitude_rad}, "
                             f"{hold_s}")
        self.name = name
        self.inner = inner
        self.mpc = inner.mpc
        self.wants_context = getattr(inner, "wants_context", False)
        self._dt = dt_s
        self._amp = amplitude_rad
        self._hold = hold_s
        self._rng = np.random.default_rng(seed)
        self._sign = 1.0
        self._left_s = 0.0

    def observe(self, context) -> None:
        self.inner.observe(context)

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput:
        if self._left_s <= 0.0:
            self._sign = 1.0 if self._rng.random() < 0.5 else -1.0
            self._left_s = float(self._rng.uniform(*self._hold))
        self._left_s -= self._dt
        out = self.inner.step(state, ref)
        dither = self._sign * self._amp
        return dataclasses.replace(out, steer_cmd_rad=out.steer_cmd_rad + dither,
                                   steer_comp_rad=out.steer_comp_rad + dither)


class GeometricStack:
    """A geometric baseline (pure pursuit or Stanley); no model, so no prediction."""

    def __init__(self, name: str, law: PurePursuit | Stanley):
        self.name = name
        self.law = law
        self._ref: HorizonReference | None = None

    def plan_paths(self) -> dict[str, np.ndarray]:
        """The reference of the last step (a geometric law predicts nothing)."""
        return {} if self._ref is None else {"reference": reference_xy(self._ref)}

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput:
        t0 = time.perf_counter()
        self._ref = ref
        steer = float(self.law.step(state, ref))
        if not math.isfinite(steer):  # non-finite state: hold the actuator where it is
            steer = state.steer_rad
        return ControlOutput(
            steer_cmd_rad=steer, steer_mpc_rad=steer, steer_comp_rad=0.0, predicted_next=None,
            qp_status="none", fallback=False, failed=False, reason="",
            controller_s=time.perf_counter() - t0,
        )


class CompensatedStack:
    """The MPC plus a predictive-error estimate, as feedforward (eq. 11-12) or injection.

    Each step the loop first calls `observe` with the `StepContext`; `step` then
    estimates ``e_hat`` from the features (or takes the true error, oracle), fades
    it by the training-envelope gate and the slip gate (`predcomp.control.compensator.SlipGate`)
    and either adds ``u_c`` (saturated P/PID of the lateral estimate) to the MPC
    output or injects ``gain * e_hat`` into the MPC's prediction. The MPC keeps its
    own output u_m as input memory.

    The oracle's true error is the plant's true next state minus `model_one_step`
    (the same definition the loop logs and the estimators learn): in feedforward
    mode for the MPC's output of this step (the error the compensation is about to
    cancel), in injection mode for the input held from the last step (the QP's
    output is not known before it is solved; the one-step error of the lateral
    states barely depends on this step's input).
    """

    wants_context = True

    def __init__(self, name: str, model: BicycleParams, config: MpcConfig,
                 estimator: EstimatorModel | None, mode: str, compensator: CompensatorSpec,
                 error_reference: str = "model", slip_gate: SlipGate | None = None):
        from predcomp.control.compensator import FeedforwardCompensator, FeedforwardSettings
        from predcomp.control.compensator import slip_gate as gate_for

        if error_reference not in ERROR_REFERENCES:
            raise UsageError(f"error_reference must be one of {', '.join(ERROR_REFERENCES)}, "
                             f"got {error_reference!r}")
        if mode not in ("feedforward", "injection"):
            raise UsageError(f"compensation mode must be 'feedforward' or 'injection', got {mode!r}")
        self.name = name
        self.mpc = PathTrackingMpc(model, config)
        self.estimator = estimator
        self.mode = mode
        self.spec = compensator
        self.error_reference = error_reference
        injection = mode == "injection"
        self.slip_gate = slip_gate if slip_gate is not None else gate_for(
            compensator.injection_gate_onset if injection else compensator.gate_onset, injection)
        self.feedforward = FeedforwardCompensator(FeedforwardSettings(
            kp_rad_per_m=compensator.kp, ki_rad_per_ms=compensator.ki if compensator.kind == "pid" else 0.0,
            kd_rad_s_per_m=compensator.kd if compensator.kind == "pid" else 0.0,
            limit_rad=compensator.limit_rad), config.dt_s)
        self._context: StepContext | None = None
        self._last: tuple[VehicleState, HorizonReference, float] | None = None  # state, ref, u_c
        self.gated_steps = 0  # steps outside the training envelope (estimate faded)
        self.slip_gated_steps = 0  # steps with the slip gate below 1

    def observe(self, context: StepContext) -> None:
        self._context = context

    def plan_paths(self) -> dict[str, np.ndarray]:
        """The reference, the MPC's predicted path and the learned correction's path of the
        last step (`PLAN_PATHS`): feedforward, the MPC's model with the compensation u_c
        held over the horizon (``compensated``); injection, the MPC's plan in its model
        without the injected estimate (``uncorrected``)."""
        if self._last is None:
            return {}
        state, ref, u_c = self._last
        out = {"reference": reference_xy(ref)}
        states = self.mpc.planned_states()
        if states is None:
            return out
        out["prediction"] = predicted_xy(self.mpc, states, state, ref)
        if self.mode == "injection":
            other = self.mpc.planned_states(with_disturbance=False)
            out["uncorrected"] = predicted_xy(self.mpc, other, state, ref)
        else:
            other = self.mpc.planned_states(input_offset_rad=u_c)
            out["compensated"] = predicted_xy(self.mpc, other, state, ref)
        return out

    def _estimate(self) -> tuple[dict[str, float], float]:
        """(e_hat by target name, gate weight) from this step's features."""
        from predcomp.control.compensator import gate_weight
        from predcomp.learning.features import feature_matrix

        est = self.estimator
        if est is None or self._context is None:
            return {}, 0.0
        x = feature_matrix(self._context.inputs, est.feature_names)
        if not np.all(np.isfinite(x)):
            return {}, 0.0
        y, excess = est.predict_one(x)
        return dict(zip(est.target_names, y.tolist())), gate_weight(excess)

    def _slip_weight(self, state: VehicleState) -> float:
        from predcomp.control.compensator import slip_utilisation

        rho = slip_utilisation(self.mpc.params, self.mpc.slip_limits_rad, state.vx_mps, state.vy_mps,
                               state.yaw_rate_radps, state.steer_rad, self.mpc.config.min_speed_mps)
        return self.slip_gate.weight(rho)

    def step(self, state: VehicleState, ref: HorizonReference) -> ControlOutput:
        from predcomp.control.compensator import injection, model_gain, shrink_estimate

        t0 = time.perf_counter()
        if self.estimator is not None:
            e_hat, weight = self._estimate()
            # what acts is the estimate above the estimator's own noise; the trace keeps e_hat
            # (a user's estimator with an uncertainty: that instead of the held-out residual)
            noise = getattr(self.estimator, "noise_floor", None) or self.estimator.meta.get("heldout_rmse")
            acting = shrink_estimate(e_hat, noise, self.spec.estimate_floor_scale)
        else:
            e_hat, weight = {}, 1.0
            acting = e_hat
        if weight < 1.0:
            self.gated_steps += 1
        slip_w = self._slip_weight(state)
        if slip_w < 1.0:
            self.slip_gated_steps += 1
        weight *= slip_w
        u_c = 0.0
        if self.mode == "injection":
            if self.estimator is None:  # oracle: the true error with the input held from the last step
                u_held = self.mpc.previous_input_rad
                e_hat = acting = self._true_error(state.steer_rad if u_held is None else u_held, state, ref)
            r = self.mpc.step(state, ref, injection({k: weight * v for k, v in acting.items()},
                                                    self.spec.injection_gain))
        else:
            r = self.mpc.step(state, ref)
            if self.estimator is None:  # oracle: the true error of the step about to happen
                e_hat = acting = self._true_error(r.steer_rad, state, ref)
            kp = self.spec.kp if self.spec.kp is not None else self.spec.kp_scale * model_gain(
                self.mpc.params, state.vx_mps, self.mpc.config.dt_s)
            e_lat = weight * acting.get("pred_err_lat_m", 0.0)
            if kp != 0.0 or self.spec.kind == "pid":
                u_c = self.feedforward.step(e_lat, kp)
        predicted = _reported_prediction(self.mpc, state, ref, r, self.error_reference)
        self._last = (state, ref, u_c)
        return ControlOutput(
            steer_cmd_rad=r.steer_rad + u_c, steer_mpc_rad=r.steer_rad, steer_comp_rad=u_c,
            predicted_next=predicted, qp_status=r.qp_status, fallback=r.used_fallback, degraded=r.degraded,
            failed=r.status == "failed", reason=r.reason, controller_s=time.perf_counter() - t0,
            pred_err_hat_m=e_hat.get("pred_err_lat_m", math.nan), comp_gate=weight,
        )

    def _true_error(self, u: float, state: VehicleState, ref: HorizonReference) -> dict[str, float]:
        nxt = self._context.true_next(u) if self._context is not None else None
        if nxt is None:
            return {}
        return error_components(nxt, model_one_step(self.mpc, state, ref, u, self.error_reference), ref)


#: The dynamics model's ``meta`` key for the MPC settings its gain was checked against
#: (`predcomp.experiments.dynamics.select_gain`): the learned stack's baseline (`TrustBlendStack`).
BASELINE_KEY = "baseline_mpc"
BASELINE_FIELDS = ("r_steer_rate", "horizon_steps", "control_horizon_steps")


def baseline_config(config: MpcConfig, baseline: Mapping | None) -> MpcConfig | None:
    """``config`` with a model's baseline MPC settings (None: the model names none)."""
    if not baseline:
        return None
    if not isinstance(baseline, Mapping) or set(baseline) - set(BASELINE_FIELDS) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in baseline.values()):
        raise UsageError(f"the dynamics model's {BASELINE_KEY} must map {', '.join(BASELINE_FIELDS)} to positive "
                         f"numbers, got {baseline!r}; refit it (`predcomp reproduce`)")
    take = {k: (int(v) if k.endswith("_steps") else float(v)) for k, v in baseline.items()}
    # the stack's reference covers its own horizon: a longer baseline horizon is cut to it
    take["horizon_steps"] = min(take.get("horizon_steps", config.horizon_steps), config.horizon_steps)
    take["control_horizon_steps"] = min(take.get("control_horizon_steps", config.control_horizon_steps),
                                        take.get("horizon_steps", config.horizon_steps))
    return dataclasses.replace(config, **take)


def make_controller(name: str, true_model: BicycleParams, mismatch: ModelMismatch,
                    config: MpcConfig, *, estimators: Mapping[str, EstimatorModel] | None = None,
                    compensator: CompensatorSpec | None = None, error_reference: str = "model",
                    vehicle: VehicleParams | None = None, mu: float = 1.0) -> Controller:
    """Build the controller stack called ``name``.

    Parameters
    ----------
    name
        One of `CONTROLLERS`: ``mpc`` (the MPC with the scenario's model mismatch),
        ``mpc-ideal`` (the MPC with the plant's own linearised parameters — the lower
        bound of what compensation can reach), ``pure-pursuit``, ``stanley``, and the
        compensated stacks of `COMPENSATED` (mismatched MPC + estimator).
    true_model
        The plant's linearised single-track parameters (`vehicles.bicycle_params`).
    mismatch
        The scenario's model mismatch for the MPC.
    config
        MPC structure and tuning (also gives the steering limit for the baselines).
    estimators
        Fitted estimators by kind (``"elm"``, ``"bp"``, ``"linear"``), for the
        compensated stacks.
    compensator
        The scenario's ``[compensator]`` (defaults when None).
    error_reference
        What the MPC stacks' reported prediction (and so the logged and learned
        error) is: ``"model"`` (exact one-step solution of the MPC's model) or
        ``"qp"`` (the QP's own discretised step, paper-literal); `model_one_step`.
    vehicle, mu
        The plant's parameters and road friction, for ``mpc-true`` (its model is the plant's
        single-track with the Magic Formula tyres).

    Raises
    ------
    UsageError
        For an unknown name (with a "did you mean" hint), or a compensated stack
        without a model of its kind.
    """
    if name in COMPENSATED:
        from predcomp.control.compensator import DEFAULT_INJECTION_GAIN, DEFAULT_LIMIT_RAD, CompensatorSpec

        kind, mode = COMPENSATED[name]
        estimator = None
        if kind != "oracle":
            estimator = (estimators or {}).get(kind)
            if estimator is None and kind in MODEL_FILE_KIND:
                file_kind, needed = MODEL_FILE_KIND[kind]
                candidate = (estimators or {}).get(file_kind)
                if candidate is not None and needed in candidate.feature_names:
                    estimator = candidate
            if estimator is None:
                have = ", ".join(sorted(estimators)) if estimators else "none"
                raise UsageError(f"controller '{name}' needs a trained {kind} model: give "
                                 f"[estimator] model_file in the scenario or --model FILE "
                                 f"(`predcomp train` writes one); models given: {have}")
        spec = compensator if compensator is not None else CompensatorSpec(
            kind="p", kp=None, ki=0.0, kd=0.0, limit_rad=DEFAULT_LIMIT_RAD,
            injection_gain=DEFAULT_INJECTION_GAIN)
        if spec.kind == "model":
            mode = "injection"
        return CompensatedStack(name, apply_mismatch(true_model, mismatch), config, estimator, mode, spec,
                                error_reference=error_reference)
    if name in DITHERED:
        inner = make_controller(name.removesuffix("+prbs"), true_model, mismatch, config, estimators=estimators,
                                compensator=compensator, error_reference=error_reference, vehicle=vehicle, mu=mu)
        return DitherStack(name, inner, config.dt_s)
    if name == "mpc+elm-dynamics":
        from predcomp.control.learned_dynamics import LearnedLateral
        from predcomp.control.ltv_mpc import LtvMpc

        model = (estimators or {}).get(DYNAMICS_KIND)
        if model is None:
            have = ", ".join(sorted(estimators)) if estimators else "none"
            raise UsageError(f"controller '{name}' needs a fitted {DYNAMICS_KIND} model: give "
                             f"--model FILE or [estimator] model_file (`predcomp reproduce` writes "
                             f"{DYNAMICS_KIND}.npz); models given: {have}")
        learned = LtvStack(name, LtvMpc(apply_mismatch(true_model, mismatch), config,
                                        LearnedLateral(model, config.dt_s)), error_reference)
        baseline = baseline_config(config, model.meta.get(BASELINE_KEY))
        if baseline is None:
            return learned
        return TrustBlendStack(name, learned, MpcStack("mpc", apply_mismatch(true_model, mismatch), baseline,
                                                       error_reference))
    if name == "mpc-true":
        from predcomp.control.ltv_mpc import LtvMpc, TrueLateral

        if vehicle is None:
            raise UsageError("controller 'mpc-true' needs the plant's vehicle parameters")
        return LtvStack(name, LtvMpc(true_model, config, TrueLateral(vehicle, mu)), error_reference)
    if name == "mpc":
        return MpcStack(name, apply_mismatch(true_model, mismatch), config, error_reference)
    if name == "mpc-ideal":
        return MpcStack(name, true_model, config, error_reference)
    if name == "pure-pursuit":
        return GeometricStack(name, PurePursuit(
            wheelbase_m=true_model.wheelbase_m, cg_to_rear_m=true_model.cg_to_rear_m,
            steer_max_rad=config.steer_max_rad))
    if name == "stanley":
        return GeometricStack(name, Stanley(
            cg_to_front_m=true_model.cg_to_front_m, steer_max_rad=config.steer_max_rad))
    raise UsageError(f"unknown controller '{name}'{did_you_mean(name, CONTROLLERS)}; "
                     f"choose one of {', '.join(CONTROLLERS)}")
