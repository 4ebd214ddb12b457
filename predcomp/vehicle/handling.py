"""Handling validation of a vehicle: the classic figures beside their typical ranges.

This module owns `validate_vehicle`: it drives the plant through the standard
open-loop tests of `predcomp.vehicle.openloop` and reduces each run to one figure, then
sets each figure beside the range typical for the vehicle's class and says whether
it lies inside. The figures:

- understeer gradient at 0.1-0.4 g and 0.4-0.7 g, ISO 4138 constant radius
  (R = 100 m, speed rising at 0.1 m/s^2): slope of road-wheel angle minus the
  Ackermann angle ``L r / v_x`` over lateral acceleration, deg/g;
- peak lateral acceleration, ramp steer at 80 km/h (ISO 4138 constant speed);
- slip angle at peak lateral force of one tyre at its static load and of each
  axle, the axle with its steady lateral load transfer (quasi-static axle
  characteristic, Pacejka 2012 sec. 1.3), deg;
- yaw-rate response time, ISO 7401 step steer at 80 km/h to 4 m/s^2: from 50 %
  of the steady road-wheel angle to 90 % of the steady yaw rate, s;
- yaw-rate gain at 0.1 Hz and its resonance (frequency and peak / steady ratio),
  from a stepped sine sweep of 0.1-3 Hz at 80 km/h and 0.5 deg road-wheel
  amplitude (least-squares sine fits over whole periods).

The ranges are the project's targets (its review of passenger cars):
tyre peak 4-8 deg of slip, yaw response 0.15-0.35 s, peak a_y 0.8-1.0 g on mu = 1,
understeer at 0.1-0.4 g 1.5-3 deg/g for a D-segment sedan and positive for the
other passenger presets except the oversteer-prone one. Figures without an
established range are reported without one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from predcomp.vehicle.openloop import constant_radius, ramp_steer, simulate, step_steer
from predcomp.vehicle.vehicles import GRAVITY_MPS2, VehicleParams, bicycle_params

TEST_SPEED_MPS = 80.0 / 3.6  # ISO 7401 / ISO 4138 constant-speed tests
CIRCLE_RADIUS_M = 100.0
SWEEP_FREQS_HZ = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.4, 1.6, 1.8, 2.0, 2.5, 3.0)
REVIEW_SOURCE = "predcomp's targets for typical passenger cars (ISO 4138 / 7401 figures of published cars)"

# Understeer range (deg/g, 0.1-0.4 g) by preset; None: no requirement (named below).
_UNDERSTEER_RANGE = {
    "d_class_sedan": (1.5, 3.0),
    "compact_car": (0.0, math.inf),
    "suv": (0.0, math.inf),
}
_EXEMPT = {
    "rwd_rear_biased": "the oversteer-prone preset: no sign required",
    "textbook_sedan": "the paper's textbook car, kept as published",
}


@dataclass(frozen=True)
class Figure:
    """One validation figure: value, unit, the range it is held to and where that comes from."""

    key: str
    label: str
    value: float | None
    unit: str
    low: float | None = None
    high: float | None = None
    source: str = ""
    note: str = ""

    @property
    def verdict(self) -> str:
        """``ok`` inside the range, ``OUT`` outside, ``-`` without a range or a value."""
        if self.value is None or (self.low is None and self.high is None):
            return "-"
        lo = -math.inf if self.low is None else self.low
        hi = math.inf if self.high is None else self.high
        return "ok" if lo <= self.value <= hi else "OUT"

    def as_dict(self) -> dict:
        return {"key": self.key, "label": self.label, "value": self.value, "unit": self.unit,
                "range_low": self.low, "range_high": None if self.high is None or math.isinf(self.high)
                else self.high, "source": self.source, "verdict": self.verdict, "note": self.note}


def understeer_gradients_deg_per_g(v: VehicleParams, mu: float = 1.0) -> dict[str, float | None]:
    """ISO 4138 constant-radius understeer gradient over 0.1-0.4 g and 0.4-0.7 g, deg/g.

    A band the car does not reach (limit or top speed of the run) gives None.
    """
    v_top = math.sqrt(0.85 * GRAVITY_MPS2 * CIRCLE_RADIUS_M * mu)
    df = constant_radius(v, v_top, radius_m=CIRCLE_RADIUS_M, speed_start_mps=5.0, accel_mps2=0.1, mu=mu)
    ay_g = df["lat_accel_mps2"].to_numpy() / GRAVITY_MPS2
    steer = df["steer_rad"].to_numpy()
    ackermann = v.wheelbase_m * df["yaw_rate_radps"].to_numpy() / np.maximum(df["vx_mps"].to_numpy(), 1.0)
    out: dict[str, float | None] = {}
    for lo, hi in ((0.1, 0.4), (0.4, 0.7)):
        band = (ay_g >= lo) & (ay_g <= hi)
        covered = ay_g[band].max() - ay_g[band].min() if band.sum() > 20 else 0.0
        key = f"{lo:g}-{hi:g}"
        if covered < 0.9 * (hi - lo):
            out[key] = None
            continue
        slope = np.polyfit(ay_g[band], steer[band] - ackermann[band], 1)[0]
        out[key] = math.degrees(slope)
    return out


def peak_lateral_accel_g(v: VehicleParams, mu: float = 1.0) -> float:
    """Largest |a_y| of a 2 deg/s road-wheel ramp to 12 deg at 80 km/h, g."""
    df = ramp_steer(v, TEST_SPEED_MPS, math.radians(12.0), steer_rate_radps=math.radians(2.0), mu=mu)
    return float(df["lat_accel_mps2"].abs().max()) / GRAVITY_MPS2


def axle_peak_slip_deg(v: VehicleParams, mu: float = 1.0) -> dict[str, float]:
    """Slip angle at peak lateral force: one tyre at its static load, and each axle.

    The axle carries its steady share of the lateral load transfer: with a_y =
    Fy_axle g / Fz_axle, the wheel loads are Fz/2 -+ m a_y h / t x (roll share),
    solved by fixed-point iteration at each slip angle (pure lateral slip).
    """
    from predcomp.vehicle.tire import tyre_forces

    alphas = np.radians(np.linspace(0.05, 20.0, 800))
    fz_f, fz_r = v.static_axle_loads_n
    out: dict[str, float] = {}
    for axle, fz_axle, track, share in (("front", fz_f, v.track_front_m, v.roll_stiffness_front_fraction),
                                        ("rear", fz_r, v.track_rear_m, 1.0 - v.roll_stiffness_front_fraction)):
        _, fy_tyre = tyre_forces(v.tyre, 0.0, alphas, fz_axle / 2.0, mu)
        out[f"tyre_{axle}"] = math.degrees(alphas[int(np.argmax(fy_tyre))])
        fy = np.zeros_like(alphas)
        for _ in range(60):
            ay = fy * GRAVITY_MPS2 / fz_axle
            dfz = np.minimum(v.mass_kg * ay * v.cg_height_m / track * share, fz_axle / 2.0)
            _, f_out = tyre_forces(v.tyre, 0.0, alphas, fz_axle / 2.0 + dfz, mu)
            _, f_in = tyre_forces(v.tyre, 0.0, alphas, fz_axle / 2.0 - dfz, mu)
            fy = f_out + f_in
        out[f"axle_{axle}"] = math.degrees(alphas[int(np.argmax(fy))])
    return out


def yaw_response_time_s(v: VehicleParams, mu: float = 1.0, ay_target_mps2: float = 4.0) -> float:
    """ISO 7401 step steer response time at 80 km/h: 50 % steer to 90 % steady yaw rate, s."""
    bp = bicycle_params(v)
    speed = TEST_SPEED_MPS
    steer = (bp.wheelbase_m + bp.understeer_gradient_s2pm * speed ** 2) * ay_target_mps2 / speed ** 2
    df = step_steer(v, speed, steer, mu=mu, t_step_s=0.5, duration_s=6.0)
    t = df["time_s"].to_numpy()
    delta = df["steer_rad"].to_numpy()
    r = df["yaw_rate_radps"].to_numpy()
    steady = t >= t[-1] - 1.0
    d_ss, r_ss = delta[steady].mean(), r[steady].mean()
    t50 = np.interp(0.5 * d_ss, delta[t >= 0.5], t[t >= 0.5])
    i90 = int(np.argmax(r >= 0.9 * r_ss))
    t90 = np.interp(0.9 * r_ss, r[i90 - 1:i90 + 1], t[i90 - 1:i90 + 1])
    return float(t90 - t50)


def _sine_amplitude(t: np.ndarray, y: np.ndarray, freq_hz: float) -> complex:
    """Least-squares fit ``y = s sin(wt) + c cos(wt) + offset``; returns the phasor ``s + i c``
    (its modulus is the amplitude, its angle the phase against the sine)."""
    w = 2.0 * math.pi * freq_hz
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (s, c, _), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return complex(s, c)


def yaw_rate_frequency_response(v: VehicleParams, mu: float = 1.0, steer_amp_rad: float = math.radians(0.5),
                                freqs_hz: tuple[float, ...] = SWEEP_FREQS_HZ) -> list[tuple[float, float, float]]:
    """Stepped sine sweep at 80 km/h: (f Hz, |r / delta| 1/s, phase deg) per frequency.

    delta is the actual road-wheel angle (after the actuator); each frequency runs
    2 settling periods (at least 2 s) and fits the next 3 whole periods.
    """
    rows = []
    for f in freqs_hz:
        settle = max(2.0 / f, 2.0)
        fit_len = 3.0 / f

        def steer(t: float, _x: np.ndarray, _o: dict[str, float], f: float = f) -> float:
            return steer_amp_rad * math.sin(2.0 * math.pi * f * t)

        df = simulate(v, steer, lambda t: TEST_SPEED_MPS, TEST_SPEED_MPS, settle + fit_len, mu=mu, dt_s=0.005,
                      name="sine-sweep")
        t = df["time_s"].to_numpy()
        window = t >= settle
        d = _sine_amplitude(t[window], df["steer_rad"].to_numpy()[window], f)
        r = _sine_amplitude(t[window], df["yaw_rate_radps"].to_numpy()[window], f)
        h = r / d
        rows.append((f, abs(h), math.degrees(math.atan2(h.imag, h.real))))
    return rows


def validate_vehicle(v: VehicleParams, mu: float = 1.0, vehicle_class: str | None = None) -> dict:
    """All validation figures of `v` on friction `mu`, JSON-ready.

    `vehicle_class` names the preset whose class ranges apply (a custom vehicle's
    base preset); default: the vehicle's own name.

    Returns
    -------
    dict
        ``vehicle``, ``mu``, ``figures`` (list of `Figure.as_dict`), ``sweep``
        (frequency response rows) and ``all_ok`` (every figure with a range inside it).
    """
    us = understeer_gradients_deg_per_g(v, mu)
    slips = axle_peak_slip_deg(v, mu)
    sweep = yaw_rate_frequency_response(v, mu)
    gains = np.array([g for _, g, _ in sweep])
    steady_gain = float(gains[0])
    i_peak = int(np.argmax(gains))
    resonance = (sweep[i_peak][0], float(gains[i_peak] / steady_gain)) if i_peak > 0 else (None, 1.0)
    cls = vehicle_class or v.name
    us_range = _UNDERSTEER_RANGE.get(cls)
    us_note = _EXEMPT.get(cls, "" if us_range else "no class range known")
    if cls != v.name:
        us_note = f"class of {cls}" + (f"; {us_note}" if us_note else "")
    figures = [
        Figure("understeer_0p1_0p4g_deg_per_g", "understeer gradient, 0.1-0.4 g (ISO 4138, R 100 m)",
               us["0.1-0.4"], "deg/g", *(us_range or (None, None)),
               REVIEW_SOURCE if us_range else "", us_note),
        Figure("understeer_0p4_0p7g_deg_per_g", "understeer gradient, 0.4-0.7 g (ISO 4138, R 100 m)",
               us["0.4-0.7"], "deg/g", note="" if us["0.4-0.7"] is not None else "band not reached"),
        Figure("peak_lat_accel_g", "peak lateral acceleration (ramp steer, 80 km/h)",
               peak_lateral_accel_g(v, mu), "g", 0.8 * mu, 1.0 * mu, REVIEW_SOURCE),
        Figure("tyre_peak_slip_front_deg", "tyre peak slip angle, front static load", slips["tyre_front"],
               "deg", 4.0, 8.0, REVIEW_SOURCE),
        Figure("tyre_peak_slip_rear_deg", "tyre peak slip angle, rear static load", slips["tyre_rear"],
               "deg", 4.0, 8.0, REVIEW_SOURCE),
        Figure("axle_peak_slip_front_deg", "axle slip angle at peak force, front (with load transfer)",
               slips["axle_front"], "deg"),
        Figure("axle_peak_slip_rear_deg", "axle slip angle at peak force, rear (with load transfer)",
               slips["axle_rear"], "deg"),
        Figure("yaw_response_time_s", "yaw-rate response time (ISO 7401 step, 80 km/h, 4 m/s^2)",
               yaw_response_time_s(v, mu), "s", 0.15, 0.35, REVIEW_SOURCE),
        Figure("yaw_gain_steady_1ps", "yaw-rate gain r/delta at 0.1 Hz (80 km/h)", steady_gain, "1/s"),
        Figure("yaw_resonance_hz", "yaw-rate gain resonance frequency (sine sweep)", resonance[0], "Hz",
               note="" if resonance[0] is not None else "no peak above the 0.1 Hz gain"),
        Figure("yaw_resonance_ratio", "yaw-rate gain peak / 0.1 Hz gain", resonance[1], "-"),
    ]
    return {
        "vehicle": v.name,
        "mu": mu,
        "figures": [f.as_dict() for f in figures],
        "sweep": [{"freq_hz": f, "yaw_gain_1ps": g, "phase_deg": p} for f, g, p in sweep],
        "all_ok": all(f.verdict != "OUT" for f in figures),
    }


def format_validation(result: dict) -> str:
    """The validation figures as a plain-text table."""
    lines = [f"{result['vehicle']} (mu = {result['mu']:g})"]
    for f in result["figures"]:
        value = "n/a" if f["value"] is None else f"{f['value']:.3f}"
        rng = _range_text(f["range_low"], f["range_high"], dash="-")
        extra = "; ".join(x for x in (f["source"], f["note"]) if x)
        lines.append(f"  {f['label']:<58} {value:>8} {f['unit']:<6} {rng:<9} {f['verdict']:<3}"
                     + (f"  ({extra})" if extra else ""))
    return "\n".join(lines)


def _range_text(lo: float | None, hi: float | None, dash: str = "–") -> str:
    """``"1.5–3"``, ``"> 0"`` (no upper bound) or ``""`` (no range)."""
    if lo is None and hi is None:
        return ""
    return f"> {lo:g}" if hi is None else f"{lo:g}{dash}{hi:g}"


def validation_markdown(results: list[dict]) -> str:
    """One Markdown table of several vehicles' figures (rows) and the ranges they are held to.

    The range column gives the range most vehicles are held to; a vehicle held to
    another one (or to none, "no range") says so in its cell; ✗ marks a figure outside.
    """
    from collections import Counter

    names = [r["vehicle"] for r in results]
    lines = ["| figure | unit | range | " + " | ".join(f"`{n}`" for n in names) + " |",
             "|" + "---|" * (3 + len(names))]
    for i, f0 in enumerate(results[0]["figures"]):
        ranges = [_range_text(r["figures"][i]["range_low"], r["figures"][i]["range_high"]) for r in results]
        row_range = Counter(ranges).most_common(1)[0][0]
        cells = []
        for r, rng in zip(results, ranges):
            f = r["figures"][i]
            text = "n/a" if f["value"] is None else f"{f['value']:.2f}"
            if f["verdict"] == "OUT":
                text += " ✗"
            if rng != row_range:
                text += f" ({rng})" if rng else " (no range)"
            cells.append(text)
        lines.append(f"| {f0['label']} | {f0['unit']} | {row_range} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
