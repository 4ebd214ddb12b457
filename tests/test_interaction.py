"""Footprint geometry, TTC and the safe-braking conflict count, against hand-computed cases."""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from predcomp.sim.interaction import (
    B_SAFE_MPS2,
    Box,
    ConflictTracker,
    Follower,
    box_from_front_bumper,
    box_gap,
    braking_demand_mps2,
    footprint_lanes,
    nearby_contacts,
    time_to_collision_s,
)


def test_gap_of_two_aligned_cars_is_bumper_to_bumper():
    # 4.5 m cars, centres 14.5 m apart on one line: 14.5 - 4.5 = 10 m bumper to bumper
    a, b = Box(0.0, 0.0, 0.0, 4.5, 1.8), Box(14.5, 0.0, 0.0, 4.5, 1.8)
    gap, pa, pb = box_gap(a, b)
    assert gap == pytest.approx(10.0, abs=1e-12)
    assert pa[0] == pytest.approx(2.25) and pb[0] == pytest.approx(12.25)


def test_gap_side_by_side_and_corner_to_corner():
    # side by side, lane centres 3.75 m apart, widths 1.8 and 2.5: 3.75 - 0.9 - 1.25 = 1.6 m
    assert box_gap(Box(0, 0, 0, 4.5, 1.8), Box(1.0, 3.75, 0, 12.0, 2.5))[0] == pytest.approx(1.6, abs=1e-12)
    # diagonal: corners (2.25, 0.9) and (2.25 + 3, 0.9 + 4) -> 5 m (3-4-5 triangle)
    b = Box(2.25 + 3 + 2.25, 0.9 + 4 + 0.9, 0.0, 4.5, 1.8)
    assert box_gap(Box(0, 0, 0, 4.5, 1.8), b)[0] == pytest.approx(5.0, abs=1e-12)


def test_gap_of_a_rotated_box_and_of_an_overlap():
    # a 4 x 2 box turned 90 deg at x = 10: its near face is at x = 10 - 1 = 9; ours ends at 2
    assert box_gap(Box(0, 0, 0, 4, 2), Box(10, 0, math.pi / 2, 4, 2))[0] == pytest.approx(7.0, abs=1e-12)
    # turned 45 deg, its corner points at us from x = 10 - 2*sqrt(2)... half diagonal of 2 x 2
    b = Box(10, 0, math.pi / 4, 2, 2)
    assert box_gap(Box(0, 0, 0, 4, 2), b)[0] == pytest.approx(10 - math.sqrt(2) - 2, abs=1e-12)
    assert box_gap(Box(0, 0, 0, 4, 2), Box(3, 0.5, 0.3, 4, 2))[0] == 0.0


def test_front_bumper_box_centre_is_half_a_length_behind():
    b = box_from_front_bumper(10.0, 5.0, math.pi / 2, 4.0, 2.0)  # heading north
    assert (b.x_m, b.y_m) == pytest.approx((10.0, 3.0))


def test_ttc_is_gap_over_closing_speed():
    a, b = Box(0, 0, 0, 4.5, 1.8), Box(14.5, 0, 0, 4.5, 1.8)
    gap, pa, pb = box_gap(a, b)
    assert time_to_collision_s(gap, pa, pb, (25.0, 0.0), (20.0, 0.0)) == pytest.approx(2.0)
    assert time_to_collision_s(gap, pa, pb, (20.0, 0.0), (25.0, 0.0)) == math.inf  # opening
    # a lateral velocity does not close a longitudinal gap
    assert time_to_collision_s(gap, pa, pb, (0.0, 3.0), (0.0, 0.0)) == math.inf
    assert time_to_collision_s(0.0, pa, pb, (25.0, 0.0), (0.0, 0.0)) == math.inf  # overlap


def test_braking_demand_is_kinematic():
    # closing at 10 m/s over 12.5 m: 100 / 25 = 4 m/s^2
    assert braking_demand_mps2(12.5, 30.0, 20.0) == pytest.approx(4.0)
    assert braking_demand_mps2(12.5, 20.0, 30.0) == 0.0
    assert braking_demand_mps2(0.0, 30.0, 20.0) == math.inf


def test_footprint_lanes():
    w = 3.75
    assert footprint_lanes(0.0, 0.9, w) == {0}
    # centre 1.2 m left: its left side at 2.1 m is past the lane's left edge at 1.875 m
    assert footprint_lanes(1.2, 0.9, w) == {0, 1}
    assert footprint_lanes(-1.2, 0.9, w) == {-1, 0}
    assert footprint_lanes(0.0, 0.9, 0.0) == {0}


def _follower(vid: str, lane: int, gap: float, speed: float, accel: float) -> Follower:
    return Follower(vid, lane, gap, speed, accel)


