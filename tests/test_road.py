"""Tests for predcomp.road.road on the committed nets (sumolib only, no netconvert/SUMO needed)."""

from __future__ import annotations

import functools
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from predcomp.errors import UsageError
from predcomp.road import netgen
from predcomp.road.geometry import Arc, Line, Pose, build_chain
from predcomp.road.road import (
    ReferencePath,
    _concat_pieces,
    edge_info,
    lane_centre_path,
    read_net,
    route_lane_pieces,
    shape_deviation_m,
)

NETS = Path(__file__).resolve().parents[1] / "sumo_nets"


def net_path(name: str) -> Path:
    return NETS / name / f"{name}.net.xml"


@functools.lru_cache(maxsize=None)
def path_for(name: str, route: tuple[str, ...], lane: int, ds_m: float = 0.5) -> ReferencePath:
    return lane_centre_path(read_net(net_path(name)), list(route), lane, ds_m=ds_m)


def followable_routes() -> list[tuple[str, tuple[str, ...], int]]:
    """Every shipped route with every start lane that can follow it to the end."""
    out = []
    for name, make in netgen.NETWORKS.items():
        info = edge_info(read_net(net_path(name)))
        for r in make().routes:
            for lane in range(info.edges[r.edges[0]].lane_count):
                try:
                    info.follow_lanes(r.edges, lane)
                except UsageError:
                    continue
                out.append((name, r.edges, lane))
    return out


ROUTES = followable_routes()


def test_every_net_has_a_followable_route() -> None:
    assert {name for name, _, _ in ROUTES} == set(netgen.NETWORKS)
    assert len(ROUTES) >= 12


def test_straight_motorway_is_straight_and_starts_at_x0() -> None:
    p = path_for("motorway_straight", ("approach", "main", "exit"), 1)
    assert p.length_m == pytest.approx(1600.0, abs=1e-6)
    assert np.max(np.abs(p.curvature_1pm)) < 1e-9
    assert np.max(np.abs(p.heading_rad)) < 1e-9
    assert np.max(np.abs(p.y_m)) < 1e-6
    assert p.x_m[0] == pytest.approx(0.0, abs=1e-6)
    x, y, h, _ = p.interpolate(100.0)  # where a DLC starting at s = 100 m sits
    assert float(x) == pytest.approx(100.0, abs=1e-6) and float(y) == pytest.approx(0.0, abs=1e-6)
    assert set(p.lane_width_m) == {3.75}
    assert list(dict.fromkeys(e for e in p.edge_id if not e.startswith(":"))) == ["approach", "main", "exit"]


@pytest.mark.parametrize(
    ("lane", "radius_m", "s_lo", "s_hi"),
    [
        # 12 m margins: the smoothing spline (10 m knots) rounds the clothoid-arc kink of κ(s)
        (0, 100.0, 252.0, 699.0),  # arc from s = 240 to 240 + 1.5π·100 = 711.2 m
        (1, 96.5, 251.3, 682.0),  # inner lane: arc from 239.3 (shorter clothoid), length 1.5π·96.5 = 454.7 m
    ],
)
def test_constant_radius_curvature_matches_one_over_r(lane: int, radius_m: float, s_lo: float, s_hi: float) -> None:
    p = path_for("constant_radius", ("approach", "curve", "exit"), lane)
    m = (p.s_m > s_lo) & (p.s_m < s_hi)
    assert np.count_nonzero(m) > 800
    rel = p.curvature_1pm[m] * radius_m - 1.0
    assert np.max(np.abs(rel)) < 0.01
    # and the points lie on a circle of that radius (centre fitted: the clothoid shifts it)
    xs, ys = p.x_m[m], p.y_m[m]
    a = np.column_stack([2 * xs, 2 * ys, np.ones_like(xs)])
    sol, *_ = np.linalg.lstsq(a, xs**2 + ys**2, rcond=None)
    cx, cy = sol[0], sol[1]
    r_fit = math.sqrt(sol[2] + cx**2 + cy**2)
    assert r_fit == pytest.approx(radius_m, abs=0.01)


def test_motorway_curve_curvature_on_the_arc() -> None:
    p = path_for("motorway_curve", ("approach", "curve", "exit"), 1)
    # design: 600 m straight, 150 m clothoid, arc (40° − 0.25 rad)·600 = 268.9 m
    m = (p.s_m > 760.0) & (p.s_m < 1010.0)
    assert np.max(np.abs(p.curvature_1pm[m] * 600.0 - 1.0)) < 0.02
    straight = p.s_m < 590.0
    assert np.max(np.abs(p.curvature_1pm[straight])) < 2e-5


