"""A scripted manoeuvre in traffic: the gap rule it waits for, postponing and triggering it,
and the evasive context that triggers it (issue 14, item 2 and 3).

The gap rule is checked against Krauss's safe speed worked by hand,
``v_safe = -b tau + sqrt((b tau)^2 + v_l^2 + 2 b (g - s0))`` with b = 4.5 m/s^2,
tau = 1 s, s0 = 2.5 m (SUMO's passenger defaults). The driver's timing runs without
SUMO on a straight three-lane stretch, with SUMO's view of the ego written by hand.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from predcomp.control.controllers import make_controller
from predcomp.control.mpc import MpcConfig
from predcomp.experiments.contexts import CONTEXTS, ContextNotApplicable, apply_context
from predcomp.road.course import build_course
from predcomp.road.road import ReferencePath
from predcomp.sim.driver import SCRIPTED_PREVIEW_MARGIN_S, EgoDriver
from predcomp.sim.sumo_bridge import EgoObservation, Neighbour
from predcomp.sim.tactics import entry_gaps_ok
from predcomp.vehicle import vehicles
from predcomp.vehicle.bicycle import ModelMismatch

NONE = Neighbour()


def krauss_safe_speed(gap_m: float, leader_mps: float) -> float:
    b, tau, s0 = 4.5, 1.0, 2.5
    return -b * tau + math.sqrt((b * tau) ** 2 + leader_mps**2 + 2 * b * (gap_m - s0))


def test_entry_gap_rule_by_hand():
    assert entry_gaps_ok(NONE, NONE, 20.0, 2.0)  # an empty lane
    # equal speeds: the follower needs s0 + tau v = 22.5 m (there v_safe is exactly its speed)
    assert krauss_safe_speed(22.5, 20.0) == pytest.approx(20.0)
    assert not entry_gaps_ok(NONE, Neighbour("f", 22.4, 20.0), 20.0, 0.0)
    assert entry_gaps_ok(NONE, Neighbour("f", 22.6, 20.0), 20.0, 0.0)
    # a follower 5 m/s faster, 40 m back: v_safe 23.03, so 1.97 m/s^2 over tau -> safe now ...
    assert krauss_safe_speed(40.0, 20.0) == pytest.approx(23.027, abs=1e-3)
    assert entry_gaps_ok(NONE, Neighbour("f", 40.0, 25.0), 20.0, 0.0)
    # ... but entering 3 s from now it has closed to 25 m < 2.5 + 25 m
    assert not entry_gaps_ok(NONE, Neighbour("f", 40.0, 25.0), 20.0, 3.0)
    # the ego behind a 10 m/s leader: at 30 m v_safe = 14.68, braking 5.3 > 4 m/s^2; at 60 m 20.75
    assert krauss_safe_speed(30.0, 10.0) == pytest.approx(14.677, abs=1e-3)
    assert not entry_gaps_ok(Neighbour("l", 30.0, 10.0), NONE, 20.0, 0.0)
    assert entry_gaps_ok(Neighbour("l", 60.0, 10.0), NONE, 20.0, 0.0)


def straight_lane(length_m: float = 600.0) -> ReferencePath:
    s = np.linspace(0.0, length_m, int(length_m / 0.5) + 1)
    z = np.zeros_like(s)
    path = ReferencePath.from_curve(s, s, z, z, z, lane_width_m=3.5)
    return dataclasses.replace(path, lane_index=np.ones(s.size, dtype=int))  # the middle one of three


def driver_for(maneuver: str, start_m: float, gap_acceptance: str, trigger_ttc_s: float | None = None):
    veh = vehicles.preset("d_class_sedan")
    cfg = MpcConfig()
    stack = make_controller("mpc", vehicles.bicycle_params(veh), ModelMismatch(), cfg)
    course = build_course(straight_lane(), maneuver, start_m, length_m=40.0, offset_m=3.5)
    d = EgoDriver(course, veh, stack, 1.0, cfg.dt_s, 20.0, 0.0, cfg.horizon_steps,
                  gap_acceptance=gap_acceptance, trigger_ttc_s=trigger_ttc_s)
    d.lanes_left = np.ones(course.lane_path.s_m.size, dtype=int)
    return d


def obs(**slots) -> EgoObservation:
    return EgoObservation(time_s=0.0, front_bumper_x_m=0.0, front_bumper_y_m=0.0, angle_nav_deg=90.0,
                          yaw_rad=0.0, speed_mps=20.0, edge_id="e", lane_id="e_1", lane_index=1,
                          lane_count=3, lane_pos_m=0.0, lateral_offset_m=0.0, on_road=True, push_error_m=0.0,
                          **slots)


BLOCKED = dict(left_follower=Neighbour("f", 5.0, 20.0))  # someone right beside-behind on the left


def test_unsafe_gaps_postpone_the_lane_change_and_it_starts_a_preview_ahead_once_safe():
    d = driver_for("lane_change", 100.0, "wait")
    original = d.course
    d.consider_scripted(obs(**BLOCKED))  # 100 m ahead: beyond the preview, not looked at yet
    assert d.course is original
    preview_m = 20.0 * (d.horizon_steps * d.dt_s + SCRIPTED_PREVIEW_MARGIN_S)
    d.s_m = 100.0 - preview_m + 1.0
    d.consider_scripted(obs(**BLOCKED))
    assert d.course.scripted is None and not d.maneuver_started
    np.testing.assert_array_equal(d.course.path.y_m, 0.0)  # the lane centre only
    d.time_s = 1.5
    d.consider_scripted(obs(**BLOCKED))  # still blocked: keeps waiting
    assert d.course.scripted is None
    d.time_s, d.s_m = 2.0, 80.0
    d.consider_scripted(obs())  # free: it starts a preview ahead of the ego
    assert d.maneuver_started and d.maneuver_wait_s == pytest.approx(2.0)
    assert d.course.scripted.start_s_m == pytest.approx(80.0 + preview_m)
    assert d.course.maneuver_start_base_s_m == pytest.approx(80.0 + preview_m)
    before = d.course.path.s_m <= 80.0 + preview_m
    np.testing.assert_array_equal(d.course.path.y_m[before], 0.0)  # the path behind it unchanged
    assert d.course.path.y_m[-1] == pytest.approx(3.5)
    d.time_s, d.s_m = 2.5, 85.0
    d.consider_scripted(obs(**BLOCKED))  # blocked again before it started: out again
    assert d.course.scripted is None and not d.maneuver_started
    d.time_s = 3.0
    d.consider_scripted(obs())
    assert d.maneuver_started and d.maneuver_wait_s == pytest.approx(3.0)  # from the first postponement


def test_safe_gaps_and_forced_manoeuvres_keep_the_scripted_course():
    for acceptance, view in (("wait", obs()), ("forced", obs(**BLOCKED))):
        d = driver_for("double_lane_change", 100.0, acceptance)
        original = d.course
        for s in np.arange(0.0, 100.0, 1.0):
            d.s_m = float(s)
            d.consider_scripted(view)
        assert d.course is original and d.maneuver_wait_s == 0.0 and d.maneuver_started


def test_without_then_with_scripted_gives_the_same_path():
    d = driver_for("double_lane_change", 100.0, "wait")
    c = d.course
    back = c.without_scripted().with_scripted(c.scripted, 100.0)
    np.testing.assert_array_equal(back.path.x_m, c.path.x_m)
    np.testing.assert_array_equal(back.path.y_m, c.path.y_m)
    np.testing.assert_array_equal(back.path.s_m, c.path.s_m)


def test_ttc_trigger_starts_the_swerve_and_the_obstacle_is_not_followed_meanwhile():
    d = driver_for("lane_change", 50.0, "forced", trigger_ttc_s=2.5)
    assert d.course.scripted is None and d.maneuver_started is False
    assert d.evading(0.0)  # armed, and a lane change fits here: the obstacle is not followed
    d.consider_scripted(obs(leader=Neighbour("l", 60.0, 0.0)))  # TTC 3.0 s
    assert d.course.scripted is None
    d.s_m, d.time_s = 10.0, 0.5
    d.consider_scripted(obs(leader=Neighbour("l", 49.0, 0.0)))  # TTC 2.45 s
    assert d.maneuver_started and d.maneuver_wait_s == 0.0
    assert d.course.scripted.start_s_m == pytest.approx(10.0 + 20.0 * d.dt_s)
    assert d.evading(20.0) and not d.evading(d.course.scripted.end_s_m + 1.0)


def test_evasive_context_builds_a_forced_ttc_triggered_swerve():
    import tomllib
    from pathlib import Path

    from predcomp.scenario import load_scenario, scenario_problems

    root = Path(__file__).resolve().parents[1] / "scenarios"
    ctx = (CONTEXTS["evasive"],)
    for name, maneuver in (("motorway_curve", "lane_change"), ("paper_dlc_75kmh", "double_lane_change"),
                           ("paper_dlc_half_75kmh", "lane_change")):  # a half DLC does not clear a car
        path = root / f"{name}.toml"
        sc = load_scenario(path)
        data = apply_context(tomllib.loads(path.read_text()), sc, ctx, seed=1)
        ref = data["reference"]
        assert ref["trigger_ttc_s"] == 2.5 and ref["gap_acceptance"] == "forced"
        assert ref.get("maneuver", sc.reference.maneuver) == maneuver
        assert data["traffic"]["events"][0]["kind"] == "lead_brake"
        built, problems = scenario_problems(path, data)
        assert built is not None and not problems, problems
        assert built.reference.trigger_ttc_s == 2.5 and built.reference.gap_acceptance == "forced"
    single = root / "rural_sbend.toml"
    sc = load_scenario(single)
    from predcomp.experiments.contexts import _lanes_of_first_edge

    assert _lanes_of_first_edge(sc) == 1  # no lane to swerve into
    with pytest.raises(ContextNotApplicable, match="evasive"):
        apply_context(tomllib.loads(single.read_text()), sc, ctx, seed=1)
