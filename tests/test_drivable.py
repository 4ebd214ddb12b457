"""The drivable span from the net's lanes and the footprint's overhang, against hand-computed cases."""

import math
from pathlib import Path

import numpy as np
import pytest

from predcomp.road.drivable import DrivableSpan, drivable_span, footprint_overhang_m
from predcomp.road.road import lane_centre_path, read_net
from predcomp.sim.interaction import Box

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"


def _straight(right: float, left: float, kappa: float = 0.0) -> DrivableSpan:
    s = np.linspace(0.0, 200.0, 201)
    return DrivableSpan(s, np.full_like(s, right), np.full_like(s, left), np.full_like(s, kappa))  # along +x


def test_overhang_of_a_straight_car_is_its_side_past_the_edge():
    span = _straight(-4.5, 4.5)
    # 2 m wide, CG 4 m right of the path: its right side at -5 m, 0.5 m past the edge
    assert footprint_overhang_m(span, 50.0, -4.0, 0.0, 3.0, 1.5, 2.0) == pytest.approx(0.5, abs=1e-12)
    assert footprint_overhang_m(span, 50.0, 0.0, 0.0, 3.0, 1.5, 2.0) == pytest.approx(-3.5, abs=1e-12)


def test_overhang_of_a_yawed_car_matches_its_corner():
    # the Stanley paper-DLC case: CG at y = -4.61 m, yaw -0.19 rad, edge at -5.625 m
    span = _straight(-5.625, 5.625)
    front, rear, width, yaw, y = 3.6, 1.2, 1.8, -0.19, -4.61
    got = footprint_overhang_m(span, 100.0, y, yaw, front, rear, width)
    length = front + rear
    box = Box(100.0 + (front - 0.5 * length) * math.cos(yaw), y + (front - 0.5 * length) * math.sin(yaw),
              yaw, length, width)
    lowest = min(cy for _, cy in box.corners())
    assert got == pytest.approx(-5.625 - lowest, abs=1e-9)
    assert got > 0.0


def test_curvature_moves_the_corners_inward_of_a_left_curve():
    # R = 50 m left curve, the front corner 3 m ahead lies 3^2 / (2 * 50) = 0.09 m right of the path
    flat = footprint_overhang_m(_straight(-4.5, 4.5), 50.0, -3.5, 0.0, 3.0, 0.0, 2.0)
    curved = footprint_overhang_m(_straight(-4.5, 4.5, 1 / 50), 50.0, -3.5, 0.0, 3.0, 0.0, 2.0)
    assert curved - flat == pytest.approx(0.09, abs=1e-12)


def test_span_of_the_three_lane_motorway_from_its_lanes():
    net = read_net(NET)
    path = lane_centre_path(net, ["approach", "main", "exit"], 1)
    span = drivable_span(path, net)
    normal = np.array([not str(e).startswith(":") for e in path.edge_id])
    # three 3.75 m lanes, the path on the middle one: edges at -/+ 1.5 * 3.75 = 5.625 m
    assert span.right_m[normal] == pytest.approx(-5.625, abs=1e-6)
    assert span.left_m[normal] == pytest.approx(5.625, abs=1e-6)
    right0 = drivable_span(lane_centre_path(net, ["approach", "main", "exit"], 0), net)
    assert right0.right_m[normal].max() == pytest.approx(-1.875, abs=1e-6)


def _overhang_numpy(span, base_s_m, cg_offset_m, heading_rad, front_m, rear_m, width_m):
    """The overhang written with numpy arrays (the earlier implementation): the loop's
    scalar version must give the same bits (the trace must not change with it)."""
    i = min(int(np.searchsorted(span.s_m, base_s_m)), len(span.s_m) - 1)
    kappa = float(span.curvature_1pm[i])
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    ds, lat = [], []
    for a in (front_m, -rear_m):
        for b in (0.5 * width_m, -0.5 * width_m):
            along = a * c - b * s
            ds.append(base_s_m + along)
            lat.append(cg_offset_m + a * s + b * c - 0.5 * kappa * along * along)
    lo = np.interp(np.asarray(ds), span.s_m, span.right_m)
    hi = np.interp(np.asarray(ds), span.s_m, span.left_m)
    la = np.asarray(lat)
    return float(max(np.max(la - hi), np.max(lo - la)))


def test_overhang_equals_its_numpy_formulation_bit_for_bit():
    rng = np.random.default_rng(7)
    s = np.linspace(0.0, 300.0, 601)
    span = DrivableSpan(s, -4.0 + np.sin(s / 17.0), 5.0 + np.cos(s / 23.0), 0.01 * np.sin(s / 31.0))
    for _ in range(2000):
        args = (rng.uniform(-5.0, 305.0), rng.uniform(-6.0, 6.0), rng.uniform(-0.6, 0.6),
                rng.uniform(2.0, 4.0), rng.uniform(0.8, 2.0), rng.uniform(1.5, 2.5))
        assert footprint_overhang_m(span, *args) == _overhang_numpy(span, *args)
    assert math.isnan(footprint_overhang_m(span, 50.0, math.nan, 0.0, 3.0, 1.5, 2.0))


