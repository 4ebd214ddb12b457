"""The road seen by the controller: SUMO nets read with sumolib, and lane-centre reference paths.

This module owns reading built ``.net.xml`` files (cached), the static facts a
scenario validator needs (`edge_info`: edges, lane counts, per-lane lengths,
successors), and `lane_centre_path`: the centre line of the lanes a vehicle
follows along a route, taken from the built net's lane shapes and the internal
junction lanes (never ``pos × length``), smoothed into a curvature-continuous
`ReferencePath` sampled in arc length with position, heading, curvature, lane
width, lane index and edge id. `ReferencePath` also owns interpolation and
projection of a point onto the path (windowed, so loops that pass near
themselves project correctly). sumolib is imported here; libsumo/traci are not.
"""

from __future__ import annotations

import functools
import logging
import math
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit
from scipy.interpolate import make_lsq_spline

from predcomp.errors import UsageError
from predcomp.scalar import index_at

logger = logging.getLogger(__name__)

#: warn when the smoothed path leaves the raw lane shape by more than this, m
SHAPE_DEVIATION_WARN_M = 0.05


# --------------------------------------------------------------------------- reading nets


@functools.lru_cache(maxsize=16)
def _read_net_cached(path: str, mtime_ns: int):  # noqa: ARG001 - mtime is part of the cache key
    import sumolib

    return sumolib.net.readNet(path, withInternal=True)


def read_net(path: str | Path):
    """Read a SUMO ``.net.xml`` with internal lanes (``withInternal=True``), cached.

    The cache key is the resolved path and the file's modification time, so a
    rebuilt net is re-read. Returns a ``sumolib.net.Net``; treat it as read-only.

    Raises
    ------
    UsageError
        If the file does not exist or cannot be parsed.
    """
    p = Path(path).resolve()
    if not p.is_file():
        raise UsageError(f"{path}: no such SUMO net file")
    try:
        return _read_net_cached(str(p), p.stat().st_mtime_ns)
    except Exception as exc:  # sumolib raises assorted parser errors
        raise UsageError(f"{path}: cannot read SUMO net: {exc}") from exc


@dataclass(frozen=True)
class EdgeInfo:
    """Static facts about one normal (non-internal) edge.

    Attributes
    ----------
    id
        Edge id.
    lane_count
        Number of lanes (index 0 = rightmost).
    lane_lengths_m
        SUMO lane lengths (the unit of lane positions), m, by lane index.
    lane_shape_lengths_m
        Geometric lengths of the lane shapes, m, by lane index.
    lane_widths_m
        Lane widths, m, by lane index.
    speed_mps
        Speed limit of lane 0, m/s.
    successors
        Ids of the edges reachable from this edge over a connection.
    lane_successors
        For each lane index, the ``(to_edge, to_lane)`` pairs it connects to.
    lane_vclasses
        For each lane index, which of `TRAFFIC_VCLASSES` its permissions allow.
    """

    id: str
    lane_count: int
    lane_lengths_m: tuple[float, ...]
    lane_shape_lengths_m: tuple[float, ...]
    lane_widths_m: tuple[float, ...]
    speed_mps: float
    successors: tuple[str, ...]
    lane_successors: tuple[tuple[tuple[str, int], ...], ...]
    lane_vclasses: tuple[frozenset[str], ...] = ()

    def allows(self, lane: int, vclass: str) -> bool:
        """Whether lane ``lane`` allows ``vclass`` (True where permissions are not known)."""
        return not self.lane_vclasses or vclass in self.lane_vclasses[lane]


#: Vehicle classes whose lane permissions the net facts record (the ego and the traffic mix).
TRAFFIC_VCLASSES = ("passenger", "truck", "coach", "bus", "delivery")


@dataclass(frozen=True)
class NetInfo:
    """Static facts about a net that scenario validation needs (normal edges only)."""

    edges: Mapping[str, EdgeInfo]

    def has_edge(self, edge_id: str) -> bool:
        """Whether a normal edge `edge_id` exists."""
        return edge_id in self.edges

    def follow_lanes(self, route_edges: Sequence[str], start_lane: int) -> list[int]:
        """Lane index on which every route edge is entered when following `start_lane` (see `route_lane_pieces`).

        A lane without a connection to the next route edge is left for the
        nearest lane of the same edge that has one (as `lane_centre_path` does).

        Raises
        ------
        UsageError
            If no lane of an edge connects to the next route edge.
        """
        lanes = [start_lane]
        for a, b in zip(route_edges[:-1], route_edges[1:]):
            cur = lanes[-1]
            succ = self.edges[a].lane_successors
            targets = [tl for (te, tl) in succ[cur] if te == b]
            if not targets:
                ok = [i for i, ls in enumerate(succ) if any(te == b for te, _ in ls)]
                if not ok:
                    raise UsageError(f"no lane of edge {a!r} connects to edge {b!r}")
                cur = _pick_lane(ok, cur)
                targets = [tl for (te, tl) in succ[cur] if te == b]
            lanes.append(_pick_lane(targets, cur))
        return lanes


def _pick_lane(candidates: Sequence[int], current: int) -> int:
    """Keep the lane index if offered, else the nearest one (lower index on ties)."""
    if current in candidates:
        return current
    return min(candidates, key=lambda i: (abs(i - current), i))


