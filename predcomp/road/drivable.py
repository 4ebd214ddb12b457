"""The drivable area along a lane-centre path, as a lateral span, and how far a footprint leaves it.

The drivable area is what SUMO drives on, as a union of polygons (shapely), built once per
run from the net:

- every lane (allowing a road vehicle class) of the route's edges and of the edges they
  connect to or from (a diverging ramp, a merging lane, a cross street);
- the junction shapes (``<junction shape>``) at both ends of the route's edges, and every
  internal lane of those junctions;
- the connector across a junction gap of a net without internal links (the incoming
  lane's end joined to the outgoing lane's start, per connection, as wide as the lanes);
- a taper where one route edge continues into the next within `TAPER_MAX_TURN_DEG`: the
  convex hull of both edges' lane areas within `TAPER_M` of the joint. Lane shapes of
  converted nets jog sideways there (a lane-count change with the edge drawn on the
  carriageway's centre line) over a zero-length junction; a driver sees a taper, the
  smoothed reference path drives one.

At every sample of the lane-centre path a ray along the path's normal is cut with the
polygons; the pieces (merged across gaps below `MERGE_GAP_M`, the slivers between
neighbouring polygons) give the connected stretch that holds the path: its right and left
ends as signed lateral offsets (left > 0, m). The per-step check (`footprint_overhang_m`)
is then four interpolations: the ego's corners, placed by their lateral offset from the
path (the CG's offset, the corner lever arms turned by the heading difference, and the
path's curvature to second order), against the span at their stations. Where no polygon
holds the path (a net without junction shapes, say) the span is unbounded there (no
check), which a lateral error above `predcomp.sim.driver.LOST_PATH_LAT_ERR_M` still catches.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.ops

from predcomp.road.road import TRAFFIC_VCLASSES, ReferencePath
from predcomp.scalar import index_at, interp_at

logger = logging.getLogger(__name__)

#: The span where no drivable polygon holds the path, m: finite (np.interp between an
#: infinite and a finite sample gives NaN), far beyond any footprint.
NO_LIMIT_M = 1e9
#: How far to either side of the path the drivable area is looked for, m.
RAY_HALF_LENGTH_M = 30.0
#: Pieces of the area along a ray closer than this are one stretch (the slivers between
#: a lane's end and a junction outline rounded to 1 cm), m.
MERGE_GAP_M = 0.05
#: The path's first and last sample are looked at this far inside the path, m (a ray
#: along a lane's flat end would graze it).
END_NUDGE_M = 0.1
#: Every lane polygon reaches this far past its lane's ends, m.
END_OVERLAP_M = 0.02
#: A taper joins consecutive route edges whose lanes meet within this turn, deg ...
TAPER_MAX_TURN_DEG = 30.0
#: ... over this length of each edge from the joint, m.
TAPER_M = 10.0
#: Lane polygons are cut into pieces about this long (fewer ray-polygon pairs to cut), m.
PIECE_M = 10.0


#: Spans of the most recent (net, path) pairs: a batch drives one route many times.
SPAN_CACHE_SIZE = 8
_SPANS: dict = {}


@dataclass(frozen=True)
class DrivableSpan:
    """Lateral limits of the drivable area along a lane-centre path.

    Attributes
    ----------
    s_m
        The lane-centre path's arc length, m.
    right_m, left_m
        Signed lateral offsets from the path of the drivable area's right and left end
        along the path's normal, m (right_m <= 0 <= left_m; -/+ `NO_LIMIT_M` where no
        drivable polygon holds the path).
    curvature_1pm
        The path's curvature at the samples, 1/m.
    """

    s_m: np.ndarray
    right_m: np.ndarray
    left_m: np.ndarray
    curvature_1pm: np.ndarray


def _drives_on(lane) -> bool:
    """Whether a sumolib lane is road (a road vehicle class may use it; not a walking area or crossing)."""
    if lane.getEdge().getFunction() in ("walkingarea", "crossing"):
        return False
    return any(lane.allows(c) for c in TRAFFIC_VCLASSES)


def _line_pieces(shape: np.ndarray) -> list[np.ndarray]:
    """A polyline cut into overlapping pieces of about `PIECE_M`: each piece shares its last
    segment with the next one, so every vertex's mitre lies inside one piece."""
    line = shapely.segmentize(shapely.linestrings(shape), PIECE_M)
    pts = shapely.get_coordinates(line)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    u = np.concatenate([[0.0], np.cumsum(seg)])
    out, i = [], 0
    while i < len(pts) - 1:
        j = int(np.searchsorted(u, u[i] + PIECE_M, side="right"))
        j = min(max(j, i + 1), len(pts) - 1)
        out.append(pts[i:min(j + 2, len(pts))])  # one segment into the next piece
        i = j
    return out


