"""Tests of predcomp.vehicle.tire: Magic Formula curves, combined slip, friction limit, slips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from predcomp.vehicle.tire import TyreParams, kinematic_slip, mf_shape, peak_argument, tyre_forces

TYRE = TyreParams()


def _mf_reference(x, b, c, d, e):
    """Pacejka 2012 eq. 4.49 written out independently (no shifts)."""
    return d * np.sin(c * np.arctan(b * x - e * (b * x - np.arctan(b * x))))


def _published_tyre() -> TyreParams:
    from predcomp.vehicle.vehicles import preset

    return preset("d_class_sedan").tyre


@pytest.mark.parametrize("fz", [1500.0, 4000.0, 7000.0])
@pytest.mark.parametrize("mu", [1.0, 0.4])
@pytest.mark.parametrize("tyre", [TYRE, _published_tyre()], ids=["default", "tvd3"])
def test_pure_lateral_is_the_magic_formula(fz, mu, tyre):
    alpha = np.linspace(-0.6, 0.6, 121)
    _, fy = tyre_forces(tyre, 0.0, alpha, fz, mu)
    ky = tyre.cornering_stiffness_npr(fz)
    dfz = (fz - tyre.nominal_load_n) / tyre.nominal_load_n
    d = mu * tyre.lat_friction * (1 + tyre.lat_friction_load_slope * dfz) * fz  # Pacejka 2012 eq. 4.E23
    b = ky / (tyre.lat_shape_c * d)
    ref = _mf_reference(alpha, b, tyre.lat_shape_c, d, tyre.lat_curvature_e)
    np.testing.assert_allclose(fy, ref, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("fz", [1500.0, 4000.0, 7000.0])
def test_pure_longitudinal_is_the_magic_formula(fz):
    kappa = np.linspace(-1.0, 1.0, 101)
    fx, fy = tyre_forces(TYRE, kappa, 0.0, fz, 0.9)
    d = 0.9 * fz
    b = TYRE.long_stiffness_per_load * fz / (TYRE.long_shape_c * d)
    ref = _mf_reference(kappa, b, TYRE.long_shape_c, d, TYRE.long_curvature_e)
    np.testing.assert_allclose(fx, ref, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(fy, 0.0)


def test_slopes_at_zero_are_the_stiffnesses():
    fz, h = 4200.0, 1e-7
    _, fy = tyre_forces(TYRE, 0.0, np.array([-h, h]), fz)
    fx, _ = tyre_forces(TYRE, np.array([-h, h]), 0.0, fz)
    assert (fy[1] - fy[0]) / (2 * h) == pytest.approx(TYRE.cornering_stiffness_npr(fz), rel=1e-6)
    assert (fx[1] - fx[0]) / (2 * h) == pytest.approx(TYRE.long_slip_stiffness_n(fz), rel=1e-6)


def test_cornering_stiffness_load_curve():
    # Pacejka 2012 eq. 4.E25 with math.sin / math.atan, independent of the 2q/(1+q^2) form
    t = TYRE
    for fz in (500.0, 4000.0, 9000.0):
        ref = t.lat_stiffness_peak_per_rad * t.nominal_load_n * math.sin(
            2 * math.atan(fz / (t.lat_stiffness_load_ratio * t.nominal_load_n)))
        assert t.cornering_stiffness_npr(fz) == pytest.approx(ref, rel=1e-12)
    fz_peak = t.lat_stiffness_load_ratio * t.nominal_load_n
    assert t.cornering_stiffness_npr(fz_peak) == pytest.approx(t.lat_stiffness_peak_per_rad * t.nominal_load_n)
    assert t.cornering_stiffness_npr(0.8 * fz_peak) < t.cornering_stiffness_npr(fz_peak)
    assert t.cornering_stiffness_npr(1.2 * fz_peak) < t.cornering_stiffness_npr(fz_peak)


@pytest.mark.parametrize("c,e", [(1.3507, -0.0074722), (1.6411, 0.46403), (1.9, -2.0)])
def test_peak_argument_is_the_maximum(c, e):
    um = peak_argument(c, e)
    assert mf_shape(um, c, e) == pytest.approx(1.0, abs=1e-12)
    assert mf_shape(um * 0.99, c, e) < mf_shape(um, c, e)
    assert mf_shape(um * 1.01, c, e) < mf_shape(um, c, e)


@pytest.mark.parametrize("mu", [1.0, 0.3])
def test_peak_force_is_mu_fz(mu):
    fz = 5000.0
    _, fy = tyre_forces(TYRE, 0.0, np.linspace(0, 0.8, 8001), fz, mu)
    fx, _ = tyre_forces(TYRE, np.linspace(0, 1.0, 10001), 0.0, fz, mu)
    assert fy.max() == pytest.approx(mu * fz, rel=1e-5)
    assert fx.max() == pytest.approx(mu * fz, rel=1e-5)


@settings(max_examples=300, deadline=None)
@given(
    kappa=st.floats(-1.5, 1.5),
    alpha=st.floats(-1.5, 1.5),
    fz=st.floats(0.0, 2e4),
    mu=st.floats(0.05, 1.5),
)
def test_friction_limit_and_odd_symmetry(kappa, alpha, fz, mu):
    fx, fy = tyre_forces(TYRE, kappa, alpha, fz, mu)
    assert math.hypot(float(fx), float(fy)) <= mu * fz * (1 + 1e-12) + 1e-9
    fxm, fym = tyre_forces(TYRE, -kappa, -alpha, fz, mu)
    assert float(fxm) == -float(fx)
    assert float(fym) == -float(fy)


@settings(max_examples=200, deadline=None)
@given(kappa=st.floats(-1.0, 1.0), alpha=st.floats(-0.5, 0.5), fz=st.floats(500.0, 9000.0))
def test_combined_slip_never_increases_either_force(kappa, alpha, fz):
    fx, fy = tyre_forces(TYRE, kappa, alpha, fz)
    fx0, _ = tyre_forces(TYRE, kappa, 0.0, fz)
    _, fy0 = tyre_forces(TYRE, 0.0, alpha, fz)
    assert abs(float(fy)) <= abs(float(fy0)) + 1e-9
    assert abs(float(fx)) <= abs(float(fx0)) + 1e-9


def test_combined_slip_reduces_lateral_force_strongly_when_wheel_locks():
    _, fy_free = tyre_forces(TYRE, 0.0, 0.05, 4000.0)
    _, fy_locked = tyre_forces(TYRE, -1.0, 0.05, 4000.0)
    assert abs(float(fy_locked)) < 0.3 * abs(float(fy_free))


def test_no_load_no_force():
    fx, fy = tyre_forces(TYRE, np.array([0.1, 0.1]), np.array([0.1, 0.1]), np.array([0.0, -100.0]))
    np.testing.assert_array_equal(fx, 0.0)
    np.testing.assert_array_equal(fy, 0.0)


def test_kinematic_slip_definitions_and_low_speed():
    kappa, alpha = kinematic_slip(20.0, -0.5, 21.0 / 0.3, 0.3, 0.5, 0.5)
    assert kappa == pytest.approx((21.0 - 20.0) / 20.0)
    assert alpha == pytest.approx(math.atan(0.5 / 20.0))  # moving right of heading -> alpha > 0
    for vx, vy, om in ((0.0, 0.0, 0.0), (0.0, 0.3, 2.0), (-1e-9, 1e-9, -1e-6), (0.01, -0.01, 50.0)):
        k, a = kinematic_slip(vx, vy, om, 0.3, 0.5, 0.5)
        assert math.isfinite(k) and math.isfinite(a)
        assert abs(a) <= math.pi / 2


def test_invalid_parameters_raise():
    with pytest.raises(ValueError, match="lat_shape_c"):
        TyreParams(lat_shape_c=1.0)
    with pytest.raises(ValueError, match="long_curvature_e"):
        TyreParams(long_curvature_e=1.2)
    with pytest.raises(ValueError, match="nominal_load_n"):
        TyreParams(nominal_load_n=-1.0)
    with pytest.raises(ValueError, match="mu"):
        tyre_forces(TYRE, 0.0, 0.0, 1000.0, mu=0.0)


def test_load_dependent_friction_and_long_stiffness_follow_pacejka():
    """Peaks D = mu p_D1 (1 + p_D2 dfz) Fz and K_x = Fz (p_Kx1 + p_Kx2 dfz) exp(p_Kx3 dfz) (Pacejka 2012 4.E13-15, 4.E23)."""
    from predcomp.vehicle.vehicles import preset

    t = preset("d_class_sedan").tyre
    for fz in (0.5 * t.nominal_load_n, t.nominal_load_n, 1.6 * t.nominal_load_n):
        dfz = fz / t.nominal_load_n - 1.0
        for mu in (1.0, 0.4):
            _, fy = tyre_forces(t, 0.0, np.radians(np.linspace(0.0, 30.0, 3001)), fz, mu)
            assert fy.max() == pytest.approx(mu * t.lat_friction * (1 + t.lat_friction_load_slope * dfz) * fz, rel=1e-5)
            fx, _ = tyre_forces(t, np.linspace(0.0, 0.5, 5001), 0.0, fz, mu)
            assert fx.max() == pytest.approx(mu * t.long_friction * (1 + t.long_friction_load_slope * dfz) * fz,
                                             rel=1e-5)
        kx = fz * (t.long_stiffness_per_load + t.long_stiffness_load_slope * dfz) * math.exp(t.long_stiffness_load_exp * dfz)
        fx, _ = tyre_forces(t, np.array([-1e-8, 1e-8]), 0.0, fz)
        assert (fx[1] - fx[0]) / 2e-8 == pytest.approx(kx, rel=1e-6)
        assert t.long_slip_stiffness_n(fz) == pytest.approx(kx, rel=1e-12)


def test_published_tyre_peaks_within_passenger_car_slip_range():
    """Issue 12: passenger-car tyres peak at 4-8 deg; the presets' tyre does (measured 5.0-6.2 deg), the textbook's not."""
    from predcomp.vehicle.vehicles import PRESET_NAMES, preset

    for name in PRESET_NAMES:
        v = preset(name)
        for fz_axle in v.static_axle_loads_n:
            alpha = np.radians(np.linspace(0.01, 25.0, 5000))
            _, fy = tyre_forces(v.tyre, 0.0, alpha, fz_axle / 2)
            peak_deg = math.degrees(alpha[int(np.argmax(fy))])
            assert peak_deg == pytest.approx(math.degrees(v.tyre.peak_slip_angle_rad(fz_axle / 2)), abs=0.01)
            if name == "textbook_sedan":
                assert peak_deg > 10.0
            else:
                assert 4.9 <= peak_deg <= 6.3
