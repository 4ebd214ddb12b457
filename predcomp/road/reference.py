"""Manoeuvre offsets on top of a lane-centre path: lane change, the paper's double lane change.

This module owns lateral-offset functions d(s) of the base path's arc length s
(left of the direction of travel positive, m) with their first and second
derivatives, and `apply_offset`, which turns a base `ReferencePath` and an
offset into the shifted path with its own arc length, heading and curvature
(Frenet-frame offset-curve formulas). Pure numpy, no I/O.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from predcomp.road.road import ReferencePath

logger = logging.getLogger(__name__)


@runtime_checkable
class LateralOffset(Protocol):
    """A lateral offset d(s) (m, left > 0) of the base path's arc length s (m)."""

    @property
    def start_s_m(self) -> float: ...

    @property
    def end_s_m(self) -> float: ...

    def value(self, s_m: np.ndarray | float) -> np.ndarray: ...

    def d1(self, s_m: np.ndarray | float) -> np.ndarray: ...

    def d2(self, s_m: np.ndarray | float) -> np.ndarray: ...


@dataclass(frozen=True)
class NoOffset:
    """Zero offset (keep the lane centre)."""

    @property
    def start_s_m(self) -> float:
        return 0.0

    @property
    def end_s_m(self) -> float:
        return 0.0

    def value(self, s_m: np.ndarray | float) -> np.ndarray:
        return np.zeros_like(np.asarray(s_m, dtype=float))

    def d1(self, s_m: np.ndarray | float) -> np.ndarray:
        return np.zeros_like(np.asarray(s_m, dtype=float))

    def d2(self, s_m: np.ndarray | float) -> np.ndarray:
        return np.zeros_like(np.asarray(s_m, dtype=float))


@dataclass(frozen=True)
class LaneChange:
    """Quintic lane change: from 0 to `offset_m` over `length_m` starting at `start_s_m`.

    ``d = offset · (10τ³ − 15τ⁴ + 6τ⁵)``, ``τ = (s − start) / length`` clipped to
    [0, 1]: the minimum-jerk profile (Flash & Hogan 1985), with zero slope and
    zero curvature at both ends, exactly `offset_m` from `end_s_m` on.

    Parameters
    ----------
    start_s_m
        Base arc length where the lane change starts, m.
    length_m
        Longitudinal length, m (> 0).
    offset_m
        Final lateral offset, m (left > 0; ± the lane width for a full change).
    """

    start_s_m: float
    length_m: float
    offset_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length_m) and self.length_m > 0):
            raise ValueError(f"length_m must be finite and > 0, got {self.length_m}")
        if not (math.isfinite(self.start_s_m) and math.isfinite(self.offset_m)):
            raise ValueError("start_s_m and offset_m must be finite")

    @property
    def end_s_m(self) -> float:
        """Base arc length where the lane change ends, m."""
        return self.start_s_m + self.length_m

    def _tau(self, s_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s_m, dtype=float)
        inside = (s > self.start_s_m) & (s < self.end_s_m)  # compare s, not τ: exact at both ends
        t = np.clip((s - self.start_s_m) / self.length_m, 0.0, 1.0)
        return np.where(inside, t, np.where(s >= self.end_s_m, 1.0, 0.0)), inside

    def value(self, s_m: np.ndarray | float) -> np.ndarray:
        """Offset d(s), m (exactly 0 up to `start_s_m`, exactly `offset_m` from `end_s_m`)."""
        t, inside = self._tau(s_m)
        return np.where(inside, self.offset_m * t**3 * (10.0 - 15.0 * t + 6.0 * t * t), self.offset_m * t)

    def d1(self, s_m: np.ndarray | float) -> np.ndarray:
        """Slope dd/ds, dimensionless."""
        t, inside = self._tau(s_m)
        return np.where(inside, self.offset_m / self.length_m * 30.0 * t * t * (1.0 - t) ** 2, 0.0)

    def d2(self, s_m: np.ndarray | float) -> np.ndarray:
        """Second derivative d²d/ds², 1/m."""
        t, inside = self._tau(s_m)
        return np.where(inside, self.offset_m / self.length_m**2 * 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t), 0.0)