def _strip(shape: np.ndarray, width_m: float) -> list:
    """Polygons of a lane (its shape buffered by half its width, flat ends, mitred joints)."""
    shape = np.array(shape, dtype=float)[:, :2]
    seg = np.hypot(*np.diff(shape, axis=0).T) if len(shape) > 1 else np.zeros(0)
    shape, seg = shape[np.concatenate([[True], seg > 1e-6])], seg[seg > 1e-6]
    if len(shape) < 2:
        return []
    # a little longer at both ends: strips that abut (consecutive edges) overlap, so no ray
    # along a joint grazes both
    shape[0] -= END_OVERLAP_M * (shape[1] - shape[0]) / seg[0]
    shape[-1] += END_OVERLAP_M * (shape[-1] - shape[-2]) / seg[-1]
    lines = [shapely.linestrings(piece) for piece in _line_pieces(shape)]
    polys = shapely.buffer(lines, 0.5 * width_m, cap_style="flat", join_style="mitre", mitre_limit=5.0)
    return [p for p in polys if not p.is_empty]


def _lane_end(shape, from_end: bool, length_m: float) -> np.ndarray:
    """The first (or last) ``length_m`` of a lane shape."""
    line = shapely.linestrings(np.asarray(shape, dtype=float)[:, :2])
    total = line.length
    part = (shapely.ops.substring(line, max(total - length_m, 0.0), total) if from_end
            else shapely.ops.substring(line, 0.0, min(length_m, total)))
    return shapely.get_coordinates(part)


def _heading_at(shape, at_end: bool) -> float:
    a = np.asarray(shape, dtype=float)[:, :2]
    d = a[-1] - a[-2] if at_end else a[1] - a[0]
    return math.atan2(d[1], d[0])


def drivable_polygons(net, route_edges: Iterable[str]) -> list:
    """The drivable area around a route as shapely polygons (see the module docstring).

    Parameters
    ----------
    net
        A ``sumolib.net.Net`` read with internal lanes.
    route_edges
        The route's normal edges in driving order.

    Raises
    ------
    ValueError
        If an edge is not in the net.
    """
    route = []
    for edge_id in route_edges:
        if not net.hasEdge(edge_id):
            raise ValueError(f"edge {edge_id!r} of the path is not in the net")
        route.append(net.getEdge(edge_id))
    edges = dict.fromkeys(route)
    for e in route:
        for other in (*e.getOutgoing(), *e.getIncoming()):
            if other.getFunction() not in ("internal", "walkingarea", "crossing"):
                edges.setdefault(other)
    polys: list = []
    for e in edges:
        for ln in e.getLanes():
            if _drives_on(ln):
                polys.extend(_strip(ln.getShape(), ln.getWidth()))
    nodes = dict.fromkeys(n for e in route for n in (e.getFromNode(), e.getToNode()))
    for node in nodes:
        shape = np.asarray(node.getShape(), dtype=float)
        if len(shape) >= 3:
            outline = shapely.make_valid(shapely.polygons(shape[:, :2]))
            if outline.area > 1e-3:
                polys.append(outline)
        for lane_id in node.getInternal():
            try:
                ln = net.getLane(lane_id)
            except (KeyError, ValueError):  # an id sumolib does not know (or an empty one)
                continue
            if _drives_on(ln):
                polys.extend(_strip(ln.getShape(), ln.getWidth()))
    for a, b in zip(route[:-1], route[1:]):
        ends, starts = [], []
        for conn in a.getOutgoing().get(b, []):
            lin, lout = conn.getFromLane(), conn.getToLane()
            if not conn.getViaLaneID():  # a junction gap: the connector
                p, q = np.asarray(lin.getShape(), float)[-1, :2], np.asarray(lout.getShape(), float)[0, :2]
                polys.extend(_strip(np.vstack([p, q]), 0.5 * (lin.getWidth() + lout.getWidth())))
        if abs(math.remainder(_heading_at(b.getLanes()[0].getShape(), False)
                              - _heading_at(a.getLanes()[-1].getShape(), True), 2 * math.pi)) \
                > math.radians(TAPER_MAX_TURN_DEG):
            continue
        for ln in a.getLanes():
            if _drives_on(ln):
                ends.extend(_strip(_lane_end(ln.getShape(), True, TAPER_M), ln.getWidth()))
        for ln in b.getLanes():
            if _drives_on(ln):
                starts.extend(_strip(_lane_end(ln.getShape(), False, TAPER_M), ln.getWidth()))
        if ends and starts:
            polys.append(shapely.union_all(ends + starts).convex_hull)
    return polys


