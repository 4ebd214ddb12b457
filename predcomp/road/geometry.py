"""Planar curve primitives (line, circular arc, clothoid) chained into densified polylines.

This module owns the exact geometry used to *design* road centre lines before
netconvert sees them: a curve is a chain of segments whose curvature is linear in
arc length (line: 0, arc: constant, clothoid: linear ramp), started from a pose
and integrated in closed form (Fresnel integrals for clothoids). The result is a
`Polyline` sampled at most `ds_max_m` apart with exact heading and curvature at
every vertex, plus helpers to offset it sideways and move it rigidly. Pure
functions, SI units, world frame x east / y north, heading in rad CCW from +x,
curvature positive for left turns.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import fresnel

logger = logging.getLogger(__name__)

#: below this |sharpness| * length**2 (rad) a clothoid is integrated as an arc
_SHARPNESS_EPS = 1e-12
#: above this |κ| / |dκ/ds| (m) the Fresnel closed form loses digits; use quadrature
_FRESNEL_MAX_K_OVER_C_M = 1e4
#: Gauss-Legendre nodes/weights on [-1, 1] for the fallback quadrature
_GL_X, _GL_W = np.polynomial.legendre.leggauss(10)


def _quadrature_xy(start: Pose, k0: float, c: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x(s), y(s) by composite 10-point Gauss-Legendre of (cos θ, sin θ), sub-intervals ≤ 1 m."""
    flat = np.ravel(s)
    order = np.argsort(flat)
    xs = np.empty_like(flat)
    ys = np.empty_like(flat)
    x, y, s_prev = start.x_m, start.y_m, 0.0
    for j in order:
        s_to = float(flat[j])
        n_sub = max(1, math.ceil(abs(s_to - s_prev)))
        edges = np.linspace(s_prev, s_to, n_sub + 1)
        half = 0.5 * (edges[1:] - edges[:-1])
        mid = 0.5 * (edges[1:] + edges[:-1])
        t = mid[:, None] + half[:, None] * _GL_X[None, :]
        th = start.heading_rad + k0 * t + 0.5 * c * t * t
        x += float(np.sum(half[:, None] * _GL_W[None, :] * np.cos(th)))
        y += float(np.sum(half[:, None] * _GL_W[None, :] * np.sin(th)))
        xs[j], ys[j], s_prev = x, y, s_to
    return xs.reshape(np.shape(s)), ys.reshape(np.shape(s))


@dataclass(frozen=True)
class Pose:
    """A point with a heading.

    Parameters
    ----------
    x_m, y_m
        Position in the world frame, m.
    heading_rad
        Heading, rad counter-clockwise from +x.
    """

    x_m: float
    y_m: float
    heading_rad: float


@dataclass(frozen=True)
class Line:
    """A straight segment of `length_m` (m)."""

    length_m: float

    @property
    def start_curvature_1pm(self) -> float:
        return 0.0

    @property
    def end_curvature_1pm(self) -> float:
        return 0.0


@dataclass(frozen=True)
class Arc:
    """A circular arc of `length_m` (m) with signed curvature `curvature_1pm` (1/m, left > 0)."""

    length_m: float
    curvature_1pm: float

    @classmethod
    def from_angle(cls, radius_m: float, angle_rad: float) -> Arc:
        """Arc turning by `angle_rad` (rad, left > 0) on a circle of `radius_m` (m, > 0)."""
        if not radius_m > 0:
            raise ValueError(f"radius_m must be > 0, got {radius_m}")
        return cls(length_m=abs(angle_rad) * radius_m, curvature_1pm=math.copysign(1.0 / radius_m, angle_rad))

    @property
    def start_curvature_1pm(self) -> float:
        return self.curvature_1pm

    @property
    def end_curvature_1pm(self) -> float:
        return self.curvature_1pm


@dataclass(frozen=True)
class Clothoid:
    """A clothoid (Euler spiral): curvature linear in arc length.

    Parameters
    ----------
    length_m
        Length, m.
    start_curvature_1pm, end_curvature_1pm
        Curvature at the start and the end, 1/m (left > 0).
    """

    length_m: float
    start_curvature_1pm: float
    end_curvature_1pm: float