def _polyline_length(shape: Sequence[tuple[float, float]]) -> float:
    a = np.asarray(shape, dtype=float)
    return float(np.sum(np.hypot(np.diff(a[:, 0]), np.diff(a[:, 1])))) if len(a) > 1 else 0.0


def edge_info(net) -> NetInfo:
    """Static edge facts of a ``sumolib.net.Net`` (normal edges only), for scenario validation."""
    edges: dict[str, EdgeInfo] = {}
    for e in net.getEdges(withInternal=False):
        if e.getFunction():
            continue
        lanes = e.getLanes()
        lane_succ = []
        for ln in lanes:
            lane_succ.append(
                tuple(sorted((c.getTo().getID(), c.getToLane().getIndex()) for c in ln.getOutgoing() if not c.getTo().getFunction()))
            )
        succ = sorted({te for ls in lane_succ for te, _ in ls})
        edges[e.getID()] = EdgeInfo(
            id=e.getID(),
            lane_count=len(lanes),
            lane_lengths_m=tuple(float(ln.getLength()) for ln in lanes),
            lane_shape_lengths_m=tuple(_polyline_length(ln.getShape()) for ln in lanes),
            lane_widths_m=tuple(float(ln.getWidth()) for ln in lanes),
            speed_mps=float(lanes[0].getSpeed()),
            successors=tuple(succ),
            lane_successors=tuple(lane_succ),
            lane_vclasses=tuple(frozenset(c for c in TRAFFIC_VCLASSES if ln.allows(c)) for ln in lanes),
        )
    return NetInfo(edges=types.MappingProxyType(edges))


# --------------------------------------------------------------------------- reference path