@pytest.mark.parametrize(("name", "route", "lane"), ROUTES, ids=[f"{n}-{r[0]}-{r[-1]}-lane{ln}" for n, r, ln in ROUTES])
def test_path_is_smooth_and_on_the_lane_shapes(name: str, route: tuple[str, ...], lane: int) -> None:
    net = read_net(net_path(name))
    p = path_for(name, route, lane)
    pts, _ = _concat_pieces(route_lane_pieces(net, list(route), lane))
    assert shape_deviation_m(p, pts) < 0.02
    dh = np.diff(p.heading_rad)
    ds = np.diff(p.s_m)
    # no heading jump between samples (including across every junction) ...
    assert np.degrees(np.max(np.abs(dh))) < 0.5
    # ... and heading changes are what the curvature says (no hidden kinks)
    k_mid = 0.5 * (p.curvature_1pm[1:] + p.curvature_1pm[:-1])
    assert np.degrees(np.max(np.abs(dh - k_mid * ds))) < 0.01
    # curvature stays below the tightest design radius of the route (+3 %): no spikes at junctions
    # (edges where the path leaves a lane that ends are checked in test_path_leaves_a_lane_that_ends)
    spec = netgen.NETWORKS[name]()
    keep = np.array([len(set(p.lane_index[p.edge_id == e])) == 1 for e in p.edge_id])
    r_min = min(e.design_radius_m - e.width_m * abs(lane_offset(spec, e.id, p)) for e in spec.edges if e.id in route)
    assert np.max(np.abs(p.curvature_1pm[keep])) < 1.03 / r_min + 1e-6
    # arc length is the length of the sampled curve
    chord = np.hypot(np.diff(p.x_m), np.diff(p.y_m))
    assert np.max(np.abs(ds - chord)) < 1e-4


def lane_offset(spec: netgen.NetSpec, edge_id: str, p: ReferencePath) -> int:
    """How many lanes the path's lane on `edge_id` is from that edge's design lane."""
    e = next(e for e in spec.edges if e.id == edge_id)
    idx = p.lane_index[p.edge_id == edge_id]
    return int(idx[0]) - e.design_lane if len(idx) else 0


def _heading_jumps_at_lane_joints(net) -> list[tuple[str, str, float]]:
    """For every connection: heading jump (deg) between consecutive lane shapes, minus the local turning."""

    def seg_headings(shape) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(shape)[:, :2]
        d = np.diff(a, axis=0)
        length = np.hypot(d[:, 0], d[:, 1])
        keep = length > 1e-3
        return np.arctan2(d[keep, 1], d[keep, 0]), length[keep]

    out = []
    for e in net.getEdges(withInternal=False):
        for ln in e.getLanes():
            for c in ln.getOutgoing():
                chain = [ln]
                via = c.getViaLaneID()
                while via:
                    v = net.getLane(via)
                    chain.append(v)
                    nxt = [cc for cc in v.getOutgoing() if cc.getViaLaneID()]
                    via = nxt[0].getViaLaneID() if nxt else ""
                chain.append(c.getToLane())
                hs = [h for h in (seg_headings(x.getShape()) for x in chain) if len(h[0])]
                for (h1, l1), (h2, l2) in zip(hs[:-1], hs[1:]):
                    jump = abs(math.remainder(h2[0] - h1[-1], 2 * math.pi))
                    turn1 = abs(math.remainder(h1[-1] - h1[-2], 2 * math.pi)) / (0.5 * (l1[-1] + l1[-2])) if len(h1) > 1 else 0.0
                    turn2 = abs(math.remainder(h2[1] - h2[0], 2 * math.pi)) / (0.5 * (l2[0] + l2[1])) if len(h2) > 1 else 0.0
                    expected = max(turn1, turn2) * 0.5 * (l1[-1] + l2[0])
                    out.append((c.getFrom().getID(), c.getTo().getID(), math.degrees(jump - expected)))
    return out


@pytest.mark.parametrize("name", list(netgen.NETWORKS))
def test_lane_shapes_are_heading_continuous_across_every_junction(name: str) -> None:
    jumps = _heading_jumps_at_lane_joints(read_net(net_path(name)))
    assert jumps, "net has connections"
    worst = max(jumps, key=lambda j: j[2])
    assert worst[2] < 0.5, worst


def test_lane_index_follows_connections_when_lane_counts_change() -> None:
    net = read_net(net_path("motorway_onramp"))
    pieces = route_lane_pieces(net, ["upstream", "merge", "downstream"], 0)
    normal = [(p.edge_id, p.lane_index) for p in pieces if not p.edge_id.startswith(":")]
    assert normal == [("upstream", 0), ("merge", 1), ("downstream", 0)]  # the through lane, not the accel lane
    p = path_for("motorway_onramp", ("upstream", "merge", "downstream"), 0)
    assert np.max(np.abs(p.y_m)) < 1e-6  # right through lane stays on y = 0
    ramp = path_for("motorway_onramp", ("ramp", "merge"), 0)
    assert ramp.y_m[-1] == pytest.approx(-3.75, abs=1e-3) and ramp.heading_rad[-1] == pytest.approx(0.0, abs=1e-4)


