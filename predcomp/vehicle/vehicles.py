"""Vehicle parameter sets: the true plant's parameters and their named presets.

This module owns `VehicleParams` (everything the nonlinear plant needs: mass and
geometry, load transfer, aerodynamics, drivetrain split, steering actuator, tyre),
the named presets with their published sources, lookup by name (`preset`), and
`bicycle_params`, the *true* linearisation of a preset into the MPC's single-track
parameters (axle cornering stiffness = slope of the Pacejka curve at zero slip at
the static axle load). The MPC's deliberately defective model is derived from that
with `predcomp.vehicle.bicycle.apply_mismatch`.

Every preset states in its ``source`` field which numbers come from where; numbers
not found in a source are marked there as assumed typical values.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from typing import Any

from predcomp.errors import UsageError
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.tire import TyreParams

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """Parameters of the double-track plant (SI units; positions relative to the CG).

    Attributes
    ----------
    name, source
        Preset name and where its numbers come from.
    mass_kg, yaw_inertia_kgm2
        Total mass and yaw moment of inertia about the CG.
    cg_to_front_m, cg_to_rear_m
        Horizontal distances CG to front / rear axle (a, b).
    cg_height_m
        CG height above ground (load transfer).
    track_front_m, track_rear_m
        Track widths.
    wheel_radius_m, wheel_inertia_kgm2
        Effective rolling radius and spin inertia of one wheel.
    length_m, width_m, front_overhang_m
        Body dimensions; front overhang = front bumper to front axle (SUMO positions
        are the front bumper).
    roll_stiffness_front_fraction
        Share of the roll stiffness (and so of the lateral load transfer) at the front.
    load_transfer_lag_s
        Time constant of the first-order lag between accelerations and load transfer
        (stand-in for pitch/roll dynamics; also breaks the algebraic loop).
    drag_coeff, frontal_area_m2, air_density_kgpm3
        Aerodynamic drag ``F = 0.5 rho Cd A v^2``.
    engine_power_w
        Maximum drive power at the wheels.
    max_accel_mps2, max_decel_mps2
        Acceleration / deceleration limits of the speed controller.
    drive_front_fraction, brake_front_fraction
        Share of drive / brake torque on the front axle (split equally left/right).
    steer_lag_s, steer_rate_max_radps, steer_max_rad, steer_delay_s
        Steering actuator (road-wheel angle): first-order lag time constant, rate
        limit, angle limit and transport delay.
    compliance_steer_front_deg_per_kn, compliance_steer_rear_deg_per_kn
        Lateral-force compliance steer of the suspension and steering, per kN of the
        axle's lateral force: the front wheels steer out of the turn, the rear wheels
        into it (both add understeer; Gillespie 1992 sec. 6.4). Needs tyre relaxation.
    tyre
        Tyre coefficients (all four tyres alike).
    """

    name: str
    source: str
    mass_kg: float
    yaw_inertia_kgm2: float
    cg_to_front_m: float
    cg_to_rear_m: float
    cg_height_m: float
    track_front_m: float
    track_rear_m: float
    wheel_radius_m: float
    wheel_inertia_kgm2: float
    length_m: float
    width_m: float
    front_overhang_m: float
    roll_stiffness_front_fraction: float = 0.55
    load_transfer_lag_s: float = 0.1
    drag_coeff: float = 0.3
    frontal_area_m2: float = 2.0
    air_density_kgpm3: float = 1.2
    engine_power_w: float = 120e3
    max_accel_mps2: float = 3.0
    max_decel_mps2: float = 8.0
    drive_front_fraction: float = 1.0
    brake_front_fraction: float = 0.7
    steer_lag_s: float = 0.08
    steer_rate_max_radps: float = 0.5
    steer_max_rad: float = 0.6
    steer_delay_s: float = 0.0
    compliance_steer_front_deg_per_kn: float = 0.0
    compliance_steer_rear_deg_per_kn: float = 0.0
    tyre: TyreParams = field(default_factory=TyreParams)

    def __post_init__(self) -> None:
        problems = []
        positive = (
            "mass_kg", "yaw_inertia_kgm2", "cg_to_front_m", "cg_to_rear_m", "cg_height_m",
            "track_front_m", "track_rear_m", "wheel_radius_m", "wheel_inertia_kgm2",
            "length_m", "width_m", "load_transfer_lag_s", "air_density_kgpm3",
            "engine_power_w", "max_accel_mps2", "max_decel_mps2", "steer_lag_s",
            "steer_rate_max_radps", "steer_max_rad",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                problems.append(f"{name} must be finite and > 0, got {value!r}")
        for name in ("front_overhang_m", "drag_coeff", "frontal_area_m2", "steer_delay_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                problems.append(f"{name} must be finite and >= 0, got {value!r}")
        for name in ("roll_stiffness_front_fraction", "drive_front_fraction", "brake_front_fraction"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                problems.append(f"{name} must be in [0, 1], got {value!r}")
        for name in ("compliance_steer_front_deg_per_kn", "compliance_steer_rear_deg_per_kn"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and -2.0 <= value <= 2.0):
                problems.append(f"{name} must be in [-2, 2] deg/kN, got {value!r}")
        if not isinstance(self.tyre, TyreParams):
            problems.append(f"tyre must be TyreParams, got {type(self.tyre).__name__}")
        elif (self.compliance_steer_front_deg_per_kn or self.compliance_steer_rear_deg_per_kn) and not (
                self.tyre.relaxation_length_lat_m > 0.0 and self.tyre.relaxation_length_long_m > 0.0):
            problems.append("compliance steer needs tyre relaxation lengths > 0 (the steer follows the relaxed "
                            "forces)")
        if problems:
            raise ValueError(f"invalid VehicleParams {self.name!r}: " + "; ".join(problems))

    @property
    def wheelbase_m(self) -> float:
        """Wheelbase a + b, m."""
        return self.cg_to_front_m + self.cg_to_rear_m

    @property
    def compliance_steer_front_rad_per_n(self) -> float:
        """Front compliance steer in SI units, rad/N."""
        return math.radians(self.compliance_steer_front_deg_per_kn) / 1000.0

    @property
    def compliance_steer_rear_rad_per_n(self) -> float:
        """Rear compliance steer in SI units, rad/N."""
        return math.radians(self.compliance_steer_rear_deg_per_kn) / 1000.0

    @property
    def static_axle_loads_n(self) -> tuple[float, float]:
        """Static (front, rear) axle loads, N: m g b / L, m g a / L."""
        w = self.mass_kg * GRAVITY_MPS2
        return w * self.cg_to_rear_m / self.wheelbase_m, w * self.cg_to_front_m / self.wheelbase_m


def bicycle_params(v: VehicleParams) -> BicycleParams:
    """The plant's true linear single-track parameters.

    Axle cornering stiffness = 2 x dFy/dalpha at alpha = 0 of the tyre's Pacejka
    curve at the static wheel load (no load transfer, no longitudinal slip), seen
    through the axle's compliance steer A: ``C / (1 + C A)`` at the front (the wheels
    steer out of the turn by A Fy), ``C / (1 - C A)`` at the rear; the steering lag
    is copied from the actuator.

    Parameters
    ----------
    v
        Vehicle parameters.

    Returns
    -------
    BicycleParams
        Per-axle cornering stiffnesses in N/rad.
    """
    fz_front, fz_rear = v.static_axle_loads_n
    c_front = 2.0 * v.tyre.cornering_stiffness_npr(fz_front / 2.0)
    c_rear = 2.0 * v.tyre.cornering_stiffness_npr(fz_rear / 2.0)
    return BicycleParams(
        mass_kg=v.mass_kg,
        yaw_inertia_kgm2=v.yaw_inertia_kgm2,
        cg_to_front_m=v.cg_to_front_m,
        cg_to_rear_m=v.cg_to_rear_m,
        cornering_stiffness_front_npr=c_front / (1.0 + c_front * v.compliance_steer_front_rad_per_n),
        cornering_stiffness_rear_npr=c_rear / (1.0 - c_rear * v.compliance_steer_rear_rad_per_n),
        steer_lag_s=v.steer_lag_s,
    )


def _pky1_for(stiffness_npr: float, fz_n: float, fz0_n: float, pky2: float) -> float:
    """p_Ky1 such that one tyre has cornering stiffness `stiffness_npr` at load `fz_n`."""
    q = fz_n / (pky2 * fz0_n)
    return stiffness_npr / (fz0_n * 2.0 * q / (1.0 + q * q))  # inverse of Pacejka 2012 eq. 4.E25


def _pky2_for_ratio(fz1_n: float, fz2_n: float, ratio: float, fz0_n: float) -> float:
    """p_Ky2 such that K_y(fz1) / K_y(fz2) = ratio for the eq. 4.E25 load curve.

    From fz1 (k^2 + fz2^2) = ratio fz2 (k^2 + fz1^2), k = p_Ky2 Fz0.
    """
    k2 = fz1_n * fz2_n * (ratio * fz1_n - fz2_n) / (fz1_n - ratio * fz2_n)
    if not k2 > 0.0:
        raise ValueError("cornering stiffness ratio not reachable with the eq. 4.E25 load curve")
    return math.sqrt(k2) / fz0_n


# Tyre curve shapes (C, E) and longitudinal stiffness p_Kx1 of all presets: the
# CommonRoad tyre set (Althoff & Wuersching, "CommonRoad: Vehicle Models", 2020,
# Tab. 7; values from the ADAMS handbook), pure-slip coefficients without camber.
_CR_TYRE = dict(
    lat_shape_c=1.3507,
    lat_curvature_e=-0.0074722,
    long_stiffness_per_load=22.303,
    long_shape_c=1.6411,
    long_curvature_e=0.46403,
)
_CR_SOURCE = (
    "tyre shapes C_y=1.3507, E_y=-0.0074722, C_x=1.6411, E_x=0.46403, p_Kx1=22.303: "
    "CommonRoad tyre set (Althoff & Wuersching, CommonRoad: Vehicle Models, 2020, Tab. 7, "
    "from the ADAMS handbook)"
)
_RELAX_SOURCE = (
    "relaxation lengths 0.15 m (slip ratio) / 0.4 m (slip angle) and rolling resistance "
    "0.012: assumed typical passenger-car magnitudes (Pacejka 2012 ch. 7; Gillespie 1992 ch. 4)"
)


# The published tyre of every preset but the textbook sedan: the MF 6.1 example
# tyre of Pacejka, Tyre and Vehicle Dynamics, 3rd ed. (2012), App. 3 (205/60R15 91V,
# 220 kPa; as redistributed in OpenTire's reference_tire_tvd3.tir), pure-slip,
# zero-camber coefficients at nominal pressure. Shifts (ply steer, conicity) and the
# load dependence of the curvature factors (p_Ey2, p_Ex2) are left out; p_Ky4 = 2.0005
# is taken as 2.
_TVD3 = dict(
    lat_stiffness_load_ratio=1.715,  # p_Ky2
    lat_shape_c=1.338,  # p_Cy1
    lat_curvature_e=-0.8057,  # p_Ey1
    lat_friction=0.8785,  # p_Dy1
    lat_friction_load_slope=-0.06452,  # p_Dy2
    long_stiffness_per_load=21.687,  # p_Kx1
    long_stiffness_load_slope=13.728,  # p_Kx2
    long_stiffness_load_exp=-0.4098,  # p_Kx3
    long_shape_c=1.579,  # p_Cx1
    long_curvature_e=0.11113,  # p_Ex1
    long_friction=1.0422,  # p_Dx1
    long_friction_load_slope=-0.08285,  # p_Dx2
    # first-order relaxation lengths sigma = K / c of the tyre at its nominal load
    # (Pacejka 2012 sec. 7.2): K_x 86.7 kN / c_x 358 kN/m, K_y 53.4 kN/rad / c_y 102.7 kN/m
    relaxation_length_long_m=0.24,
    relaxation_length_lat_m=0.52,
    rolling_resistance_coeff=0.007,  # q_sy1
)
_TVD3_KY_PER_LOAD = 15.324 * math.sin(2.0 * math.atan(1.0 / 1.715))  # K_y / Fz0 of the book tyre, 1/rad
# Cornering stiffness per load that every passenger preset is given, K_y / Fz = 21.92 /rad
# at its nominal load: the CommonRoad passenger-car tyre set's p_Ky1 (Althoff &
# Wuersching 2020, Tab. 7, from the ADAMS handbook), the set the CommonRoad vehicle
# parameters (Ford Escort, BMW 320i) come with. The 1990s 205/60R15 of the book has
# 13.3 /rad; the factor is the Magic Formula's scaling lambda_Ky.
_KY_PER_LOAD = 21.92


def _published_tyre(mass_kg: float) -> TyreParams:
    """The book tyre with its nominal load scaled to the car (lambda_Fz0) and lambda_Ky applied."""
    fz0 = mass_kg * GRAVITY_MPS2 / 4.0  # mean static wheel load
    pky1 = _KY_PER_LOAD / math.sin(2.0 * math.atan(1.0 / _TVD3["lat_stiffness_load_ratio"]))
    return TyreParams(nominal_load_n=fz0, lat_stiffness_peak_per_rad=pky1, **_TVD3)


_TYRE_SOURCE = (
    "tyre: Magic Formula 6.1 example tyre 205/60R15 of Pacejka, Tyre and Vehicle Dynamics, 3rd ed., "
    "2012, App. 3 (p_Cy1 1.338, p_Dy1 0.8785, p_Dy2 -0.06452, p_Ey1 -0.8057, p_Ky2 1.715, p_Cx1 1.579, "
    "p_Dx1 1.0422, p_Dx2 -0.08285, p_Ex1 0.11113, p_Kx1-3 21.687/13.728/-0.4098, q_sy1 0.007; relaxation "
    "lengths 0.24/0.52 m from its carcass stiffnesses), nominal load scaled to the car's mean static wheel "
    "load, cornering stiffness scaled (lambda_Ky 1.64) to K_y/Fz = 21.92 /rad, the CommonRoad tyre set's "
    "p_Ky1 (Althoff & Wuersching 2020, Tab. 7). "
)
_COMPLIANCE_SOURCE = (
    "Lateral-force compliance steer 0.15 deg/kN front (out of the turn) and 0.05 deg/kN rear (into it): "
    "assumed typical magnitudes, not measured for this car (the rigid-body tyre model alone gives a "
    "D-segment car < 0.5 deg/g; compliance and roll steer supply the rest of a production car's "
    "understeer budget, Bundorf & Leffert, SAE 760713, 1976). "
)


# the values _COMPLIANCE_SOURCE states; the steering actuator of every published-data
# preset is VehicleParams' default (lag 0.08 s, 0.5 rad/s, 0.6 rad: the MPC's defaults)
_TYPICAL_COMPLIANCE = dict(compliance_steer_front_deg_per_kn=0.15, compliance_steer_rear_deg_per_kn=0.05)


def _roll_share(k_spring_f: float, k_spring_r: float, track_f: float, track_r: float) -> float:
    """Front share of the roll stiffness from axle spring rates (per wheel, N/m) and tracks."""
    kf, kr = k_spring_f * track_f ** 2, k_spring_r * track_r ** 2
    return kf / (kf + kr)


def _d_class_sedan() -> VehicleParams:
    m = 1093.2952334674046
    return VehicleParams(
        name="d_class_sedan",
        source=(
            "BMW 320i, CommonRoad vehicle 2 (Althoff & Wuersching, CommonRoad: Vehicle Models, 2020, "
            "parameters_vehicle2; from US DOT / NHTSA vehicle dynamics data): m, Iz, a, b, CG height, "
            "tracks, rolling radius 0.344 m, wheel inertia 1.7 kg m^2, length/width, rear drive, 66 % front "
            "braking; roll stiffness share 0.56 front from its spring rates (24.5/19.6 kN/m) and tracks. "
            + _TYRE_SOURCE + _COMPLIANCE_SOURCE + "Assumed typical: Cd 0.36, frontal area 1.9 m^2, "
            "95 kW, 0.85 m front overhang, steering actuator lag 0.08 s, rate 0.5 rad/s, limit 0.6 rad "
            "(the MPC's defaults; CommonRoad's 0.4 rad/s belongs to its kinematic input)."
        ),
        mass_kg=m,
        yaw_inertia_kgm2=1791.5995300122856,
        cg_to_front_m=1.1561957064,
        cg_to_rear_m=1.4227170936,
        cg_height_m=0.5748689544000001,
        track_front_m=1.38684,
        track_rear_m=1.36398,
        wheel_radius_m=0.344,
        wheel_inertia_kgm2=1.7,
        length_m=4.508,
        width_m=1.61,
        front_overhang_m=0.85,
        roll_stiffness_front_fraction=_roll_share(24453.137879749014, 19635.504745231297, 1.38684, 1.36398),
        drag_coeff=0.36,
        frontal_area_m2=1.9,
        engine_power_w=95e3,
        drive_front_fraction=0.0,
        brake_front_fraction=0.66,
        **_TYPICAL_COMPLIANCE,
        tyre=_published_tyre(m),
    )


def _compact_car() -> VehicleParams:
    m = 1225.8878467253344
    return VehicleParams(
        name="compact_car",
        source=(
            "Ford Escort, CommonRoad vehicle 1 (Althoff & Wuersching, CommonRoad: Vehicle Models, 2020, "
            "parameters_vehicle1; US DOT vehicle dynamics data): m, Iz, a, b, CG height, tracks, rolling "
            "radius 0.344 m, wheel inertia 1.7 kg m^2, length/width, front drive, 76 % front braking; roll "
            "stiffness share from its (equal) spring rates and tracks. " + _TYRE_SOURCE + _COMPLIANCE_SOURCE
            + "Frontal area 1.8 m^2 within the CarSim Data Manual range for small cars (1.6-1.8 m^2, "
            "Gillespie 2004). Assumed typical: Cd 0.34, 65 kW, 0.80 m front overhang, steering lag 0.08 s, "
            "rate 0.5 rad/s, limit 0.6 rad."
        ),
        mass_kg=m,
        yaw_inertia_kgm2=1538.8533713561394,
        cg_to_front_m=0.88392,
        cg_to_rear_m=1.50876,
        cg_height_m=0.5577840000000001,
        track_front_m=1.389888,
        track_rear_m=1.423416,
        wheel_radius_m=0.344,
        wheel_inertia_kgm2=1.7,
        length_m=4.298,
        width_m=1.674,
        front_overhang_m=0.80,
        roll_stiffness_front_fraction=_roll_share(21898.332429625985, 21898.332429625985, 1.389888, 1.423416),
        drag_coeff=0.34,
        frontal_area_m2=1.8,
        engine_power_w=65e3,
        drive_front_fraction=1.0,
        brake_front_fraction=0.76,
        **_TYPICAL_COMPLIANCE,
        tyre=_published_tyre(m),
    )


def _suv() -> VehicleParams:
    m = 2278.0
    return VehicleParams(
        name="suv",
        source=(
            "Cadillac SRX as parameterised by Althoff & Dolan, Online verification of automated road "
            "vehicles using reachability analysis, IEEE T-RO 2014 (also Drake's BicycleCar defaults): "
            "m=2278 kg, Iz=3210 kg m^2, a=1.292 m, b=1.515 m (its linear axle stiffness 1.08e5 N/rad is "
            "not used: with it the car would be nearly neutral, 0.5 deg/g). " + _TYRE_SOURCE
            + _COMPLIANCE_SOURCE + "Frontal area 2.4 m^2 at the top of the CarSim Data Manual SUV range "
            "(1.8-2.4 m^2, Gillespie 2004). Assumed typical: CG height 0.68 m, tracks 1.62 m, rolling "
            "radius 0.37 m, wheel inertia 2.0 kg m^2, Cd 0.36, 230 kW, 40 % front drive (AWD), 65 % front "
            "braking, roll stiffness 55 % front, body 4.83 x 1.91 m with 0.95 m front overhang, steering "
            "lag 0.08 s, rate 0.5 rad/s, limit 0.6 rad."
        ),
        mass_kg=m,
        yaw_inertia_kgm2=3210.0,
        cg_to_front_m=1.292,
        cg_to_rear_m=1.515,
        cg_height_m=0.68,
        track_front_m=1.62,
        track_rear_m=1.62,
        wheel_radius_m=0.37,
        wheel_inertia_kgm2=2.0,
        length_m=4.83,
        width_m=1.91,
        front_overhang_m=0.95,
        roll_stiffness_front_fraction=0.55,
        drag_coeff=0.36,
        frontal_area_m2=2.4,
        engine_power_w=230e3,
        drive_front_fraction=0.4,
        brake_front_fraction=0.65,
        **_TYPICAL_COMPLIANCE,
        tyre=_published_tyre(m),
    )


def _rwd_rear_biased() -> VehicleParams:
    m = 2108.0
    wheelbase = 2.960
    a = 0.527 * wheelbase  # 47 % of the weight on the front axle
    b = wheelbase - a
    return VehicleParams(
        name="rwd_rear_biased",
        source=(
            "Large rear-driven electric sedan with a rearward weight bias, after the 2013 Tesla Model S P85 "
            "(press and manufacturer figures, not verified here: test mass 2108 kg, 47/53 front/rear axle "
            "loads, wheelbase 2.960 m, tracks 1.662/1.700 m, body 4.978 x 1.964 m, 270 kW). " + _TYRE_SOURCE
            + "No compliance steer, so that this preset is the oversteer-prone end of the set. Assumed: "
            "yaw inertia from k^2 = 0.95 a b (NHTSA-measured cars lie near k^2/ab = 0.9-1.0), CG height "
            "0.46 m (battery in the floor), rolling radius 0.35 m, wheel inertia 1.9 kg m^2, Cd 0.24, "
            "frontal area 2.34 m^2, 60 % front braking, roll stiffness 50 % front, 0.95 m front overhang, "
            "steering lag 0.08 s, rate 0.5 rad/s, limit 0.6 rad."
        ),
        mass_kg=m,
        yaw_inertia_kgm2=0.95 * m * a * b,
        cg_to_front_m=a,
        cg_to_rear_m=b,
        cg_height_m=0.46,
        track_front_m=1.662,
        track_rear_m=1.700,
        wheel_radius_m=0.35,
        wheel_inertia_kgm2=1.9,
        length_m=4.978,
        width_m=1.964,
        front_overhang_m=0.95,
        roll_stiffness_front_fraction=0.50,
        drag_coeff=0.24,
        frontal_area_m2=2.34,
        engine_power_w=270e3,
        drive_front_fraction=0.0,
        brake_front_fraction=0.60,
        tyre=_published_tyre(m),
    )


def _textbook_sedan() -> VehicleParams:
    m, a, b = 1723.0, 1.232, 1.468
    fz_f = m * GRAVITY_MPS2 * b / (a + b) / 2.0
    fz_r = m * GRAVITY_MPS2 * a / (a + b) / 2.0
    cf, cr = 66900.0, 62700.0  # per tyre, N/rad
    fz0 = 4000.0
    pky2 = _pky2_for_ratio(fz_f, fz_r, cf / cr, fz0)
    tyre = TyreParams(
        nominal_load_n=fz0,
        lat_stiffness_peak_per_rad=_pky1_for(cf, fz_f, fz0, pky2),
        lat_stiffness_load_ratio=pky2,
        **_CR_TYRE,
    )
    return VehicleParams(
        name="textbook_sedan",
        source=(
            "The textbook sedan the paper's MPC formulation is built on (kept so the paper's own "
            "parameters can be run; its tyres peak at 10-12 deg of slip and it is nearly neutral, "
            "0.6 deg/g): m=1723 kg, "
            "Iz=4175 kg m^2, a=1.232 m, b=1.468 m and per-tyre cornering stiffness "
            "66900/62700 N/rad front/rear from Gong et al., Model Predictive Control for "
            "Self-Driving Vehicles (BIT Press, 2014), the textbook the paper's MPC follows; "
            "the Pacejka load curve (eq. 4.E25) is fitted to reproduce both stiffnesses at the "
            "static wheel loads. " + _CR_SOURCE + ". Frontal area 2.0 m^2 within the CarSim Data "
            "Manual range for intermediate cars (1.8-2.0 m^2, Gillespie 2004). Assumed typical: "
            "CG height 0.54 m, tracks 1.55 m, rolling radius 0.325 m, wheel inertia 1.2 kg m^2, "
            "Cd 0.30, 140 kW, front drive, 70 % front braking, roll stiffness 55 % front, body "
            "4.85 x 1.84 m with 0.95 m front overhang, steering lag 0.08 s (DESIGN.md sec. 7), "
            "rate 0.5 rad/s, limit 0.6 rad. " + _RELAX_SOURCE + "."
        ),
        mass_kg=m,
        yaw_inertia_kgm2=4175.0,
        cg_to_front_m=a,
        cg_to_rear_m=b,
        cg_height_m=0.54,
        track_front_m=1.55,
        track_rear_m=1.55,
        wheel_radius_m=0.325,
        wheel_inertia_kgm2=1.2,
        length_m=4.85,
        width_m=1.84,
        front_overhang_m=0.95,
        roll_stiffness_front_fraction=0.55,
        drag_coeff=0.30,
        frontal_area_m2=2.0,
        engine_power_w=140e3,
        drive_front_fraction=1.0,
        brake_front_fraction=0.7,
        steer_lag_s=0.08,
        steer_rate_max_radps=0.5,
        steer_max_rad=0.6,
        tyre=tyre,
    )


_PRESETS = {
    "d_class_sedan": _d_class_sedan,
    "compact_car": _compact_car,
    "suv": _suv,
    "rwd_rear_biased": _rwd_rear_biased,
    "textbook_sedan": _textbook_sedan,
}
PRESET_NAMES: tuple[str, ...] = tuple(_PRESETS)
DEFAULT_PRESET = "d_class_sedan"


def preset(name: str) -> VehicleParams:
    """Return the named vehicle preset.

    Parameters
    ----------
    name
        One of `PRESET_NAMES` (hyphens are accepted for underscores).

    Raises
    ------
    UsageError
        If the name is unknown; the message suggests the closest names.
    """
    key = str(name).strip().lower().replace("-", "_")
    if key not in _PRESETS:
        close = difflib.get_close_matches(key, PRESET_NAMES, n=3, cutoff=0.4)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise UsageError(f"unknown vehicle {name!r}{hint} (known: {', '.join(PRESET_NAMES)})")
    return _PRESETS[key]()


def describe(v: VehicleParams) -> dict[str, Any]:
    """Parameters plus derived quantities as a JSON-ready dict (units in the keys).

    Derived: wheelbase, static axle loads, the true axle cornering stiffnesses and
    understeer gradient of `bicycle_params`, the characteristic (or critical) speed.
    """
    out: dict[str, Any] = dataclasses.asdict(v)
    bp = bicycle_params(v)
    fz_f, fz_r = v.static_axle_loads_n
    k = bp.understeer_gradient_s2pm
    out["derived"] = {
        "wheelbase_m": v.wheelbase_m,
        "static_axle_load_front_n": fz_f,
        "static_axle_load_rear_n": fz_r,
        "axle_cornering_stiffness_front_npr": bp.cornering_stiffness_front_npr,
        "axle_cornering_stiffness_rear_npr": bp.cornering_stiffness_rear_npr,
        "understeer_gradient_s2pm": k,
        # Gillespie 1992 eq. 6-17 / 6-18: v_char = sqrt(L/K) (K > 0), v_crit = sqrt(-L/K) (K < 0)
        "characteristic_speed_mps": math.sqrt(v.wheelbase_m / k) if k > 0 else None,
        "critical_speed_mps": math.sqrt(-v.wheelbase_m / k) if k < 0 else None,
        "long_slip_stiffness_front_n": v.tyre.long_slip_stiffness_n(fz_f / 2.0),
    }
    return out