def drivable_span(lane_path: ReferencePath, net) -> DrivableSpan:
    """The drivable span along ``lane_path`` from a ``sumolib.net.Net`` (`drivable_polygons`
    around the path's normal edges, cut along the path's normals); the last
    `SPAN_CACHE_SIZE` are kept (read-only) for the next run on the same net and path.

    Raises
    ------
    ValueError
        If a normal edge of the path is not in the net.
    """
    route = [str(e) for e in dict.fromkeys(np.asarray(lane_path.edge_id).tolist())
             if not str(e).startswith(":")]
    digest = hashlib.sha1(b"".join(np.ascontiguousarray(a, dtype=float).tobytes() for a in (
        lane_path.s_m, lane_path.x_m, lane_path.y_m, lane_path.heading_rad, lane_path.curvature_1pm)))
    key = (net, tuple(route), digest.hexdigest())
    if key in _SPANS:
        return _SPANS[key]
    polys = drivable_polygons(net, route)
    x, y = np.array(lane_path.x_m, float), np.array(lane_path.y_m, float)
    heading = np.asarray(lane_path.heading_rad, float)
    for i, inward in ((0, END_NUDGE_M), (-1, -END_NUDGE_M)):  # off the lanes' flat ends
        x[i] += inward * math.cos(heading[i])
        y[i] += inward * math.sin(heading[i])
    right, left = ray_spans(x, y, heading, polys)
    missing = right <= -NO_LIMIT_M
    if missing.any():
        gaps = sorted({str(e) for e in np.asarray(lane_path.edge_id)[missing]})
        logger.warning("no drivable polygon holds the path at %d of %d samples (edges %s): no off-road "
                       "check there", int(missing.sum()), len(missing), ", ".join(gaps[:5]))
    span = DrivableSpan(*(np.array(a, dtype=float) for a in (lane_path.s_m, right, left, lane_path.curvature_1pm)))
    for a in (span.s_m, span.right_m, span.left_m, span.curvature_1pm):
        a.setflags(write=False)  # shared by the runs on the same path
    while len(_SPANS) >= SPAN_CACHE_SIZE:
        _SPANS.pop(next(iter(_SPANS)))
    _SPANS[key] = span
    return span