@dataclass(frozen=True)
class ReferencePath:
    """A path sampled in arc length: the lane centre (or a manoeuvre offset from it).

    All arrays have one entry per sample, N >= 2; `s_m` starts at 0 and increases
    strictly. Heading is unwrapped (continuous, may leave [-π, π]).

    Attributes
    ----------
    s_m
        Arc length along this path, m.
    x_m, y_m
        Position, world frame, m.
    heading_rad
        Tangent heading, rad CCW from +x, unwrapped.
    curvature_1pm
        Signed curvature, 1/m (left turn > 0).
    lane_width_m
        Width of the lane the sample belongs to, m.
    lane_index
        Index of that lane in its edge (on internal junction lanes: the internal lane's index).
    edge_id
        Edge of that lane (internal junction edges start with ``':'``).
    base_s_m
        Arc length along the lane-centre path this path was derived from, m
        (equals `s_m` for a lane-centre path).
    offset_m
        Lateral offset from that lane-centre path, m (left > 0; zero for a lane-centre path).
    """

    s_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_1pm: np.ndarray
    lane_width_m: np.ndarray
    lane_index: np.ndarray
    edge_id: np.ndarray
    base_s_m: np.ndarray
    offset_m: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.s_m)
        if n < 2:
            raise ValueError("a ReferencePath needs at least 2 samples")
        for name in ("x_m", "y_m", "heading_rad", "curvature_1pm", "lane_width_m", "lane_index", "edge_id", "base_s_m", "offset_m"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} samples, s_m has {n}")
        for name in ("s_m", "x_m", "y_m", "heading_rad", "curvature_1pm", "base_s_m", "offset_m"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} has non-finite values")
        if not np.all(np.diff(self.s_m) > 0):
            raise ValueError("s_m must increase strictly")
        for name in ("s_m", "x_m", "y_m", "heading_rad", "curvature_1pm", "lane_width_m", "lane_index", "edge_id", "base_s_m", "offset_m"):
            arr = np.array(getattr(self, name), copy=True)  # own, read-only copies: the path is immutable
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def from_curve(
        cls,
        s_m: np.ndarray,
        x_m: np.ndarray,
        y_m: np.ndarray,
        heading_rad: np.ndarray,
        curvature_1pm: np.ndarray,
        lane_width_m: float = 3.5,
        edge_id: str = "",
    ) -> ReferencePath:
        """A lane-centre path from plain curve samples (synthetic roads, tests); one lane of `lane_width_m` (m)."""
        s = np.asarray(s_m, dtype=float)
        return cls(
            s_m=s,
            x_m=np.asarray(x_m, dtype=float),
            y_m=np.asarray(y_m, dtype=float),
            heading_rad=np.unwrap(np.asarray(heading_rad, dtype=float)),
            curvature_1pm=np.asarray(curvature_1pm, dtype=float),
            lane_width_m=np.full(len(s), float(lane_width_m)),
            lane_index=np.zeros(len(s), dtype=int),
            edge_id=np.full(len(s), edge_id, dtype=object),
            base_s_m=s.copy(),
            offset_m=np.zeros(len(s)),
        )

    @property
    def length_m(self) -> float:
        """Total arc length, m."""
        return float(self.s_m[-1] - self.s_m[0])

    def interpolate(self, s_m: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pose and curvature at arc lengths `s_m` (m).

        Position uses cubic Hermite interpolation with the unit tangents as
        slopes (exact to O(h⁴ κ³)); heading and curvature are linear. Beyond
        either end the path is extended straight along the end tangent (heading
        constant, curvature 0).

        Returns
        -------
        x_m, y_m, heading_rad, curvature_1pm
            Arrays shaped like `s_m`.
        """
        s = np.asarray(s_m, dtype=float)
        out = _interp_many(self.s_m, self.x_m, self.y_m, self.heading_rad, self.curvature_1pm,
                           np.ascontiguousarray(s.ravel()))
        return tuple(out[j].reshape(s.shape) for j in range(4))  # type: ignore[return-value]

    def project(self, x_m: float, y_m: float, s_hint_m: float | None = None, window_m: float = 30.0) -> tuple[float, float]:
        """Nearest point of the path to (x_m, y_m): arc length and signed lateral offset.

        Parameters
        ----------
        x_m, y_m
            The point, m.
        s_hint_m
            Expected arc length, m (e.g. the previous projection). With a hint only
            samples within ``±window_m`` are searched (O(window) per call, and the
            right branch is found where a loop passes near itself); without, the
            whole path is searched.
        window_m
            Half-width of the search window, m.

        Returns
        -------
        s_m, lateral_offset_m
            Arc length of the foot point (may lie outside ``[0, length]`` if the
            point is beyond an end, measured along the end tangent), and the signed
            distance from it, m (left of the direction of travel > 0).
        """
        sv = self.s_m
        if s_hint_m is None:
            lo, hi = 0, len(sv) - 1
        else:
            lo = max(0, index_at(sv, s_hint_m - window_m) - 1)
            hi = min(len(sv) - 1, index_at(sv, s_hint_m + window_m) + 1)
            if hi - lo < 1:
                lo, hi = max(0, min(lo, len(sv) - 2)), max(1, min(hi, len(sv) - 1))
        s, lat = _project(sv, self.x_m, self.y_m, self.heading_rad, self.curvature_1pm,
                          float(x_m), float(y_m), lo, hi)
        return float(s), float(lat)


@njit(cache=True)
def _interp_point(sv, xv, yv, hv, kv, s):
    """One sample of `ReferencePath.interpolate` (see there); numba for the hot path."""
    n = sv.size
    sc = min(max(s, sv[0]), sv[n - 1])
    i = np.searchsorted(sv, sc, side="right") - 1
    i = min(max(i, 0), n - 2)
    h = sv[i + 1] - sv[i]
    t = (sc - sv[i]) / h
    t2, t3 = t * t, t * t * t
    h00, h10, h01, h11 = 2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + t, -2 * t3 + 3 * t2, t3 - t2
    th0, th1 = hv[i], hv[i + 1]
    x = h00 * xv[i] + h10 * h * math.cos(th0) + h01 * xv[i + 1] + h11 * h * math.cos(th1)
    y = h00 * yv[i] + h10 * h * math.sin(th0) + h01 * yv[i + 1] + h11 * h * math.sin(th1)
    heading = th0 + t * (th1 - th0)
    curvature = kv[i] + t * (kv[i + 1] - kv[i])
    beyond = s - sc  # signed distance past an end (0 inside)
    if beyond != 0.0:
        x += beyond * math.cos(heading)
        y += beyond * math.sin(heading)
        curvature = 0.0
    return x, y, heading, curvature


@njit(cache=True)
def _interp_many(sv, xv, yv, hv, kv, s):
    out = np.empty((4, s.size))
    for j in range(s.size):
        out[0, j], out[1, j], out[2, j], out[3, j] = _interp_point(sv, xv, yv, hv, kv, s[j])
    return out


@njit(cache=True)
def _project(sv, xv, yv, hv, kv, px, py, lo, hi):
    """`ReferencePath.project` on samples lo..hi: nearest segment, then Newton on the curve."""
    n = sv.size
    best, best_d2, best_t = lo, np.inf, 0.0
    for i in range(lo, hi):
        dx, dy = xv[i + 1] - xv[i], yv[i + 1] - yv[i]
        t = ((px - xv[i]) * dx + (py - yv[i]) * dy) / (dx * dx + dy * dy)
        t_min = -np.inf if (i == lo and lo == 0) else 0.0  # before the start: start tangent
        t_max = np.inf if (i == hi - 1 and hi == n - 1) else 1.0  # past the end: end tangent
        t = min(max(t, t_min), t_max)
        d2 = (xv[i] + t * dx - px) ** 2 + (yv[i] + t * dy - py) ** 2
        if d2 < best_d2:
            best, best_d2, best_t = i, d2, t
    s = sv[best] + best_t * (sv[best + 1] - sv[best])
    # Newton on g(s) = (r(s) - p)·T(s); g'(s) = 1 - κ d (Frenet: T' = κ N)
    for _ in range(2):
        rx, ry, th, k = _interp_point(sv, xv, yv, hv, kv, s)
        cx, sx = math.cos(th), math.sin(th)
        along = (px - rx) * cx + (py - ry) * sx
        lat = -(px - rx) * sx + (py - ry) * cx
        denom = 1.0 - k * lat
        if denom <= 0.1:
            break
        s += along / denom
    rx, ry, th, _ = _interp_point(sv, xv, yv, hv, kv, s)
    return s, -(px - rx) * math.sin(th) + (py - ry) * math.cos(th)


@dataclass(frozen=True)
class LanePiece:
    """One lane shape a route's lane-centre path passes over, in driving order."""

    lane_id: str
    edge_id: str
    lane_index: int
    width_m: float
    shape: np.ndarray  # (M, 2), m


#: where along an edge (fractions of its length) the path leaves a lane that ends for one that continues
LANE_END_BLEND = (0.2, 0.8)


def _resample_fraction(shape: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Points at fractions `frac` (0..1) of a polyline's length."""
    seg = np.hypot(np.diff(shape[:, 0]), np.diff(shape[:, 1]))
    u = np.concatenate([[0.0], np.cumsum(seg)])
    target = frac * u[-1]
    return np.column_stack([np.interp(target, u, shape[:, 0]), np.interp(target, u, shape[:, 1])])


def _blend_lanes(lane_a, lane_b, blend: tuple[float, float]) -> list[LanePiece]:
    """Two pieces along one edge that move from lane_a's centre to lane_b's with a quintic (minimum-jerk) blend.

    Both lane shapes are sampled at the same fractions of their length (netconvert
    offsets the lanes of an edge vertex by vertex, so equal fractions are abreast).
    """
    a = np.asarray(lane_a.getShape(), dtype=float)[:, :2]
    b = np.asarray(lane_b.getShape(), dtype=float)[:, :2]
    length = max(_polyline_length(a), _polyline_length(b))
    f0, f1 = blend
    n = max(2, int(math.ceil(length / 0.5)) + 1)
    frac = np.unique(np.concatenate([np.linspace(0.0, 1.0, n), [f0, 0.5 * (f0 + f1), f1]]))
    pa, pb = _resample_fraction(a, frac), _resample_fraction(b, frac)
    tau = np.clip((frac - f0) / (f1 - f0), 0.0, 1.0)
    w = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)  # minimum-jerk lane change (Flash & Hogan 1985)
    pts = pa + w[:, None] * (pb - pa)
    mid = int(np.searchsorted(frac, 0.5 * (f0 + f1)))
    eid = lane_a.getEdge().getID()
    return [
        LanePiece(lane_a.getID(), eid, int(lane_a.getIndex()), float(lane_a.getWidth()), pts[: mid + 1]),
        LanePiece(lane_b.getID(), eid, int(lane_b.getIndex()), float(lane_b.getWidth()), pts[mid:]),
    ]


def _junction_gap(lane_in, lane_out) -> LanePiece:
    """The stretch across a junction that has no internal lane: the incoming lane's end
    joined to the outgoing lane's start (the smoothing spline rounds the corners).

    Named ``":" + junction id + JUNCTION_GAP_SUFFIX`` (a junction, as SUMO's internal
    edges, marked as one without lanes): SUMO has no lane there, so it reports a vehicle
    on it as off the road (`is_junction_gap`).
    """
    a = np.asarray(lane_in.getShape(), dtype=float)[-1, :2]
    b = np.asarray(lane_out.getShape(), dtype=float)[0, :2]
    node = lane_in.getEdge().getToNode().getID()
    width = 0.5 * (float(lane_in.getWidth()) + float(lane_out.getWidth()))
    n = max(2, int(math.ceil(float(np.hypot(*(b - a))) / 0.5)) + 1)  # points every <= 0.5 m
    shape = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    gap = f":{node}{JUNCTION_GAP_SUFFIX}"
    return LanePiece(gap, gap, int(lane_in.getIndex()), width, shape)


#: the window over which the path may not bend more than the geometry: 1 s at the
#: route's speed limit (about the MPC's preview), at least 20 m
CURVATURE_WINDOW_S = 1.0
MIN_CURVATURE_WINDOW_M = 20.0

#: suffix of the path's edge ids across a junction without internal lanes (`_junction_gap`)
JUNCTION_GAP_SUFFIX = "#gap"


def is_junction_gap(edge_id: str) -> bool:
    """Whether a path edge id is a junction without internal lanes (SUMO has no lane there)."""
    return edge_id.startswith(":") and edge_id.endswith(JUNCTION_GAP_SUFFIX)


def route_lane_pieces(
    net, route_edges: Sequence[str], start_lane: int, lane_end_blend: tuple[float, float] = LANE_END_BLEND
) -> list[LanePiece]:
    """The lanes followed along a route: normal lanes and the internal junction lanes between them.

    From lane `start_lane` of the first edge, at each junction the connection
    to the next route edge is taken that keeps the lane index, or else the one
    with the nearest target index; its internal (``via``) lanes are followed
    through the junction. If the lane has no connection to the next route edge
    (an acceleration lane that ends, an exit-only lane), the path changes on that
    edge into the nearest lane that does continue, with a quintic blend between
    the fractions `lane_end_blend` of the edge's length.

    Raises
    ------
    UsageError
        If an edge is missing, the lane index does not exist, or no lane of an
        edge connects to the next route edge.
    """
    if not route_edges:
        raise UsageError("route is empty")
    f0, f1 = lane_end_blend
    if not 0.0 <= f0 < f1 <= 1.0:
        raise UsageError(f"lane_end_blend must satisfy 0 <= start < end <= 1, got {lane_end_blend}")
    edges = []
    for eid in route_edges:
        if not net.hasEdge(eid):
            raise UsageError(f"edge {eid!r} does not exist in the net")
        edges.append(net.getEdge(eid))
    n0 = len(edges[0].getLanes())
    if not 0 <= start_lane < n0:
        raise UsageError(f"lane index {start_lane} does not exist on edge {route_edges[0]!r} (lanes 0..{n0 - 1})")
    lane = edges[0].getLane(start_lane)
    pieces: list[LanePiece] = []

    def add(ln) -> None:
        shape = np.asarray(ln.getShape(), dtype=float)[:, :2]
        pieces.append(LanePiece(ln.getID(), ln.getEdge().getID(), int(ln.getIndex()), float(ln.getWidth()), shape))

    for k, edge in enumerate(edges):
        if k == len(edges) - 1:
            add(lane)
            break
        nxt = edges[k + 1]
        conns = [c for c in lane.getOutgoing() if c.getTo() is nxt]
        if conns:
            add(lane)
        else:
            ok = [ln.getIndex() for ln in edge.getLanes() if any(c.getTo() is nxt for c in ln.getOutgoing())]
            if not ok:
                raise UsageError(f"no lane of edge {edge.getID()!r} connects to edge {nxt.getID()!r}")
            other = edge.getLane(_pick_lane(ok, lane.getIndex()))
            logger.debug("lane %s does not reach %s: changing to %s on %s", lane.getID(), nxt.getID(), other.getID(), edge.getID())
            pieces.extend(_blend_lanes(lane, other, lane_end_blend))
            lane = other
            conns = [c for c in lane.getOutgoing() if c.getTo() is nxt]
        target = _pick_lane([c.getToLane().getIndex() for c in conns], lane.getIndex())
        conn = next(c for c in conns if c.getToLane().getIndex() == target)
        via_id = conn.getViaLaneID()
        if not via_id:  # a net without internal lanes (netconvert --no-internal-links)
            pieces.append(_junction_gap(lane, conn.getToLane()))
        seen = set()
        while via_id and via_id not in seen:
            seen.add(via_id)
            via = net.getLane(via_id)
            add(via)
            onward = [c for c in via.getOutgoing() if c.getToLane() is conn.getToLane() or c.getViaLaneID()]
            via_id = onward[0].getViaLaneID() if onward else ""
        lane = conn.getToLane()
    return pieces


def _concat_pieces(pieces: Sequence[LanePiece]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated shape points (duplicates < 1 mm apart dropped) and the piece index of each point."""
    pts: list[np.ndarray] = []
    owner: list[int] = []
    for i, p in enumerate(pieces):
        for q in p.shape:
            if pts and math.hypot(q[0] - pts[-1][0], q[1] - pts[-1][1]) < 1e-3:
                continue
            pts.append(q)
            owner.append(i)
    return np.asarray(pts), np.asarray(owner)


def _fit_knots(u_end: float, spacing_m: float, k: int) -> np.ndarray:
    n_int = max(1, int(round(u_end / spacing_m)))
    inner = np.linspace(0.0, u_end, n_int + 1)
    return np.concatenate([[0.0] * k, inner, [u_end] * k])


def _windowed_mean_curvature(points: np.ndarray, window_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A 0.5 m grid of chord length (m) and the polyline's signed mean curvature (heading
    change / ``window_m``) over the ``window_m`` stretch centred at each grid point, 1/m."""
    seg = np.hypot(np.diff(points[:, 0]), np.diff(points[:, 1]))
    keep = seg > 1e-9
    u_pts = np.concatenate([[0.0], np.cumsum(seg)])
    chord_heading = np.unwrap(np.arctan2(np.diff(points[:, 1]), np.diff(points[:, 0]))[keep])
    # the polyline's heading as a function of chord length (linear between chord midpoints)
    u_mid = 0.5 * (u_pts[1:] + u_pts[:-1])[keep]
    grid = np.linspace(0.0, u_pts[-1], max(2, int(math.ceil(u_pts[-1] / 0.5)) + 1))
    return grid, _window_difference(grid, np.interp(grid, u_mid, chord_heading), window_m)


def _window_difference(grid: np.ndarray, values: np.ndarray, window_m: float) -> np.ndarray:
    """(values half a window ahead - values half a window behind) / window, on ``grid``."""
    half = 0.5 * window_m
    lo = np.interp(np.clip(grid - half, 0.0, grid[-1]), grid, values)
    hi = np.interp(np.clip(grid + half, 0.0, grid[-1]), grid, values)
    return (hi - lo) / window_m


def _running_max_at(grid: np.ndarray, values: np.ndarray, u: np.ndarray, window_m: float) -> np.ndarray:
    """The largest of ``values`` (on ``grid``) within half a window of each ``u``."""
    step = grid[1] - grid[0] if len(grid) > 1 else 1.0
    r = max(1, int(round(0.5 * window_m / step)))
    padded = np.pad(values, r, mode="edge")
    running = np.lib.stride_tricks.sliding_window_view(padded, 2 * r + 1).max(axis=1)
    return np.interp(u, grid, running)


def geometry_curvature_bound_1pm(points: np.ndarray, u: np.ndarray, window_m: float) -> np.ndarray:
    """The curvature a polyline's geometry supports at chord lengths ``u``, 1/m: the
    largest mean curvature (heading change / ``window_m``) of any ``window_m`` stretch of
    the polyline within half a window of ``u``.

    An arc of radius R gives 1/R; a kink, a lateral jog or a zig-zag spreads its net
    heading change over the window instead of concentrating it in a vertex.
    """
    grid, mean_k = _windowed_mean_curvature(points, window_m)
    return _running_max_at(grid, np.abs(mean_k), u, window_m)


def geometry_curvature_rate_bound_1pm2(points: np.ndarray, u: np.ndarray, window_m: float) -> np.ndarray:
    """The rate of change of curvature along the path (dκ/ds) a polyline's geometry supports
    at chord lengths ``u``, 1/m²: the largest change of the mean curvature over ``window_m``
    (`geometry_curvature_bound_1pm`'s windows, one window apart) per ``window_m``, within
    half a window of ``u``.

    A clothoid from straight to radius R over L (> window) gives 1/(R L); an arc drawn as
    corners (a vertex every window or less) gives about 0: its mean curvature is constant.
    """
    grid, mean_k = _windowed_mean_curvature(points, window_m)
    return _running_max_at(grid, np.abs(_window_difference(grid, mean_k, window_m)), u, window_m)


#: a fitted curvature may exceed the geometry's bound by this factor plus
#: CURVATURE_BOUND_SLACK_1PM before the fit is made stiffer there (the spline's own
#: rounding of a clothoid entry stays inside it on every shipped net)
CURVATURE_BOUND_FACTOR = 1.5
CURVATURE_BOUND_SLACK_1PM = 2e-3
#: the fit's dκ/ds may exceed CURVATURE_BOUND_FACTOR x the geometry's
#: (`geometry_curvature_rate_bound_1pm2`) by the rate at which lateral acceleration
#: changes by this much per second at the route's speed limit v (dκ/ds = j / v³), m/s³:
#: on the shipped nets the fit stays within 0.71 m/s³ of it, a polyline of OSM corners
#: asks tens to hundreds; plus CURVATURE_RATE_SLACK_1PM2 (a least-squares fit's ripple
#: along a straight before a sharp junction reaches 1.5e-4 1/m²)
CURVATURE_RATE_SLACK_MPS3 = 2.0
CURVATURE_RATE_SLACK_1PM2 = 2e-4
#: the speed there: the route's limit, or below it what the course's speed profile allows
#: at mu = 1 on the geometry's curvature (`predcomp.road.course`), m/s²
CURVE_LAT_ACCEL_MPS2 = 0.5 * 9.81
#: where dκ/ds is too high, a fit with knots this many windows apart is blended in (once:
#: a second refit sharpened the zig-zag junction of the foreign-net corpus to R 19 m)
RATE_KNOTS_PER_WINDOW = 1.0
#: knot spacing of the stiffer fit, in windows
COARSE_KNOTS_PER_WINDOW = 0.5


def _curvature(bx, by, u: np.ndarray) -> np.ndarray:
    """Planar curvature of the parametric curve (bx(u), by(u)), 1/m."""
    x1, y1, x2, y2 = bx(u, 1), by(u, 1), bx(u, 2), by(u, 2)
    return (x1 * y2 - y1 * x2) / np.hypot(x1, y1) ** 3


def _curvature_rate(bx, by, u: np.ndarray) -> np.ndarray:
    """dκ/ds of the parametric curve (bx(u), by(u)), 1/m²."""
    x1, y1, x2, y2, x3, y3 = bx(u, 1), by(u, 1), bx(u, 2), by(u, 2), bx(u, 3), by(u, 3)
    speed2 = x1 * x1 + y1 * y1
    return ((x1 * y3 - y1 * x3) * speed2 - 3.0 * (x1 * y2 - y1 * x2) * (x1 * x2 + y1 * y2)) / speed2**3


def _stiffer_fit(bx, by, u_fit: np.ndarray, x_fit: np.ndarray, y_fit: np.ndarray, knots: np.ndarray,
                 over: np.ndarray, knots_per_window: float, window_m: float, k: int):
    """The fit (bx, by) with, around the chord lengths ``over`` (m), a fit of the points
    (x_fit, y_fit) with knots ``knots_per_window`` windows apart blended in and out over
    half a window (minimum jerk), fitted again with ``knots``."""
    coarse = _fit_knots(float(u_fit[-1]), knots_per_window * window_m, k)
    cx = make_lsq_spline(u_fit, x_fit, coarse, k=k)
    cy = make_lsq_spline(u_fit, y_fit, coarse, k=k)
    d = np.abs(u_fit[:, None] - over[None, ::max(1, over.size // 200)]).min(axis=1)
    tau = np.clip(1.0 - (d - 0.5 * window_m) / (0.5 * window_m), 0.0, 1.0)
    w = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    x_new = (1.0 - w) * bx(u_fit) + w * cx(u_fit)
    y_new = (1.0 - w) * by(u_fit) + w * cy(u_fit)
    return make_lsq_spline(u_fit, x_new, knots, k=k), make_lsq_spline(u_fit, y_new, knots, k=k)


def smooth_polyline(
    points: np.ndarray, ds_m: float = 0.5, knot_spacing_m: float = 10.0, degree: int = 5,
    window_m: float | None = None, speed_mps: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares B-spline fit of a polyline, sampled in arc length.

    The polyline is resampled every ≤ 0.25 m along its chords, x(u) and y(u)
    (u = chord length) are fitted by least-squares splines of `degree` with
    uniform knots every ~`knot_spacing_m` (the lane shapes are polylines with
    1 mm rounded vertices; their vertex-to-vertex curvature is noise), which removes the vertex/rounding
    noise of netconvert shapes while following curvature changes on a few metres.

    With ``window_m`` (m), where the fit bends more than `geometry_curvature_bound_1pm`
    supports (times `CURVATURE_BOUND_FACTOR`, plus `CURVATURE_BOUND_SLACK_1PM`) a stiffer
    fit is blended in; with ``speed_mps`` too (the route's speed limit, m/s), then also
    where its dκ/ds exceeds `geometry_curvature_rate_bound_1pm2` times that factor plus
    `CURVATURE_RATE_SLACK_MPS3` / v³ + `CURVATURE_RATE_SLACK_1PM2` (v: ``speed_mps``, or less where the geometry's
    curvature asks the course to slow down, `CURVE_LAT_ACCEL_MPS2`): a polyline of corners
    becomes a curve a road could have (a clothoid-like change of curvature), not a wave.

    Returns
    -------
    u, s_m, x_m, y_m, heading_rad, curvature_1pm
        Samples every ~`ds_m` of chord length u (m); s is the arc length of the
        fitted curve, m; heading unwrapped, rad; curvature 1/m.
    """
    seg = np.hypot(np.diff(points[:, 0]), np.diff(points[:, 1]))
    u_pts = np.concatenate([[0.0], np.cumsum(seg)])
    u_end = float(u_pts[-1])
    if u_end <= 1e-6:
        raise UsageError("lane-centre path has zero length")
    k = degree
    spacing = min(knot_spacing_m, u_end / (k + 1))
    knots = _fit_knots(u_end, spacing, k)
    n_fit = max(int(math.ceil(u_end / 0.25)) + 1, 4 * (len(knots) - k))
    u_fit = np.linspace(0.0, u_end, n_fit)
    x_fit = np.interp(u_fit, u_pts, points[:, 0])
    y_fit = np.interp(u_fit, u_pts, points[:, 1])
    n_out = max(2, int(math.ceil(u_end / ds_m)) + 1)
    u = np.linspace(0.0, u_end, n_out)
    bx = make_lsq_spline(u_fit, x_fit, knots, k=k)
    by = make_lsq_spline(u_fit, y_fit, knots, k=k)
    if window_m is not None and u_end > 2.0 * window_m:
        bound = geometry_curvature_bound_1pm(points, u, window_m)
        over = u[np.abs(_curvature(bx, by, u)) > CURVATURE_BOUND_FACTOR * bound + CURVATURE_BOUND_SLACK_1PM]
        if over.size:
            # where the fit bends more than the geometry supports (a kink, a jog, a zig-zag)
            bx, by = _stiffer_fit(bx, by, u_fit, x_fit, y_fit, knots, over, COARSE_KNOTS_PER_WINDOW, window_m, k)
            logger.debug("path bends more than its geometry over %d m windows at u = %.0f..%.0f m: "
                         "a stiffer fit there", round(window_m), over.min(), over.max())
        if speed_mps is not None:
            # where it changes its curvature faster than the geometry (a polyline of corners:
            # a wave), at the speed the course can drive there
            v = np.minimum(speed_mps, np.sqrt(CURVE_LAT_ACCEL_MPS2 / np.maximum(bound, 1e-9)))
            rate_bound = (CURVATURE_BOUND_FACTOR * geometry_curvature_rate_bound_1pm2(points, u, window_m)
                          + CURVATURE_RATE_SLACK_MPS3 / v**3 + CURVATURE_RATE_SLACK_1PM2)
            over = u[np.abs(_curvature_rate(bx, by, u)) > rate_bound]
            if over.size:
                bx, by = _stiffer_fit(bx, by, u_fit, x_fit, y_fit, knots, over, RATE_KNOTS_PER_WINDOW, window_m, k)
                logger.debug("path changes its curvature faster than its geometry at u = %.0f..%.0f m: "
                             "a stiffer fit there", over.min(), over.max())
    x1, y1 = bx(u, 1), by(u, 1)
    speed = np.hypot(x1, y1)
    curvature = _curvature(bx, by, u)
    x, y = bx(u), by(u)
    heading = np.unwrap(np.arctan2(y1, x1))
    # arc length of the fitted curve: Simpson on each sample interval
    um = 0.5 * (u[1:] + u[:-1])
    sp_mid = np.hypot(bx(um, 1), by(um, 1))
    ds = (u[1:] - u[:-1]) * (speed[:-1] + 4 * sp_mid + speed[1:]) / 6.0
    s = np.concatenate([[0.0], np.cumsum(ds)])
    return u, s, x, y, heading, curvature


def lane_centre_path(
    net,
    route_edges: Sequence[str],
    start_lane: int,
    ds_m: float = 0.5,
    knot_spacing_m: float = 10.0,
    lane_end_blend: tuple[float, float] = LANE_END_BLEND,
    curvature_window_s: float | None = CURVATURE_WINDOW_S,
) -> ReferencePath:
    """Lane-centre reference path along a route, from the built net's lane shapes.

    Parameters
    ----------
    net
        A ``sumolib.net.Net`` read with internal lanes (`read_net`).
    route_edges
        Edge ids in driving order; consecutive edges must be connected.
    start_lane
        Lane index on the first edge (0 = rightmost); followed through the
        junctions as in `route_lane_pieces`.
    ds_m
        Sample spacing, m.
    knot_spacing_m
        Knot spacing of the quintic smoothing spline, m: larger is smoother but
        follows junction geometry less closely. With the default the path stays
        within 0.4 cm of the lane shapes of every shipped net (tests/test_road.py
        checks < 2 cm) and the curvature noise from netconvert's 1 mm coordinate
        rounding stays below ~2e-5 1/m.
    curvature_window_s
        The path bends no more than the lane shapes do over a window this many seconds
        long at the route's highest speed limit (at least `MIN_CURVATURE_WINDOW_M`): where
        the fit's curvature exceeds `geometry_curvature_bound_1pm` (a junction kink, a
        zig-zag of a junction lane, a lateral jog where the lane count changes), and where
        its dκ/ds exceeds what the geometry supports at the route's speed (a polyline of
        corners), the fit is made stiffer there (`smooth_polyline`); None fits as before,
        everywhere alike.
    lane_end_blend
        Where a followed lane ends before the next route edge (acceleration or
        exit-only lane), the path moves into the nearest continuing lane between
        these fractions of that edge's length (quintic blend); see `route_lane_pieces`.

    Returns
    -------
    ReferencePath

    Raises
    ------
    UsageError
        If the route or lane does not exist or the route is not connected.
    """
    if not (math.isfinite(ds_m) and ds_m > 0):
        raise UsageError(f"ds_m must be > 0, got {ds_m}")
    pieces = route_lane_pieces(net, route_edges, start_lane, lane_end_blend)
    pts, owner = _concat_pieces(pieces)
    if len(pts) < 2:
        raise UsageError(f"route {list(route_edges)} has a degenerate lane shape")
    window_m = v_max = None
    if curvature_window_s is not None:
        v_max = max(float(net.getLane(p.lane_id).getSpeed()) for p in pieces if not is_junction_gap(p.lane_id))
        window_m = max(MIN_CURVATURE_WINDOW_M, curvature_window_s * v_max)
    u, s, x, y, heading, curvature = smooth_polyline(pts, ds_m=ds_m, knot_spacing_m=knot_spacing_m,
                                                     window_m=window_m, speed_mps=v_max if window_m else None)
    seg = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    u_pts = np.concatenate([[0.0], np.cumsum(seg)])
    # piece of each output sample: the piece owning the polyline segment it lies on
    j = np.clip(np.searchsorted(u_pts, u, side="right") - 1, 0, len(pts) - 2)
    seg_owner = owner[j + 1]
    seg_owner = np.where(u <= 0.0, owner[0], seg_owner)
    widths = np.array([p.width_m for p in pieces])[seg_owner]
    lane_idx = np.array([p.lane_index for p in pieces])[seg_owner]
    edge_ids = np.array([p.edge_id for p in pieces], dtype=object)[seg_owner]
    path = ReferencePath(
        s_m=s,
        x_m=x,
        y_m=y,
        heading_rad=heading,
        curvature_1pm=curvature,
        lane_width_m=widths.astype(float),
        lane_index=lane_idx.astype(int),
        edge_id=edge_ids,
        base_s_m=s.copy(),
        offset_m=np.zeros_like(s),
    )
    dev = shape_deviation_m(path, pts)
    logger.debug("lane-centre path %s lane %d: %.1f m, max deviation from lane shapes %.4f m", list(route_edges), start_lane, path.length_m, dev)
    if dev > SHAPE_DEVIATION_WARN_M:
        logger.warning(
            "lane-centre path %s lane %d deviates %.3f m from the lane shapes (kinked junction geometry?)", list(route_edges), start_lane, dev
        )
    return path


def shape_deviation_m(path: ReferencePath, points: np.ndarray) -> float:
    """Largest distance (m) from the polyline `points` (vertices and chord midpoints) to `path`."""
    mids = 0.5 * (points[1:] + points[:-1])
    allp = np.vstack([points, mids])
    # order along the path: project each with a hint from its chord length
    seg = np.hypot(np.diff(points[:, 0]), np.diff(points[:, 1]))
    u = np.concatenate([[0.0], np.cumsum(seg)])
    hints = np.concatenate([u, 0.5 * (u[1:] + u[:-1])]) * (path.length_m / max(u[-1], 1e-9))
    worst = 0.0
    for (px, py), h in zip(allp, hints):
        _, lat = path.project(float(px), float(py), s_hint_m=float(h), window_m=10.0)
        worst = max(worst, abs(lat))
    return worst
