"""The course an ego drives: its lane-centre path, the manoeuvre on top, and a speed profile.

Built once per run from the net and the route: the lane-centre `ReferencePath`
(`predcomp.road.road`), the scripted manoeuvre as a lateral offset (`predcomp.road.reference`),
and the curvature speed limit of the *road* (not of the manoeuvre: the paper's DLC
is driven at constant speed) as a braking-feasible profile along the lane centre.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from predcomp.errors import UsageError
from predcomp.road.reference import DoubleLaneChange, LaneChange, LateralOffset, OffsetSum, apply_offset
from predcomp.road.road import LANE_END_BLEND, NetInfo, ReferencePath
from predcomp.scalar import index_at, interp_at, wrap_angle_rad
from predcomp.vehicle.state import VehicleState

GRAVITY_MPS2 = 9.81
# Share of the friction limit mu*g the speed profile allows in road curves. 0.5 keeps
# the tyres in their near-linear range (the paper: linear tyres hold to ~0.4 g).
LAT_ACCEL_FRICTION_SHARE = 0.5
# Deceleration assumed when slowing down for a curve ahead (comfortable braking).
CURVE_DECEL_MPS2 = 2.0


@dataclass(frozen=True)
class HorizonReference:
    """The reference path sampled at the MPC's Np+1 predicted stations.

    Station k is where the vehicle is expected after k steps (arc length
    ``s0 + k * vx * dt`` along the path); index 0 is the projection of the current CG.

    Attributes
    ----------
    x_m, y_m
        Reference points in the world frame, m (length Np+1).
    heading_rad
        Path tangent direction, rad CCW from +x (length Np+1).
    curvature_1pm
        Path curvature, 1/m, positive = turning left (length Np+1).
    lateral_error_m
        Signed distance of the current CG from the path, left of it positive, m.
    heading_error_rad
        Current yaw minus the path heading at the projection, rad.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_1pm: np.ndarray
    lateral_error_m: float
    heading_error_rad: float

    def __post_init__(self) -> None:
        n = None
        for name in ("x_m", "y_m", "heading_rad", "curvature_1pm"):
            arr = np.asarray(getattr(self, name), dtype=float)
            object.__setattr__(self, name, arr)
            if arr.ndim != 1:
                raise UsageError(f"HorizonReference.{name} must be 1-D, got shape {arr.shape}")
            if n is None:
                n = arr.size
            elif arr.size != n:
                raise UsageError(f"HorizonReference.{name} has length {arr.size}, x_m has {n}")

    @property
    def size(self) -> int:
        return int(self.x_m.size)

    def first(self, n: int) -> HorizonReference:
        """The first ``n`` stations (an MPC with a shorter horizon on the same period)."""
        if n == self.size:
            return self
        return HorizonReference(self.x_m[:n], self.y_m[:n], self.heading_rad[:n], self.curvature_1pm[:n],
                                self.lateral_error_m, self.heading_error_rad)


@dataclass(frozen=True)
class Course:
    """Reference and speed limits along one route.

    Attributes
    ----------
    lane_path
        Lane-centre path of the route (the manoeuvre's base), arc length from the
        start of the route's first edge.
    path
        The path the ego tracks: `lane_path` plus the manoeuvre offset.
    maneuver_start_base_s_m
        Base arc length of the manoeuvre's X = 0 (None for lane keeping).
    speed_limit_mps
        Curvature speed limit along `lane_path.s_m`, already reduced so that each
        curve ahead can be reached braking at `CURVE_DECEL_MPS2`.
    offsets
        The lateral offsets that make `path` from `lane_path` (scripted manoeuvre,
        then any lane changes decided while driving).
    """

    lane_path: ReferencePath
    path: ReferencePath
    maneuver_start_base_s_m: float | None
    speed_limit_mps: np.ndarray
    offsets: tuple[LateralOffset, ...] = ()

    def with_lane_change(self, start_base_s_m: float, length_m: float, offset_m: float) -> Course:
        """This course with one more lane change (quintic, `predcomp.road.reference.LaneChange`)."""
        offsets = (*self.offsets, LaneChange(start_base_s_m, length_m, offset_m))
        return dataclasses.replace(self, path=apply_offset(self.lane_path, OffsetSum(offsets)),
                                   offsets=offsets)

    @property
    def scripted(self) -> LateralOffset | None:
        """The scripted manoeuvre (the first offset), None if there is none or it was taken out."""
        return self.offsets[0] if self.maneuver_start_base_s_m is not None and self.offsets else None

    def without_scripted(self) -> Course:
        """This course with its scripted manoeuvre taken out (postponed); the path before
        the manoeuvre's start is unchanged, so the ego's arc length stays valid."""
        if self.scripted is None:
            return self
        offsets = self.offsets[1:]
        path = apply_offset(self.lane_path, OffsetSum(offsets)) if offsets else self.lane_path
        return dataclasses.replace(self, path=path, offsets=offsets, maneuver_start_base_s_m=None)

    def with_scripted(self, maneuver: LaneChange | DoubleLaneChange, start_base_s_m: float) -> Course:
        """This course with the scripted ``maneuver`` put back, starting at ``start_base_s_m``
        (ahead of the ego: the path behind it is unchanged)."""
        moved = dataclasses.replace(maneuver, start_s_m=start_base_s_m)
        offsets = (moved, *self.offsets)
        return dataclasses.replace(self, path=apply_offset(self.lane_path, OffsetSum(offsets)), offsets=offsets,
                                   maneuver_start_base_s_m=start_base_s_m)

    def lane_width_at(self, base_s_m: float) -> float:
        """Width of the lane-centre path's lane at a lane-centre arc length, m."""
        i = min(index_at(self.lane_path.s_m, base_s_m), len(self.lane_path.s_m) - 1)
        return float(self.lane_path.lane_width_m[i])

    def base_s(self, path_s_m: float) -> float:
        """Lane-centre arc length at a `path` arc length, m."""
        return interp_at(path_s_m, self.path.s_m, self.path.base_s_m)

    def speed_limit_at(self, base_s_m: float) -> float:
        """Curvature speed limit at a lane-centre arc length, m/s."""
        return interp_at(base_s_m, self.lane_path.s_m, self.speed_limit_mps)

    def horizon(self, state: VehicleState, s_hint_m: float, steps: int, dt_s: float,
                min_spacing_mps: float = 0.5) -> tuple[HorizonReference, float]:
        """The path sampled at the MPC's predicted stations, and the projection's arc length.

        Station k lies ``k * max(vx, min_spacing_mps) * dt_s`` along `path` from the
        projection of the CG (windowed search around ``s_hint_m``).
        """
        s0, lat = self.path.project(state.x_m, state.y_m, s_hint_m)
        stations = s0 + np.arange(steps + 1) * max(state.vx_mps, min_spacing_mps) * dt_s
        x, y, heading, curvature = self.path.interpolate(stations)
        ref = HorizonReference(x_m=x, y_m=y, heading_rad=heading, curvature_1pm=curvature,
                               lateral_error_m=lat,
                               heading_error_rad=wrap_angle_rad(state.yaw_rad - float(heading[0])))
        return ref, s0