def test_path_leaves_a_lane_that_ends() -> None:
    # ramp → acceleration lane (merge_0, ends) → merge_1 → downstream_0: a quintic blend over 20..80 % of merge
    net = read_net(net_path("motorway_onramp"))
    pieces = route_lane_pieces(net, ["ramp", "merge", "downstream"], 0)
    assert [(q.edge_id, q.lane_index) for q in pieces if not q.edge_id.startswith(":")] == [
        ("ramp", 0), ("merge", 0), ("merge", 1), ("downstream", 0)
    ]
    p = path_for("motorway_onramp", ("ramp", "merge", "downstream"), 0)
    merge = read_net(net_path("motorway_onramp")).getEdge("merge")
    x0 = merge.getLane(0).getShape()[0][0]
    length = merge.getLane(0).getLength()
    x_a, x_b = x0 + 0.2 * length, x0 + 0.8 * length
    on = lambda x: int(np.argmin(np.abs(p.x_m - x) + 1e3 * (p.y_m < -20)))  # noqa: E731
    assert p.y_m[on(x_a - 15.0)] == pytest.approx(-3.75, abs=0.01)
    assert p.y_m[on(0.5 * (x_a + x_b))] == pytest.approx(-1.875, abs=0.01)
    assert p.y_m[on(x_b + 15.0)] == pytest.approx(0.0, abs=0.01)
    m = (p.x_m > x_a) & (p.x_m < x_b) & (p.y_m > -5)
    k_max = 10 / math.sqrt(3) * 3.75 / (x_b - x_a) ** 2  # peak |d''| of the quintic
    assert np.max(np.abs(p.curvature_1pm[m])) == pytest.approx(k_max, rel=0.05)
    assert np.degrees(np.max(np.abs(np.diff(p.heading_rad)))) < 0.5


def test_route_errors_are_usage_errors() -> None:
    net = read_net(net_path("motorway_onramp"))
    with pytest.raises(UsageError, match="does not exist"):
        lane_centre_path(net, ["upstream", "nowhere"], 0)
    with pytest.raises(UsageError, match="lane index 5"):
        lane_centre_path(net, ["upstream"], 5)
    with pytest.raises(UsageError, match="no lane of edge 'upstream' connects to edge 'downstream'"):
        lane_centre_path(net, ["upstream", "downstream"], 0)


def test_edge_info_and_lane_following() -> None:
    info = edge_info(read_net(net_path("motorway_onramp")))
    assert set(info.edges) == {"upstream", "merge", "downstream", "ramp"}
    m = info.edges["merge"]
    assert m.lane_count == 3 and m.lane_widths_m == (3.75, 3.75, 3.75)
    assert m.successors == ("downstream",)
    assert m.lane_successors[0] == ()  # the acceleration lane ends
    assert "downstream" not in info.edges["upstream"].successors
    with pytest.raises(UsageError, match="no lane of edge 'upstream' connects to edge 'downstream'"):
        info.follow_lanes(["upstream", "downstream"], 0)
    assert info.follow_lanes(["upstream", "merge", "downstream"], 1) == [1, 2, 1]
    assert info.follow_lanes(["ramp", "merge", "downstream"], 0) == [0, 0, 0]  # merge_0 → merge_1 → downstream_0


def test_read_net_caches_by_path_and_mtime(tmp_path: Path) -> None:
    src = net_path("motorway_straight")
    dst = tmp_path / "n.net.xml"
    shutil.copy(src, dst)
    a = read_net(dst)
    assert read_net(str(dst)) is a
    st_ = dst.stat()
    os.utime(dst, ns=(st_.st_atime_ns, st_.st_mtime_ns + 10**9))
    assert read_net(dst) is not a
    with pytest.raises(UsageError):
        read_net(tmp_path / "missing.net.xml")


# --------------------------------------------------------------------------- interpolate / project


@functools.lru_cache(maxsize=None)
def spiral_path() -> ReferencePath:
    """Synthetic 400° circle (R = 50 m) after a straight: passes within ~0 m of itself."""
    line = build_chain(Pose(0.0, 0.0, 0.0), [Line(30.0), Arc.from_angle(50.0, math.radians(400.0))], ds_max_m=0.5)
    return ReferencePath.from_curve(line.s_m, line.x_m, line.y_m, line.heading_rad, line.curvature_1pm)


