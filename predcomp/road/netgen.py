"""Python descriptions of the shipped SUMO road networks and their plain-XML writer.

This module owns *what* each network in ``sumo_nets/`` is: its design lines
(chains of lines, clothoids and arcs from `predcomp.road.geometry`), edges, lane
counts, widths, speed limits, node positions and lane connections, and it writes
them as netconvert plain-XML sources (``.nod.xml``, ``.edg.xml``, ``.con.xml``,
``.typ.xml``) plus a ``.netccfg`` with the build options. Building the
``.net.xml`` is `predcomp.road.nets`' job.

Each edge is designed from the centre line of one of its lanes (the *design
lane*, usually the one a test vehicle drives): the edge geometry handed to
netconvert is that line shifted sideways so that, with ``spreadType="right"``
(lanes laid out to the right of the geometry), the design lane's centre falls
exactly on the designed clothoid/arc line. Through lanes keep their lateral
position across edges whose lane counts differ, because the geometry (the left
border of the leftmost lane) is shared.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from predcomp.road.geometry import (
    Line,
    Polyline,
    Pose,
    bend,
    build_chain,
    chain_ending_at,
    offset_polyline,
    split_at,
)

logger = logging.getLogger(__name__)

KMH = 1.0 / 3.6  # m/s per km/h

#: netconvert options written into every .netccfg (deterministic, coordinates as given)
NETCONVERT_OPTIONS: dict[str, dict[str, str]] = {
    "output": {
        "output.street-names": "false",
        "output.original-names": "false",
        "precision": "3",
    },
    "processing": {
        "offset.disable-normalization": "true",
        "no-turnarounds": "true",
        "geometry.remove": "false",
        "junctions.internal-link-detail": "10",
    },
    "report": {
        "verbose": "false",
        "no-warnings": "false",
    },
}


@dataclass(frozen=True)
class RoadType:
    """A netconvert edge type (defaults; edges override lanes, speed, width)."""

    id: str
    num_lanes: int
    speed_mps: float
    width_m: float
    priority: int


@dataclass(frozen=True)
class Node:
    """A junction or dead end at (x_m, y_m), m."""

    id: str
    x_m: float
    y_m: float
    type: str = "priority"


@dataclass(frozen=True)
class Edge:
    """One directed edge.

    Parameters
    ----------
    id, from_node, to_node, type_id
        netconvert ids.
    num_lanes
        Number of lanes (lane 0 is the rightmost).
    speed_mps
        Speed limit, m/s.
    width_m
        Lane width, m (all lanes).
    shape
        Edge geometry, (N, 2) array in m: the left border of the leftmost lane
        (``spreadType="right"``).
    design_lane
        Index of the lane whose centre is the designed line.
    design_radius_m
        Smallest design radius of that lane centre on this edge, m (inf if straight).
    """

    id: str
    from_node: str
    to_node: str
    type_id: str
    num_lanes: int
    speed_mps: float
    width_m: float
    shape: np.ndarray = field(repr=False, compare=False)
    design_lane: int = 0
    design_radius_m: float = math.inf


@dataclass(frozen=True)
class Connection:
    """A lane-to-lane connection across a node."""

    from_edge: str
    to_edge: str
    from_lane: int
    to_lane: int


@dataclass(frozen=True)
class Route:
    """A route worth driving, with a sensible ego start lane (index on the first edge)."""

    name: str
    edges: tuple[str, ...]
    start_lane: int


@dataclass(frozen=True)
class NetSpec:
    """Everything netgen writes for one network folder."""

    name: str
    description: str
    types: tuple[RoadType, ...]
    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]
    connections: tuple[Connection, ...]
    routes: tuple[Route, ...]


def geometry_offset_m(num_lanes: int, design_lane: int, width_m: float) -> float:
    """Lateral offset (left > 0, m) from a lane's centre to the edge geometry under ``spreadType="right"``."""
    if not 0 <= design_lane < num_lanes:
        raise ValueError(f"design_lane {design_lane} outside 0..{num_lanes - 1}")
    return (num_lanes - design_lane - 0.5) * width_m


def _edge(
    id: str,
    from_node: str,
    to_node: str,
    type_id: str,
    design: Polyline,
    num_lanes: int,
    speed_mps: float,
    width_m: float,
    design_lane: int = 0,
) -> Edge:
    geom = offset_polyline(design, geometry_offset_m(num_lanes, design_lane, width_m))
    k = np.max(np.abs(design.curvature_1pm))
    return Edge(
        id=id,
        from_node=from_node,
        to_node=to_node,
        type_id=type_id,
        num_lanes=num_lanes,
        speed_mps=speed_mps,
        width_m=width_m,
        shape=geom.xy(),
        design_lane=design_lane,
        design_radius_m=float(1.0 / k) if k > 1e-12 else math.inf,
    )


