"""Open-loop handling manoeuvres on the plant (ISO 7401 / ISO 4138 style).

This module owns the classic vehicle-dynamics test inputs: step steer and
single-period sine steer (ISO 7401 transient response), steer ramp at constant
speed and constant-radius driving with slowly rising speed (ISO 4138 steady-state
circular driving). Each runs the plant from steady straight running and returns a
`pandas.DataFrame`, one row per sample, with units in the column names (see
`COLUMNS`); ``df.attrs`` holds the manoeuvre, vehicle, mu, ``ok`` and ``reason``
(a run the divergence guard ended stops early with ``ok=False``). Writing files is
the caller's job. The constant-radius run uses a small curvature controller to
hold the circle; the others are genuinely open loop in steering.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
import pandas as pd

from predcomp.vehicle.plant import IVX, IVY, IX, IY, IYAW, IYAWRATE, WHEELS, Plant
from predcomp.vehicle.vehicles import VehicleParams, bicycle_params

logger = logging.getLogger(__name__)

MANEUVERS: tuple[str, ...] = ("step-steer", "sine-steer", "constant-radius", "ramp-steer")

COLUMNS: tuple[str, ...] = (
    ("time_s", "steer_cmd_rad", "steer_rad", "yaw_rate_radps", "lat_accel_mps2", "long_accel_mps2",
     "vx_mps", "vy_mps", "speed_mps", "speed_target_mps", "sideslip_rad", "x_m", "y_m", "yaw_rad")
    + tuple(f"slip_ratio_{w}" for w in WHEELS)
    + tuple(f"slip_angle_{w}_rad" for w in WHEELS)
    + tuple(f"fz_{w}_n" for w in WHEELS)
    + tuple(f"fx_{w}_n" for w in WHEELS)
    + tuple(f"fy_{w}_n" for w in WHEELS)
    + ("drive_torque_nm", "brake_torque_nm")
)
_STATE_COLS = {"vx_mps": IVX, "vy_mps": IVY, "x_m": IX, "y_m": IY, "yaw_rad": IYAW, "yaw_rate_radps": IYAWRATE}

# steer(t, state, outputs) -> road-wheel command (rad); speed(t) -> target (m/s)
SteerLaw = Callable[[float, np.ndarray, dict[str, float]], float]


def _check(name: str, value: float, lo: float = 0.0, inclusive: bool = False) -> None:
    ok = math.isfinite(value) and (value >= lo if inclusive else value > lo)
    if not ok:
        raise ValueError(f"{name} must be finite and {'>=' if inclusive else '>'} {lo}, got {value}")


def simulate(vehicle: VehicleParams, steer: SteerLaw, speed_target: Callable[[float], float],
             speed0_mps: float, duration_s: float, *, mu: float = 1.0, dt_s: float = 0.01,
             name: str = "custom",
             stop: Callable[[float, np.ndarray, dict[str, float]], str | None] | None = None) -> pd.DataFrame:
    """Run the plant from steady straight running under given input laws.

    Parameters
    ----------
    vehicle
        Vehicle parameters.
    steer
        ``steer(t_s, state, outputs) -> steer_cmd_rad`` evaluated at the start of
        each step (zero-order hold over the step).
    speed_target
        ``speed_target(t_s) -> m/s``.
    speed0_mps
        Initial speed, m/s.
    duration_s, dt_s
        Run length and sample / control step, s.
    mu
        Road friction coefficient.
    name
        Manoeuvre name for ``df.attrs``.
    stop
        Optional ``stop(t_s, state, outputs) -> reason | None`` checked after each
        step; a reason ends the run early with ``ok=True`` (an expected end, e.g.
        the limit of adhesion reached).

    Returns
    -------
    pandas.DataFrame
        `COLUMNS`, first row at t = 0; ``attrs``: maneuver, vehicle, mu, ok, reason.
    """
    _check("duration_s", duration_s)
    _check("dt_s", dt_s)
    _check("speed0_mps", speed0_mps, inclusive=True)
    plant = Plant(vehicle, mu=mu)
    n = int(round(duration_s / dt_s))
    x = plant.initial_state(0.0, 0.0, 0.0, speed0_mps)
    data = np.full((n + 1, len(COLUMNS)), np.nan)
    col = {c: i for i, c in enumerate(COLUMNS)}
    out_cols = [c for c in COLUMNS if c not in _STATE_COLS and c not in ("time_s", "steer_cmd_rad",
                                                                          "speed_target_mps")]

    def record(k: int, t: float, state: np.ndarray, outputs: dict[str, float], cmd: float, vt: float) -> None:
        row = data[k]
        row[col["time_s"]] = t
        row[col["steer_cmd_rad"]] = cmd
        row[col["speed_target_mps"]] = vt
        for c, i in _STATE_COLS.items():
            row[col[c]] = state[i]
        for c in out_cols:
            row[col[c]] = outputs[c]

    vt = float(speed_target(0.0))
    outputs = plant.evaluate(x, 0.0, vt)
    cmd = float(steer(0.0, x, outputs))
    record(0, 0.0, x, plant.evaluate(x, cmd, vt), cmd, vt)
    ok, reason, last = True, "ok", n
    for k in range(n):
        t = k * dt_s
        vt = float(speed_target(t))
        cmd = float(steer(t, x, outputs))
        res = plant.step(x, cmd, vt, dt_s)
        x, outputs = res.state, res.outputs
        record(k + 1, (k + 1) * dt_s, x, outputs, cmd, vt)
        if not res.ok:
            ok, reason, last = False, res.reason, k + 1
            logger.warning("%s: stopped at t=%.2f s: %s", name, (k + 1) * dt_s, res.reason)
            break
        if stop is not None:
            why = stop((k + 1) * dt_s, x, outputs)
            if why:
                reason, last = why, k + 1
                logger.info("%s: ended at t=%.2f s: %s", name, (k + 1) * dt_s, why)
                break
    df = pd.DataFrame(data[: last + 1], columns=list(COLUMNS))
    df.attrs.update(maneuver=name, vehicle=vehicle.name, mu=mu, ok=ok, reason=reason)
    return df


def step_steer(vehicle: VehicleParams, speed_mps: float, steer_rad: float = math.radians(1.0), *,
               mu: float = 1.0, t_step_s: float = 0.5, duration_s: float = 5.0, dt_s: float = 0.01) -> pd.DataFrame:
    """ISO 7401 step steer: command jumps from 0 to `steer_rad` at `t_step_s`.

    The actuator's lag and rate limit shape the actual road-wheel angle (ISO 7401
    asks for a 0.1-0.15 s rise of the steering-wheel angle).
    """
    _check("speed_mps", speed_mps)

    def steer(t: float, _x: np.ndarray, _o: dict[str, float]) -> float:
        return steer_rad if t >= t_step_s - 1e-12 else 0.0

    return simulate(vehicle, steer, lambda t: speed_mps, speed_mps, duration_s, mu=mu, dt_s=dt_s, name="step-steer")


def sine_steer(vehicle: VehicleParams, speed_mps: float, steer_rad: float = math.radians(1.0), *,
               freq_hz: float = 0.5, periods: int = 1, mu: float = 1.0, t_start_s: float = 0.5,
               duration_s: float | None = None, dt_s: float = 0.01) -> pd.DataFrame:
    """ISO 7401 sinusoidal input: `periods` full sine periods of amplitude `steer_rad`."""
    _check("speed_mps", speed_mps)
    _check("freq_hz", freq_hz)
    if periods < 1:
        raise ValueError(f"periods must be >= 1, got {periods}")
    t_end = t_start_s + periods / freq_hz
    if duration_s is None:
        duration_s = t_end + 3.0

    def steer(t: float, _x: np.ndarray, _o: dict[str, float]) -> float:
        if t_start_s <= t < t_end:
            return steer_rad * math.sin(2.0 * math.pi * freq_hz * (t - t_start_s))
        return 0.0

    return simulate(vehicle, steer, lambda t: speed_mps, speed_mps, duration_s, mu=mu, dt_s=dt_s, name="sine-steer")


def ramp_steer(vehicle: VehicleParams, speed_mps: float, steer_max_rad: float = math.radians(20.0), *,
               steer_rate_radps: float = math.radians(2.0), mu: float = 1.0, t_start_s: float = 0.5,
               hold_s: float = 1.0, dt_s: float = 0.01) -> pd.DataFrame:
    """ISO 4138 constant-speed method: slow steer ramp from 0 to `steer_max_rad`.

    The speed controller holds `speed_mps`; lateral acceleration vs steer angle
    traces the handling curve up to saturation.
    """
    _check("speed_mps", speed_mps)
    _check("steer_rate_radps", steer_rate_radps)
    duration = t_start_s + abs(steer_max_rad) / steer_rate_radps + hold_s
    sign = 1.0 if steer_max_rad >= 0 else -1.0

    def steer(t: float, _x: np.ndarray, _o: dict[str, float]) -> float:
        return sign * min(abs(steer_max_rad), max(0.0, t - t_start_s) * steer_rate_radps)

    return simulate(vehicle, steer, lambda t: speed_mps, speed_mps, duration, mu=mu, dt_s=dt_s, name="ramp-steer")


def constant_radius(vehicle: VehicleParams, speed_mps: float, radius_m: float = 40.0, *,
                    speed_start_mps: float = 5.0, accel_mps2: float = 0.2, mu: float = 1.0,
                    hold_s: float = 2.0, dt_s: float = 0.01) -> pd.DataFrame:
    """ISO 4138 constant-radius method: hold a left circle while speed rises slowly.

    The steering is a feedforward from the linear model, ``delta = (L + K v^2) / R``,
    plus an integral on the curvature error ``1/R - r/v`` and a damped radial-position
    correction, so that the circle is held into the nonlinear range. Speed rises from
    `speed_start_mps` to `speed_mps` at `accel_mps2`; the run ends early (``ok``
    stays True, ``reason`` says so) once the car drifts more than 5 % off the radius.
    """
    _check("speed_mps", speed_mps)
    _check("radius_m", radius_m)
    _check("accel_mps2", accel_mps2)
    bp = bicycle_params(vehicle)
    wheelbase, k_us = bp.wheelbase_m, bp.understeer_gradient_s2pm
    v0 = min(speed_start_mps, speed_mps)
    duration = (speed_mps - v0) / accel_mps2 + hold_s
    centre = (0.0, radius_m)  # start at the origin heading +x, turning left
    # integral gain (rad per unit of integrated curvature error times distance) and a
    # critically damped radial-position loop in arc length: k_d = 2 sqrt(k_pos)
    ki, k_pos = 0.3, 0.002
    k_d = 2.0 * math.sqrt(k_pos)
    integ = [0.0]

    def steer(t: float, x: np.ndarray, _o: dict[str, float]) -> float:
        vx = max(x[IVX], 1.0)
        dx, dy = x[IX] - centre[0], x[IY] - centre[1]
        dist = math.hypot(dx, dy)
        c, s = math.cos(x[IYAW]), math.sin(x[IYAW])
        vxw, vyw = x[IVX] * c - x[IVY] * s, x[IVX] * s + x[IVY] * c
        radial_slope = (vxw * dx + vyw * dy) / (dist * vx)  # d(dist)/ds
        kappa_des = 1.0 / radius_m + k_pos * (dist - radius_m) + k_d * radial_slope
        integ[0] += (kappa_des - x[IYAWRATE] / vx) * vx * dt_s
        return (wheelbase + k_us * vx * vx) * kappa_des + ki * integ[0]

    def speed(t: float) -> float:
        return min(speed_mps, v0 + accel_mps2 * t)

    def stop(t: float, x: np.ndarray, _o: dict[str, float]) -> str | None:
        dist = math.hypot(x[IX] - centre[0], x[IY] - centre[1])
        if t > 5.0 and abs(dist - radius_m) > 0.05 * radius_m:
            return f"limit: cannot hold the {radius_m:g} m radius (off by {dist - radius_m:+.1f} m)"
        return None

    df = simulate(vehicle, steer, speed, v0, duration, mu=mu, dt_s=dt_s, name="constant-radius", stop=stop)
    df.attrs["radius_m"] = radius_m
    return df


def run_maneuver(kind: str, vehicle: VehicleParams, speed_mps: float, *, mu: float = 1.0,
                 steer_rad: float | None = None, **kwargs: float) -> pd.DataFrame:
    """Dispatch by name (`MANEUVERS`); `steer_rad` is the amplitude / ramp end."""
    if kind == "step-steer":
        return step_steer(vehicle, speed_mps, steer_rad if steer_rad is not None else math.radians(1.0), mu=mu, **kwargs)
    if kind == "sine-steer":
        return sine_steer(vehicle, speed_mps, steer_rad if steer_rad is not None else math.radians(1.0), mu=mu, **kwargs)
    if kind == "ramp-steer":
        return ramp_steer(vehicle, speed_mps, steer_rad if steer_rad is not None else math.radians(20.0), mu=mu, **kwargs)
    if kind == "constant-radius":
        return constant_radius(vehicle, speed_mps, mu=mu, **kwargs)
    raise ValueError(f"unknown manoeuvre {kind!r}; expected one of {', '.join(MANEUVERS)}")
