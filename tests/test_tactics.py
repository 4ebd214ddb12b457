"""Overtaking decisions: gap acceptance and the lane-change decision, then in SUMO."""

import math
from pathlib import Path

import pytest

from predcomp.sim.sumo_bridge import EgoObservation, Neighbour
from predcomp.sim.tactics import LEFT, RIGHT, STAY, OvertakePolicy, decide, gap_is_safe

POLICY = OvertakePolicy()
NONE = Neighbour()


def observation(lane_index=0, lane_count=3, **neighbours) -> EgoObservation:
    return EgoObservation(
        time_s=0.0, front_bumper_x_m=0.0, front_bumper_y_m=0.0, angle_nav_deg=90.0,
        yaw_rad=0.0, speed_mps=30.0, edge_id="e", lane_id=f"e_{lane_index}",
        lane_index=lane_index, lane_count=lane_count, lane_pos_m=0.0, lateral_offset_m=0.0,
        on_road=True, push_error_m=0.0, **neighbours)


def test_gap_acceptance_is_the_time_gap_rule():
    # 5 m + 1 s x 30 m/s + (30 - 20) m/s x 3 s = 65 m
    assert gap_is_safe(65.0, 30.0, 20.0, POLICY)
    assert not gap_is_safe(64.0, 30.0, 20.0, POLICY)
    assert gap_is_safe(math.inf, 30.0, math.nan, POLICY)
    # an empty slot's speed counts as the other vehicle's: no closing term
    assert gap_is_safe(35.0, 30.0, math.nan, POLICY)


def test_slow_leader_and_free_left_lane_means_overtake():
    obs = observation(leader=Neighbour("truck", 40.0, 22.0))
    assert decide(obs, 30.0, 30.0, 0, POLICY) == LEFT


def test_no_overtake_without_a_left_lane_or_with_a_closing_follower():
    slow = Neighbour("truck", 40.0, 22.0)
    assert decide(observation(lane_index=2, leader=slow), 30.0, 30.0, 0, POLICY) == STAY
    fast_behind = Neighbour("car", 20.0, 40.0)  # 20 m behind, 10 m/s faster
    assert decide(observation(leader=slow, left_follower=fast_behind), 30.0, 30.0, 0, POLICY) == STAY


def test_leader_at_cruise_speed_is_followed_not_overtaken():
    obs = observation(leader=Neighbour("car", 40.0, 29.0))
    assert decide(obs, 30.0, 30.0, 0, POLICY) == STAY


def test_back_to_the_home_lane_once_the_right_lane_is_clear():
    assert decide(observation(lane_index=1), 30.0, 30.0, 0, POLICY) == RIGHT
    still_slow = Neighbour("truck", 30.0, 22.0)
    assert decide(observation(lane_index=1, right_leader=still_slow), 30.0, 30.0, 0, POLICY) == STAY
    assert decide(observation(lane_index=1), 30.0, 30.0, 1, POLICY) == STAY


@pytest.mark.sumo
def test_ego_overtakes_a_slow_truck_in_sumo(tmp_path):
    from dataclasses import replace

    from predcomp.scenario import load_scenario
    from predcomp.sim.driver import make_driver
    from predcomp.sim.session import EGO_ID, EgoSession
    from predcomp.sim.sumo_bridge import SumoBridge, SumoOptions

    repo = Path(__file__).resolve().parents[1]
    sc = load_scenario(repo / "scenarios" / "motorway_curve.toml")
    sc = replace(sc, ego=replace(sc.ego, overtake=True, start_lane=0, start_pos_m=100.0))
    driver = make_driver(sc, "mpc")
    with SumoBridge.start(sc.net_file, SumoOptions(step_length_s=0.05, seed=1)) as sim:
        ego = sc.ego
        sim.add_ego(EGO_ID, list(ego.route), 0, ego.start_pos_m, ego.speed_mps,
                    driver.vehicle.length_m, driver.vehicle.width_m)
        sim.push_ego(*driver.front_bumper_pose())
        api = sim.raw_api
        api.route.add("truck_route", list(ego.route))
        api.vehicle.add("truck", "truck_route", depart="now", departLane="0", departPos="180",
                        departSpeed="20")
        api.vehicle.setMaxSpeed("truck", 20.0)
        api.vehicle.setLaneChangeMode("truck", 0)
        sim.step()
        session = EgoSession(sim, driver)
        for _ in range(500):  # 25 s
            assert session.drive(sim.ego_observation()) is None
            assert session.check(sim.step()) is None
        trace = session.trace()
        truck_pos = api.vehicle.getLanePosition("truck")
        truck_edge = api.vehicle.getRoadID("truck")
        obs = sim.ego_observation()
    # changed left once and back right once, ends ahead of the truck in its home lane
    assert list(trace.loc[trace["lane_change_dir"] != 0, "lane_change_dir"]) == [LEFT, RIGHT]
    assert obs.lane_index == 0 and obs.edge_id == truck_edge and obs.lane_pos_m > truck_pos
    assert session.counters["ego_collisions"] == 0
    assert trace["lat_err_m"].abs().max() < 0.3
