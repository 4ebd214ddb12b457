"""Classical geometric path-tracking controllers used as baselines: pure pursuit and Stanley.

This module owns two stateless steering laws that read the same inputs as the MPC
(`predcomp.vehicle.state.VehicleState`, `predcomp.road.course.HorizonReference`) and return a
road-wheel steering angle (rad, left positive): pure pursuit (Coulter 1992) and the
Stanley controller (Thrun et al. 2006; Hoffmann et al. 2007, with yaw-rate damping
chosen from the sampled linear closed loop, `stanley_spectral_radius`). They are the comparison
rows the paper's introduction names; the "ideal-model" baseline is simply
`predcomp.control.mpc.PathTrackingMpc` built with the plant's own `bicycle_params`. The
reference polyline is the horizon's sampled points (extended straight beyond its
end); nothing is stored between calls.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from predcomp.errors import UsageError
from predcomp.road.course import HorizonReference
from predcomp.scalar import wrap_angle_rad
from predcomp.vehicle.bicycle import BicycleParams
from predcomp.vehicle.state import VehicleState

logger = logging.getLogger(__name__)


def _project(ref: HorizonReference, x: float, y: float) -> tuple[float, float, float, float]:
    """Nearest point of the reference polyline (extended straight at both ends).

    Returns
    -------
    lateral_m, heading_rad, curvature_1pm, along_m
        Signed distance (left of the path positive), path heading and curvature
        (linearly interpolated) at the foot point, and the arc length from point 0.
    """
    px, py = ref.x_m, ref.y_m
    n = px.size
    if n < 2:
        raise UsageError("baselines need a reference with at least 2 points")
    dx, dy = np.diff(px), np.diff(py)
    seg2 = dx * dx + dy * dy
    seg2 = np.where(seg2 > 0.0, seg2, 1e-12)
    t_raw = ((x - px[:-1]) * dx + (y - py[:-1]) * dy) / seg2
    t = np.clip(t_raw, 0.0, 1.0)
    # extend the first and last segments to lines
    t[0] = min(t_raw[0], 1.0)
    t[-1] = max(t_raw[-1], 0.0) if n > 2 else t_raw[-1]
    qx, qy = px[:-1] + t * dx, py[:-1] + t * dy
    i = int(np.argmin((qx - x) ** 2 + (qy - y) ** 2))
    ti = float(t[i])
    seg_h = math.atan2(dy[i], dx[i])
    lat = -math.sin(seg_h) * (x - qx[i]) + math.cos(seg_h) * (y - qy[i])
    tc = min(max(ti, 0.0), 1.0)
    h = float(ref.heading_rad[i]) + tc * wrap_angle_rad(float(ref.heading_rad[i + 1]) - float(ref.heading_rad[i]))
    k = float(ref.curvature_1pm[i]) + tc * (float(ref.curvature_1pm[i + 1]) - float(ref.curvature_1pm[i]))
    seg_len = np.sqrt(seg2)
    along = float(seg_len[:i].sum() + ti * seg_len[i])
    return lat, h, k, along


@dataclass(frozen=True)
class PurePursuit:
    """Pure-pursuit steering (Coulter 1992, CMU-RI-TR-92-01).

    The goal point is where the circle of radius ``L_d`` around the rear axle meets
    the path ahead; the arc through the rear axle and the goal point has curvature
    ``γ = 2 sin(α) / L_d`` (α: goal-point bearing from the vehicle heading), and the
    kinematic bicycle gives ``δ = atan(L γ)`` (Coulter 1992; Snider 2009, CMU-RI-TR-09-08, §2.2).
    ``L_d = max(min_lookahead_m, lookahead_gain_s * vx)``.

    Parameters
    ----------
    wheelbase_m
        L, m.
    lookahead_gain_s
        Look-ahead time, s (L_d grows with speed).
    min_lookahead_m
        Floor of L_d, m.
    cg_to_rear_m
        CG to rear axle, m (the state is at the CG); None = half the wheelbase.
    steer_max_rad
        Output saturation, rad.
    """

    wheelbase_m: float
    lookahead_gain_s: float = 0.8
    min_lookahead_m: float = 5.0
    cg_to_rear_m: float | None = None
    steer_max_rad: float = 0.6

    def __post_init__(self) -> None:
        p = []
        if not self.wheelbase_m > 0:
            p.append(f"wheelbase_m must be > 0, got {self.wheelbase_m}")
        if not self.lookahead_gain_s >= 0:
            p.append(f"lookahead_gain_s must be >= 0, got {self.lookahead_gain_s}")
        if not self.min_lookahead_m > 0:
            p.append(f"min_lookahead_m must be > 0, got {self.min_lookahead_m}")
        if self.cg_to_rear_m is not None and not 0 <= self.cg_to_rear_m <= self.wheelbase_m:
            p.append(f"cg_to_rear_m must be in [0, wheelbase_m], got {self.cg_to_rear_m}")
        if not self.steer_max_rad > 0:
            p.append(f"steer_max_rad must be > 0, got {self.steer_max_rad}")
        if p:
            raise UsageError("PurePursuit: " + "; ".join(p))

    def lookahead_m(self, speed_mps: float) -> float:
        """L_d at this speed, m."""
        return max(self.min_lookahead_m, self.lookahead_gain_s * abs(speed_mps))

    def goal_point(self, state: VehicleState, ref: HorizonReference) -> tuple[float, float]:
        """The first point ahead on the path at distance L_d from the rear axle, m."""
        b = self.cg_to_rear_m if self.cg_to_rear_m is not None else 0.5 * self.wheelbase_m
        rx = state.x_m - b * math.cos(state.yaw_rad)
        ry = state.y_m - b * math.sin(state.yaw_rad)
        ld = self.lookahead_m(state.vx_mps)
        px, py = ref.x_m, ref.y_m
        # start from the rear axle's foot point, then walk forward
        _, _, _, along = _project(ref, rx, ry)
        seg_len = np.hypot(np.diff(px), np.diff(py))
        cum = np.r_[0.0, np.cumsum(seg_len)]
        i0 = int(min(np.searchsorted(cum, along, side="right") - 1, px.size - 2))
        i0 = max(i0, 0)
        for i in range(i0, px.size - 1):
            hit = self._circle_hit(px[i], py[i], px[i + 1], py[i + 1], rx, ry, ld, t_min=0.0)
            if hit is not None:
                return hit
        # beyond the sampled horizon: extend the last tangent
        h = float(ref.heading_rad[-1])
        ex, ey = px[-1] + math.cos(h), py[-1] + math.sin(h)
        hit = self._circle_hit(px[-1], py[-1], ex, ey, rx, ry, ld, t_min=0.0, unbounded=True)
        if hit is not None:
            return hit
        return float(px[-1]), float(py[-1])

    @staticmethod
    def _circle_hit(ax: float, ay: float, bx: float, by: float, cx: float, cy: float, r: float,
                    t_min: float, unbounded: bool = False) -> tuple[float, float] | None:
        """Largest-t intersection of segment a->b (t in [t_min, 1], or [t_min, inf)) with a circle."""
        dx, dy = bx - ax, by - ay
        fx, fy = ax - cx, ay - cy
        a = dx * dx + dy * dy
        if a <= 0.0:
            return None
        bq = 2.0 * (fx * dx + fy * dy)
        c = fx * fx + fy * fy - r * r
        disc = bq * bq - 4.0 * a * c
        if disc < 0.0:
            return None
        t = (-bq + math.sqrt(disc)) / (2.0 * a)  # exiting intersection: the point ahead
        if t < t_min or (not unbounded and t > 1.0):
            return None
        return ax + t * dx, ay + t * dy

    def step(self, state: VehicleState, ref: HorizonReference) -> float:
        """Steering angle, rad (left positive), saturated at ``steer_max_rad``."""
        b = self.cg_to_rear_m if self.cg_to_rear_m is not None else 0.5 * self.wheelbase_m
        rx = state.x_m - b * math.cos(state.yaw_rad)
        ry = state.y_m - b * math.sin(state.yaw_rad)
        gx, gy = self.goal_point(state, ref)
        ld = math.hypot(gx - rx, gy - ry)
        if ld <= 1e-9:
            return 0.0
        alpha = wrap_angle_rad(math.atan2(gy - ry, gx - rx) - state.yaw_rad)
        delta = math.atan(2.0 * self.wheelbase_m * math.sin(alpha) / ld)  # Coulter 1992: γ = 2 sin α / L_d
        return min(max(delta, -self.steer_max_rad), self.steer_max_rad)


#: Hoffmann et al. 2007 yaw-rate damping gain k_yaw, s. Chosen from the linearised closed
#: loop (`stanley_spectral_radius`: linear bicycle, first-order steering lag, zero-order
#: hold at 0.05 s, k = 2.5 1/s): the largest spectral radius over 3–40 m/s is smallest
#: near k_yaw = 0.12 s (d_class_sedan 0.941, textbook_sedan 0.943), 0.08 s (compact_car,
#: 0.941), 0.10 s (suv, 0.947) and 0.18 s (rwd_rear_biased, 0.944); 0.1 s keeps all five
#: at or below 0.950 (k_yaw = 0: above 1 from 23 m/s for the nearly neutral textbook
#: sedan and from 27.5 m/s for the oversteering rwd_rear_biased, i.e. unstable). Not
#: fitted to any closed-loop run.
DEFAULT_YAW_DAMPING_S = 0.1


def stanley_spectral_radius(params: BicycleParams, speed_mps: float, dt_s: float, *, k_gain: float = 2.5,
                            softening_mps: float = 1.0, yaw_damping_gain_s: float = DEFAULT_YAW_DAMPING_S) -> float:
    """Spectral radius of the sampled Stanley loop on the linear bicycle model (< 1: stable).

    Model (Rajamani 2012 eq. 2.31 and 2.45, per-axle stiffness, straight path): states
    (e_y, ψ_e, vy, r, δ) with ``ė_y = vx ψ_e + vy``, ``ψ̇_e = r``, linear-tyre lateral
    dynamics and the first-order actuator ``δ̇ = (u - δ) / params.steer_lag_s``
    (none if 0), discretised exactly with the command held over ``dt_s`` (zero-order
    hold). The law linearised at zero error: ``u = -ψ_e - k/(k_soft + vx) (e_y + a ψ_e)
    - k_yaw r`` (the front-axle error is e_y + a ψ_e to first order).

    Parameters
    ----------
    params
        Vehicle's linear single-track parameters (cornering stiffness per axle, N/rad).
    speed_mps
        Longitudinal speed vx > 0, m/s.
    dt_s
        Controller sample time, s.
    k_gain, softening_mps, yaw_damping_gain_s
        The law's gains (1/s, m/s, s).

    Returns
    -------
    float
        Largest |eigenvalue| of the closed-loop transition matrix per sample.
    """
    if not speed_mps > 0 or not dt_s > 0:
        raise UsageError(f"stanley_spectral_radius: need speed_mps > 0 and dt_s > 0, got {speed_mps}, {dt_s}")
    m, iz = params.mass_kg, params.yaw_inertia_kgm2
    a, b = params.cg_to_front_m, params.cg_to_rear_m
    cf, cr = params.cornering_stiffness_front_npr, params.cornering_stiffness_rear_npr
    v, tau = speed_mps, params.steer_lag_s
    A = np.zeros((5, 5))
    B = np.zeros(5)
    A[0, 1], A[0, 2], A[1, 3] = v, 1.0, 1.0
    A[2, 2] = -(cf + cr) / (m * v)  # Rajamani 2012 eq. 2.31
    A[2, 3] = -v + (b * cr - a * cf) / (m * v)
    A[3, 2] = (b * cr - a * cf) / (iz * v)
    A[3, 3] = -(a * a * cf + b * b * cr) / (iz * v)
    if tau > 0:
        A[2, 4], A[3, 4] = cf / m, a * cf / iz
        A[4, 4], B[4] = -1.0 / tau, 1.0 / tau
        n = 5
    else:  # the command acts on the tyres directly
        B[2], B[3] = cf / m, a * cf / iz
        n = 4
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A[:n, :n]
    M[:n, n] = B[:n]
    E = scipy.linalg.expm(M * dt_s)  # zero-order hold (Van Loan 1978)
    g = k_gain / (softening_mps + v)
    K = np.array([-g, -1.0 - g * a, 0.0, -yaw_damping_gain_s, 0.0])[:n]
    return float(np.max(np.abs(np.linalg.eigvals(E[:n, :n] + np.outer(E[:n, n], K)))))


@dataclass(frozen=True)
class Stanley:
    """Stanley steering (Thrun et al. 2006, J. Field Robotics 23(9) §9.2; Hoffmann et al. 2007).

    ``δ = -ψ_e - atan(k e_fa / (k_soft + vx)) + k_yaw (r_path - r)``, where e_fa is the
    signed lateral error of the front-axle centre (left positive), ψ_e the heading
    error w.r.t. the path at the front axle's foot point, ``r_path = vx κ`` the path's
    yaw rate and ``k_yaw`` Hoffmann's yaw-rate damping gain (0 = Thrun's law). With a
    kinematic front-axle model the cross-track error obeys
    ``ė = -v sin(atan(k e / v)) = -k e / sqrt(1 + (k e / v)²)`` (Hoffmann et al. 2007):
    exponential at rate k for small e.

    Parameters
    ----------
    k_gain
        Cross-track gain k, 1/s.
    cg_to_front_m
        CG to front axle, m (the state is at the CG).
    softening_mps
        k_soft, keeps the law finite at low speed, m/s.
    yaw_damping_gain_s
        k_yaw, s. Without it (Thrun's law) the loop with a 80 ms steering lag sampled
        at 0.05 s is unstable above about 23 m/s on the linear bicycle model
        (`stanley_spectral_radius`); the default `DEFAULT_YAW_DAMPING_S` minimises the
        largest closed-loop spectral radius over 3–40 m/s for the shipped presets.
    steer_max_rad
        Output saturation, rad.
    """

    k_gain: float = 2.5
    cg_to_front_m: float = 1.2
    softening_mps: float = 1.0
    yaw_damping_gain_s: float = DEFAULT_YAW_DAMPING_S
    steer_max_rad: float = 0.6

    def __post_init__(self) -> None:
        p = []
        if not self.k_gain > 0:
            p.append(f"k_gain must be > 0, got {self.k_gain}")
        if not self.cg_to_front_m >= 0:
            p.append(f"cg_to_front_m must be >= 0, got {self.cg_to_front_m}")
        if not self.softening_mps >= 0:
            p.append(f"softening_mps must be >= 0, got {self.softening_mps}")
        if not self.yaw_damping_gain_s >= 0:
            p.append(f"yaw_damping_gain_s must be >= 0, got {self.yaw_damping_gain_s}")
        if not self.steer_max_rad > 0:
            p.append(f"steer_max_rad must be > 0, got {self.steer_max_rad}")
        if p:
            raise UsageError("Stanley: " + "; ".join(p))

    def step(self, state: VehicleState, ref: HorizonReference) -> float:
        """Steering angle, rad (left positive), saturated at ``steer_max_rad``."""
        fx = state.x_m + self.cg_to_front_m * math.cos(state.yaw_rad)
        fy = state.y_m + self.cg_to_front_m * math.sin(state.yaw_rad)
        e_fa, h, kappa, _ = _project(ref, fx, fy)
        psi_e = wrap_angle_rad(state.yaw_rad - h)
        v = state.vx_mps
        denom = self.softening_mps + abs(v)
        if denom <= 0.0:
            denom = 1e-6
        delta = -psi_e - math.atan(self.k_gain * e_fa / denom)  # Thrun et al. 2006 §9.2, left-positive e
        delta += self.yaw_damping_gain_s * (v * kappa - state.yaw_rate_radps)  # Hoffmann et al. 2007, yaw damping
        return min(max(delta, -self.steer_max_rad), self.steer_max_rad)
