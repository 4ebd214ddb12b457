"""Tests of predcomp.vehicle.openloop manoeuvres and the `predcomp maneuver` / `vehicle` CLI."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.vehicle.openloop import COLUMNS, MANEUVERS, constant_radius, ramp_steer, sine_steer, step_steer
from predcomp.vehicle.vehicles import PRESET_NAMES, preset

G = 9.81
SEDAN = preset("d_class_sedan")
WHEELS = ("fl", "fr", "rl", "rr")


def _friction_use(df: pd.DataFrame, mu: float, tyre) -> np.ndarray:
    """Friction-ellipse use (Fx/Dx)^2 + (Fy/Dy)^2 per row and wheel, D = mu mu_tyre(Fz) Fz (Fz ~ 0 excluded)."""
    use = []
    for w in WHEELS:
        fz = np.maximum(df[f"fz_{w}_n"].to_numpy(), 1.0)
        dfz = (fz - tyre.nominal_load_n) / tyre.nominal_load_n
        dx = mu * tyre.long_friction * np.maximum(0.05, 1 + tyre.long_friction_load_slope * dfz) * fz
        dy = mu * tyre.lat_friction * np.maximum(0.05, 1 + tyre.lat_friction_load_slope * dfz) * fz
        u = (df[f"fx_{w}_n"].to_numpy() / dx) ** 2 + (df[f"fy_{w}_n"].to_numpy() / dy) ** 2
        use.append(np.where(df[f"fz_{w}_n"].to_numpy() > 1.0, u, 0.0))
    return np.array(use)


def _axle_friction_limit(v) -> float:
    """Lateral friction of the weaker axle at its static wheel load (a steady a_y / g bound)."""
    return min(v.tyre.lat_friction_at(fz / 2.0) for fz in v.static_axle_loads_n)


@pytest.mark.parametrize("name", PRESET_NAMES)
@pytest.mark.parametrize("mu", [1.0, 0.5, 0.3])
def test_ramp_steer_saturates_near_mu_g(name, mu):
    v = preset(name)
    df = ramp_steer(v, 20.0, math.radians(20.0), mu=mu)
    ay = df["lat_accel_mps2"].to_numpy()
    ay_max = ay.max()
    limit = mu * G * max(v.tyre.lat_friction_at(fz / 2.0) for fz in v.static_axle_loads_n)
    # never beyond the friction limit (mu_tyre(Fz) Fz is concave in Fz, so load transfer
    # cannot lift an axle above its static-load friction), and within reach of it:
    # lateral load transfer with load-degressive tyres keeps a real axle below it
    # (measured 0.88-0.99 of it); the saturation level itself is pinned by the
    # no-transfer test below
    assert ay_max <= 1.01 * limit
    assert ay_max >= 0.87 * limit
    # levels off: over the last third of the ramp it no longer grows
    last = df["time_s"] > df["time_s"].iloc[-1] - (df["time_s"].iloc[-1] - 0.5) / 3
    assert ay[last.to_numpy()].max() <= ay_max
    assert np.ptp(ay[last.to_numpy()]) < 0.2 * ay_max
    # every tyre force inside its friction ellipse, at every sample
    assert _friction_use(df, mu, v.tyre).max() <= 1.0 + 1e-9


@pytest.mark.parametrize("name", ["d_class_sedan", "textbook_sedan"])
def test_without_load_transfer_the_axles_reach_mu_g(name):
    """Physics check of saturation: with a (nearly) zero CG height the weaker axle's friction limits a_y."""
    v = dataclasses.replace(preset(name), cg_height_m=1e-3)
    for mu in (1.0, 0.5):
        df = ramp_steer(v, 20.0, math.radians(20.0), mu=mu)
        assert df["lat_accel_mps2"].max() == pytest.approx(mu * G * _axle_friction_limit(v), rel=0.01)


def test_columns_units_and_time_base():
    df = step_steer(SEDAN, 20.0, math.radians(1.0), duration_s=2.0)
    assert tuple(df.columns) == COLUMNS
    for col in ("time_s", "steer_rad", "yaw_rate_radps", "lat_accel_mps2", "vx_mps", "vy_mps", "sideslip_rad",
                "slip_ratio_fl", "slip_angle_rr_rad", "fz_fl_n"):
        assert col in df.columns
    assert df["time_s"].iloc[0] == 0.0
    np.testing.assert_allclose(np.diff(df["time_s"]), 0.01, atol=1e-12)
    assert len(df) == 201
    assert df.attrs == {"maneuver": "step-steer", "vehicle": "d_class_sedan", "mu": 1.0, "ok": True, "reason": "ok"}
    assert not df.isna().any().any()