Segment = Line | Arc | Clothoid


@dataclass(frozen=True)
class Polyline:
    """A densified curve: vertices with exact heading and curvature.

    All arrays have the same length N >= 2; `s_m` starts at 0 and increases strictly.
    """

    s_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_1pm: np.ndarray

    @property
    def length_m(self) -> float:
        """Total arc length, m."""
        return float(self.s_m[-1])

    @property
    def start(self) -> Pose:
        return Pose(float(self.x_m[0]), float(self.y_m[0]), float(self.heading_rad[0]))

    @property
    def end(self) -> Pose:
        return Pose(float(self.x_m[-1]), float(self.y_m[-1]), float(self.heading_rad[-1]))

    def xy(self) -> np.ndarray:
        """Vertices as an (N, 2) array, m."""
        return np.column_stack([self.x_m, self.y_m])


def segment_length(seg: Segment) -> float:
    """Length of one segment, m."""
    return float(seg.length_m)


def _validate(seg: Segment) -> None:
    if not (math.isfinite(seg.length_m) and seg.length_m > 0):
        raise ValueError(f"segment length must be finite and > 0, got {seg!r}")
    if not (math.isfinite(seg.start_curvature_1pm) and math.isfinite(seg.end_curvature_1pm)):
        raise ValueError(f"segment curvature must be finite, got {seg!r}")