def ray_spans(x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray, polys: list
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the right and left end (signed lateral offsets along the normal, left > 0,
    m) of the stretch of the polygons' union that holds the point, on a ray of
    ±`RAY_HALF_LENGTH_M` along the normal of ``heading_rad``; -/+ `NO_LIMIT_M` where no
    polygon holds the point. Pieces closer than `MERGE_GAP_M` are one stretch.

    Candidate (ray, polygon) pairs come from an STRtree; each pair's crossings with the
    polygon's rings (even-odd) give the polygon's pieces along the ray.
    """
    n = len(x_m)
    right, left = np.full(n, -NO_LIMIT_M), np.full(n, NO_LIMIT_M)
    geoms = shapely.get_parts(np.asarray(polys, dtype=object))
    geoms = geoms[shapely.get_type_id(geoms) == 3]  # polygons (make_valid may add lines)
    if len(geoms) == 0 or n == 0:
        return right, left
    nx, ny = -np.sin(heading_rad), np.cos(heading_rad)
    h = RAY_HALF_LENGTH_M
    rays = shapely.linestrings(np.stack([np.column_stack([x_m - h * nx, y_m - h * ny]),
                                         np.column_stack([x_m + h * nx, y_m + h * ny])], axis=1))
    ray_i, poly_i = shapely.STRtree(geoms).query(rays, predicate="intersects")
    # every ring segment of every polygon: (a, b) and its polygon
    rings, ring_poly = shapely.get_rings(geoms, return_index=True)
    pts, pt_ring = shapely.get_coordinates(rings, return_index=True)
    same = pt_ring[1:] == pt_ring[:-1]
    seg_a, seg_b, seg_poly = pts[:-1][same], pts[1:][same], ring_poly[pt_ring[:-1][same]]
    order = np.argsort(seg_poly, kind="stable")
    seg_a, seg_b, seg_poly = seg_a[order], seg_b[order], seg_poly[order]
    first = np.searchsorted(seg_poly, np.arange(len(geoms)))
    count = np.bincount(seg_poly, minlength=len(geoms))
    # expand the pairs into (pair, segment) rows
    per_pair = count[poly_i]
    pair = np.repeat(np.arange(len(ray_i)), per_pair)
    seg = first[poly_i][pair] + (np.arange(len(pair)) - np.repeat(np.cumsum(per_pair) - per_pair, per_pair))
    r = ray_i[pair]
    px, py, ux, uy = x_m[r], y_m[r], nx[r], ny[r]
    ax, ay = seg_a[seg, 0] - px, seg_a[seg, 1] - py
    bx, by = seg_b[seg, 0] - px, seg_b[seg, 1] - py
    # which side of the ray's line each end is on; a segment crosses when its ends are on
    # different sides, an end on the line counting as the right side (the crossing-number
    # rule: a ray through a vertex or along an edge still pairs its crossings)
    sa, sb = ux * ay - uy * ax, ux * by - uy * bx
    hit = (sa > 0.0) != (sb > 0.0)
    ta, tb = ax * ux + ay * uy, bx * ux + by * uy
    den = np.where(hit, sa - sb, 1.0)
    t = ta + (tb - ta) * sa / den  # along the ray
    pair, t = pair[hit], t[hit]
    order = np.lexsort((t, pair))
    pair, t = pair[order], t[order]
    start = np.concatenate([[0], np.flatnonzero(np.diff(pair)) + 1])
    rank = np.arange(len(pair)) - np.repeat(start, np.diff(np.concatenate([start, [len(pair)]])))
    even = np.flatnonzero((rank % 2 == 0)[:-1] & (pair[1:] == pair[:-1]))
    owner = ray_i[pair[even]]
    lo, hi = np.clip(t[even], -h, h), np.clip(t[even + 1], -h, h)
    if owner.size == 0:
        return right, left
    order = np.lexsort((lo, owner))
    owner, lo, hi = owner[order], lo[order], hi[order]
    bounds = np.flatnonzero(np.diff(owner)) + 1
    for k0, k1 in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [len(owner)]])):
        a, b = lo[k0], hi[k0]
        for k in range(k0 + 1, k1 + 1):
            if k < k1 and lo[k] <= b + MERGE_GAP_M:
                b = max(b, hi[k])
                continue
            if a - MERGE_GAP_M <= 0.0 <= b + MERGE_GAP_M:
                right[owner[k0]], left[owner[k0]] = min(a, 0.0), max(b, 0.0)
                break
            if k < k1:
                a, b = lo[k], hi[k]
    return right, left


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