def _reverse(line: Polyline) -> Polyline:
    """The same curve driven the other way (heading + π, curvature negated)."""
    s = line.s_m[-1] - line.s_m[::-1]
    return Polyline(
        s_m=s,
        x_m=line.x_m[::-1].copy(),
        y_m=line.y_m[::-1].copy(),
        heading_rad=line.heading_rad[::-1] + math.pi,
        curvature_1pm=-line.curvature_1pm[::-1],
    )


def _nodes_from_edges(edges: list[Edge], node_type: dict[str, str] | None = None) -> tuple[Node, ...]:
    """One node per id, placed at the geometry end points (first edge that names it wins)."""
    pos: dict[str, tuple[float, float]] = {}
    for e in edges:
        pos.setdefault(e.from_node, (float(e.shape[0, 0]), float(e.shape[0, 1])))
        pos.setdefault(e.to_node, (float(e.shape[-1, 0]), float(e.shape[-1, 1])))
    node_type = node_type or {}
    return tuple(Node(nid, x, y, node_type.get(nid, "priority")) for nid, (x, y) in pos.items())


def _straight_through(edges: list[str], lanes: int) -> list[Connection]:
    return [Connection(a, b, i, i) for a, b in zip(edges[:-1], edges[1:]) for i in range(lanes)]


def _cumulative(segments: list) -> list[float]:
    out, acc = [], 0.0
    for seg in segments:
        acc += seg.length_m
        out.append(acc)
    return out


# --------------------------------------------------------------------------- networks


def motorway_straight() -> NetSpec:
    """Straight 3-lane motorway along +x, 1.6 km, 130 km/h; middle lane centre on y = 0 from x = 0."""
    w, v, n = 3.75, 130 * KMH, 3
    design = build_chain(Pose(0.0, 0.0, 0.0), [Line(400.0), Line(800.0), Line(400.0)], densify_lines=False)
    approach, main, exit_ = split_at(design, [400.0, 1200.0])
    edges = [
        _edge("approach", "west_end", "j_400", "motorway", approach, n, v, w, design_lane=1),
        _edge("main", "j_400", "j_1200", "motorway", main, n, v, w, design_lane=1),
        _edge("exit", "j_1200", "east_end", "motorway", exit_, n, v, w, design_lane=1),
    ]
    return NetSpec(
        name="motorway_straight",
        description="straight 3-lane motorway, 1.6 km along +x, 3.75 m lanes, 130 km/h; lane 1 centre on y = 0",
        types=(RoadType("motorway", n, v, w, 13),),
        nodes=_nodes_from_edges(edges),
        edges=tuple(edges),
        connections=tuple(_straight_through(["approach", "main", "exit"], n)),
        routes=(Route("through", ("approach", "main", "exit"), 1),),
    )


def motorway_curve() -> NetSpec:
    """3-lane motorway: 600 m straight, clothoid 150 m, arc R = 600 m (left), clothoid, 600 m straight."""
    w, n = 3.75, 3
    v, v_curve = 120 * KMH, 110 * KMH
    segs = [Line(600.0), *bend(600.0, math.radians(40.0), 150.0), Line(600.0)]
    design = build_chain(Pose(0.0, 0.0, 0.0), segs, densify_lines=False)
    cuts = _cumulative(segs)
    approach, curve, exit_ = split_at(design, [cuts[0], cuts[3]])
    edges = [
        _edge("approach", "west_end", "curve_start", "motorway", approach, n, v, w, design_lane=1),
        _edge("curve", "curve_start", "curve_end", "motorway", curve, n, v_curve, w, design_lane=1),
        _edge("exit", "curve_end", "east_end", "motorway", exit_, n, v, w, design_lane=1),
    ]
    return NetSpec(
        name="motorway_curve",
        description="3-lane motorway, straight - clothoid 150 m - arc R 600 m left - clothoid - straight; "
        "120 km/h, curve edge 110 km/h; lane 1 centre is the design line",
        types=(RoadType("motorway", n, v, w, 13),),
        nodes=_nodes_from_edges(edges),
        edges=tuple(edges),
        connections=tuple(_straight_through(["approach", "curve", "exit"], n)),
        routes=(Route("through", ("approach", "curve", "exit"), 1),),
    )


