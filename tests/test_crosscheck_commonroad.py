"""Cross-check of the plant against CommonRoad's multi-body and single-track models.

References: CommonRoad vehicle models (PyPI ``commonroad-vehicle-models`` 3.x, TUM;
Althoff & Wuersching, "CommonRoad: Vehicle Models", 2020): the multi-body model
``vehicle_dynamics_mb`` (MB: sprung mass with roll, pitch and heave, two unsprung
axles with lateral compliance, tyre vertical stiffness, four wheels) and the
single-track drift model ``vehicle_dynamics_std`` (STD), each with parameter sets 1
(Ford Escort, front drive) and 2 (BMW 320i, rear drive); and the linear single-track
model of `predcomp.vehicle.vehicles.bicycle_params`. Helpers: ``tests/commonroad_reference.py``.

Matched (our plant <- CommonRoad): m, I_z (MB's yaw equation uses I_z alone), a, b,
h_s as CG height (MB's pitch moment and STD's load transfer use h_s), tracks, R_w,
I_y_w, roll-stiffness split from MB's springs and torsion bars (K_s T^2/2 - K_ts:
0.61 front for set 1, 0.59 for set 2), drive split T_se, brake split T_sb; tyre
K_y = |p_Ky1| Fz (p_Ky2 = 1e4 makes our load curve linear to 1e-8), C_y, E_y, p_Dy1,
p_Kx1, C_x, E_x, p_Dx1; no relaxation, drag or rolling resistance. The same actuator
(first-order lag 0.05 s, CommonRoad's rate and angle limits) and the same PI speed hold
on v_x (kp = ki = 4) in every model, the command held per 10 ms step in all of them
(steer traces agree to 3e-7 rad, v_x to 3e-4 m/s). References are integrated with
solve_ivp (LSODA, rtol = atol = 1e-9); their steady states are solved for (root on the
full state) at the steer that gives the reference 0.2 ... 0.9 g (secant to 0.05 %).

Switched off in the reference by parameter (``cr_params(matched=True)``), because our
plant has no counterpart, and measured (``test_published_sets_...``; ours / MB - 1 at
the steer of 0.4 g, 20 / 30 m/s):
- the tyre's camber and shift terms (p_Dy3, p_Hy1, p_Hy3, p_Vy1, p_Vy3, r_Vy1, r_Vy3,
  p_Hx1, p_Vx1): MB cambers the wheels with roll (7-8 deg at 0.9 g) and suspension
  travel (D_f, D_r), and these terms enter with sign(camber). Alone: set 1 +2.8 / +6.1 %,
  set 2 -3.8 / -8.5 %.
- MB's unsprung-mass split: MB balances yaw with the tyre forces about the sprung-mass
  CG (the unsprung masses' inertia is missing from its yaw equation) but counts the
  unsprung masses in its static axle loads; with the published equal split a car with
  load-linear tyres, neutral by construction, understeers. We split m_u as b : a. Alone:
  set 1 +5.1 / +11.0 %, set 2 +2.0 / +4.3 %.
All published: set 1 +8.0 / +17.3 %, set 2 -1.8 / -3.9 %; matched: <= 0.03 %. STD
as published (r_Vy1, p_Hx1 active): <= 0.73 %.

Measured with the matched sets (ours / ref - 1; worst over sets 1-2, 20 and 30 m/s;
bounds in the constants below sit just above these):

    model  steady <= 0.4 g  <= 0.8 g  at 0.9 g | step 0.4 g yaw / a_y | 0.5 Hz sine yaw / a_y
    MB         0.03 %       0.44 %    0.55 %   |   0.64 % / 1.39 %    |   1.03 % / 1.23 %
    STD        0.25 %       0.74 %    1.01 %   |   0.62 % / 0.45 %    |   0.79 % / 0.88 %

Steady a_y differs exactly as the yaw rate (a_y = r v_x at the same held v_x).
Targets of issue 12: steady yaw rate and a_y within 2-4 % up to 0.8 g: met (0.44 % MB,
0.74 % STD); transient yaw within 5 %: met (1.03 %). Transients compare max |ours - ref|
over the run to the reference's peak (step of the steady-0.4 g steer; one 0.5 Hz period
of 1.2 times it, peak a_y 0.38-0.42 g). The MB a_y gap peaks 0.05-0.15 s into the step,
while the force builds up through MB's roll / heave / tyre-compliance dynamics (stiffer
MB tyres move it; not isolated further). Left in both: MB's suspension and compliance
dynamics, our lagged load transfer (0.02-0.2 s moves the transient yaw gap < 0.35 pp).

Linear single-track model (K from `bicycle_params`; 0 for these load-linear tyres):
steady yaw rate vs V / (L + K V^2) within 0.07 % at 0.1 g and 0.31 % at 0.2 g; with a
load-degressive tyre (p_Ky2 = 1.55, K = 0.17 / 0.47 deg/g) 0.33 % at 0.1 g and 1.3 % at
0.2 g (lateral load transfer on the degressive curve, growing as a_y^2). The linear ODE
(with the same lag) at 0.1 g: within 0.72 % in step and sine; the gap is the wheel spin
inertia a double track adds to yaw (yawing spins the outer wheels up, the inner down:
4 I_w (T/2)^2 / R_w^2 = 27-28 kg m^2, 1.5-1.9 % of I_z); added to the bicycle's I_z it
closes to 0.084 %. Target 1-2 % in the linear range: met.

Where the models part, beyond ~0.9 g (``test_where_the_models_part_near_the_limit``):
- MB lifts its inner wheels: its lateral load transfer is 4-5 % larger than our
  m a_y h / T law at 0.2 g and 12-15 % at 0.9 g (roll lean of a sprung mass rolling
  7-8 deg, the unsprung masses), so its least wheel load at 0.9 g is 0.2-7 % of the mean
  (ours 14-17 %). MB does not clamp F_z >= 0 (a negative load flips the tyre force): a
  4 deg step at 20 m/s on set 2 (~0.93 g in STD and ours) ends in non-finite states.
- STD holds the rear-driven set 2 where ours spins: at 20 m/s a 4.0 deg step gives
  0.925 g with ours +1.04 %; at 4.5 deg STD drifts steadily at 0.958 g, ours spins out.
  STD's load transfer follows the *commanded* acceleration (the speed hold's
  compensation of cornering drag, 0.6-0.7 m/s^2, moves 3.3-3.9 % of the rear axle load
  rearward), ours and MB's pitch the body-x sum of the tyre forces (~0 in steady
  cornering). With h_s = 1 mm in both, both spin at 4.0 deg. On the front-driven set 1,
  5 deg at 20 m/s: ours -2.2 % (more understeer), -0.84 % with h_s = 1 mm; the rest is
  the combined-slip method on the driven, steered axle (ours: normalised slip; MF 5.2's
  cosine weighting in CommonRoad).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import commonroad_reference as cr  # tests/ helper; needs vehiclemodels (the test extra installs it)

from predcomp.vehicle.plant import Plant, SpeedController
from predcomp.vehicle.vehicles import bicycle_params

SPEEDS = (20.0, 30.0)
SETS = (1, 2)
TARGETS_G = (0.2, 0.4, 0.6, 0.7, 0.8, 0.9)
T_ON = 0.2  # steering manoeuvres start here (s)

# Bounds: just above what is measured (module docstring, table). Checked by mutation: a 5 %
# error in our K_y, I_z, m, p_Dy1 or C_y fails at least one of them.
STEADY_LINEAR_BOUND = {"mb": 0.001, "std": 0.004}  # a_y <= 0.4 g (measured 0.03 %, 0.25 %)
STEADY_0P8G_BOUND = {"mb": 0.006, "std": 0.010}  # a_y <= 0.8 g (measured 0.44 %, 0.74 %)
STEADY_0P9G_BOUND = {"mb": 0.008, "std": 0.013}  # a_y = 0.9 g (measured 0.55 %, 1.01 %)
TRANSIENT_YAW_BOUND = {"mb": 0.013, "std": 0.010}  # max |dr| / peak r (measured 1.03 %, 0.79 %)
TRANSIENT_AY_BOUND = {"mb": 0.018, "std": 0.011}  # max |da_y| / peak a_y (measured 1.39 %, 0.88 %)


def _step(steer):
    return lambda t: steer if t >= T_ON - 1e-9 else 0.0


def _sine(steer, freq_hz=0.5):
    t_off = T_ON + 1.0 / freq_hz
    return lambda t: steer * math.sin(2.0 * math.pi * freq_hz * (t - T_ON)) if T_ON - 1e-9 <= t < t_off - 1e-9 else 0.0


@pytest.fixture(scope="module")
def matched():
    return {vid: cr.cr_params(vid, matched=True) for vid in SETS}


@pytest.fixture(scope="module")
def plants(matched):
    return {vid: cr.make_plant(p) for vid, p in matched.items()}


@pytest.fixture(scope="module")
def refs(matched):
    return {(kind, vid): cr.Reference(kind, p) for kind in ("mb", "std") for vid, p in matched.items()}


@pytest.fixture(scope="module")
def sweeps(refs, plants):
    """Steady states of STD, MB and our plant at the steers that give the reference 0.2-0.9 g."""
    return {(kind, vid, v): cr.steady_sweep(refs[(kind, vid)], plants[vid], v, TARGETS_G)
            for kind in ("mb", "std") for vid in SETS for v in SPEEDS}


@pytest.fixture(scope="module")
def transients(refs, plants, sweeps):
    """Step steer with the steer of the reference's steady 0.4 g, and one 0.5 Hz sine period
    of 1.2 times it (the yaw gain at 0.5 Hz is below the steady one: peak a_y 0.38-0.42 g)."""
    out = {}
    for kind in ("mb", "std"):
        for vid in SETS:
            for v in SPEEDS:
                steer = sweeps[(kind, vid, v)][TARGETS_G.index(0.4)]["steer_rad"]
                for name, schedule, t_end in (("step", _step(steer), 2.5), ("sine", _sine(1.2 * steer), 3.2)):
                    ref = refs[(kind, vid)].run(schedule, v, t_end)
                    ours = cr.run_plant(plants[vid], schedule, v, t_end)
                    out[(kind, vid, v, name)] = (ref, ours)
    return out


def _max_rel(ref, ours, key):
    return float(np.max(np.abs(ours[key] - ref[key])) / np.max(np.abs(ref[key])))


# ---------------------------------------------------------------- the match itself


@pytest.mark.parametrize("vid", SETS)
def test_matched_vehicle_is_what_commonroad_linearises_to(matched, vid):
    p = matched[vid]
    v = cr.plant_vehicle(p)
    bp = bicycle_params(v)
    lwb = p.a + p.b
    cf = -p.tire.p_ky1 * p.m * cr.G * p.b / lwb  # CommonRoad ST: C_S * axle load
    crr = -p.tire.p_ky1 * p.m * cr.G * p.a / lwb
    assert bp.cornering_stiffness_front_npr == pytest.approx(cf, rel=1e-7)
    assert bp.cornering_stiffness_rear_npr == pytest.approx(crr, rel=1e-7)
    assert bp.understeer_gradient_s2pm == pytest.approx(0.0, abs=1e-9)  # load-linear K_y: neutral
    # MB's static wheel loads (unsprung mass split b : a) are our plant's m g b / L, m g a / L
    x0 = cr.Reference("mb", p).straight(20.0)
    fz = cr.mb_wheel_loads_n(p, x0)
    fz_f, fz_r = v.static_axle_loads_n
    assert fz[0] + fz[1] == pytest.approx(fz_f, rel=2e-4)
    assert fz[2] + fz[3] == pytest.approx(fz_r, rel=2e-4)
    k_f, k_r = cr.roll_stiffness_nmprad(p)
    assert 0.55 < v.roll_stiffness_front_fraction == k_f / (k_f + k_r) < 0.65


@pytest.mark.parametrize("vid", SETS)
def test_actuator_and_speed_hold_are_the_same(transients, vid):
    for kind in ("mb", "std"):
        for v in SPEEDS:
            for name in ("step", "sine"):
                ref, ours = transients[(kind, vid, v, name)]
                np.testing.assert_allclose(ours["time_s"], ref["time_s"], atol=1e-12)
                assert np.max(np.abs(ours["steer_rad"] - ref["steer_rad"])) < 1e-6  # measured <= 7e-8 rad
                # the same PI holds v_x in both (dips of ~1e-2 m/s from cornering drag)
                assert np.max(np.abs(ours["vx_mps"] - ref["vx_mps"])) < 1e-3


# ---------------------------------------------------------------- steady state, 0.2-0.9 g


@pytest.mark.parametrize("kind", ["mb", "std"])
@pytest.mark.parametrize("vid", SETS)
@pytest.mark.parametrize("v", SPEEDS)
def test_steady_yaw_rate_and_lateral_acceleration(sweeps, kind, vid, v):
    rows = sweeps[(kind, vid, v)]
    assert rows[TARGETS_G.index(0.8)]["ay_ref_mps2"] == pytest.approx(0.8 * cr.G, rel=0.01)  # reached 0.8 g
    for target, row in zip(TARGETS_G, rows):
        assert row["plant_drift_rel"] < 2e-3 and abs(row["plant_vx_err_mps"]) < 1e-3  # ours has settled
        bound = (STEADY_LINEAR_BOUND if target <= 0.4 else STEADY_0P8G_BOUND if target <= 0.8
                 else STEADY_0P9G_BOUND)[kind]
        assert abs(row["yaw_rel"]) < bound, (target, row["yaw_rel"])
        assert abs(row["ay_rel"]) < bound, (target, row["ay_rel"])


# ---------------------------------------------------------------- transients at 0.4 g


@pytest.mark.parametrize("kind", ["mb", "std"])
@pytest.mark.parametrize("vid", SETS)
@pytest.mark.parametrize("v", SPEEDS)
@pytest.mark.parametrize("name", ["step", "sine"])
def test_transient_yaw_rate(transients, kind, vid, v, name):
    ref, ours = transients[(kind, vid, v, name)]
    assert 0.36 * cr.G < np.max(np.abs(ref["lat_accel_mps2"])) < 0.45 * cr.G  # ~0.4 g manoeuvre
    assert _max_rel(ref, ours, "yaw_rate_radps") < TRANSIENT_YAW_BOUND[kind]
    assert _max_rel(ref, ours, "lat_accel_mps2") < TRANSIENT_AY_BOUND[kind]


def test_report_table(sweeps, transients, capsys):
    """The measured table (ours / reference - 1)."""
    lines = ["", "CommonRoad cross-check, steady state (ours / ref - 1; matched parameter sets):",
             f"  {'model':5s} {'set':>3s} {'V m/s':>5s} {'steer deg':>9s} {'a_y,ref g':>9s} {'yaw %':>7s} "
             f"{'a_y %':>7s}"]
    for (kind, vid, v), rows in sweeps.items():
        for row in rows:
            lines.append(f"  {kind:5s} {vid:3d} {v:5.0f} {math.degrees(row['steer_rad']):9.3f} "
                         f"{row['ay_ref_mps2'] / cr.G:9.3f} {100 * row['yaw_rel']:+7.3f} {100 * row['ay_rel']:+7.3f}")
    lines.append("transients at 0.4 g (max |ours - ref| / peak ref, %):")
    for (kind, vid, v, name), (ref, ours) in transients.items():
        lines.append(f"  {kind:5s} {vid:3d} {v:5.0f} {name:5s} yaw {100 * _max_rel(ref, ours, 'yaw_rate_radps'):.3f}  "
                     f"a_y {100 * _max_rel(ref, ours, 'lat_accel_mps2'):.3f}")
    with capsys.disabled():
        print("\n".join(lines))
    worst = max(abs(r["yaw_rel"]) for rows in sweeps.values() for r in rows[:TARGETS_G.index(0.8) + 1])
    assert worst < max(STEADY_0P8G_BOUND.values())


# ---------------------------------------------------------------- the published sets


def test_published_sets_differ_by_mechanisms_our_plant_lacks(capsys):
    """MB and STD as published, at the steer of 0.4 g, against the same (matched) plant.

    Each published feature is put back alone: the camber / shift tyre terms ("tyre as
    published") and MB's equal unsprung-mass split ("split as published"); with both
    switched off the gap closes to < 0.05 %.
    """
    lines = ["", "published CommonRoad sets at 0.4 g steer, yaw rate ours / ref - 1 (%):"]
    measured = {}
    for vid in SETS:
        pub, mat = cr.cr_params(vid, matched=False), cr.cr_params(vid, matched=True)
        variants = {
            "published": pub,
            "tyre as published": dataclasses.replace(mat, tire=pub.tire),
            "split as published": dataclasses.replace(mat, m_uf=pub.m_uf, m_ur=pub.m_ur),
        }
        plant = cr.make_plant(mat)
        for v in SPEEDS:
            steer = 0.4 * cr.G * (mat.a + mat.b) / v ** 2
            ours = cr.plant_steady(plant, steer, v)["yaw_rate_radps"]
            for name, p in variants.items():
                ref = cr.Reference("mb", p).settle(steer, v)
                assert ref["drift_rel"] < 2e-4
                measured[(vid, v, "mb", name)] = ours / ref["yaw_rate_radps"] - 1.0
            for kind, name, p in (("mb", "matched", mat), ("std", "published", pub), ("std", "matched", mat)):
                ref = cr.Reference(kind, p)
                x = ref.steady(steer, v)
                measured[(vid, v, kind, name)] = ours / ref.outputs(x, steer, v)[0] - 1.0
    for key, value in measured.items():
        lines.append(f"  set {key[0]} V={key[1]:.0f} {key[2]:3s} {key[3]:18s} {100 * value:+7.2f}")
    with capsys.disabled():
        print("\n".join(lines))
    for vid in SETS:
        for v in SPEEDS:
            assert abs(measured[(vid, v, "mb", "matched")]) < 5e-4  # measured <= 0.03 %
            assert abs(measured[(vid, v, "std", "published")]) < 0.010  # measured <= 0.73 %
    # the numbers quoted in the module docstring (ours / MB - 1)
    quoted = {(1, 20.0): (8.0, 2.8, 5.1), (1, 30.0): (17.3, 6.1, 11.0),
              (2, 20.0): (-1.8, -3.8, 2.0), (2, 30.0): (-3.9, -8.5, 4.3)}
    for (vid, v), (pub_pct, tyre_pct, split_pct) in quoted.items():
        assert 100 * measured[(vid, v, "mb", "published")] == pytest.approx(pub_pct, abs=0.3)
        assert 100 * measured[(vid, v, "mb", "tyre as published")] == pytest.approx(tyre_pct, abs=0.3)
        assert 100 * measured[(vid, v, "mb", "split as published")] == pytest.approx(split_pct, abs=0.3)


# ---------------------------------------------------------------- beyond 0.9 g


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # MB's own divisions once a wheel has lifted
def test_where_the_models_part_near_the_limit(matched, plants, sweeps, capsys):
    """Beyond ~0.9 g: numbers and mechanisms (see the module docstring)."""
    lines = ["", "near the limit:"]
    # 1. MB's inner wheel lifts off around 0.9 g: its lateral load transfer (roll lean of a
    #    sprung mass rolling 8 deg, unsprung masses) is larger than our m a_y h / T law
    for vid in SETS:
        for v in SPEEDS:
            p = matched[vid]
            lo, hi = sweeps[("mb", vid, v)][0], sweeps[("mb", vid, v)][-1]
            ratio = {}
            for tag, row in (("0.2g", lo), ("0.9g", hi)):
                fz = cr.mb_wheel_loads_n(p, row["ref_state"])
                o = row["plant_outputs"]
                ours_f = (o["fz_fr_n"] - o["fz_fl_n"]) / 2.0
                ratio[tag] = abs(fz[1] - fz[0]) / 2.0 / abs(ours_f)
            fz = cr.mb_wheel_loads_n(p, hi["ref_state"])
            o = hi["plant_outputs"]
            mb_min = min(fz) / (p.m * cr.G / 4.0)
            ours_min = min(o[f"fz_{w}_n"] for w in ("fl", "fr", "rl", "rr")) / (p.m * cr.G / 4.0)
            lines.append(f"  set {vid} V={v:.0f} a_y {hi['ay_ref_mps2'] / cr.G:.3f} g: least wheel load / mean "
                         f"MB {mb_min:.3f} ours {ours_min:.3f}; MB / our front load transfer "
                         f"{ratio['0.2g']:.3f} (0.2 g) {ratio['0.9g']:.3f} (0.9 g)")
            assert mb_min < 0.10 and ours_min > 0.12
            assert 1.03 < ratio["0.2g"] < ratio["0.9g"] < 1.20
    with pytest.raises(RuntimeError, match="non-finite") as lifted:  # MB has no F_z >= 0 clamp
        cr.Reference("mb", matched[2]).run(_step(math.radians(4.0)), 20.0, 5.0)
    lines.append(f"  set 2 V=20 step 4.0 deg: {lifted.value}")
    # 2. STD vs ours on the rear-driven set 2 at 20 m/s: STD's load transfer follows the
    #    *commanded* acceleration (the speed hold's cornering-drag compensation), ours and
    #    MB's pitch the sum of the body-x tyre forces (~0 in steady cornering)
    p = matched[2]
    v = 20.0
    plant = plants[2]
    res = {}
    for deg in (4.0, 4.5):
        steer = math.radians(deg)
        std = cr.Reference("std", p)
        ref = std.run(_step(steer), v, 5.0)
        x = ref["state"]
        ours = cr.run_plant(plant, _step(steer), v, 5.0, allow_failure=True)
        acc = cr.std_commanded_accel_mps2(std, x, v)
        shift = p.m * acc * p.h_s / (p.a + p.b) / (p.m * cr.G * p.a / (p.a + p.b))
        res[deg] = (ref, ours, x, shift)
        yaw = (f"{100 * (ours['yaw_rate_radps'][-1] / ref['yaw_rate_radps'][-1] - 1):+.2f} %" if ours["ok"]
               else f"ours: {ours['reason']}")
        lines.append(f"  set 2 V=20 step {deg} deg: STD a_y {ref['lat_accel_mps2'][-1] / cr.G:.3f} g, beta "
                     f"{math.degrees(x[6]):.1f} deg, commanded accel {acc:.2f} m/s^2 moves {100 * shift:.1f} % of "
                     f"the rear axle load rearward; yaw {yaw}")
    ref, ours, x, shift = res[4.0]
    assert ours["ok"] and abs(ours["yaw_rate_radps"][-1] / ref["yaw_rate_radps"][-1] - 1) < 0.015  # +1.06 %
    ref, ours, x, shift = res[4.5]
    assert not ours["ok"] and "spin" in ours["reason"]  # ours spins out ...
    assert ref["lat_accel_mps2"][-1] > 0.95 * cr.G and abs(x[6]) < 0.1  # ... STD holds 0.96 g
    assert shift > 0.015
    # without longitudinal load transfer (h_s -> 1 mm in both) STD spins at 4.0 deg too
    flat = dataclasses.replace(p, h_s=1e-3)
    std_flat = cr.Reference("std", flat).run(_step(math.radians(4.0)), v, 5.0)
    ours_flat = cr.run_plant(cr.make_plant(flat), _step(math.radians(4.0)), v, 5.0, allow_failure=True)
    lines.append(f"  set 2 V=20 step 4.0 deg, h_s = 1 mm: STD beta {math.degrees(std_flat['state'][6]):.0f} deg; "
                 f"ours: {ours_flat['reason']}")
    assert abs(std_flat["state"][6]) > 0.5 and not ours_flat["ok"]
    # 3. front-driven set 1 at 20 m/s, 5 deg: ours understeers more than STD; most of it is
    #    the same load-transfer difference (it shrinks with h_s -> 1 mm), the rest the
    #    combined-slip method on the driven front axle
    p = matched[1]
    gaps = {}
    for tag, pp in (("h_s", p), ("h_s=1mm", dataclasses.replace(p, h_s=1e-3))):
        ref = cr.Reference("std", pp).run(_step(math.radians(5.0)), v, 5.0)
        ours = cr.run_plant(cr.make_plant(pp), _step(math.radians(5.0)), v, 5.0)
        gaps[tag] = ours["yaw_rate_radps"][-1] / ref["yaw_rate_radps"][-1] - 1.0
        lines.append(f"  set 1 V=20 step 5.0 deg ({tag}): STD a_y {ref['lat_accel_mps2'][-1] / cr.G:.3f} g, "
                     f"yaw ours / STD - 1 = {100 * gaps[tag]:+.2f} %")
    with capsys.disabled():
        print("\n".join(lines))
    assert -0.03 < gaps["h_s"] < -0.015  # measured -2.2 %
    assert abs(gaps["h_s=1mm"]) < 0.012  # measured -0.85 %


# ---------------------------------------------------------------- the linear single-track model


def _bicycle_cases(matched):
    """The matched vehicles (neutral: K = 0) and a variant with a load-degressive tyre (K > 0)."""
    out = {}
    for vid in SETS:
        v0 = cr.plant_vehicle(matched[vid])
        fz_f = v0.static_axle_loads_n[0] / 2.0
        pky2 = 1.55  # predcomp's default load curve, p_Ky1 refitted to the same K_y at the front load
        q = fz_f / (pky2 * v0.tyre.nominal_load_n)  # K_y = p_Ky1 Fz0 2q / (1 + q^2), Pacejka 2012 eq. 4.E25
        pky1 = -matched[vid].tire.p_ky1 * fz_f / (v0.tyre.nominal_load_n * 2.0 * q / (1.0 + q * q))
        tyre = dataclasses.replace(v0.tyre, lat_stiffness_load_ratio=pky2, lat_stiffness_peak_per_rad=pky1)
        out[(vid, "linear")] = v0
        out[(vid, "degressive")] = dataclasses.replace(v0, tyre=tyre)
    return out


def _make(v):
    controller = SpeedController(kp_1ps=cr.SPEED_KP, ki_1ps2=cr.SPEED_KI, integral_max_mps2=cr.SPEED_IMAX)
    return Plant(v, mu=1.0, substep_s=1e-3, controller=controller)


def test_steady_yaw_gain_is_the_bicycle_models(matched, capsys):
    """Steady yaw rate vs V / (L + K V^2) with K from `bicycle_params`, linear range."""
    lines = ["", "steady yaw rate vs the linear bicycle V / (L + K V^2), ours / bicycle - 1 (%):"]
    worst = {}
    for (vid, tyre), v in _bicycle_cases(matched).items():
        bp = bicycle_params(v)
        if tyre == "degressive":
            assert bp.understeer_gradient_s2pm > 1e-4
        plant = _make(v)
        for speed in SPEEDS:
            gain = speed / (bp.wheelbase_m + bp.understeer_gradient_s2pm * speed ** 2)
            cells = []
            for g in (0.05, 0.1, 0.2):
                steer = g * cr.G / speed / gain
                rel = cr.plant_steady(plant, steer, speed)["yaw_rate_radps"] / (gain * steer) - 1.0
                worst[(tyre, g)] = max(worst.get((tyre, g), 0.0), abs(rel))
                cells.append(f"{g:.2f} g {100 * rel:+.3f}")
            lines.append(f"  set {vid} {tyre:10s} K={math.degrees(bp.understeer_gradient_s2pm * cr.G):.3f} deg/g "
                         f"V={speed:.0f}: " + "  ".join(cells))
    with capsys.disabled():
        print("\n".join(lines))
    # linear-in-load tyre: only the curve's own curvature (measured 0.02 / 0.07 / 0.31 %)
    assert worst[("linear", 0.05)] < 5e-4 and worst[("linear", 0.1)] < 1.5e-3 and worst[("linear", 0.2)] < 5e-3
    # degressive tyre: plus lateral load transfer, ~ a_y^2 (measured 0.08 / 0.33 / 1.32 %)
    assert worst[("degressive", 0.05)] < 1.5e-3 and worst[("degressive", 0.1)] < 5e-3
    assert worst[("degressive", 0.2)] < 0.018


def test_transient_is_the_linear_bicycle_ode_plus_wheel_spin_inertia(matched, capsys):
    """Step and 0.5 Hz sine at 0.1 g against the linear single-track ODE (with the same lag).

    The gap (0.4-0.7 %) is the double track's wheel spin inertia: yawing spins the outer
    wheels up and the inner down, which adds 4 I_w (T/2)^2 / R_w^2 (1.5-1.9 % of I_z) to
    the yaw inertia. Given to the bicycle, the gap closes to < 0.1 %.
    """
    lines = ["", "transient at 0.1 g vs the linear bicycle ODE, max |dr| / peak r (%):"]
    worst, worst_di = 0.0, 0.0
    for vid in SETS:
        p = matched[vid]
        v = cr.plant_vehicle(p)
        bp = bicycle_params(v)
        d_iz = 4.0 * p.I_y_w * ((p.T_f / 2) ** 2 + (p.T_r / 2) ** 2) / 2.0 / p.R_w ** 2
        bp_di = dataclasses.replace(bp, yaw_inertia_kgm2=bp.yaw_inertia_kgm2 + d_iz)
        plant = _make(v)
        for speed in SPEEDS:
            steer = 0.1 * cr.G * bp.wheelbase_m / speed ** 2
            for name, schedule, t_end in (("step", _step(steer), 2.5), ("sine", _sine(steer), 3.2)):
                ours = cr.run_plant(plant, schedule, speed, t_end)
                e = _max_rel(cr.bicycle_run(bp, speed, schedule, t_end), ours, "yaw_rate_radps")
                e_di = _max_rel(cr.bicycle_run(bp_di, speed, schedule, t_end), ours, "yaw_rate_radps")
                worst, worst_di = max(worst, e), max(worst_di, e_di)
                lines.append(f"  set {vid} V={speed:.0f} {name}: {100 * e:.3f}; with I_z + {d_iz:.1f} kg m^2: "
                             f"{100 * e_di:.3f}")
    with capsys.disabled():
        print("\n".join(lines))
    assert worst < 0.010  # measured 0.72 %
    assert worst_di < 0.0015  # measured 0.084 %
