"""Tyre force model: Pacejka Magic Formula with normalised-slip combined slip.

This module owns the tyre: its parameters (`TyreParams`), the pure-slip Magic
Formula curves for longitudinal and lateral force with a load-dependent peak
``D = mu * Fz``, the combination of longitudinal and lateral slip, and the
kinematic slip definitions (slip ratio, slip angle) with a speed floor so they stay
finite at standstill. The scalar kernels are numba-compiled (`@njit`, fastmath off,
deterministic) so the vehicle plant can call them on its hot path; `tyre_forces`
is the vectorised numpy entry point for tests and analysis.

Sign conventions (wheel frame, x forward along the wheel heading, y to the left):
slip ratio ``kappa > 0`` when the wheel turns faster than it travels (driving) and
gives ``Fx > 0``; slip angle ``alpha > 0`` when the wheel travels to the right of
its heading (``v_y < 0``) and gives ``Fy > 0`` (a force to the left).

Combined slip uses the normalised-slip method of Bakker, Nyborg & Pacejka (1987,
SAE 870421, there with theoretical slip): each slip is normalised by the slip at
which its pure-slip curve peaks, both force curves are evaluated at the norm of the
normalised slip vector, and each is weighted by its share of it. Pure slip is
reproduced exactly and the resultant force stays within the friction ellipse of
the two peaks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

# Index of each tyre coefficient in the packed float array the numba kernels take.
TP_FZ0 = 0  # nominal load, N
TP_PKY1 = 1  # peak of K_y / Fz0, 1/rad
TP_PKY2 = 2  # load of peak K_y / Fz0
TP_CY = 3
TP_EY = 4
TP_UMY = 5  # B*alpha at the lateral peak (derived)
TP_PKX1 = 6  # K_x / Fz
TP_CX = 7
TP_EX = 8
TP_UMX = 9  # B*kappa at the longitudinal peak (derived)
TP_PDY1 = 10  # lateral friction at Fz0 (multiplies the road's mu)
TP_PDY2 = 11  # its variation with load
TP_PDX1 = 12  # longitudinal friction at Fz0
TP_PDX2 = 13
TP_PKX2 = 14  # variation of K_x / Fz with load
TP_PKX3 = 15  # exponent of K_x / Fz with load
TP_SIZE = 16


def peak_argument(shape_c: float, curvature_e: float) -> float:
    """Return ``u = B*x`` at which the Magic Formula peaks, for given C and E.

    Solves ``u (1 - E) + E atan(u) = tan(pi / (2 C))`` (the argument of the outer
    arctan equals ``pi / (2C)`` at the peak; Pacejka 2012 eq. 4.49). The left side
    is strictly increasing for ``E < 1``, so bisection is safe.

    Parameters
    ----------
    shape_c
        Shape factor C (must be > 1 for a peak to exist).
    curvature_e
        Curvature factor E (must be < 1).

    Returns
    -------
    float
        The dimensionless peak argument u_m.
    """
    if not shape_c > 1.0:
        raise ValueError(f"shape factor C must be > 1 for a force peak, got {shape_c}")
    if not curvature_e < 1.0:
        raise ValueError(f"curvature factor E must be < 1, got {curvature_e}")
    target = math.tan(math.pi / (2.0 * shape_c))

    def lhs(u: float) -> float:
        return u * (1.0 - curvature_e) + curvature_e * math.atan(u)

    lo, hi = 0.0, 1.0
    while lhs(hi) < target:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if lhs(mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class TyreParams:
    """Magic Formula tyre coefficients (one tyre; SI units; scaling factors = 1).

    The peak force is ``D = mu * mu_tyre(Fz) * Fz`` with ``mu`` the road's friction
    scale supplied by the scenario (the Magic Formula's lambda_mu: 1 on the dry
    surface the tyre was measured on) and ``mu_tyre = p_D1 (1 + p_D2 dfz)``, ``dfz =
    (Fz - Fz0) / Fz0`` (Pacejka 2012 eqs. 4.E13 / 4.E23). The slip stiffnesses do
    not depend on mu (MF behaviour: on a slippery road the curve peaks earlier).
    Curvature factors E are taken at the nominal load (p_Ey2, p_Ex2 not modelled).

    Attributes
    ----------
    nominal_load_n
        Nominal load Fz0, N.
    lat_stiffness_peak_per_rad
        p_Ky1: maximum of the cornering stiffness over load, divided by Fz0, 1/rad.
    lat_stiffness_load_ratio
        p_Ky2: load at which the cornering stiffness peaks, divided by Fz0.
    lat_shape_c, lat_curvature_e
        Lateral shape factor C_y (> 1) and curvature factor E_y (< 1).
    long_stiffness_per_load
        p_Kx1: longitudinal slip stiffness divided by load at Fz0,
        ``K_x = Fz (p_Kx1 + p_Kx2 dfz) exp(p_Kx3 dfz)`` (N per unit slip).
    long_stiffness_load_slope, long_stiffness_load_exp
        p_Kx2, p_Kx3 of that load curve.
    lat_friction, lat_friction_load_slope
        p_Dy1, p_Dy2: lateral peak friction of the tyre at Fz0 and its variation
        with load (negative: degressive, the mechanism of load-transfer understeer).
    long_friction, long_friction_load_slope
        p_Dx1, p_Dx2: the same for the longitudinal force.
    long_shape_c, long_curvature_e
        Longitudinal shape factor C_x (> 1) and curvature factor E_x (< 1).
    relaxation_length_long_m, relaxation_length_lat_m
        First-order relaxation lengths for slip ratio and slip angle (0 = the
        force follows the kinematic slip instantly).
    rolling_resistance_coeff
        Rolling resistance force / Fz.
    slip_speed_floor_mps
        Speed floor in the slip denominators (keeps slip finite at standstill).
    """

    nominal_load_n: float = 4000.0
    lat_stiffness_peak_per_rad: float = 17.5
    lat_stiffness_load_ratio: float = 1.55
    lat_shape_c: float = 1.3507
    lat_curvature_e: float = -0.0074722
    long_stiffness_per_load: float = 22.303
    long_shape_c: float = 1.6411
    long_curvature_e: float = 0.46403
    long_stiffness_load_slope: float = 0.0
    long_stiffness_load_exp: float = 0.0
    lat_friction: float = 1.0
    lat_friction_load_slope: float = 0.0
    long_friction: float = 1.0
    long_friction_load_slope: float = 0.0
    relaxation_length_long_m: float = 0.15
    relaxation_length_lat_m: float = 0.4
    rolling_resistance_coeff: float = 0.012
    slip_speed_floor_mps: float = 0.5

    def __post_init__(self) -> None:
        problems = []
        for name in (
            "nominal_load_n",
            "lat_stiffness_peak_per_rad",
            "lat_stiffness_load_ratio",
            "long_stiffness_per_load",
            "lat_friction",
            "long_friction",
            "slip_speed_floor_mps",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                problems.append(f"{name} must be finite and > 0, got {value}")
        for name in ("relaxation_length_long_m", "relaxation_length_lat_m", "rolling_resistance_coeff"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                problems.append(f"{name} must be finite and >= 0, got {value}")
        for name in ("long_stiffness_load_slope", "long_stiffness_load_exp", "lat_friction_load_slope",
                     "long_friction_load_slope"):
            if not math.isfinite(getattr(self, name)):
                problems.append(f"{name} must be finite, got {getattr(self, name)}")
        for c_name, e_name in (("lat_shape_c", "lat_curvature_e"), ("long_shape_c", "long_curvature_e")):
            c, e = getattr(self, c_name), getattr(self, e_name)
            if not (math.isfinite(c) and 1.0 < c < 2.0):
                problems.append(f"{c_name} must be in (1, 2) so the curve has a peak, got {c}")
            if not (math.isfinite(e) and e < 1.0):
                problems.append(f"{e_name} must be < 1, got {e}")
        if problems:
            raise ValueError("invalid TyreParams: " + "; ".join(problems))

    def cornering_stiffness_npr(self, fz_n: float) -> float:
        """Cornering stiffness dFy/dalpha at alpha = 0 of one tyre, N/rad.

        ``K_y = p_Ky1 Fz0 sin(2 atan(Fz / (p_Ky2 Fz0)))`` (Pacejka 2012 eq. 4.E25,
        no camber, scaling factors 1).
        """
        return float(_cornering_stiffness(fz_n, self.nominal_load_n, self.lat_stiffness_peak_per_rad,
                                          self.lat_stiffness_load_ratio))

    def long_slip_stiffness_n(self, fz_n: float) -> float:
        """Longitudinal slip stiffness dFx/dkappa at kappa = 0 of one tyre, N.

        ``K_x = Fz (p_Kx1 + p_Kx2 dfz) exp(p_Kx3 dfz)`` (Pacejka 2012 eq. 4.E15).
        """
        return float(_long_stiffness(fz_n, self.nominal_load_n, self.long_stiffness_per_load,
                                     self.long_stiffness_load_slope, self.long_stiffness_load_exp))

    def lat_friction_at(self, fz_n: float) -> float:
        """Lateral peak friction ``mu_y = p_Dy1 (1 + p_Dy2 dfz)`` of one tyre at `fz_n` (road scale 1)."""
        return float(_friction(fz_n, self.nominal_load_n, self.lat_friction, self.lat_friction_load_slope))

    def peak_slip_angle_rad(self, fz_n: float, mu: float = 1.0) -> float:
        """Slip angle at which the pure lateral force peaks, rad: ``u_m / B_y``."""
        by = self.cornering_stiffness_npr(fz_n) / (self.lat_shape_c * mu * self.lat_friction_at(fz_n) * fz_n)
        return peak_argument(self.lat_shape_c, self.lat_curvature_e) / by

    def packed(self) -> np.ndarray:
        """Coefficients as the float64 array the numba kernels take (``TP_*`` indices)."""
        p = np.zeros(TP_SIZE)
        p[TP_FZ0] = self.nominal_load_n
        p[TP_PKY1] = self.lat_stiffness_peak_per_rad
        p[TP_PKY2] = self.lat_stiffness_load_ratio
        p[TP_CY] = self.lat_shape_c
        p[TP_EY] = self.lat_curvature_e
        p[TP_UMY] = peak_argument(self.lat_shape_c, self.lat_curvature_e)
        p[TP_PKX1] = self.long_stiffness_per_load
        p[TP_CX] = self.long_shape_c
        p[TP_EX] = self.long_curvature_e
        p[TP_UMX] = peak_argument(self.long_shape_c, self.long_curvature_e)
        p[TP_PDY1], p[TP_PDY2] = self.lat_friction, self.lat_friction_load_slope
        p[TP_PDX1], p[TP_PDX2] = self.long_friction, self.long_friction_load_slope
        p[TP_PKX2], p[TP_PKX3] = self.long_stiffness_load_slope, self.long_stiffness_load_exp
        return p


@njit(cache=True)
def _cornering_stiffness(fz: float, fz0: float, pky1: float, pky2: float) -> float:
    """K_y(Fz) of one tyre, N/rad; Pacejka 2012 eq. 4.E25 with sin(2 atan q) = 2q/(1+q^2)."""
    if fz <= 0.0:
        return 0.0
    q = fz / (pky2 * fz0)
    return pky1 * fz0 * 2.0 * q / (1.0 + q * q)


@njit(cache=True)
def _long_stiffness(fz: float, fz0: float, pkx1: float, pkx2: float, pkx3: float) -> float:
    """K_x(Fz) of one tyre, N; Pacejka 2012 eq. 4.E15 (no pressure terms)."""
    if fz <= 0.0:
        return 0.0
    dfz = (fz - fz0) / fz0
    return fz * (pkx1 + pkx2 * dfz) * math.exp(pkx3 * dfz)


@njit(cache=True)
def _friction(fz: float, fz0: float, pd1: float, pd2: float) -> float:
    """Peak friction p_D1 (1 + p_D2 dfz) of one tyre, floored at 5 % of p_D1 (eqs. 4.E13 / 4.E23)."""
    return pd1 * max(0.05, 1.0 + pd2 * (fz - fz0) / fz0)


@njit(cache=True)
def mf_shape(u: float, c: float, e: float) -> float:
    """Normalised Magic Formula ``sin(C atan(u - E (u - atan u)))`` with u = B x.

    Pacejka 2012 eq. 4.49 divided by D (no shifts). Odd in u, bounded by 1.
    """
    return math.sin(c * math.atan(u - e * (u - math.atan(u))))


@njit(cache=True)
def combined_forces(kappa: float, alpha: float, fz: float, mu: float, tp: np.ndarray) -> tuple[float, float]:
    """Longitudinal and lateral force of one tyre under combined slip, N.

    Parameters
    ----------
    kappa
        Slip ratio (dimensionless, > 0 driving).
    alpha
        Slip angle, rad (> 0 gives a force to the left).
    fz
        Normal load, N (<= 1e-6 N: wheel off the ground, no force).
    mu
        Road friction coefficient; peak force D = mu * Fz.
    tp
        Packed tyre coefficients (`TyreParams.packed`).

    Returns
    -------
    (fx, fy)
        Forces in the wheel frame, N; each within its peak ``mu * mu_tyre * fz``.
    """
    if fz <= 1e-6 or mu <= 0.0:  # off the ground (also avoids 0/0 in B for denormal loads)
        return 0.0, 0.0
    fz0 = tp[TP_FZ0]
    dx = mu * _friction(fz, fz0, tp[TP_PDX1], tp[TP_PDX2]) * fz  # peak D_x, Pacejka 2012 eq. 4.E13
    dy = mu * _friction(fz, fz0, tp[TP_PDY1], tp[TP_PDY2]) * fz  # peak D_y, eq. 4.E23
    cx, ex, umx = tp[TP_CX], tp[TP_EX], tp[TP_UMX]
    cy, ey, umy = tp[TP_CY], tp[TP_EY], tp[TP_UMY]
    kx = _long_stiffness(fz, fz0, tp[TP_PKX1], tp[TP_PKX2], tp[TP_PKX3])  # eq. 4.E15
    ky = _cornering_stiffness(fz, fz0, tp[TP_PKY1], tp[TP_PKY2])  # eq. 4.E25
    bx = kx / (cx * dx)  # B = K / (C D), Pacejka 2012 eq. 4.E16 / 4.E26
    by = ky / (cy * dy)
    # normalised slips: slip / slip-at-peak (Bakker, Nyborg & Pacejka 1987)
    sx = kappa * bx / umx
    sy = alpha * by / umy
    s = math.sqrt(sx * sx + sy * sy)
    if s < 1e-12:
        # linear limit of the formula below: F = D * C * u_m * s_i
        return dx * cx * umx * sx, dy * cy * umy * sy
    fx = sx / s * dx * mf_shape(s * umx, cx, ex)
    fy = sy / s * dy * mf_shape(s * umy, cy, ey)
    return fx, fy


@njit(cache=True)
def kinematic_slip(vx_wheel: float, vy_wheel: float, omega: float, radius: float,
                   v_floor_long: float, v_floor_lat: float) -> tuple[float, float]:
    """Slip ratio and slip angle from wheel-frame velocities, floored at low speed.

    ``kappa = (omega R - v_x) / max(|v_x|, v_floor_long)`` (SAE practical slip with
    a speed floor), ``alpha = -atan2(v_y, max(|v_x|, v_floor_lat))`` (Pacejka 2012
    eq. 2.12, sign chosen so alpha > 0 pushes left). Finite for any finite input.

    Returns
    -------
    (kappa, alpha_rad)
    """
    kappa = (omega * radius - vx_wheel) / max(abs(vx_wheel), v_floor_long)
    alpha = -math.atan2(vy_wheel, max(abs(vx_wheel), v_floor_lat))
    return kappa, alpha


def tyre_forces(tyre: TyreParams, kappa, alpha_rad, fz_n, mu: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised `combined_forces`: tyre forces for arrays of slips and loads.

    Parameters
    ----------
    tyre
        Tyre coefficients.
    kappa, alpha_rad, fz_n
        Slip ratio, slip angle (rad) and normal load (N); broadcast together.
    mu
        Road friction coefficient.

    Returns
    -------
    (fx_n, fy_n)
        Arrays of the broadcast shape, N.
    """
    if not (math.isfinite(mu) and mu > 0.0):
        raise ValueError(f"mu must be finite and > 0, got {mu}")
    tp = tyre.packed()
    k, a, f = np.broadcast_arrays(np.asarray(kappa, float), np.asarray(alpha_rad, float), np.asarray(fz_n, float))
    fx = np.empty(k.shape)
    fy = np.empty(k.shape)
    _forces_loop(k.ravel(), a.ravel(), f.ravel(), float(mu), tp, fx.reshape(-1), fy.reshape(-1))
    return fx, fy


