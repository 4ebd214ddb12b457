"""The drivable lateral span along a lane-centre path, and how far a footprint leaves it.

Built once per run from the net's lane shapes and widths (sumolib): at every sample
of the lane-centre path, the right edge of the edge's rightmost lane and the left edge
of its leftmost lane, as signed lateral offsets from the path (left > 0, m). The
per-step check (`footprint_overhang_m`) is then four interpolations: the ego's
corners, placed by their lateral offset from the path (the CG's offset, the corner
lever arms turned by the heading difference, and the path's curvature to second
order), against the span at their stations.

On junctions (internal edges, ids starting with ``':'``) the drivable area is the
junction's polygon, not lanes: the span there is unbounded (no check), which a
lateral error above `predcomp.sim.driver.LOST_PATH_LAT_ERR_M` still catches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from predcomp.road.road import ReferencePath
from predcomp.scalar import index_at, interp_at

#: The span on junctions, m: finite (np.interp between an infinite and a finite sample
#: gives NaN), far beyond any footprint.
NO_LIMIT_M = 1e9


@dataclass(frozen=True)
class DrivableSpan:
    """Lateral limits of the drivable lanes along a lane-centre path.

    Attributes
    ----------
    s_m
        The lane-centre path's arc length, m.
    right_m, left_m
        Signed lateral offsets from the path of the road's right and left edge, m
        (right_m < 0 < left_m on a normal edge; -/+ `NO_LIMIT_M` on junctions).
    curvature_1pm
        The path's curvature at the samples, 1/m.
    """

    s_m: np.ndarray
    right_m: np.ndarray
    left_m: np.ndarray
    curvature_1pm: np.ndarray


def _signed_offset(px: np.ndarray, py: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Signed distance (left of the polyline's direction > 0) of points from a polyline, m."""
    a, b = shape[:-1], shape[1:]
    d = b - a
    den = np.maximum((d**2).sum(axis=1), 1e-12)
    # (points x segments) foot-point parameters and distances
    t = np.clip(((px[:, None] - a[None, :, 0]) * d[None, :, 0]
                 + (py[:, None] - a[None, :, 1]) * d[None, :, 1]) / den[None, :], 0.0, 1.0)
    qx = a[None, :, 0] + t * d[None, :, 0]
    qy = a[None, :, 1] + t * d[None, :, 1]
    dist2 = (px[:, None] - qx) ** 2 + (py[:, None] - qy) ** 2
    k = np.argmin(dist2, axis=1)
    rows = np.arange(len(px))
    cross = d[k, 0] * (py - a[k, 1]) - d[k, 1] * (px - a[k, 0])
    return np.sign(cross) * np.sqrt(dist2[rows, k])


def drivable_span(lane_path: ReferencePath, net) -> DrivableSpan:
    """The drivable span along ``lane_path`` from a ``sumolib.net.Net``'s lane shapes.

    Raises
    ------
    ValueError
        If a normal edge of the path is not in the net.
    """
    n = len(lane_path.s_m)
    right = np.full(n, -NO_LIMIT_M)
    left = np.full(n, NO_LIMIT_M)
    edges = np.asarray(lane_path.edge_id)
    for edge_id in dict.fromkeys(edges.tolist()):
        if str(edge_id).startswith(":"):
            continue  # junction: no lane-based limit
        if not net.hasEdge(edge_id):
            raise ValueError(f"edge {edge_id!r} of the path is not in the net")
        lanes = net.getEdge(edge_id).getLanes()
        idx = np.flatnonzero(edges == edge_id)
        px, py = lane_path.x_m[idx], lane_path.y_m[idx]
        rightmost, leftmost = lanes[0], lanes[-1]
        # the path's offset from a lane's centre line is minus that centre line's offset
        # from the path: edge = -(offset of the path from the lane centre) -/+ half its width
        right[idx] = -_signed_offset(px, py, np.asarray(rightmost.getShape(), float)) - 0.5 * rightmost.getWidth()
        left[idx] = -_signed_offset(px, py, np.asarray(leftmost.getShape(), float)) + 0.5 * leftmost.getWidth()
    return DrivableSpan(np.asarray(lane_path.s_m, float), right, left, np.asarray(lane_path.curvature_1pm, float))


def footprint_overhang_m(span: DrivableSpan, base_s_m: float, cg_offset_m: float, heading_to_path_rad: float,
                         cg_to_front_m: float, cg_to_rear_m: float, width_m: float) -> float:
    """How far the footprint reaches beyond the drivable span, m (<= 0: inside, by that margin).

    Parameters
    ----------
    span
        From `drivable_span`.
    base_s_m
        The CG's arc length along the lane-centre path, m.
    cg_offset_m
        The CG's lateral offset from the lane-centre path, m (left > 0).
    heading_to_path_rad
        The vehicle's heading relative to the lane-centre path there, rad (wrapped).
    cg_to_front_m, cg_to_rear_m
        CG to the front and rear bumper, m (both > 0).
    width_m
        Vehicle width, m.
    """
    i = min(index_at(span.s_m, base_s_m), len(span.s_m) - 1)
    kappa = float(span.curvature_1pm[i])
    c, s = math.cos(heading_to_path_rad), math.sin(heading_to_path_rad)
    hw = 0.5 * width_m
    beyond_left, beyond_right = [], []
    for a in (cg_to_front_m, -cg_to_rear_m):
        for b in (hw, -hw):
            along = a * c - b * s
            station = base_s_m + along
            # a point `along` ahead on the tangent lies kappa*along^2/2 right of a path
            # curving left (second-order arc)
            lat = cg_offset_m + a * s + b * c - 0.5 * kappa * along * along
            beyond_left.append(lat - interp_at(station, span.s_m, span.left_m))
            beyond_right.append(interp_at(station, span.s_m, span.right_m) - lat)
    return float(max(_max_nan(beyond_left), _max_nan(beyond_right)))


def _max_nan(values: list[float]) -> float:
    """The largest value, NaN if any is NaN (as numpy.max; Python's max skips a NaN after the first)."""
    out = values[0]
    for v in values[1:]:
        if v != v or v > out:
            out = v
    return out
