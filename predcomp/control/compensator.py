"""The compensator: turning an estimated predictive error into a steering correction.

This module owns the three ways an estimate ``e_hat`` of the MPC's one-step
predictive error (``e = actual - predicted``, left positive) acts on the loop:

* feedforward, paper eq. (11)-(12): ``u_c = Kp e_hat`` (or a PID of ``e_hat``),
  saturated at ``limit_rad`` and added to the MPC output, ``u* = u_m + u_c``; the
  MPC's own input memory keeps u_m (`predcomp.control.mpc.PathTrackingMpc` remembers its
  own output, never u*), otherwise it would integrate the compensation;
* injection (beyond the paper, offset-free MPC style): ``gain * e_hat`` of the full
  error vector added to every step of the MPC's prediction model
  (`predcomp.control.mpc.PredictionDisturbance`), so the optimiser itself plans around
  the error;
* gating: the estimate is faded out when the features leave the training
  envelope (`gate_weight`), instead of trusting an extrapolation, and when the
  tyres leave the range in which the linear correction is valid (`SlipGate`);
* a noise floor (opt-in, `ESTIMATE_FLOOR_SCALE`): the part of each estimate below the
  estimator's own held-out RMS residual is not acted on (`shrink_estimate`, a soft threshold). Inside the envelope
  on roads where the MPC already tracks to a few mm, the true one-step error was
  0.01-0.09 mm RMS and the estimate 0.05-0.57 mm (the evaluation's model's residual
  on its validation folds: 0.20 mm), so the feedforward steered on noise (issue 16).

What ``e`` is (`predcomp.control.controllers.model_one_step`). The error the estimator
learns and the compensator cancels is ``actual - exact one-step solution of the
MPC's own linearised model`` (zero-order hold of the same Jacobians at the same
input), not ``actual - the QP's Euler step``. Measured on the half DLC at 75 km/h
with the Euler step as the reference: its lateral component correlated with
``0.5 T² a_y`` at 0.992 (residual 0.4 mm of 3.2 mm std) *and was as large for the
MPC with the plant's true parameters* (2.6 mm std): it is the Euler truncation of
the position update (``X+ = X + T v`` ignores the acceleration within the step),
not model error. A P law on it is lateral-acceleration feedback, saturated at the
limit most of the time; injected as a constant over the horizon it is wrong
(the truncation follows the planned acceleration, which reverses in a DLC) and
made the loop unstable at gain 1. Against the exact model step, the MPC with the
true parameters has (almost) no one-step error in the linear range, and what
remains for the mismatched MPC is its model error: the yaw-rate and lateral
velocity parts carry most of it (a CG shift shows there, not in the position).

Model-derived gain (`model_gain`). A steering change u_c held over one control
period T changes the lateral acceleration by ``G_ay u_c`` and so moves the car
sideways by ``0.5 G_ay u_c T²`` by the end of the period (constant acceleration
over T). With e the model error, ``e ≈ 0.5 T² Δa_y`` (the lateral acceleration the
model gets wrong), and cancelling it needs ``0.5 G_ay u_c T² = -e``, hence

    ``u_c = -2 / (T² G_ay) · e``,   i.e.   ``Kp = -2 / (T² G_ay)``  (rad per m).

``G_ay`` is the steady-state lateral-acceleration gain per radian of road-wheel
angle of the MPC's own single-track model, ``a_y / δ = vx² / (L + K vx²)`` with the
understeer gradient ``K = m/L (b/C_f - a/C_r)`` (Gillespie 1992, eq. 6-15 with
``a_y = vx r``). The sign is negative because positive error (left of the
prediction) asks for steering to the right (positive steering = left). The
gain is computed every step at the current speed (about -7 rad/m at 75 km/h
and T = 0.05 s: one-step errors are millimetres); the steady actuator lag does
not change it, since a persistent error needs a persistent correction. The
sweep of multiples of this gain is in the reproduction report
(`predcomp.experiments.reproduce`), run on a training scenario only.

Slip gate (`SlipGate`). Both corrections assume that more steering gives more
lateral force with the model's sign. Past the friction limit that fails: with
the rear axle sliding, the car drifts out of the turn (the lateral error asks
for more steering into it) while the yaw needs less, and the P law or the
injected drift steer the car into a limit cycle (oracle runs on training and
validation manoeuvres; an envelope cap on the front slip alone did not help).
The gate fades the estimate with the axles' slip utilisation ``ρ = max_axle
|α| / α_max`` (``α_max`` the limit of the MPC's slip envelope: μ times the slip
at which a passenger-car tyre gives 90 % of its peak force,
`predcomp.control.mpc.slip_limits_rad`; the slip
angles are the single-track model's kinematic ones from the measured state):
full weight up to ``onset``, zero from ``onset + GATE_RAMP``. The onsets (`SlipGate`
defaults; scenario keys ``gate_onset`` and ``injection_gate_onset``), Kp's
multiple and the injection gain are selected with the true error (oracle) on the
training DLCs, never on the test runs (`predcomp.experiments.tuning.select_compensation`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from predcomp.control.mpc import PredictionDisturbance
from predcomp.errors import UsageError
from predcomp.vehicle.bicycle import BicycleParams

logger = logging.getLogger(__name__)

#: Envelope excess (training standard deviations) over which the estimate fades to 0.
GATE_WIDTH_STD = 1.0


@dataclass(frozen=True)
class CompensatorSpec:
    kind: str
    kp: float | None  # None: model-derived gain, see README
    ki: float
    kd: float
    limit_rad: float
    injection_gain: float
    kp_scale: float = 1.0  # multiplies the model-derived gain (kp None)
    gate_onset: float | None = None  # feedforward slip gate onset (None: compensator.FEEDFORWARD_GATE)
    injection_gate_onset: float | None = None  # injection slip gate onset (None: compensator.INJECTION_GATE)
    estimate_floor_scale: float = 0.0  # x the estimator's held-out residual not acted on (compensator.shrink_estimate)


@dataclass(frozen=True)
class SlipGate:
    """Fade of the compensation with the tyres' slip utilisation (see module doc).

    Attributes
    ----------
    onset
        Utilisation ``max |α| / α_max`` up to which the weight is 1.
    zero
        Utilisation from which the weight is 0 (> onset); linear in between.
    """

    onset: float = 1.0
    zero: float = 1.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.onset) and self.onset >= 0.0 and self.zero > self.onset):
            raise UsageError(f"SlipGate needs 0 <= onset < zero, got onset={self.onset}, zero={self.zero}")

    def weight(self, utilisation: float) -> float:
        """Weight in [0, 1] for the slip utilisation (NaN -> 0)."""
        if not math.isfinite(utilisation):
            return 0.0
        return min(1.0, max(0.0, (self.zero - utilisation) / (self.zero - self.onset)))


#: Utilisation over which a gate fades from 1 to 0 (half the envelope's slip limit).
GATE_RAMP = 0.5
#: Defaults where the scenario gives no onset: the former gates (full weight up to the
#: plant's linear-tyre mu Fz / C, 2.2 deg on the default sedan's rear axle; injection at
#: 0.7 of it) in units of the envelope's 3.0 deg. `predcomp.experiments.tuning.select_compensation`
#: re-selects both on the training DLCs with the true error.
FEEDFORWARD_GATE = SlipGate(0.75, 0.75 + GATE_RAMP)
INJECTION_GATE = SlipGate(0.5, 0.5 + GATE_RAMP)


def slip_gate(onset: float | None, injection: bool) -> SlipGate:
    """The gate of a stack: ``onset`` (None: the default) with the `GATE_RAMP` fade."""
    if onset is None:
        return INJECTION_GATE if injection else FEEDFORWARD_GATE
    return SlipGate(onset, onset + GATE_RAMP)


def slip_utilisation(model: BicycleParams, slip_limits_rad: tuple[float, float], vx_mps: float,
                     vy_mps: float, yaw_rate_radps: float, steer_rad: float,
                     min_speed_mps: float = 1.0) -> float:
    """Largest axle slip angle of the single-track model over its limit, ``max |α| / α_max``.

    ``α_f = δ - (vy + a r)/vx``, ``α_r = (b r - vy)/vx`` (Rajamani 2012 eq. 2.23-2.24)
    with the model's CG distances a, b; δ is the actual road-wheel angle.

    Parameters
    ----------
    model
        The MPC's single-track parameters.
    slip_limits_rad
        (front, rear) slip angle limits, rad (`PathTrackingMpc.slip_limits_rad`).
    vx_mps, vy_mps, yaw_rate_radps, steer_rad
        Current body-frame velocities (m/s), yaw rate (rad/s), road-wheel angle (rad).
    min_speed_mps
        Speed floor in 1/vx, m/s.
    """
    vx = max(abs(vx_mps), min_speed_mps)
    alpha_f = steer_rad - (vy_mps + model.cg_to_front_m * yaw_rate_radps) / vx
    alpha_r = (model.cg_to_rear_m * yaw_rate_radps - vy_mps) / vx
    return max(abs(alpha_f) / slip_limits_rad[0], abs(alpha_r) / slip_limits_rad[1])


def lateral_accel_gain(model: BicycleParams, vx_mps: float) -> float:
    """Steady-state lateral acceleration per radian of road-wheel angle, m/s² per rad.

    ``a_y/δ = vx² / (L + K vx²)`` (Gillespie 1992, eq. 6-15, with ``a_y = vx r``).
    """
    v2 = vx_mps * vx_mps
    return v2 / (model.wheelbase_m + model.understeer_gradient_s2pm * v2)


def model_gain(model: BicycleParams, vx_mps: float, dt_s: float, min_speed_mps: float = 3.0) -> float:
    """Model-derived feedforward gain ``Kp = -2 / (T² G_ay)``, rad per m (see module doc).

    Parameters
    ----------
    model
        The MPC's own single-track parameters.
    vx_mps
        Current longitudinal speed, m/s (floored at ``min_speed_mps``: the gain
        grows without bound as G_ay -> 0 at standstill).
    dt_s
        Control period T, s.
    """
    if not dt_s > 0:
        raise UsageError(f"dt_s must be > 0, got {dt_s}")
    g_ay = lateral_accel_gain(model, max(abs(vx_mps), min_speed_mps))
    if not (math.isfinite(g_ay) and g_ay > 0):
        raise UsageError(f"model has no positive lateral-acceleration gain at {vx_mps:g} m/s "
                         "(oversteer beyond the critical speed)")
    return -2.0 / (dt_s * dt_s * g_ay)


def gate_weight(excess_std: float, width_std: float = GATE_WIDTH_STD) -> float:
    """Weight of the estimate in [0, 1]: 1 inside the training envelope, fading
    linearly to 0 at ``width_std`` standard deviations outside it (NaN -> 0)."""
    if not math.isfinite(excess_std):
        return 0.0
    return min(1.0, max(0.0, 1.0 - excess_std / width_std))


#: Multiple of the estimator's held-out RMS residual below which an estimate is not acted
#: on (`shrink_estimate`); 0 (the default) turns the floor off. At 1 it met issue 16's
#: foreign-route target (median +1.8 % instead of +3.8 %) but cost part of the gain on the
#: shipped roads (reproduce: constant radius -78 % -> -58 % RMS, the paper DLC's mpc+elm
#: -20 % -> -18 %), so it is opt-in until that trade is decided.
ESTIMATE_FLOOR_SCALE = 0.0


def shrink_estimate(e_hat: dict[str, float], heldout_rmse: dict[str, float] | None,
                    scale: float = 1.0) -> dict[str, float]:
    """Soft threshold of each estimated error component at ``scale`` times the estimator's
    held-out RMS residual of that component (raw units): ``sign(e) max(|e| - floor, 0)``.

    An estimate within the estimator's own noise carries no information about the error
    (Donoho & Johnstone 1994: soft thresholding at the noise level); above it, the
    estimate acts less the floor. Components without a recorded residual (models fitted
    before it was stored, BP) pass unchanged.
    """
    if not heldout_rmse or scale <= 0.0:
        return e_hat
    out = {}
    for name, value in e_hat.items():
        floor = scale * heldout_rmse.get(name, 0.0)
        out[name] = math.copysign(max(abs(value) - floor, 0.0), value) if floor > 0.0 else value
    return out


# Compensator defaults, chosen with the oracle on the training and validation manoeuvres
# (never the 75 km/h test runs; see the module docstring). One place for the scenario
# reader, the controller stacks and the reproduction.
DEFAULT_LIMIT_RAD = 0.05
DEFAULT_INJECTION_GAIN = 1.0


@dataclass(frozen=True)
class FeedforwardSettings:
    """Gains of the feedforward term (paper eq. 11, PID variant).

    Attributes
    ----------
    kp_rad_per_m
        Proportional gain, rad/m; None = `model_gain` at the current speed.
    ki_rad_per_ms
        Integral gain, rad per (m·s).
    kd_rad_s_per_m
        Derivative gain, rad·s/m.
    limit_rad
        Saturation of |u_c|, rad.
    """

    kp_rad_per_m: float | None = None
    ki_rad_per_ms: float = 0.0
    kd_rad_s_per_m: float = 0.0
    limit_rad: float = DEFAULT_LIMIT_RAD

    def __post_init__(self) -> None:
        if not (math.isfinite(self.limit_rad) and self.limit_rad > 0):
            raise UsageError(f"compensator limit_rad must be > 0, got {self.limit_rad}")
        for name in ("ki_rad_per_ms", "kd_rad_s_per_m"):
            if not math.isfinite(getattr(self, name)):
                raise UsageError(f"compensator {name} must be finite")
        if self.kp_rad_per_m is not None and not math.isfinite(self.kp_rad_per_m):
            raise UsageError("compensator kp must be finite")


class FeedforwardCompensator:
    """``u_c = sat(Kp e + Ki ∫e dt + Kd de/dt)`` of the estimated lateral error (eq. 11).

    The integral term is clamped so that it never pushes the output beyond the
    limit (it stops growing there and unwinds at once when the error turns).
    """

    def __init__(self, settings: FeedforwardSettings, dt_s: float):
        if not dt_s > 0:
            raise UsageError(f"dt_s must be > 0, got {dt_s}")
        self.settings = settings
        self.dt_s = dt_s
        self.reset()

    def reset(self) -> None:
        self._integral = 0.0
        self._prev_e: float | None = None

    def step(self, e_hat_m: float, kp_rad_per_m: float) -> float:
        """The correction u_c, rad, for estimated lateral error ``e_hat_m`` (m).

        Parameters
        ----------
        e_hat_m
            Estimated one-step lateral predictive error, m (left positive).
        kp_rad_per_m
            Proportional gain to use this step (the settings' or the model gain).
        """
        s = self.settings
        if not math.isfinite(e_hat_m):
            e_hat_m = 0.0
        u = kp_rad_per_m * e_hat_m
        if s.kd_rad_s_per_m != 0.0:
            de = 0.0 if self._prev_e is None else (e_hat_m - self._prev_e) / self.dt_s
            u += s.kd_rad_s_per_m * de
        self._prev_e = e_hat_m
        if s.ki_rad_per_ms != 0.0:
            self._integral += e_hat_m * self.dt_s
            u_i = s.ki_rad_per_ms * self._integral
            # clamp the integral term so the output stays within the limit (anti-windup)
            if u_i > 0.0 and u + u_i > s.limit_rad:
                u_i = max(s.limit_rad - u, 0.0)
            elif u_i < 0.0 and u + u_i < -s.limit_rad:
                u_i = min(-s.limit_rad - u, 0.0)
            self._integral = u_i / s.ki_rad_per_ms
            u += u_i
        return min(max(u, -s.limit_rad), s.limit_rad)


# Error component (trace name) -> PredictionDisturbance field.
INJECTED = {"pred_err_lat_m": "lateral_m", "pred_err_yaw_rad": "heading_rad",
            "pred_err_vy_mps": "vy_mps", "pred_err_yaw_rate_radps": "yaw_rate_radps"}


def injection(e_hat: dict[str, float], gain: float) -> PredictionDisturbance:
    """The MPC model disturbance ``gain * e_hat`` (components by `INJECTED` name).

    Parameters
    ----------
    e_hat
        Estimated error per component (trace column names); missing ones count 0.
    gain
        Fraction of the estimate injected, in [0, 1] (selected: 1.0, the
        offset-free choice, with `INJECTION_GATE`).
    """
    if not (0.0 <= gain <= 1.0):
        raise UsageError(f"injection_gain must be in [0, 1], got {gain}")
    values = {}
    for name, fld in INJECTED.items():
        v = e_hat.get(name, 0.0)
        values[fld] = gain * v if math.isfinite(v) else 0.0
    return PredictionDisturbance(**values)