@njit(cache=True)
def _forces_loop(k, a, f, mu, tp, fx, fy):  # pragma: no cover - thin numba loop
    for i in range(k.shape[0]):
        fx[i], fy[i] = combined_forces(k[i], a[i], f[i], mu, tp)


@njit(cache=True)
def lateral_force_slope(alpha: float, fz: float, mu: float, tp: np.ndarray) -> tuple[float, float]:
    """Pure-slip lateral force of one tyre and its slope dFy/dalpha, (N, N/rad).

    `combined_forces` at zero slip ratio, ``Fy = D sin(C atan(B a - E (B a - atan(B a))))``
    (Pacejka 2012 eq. 4.49), with its analytic derivative in alpha.
    """
    if fz <= 1e-6 or mu <= 0.0:
        return 0.0, 0.0
    fz0 = tp[TP_FZ0]
    dy = mu * _friction(fz, fz0, tp[TP_PDY1], tp[TP_PDY2]) * fz
    cy, ey = tp[TP_CY], tp[TP_EY]
    by = _cornering_stiffness(fz, fz0, tp[TP_PKY1], tp[TP_PKY2]) / (cy * dy)
    u = by * alpha
    phi = u - ey * (u - math.atan(u))
    dphi = 1.0 - ey * (1.0 - 1.0 / (1.0 + u * u))
    ang = cy * math.atan(phi)
    return dy * math.sin(ang), dy * math.cos(ang) * cy / (1.0 + phi * phi) * dphi * by
