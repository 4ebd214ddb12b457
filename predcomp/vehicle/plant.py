"""The nonlinear vehicle plant: the CarSim stand-in that the MPC steers.

This module owns the plant's state vector (`STATE_NAMES`, index constants,
`initial_state`), its equations of motion and their integration (`Plant.step`):
a planar double-track (four-wheel) body with yaw, four wheel-spin degrees of
freedom, Pacejka tyres with combined slip and relaxation (`predcomp.vehicle.tire`), static
and lagged dynamic load transfer (longitudinal from CG height and wheelbase,
lateral split by roll-stiffness distribution), aerodynamic drag, rolling
resistance, lateral-force compliance steer on both axles, a steering actuator
(transport delay, first-order lag, rate and angle limit) and a PI speed controller
that turns a speed target into drive / brake torques at the wheels. Integration is classical RK4 at a fixed substep inside each
control step, in numba (fastmath off, so results are bitwise reproducible), with a
divergence guard that ends a step with a reason instead of NaNs.

Everything a step depends on is in the state vector: the speed controller's
integrator, the lagged accelerations that drive load transfer, the relaxed slips,
and the steering command history for the transport delay. `Plant.step` is a pure
function of (state, commands, dt).

Frames: world = SUMO's (x east, y north, m), yaw counter-clockwise from +x; body
frame x forward, y left, origin at the CG; steering positive left (road-wheel
angle, both front wheels alike). Wheel order fl, fr, rl, rr.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from predcomp.vehicle.tire import combined_forces, kinematic_slip
from predcomp.vehicle.vehicles import GRAVITY_MPS2, VehicleParams

logger = logging.getLogger(__name__)

WHEELS: tuple[str, ...] = ("fl", "fr", "rl", "rr")
DELAY_SLOTS = 32  # steering-command history length (commands, one per step)

_CORE_NAMES = (
    ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps")
    + tuple(f"omega_{w}_radps" for w in WHEELS)
    + ("steer_rad", "speed_err_int_m")
    + tuple(f"kappa_lag_{w}" for w in WHEELS)
    + tuple(f"alpha_lag_{w}_rad" for w in WHEELS)
    + ("ax_lag_mps2", "ay_lag_mps2")
)
STATE_NAMES: tuple[str, ...] = (
    _CORE_NAMES
    + tuple(f"steer_cmd_hist_{k:02d}_rad" for k in range(DELAY_SLOTS))
    + tuple(f"steer_cmd_age_{k:02d}_s" for k in range(DELAY_SLOTS))
)
IX, IY, IYAW, IVX, IVY, IYAWRATE = 0, 1, 2, 3, 4, 5
IOMEGA = 6  # .. 9, wheel spin rates fl, fr, rl, rr
ISTEER = 10
IINT = 11
IKAPPA = 12  # .. 15, relaxed slip ratios
IALPHA = 16  # .. 19, relaxed slip angles
IAX, IAY = 20, 21
N_CONT = 22  # integrated (continuous) states
IHIST = N_CONT  # .. +DELAY_SLOTS, command values, oldest first
IAGE = N_CONT + DELAY_SLOTS  # .. +DELAY_SLOTS, command ages at the start of a step
N_STATE = len(STATE_NAMES)
STATE_INDEX: dict[str, int] = {n: i for i, n in enumerate(STATE_NAMES)}

OUTPUT_NAMES: tuple[str, ...] = (
    ("lat_accel_mps2", "long_accel_mps2")
    + tuple(f"slip_ratio_{w}" for w in WHEELS)
    + tuple(f"slip_angle_{w}_rad" for w in WHEELS)
    + tuple(f"fz_{w}_n" for w in WHEELS)
    + tuple(f"fx_{w}_n" for w in WHEELS)
    + tuple(f"fy_{w}_n" for w in WHEELS)
    + ("drive_torque_nm", "brake_torque_nm", "steer_input_rad")
)
_N_AUX = len(OUTPUT_NAMES)
_A_AX, _A_AY, _A_KAP, _A_ALP, _A_FZ, _A_FX, _A_FY, _A_TD, _A_TB, _A_SIN = 1, 0, 2, 6, 10, 14, 18, 22, 23, 24
if (OUTPUT_NAMES[_A_AX], OUTPUT_NAMES[_A_AY], OUTPUT_NAMES[_A_KAP], OUTPUT_NAMES[_A_ALP], OUTPUT_NAMES[_A_FZ],
        OUTPUT_NAMES[_A_FX], OUTPUT_NAMES[_A_FY], OUTPUT_NAMES[_A_TB], OUTPUT_NAMES[_A_SIN]) != (
        "long_accel_mps2", "lat_accel_mps2", "slip_ratio_fl", "slip_angle_fl_rad", "fz_fl_n", "fx_fl_n", "fy_fl_n",
        "brake_torque_nm", "steer_input_rad"):
    raise RuntimeError("plant output index constants out of step with OUTPUT_NAMES")

# packed parameter indices
(P_M, P_IZ, P_A, P_B, P_H, P_TF, P_TR, P_R, P_IW, P_RSF, P_TLT, P_DRAG, P_POWER, P_AMAX,
 P_DMAX, P_DRIVEF, P_BRAKEF, P_SLAG, P_SRATE, P_SMAX, P_SDELAY, P_SIGX, P_SIGY, P_FR,
 P_VFX, P_VFY, P_OMEPS, P_KP, P_KI, P_MU, P_BETAMAX, P_RMAX, P_VMAX, P_IMAX, P_VSTOP,
 P_DSTOP, P_CSF, P_CSR) = range(38)
P_SIZE = 38

_REASONS = {
    0: "ok",
    1: "non-finite state",
    2: "sideslip beyond bound (spin-out)",
    3: "yaw rate beyond bound (spin-out)",
    4: "speed beyond bound",
    5: "non-finite command",
}


@dataclass(frozen=True)
class SpeedController:
    """PI speed controller of the plant's driver (acceleration per speed error).

    Attributes
    ----------
    kp_1ps
        Proportional gain, (m/s^2) per (m/s).
    ki_1ps2
        Integral gain, (m/s^2) per m of integrated speed error.
    integral_max_mps2
        Authority of the integral term, |ki * integral| <= this (anti-windup).
    stop_speed_mps
        Targets at or below this are a stop request: the controller then brakes at
        least at `stop_decel_mps2` and keeps braking at rest, instead of creeping up
        to zero exponentially, and the integrator is frozen.
    stop_decel_mps2
        Deceleration used to come to a stop, m/s^2.
    """

    kp_1ps: float = 1.0
    ki_1ps2: float = 0.1
    integral_max_mps2: float = 1.0
    stop_speed_mps: float = 0.1
    stop_decel_mps2: float = 2.0

    def __post_init__(self) -> None:
        for name in ("kp_1ps", "ki_1ps2", "integral_max_mps2", "stop_speed_mps", "stop_decel_mps2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")


@dataclass(frozen=True)
class PlantStep:
    """Result of one control step.

    Attributes
    ----------
    state
        New state vector (`STATE_NAMES`); the last finite one when ``ok`` is False.
    outputs
        Measurements at the end of the step: `OUTPUT_NAMES` plus ``sideslip_rad``,
        ``steer_rad`` and ``speed_mps``.
    ok
        False when the divergence guard fired or the command was not finite.
    reason
        ``"ok"`` or what went wrong.
    """

    state: np.ndarray
    outputs: dict[str, float]
    ok: bool
    reason: str


# ---------------------------------------------------------------- numba core


@njit(cache=True)
def _sat(z: float) -> float:
    return min(1.0, max(-1.0, z))


@njit(cache=True)
def _deriv(x, p, tp, steer_in, v_target, a_cap, dx, aux):
    """Time derivative of the continuous states (dx[:N_CONT]) and outputs (aux)."""
    g = 9.81
    m, iz, a, b, h = p[P_M], p[P_IZ], p[P_A], p[P_B], p[P_H]
    tf, tr, rw, iw = p[P_TF], p[P_TR], p[P_R], p[P_IW]
    mu = p[P_MU]
    vx, vy, r = x[IVX], x[IVY], x[IYAWRATE]
    yaw = x[IYAW]
    delta = x[ISTEER]
    wl = a + b

    # steering actuator: angle limit, first-order lag, rate limit
    cmd = min(p[P_SMAX], max(-p[P_SMAX], steer_in))
    ddelta = (cmd - delta) / p[P_SLAG]
    ddelta = min(p[P_SRATE], max(-p[P_SRATE], ddelta))

    # normal loads from lagged accelerations
    ax_l, ay_l = x[IAX], x[IAY]
    # static + longitudinal transfer (Gillespie 1992 ch. 2); ax_l = lagged sum(Fx_tyre)/m
    fz_front = m * g * b / wl - m * ax_l * h / wl
    fz_rear = m * g * a / wl + m * ax_l * h / wl
    dfz_f = m * ay_l * h / tf * p[P_RSF]  # lateral transfer split by roll stiffness
    dfz_r = m * ay_l * h / tr * (1.0 - p[P_RSF])  # (Milliken & Milliken 1995 ch. 18, roll centres at ground)
    fz0 = max(0.0, 0.5 * fz_front - dfz_f)
    fz1 = max(0.0, 0.5 * fz_front + dfz_f)
    fz2 = max(0.0, 0.5 * fz_rear - dfz_r)
    fz3 = max(0.0, 0.5 * fz_rear + dfz_r)

    # speed controller: PI on speed error + drag / rolling-resistance feedforward
    err = v_target - vx
    i_term = p[P_KI] * x[IINT]
    a_raw = p[P_KP] * err + i_term
    a_des = min(p[P_AMAX], max(-p[P_DMAX], a_raw))
    dint = err
    if (a_raw > p[P_AMAX] and err > 0.0) or (a_raw < -p[P_DMAX] and err < 0.0):
        dint = 0.0  # conditional integration (anti-windup)
    if a_cap < a_des:
        # acceleration demand from outside (car following): caps the PI's output, within
        # the braking limit; the integrator holds while the cap rules
        a_des = max(a_cap, -p[P_DMAX])
        dint = 0.0
    if (i_term >= p[P_IMAX] and err > 0.0) or (i_term <= -p[P_IMAX] and err < 0.0):
        dint = 0.0  # bounded integral authority
    if v_target <= p[P_VSTOP]:
        # stop request: brake at least at the stop deceleration and keep the brake on
        # (the smoothed sgn(w) brake holds the wheels at rest without chatter)
        a_des = min(a_des, -p[P_DSTOP])
        dint = 0.0
    f_aero = p[P_DRAG] * vx * abs(vx)  # 0.5 rho Cd A v|v|
    f_ff = f_aero + p[P_FR] * m * g * _sat(vx)
    f_des = m * a_des + f_ff
    t_drive = 0.0
    t_brake = 0.0
    if f_des > 0.0:
        t_drive = min(f_des, p[P_POWER] / max(abs(vx), 1.0)) * rw
    else:
        t_brake = -f_des * rw
    td_f = 0.5 * p[P_DRIVEF] * t_drive
    td_r = 0.5 * (1.0 - p[P_DRIVEF]) * t_drive
    tb_f = 0.5 * p[P_BRAKEF] * t_brake
    tb_r = 0.5 * (1.0 - p[P_BRAKEF]) * t_brake

    # lateral-force compliance steer (Gillespie 1992 sec. 6.4): the front wheels steer out
    # of the turn, the rear wheels into it, in proportion to their axle's lateral force.
    # The forces come from the relaxed slip states (VehicleParams requires relaxation
    # when compliance is set), so the steer they cause is no algebraic loop.
    comply = p[P_CSF] != 0.0 or p[P_CSR] != 0.0
    fx_pre0, fy_pre0 = 0.0, 0.0
    fx_pre1, fy_pre1 = 0.0, 0.0
    fx_pre2, fy_pre2 = 0.0, 0.0
    fx_pre3, fy_pre3 = 0.0, 0.0
    delta_r = 0.0
    if comply:
        fx_pre0, fy_pre0 = combined_forces(x[IKAPPA], x[IALPHA], fz0, mu, tp)
        fx_pre1, fy_pre1 = combined_forces(x[IKAPPA + 1], x[IALPHA + 1], fz1, mu, tp)
        fx_pre2, fy_pre2 = combined_forces(x[IKAPPA + 2], x[IALPHA + 2], fz2, mu, tp)
        fx_pre3, fy_pre3 = combined_forces(x[IKAPPA + 3], x[IALPHA + 3], fz3, mu, tp)
        delta = delta - p[P_CSF] * (fy_pre0 + fy_pre1)
        delta_r = p[P_CSR] * (fy_pre2 + fy_pre3)

    sum_fx = 0.0
    sum_fy = 0.0
    mz = 0.0
    cd = math.cos(delta)
    sd = math.sin(delta)
    cdr = math.cos(delta_r)
    sdr = math.sin(delta_r)
    for i in range(4):
        if i == 0:
            xi, yi, fz, td, tb, c, s = a, 0.5 * tf, fz0, td_f, tb_f, cd, sd
        elif i == 1:
            xi, yi, fz, td, tb, c, s = a, -0.5 * tf, fz1, td_f, tb_f, cd, sd
        elif i == 2:
            xi, yi, fz, td, tb, c, s = -b, 0.5 * tr, fz2, td_r, tb_r, cdr, sdr
        else:
            xi, yi, fz, td, tb, c, s = -b, -0.5 * tr, fz3, td_r, tb_r, cdr, sdr
        # wheel-centre velocity in body frame, then in wheel frame
        vxi = vx - r * yi
        vyi = vy + r * xi
        vxw = vxi * c + vyi * s
        vyw = -vxi * s + vyi * c
        om = x[IOMEGA + i]
        kap_k, alp_k = kinematic_slip(vxw, vyw, om, rw, p[P_VFX], p[P_VFY])
        # first-order relaxation sigma d(slip)/dt = V (slip_kin - slip)
        # (Pacejka 2012 sec. 7.2; V floored so it also settles at standstill)
        if p[P_SIGX] > 0.0:
            kap = x[IKAPPA + i]
            dx[IKAPPA + i] = max(abs(vxw), p[P_VFX]) / p[P_SIGX] * (kap_k - kap)
        else:
            kap = kap_k
            dx[IKAPPA + i] = 0.0
        if p[P_SIGY] > 0.0:
            alp = x[IALPHA + i]
            dx[IALPHA + i] = max(abs(vxw), p[P_VFY]) / p[P_SIGY] * (alp_k - alp)
        else:
            alp = alp_k
            dx[IALPHA + i] = 0.0
        if not comply:
            fxw, fyw = combined_forces(kap, alp, fz, mu, tp)
        elif i == 0:
            fxw, fyw = fx_pre0, fy_pre0
        elif i == 1:
            fxw, fyw = fx_pre1, fy_pre1
        elif i == 2:
            fxw, fyw = fx_pre2, fy_pre2
        else:
            fxw, fyw = fx_pre3, fy_pre3
        fxb = fxw * c - fyw * s
        fyb = fxw * s + fyw * c
        sum_fx += fxb
        sum_fy += fyb
        mz += xi * fyb - yi * fxb
        # wheel spin: I_w dw/dt = T_drive - (T_brake + T_rolling) sgn(w) - R Fx
        t_res = (tb + p[P_FR] * fz * rw) * _sat(om / p[P_OMEPS])
        dx[IOMEGA + i] = (td - t_res - rw * fxw) / iw
        aux[_A_KAP + i] = kap_k
        aux[_A_ALP + i] = alp_k
        aux[_A_FZ + i] = fz
        aux[_A_FX + i] = fxw
        aux[_A_FY + i] = fyw

    ax_body = (sum_fx - f_aero) / m  # acceleration of the CG in body axes
    ay_body = sum_fy / m
    cy = math.cos(yaw)
    sy = math.sin(yaw)
    dx[IX] = vx * cy - vy * sy
    dx[IY] = vx * sy + vy * cy
    dx[IYAW] = r
    dx[IVX] = ax_body + r * vy  # m (dvx/dt - r vy) = sum Fx
    dx[IVY] = ay_body - r * vx  # m (dvy/dt + r vx) = sum Fy
    dx[IYAWRATE] = mz / iz
    dx[ISTEER] = ddelta
    dx[IINT] = dint
    # pitch balance about the CG: the tyre forces act at the ground, h below the CG, the
    # drag is taken at CG height, so the transfer follows sum(Fx_tyre)/m, not a_x
    dx[IAX] = (sum_fx / m - ax_l) / p[P_TLT]
    dx[IAY] = (ay_body - ay_l) / p[P_TLT]
    aux[_A_AX] = ax_body
    aux[_A_AY] = ay_body
    aux[_A_TD] = t_drive
    aux[_A_TB] = t_brake
    aux[_A_SIN] = steer_in


@njit(cache=True)
def _delayed_cmd(x, t_rel, delay):
    """Steering command issued at least `delay` s before `t_rel` (zero-order hold)."""
    for k in range(DELAY_SLOTS - 1, -1, -1):
        if x[IAGE + k] + t_rel >= delay - 1e-12:
            return x[IHIST + k]
    return x[IHIST]


@njit(cache=True)
def _guard(x, p):
    for i in range(N_CONT):
        if not math.isfinite(x[i]):
            return 1
    speed = math.sqrt(x[IVX] * x[IVX] + x[IVY] * x[IVY])
    if speed > p[P_VMAX]:
        return 4
    if abs(x[IYAWRATE]) > p[P_RMAX]:
        return 3
    if speed > 3.0 and abs(math.atan2(x[IVY], x[IVX])) > p[P_BETAMAX]:
        return 2
    return 0


@njit(cache=True)
def _advance(x0, p, tp, steer_cmd, v_target, a_cap, dt, n_sub, out_state, aux):
    """Integrate one control step with n_sub RK4 substeps; returns a reason code.

    n_sub = 0 only evaluates the outputs at x0. When the guard fires, out_state is
    the last finite substep state (its command ages advanced by the time done).
    """
    x = x0.copy()
    n = x.shape[0]
    k1 = np.zeros(n)
    delay = p[P_SDELAY]
    code = 0
    if n_sub > 0:
        if delay > 0.0:
            for k in range(DELAY_SLOTS - 1):
                x[IHIST + k] = x[IHIST + k + 1]
                x[IAGE + k] = x[IAGE + k + 1]
            x[IHIST + DELAY_SLOTS - 1] = steer_cmd
            x[IAGE + DELAY_SLOTS - 1] = 0.0
        hs = dt / n_sub
        k2 = np.zeros(n)
        k3 = np.zeros(n)
        k4 = np.zeros(n)
        xt = x.copy()
        t_done = 0.0
        for j in range(n_sub):
            u = steer_cmd if delay <= 0.0 else _delayed_cmd(x, t_done, delay)
            _deriv(x, p, tp, u, v_target, a_cap, k1, aux)
            for i in range(N_CONT):
                xt[i] = x[i] + 0.5 * hs * k1[i]
            _deriv(xt, p, tp, u, v_target, a_cap, k2, aux)
            for i in range(N_CONT):
                xt[i] = x[i] + 0.5 * hs * k2[i]
            _deriv(xt, p, tp, u, v_target, a_cap, k3, aux)
            for i in range(N_CONT):
                xt[i] = x[i] + hs * k3[i]
            _deriv(xt, p, tp, u, v_target, a_cap, k4, aux)
            for i in range(N_CONT):
                xt[i] = x[i] + hs / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])  # classical RK4
            code = _guard(xt, p)
            if code != 0:
                break
            for i in range(N_CONT):
                x[i] = xt[i]
            t_done = (j + 1) * hs
        if delay > 0.0:
            for k in range(DELAY_SLOTS):
                x[IAGE + k] += t_done
    u_end = steer_cmd if (delay <= 0.0 or n_sub == 0) else _delayed_cmd(x, 0.0, delay)
    _deriv(x, p, tp, u_end, v_target, a_cap, k1, aux)
    for i in range(n):
        out_state[i] = x[i]
    return code


# ---------------------------------------------------------------- Python API


def _pack(v: VehicleParams, mu: float, substep_s: float, controller: SpeedController,
          sideslip_max_rad: float, yaw_rate_max_radps: float, speed_max_mps: float) -> np.ndarray:
    t = v.tyre
    p = np.zeros(P_SIZE)
    p[P_M], p[P_IZ], p[P_A], p[P_B], p[P_H] = v.mass_kg, v.yaw_inertia_kgm2, v.cg_to_front_m, v.cg_to_rear_m, v.cg_height_m
    p[P_TF], p[P_TR], p[P_R], p[P_IW] = v.track_front_m, v.track_rear_m, v.wheel_radius_m, v.wheel_inertia_kgm2
    p[P_RSF], p[P_TLT] = v.roll_stiffness_front_fraction, v.load_transfer_lag_s
    p[P_DRAG] = 0.5 * v.air_density_kgpm3 * v.drag_coeff * v.frontal_area_m2
    p[P_POWER], p[P_AMAX], p[P_DMAX] = v.engine_power_w, v.max_accel_mps2, v.max_decel_mps2
    p[P_DRIVEF], p[P_BRAKEF] = v.drive_front_fraction, v.brake_front_fraction
    p[P_SLAG], p[P_SRATE], p[P_SMAX], p[P_SDELAY] = v.steer_lag_s, v.steer_rate_max_radps, v.steer_max_rad, v.steer_delay_s
    p[P_SIGX], p[P_SIGY], p[P_FR] = t.relaxation_length_long_m, t.relaxation_length_lat_m, t.rolling_resistance_coeff
    # Numerical floors. Wheel spin without longitudinal relaxation is a stiff mode,
    # lambda = R^2 K_x / (I_w V); keep lambda * h <= 2 (RK4 is stable to 2.78).
    fz_max = 0.6 * v.mass_kg * GRAVITY_MPS2  # bound on one wheel's load at the limit
    kx_max = t.long_stiffness_per_load * fz_max
    v_floor_x = t.slip_speed_floor_mps
    if t.relaxation_length_long_m <= 0.0:
        v_floor_x = max(v_floor_x, v.wheel_radius_m ** 2 * kx_max * substep_s / (2.0 * v.wheel_inertia_kgm2))
    p[P_VFX], p[P_VFY] = v_floor_x, t.slip_speed_floor_mps
    # Brake torque acts as sgn(w) smoothed over |w| < eps: a damper T_b / eps on the
    # wheel, lambda = T_b / (eps I_w); keep lambda * h <= 2 for the largest wheel torque.
    share = 0.5 * max(v.brake_front_fraction, 1.0 - v.brake_front_fraction)
    t_brake_wheel = share * v.mass_kg * v.max_decel_mps2 * v.wheel_radius_m + 0.1 * fz_max * v.wheel_radius_m
    p[P_OMEPS] = max(0.2, t_brake_wheel * substep_s / (2.0 * v.wheel_inertia_kgm2))
    p[P_KP], p[P_KI], p[P_MU] = controller.kp_1ps, controller.ki_1ps2, mu
    p[P_IMAX], p[P_VSTOP], p[P_DSTOP] = (controller.integral_max_mps2, controller.stop_speed_mps,
                                         controller.stop_decel_mps2)
    p[P_BETAMAX], p[P_RMAX], p[P_VMAX] = sideslip_max_rad, yaw_rate_max_radps, speed_max_mps
    p[P_CSF], p[P_CSR] = v.compliance_steer_front_rad_per_n, v.compliance_steer_rear_rad_per_n
    return p


def initial_state(v: VehicleParams, x_m: float, y_m: float, yaw_rad: float, speed_mps: float) -> np.ndarray:
    """State of steady straight running at `speed_mps` (CG at (x_m, y_m), heading yaw_rad).

    Wheels spin at the speed plus the drive slip that balances drag and rolling
    resistance (linear tyre estimate); steering, integrator and lagged
    accelerations are zero; the steering history holds zero commands.

    Parameters
    ----------
    v
        Vehicle parameters.
    x_m, y_m
        CG position in the world frame, m.
    yaw_rad
        Heading, rad counter-clockwise from +x.
    speed_mps
        Forward speed, m/s (>= 0).

    Returns
    -------
    numpy.ndarray
        State vector of length `N_STATE`.
    """
    values = (x_m, y_m, yaw_rad, speed_mps)
    if not all(math.isfinite(float(z)) for z in values):
        raise ValueError(f"initial_state: non-finite input {values}")
    if speed_mps < 0.0:
        raise ValueError(f"initial_state: speed_mps must be >= 0, got {speed_mps}")
    x = np.zeros(N_STATE)
    x[IX], x[IY], x[IYAW], x[IVX] = x_m, y_m, yaw_rad, speed_mps
    t = v.tyre
    fz_f, fz_r = v.static_axle_loads_n
    f_aero = 0.5 * v.air_density_kgpm3 * v.drag_coeff * v.frontal_area_m2 * speed_mps ** 2
    sat = min(1.0, speed_mps)
    f_drive = f_aero + t.rolling_resistance_coeff * v.mass_kg * GRAVITY_MPS2 * sat
    v_den = max(speed_mps, t.slip_speed_floor_mps)
    for i, (fz_axle, share) in enumerate(((fz_f, v.drive_front_fraction), (fz_f, v.drive_front_fraction),
                                          (fz_r, 1 - v.drive_front_fraction), (fz_r, 1 - v.drive_front_fraction))):
        fz = fz_axle / 2.0
        fx = 0.5 * share * f_drive - t.rolling_resistance_coeff * fz * sat  # wheel torque balance / R
        kx = t.long_slip_stiffness_n(fz)
        kappa = fx / kx if kx > 0 else 0.0
        x[IOMEGA + i] = (speed_mps + kappa * v_den) / v.wheel_radius_m
        x[IKAPPA + i] = kappa
    x[IAGE:IAGE + DELAY_SLOTS] = 1e9  # "issued long ago": the delay line starts settled
    return x


def front_bumper_xy(v: VehicleParams, state: np.ndarray) -> tuple[float, float]:
    """World position of the front-bumper centre (what SUMO's moveToXY takes), m.

    The bumper is ``a + front_overhang`` ahead of the CG along the heading.
    """
    ahead = v.cg_to_front_m + v.front_overhang_m
    yaw = float(state[IYAW])
    return float(state[IX]) + ahead * math.cos(yaw), float(state[IY]) + ahead * math.sin(yaw)


class Plant:
    """Nonlinear double-track vehicle plant with actuator and speed controller.

    Parameters
    ----------
    v
        Vehicle parameters.
    mu
        Road friction coefficient (dry ~1.0, wet ~0.7, snow ~0.3).
    substep_s
        Largest RK4 substep, s; a control step ``dt_s`` is split into
        ``ceil(dt_s / substep_s)`` equal substeps.
    controller
        Speed controller gains.
    sideslip_max_rad, yaw_rate_max_radps, speed_max_mps
        Divergence-guard bounds (sideslip checked above 3 m/s).
    """

    def __init__(self, v: VehicleParams, mu: float = 1.0, substep_s: float = 1e-3,
                 controller: SpeedController | None = None, sideslip_max_rad: float = 1.0,
                 yaw_rate_max_radps: float = 3.0, speed_max_mps: float = 80.0):
        if not isinstance(v, VehicleParams):
            raise TypeError(f"v must be VehicleParams, got {type(v).__name__}")
        if not (math.isfinite(mu) and 0.0 < mu <= 2.0):
            raise ValueError(f"mu must be in (0, 2], got {mu}")
        if not (math.isfinite(substep_s) and 0.0 < substep_s <= 0.01):
            raise ValueError(f"substep_s must be in (0, 0.01] s, got {substep_s}")
        for name, value in (("sideslip_max_rad", sideslip_max_rad), ("yaw_rate_max_radps", yaw_rate_max_radps),
                            ("speed_max_mps", speed_max_mps)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        self.vehicle = v
        self.mu = float(mu)
        self.substep_s = float(substep_s)
        self.controller = controller if controller is not None else SpeedController()
        self._p = _pack(v, self.mu, self.substep_s, self.controller, sideslip_max_rad, yaw_rate_max_radps,
                        speed_max_mps)
        self._p.setflags(write=False)
        self._tp = v.tyre.packed()
        self._tp.setflags(write=False)

    def initial_state(self, x_m: float, y_m: float, yaw_rad: float, speed_mps: float) -> np.ndarray:
        """`initial_state` for this plant's vehicle."""
        return initial_state(self.vehicle, x_m, y_m, yaw_rad, speed_mps)

    def n_substeps(self, dt_s: float) -> int:
        """Number of RK4 substeps used for a control step of `dt_s` seconds."""
        return max(1, math.ceil(dt_s / self.substep_s - 1e-9))

    def evaluate(self, state: np.ndarray, steer_cmd_rad: float, speed_target_mps: float) -> dict[str, float]:
        """Outputs (as in `PlantStep.outputs`) at `state` without advancing time.

        The steering input seen by the actuator is `steer_cmd_rad` (the delay line
        is not consulted).
        """
        x0 = self._check_state(state)
        out = np.empty(N_STATE)
        aux = np.zeros(_N_AUX)
        _advance(x0, self._p, self._tp, float(steer_cmd_rad), max(0.0, float(speed_target_mps)), math.inf, 1.0, 0,
                 out, aux)
        return self._outputs(out, aux)

    @staticmethod
    def _check_state(state: np.ndarray) -> np.ndarray:
        x0 = np.ascontiguousarray(state, dtype=np.float64)
        if x0.shape != (N_STATE,):
            raise ValueError(f"state must have shape ({N_STATE},), got {x0.shape}")
        return x0

    @staticmethod
    def _outputs(x: np.ndarray, aux: np.ndarray) -> dict[str, float]:
        outputs = dict(zip(OUTPUT_NAMES, aux.tolist()))
        outputs["sideslip_rad"] = math.atan2(x[IVY], x[IVX]) if (x[IVX] != 0.0 or x[IVY] != 0.0) else 0.0
        outputs["steer_rad"] = float(x[ISTEER])
        outputs["speed_mps"] = math.hypot(x[IVX], x[IVY])
        return outputs

    def step(self, state: np.ndarray, steer_cmd_rad: float, speed_target_mps: float, dt_s: float,
             accel_limit_mps2: float = math.inf) -> PlantStep:
        """Advance the plant by one control step with commands held constant.

        Parameters
        ----------
        state
            Current state vector (`STATE_NAMES`); not modified.
        steer_cmd_rad
            Road-wheel steering command, rad (positive left); passes the actuator.
        speed_target_mps
            Speed target of the speed controller, m/s (>= 0).
        dt_s
            Control step, s.
        accel_limit_mps2
            Upper bound on the speed controller's acceleration demand, m/s^2 (negative:
            a braking demand, e.g. from car following; bounded by the vehicle's
            ``max_decel_mps2``); +inf: the PI speed controller alone.

        Returns
        -------
        PlantStep
            New state, end-of-step outputs, and ok / reason. A non-finite command
            or a diverging state gives ``ok=False`` and the last finite state.
        """
        x0 = self._check_state(state)
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
        delay = self.vehicle.steer_delay_s
        if delay > 0.0 and delay > (DELAY_SLOTS - 2) * dt_s:
            raise ValueError(
                f"steer_delay_s={delay} needs more than {DELAY_SLOTS - 2} steps of history at dt_s={dt_s}"
            )
        out = np.empty(N_STATE)
        aux = np.zeros(_N_AUX)
        cmd_ok = (math.isfinite(steer_cmd_rad) and math.isfinite(speed_target_mps)
                  and not math.isnan(accel_limit_mps2))
        if cmd_ok:
            code = _advance(x0, self._p, self._tp, float(steer_cmd_rad), max(0.0, float(speed_target_mps)),
                            float(accel_limit_mps2), float(dt_s), self.n_substeps(dt_s), out, aux)
        else:
            # outputs at the unchanged state, actuator told to hold its angle
            code = _advance(x0, self._p, self._tp, float(x0[ISTEER]), float(x0[IVX]), math.inf, float(dt_s), 0,
                            out, aux)
            code = 5
        if code != 0:
            logger.debug("plant guard: %s", _REASONS[code])
        return PlantStep(state=out, outputs=self._outputs(out, aux), ok=code == 0, reason=_REASONS[code])