def test_interpolate_is_exact_at_samples_and_stays_on_the_circle() -> None:
    p = spiral_path()
    x, y, h, k = p.interpolate(p.s_m)
    assert np.array_equal(x, p.x_m) and np.array_equal(y, p.y_m) and np.array_equal(h, p.heading_rad)
    s = np.linspace(31.0, p.length_m - 1.0, 5001)
    x, y, h, k = p.interpolate(s)
    assert np.max(np.abs(np.hypot(x - 30.0, y - 50.0) - 50.0)) < 1e-8  # Hermite position error O(h⁴κ³)
    assert np.allclose(h, (s - 30.0) / 50.0, atol=1e-12)
    assert np.allclose(k, 1.0 / 50.0)
    # straight extension past the ends
    x, y, h, k = p.interpolate(np.array([-10.0, p.length_m + 10.0]))
    assert x[0] == pytest.approx(-10.0) and y[0] == pytest.approx(0.0) and k[1] == 0.0
    assert h[1] == pytest.approx(p.heading_rad[-1])


@settings(max_examples=200, deadline=None)
@given(
    s=st.floats(min_value=0.0, max_value=1.0),
    d=st.floats(min_value=-5.0, max_value=5.0),
    hint_err=st.floats(min_value=-10.0, max_value=10.0),
)
def test_project_round_trips_known_offsets_on_a_self_passing_loop(s: float, d: float, hint_err: float) -> None:
    p = spiral_path()
    s0 = 5.0 + s * (p.length_m - 10.0)
    x, y, h, _ = (float(v) for v in p.interpolate(s0))
    px, py = x - d * math.sin(h), y + d * math.cos(h)  # d to the left
    s_hat, d_hat = p.project(px, py, s_hint_m=s0 + hint_err, window_m=30.0)
    # exact to rounding, except in the sample interval with the line-to-arc curvature jump
    # (s = 30 m): there the linearly interpolated heading is not the Hermite curve's tangent,
    # and the offset point's foot moves by up to 4.6e-5 m per metre of offset (measured on a
    # grid: 2.3e-4 m at 5 m; 3e-14 m elsewhere)
    tol = 6e-5 * abs(d) + 1e-9 if abs(s0 - 30.0) < 0.5 else 1e-9
    assert s_hat == pytest.approx(s0, abs=tol)
    assert d_hat == pytest.approx(d, abs=tol)


def test_project_uses_the_hint_where_the_path_passes_near_itself() -> None:
    p = spiral_path()
    # s1 on the first lap and s2 = s1 + 2π·50 on the second are the same point of the circle
    s1 = 30.0 + 50.0 * math.radians(20.0)
    s2 = s1 + 2 * math.pi * 50.0
    x, y, h, _ = (float(v) for v in p.interpolate(s1))
    px, py = x - 0.3 * math.sin(h), y + 0.3 * math.cos(h)
    s_a, d_a = p.project(px, py, s_hint_m=s1 + 3.0)
    s_b, d_b = p.project(px, py, s_hint_m=s2 - 3.0)
    assert s_a == pytest.approx(s1, abs=1e-6) and s_b == pytest.approx(s2, abs=1e-6)
    assert d_a == pytest.approx(0.3, abs=1e-6) and d_b == pytest.approx(0.3, abs=1e-6)


def test_project_on_a_shipped_loop_with_a_flyover() -> None:
    # constant_radius: the exit straight crosses over the approach near x ≈ 153 m
    p = path_for("constant_radius", ("approach", "curve", "exit"), 0)
    i_app = int(np.argmin(np.abs(p.s_m - 153.0)))
    far = p.s_m > 700.0
    j = int(np.argmin(np.hypot(p.x_m[far] - p.x_m[i_app], p.y_m[far] - p.y_m[i_app])))
    s_exit = float(p.s_m[far][j])
    assert math.hypot(p.x_m[far][j] - p.x_m[i_app], p.y_m[far][j] - p.y_m[i_app]) < 2.0
    s_a, d_a = p.project(float(p.x_m[i_app]), float(p.y_m[i_app]) + 0.5, s_hint_m=150.0)
    assert s_a == pytest.approx(153.0, abs=0.6) and d_a == pytest.approx(0.5, abs=1e-3)
    s_b, _ = p.project(float(p.x_m[i_app]), float(p.y_m[i_app]) + 0.5, s_hint_m=s_exit)
    assert abs(s_b - s_exit) < 3.0


def test_reference_path_validates() -> None:
    s = np.array([0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="increase"):
        ReferencePath.from_curve(s, s, s, s, s)
    with pytest.raises(ValueError, match="non-finite"):
        ReferencePath.from_curve(np.array([0.0, 1.0]), np.array([0.0, np.nan]), np.zeros(2), np.zeros(2), np.zeros(2))