def test_a_braking_follower_in_the_entered_lane_is_one_conflict():
    tr = ConflictTracker()
    truck = _follower("truck", 1, 9.0, 22.0, 0.0)
    assert tr.step("e", 1, frozenset({0}), 20.8, [truck]) == 0  # not yet in its lane
    assert tr.step("e", 1, frozenset({0, 1}), 20.8, [truck]) == 0  # entered, but it copes
    braking = _follower("truck", 1, 8.0, 21.0, -7.0)
    assert tr.step("e", 1, frozenset({0, 1}), 20.8, [braking]) == 1
    # SUMO moves the ego into lane 2 (the truck's lane is now offset 0): the same entry
    assert tr.step("e", 2, frozenset({-1, 0}), 20.8, [_follower("truck", 0, 7.5, 21.0, -7.0)]) == 0


def test_a_follower_already_behind_in_the_own_lane_is_no_conflict():
    tr = ConflictTracker()
    f = _follower("car", 0, 5.0, 20.0, -B_SAFE_MPS2 - 2.0)  # brakes hard, but we never cut in
    assert sum(tr.step("e", 1, frozenset({0}), 20.0, [f]) for _ in range(5)) == 0


def test_demand_above_b_safe_counts_without_measured_braking():
    tr = ConflictTracker()
    tr.step("e", 1, frozenset({0}), 20.0, [])
    # 32 m/s closing on 20 m/s within 15 m: 144 / 30 = 4.8 m/s^2 > 4
    assert tr.step("e", 1, frozenset({0, -1}), 20.0, [_follower("car", -1, 15.0, 32.0, 0.0)]) == 1


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(ego=st.tuples(st.floats(-50, 50, **finite), st.floats(-50, 50, **finite), st.floats(-4, 4, **finite),
                     st.floats(3, 6, **finite), st.floats(1.5, 2.5, **finite), st.floats(-40, 40, **finite),
                     st.floats(-5, 5, **finite)),
       others=st.lists(st.tuples(st.floats(-60, 60, **finite), st.floats(-60, 60, **finite),
                                 st.floats(-4, 4, **finite), st.floats(3, 18, **finite),
                                 st.floats(1.5, 2.6, **finite), st.floats(0, 40, **finite)), min_size=1, max_size=6))
# found by hypothesis: the gap's squared y difference is 3624.413617891278 by CPython's
# ``** 2`` (C pow) and 3624.4136178912786 by a product, so the two must both multiply
@example(ego=(1.0, 2.6, 2.6, 3.0, 2.081711840133629, 0.0, 0.0),
         others=[(0.0, -59.53267402744961, 1.9311033645977673, 3.0, 1.5, 0.0)])
def test_nearby_contacts_equals_box_gap_and_ttc_bit_for_bit(ego, others):
    # the loop's numba kernel against its plain-Python specification (exact equality:
    # the trace must not change with the implementation)
    x, y, yaw, length, width, vx, vy = ego
    c, s = math.cos(yaw), math.sin(yaw)
    ego_box, ego_v = Box(x, y, yaw, length, width), (vx * c - vy * s, vx * s + vy * c)
    table = np.array([(fx, fy, math.cos(a), math.sin(a), ln, w, v) for fx, fy, a, ln, w, v in others])
    got = nearby_contacts(x, y, c, s, length, width, ego_v[0], ego_v[1], table)
    for (fx, fy, a, ln, w, v), (gap, ttc, ds) in zip(others, got.tolist()):
        box = box_from_front_bumper(fx, fy, a, ln, w)
        want_gap, pa, pb = box_gap(ego_box, box)
        assert gap == want_gap
        assert ttc == time_to_collision_s(want_gap, pa, pb, ego_v, (v * math.cos(a), v * math.sin(a)))
        assert ds == (box.x_m - x) * c + (box.y_m - y) * s


def test_nearby_contacts_of_an_overlap_and_a_closing_leader():
    ego = Box(0.0, 0.0, 0.0, 4.5, 1.8)
    # a car 10 m ahead bumper to bumper (front bumper at 14.5 + 2.25) closing at 5 m/s, one overlapping
    table = np.array([(16.75, 0.0, 1.0, 0.0, 4.5, 1.8, 20.0), (1.0, 0.5, 1.0, 0.0, 4.5, 1.8, 20.0)])
    got = nearby_contacts(ego.x_m, ego.y_m, 1.0, 0.0, ego.length_m, ego.width_m, 25.0, 0.0, table)
    assert got[0, 0] == pytest.approx(10.0) and got[0, 1] == pytest.approx(2.0) and got[0, 2] == pytest.approx(14.5)
    assert got[1, 0] == 0.0 and got[1, 1] == math.inf
