"""Regression tests for the ego's robustness in the batch's traffic contexts.

Each test pins one cause found in the default evaluation (``predcomp batch
scenarios/*.toml``): the braking authority and the leaders that count in car following,
the leader's real deceleration, overtaking only where the left lane goes on, the
forced merge's gap acceptance, cut-ins fitted around a scripted manoeuvre, the cut-in's
fixed target lane, and the MPC at walking speed (see test_mpc_low_speed.py). Pure
parts are checked against hand kinematics; the SUMO runs are short versions of the
batch cells that failed.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from test_tactics import observation  # the one fake SUMO observation of the tests

from predcomp.experiments.contexts import ContextNotApplicable, apply_context, parse_context
from predcomp.scenario import load_scenario, scenario_problems
from predcomp.sim.sumo_bridge import Neighbour
from predcomp.sim.tactics import (
    LEFT,
    RIGHT,
    STAY,
    OvertakePolicy,
    decide,
    following_accel_mps2,
    lane_entries_m,
    lane_entries_now_m,
    leaders_to_follow,
    room_ahead_m,
    safe_following_speed_mps,
)
from predcomp.vehicle.plant import IVX, Plant
from predcomp.vehicle.vehicles import preset

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


# ---------------------------------------------------------------- car following (pure)


def _brake_test(accel_of, dt=0.05, max_decel=8.0, t_end=10.0):
    """Euro NCAP CCRb-like: both at 15 m/s, 40 m bumper gap, leader brakes at 6 m/s^2 from
    t = 2 s to a stop. Ego: exact kinematics with the acceleration ``accel_of(gap, v, vl)``
    held over each step and clipped to [-max_decel, 3]. Returns the smallest gap, m."""
    x_l, v_l, x_e, v_e = 40.0, 15.0, 0.0, 15.0
    gaps = []
    for k in range(int(t_end / dt)):
        t = k * dt
        a_l = -6.0 if t >= 2.0 and v_l > 0 else 0.0
        a_e = min(max(accel_of(x_l - x_e, v_e, v_l), -max_decel), 3.0)
        dt_l = min(dt, v_l / -a_l) if a_l < 0 else dt
        x_l += v_l * dt_l + 0.5 * a_l * dt_l**2
        v_l = max(v_l + a_l * dt_l, 0.0)
        dt_e = min(dt, v_e / -a_e) if a_e < 0 else dt
        x_e += v_e * dt_e + 0.5 * a_e * dt_e**2
        v_e = max(v_e + a_e * dt_e, 0.0)
        gaps.append(x_l - x_e)
    return min(gaps)


def test_speed_target_through_a_1_per_s_pi_is_too_slow_and_the_accel_demand_is_not():
    # The old interface: a speed target at Krauss's safe speed (leader decel assumed
    # 4.5), tracked with a = kp (v_safe - v), kp = 1/s: it ran into the leader.
    old = _brake_test(lambda g, v, vl: 1.0 * (safe_following_speed_mps(g, vl) - v))
    assert old < 0.0
    # The fix: the demand that reaches the safe speed in one step, with the leader's decel.
    new = _brake_test(lambda g, v, vl: following_accel_mps2(g, v, vl, 0.05, leader_decel_mps2=6.0))
    assert new > 2.0  # stops behind it, about the standstill gap away


def test_following_accel_is_deadbeat_on_the_safe_speed():
    v_safe = safe_following_speed_mps(30.0, 10.0, leader_decel_mps2=6.0)
    a = following_accel_mps2(30.0, 20.0, 10.0, 0.05, leader_decel_mps2=6.0)
    assert 20.0 + a * 0.05 == pytest.approx(v_safe)
    # Krauss: at equal speeds and decels the equilibrium gap is v tau + the standstill gap
    assert safe_following_speed_mps(2.5 + 20.0 * 1.0, 20.0) == pytest.approx(20.0)


def test_plant_brakes_at_the_demanded_deceleration_within_its_limit():
    plant = Plant(preset("d_class_sedan"))
    x0 = plant.initial_state(0.0, 0.0, 0.0, 20.0)

    def decel(limit):
        x = x0
        for _ in range(20):  # 1 s
            x = plant.step(x, 0.0, 20.0, 0.05, accel_limit_mps2=limit).state
        return 20.0 - float(x[IVX])

    assert decel(math.inf) == pytest.approx(0.0, abs=0.05)  # cruise: the PI alone
    assert 0.85 * 5.0 < decel(-5.0) < 1.05 * 5.0
    assert decel(-50.0) < 1.05 * preset("d_class_sedan").max_decel_mps2  # the brakes' limit


# ---------------------------------------------------------------- which leaders count (pure)


def test_lane_entries_of_a_planned_path():
    ahead = np.linspace(0.0, 100.0, 101)
    shift = np.where(ahead > 30.0, 3.75, 0.0)  # a step into the left lane at 31 m
    assert lane_entries_m(ahead, shift, 3.75, 0.9) == (31.0, math.inf)
    # a body edge that stays inside the lane (0.8 m + 0.9 m < 1.875 m) enters nothing
    assert lane_entries_m(ahead, np.full(101, -0.8), 3.75, 0.9) == (math.inf, math.inf)


@pytest.mark.parametrize("shift", [0.0, 0.975, 0.9751, -0.975, -0.9751, 2.0, -3.0, 1e-9])
def test_lane_entries_now_is_lane_entries_at_the_current_station(shift):
    # the loop's lane-keeping shortcut: the same answer as the array version at [0]
    for width, half in ((3.75, 0.9), (3.2, 1.0), (2.0, 1.1)):
        assert lane_entries_now_m(shift, width, half) == lane_entries_m(np.zeros(1), np.array([shift]), width, half)
    assert lane_entries_now_m(1.0, 3.75, 0.9) == (0.0, math.inf)  # over the left lane line
    assert lane_entries_now_m(-1.0, 3.75, 0.9) == (math.inf, 0.0)


def test_side_leaders_count_where_the_path_enters_their_lane():
    braking = Neighbour("lead", 30.0, 5.0)
    obs = observation(lane_index=1, right_leader=braking, right_follower=Neighbour("f", 5.0, 30.0))
    assert leaders_to_follow(obs, 20.0, math.inf, math.inf, 4.6) == []
    # DLC back into the right lane 40 m ahead: its leader counts, its rear car does not
    assert leaders_to_follow(obs, 20.0, math.inf, 40.0, 4.6) == [braking]


def test_forced_merge_yields_to_an_unsafe_rear_gap_until_committed():
    rear = Neighbour("main", 8.0, 25.0)  # 8 m behind, 5 m/s faster: not a safe gap
    obs = observation(lane_index=0, left_follower=rear)
    out = leaders_to_follow(obs, 20.0, 100.0, math.inf, 4.6, yield_left_entry_m=100.0)
    assert [n.vehicle_id for n in out] == ["main"] and out[0].gap_m < 0
    # the yield slows the ego below the rear car's speed (it passes)
    assert safe_following_speed_mps(out[0].gap_m, rear.speed_mps) < rear.speed_mps
    # within 2 s of the entry the path is committed: no braking in front of it
    assert leaders_to_follow(obs, 20.0, 30.0, math.inf, 4.6, yield_left_entry_m=30.0) == []
    # a safe rear gap: no yield
    far = observation(lane_index=0, left_follower=Neighbour("main", 60.0, 22.0))
    assert leaders_to_follow(far, 20.0, 100.0, math.inf, 4.6, yield_left_entry_m=100.0) == []


# ---------------------------------------------------------------- overtaking room (pure)


def test_no_overtaking_into_a_lane_that_ends_before_the_manoeuvre():
    policy = OvertakePolicy()
    s = np.arange(0.0, 400.0, 1.0)
    lanes_left = np.where(s < 150.0, 1, 0)  # the left lane ends (an exit) at 150 m
    room = room_ahead_m(s, lanes_left, 20.0, 1)
    assert room == pytest.approx(130.0)
    obs = observation(lane_index=0, lane_count=2, leader=Neighbour("slow", 30.0, 6.0))
    assert policy.overtake_room_m(11.0) > room
    assert decide(obs, 11.0, 11.0, 0, policy, left_room_m=room) == STAY
    assert decide(obs, 11.0, 11.0, 0, policy, left_room_m=math.inf) == LEFT
    # left of home with its lane ending: back right, slow leader in the right lane or not
    back = observation(lane_index=1, lane_count=2, right_leader=Neighbour("slow", 40.0, 6.0))
    assert decide(back, 11.0, 11.0, 0, policy) == STAY
    assert decide(back, 11.0, 11.0, 0, policy, must_return=True) == RIGHT


# ---------------------------------------------------------------- contexts (net files only)


def _context_data(name: str, context: str, seed: int = 1, **top):
    path = SCENARIOS / f"{name}.toml"
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data.update(top)
    sc, problems = scenario_problems(path, data)
    assert sc is not None, problems
    out = apply_context(data, sc, parse_context(context), seed)
    out["seed"] = seed
    return path, out


def test_cut_in_is_not_staged_in_a_lane_the_dlc_enters():
    with pytest.raises(ContextNotApplicable, match="double_lane_change"):
        _context_data("paper_dlc_75kmh", "cut_in")
    # the half DLC's right excursion (0.82 m) keeps the body in its lane: cut in from the right
    _, data = _context_data("paper_dlc_half_75kmh", "cut_in")
    assert data["traffic"]["events"][0]["side"] == "right"
    # lane keeping: unchanged (left when there is a lane on the left)
    _, data = _context_data("motorway_curve", "cut_in")
    assert data["traffic"]["events"][0]["side"] == "left"


def test_lane_end_blend_of_the_onramp_is_one_lane_left():
    from predcomp.road.course import lane_blend_offsets
    from predcomp.sim.driver import course_for

    sc = load_scenario(SCENARIOS / "motorway_onramp.toml")
    course, _ = course_for(sc, sc.ego.vehicle_params)
    blends = lane_blend_offsets(course.lane_path)
    assert len(blends) == 1
    assert blends[0].offset_m == pytest.approx(3.75)
    assert 250.0 < blends[0].start_s_m < blends[0].end_s_m < 520.0  # on the 'merge' edge


# ---------------------------------------------------------------- short SUMO runs of failed cells


def _run(name: str, context: str, controller: str = "mpc", seed: int = 1, **top):
    from predcomp.sim.cosim import run_scenario

    path, data = _context_data(name, context, seed, **top)
    sc, problems = scenario_problems(path, data)
    assert sc is not None, problems
    return run_scenario(sc, controller, seed=seed)


@pytest.mark.sumo
@pytest.mark.parametrize("name", ["constant_radius", "paper_dlc_75kmh"])
def test_braking_leader_is_not_hit(name):
    # batch before the fix: collision at t = 7.4 s (constant radius) / 7.0 s (DLC: the ego
    # was in the left lane when the leader braked and swerved back into it)
    res = _run(name, "lead_brake", duration_s=10.0)
    assert res.outcome.status == "completed", res.outcome.reason
    assert res.metrics["ego_collisions"] == 0
    assert res.metrics["min_gap_m"] > 2.0


@pytest.mark.sumo
def test_stopping_behind_a_leader_keeps_the_qp_convex():
    # batch before the fix: qp_failed (OSQP non_cvx) at t = 9.0 s, ego at 1.5 m/s. The
    # lead_brake context no longer brakes to a stop (issue 14: it parked the ego), so
    # the old braking-and-holding leader (Euro NCAP CCRb) is given as the file's traffic.
    stop = {"context": "events", "events": [{"kind": "lead_brake", "onset_s": 3.0, "gap_m": 40.0,
                                             "decel_mps2": 6.0, "duration_s": 3.0, "after": "hold"}]}
    res = _run("rural_sbend", "scenario", duration_s=12.0, traffic=stop)
    assert res.outcome.status == "completed", res.outcome.reason
    assert (res.trace["qp_status"] == "solved").all()
    assert res.trace["vx_mps"].min() < 2.0  # it did reach walking speed


@pytest.mark.sumo
def test_no_overtaking_onto_the_exit_only_lane():
    # batch before the fix: a lane change left at t = 3.4 s, off the road on the loop at 14.7 s
    res = _run("exit_loop_ramp", "overtake", duration_s=20.0)
    assert res.outcome.status == "completed", res.outcome.reason
    assert res.metrics["lane_changes"] == 0


@pytest.mark.sumo
def test_cut_in_during_the_half_dlc_does_not_crash():
    # batch before the fix: UsageError lane_point pos_m=nan (the cut-in's target lane
    # followed the ego into the left lane and put the car off the road)
    res = _run("paper_dlc_half_75kmh", "cut_in", controller="stanley")
    assert res.outcome.status == "completed", res.outcome.reason


@pytest.mark.sumo
def test_forced_merge_in_dense_traffic_waits_for_a_gap():
    # batch before the fix: collision at t = 19.2 s merging out of the acceleration lane
    res = _run("motorway_onramp", "dense")
    assert res.outcome.status == "completed", res.outcome.reason
    assert res.metrics["ego_collisions"] == 0