def rural_sbend() -> NetSpec:
    """Two-lane rural road (one lane each way, 3.5 m) with two S-bends R = 150 m and 120 m."""
    w = 3.5
    v, v_curve = 100 * KMH, 70 * KMH
    segs = [
        Line(300.0),
        *bend(150.0, math.radians(50.0), 50.0),
        Line(100.0),
        *bend(120.0, math.radians(-50.0), 50.0),
        Line(300.0),
    ]
    centre = build_chain(Pose(0.0, 0.0, 0.0), segs, densify_lines=False)
    cuts = _cumulative(segs)
    pieces = split_at(centre, [cuts[0], cuts[3], cuts[4], cuts[7]])
    names = ["approach", "bend1", "link", "bend2", "exit"]
    speeds = [v, v_curve, v, v_curve, v]
    nodes = ["west_end", "bend1_start", "bend1_end", "bend2_start", "bend2_end", "east_end"]
    edges: list[Edge] = []
    # eastbound: lane centre 1.75 m right of the road centre line (geometry = centre line)
    for i, (name, piece, sp) in enumerate(zip(names, pieces, speeds)):
        lane = offset_polyline(piece, -w / 2)
        edges.append(_edge(f"east_{name}", nodes[i], nodes[i + 1], "rural", lane, 1, sp, w))
    # westbound: same centre line driven the other way
    west_names = ["exit", "bend1", "link", "bend2", "approach"]  # geographic order, west to east
    for i in reversed(range(len(pieces))):
        lane = offset_polyline(_reverse(pieces[i]), -w / 2)
        edges.append(_edge(f"west_{west_names[i]}", nodes[i + 1], nodes[i], "rural", lane, 1, speeds[i], w))
    east = [f"east_{nm}" for nm in names]
    west = [f"west_{west_names[i]}" for i in reversed(range(len(pieces)))]
    return NetSpec(
        name="rural_sbend",
        description="two-lane rural road, 3.5 m lanes, 300 m straight, S-bend R 150 m left, 100 m link, "
        "S-bend R 120 m right (clothoids 50 m), 300 m straight; 100 km/h, bends 70 km/h",
        types=(RoadType("rural", 1, v, w, 7),),
        nodes=_nodes_from_edges(edges),
        edges=tuple(edges),
        connections=tuple(_straight_through(east, 1) + _straight_through(west, 1)),
        routes=(Route("eastbound", tuple(east), 0), Route("westbound", tuple(west), 0)),
    )


def motorway_onramp() -> NetSpec:
    """2-lane motorway with an on-ramp joining through a 250 m acceleration lane that ends."""
    w, v, v_ramp = 3.75, 120 * KMH, 80 * KMH
    # Through lane 0 (right lane) centre on y = 0; the acceleration lane is lane 0 of `merge`.
    design = build_chain(Pose(0.0, 0.0, 0.0), [Line(600.0), Line(250.0), Line(650.0)], densify_lines=False)
    up, merge, down = split_at(design, [600.0, 850.0])
    accel_lane = offset_polyline(merge, -w)
    ramp_segs = [Line(120.0), *bend(200.0, math.radians(-15.0), 40.0), Line(60.0)]
    ramp = chain_ending_at(accel_lane.start, ramp_segs, densify_lines=False)
    edges = [
        _edge("upstream", "west_end", "merge_start", "motorway", up, 2, v, w, design_lane=0),
        _edge("merge", "merge_start", "merge_end", "motorway", accel_lane, 3, v, w, design_lane=0),
        _edge("downstream", "merge_end", "east_end", "motorway", down, 2, v, w, design_lane=0),
        _edge("ramp", "ramp_start", "merge_start", "ramp", ramp, 1, v_ramp, w, design_lane=0),
    ]
    conns = [
        Connection("upstream", "merge", 0, 1),
        Connection("upstream", "merge", 1, 2),
        Connection("ramp", "merge", 0, 0),
        Connection("merge", "downstream", 1, 0),
        Connection("merge", "downstream", 2, 1),
    ]
    return NetSpec(
        name="motorway_onramp",
        description="2-lane motorway (120 km/h, 3.75 m) with an 80 km/h on-ramp joining a 250 m acceleration "
        "lane (lane 0 of edge merge) that ends at merge_end",
        types=(RoadType("motorway", 2, v, w, 13), RoadType("ramp", 1, v_ramp, w, 9)),
        nodes=_nodes_from_edges(edges),
        edges=tuple(edges),
        connections=tuple(conns),
        routes=(
            Route("mainline", ("upstream", "merge", "downstream"), 0),
            Route("ramp_merge", ("ramp", "merge", "downstream"), 0),
        ),
    )