@dataclass(frozen=True)
class DoubleLaneChange:
    """The paper's non-equidistant double lane change, X measured from `start_s_m`.

    With X = s − start_s_m (m), shape = 2.4, dx1 = 25, dx2 = 21.95, dy1 = 4.05,
    dy2 = 5.7, Xs1 = 27.19, Xs2 = 56.46 (DESIGN.md §6; Gong et al.'s MPC textbook):
    ``z1 = shape/dx1·(X−Xs1) − shape/2``, ``z2 = shape/dx2·(X−Xs2) − shape/2``,
    ``Y_ref = dy1/2·(1+tanh z1) − dy2/2·(1+tanh z2)``,
    ``φ_ref = atan(dy1·sech²(z1)·1.2/dx1 − dy2·sech²(z2)·1.2/dx2)``.
    The offset is the exact function for every s (not clipped): it is 2.0 mm at
    X = 0, tends to 0 as X → −∞ and to ``(dy1 − dy2) = −1.65 m`` (× scale) as X → ∞.

    Parameters
    ----------
    start_s_m
        Base arc length of X = 0, m.
    amplitude_scale
        Multiplies Y_ref (and its derivatives); 0.5 gives the ≈ 0.5 g "half DLC".
    """

    start_s_m: float
    amplitude_scale: float = 1.0

    SHAPE = 2.4
    DX1 = 25.0
    DX2 = 21.95
    DY1 = 4.05
    DY2 = 5.7
    XS1 = 27.19
    XS2 = 56.46
    #: residual |d − d(∞)| (m, unscaled) below which the manoeuvre counts as ended
    END_TOL_M = 1e-4

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s_m) and math.isfinite(self.amplitude_scale)):
            raise ValueError("start_s_m and amplitude_scale must be finite")

    def _z(self, s_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(s_m, dtype=float) - self.start_s_m
        z1 = self.SHAPE / self.DX1 * (x - self.XS1) - self.SHAPE / 2.0
        z2 = self.SHAPE / self.DX2 * (x - self.XS2) - self.SHAPE / 2.0
        return z1, z2

    @property
    def end_s_m(self) -> float:
        """Base arc length where ``|d − d(∞)| < END_TOL_M``·scale (≈ start + 117.5 m), m."""
        # 1 − tanh z ≈ 2 e^{−2z}: dy2/2 · 2 e^{−2 z2} = tol  →  z2 = ln(dy2/tol)/2
        z2 = 0.5 * math.log(self.DY2 / self.END_TOL_M)
        x = (z2 + self.SHAPE / 2.0) * self.DX2 / self.SHAPE + self.XS2
        return self.start_s_m + x

    @property
    def final_offset_m(self) -> float:
        """Offset for X → ∞, m: (dy1 − dy2) · scale."""
        return (self.DY1 - self.DY2) * self.amplitude_scale

    def y_ref_m(self, x_m: np.ndarray | float) -> np.ndarray:
        """The published Y_ref(X) (m) at X = `x_m` (m from the manoeuvre start), unscaled."""
        x = np.asarray(x_m, dtype=float)
        z1 = self.SHAPE / self.DX1 * (x - self.XS1) - self.SHAPE / 2.0
        z2 = self.SHAPE / self.DX2 * (x - self.XS2) - self.SHAPE / 2.0
        return self.DY1 / 2.0 * (1.0 + np.tanh(z1)) - self.DY2 / 2.0 * (1.0 + np.tanh(z2))

    def phi_ref_rad(self, x_m: np.ndarray | float) -> np.ndarray:
        """The published φ_ref(X) (rad) at X = `x_m` (m from the manoeuvre start), unscaled."""
        x = np.asarray(x_m, dtype=float)
        z1 = self.SHAPE / self.DX1 * (x - self.XS1) - self.SHAPE / 2.0
        z2 = self.SHAPE / self.DX2 * (x - self.XS2) - self.SHAPE / 2.0
        sech2_1 = 1.0 / np.cosh(z1) ** 2
        sech2_2 = 1.0 / np.cosh(z2) ** 2
        return np.arctan(self.DY1 * sech2_1 * 1.2 / self.DX1 - self.DY2 * sech2_2 * 1.2 / self.DX2)

    def value(self, s_m: np.ndarray | float) -> np.ndarray:
        """Offset d(s) = scale · Y_ref(s − start), m."""
        z1, z2 = self._z(s_m)
        y = self.DY1 / 2.0 * (1.0 + np.tanh(z1)) - self.DY2 / 2.0 * (1.0 + np.tanh(z2))
        return self.amplitude_scale * y

    def d1(self, s_m: np.ndarray | float) -> np.ndarray:
        """Slope dd/ds: d/dX of Y_ref = Σ c_i/2 · z_i' · sech² z_i."""
        z1, z2 = self._z(s_m)
        a1, a2 = self.SHAPE / self.DX1, self.SHAPE / self.DX2
        y1 = self.DY1 / 2.0 * a1 / np.cosh(z1) ** 2 - self.DY2 / 2.0 * a2 / np.cosh(z2) ** 2
        return self.amplitude_scale * y1

    def d2(self, s_m: np.ndarray | float) -> np.ndarray:
        """d²d/ds², 1/m: d/dX (sech² z) = −2 z' sech² z tanh z."""
        z1, z2 = self._z(s_m)
        a1, a2 = self.SHAPE / self.DX1, self.SHAPE / self.DX2
        y2 = (
            -self.DY1 * a1 * a1 * np.tanh(z1) / np.cosh(z1) ** 2
            + self.DY2 * a2 * a2 * np.tanh(z2) / np.cosh(z2) ** 2
        )
        return self.amplitude_scale * y2


@dataclass(frozen=True)
class OffsetSum:
    """Several offsets applied together (d, d', d'' add up), e.g. successive lane changes."""

    parts: tuple[LateralOffset, ...]

    @property
    def start_s_m(self) -> float:
        return min((p.start_s_m for p in self.parts), default=0.0)

    @property
    def end_s_m(self) -> float:
        return max((p.end_s_m for p in self.parts), default=0.0)

    def value(self, s_m: np.ndarray | float) -> np.ndarray:
        return sum((p.value(s_m) for p in self.parts), np.zeros_like(np.asarray(s_m, dtype=float)))

    def d1(self, s_m: np.ndarray | float) -> np.ndarray:
        return sum((p.d1(s_m) for p in self.parts), np.zeros_like(np.asarray(s_m, dtype=float)))

    def d2(self, s_m: np.ndarray | float) -> np.ndarray:
        return sum((p.d2(s_m) for p in self.parts), np.zeros_like(np.asarray(s_m, dtype=float)))


def apply_offset(path: ReferencePath, offset: LateralOffset) -> ReferencePath:
    """The path shifted sideways by `offset` d(s), with its own arc length, heading and curvature.

    With base pose r(s), unit tangent T, left normal N, base curvature κ and
    d(s), the offset curve is ``r_d = r + d N``. Frenet–Serret (T' = κN,
    N' = −κT) gives ``r_d' = A T + B N`` and ``r_d'' = C T + D N`` with
    ``A = 1 − κd``, ``B = d'``, ``C = −κ'd − 2κd'``, ``D = κ(1 − κd) + d''``, so
    heading ``θ_d = θ + atan2(B, A)``, speed ``|r_d'| = √(A² + B²)`` and curvature
    ``κ_d = (A D − B C) / (A² + B²)^{3/2}`` (the planar curvature of a parametric
    curve; equivalent to the Frenet-frame formula of Werling et al., ICRA 2010, §II).
    κ' is taken by finite differences of the base curvature.

    Parameters
    ----------
    path
        Base path (usually a lane-centre path; its `base_s_m` is carried over).
    offset
        A `LateralOffset` in the base path's arc length `path.s_m`.

    Returns
    -------
    ReferencePath
        Same samples; `s_m` is the arc length of the shifted curve, `base_s_m`
        the base path's, `offset_m` the total lateral offset from the lane centre.

    Raises
    ------
    ValueError
        If the offset reaches the base path's centre of curvature (1 − κd ≤ 0).
    """
    s = path.s_m
    d = np.asarray(offset.value(s), dtype=float)
    d1 = np.asarray(offset.d1(s), dtype=float)
    d2 = np.asarray(offset.d2(s), dtype=float)
    k = path.curvature_1pm
    dk = np.gradient(k, s)
    a = 1.0 - k * d
    if np.any(a <= 0):
        raise ValueError("lateral offset reaches the centre of curvature of the base path")
    b = d1
    c = -dk * d - 2.0 * k * d1
    dd = k * a + d2
    speed = np.hypot(a, b)
    th = path.heading_rad
    x = path.x_m - d * np.sin(th)
    y = path.y_m + d * np.cos(th)
    heading = th + np.arctan2(b, a)
    curvature = (a * dd - b * c) / speed**3
    # arc length of the shifted curve: trapezoid of |r_d'| over the base arc length
    s_new = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(s))])
    return ReferencePath(
        s_m=s_new,
        x_m=x,
        y_m=y,
        heading_rad=heading,
        curvature_1pm=curvature,
        lane_width_m=path.lane_width_m.copy(),
        lane_index=path.lane_index.copy(),
        edge_id=path.edge_id.copy(),
        base_s_m=path.base_s_m.copy(),
        offset_m=path.offset_m + d,
    )
