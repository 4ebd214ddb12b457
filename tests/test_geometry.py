"""Tests for predcomp.road.geometry: closed-form segments against numerical integration and textbook series."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from predcomp.road.geometry import (
    Arc,
    Clothoid,
    Line,
    Pose,
    bend,
    build_chain,
    chain_ending_at,
    offset_polyline,
    segment_points,
    split_at,
)

curv = st.floats(min_value=-0.05, max_value=0.05, allow_nan=False)
length = st.floats(min_value=1.0, max_value=300.0, allow_nan=False)
angle = st.floats(min_value=-math.pi, max_value=math.pi, allow_nan=False)


def _quad_end(x0: float, y0: float, th0: float, k0: float, k1: float, L: float) -> tuple[float, float]:
    """End point by adaptive quadrature of (cos θ, sin θ), θ = θ0 + k0 t + (k1−k0) t²/(2L): independent reference."""
    c = (k1 - k0) / L

    def th(t: float) -> float:
        return th0 + k0 * t + 0.5 * c * t * t

    knots = np.linspace(0.0, L, int(math.ceil(L / 10.0)) + 1)  # 10 m pieces keep quad well inside its tolerance
    ex = sum(quad(lambda t: math.cos(th(t)), a, b, epsabs=1e-13, epsrel=1e-13)[0] for a, b in zip(knots[:-1], knots[1:]))
    ey = sum(quad(lambda t: math.sin(th(t)), a, b, epsabs=1e-13, epsrel=1e-13)[0] for a, b in zip(knots[:-1], knots[1:]))
    return x0 + ex, y0 + ey


@settings(max_examples=60, deadline=None)
@given(k0=curv, k1=curv, L=length, th0=angle)
def test_clothoid_end_matches_numerical_integration(k0: float, k1: float, L: float, th0: float) -> None:
    x, y, h, k = segment_points(Clothoid(L, k0, k1), Pose(3.0, -2.0, th0), np.array([L]))
    xr, yr = _quad_end(3.0, -2.0, th0, k0, k1, L)
    assert math.hypot(x[0] - xr, y[0] - yr) < 1e-7
    assert h[0] == pytest.approx(th0 + 0.5 * (k0 + k1) * L, abs=1e-12)
    assert k[0] == pytest.approx(k1, abs=1e-15)


def test_clothoid_nearly_an_arc_stays_accurate() -> None:
    # sharpness 2.5e-12 1/m²: the Fresnel form would cancel; the quadrature fallback must not
    seg = Clothoid(40.0, -0.01, -0.0100000001)
    x, y, _, _ = segment_points(seg, Pose(1.0, 2.0, 0.3), np.array([40.0]))
    xr, yr = _quad_end(1.0, 2.0, 0.3, -0.01, -0.0100000001, 40.0)
    assert math.hypot(x[0] - xr, y[0] - yr) < 1e-9


def test_clothoid_matches_textbook_series() -> None:
    # Clothoid from κ = 0 to 1/R over L (A² = R L): x = L − L³/(40R²) + L⁵/(3456R⁴), y = L²/(6R) − L⁴/(336R³) + ...
    R, L = 600.0, 150.0
    x, y, h, _ = segment_points(Clothoid(L, 0.0, 1.0 / R), Pose(0.0, 0.0, 0.0), np.array([L]))
    x_series = L - L**3 / (40 * R**2) + L**5 / (3456 * R**4)
    y_series = L**2 / (6 * R) - L**4 / (336 * R**3) + L**6 / (42240 * R**5)
    assert x[0] == pytest.approx(x_series, abs=1e-6)
    assert y[0] == pytest.approx(y_series, abs=1e-6)
    assert h[0] == pytest.approx(L / (2 * R), abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(R=st.floats(min_value=20.0, max_value=2000.0), ang=st.floats(min_value=-6.0, max_value=6.0).filter(lambda a: abs(a) > 1e-3))
def test_arc_points_lie_on_the_circle(R: float, ang: float) -> None:
    seg = Arc.from_angle(R, ang)
    start = Pose(10.0, 5.0, 0.7)
    s = np.linspace(0.0, seg.length_m, 50)
    x, y, h, k = segment_points(seg, start, s)
    sign = math.copysign(1.0, ang)
    cx = start.x_m - sign * R * math.sin(start.heading_rad)  # centre on the turning side
    cy = start.y_m + sign * R * math.cos(start.heading_rad)
    assert np.max(np.abs(np.hypot(x - cx, y - cy) - R)) < 1e-8 * max(R, 1.0)
    assert h[-1] == pytest.approx(start.heading_rad + ang, abs=1e-12)
    assert np.allclose(k, sign / R)


def test_line_is_straight() -> None:
    x, y, h, k = segment_points(Line(100.0), Pose(1.0, 1.0, math.pi / 4), np.array([0.0, 50.0, 100.0]))
    assert x[-1] == pytest.approx(1.0 + 100.0 / math.sqrt(2.0))
    assert y[-1] == pytest.approx(1.0 + 100.0 / math.sqrt(2.0))
    assert np.all(h == math.pi / 4) and np.all(k == 0.0)


@settings(max_examples=30, deadline=None)
@given(R=st.floats(min_value=30.0, max_value=1000.0), defl=st.floats(min_value=0.5, max_value=5.0), sign=st.sampled_from([-1.0, 1.0]))
def test_bend_chain_is_dense_continuous_and_deflects_as_asked(R: float, defl: float, sign: float) -> None:
    L = min(0.4 * defl * R, 80.0)
    line = build_chain(Pose(0.0, 0.0, 0.0), [Line(50.0), *bend(R, sign * defl, L), Line(50.0)], ds_max_m=1.0)
    ds = np.diff(line.s_m)
    assert np.all(ds > 0) and np.max(ds) <= 1.0 + 1e-9
    # chord length between vertices is close to the arc length (dense polyline)
    chord = np.hypot(np.diff(line.x_m), np.diff(line.y_m))
    assert np.max(ds - chord) < 1.0 / (24 * R**2) + 1e-9  # arc − chord ≈ ds³ κ² / 24
    assert line.heading_rad[-1] == pytest.approx(sign * defl, abs=1e-9)
    assert np.max(np.abs(np.diff(line.curvature_1pm))) <= 1.0 / (R * L) * 1.0 + 1e-12  # curvature continuous
    # chord direction agrees with the mean of the exact end headings; on a clothoid (θ quadratic in s)
    # they differ by O(θ'' h² / 8) = h² / (8 R L)
    h_fd = np.arctan2(np.diff(line.y_m), np.diff(line.x_m))
    h_mid = 0.5 * (line.heading_rad[1:] + line.heading_rad[:-1])
    assert np.max(np.abs(np.angle(np.exp(1j * (h_fd - h_mid))))) < 1.0 / (8 * R * L) + 1e-9


def test_bend_rejects_too_small_deflection() -> None:
    with pytest.raises(ValueError):
        bend(100.0, 0.1, 40.0)  # clothoids alone turn 0.4 rad


@settings(max_examples=30, deadline=None)
@given(d=st.floats(min_value=-10.0, max_value=10.0))
def test_offset_of_an_arc_has_radius_r_minus_d(d: float) -> None:
    R = 100.0
    base = build_chain(Pose(0.0, 0.0, 0.0), [Arc.from_angle(R, 2.0)])
    off = offset_polyline(base, d)
    assert np.max(np.abs(np.hypot(off.x_m, off.y_m - R) - (R - d))) < 1e-9
    assert np.allclose(off.curvature_1pm, 1.0 / (R - d))
    assert off.length_m == pytest.approx(2.0 * (R - d), rel=1e-9)


def test_chain_ending_at_and_split() -> None:
    segs = [Line(20.0), *bend(200.0, -0.3, 40.0), Line(30.0)]
    end = Pose(600.0, -3.75, 0.0)
    line = chain_ending_at(end, segs)
    assert line.end.x_m == pytest.approx(600.0, abs=1e-9)
    assert line.end.y_m == pytest.approx(-3.75, abs=1e-9)
    assert line.end.heading_rad == pytest.approx(0.0, abs=1e-12)
    assert line.start.heading_rad == pytest.approx(0.3, abs=1e-12)
    a, b = split_at(line, [20.0])
    assert a.length_m == pytest.approx(20.0) and a.s_m[0] == 0.0 and b.s_m[0] == 0.0
    assert (a.x_m[-1], a.y_m[-1]) == (b.x_m[0], b.y_m[0])
    with pytest.raises(ValueError):
        split_at(line, [20.3])  # not a vertex