def exit_loop_ramp() -> NetSpec:
    """3-lane motorway whose right lane is exit-only and leaves onto a 270° loop ramp, R = 60 m."""
    w, v = 3.75, 120 * KMH
    v_exit, v_loop = 60 * KMH, 40 * KMH
    design = build_chain(Pose(0.0, 0.0, 0.0), [Line(700.0), Line(700.0)], densify_lines=False)
    approach, mainline = split_at(design, [700.0])
    exit_lane_start = offset_polyline(approach, -w).end  # lane 0 of approach at the diverge
    # cloverleaf-style: the loop turns right 270° so that it ends heading north *west* of the
    # diverge (x ≈ 684 m), crossing nothing
    exit_segs = [Line(25.0)]
    loop_segs = [*bend(60.0, math.radians(-270.0), 40.0)]
    loop_end = build_chain(exit_lane_start, exit_segs + loop_segs, densify_lines=False).end
    end_segs = [Line(-25.0 - loop_end.y_m)]  # north to y = -25 m, 19 m short of the motorway's edge
    ramp = build_chain(exit_lane_start, exit_segs + loop_segs + end_segs, densify_lines=False)
    cuts = _cumulative(exit_segs + loop_segs + end_segs)
    exit_, loop, ramp_end = split_at(ramp, [cuts[len(exit_segs) - 1], cuts[len(exit_segs) + len(loop_segs) - 1]])
    edges = [
        _edge("approach", "west_end", "diverge", "motorway", approach, 3, v, w, design_lane=1),
        _edge("mainline", "diverge", "east_end", "motorway", mainline, 2, v, w, design_lane=0),
        _edge("exit", "diverge", "loop_start", "ramp", exit_, 1, v_exit, w),
        _edge("loop", "loop_start", "loop_end", "ramp", loop, 1, v_loop, w),
        _edge("ramp_end", "loop_end", "crossroad", "ramp", ramp_end, 1, v_loop, w),
    ]
    conns = [
        Connection("approach", "exit", 0, 0),
        Connection("approach", "mainline", 1, 0),
        Connection("approach", "mainline", 2, 1),
        Connection("exit", "loop", 0, 0),
        Connection("loop", "ramp_end", 0, 0),
    ]
    return NetSpec(
        name="exit_loop_ramp",
        description="3-lane motorway (120 km/h, 3.75 m; lane 0 exit-only) diverging at x = 700 m into a 2-lane "
        "mainline and a 25 m, 60 km/h exit that becomes a 270-degree right loop ramp, R 60 m, 40 km/h",
        types=(RoadType("motorway", 2, v, w, 13), RoadType("ramp", 1, v_exit, w, 9)),
        nodes=_nodes_from_edges(edges),
        edges=tuple(edges),
        connections=tuple(conns),
        routes=(
            Route("mainline", ("approach", "mainline"), 1),
            Route("exit_loop", ("approach", "exit", "loop", "ramp_end"), 0),
        ),
    )


def constant_radius() -> NetSpec:
    """2-lane test road: 200 m straight, clothoid 40 m, 270° arc R = 100 m (left, lane 0), clothoid, 150 m straight."""
    w, v, v_curve, n = 3.5, 100 * KMH, 80 * KMH, 2
    radius, clo = 100.0, 40.0
    segs = [Line(200.0), *bend(radius, math.radians(270.0) + clo / radius, clo), Line(150.0)]
    design = build_chain(Pose(0.0, 0.0, 0.0), segs, densify_lines=False)
    cuts = _cumulative(segs)
    approach, curve, exit_ = split_at(design, [cuts[0], cuts[3]])
    edges = [
        _edge("approach", "west_end", "curve_start", "track", approach, n, v, w, design_lane=0),
        _edge("curve", "curve_start", "curve_end", "track", curve, n, v_curve, w, design_lane=0),
        _edge("exit", "curve_end", "exit_end", "track", exit_, n, v, w, design_lane=0),
    ]
    return NetSpec(
        name="constant_radius",
        description="2-lane test road (3.5 m): 200 m straight, 40 m clothoid, 270-degree left arc with lane 0 "
        "centre at R = 100 m (lane 1 at 96.5 m), 40 m clothoid, 150 m straight; 100 km/h, curve 80 km/h",
        types=(RoadType("track", n, v, w, 5),),
        nodes=_nodes_from_edges(edges),
        edges=tuple(edges),
        connections=tuple(_straight_through(["approach", "curve", "exit"], n)),
        routes=(Route("through", ("approach", "curve", "exit"), 0),),
    )