def test_ray_spans_join_abutting_pieces_and_stop_at_a_gap():
    import shapely

    from predcomp.road.drivable import MERGE_GAP_M, NO_LIMIT_M, ray_spans

    # along +x: a lane strip y in [-1.6, 1.6], a second one abutting it up to 4.8, and a
    # third beyond a 0.2 m verge (not joined); points at x = 5 (inside) and x = 50 (outside)
    strips = [shapely.box(0.0, -1.6, 20.0, 1.6), shapely.box(0.0, 1.6, 20.0, 4.8), shapely.box(0.0, 5.0, 20.0, 8.0)]
    right, left = ray_spans(np.array([5.0, 50.0]), np.array([0.0, 0.0]), np.zeros(2), strips)
    assert right[0] == pytest.approx(-1.6) and left[0] == pytest.approx(4.8)
    assert right[1] == -NO_LIMIT_M and left[1] == NO_LIMIT_M
    # a gap narrower than the merge tolerance is joined
    strips[2] = shapely.box(0.0, 4.8 + 0.5 * MERGE_GAP_M, 20.0, 8.0)
    _, left = ray_spans(np.array([5.0]), np.array([0.0]), np.zeros(1), strips)
    assert left[0] == pytest.approx(8.0)


def test_ray_spans_through_vertices_and_on_edges():
    import shapely

    from predcomp.road.drivable import NO_LIMIT_M, ray_spans

    # a diamond with vertices on the ray (x = 0 through the top and bottom vertices), a
    # square whose edge lies on the ray's line, both holding the point: their extents
    diamond = shapely.Polygon([(0, -2), (2, 0), (0, 2), (-2, 0)])
    right, left = ray_spans(np.array([0.0]), np.array([0.0]), np.zeros(1), [diamond])
    assert right[0] == pytest.approx(-2.0) and left[0] == pytest.approx(2.0)
    square = shapely.box(0.0, -1.0, 3.0, 1.0)  # its left edge on x = 0
    right, left = ray_spans(np.array([0.0, 1.0]), np.array([0.0, 0.0]), np.zeros(2), [square])
    assert right[1] == pytest.approx(-1.0) and left[1] == pytest.approx(1.0)
    # a ray along the polygon's edge crosses none of it: nothing holds the point (which is
    # why lane strips reach END_OVERLAP_M past their lane's ends, and the path's end
    # samples are looked at END_NUDGE_M inside)
    assert right[0] == -NO_LIMIT_M
    # heading +y: the ray runs along x, right of the path is +x
    right, left = ray_spans(np.array([1.0]), np.array([0.0]), np.array([math.pi / 2]), [square])
    assert right[0] == pytest.approx(-2.0) and left[0] == pytest.approx(1.0)


def test_ray_spans_match_shapely_on_random_rotated_strips():
    # the crossing-number cut against GEOS's own line-polygon intersection of the union:
    # random rotated strips (mitred lane pieces, a junction-like polygon) around a point
    import shapely

    from predcomp.road.drivable import MERGE_GAP_M, NO_LIMIT_M, RAY_HALF_LENGTH_M, ray_spans

    rng = np.random.default_rng(3)
    for _ in range(200):
        polys = []
        for _ in range(rng.integers(1, 5)):
            cx, cy = rng.uniform(-4.0, 4.0, 2)
            line = shapely.linestrings(np.column_stack([cx + np.cumsum(rng.uniform(1.0, 6.0, 4)) - 10.0,
                                                        cy + rng.uniform(-1.5, 1.5, 4)]))
            polys.append(shapely.buffer(line, rng.uniform(0.8, 2.0), cap_style="flat", join_style="mitre"))
        heading = rng.uniform(-np.pi, np.pi)
        right, left = ray_spans(np.zeros(1), np.zeros(1), np.array([heading]), polys)
        nx, ny = -math.sin(heading), math.cos(heading)
        h = RAY_HALF_LENGTH_M
        ray = shapely.linestrings([[-h * nx, -h * ny], [h * nx, h * ny]])
        pieces = []
        for part in shapely.get_parts(shapely.intersection(ray, shapely.union_all(polys))):
            t = shapely.get_coordinates(part) @ np.array([nx, ny])
            if t.size:
                pieces.append((t.min(), t.max()))
        held = None
        for lo, hi in sorted(pieces):
            if held is not None and lo <= held[1] + MERGE_GAP_M:
                held = (held[0], max(held[1], hi))
            elif held is not None and held[0] - MERGE_GAP_M <= 0.0 <= held[1] + MERGE_GAP_M:
                break
            else:
                held = (lo, hi)
        if held is None or not held[0] - MERGE_GAP_M <= 0.0 <= held[1] + MERGE_GAP_M:
            assert right[0] == -NO_LIMIT_M and left[0] == NO_LIMIT_M
        else:
            assert right[0] == pytest.approx(min(held[0], 0.0), abs=1e-6)
            assert left[0] == pytest.approx(max(held[1], 0.0), abs=1e-6)


def test_span_is_built_once_per_net_and_path():
    net = read_net(NET)
    first = drivable_span(lane_centre_path(net, ["approach", "main", "exit"], 1), net)
    again = drivable_span(lane_centre_path(net, ["approach", "main", "exit"], 1), net)
    assert again is first and not first.right_m.flags.writeable
    assert drivable_span(lane_centre_path(net, ["approach", "main", "exit"], 0), net) is not first