def segment_points(seg: Segment, start: Pose, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact pose and curvature at arc lengths `s_m` (m, 0..length) along one segment.

    Parameters
    ----------
    seg
        The segment.
    start
        Pose at the segment start.
    s_m
        Arc lengths from the segment start, m.

    Returns
    -------
    x_m, y_m, heading_rad, curvature_1pm
        Arrays shaped like `s_m`.
    """
    _validate(seg)
    s = np.asarray(s_m, dtype=float)
    k0 = float(seg.start_curvature_1pm)
    k1 = float(seg.end_curvature_1pm)
    length = float(seg.length_m)
    c = (k1 - k0) / length  # sharpness dκ/ds, 1/m²
    th0 = start.heading_rad
    # heading θ(s) = θ0 + k0 s + c s²/2 (curvature linear in s)
    heading = th0 + k0 * s + 0.5 * c * s * s
    curvature = k0 + c * s
    if abs(c) * length * length < _SHARPNESS_EPS:
        kind = "arc"
    elif max(abs(k0), abs(k1)) > _FRESNEL_MAX_K_OVER_C_M * abs(c):
        kind = "quadrature"  # Fresnel form would cancel catastrophically (|u| huge)
    else:
        kind = "fresnel"
    if kind == "quadrature":
        x, y = _quadrature_xy(start, k0, c, s)
        return x, y, heading, curvature
    if kind == "arc":
        # line or arc: closed form, with the sinc form to stay exact as k0 -> 0
        half = 0.5 * k0 * s
        chord = s * np.sinc(half / np.pi)  # = 2 sin(k0 s / 2) / k0
        mid = th0 + half
        x = start.x_m + chord * np.cos(mid)
        y = start.y_m + chord * np.sin(mid)
        return x, y, heading, curvature
    # Clothoid: θ(t) = σ(π/2)u² + φ with u = sqrt(|c|/π)(t + k0/c), φ = θ0 − k0²/(2c);
    # x = ∫cos θ dt, y = ∫sin θ dt in terms of the Fresnel integrals S, C
    # (Abramowitz & Stegun 7.3.1/7.3.2: C(z) = ∫0^z cos(πt²/2) dt, S likewise with sin).
    sigma = 1.0 if c > 0 else -1.0
    a = abs(c)
    scale = math.sqrt(math.pi / a)
    u0 = math.sqrt(a / math.pi) * (k0 / c)
    u = math.sqrt(a / math.pi) * (s + k0 / c)
    phi = th0 - k0 * k0 / (2.0 * c)
    s_u, c_u = fresnel(u)
    s_0, c_0 = fresnel(u0)
    d_c = c_u - c_0
    d_s = s_u - s_0
    x = start.x_m + scale * (math.cos(phi) * d_c - sigma * math.sin(phi) * d_s)
    y = start.y_m + scale * (sigma * math.cos(phi) * d_s + math.sin(phi) * d_c)
    return x, y, heading, curvature


def segment_end(seg: Segment, start: Pose) -> Pose:
    """Pose at the end of one segment."""
    x, y, h, _ = segment_points(seg, start, np.array([seg.length_m]))
    return Pose(float(x[0]), float(y[0]), float(h[0]))


def build_chain(
    start: Pose, segments: list[Segment] | tuple[Segment, ...], ds_max_m: float = 1.0, densify_lines: bool = True
) -> Polyline:
    """Chain segments from a start pose into one densified polyline.

    Each segment is split into ``ceil(length / ds_max_m)`` equal steps, so no
    vertex spacing exceeds `ds_max_m`; segment joints are vertices.

    Parameters
    ----------
    start
        Pose at the chain start.
    segments
        Segments in driving order; the curvature should be continuous across
        joints for a curvature-continuous road (a jump is logged at debug level).
    ds_max_m
        Maximum arc-length spacing of vertices, m (> 0).
    densify_lines
        If False, `Line` segments get only their two end vertices (a straight
        needs no intermediate points; keeps SUMO nets small).

    Returns
    -------
    Polyline
    """
    if not (math.isfinite(ds_max_m) and ds_max_m > 0):
        raise ValueError(f"ds_max_m must be finite and > 0, got {ds_max_m}")
    if not segments:
        raise ValueError("need at least one segment")
    pose = start
    s_offset = 0.0
    parts_s: list[np.ndarray] = []
    parts_x: list[np.ndarray] = []
    parts_y: list[np.ndarray] = []
    parts_h: list[np.ndarray] = []
    parts_k: list[np.ndarray] = []
    prev_k: float | None = None
    for i, seg in enumerate(segments):
        _validate(seg)
        if prev_k is not None and abs(seg.start_curvature_1pm - prev_k) > 1e-12:
            logger.debug("curvature jump %.3g 1/m at joint %d", seg.start_curvature_1pm - prev_k, i)
        n = 1 if (isinstance(seg, Line) and not densify_lines) else max(1, math.ceil(seg.length_m / ds_max_m - 1e-9))
        s_local = np.linspace(0.0, seg.length_m, n + 1)
        x, y, h, k = segment_points(seg, pose, s_local)
        first = 0 if i == 0 else 1  # the joint vertex is shared with the previous segment
        parts_s.append(s_offset + s_local[first:])
        parts_x.append(x[first:])
        parts_y.append(y[first:])
        parts_h.append(h[first:])
        parts_k.append(k[first:])
        pose = Pose(float(x[-1]), float(y[-1]), float(h[-1]))
        s_offset += seg.length_m
        prev_k = seg.end_curvature_1pm
    return Polyline(
        s_m=np.concatenate(parts_s),
        x_m=np.concatenate(parts_x),
        y_m=np.concatenate(parts_y),
        heading_rad=np.concatenate(parts_h),
        curvature_1pm=np.concatenate(parts_k),
    )


def bend(radius_m: float, deflection_rad: float, clothoid_length_m: float) -> list[Segment]:
    """Symmetric curvature-continuous bend: clothoid → arc → clothoid from and back to a straight.

    Parameters
    ----------
    radius_m
        Arc radius, m (> 0).
    deflection_rad
        Total heading change of the bend, rad (left > 0).
    clothoid_length_m
        Length of each clothoid, m; each turns by ``L / (2 R)`` rad, so
        ``|deflection| > L / R`` is required to leave a positive arc.

    Returns
    -------
    list of Segment
        ``[Clothoid(L, 0, κ), Arc(..., κ), Clothoid(L, κ, 0)]`` with ``κ = ±1/R``.
    """
    if not radius_m > 0 or not clothoid_length_m > 0:
        raise ValueError("radius_m and clothoid_length_m must be > 0")
    k = math.copysign(1.0 / radius_m, deflection_rad)
    arc_angle = abs(deflection_rad) - clothoid_length_m / radius_m
    if arc_angle <= 0:
        raise ValueError(
            f"deflection {abs(deflection_rad):.4f} rad too small for clothoids of {clothoid_length_m} m at R={radius_m} m"
        )
    return [
        Clothoid(clothoid_length_m, 0.0, k),
        Arc(arc_angle * radius_m, k),
        Clothoid(clothoid_length_m, k, 0.0),
    ]


def offset_polyline(line: Polyline, offset_m: float) -> Polyline:
    """The parallel curve at a constant lateral offset (left positive), exact at vertices.

    Every vertex moves along its exact normal; arc length is recomputed from the
    parallel curve (``ds' = (1 − κ d) ds``) and curvature becomes ``κ / (1 − κ d)``.

    Parameters
    ----------
    line
        Base curve.
    offset_m
        Lateral offset, m (left > 0); must keep ``1 − κ d > 0`` everywhere.
    """
    d = float(offset_m)
    k = line.curvature_1pm
    factor = 1.0 - k * d  # parallel-curve metric factor (do Carmo, Differential Geometry, §1-7)
    if np.any(factor <= 0):
        raise ValueError(f"offset {d} m crosses the centre of curvature")
    x = line.x_m - d * np.sin(line.heading_rad)
    y = line.y_m + d * np.cos(line.heading_rad)
    ds = np.diff(line.s_m)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (factor[1:] + factor[:-1]) * ds)])
    return Polyline(s_m=s, x_m=x, y_m=y, heading_rad=line.heading_rad.copy(), curvature_1pm=k / factor)


def transform_polyline(line: Polyline, dx_m: float = 0.0, dy_m: float = 0.0, rotate_rad: float = 0.0) -> Polyline:
    """Rigid motion: rotate by `rotate_rad` (rad, CCW) about the origin, then translate by (dx_m, dy_m) (m)."""
    c, s = math.cos(rotate_rad), math.sin(rotate_rad)
    x = c * line.x_m - s * line.y_m + dx_m
    y = s * line.x_m + c * line.y_m + dy_m
    return Polyline(
        s_m=line.s_m.copy(), x_m=x, y_m=y, heading_rad=line.heading_rad + rotate_rad, curvature_1pm=line.curvature_1pm.copy()
    )


def chain_ending_at(
    end: Pose, segments: list[Segment] | tuple[Segment, ...], ds_max_m: float = 1.0, densify_lines: bool = True
) -> Polyline:
    """Like `build_chain`, but placed so that the chain *ends* at pose `end`."""
    raw = build_chain(Pose(0.0, 0.0, 0.0), segments, ds_max_m, densify_lines)
    rot = end.heading_rad - float(raw.heading_rad[-1])
    moved = transform_polyline(raw, rotate_rad=rot)
    return transform_polyline(moved, dx_m=end.x_m - float(moved.x_m[-1]), dy_m=end.y_m - float(moved.y_m[-1]))


def split_at(line: Polyline, s_cuts_m: list[float]) -> list[Polyline]:
    """Split a polyline at arc lengths that are (within 1 mm) existing vertices.

    Returns the pieces with `s_m` restarting at 0 each.
    """
    idx = [0]
    for s_cut in s_cuts_m:
        j = int(np.argmin(np.abs(line.s_m - s_cut)))
        if abs(line.s_m[j] - s_cut) > 1e-3:
            raise ValueError(f"no vertex at s = {s_cut} m (nearest {line.s_m[j]} m)")
        idx.append(j)
    idx.append(len(line.s_m) - 1)
    pieces = []
    for a, b in zip(idx[:-1], idx[1:]):
        if b <= a:
            raise ValueError("cuts must increase strictly inside the line")
        sl = slice(a, b + 1)
        pieces.append(
            Polyline(
                s_m=line.s_m[sl] - line.s_m[a],
                x_m=line.x_m[sl].copy(),
                y_m=line.y_m[sl].copy(),
                heading_rad=line.heading_rad[sl].copy(),
                curvature_1pm=line.curvature_1pm[sl].copy(),
            )
        )
    return pieces