def speed_profile(path: ReferencePath, lat_accel_mps2: float, decel_mps2: float) -> np.ndarray:
    """Highest speed at each sample such that |kappa| v² <= lat_accel and every
    lower limit ahead is reachable braking at ``decel_mps2`` (backward pass), m/s."""
    kappa = np.abs(path.curvature_1pm)
    v = np.sqrt(lat_accel_mps2 / np.maximum(kappa, 1e-6))
    ds = np.diff(path.s_m)
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * decel_mps2 * ds[i]))
    return v


def build_course(lane_path: ReferencePath, maneuver: str, start_base_s_m: float, *,
                 length_m: float = 0.0, offset_m: float = 0.0, amplitude_scale: float = 1.0,
                 mu: float = 1.0) -> Course:
    """Put a manoeuvre on a lane-centre path.

    Parameters
    ----------
    lane_path
        Lane-centre path of the route.
    maneuver
        ``"lane_centre"``, ``"lane_change"`` or ``"double_lane_change"``.
    start_base_s_m
        Lane-centre arc length where the manoeuvre starts (X = 0 of the DLC), m.
    length_m, offset_m
        Lane change length and final lateral offset (left positive), m.
    amplitude_scale
        Scale of the paper's DLC (0.5 = half amplitude).
    mu
        Road friction, for the curvature speed limit.
    """
    offsets: tuple[LateralOffset, ...] = ()
    if maneuver == "lane_change":
        offsets = (LaneChange(start_base_s_m, length_m, offset_m),)
    elif maneuver == "double_lane_change":
        offsets = (DoubleLaneChange(start_base_s_m, amplitude_scale),)
    path = apply_offset(lane_path, OffsetSum(offsets)) if offsets else lane_path
    limits = speed_profile(lane_path, LAT_ACCEL_FRICTION_SHARE * mu * GRAVITY_MPS2,
                           CURVE_DECEL_MPS2)
    return Course(lane_path=lane_path, path=path,
                  maneuver_start_base_s_m=None if maneuver == "lane_centre" else start_base_s_m,
                  speed_limit_mps=limits, offsets=offsets)


def lane_blend_offsets(lane_path: ReferencePath, blend: tuple[float, float] = LANE_END_BLEND) -> tuple[LaneChange, ...]:
    """The lane-centre path's own lane changes (an ending lane blended into the next one, as
    `predcomp.road.road.lane_centre_path` builds it) as lateral offsets of its arc length, m.

    A lane index change between two samples of one edge marks a blend over the fractions
    ``blend`` of that edge, one lane width per index (left positive).
    """
    out = []
    edges, lanes, s = lane_path.edge_id, lane_path.lane_index, lane_path.s_m
    for i in np.flatnonzero((edges[1:] == edges[:-1]) & (lanes[1:] != lanes[:-1])):
        on_edge = np.flatnonzero(edges == edges[i])
        s0, s1 = float(s[on_edge[0]]), float(s[on_edge[-1]])
        width = float(lane_path.lane_width_m[i])
        out.append(LaneChange(s0 + blend[0] * (s1 - s0), (blend[1] - blend[0]) * (s1 - s0),
                              float(lanes[i + 1] - lanes[i]) * width))
    return tuple(out)


def lanes_left_of(lane_path: ReferencePath, net: NetInfo) -> np.ndarray:
    """Lanes left of the lane-centre path's lane at each of its samples.

    On a junction (internal edge) the fewer of the normal edges before and after it.
    """
    counts = {edge_id: e.lane_count for edge_id, e in net.edges.items()}
    left = np.array([counts[e] - 1 - int(i) if e in counts else -1
                     for e, i in zip(lane_path.edge_id, lane_path.lane_index)], dtype=np.int64)
    normal = np.flatnonzero(left >= 0)
    for k in np.flatnonzero(left < 0):
        before, after = normal[normal < k], normal[normal > k]
        vals = [left[before[-1]]] if before.size else []
        vals += [left[after[0]]] if after.size else []
        left[k] = min(vals) if vals else 0
    return left