NETWORKS: dict[str, Callable[[], NetSpec]] = {
    "motorway_straight": motorway_straight,
    "motorway_curve": motorway_curve,
    "rural_sbend": rural_sbend,
    "motorway_onramp": motorway_onramp,
    "exit_loop_ramp": exit_loop_ramp,
    "constant_radius": constant_radius,
}


# --------------------------------------------------------------------------- writing


def _f(v: float) -> str:
    """Fixed 4-decimal formatting (0.1 mm) so sources are byte-stable."""
    s = f"{v:.4f}"
    return "0.0000" if s == "-0.0000" else s


def _xml(root: str, body: list[str], schema: str) -> str:
    head = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        "<!-- generated by predcomp.road.netgen; edit predcomp/road/netgen.py and run `predcomp nets generate` -->\n"
        f'<{root} xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
        f'xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/{schema}">\n'
    )
    return head + "".join(f"    {line}\n" for line in body) + f"</{root}>\n"


def render_sources(spec: NetSpec) -> dict[str, str]:
    """The plain-XML sources of one network as ``{file name: text}``."""
    n = spec.name
    types = [
        f'<type id="{t.id}" numLanes="{t.num_lanes}" speed="{_f(t.speed_mps)}" width="{_f(t.width_m)}" '
        f'priority="{t.priority}"/>'
        for t in spec.types
    ]
    nodes = [f'<node id="{nd.id}" x="{_f(nd.x_m)}" y="{_f(nd.y_m)}" type="{nd.type}"/>' for nd in spec.nodes]
    edges = []
    for e in spec.edges:
        shape = " ".join(f"{_f(x)},{_f(y)}" for x, y in e.shape)
        edges.append(
            f'<edge id="{e.id}" from="{e.from_node}" to="{e.to_node}" type="{e.type_id}" numLanes="{e.num_lanes}" '
            f'speed="{_f(e.speed_mps)}" width="{_f(e.width_m)}" spreadType="right" shape="{shape}"/>'
        )
    conns = [
        f'<connection from="{c.from_edge}" to="{c.to_edge}" fromLane="{c.from_lane}" toLane="{c.to_lane}"/>'
        for c in spec.connections
    ]
    cfg = ['<?xml version="1.0" encoding="UTF-8"?>', f"<!-- generated by predcomp.road.netgen: {spec.description} -->"]
    cfg.append("<configuration>")
    cfg.append("    <input>")
    for key, suffix in (("node-files", "nod"), ("edge-files", "edg"), ("connection-files", "con"), ("type-files", "typ")):
        cfg.append(f'        <{key} value="{n}.{suffix}.xml"/>')
    cfg.append("    </input>")
    sections = {"output": [("output-file", f"{n}.net.xml")]}
    for sec, opts in NETCONVERT_OPTIONS.items():
        sections.setdefault(sec, []).extend(opts.items())
    for sec, opts in sections.items():
        cfg.append(f"    <{sec}>")
        cfg.extend(f'        <{k} value="{val}"/>' for k, val in opts)
        cfg.append(f"    </{sec}>")
    cfg.append("</configuration>")
    return {
        f"{n}.typ.xml": _xml("types", types, "types_file.xsd"),
        f"{n}.nod.xml": _xml("nodes", nodes, "nodes_file.xsd"),
        f"{n}.edg.xml": _xml("edges", edges, "edges_file.xsd"),
        f"{n}.con.xml": _xml("connections", conns, "connections_file.xsd"),
        f"{n}.netccfg": "\n".join(cfg) + "\n",
    }


def write_sources(spec: NetSpec, root: Path) -> list[Path]:
    """Write one network's sources into ``root/<name>/``; returns the files written."""
    folder = Path(root) / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for fname, text in render_sources(spec).items():
        path = folder / fname
        path.write_text(text, encoding="utf-8")
        written.append(path)
    logger.info("wrote %d source files for %s", len(written), spec.name)
    return written


def generate_all(root: Path, names: list[str] | None = None) -> list[Path]:
    """Write the sources of every shipped network (or only `names`) under `root`; returns files written."""
    chosen = list(NETWORKS) if names is None else names
    unknown = [nm for nm in chosen if nm not in NETWORKS]
    if unknown:
        from predcomp.errors import UsageError

        raise UsageError(f"unknown network(s) {', '.join(unknown)}; known: {', '.join(NETWORKS)}")
    out: list[Path] = []
    for nm in chosen:
        out.extend(write_sources(NETWORKS[nm](), root))
    return out
