"""Tests for predcomp.road.reference: the paper's DLC, the quintic lane change, and offset-curve geometry."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from predcomp.road.geometry import Arc, Line, Pose, bend, build_chain
from predcomp.road.reference import DoubleLaneChange, LaneChange, LateralOffset, NoOffset, apply_offset
from predcomp.road.road import ReferencePath, lane_centre_path, read_net

NETS = Path(__file__).resolve().parents[1] / "sumo_nets"


def paper_dlc(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """DESIGN.md §6, typed in again independently of predcomp.road.reference."""
    shape, dx1, dx2, dy1, dy2, xs1, xs2 = 2.4, 25.0, 21.95, 4.05, 5.7, 27.19, 56.46
    z1 = shape / dx1 * (x - xs1) - shape / 2
    z2 = shape / dx2 * (x - xs2) - shape / 2
    y = dy1 / 2 * (1 + np.tanh(z1)) - dy2 / 2 * (1 + np.tanh(z2))
    phi = np.arctan(dy1 * (1 / np.cosh(z1)) ** 2 * 1.2 / dx1 - dy2 * (1 / np.cosh(z2)) ** 2 * 1.2 / dx2)
    return y, phi


def test_dlc_matches_the_published_function() -> None:
    dlc = DoubleLaneChange(start_s_m=100.0)
    x = np.linspace(-50.0, 200.0, 2501)
    y, phi = paper_dlc(x)
    assert np.max(np.abs(dlc.value(100.0 + x) - y)) < 1e-12
    assert np.max(np.abs(dlc.y_ref_m(x) - y)) < 1e-12
    assert np.max(np.abs(dlc.phi_ref_rad(x) - phi)) < 1e-12
    # φ_ref is the slope angle of Y_ref: atan of the analytic and of the numerical derivative
    assert np.max(np.abs(np.arctan(dlc.d1(100.0 + x)) - phi)) < 1e-12
    h = 1e-4
    num = (dlc.value(100.0 + x + h) - dlc.value(100.0 + x - h)) / (2 * h)
    assert np.max(np.abs(np.arctan(num) - phi)) < 1e-8
    # shape facts: 2 mm at X = 0 (dy1 (1 + tanh(−3.81)) / 2); the second transition starts before the
    # first saturates, so the peak is 3.53 m left, not dy1 = 4.05 m; it ends at dy1 − dy2 = −1.65 m
    assert float(dlc.value(100.0)) == pytest.approx(0.00198, abs=2e-5)
    assert np.max(y) == pytest.approx(3.526, abs=1e-3)
    assert x[np.argmax(y)] == pytest.approx(53.2, abs=0.2)
    assert dlc.final_offset_m == pytest.approx(-1.65)
    assert abs(float(dlc.value(dlc.end_s_m)) - dlc.final_offset_m) < 1.001e-4
    assert abs(float(dlc.d1(dlc.end_s_m))) < 1e-4


@settings(max_examples=100, deadline=None)
@given(x=st.floats(min_value=-40.0, max_value=180.0), scale=st.floats(min_value=0.1, max_value=1.5))
def test_dlc_derivatives_match_finite_differences(x: float, scale: float) -> None:
    dlc = DoubleLaneChange(start_s_m=20.0, amplitude_scale=scale)
    s, h = 20.0 + x, 1e-3
    d1_fd = (dlc.value(s + h) - dlc.value(s - h)) / (2 * h)
    d2_fd = (dlc.d1(s + h) - dlc.d1(s - h)) / (2 * h)
    assert float(dlc.d1(s)) == pytest.approx(float(d1_fd), abs=1e-8)
    assert float(dlc.d2(s)) == pytest.approx(float(d2_fd), abs=1e-8)
    assert float(dlc.value(s)) == pytest.approx(scale * float(paper_dlc(np.array(x))[0]), abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    start=st.floats(min_value=-50.0, max_value=500.0),
    length=st.floats(min_value=5.0, max_value=300.0),
    offset=st.floats(min_value=-7.5, max_value=7.5),
    frac=st.floats(min_value=0.0, max_value=1.0),
)
def test_lane_change_is_smooth_and_ends_exactly_at_the_offset(start: float, length: float, offset: float, frac: float) -> None:
    lc = LaneChange(start, length, offset)
    assert lc.end_s_m == start + length
    assert float(lc.value(start)) == 0.0 and float(lc.value(start - 10.0)) == 0.0
    assert float(lc.value(lc.end_s_m)) == offset and float(lc.value(lc.end_s_m + 50.0)) == offset
    for s in (start, lc.end_s_m, start - 1.0, lc.end_s_m + 1.0):
        assert float(lc.d1(s)) == 0.0 and float(lc.d2(s)) == 0.0
    s = start + frac * length
    h = 1e-4 * length
    if h < s - start < length - h:
        assert float(lc.d1(s)) == pytest.approx(float((lc.value(s + h) - lc.value(s - h)) / (2 * h)), abs=1e-7 * (1 + abs(offset)))
        assert float(lc.d2(s)) == pytest.approx(float((lc.d1(s + h) - lc.d1(s - h)) / (2 * h)), abs=1e-6 * (1 + abs(offset)) / length)
    # monotone from 0 to the offset; peak slope 15/8 · offset/length at mid-change
    v = lc.value(np.linspace(start, lc.end_s_m, 101))
    assert np.all(np.diff(v) * math.copysign(1.0, offset) >= -1e-12)
    assert float(lc.d1(start + length / 2)) == pytest.approx(1.875 * offset / length)


def test_lane_change_rejects_bad_length() -> None:
    with pytest.raises(ValueError):
        LaneChange(0.0, 0.0, 3.5)


def test_offsets_satisfy_the_protocol() -> None:
    for off in (NoOffset(), LaneChange(0.0, 50.0, 3.5), DoubleLaneChange(10.0)):
        assert isinstance(off, LateralOffset)


def _path(segments: list, ds: float = 0.25) -> ReferencePath:
    line = build_chain(Pose(0.0, 0.0, 0.0), segments, ds_max_m=ds)
    return ReferencePath.from_curve(line.s_m, line.x_m, line.y_m, line.heading_rad, line.curvature_1pm)


def test_offset_on_a_straight_is_the_graph_of_d() -> None:
    base = _path([Line(300.0)])
    dlc = DoubleLaneChange(start_s_m=50.0)
    p = apply_offset(base, dlc)
    x = base.s_m
    d, d1, d2 = dlc.value(x), dlc.d1(x), dlc.d2(x)
    assert np.allclose(p.x_m, x) and np.allclose(p.y_m, d)
    assert np.allclose(p.heading_rad, np.arctan(d1), atol=1e-12)
    assert np.allclose(p.curvature_1pm, d2 / (1 + d1**2) ** 1.5, atol=1e-12)  # curvature of a graph y = d(x)
    # own arc length: ∫ sqrt(1 + d'²) dx
    assert p.length_m == pytest.approx(float(np.trapezoid(np.sqrt(1 + d1**2), x)), abs=1e-9)
    assert np.array_equal(p.base_s_m, base.s_m) and np.allclose(p.offset_m, d)


@functools.lru_cache(maxsize=None)
def curved_base() -> ReferencePath:
    return _path([Line(40.0), *bend(80.0, math.radians(120.0), 40.0), Line(40.0), *bend(60.0, math.radians(-90.0), 30.0), Line(60.0)])


@pytest.mark.parametrize(
    "offset",
    [LaneChange(50.0, 60.0, 3.5), LaneChange(120.0, 45.0, -3.75), DoubleLaneChange(60.0, amplitude_scale=0.8)],
    ids=["lc_left", "lc_right", "dlc"],
)
def test_offset_curve_heading_and_curvature_match_the_points(offset) -> None:
    base = curved_base()
    p = apply_offset(base, offset)
    # independent check from the shifted points only: chord headings and their rate of change
    chord = np.hypot(np.diff(p.x_m), np.diff(p.y_m))
    ds = np.diff(p.s_m)
    assert np.max(np.abs(ds - chord)) < 1e-5
    h_fd = np.unwrap(np.arctan2(np.diff(p.y_m), np.diff(p.x_m)))
    h_mid = 0.5 * (p.heading_rad[1:] + p.heading_rad[:-1])
    assert np.max(np.abs(h_fd - h_mid)) < 1e-4
    k_fd = np.diff(h_fd) / (0.5 * (chord[1:] + chord[:-1]))
    assert np.max(np.abs(k_fd - p.curvature_1pm[1:-1])) < 2e-3  # finite differences see the clothoid kinks of κ
    assert np.median(np.abs(k_fd - p.curvature_1pm[1:-1])) < 1e-5
    # lateral offset from the base is d(s), left positive
    for s in np.linspace(10.0, base.length_m - 10.0, 25):
        i = int(np.argmin(np.abs(base.s_m - s)))
        _, lat = base.project(float(p.x_m[i]), float(p.y_m[i]), s_hint_m=float(base.s_m[i]))
        assert lat == pytest.approx(float(offset.value(base.s_m[i])), abs=1e-6)


def test_constant_offset_on_an_arc_has_radius_r_minus_d() -> None:
    base = _path([Arc.from_angle(100.0, 3.0)])
    p = apply_offset(base, LaneChange(-20.0, 10.0, 3.5))  # already complete: constant 3.5 m left
    assert np.allclose(p.curvature_1pm, 1.0 / 96.5, rtol=1e-9)
    assert np.allclose(np.hypot(p.x_m, p.y_m - 100.0), 96.5)
    assert p.length_m == pytest.approx(3.0 * 96.5, rel=1e-9)


def test_offset_through_the_centre_of_curvature_is_rejected() -> None:
    base = _path([Arc.from_angle(5.0, 1.0)])
    with pytest.raises(ValueError, match="centre of curvature"):
        apply_offset(base, LaneChange(-20.0, 10.0, 6.0))


def test_dlc_on_the_straight_motorway_starts_at_x_100() -> None:
    net = read_net(NETS / "motorway_straight" / "motorway_straight.net.xml")
    base = lane_centre_path(net, ["approach", "main", "exit"], 1)
    p = apply_offset(base, DoubleLaneChange(start_s_m=100.0))
    x, y, _, _ = base.interpolate(100.0)
    assert float(x) == pytest.approx(100.0, abs=1e-6)
    i = int(np.argmin(np.abs(p.base_s_m - 180.0)))  # the paper's X = 80 m
    assert p.x_m[i] == pytest.approx(180.0, abs=1e-6)
    assert p.y_m[i] == pytest.approx(float(paper_dlc(np.array(80.0))[0]), abs=1e-9)