def test_step_steer_response_shape():
    df = step_steer(SEDAN, 20.0, math.radians(1.0), t_step_s=0.5, duration_s=4.0)
    before = df[df["time_s"] < 0.5]
    assert np.all(before["yaw_rate_radps"] == 0.0)
    r = df["yaw_rate_radps"].to_numpy()
    r_ss = r[-1]
    assert r_ss > 0
    # ISO 7401 style metrics: the response rises within ~0.5 s and barely overshoots (understeer car)
    t90 = df["time_s"][np.argmax(r >= 0.9 * r_ss)]
    assert 0.5 < t90 < 1.2
    assert r.max() < 1.15 * r_ss
    # lateral acceleration ~ r * vx at steady state
    assert df["lat_accel_mps2"].iloc[-1] == pytest.approx(r_ss * df["vx_mps"].iloc[-1], rel=0.01)


def test_sine_steer_returns_to_straight():
    df = sine_steer(SEDAN, 25.0, math.radians(2.0), freq_hz=0.5)
    assert df.attrs["ok"]
    r = df["yaw_rate_radps"].to_numpy()
    assert np.abs(r).max() > 0.05
    assert abs(r[-1]) < 0.05 * np.abs(r).max()
    # odd input, near-odd response: positive and negative peaks comparable
    assert r.max() == pytest.approx(-r.min(), rel=0.2)


def test_constant_radius_holds_the_circle_then_reaches_the_limit():
    df = constant_radius(SEDAN, 12.0, 40.0, speed_start_mps=5.0, accel_mps2=0.5)
    assert df.attrs["ok"] and df.attrs["reason"] == "ok"
    later = df[df["time_s"] > 5.0]
    dist = np.hypot(later["x_m"], later["y_m"] - 40.0)
    assert np.all(np.abs(dist - 40.0) < 1.0)
    assert later["lat_accel_mps2"].iloc[-1] == pytest.approx(12.0**2 / 40.0, rel=0.05)
    # pushing on to 30 m/s cannot be held: ends with a limit reason, still ok
    df = constant_radius(SEDAN, 30.0, 40.0, accel_mps2=0.5)
    assert df.attrs["ok"] and df.attrs["reason"].startswith("limit")
    assert 0.7 * G < df["lat_accel_mps2"].max() <= 1.03 * G


# ------------------------------------------------------------------ CLI


def test_cli_maneuver_writes_csv(tmp_path, capsys):
    out = tmp_path / "step.csv"
    rc = main(["maneuver", "step-steer", "--vehicle", "compact_car", "--speed-mps", "15", "--steer-deg", "1.5",
               "--duration-s", "2", "--out", str(out)])
    assert rc == 0
    df = pd.read_csv(out)
    assert tuple(df.columns) == COLUMNS and len(df) == 201
    assert df["steer_cmd_rad"].max() == pytest.approx(math.radians(1.5))
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("kind", MANEUVERS)
def test_cli_every_maneuver_runs(kind, tmp_path):
    out = tmp_path / f"{kind}.csv"
    extra = {"step-steer": ["--duration-s", "1"], "sine-steer": ["--freq-hz", "1"],
             "ramp-steer": ["--steer-deg", "4", "--steer-rate-degps", "4"],
             "constant-radius": ["--radius-m", "30"]}[kind]
    rc = main(["maneuver", kind, "--speed-mps", "8", "--mu", "0.8", "--out", str(out), *extra])
    assert rc == 0 and out.stat().st_size > 1000


def test_cli_unknown_vehicle_and_bad_values(tmp_path, capsys):
    rc = main(["maneuver", "step-steer", "--vehicle", "sedan", "--speed-mps", "10", "--out", str(tmp_path / "x.csv")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown vehicle 'sedan'" in err and "did you mean 'd_class_sedan'" in err
    rc = main(["maneuver", "ramp-steer", "--speed-mps", "-3", "--mu", "0", "--out", str(tmp_path / "no" / "x.csv")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--speed-mps" in err and "--mu" in err and "--out" in err


def test_cli_vehicle_list_and_show(capsys):
    assert main(["vehicle", "list"]) == 0
    listed = capsys.readouterr().out
    for name in PRESET_NAMES:
        assert name in listed
    for name in PRESET_NAMES:
        assert main(["vehicle", "show", name, "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["name"] == name and info["mass_kg"] > 0
        assert info["derived"]["axle_cornering_stiffness_front_npr"] > 0
        assert "lat_shape_c" in info["tyre"] and "steer_lag_s" in info
    assert main(["vehicle", "show", "suv"]) == 0
    assert "understeer_gradient_s2pm" in capsys.readouterr().out
    assert main(["vehicle", "show", "truck"]) == 2
