"""Tests of the traffic context: demand planning (predcomp.sim.demand, pure) and events /
density in real SUMO (predcomp.sim.events, planned by predcomp.sim.traffic).

The SUMO tests run the shipped scenarios in ``scenarios/traffic`` through
`predcomp.sim.cosim.run_scenario` with the "mpc" controller (durations shortened where the
check allows) and look at what SUMO did: the event vehicles' own samples (captured by
wrapping `plan_traffic`), the ego's trace and metrics, and SUMO's vehicle counts.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from predcomp.errors import UsageError
from predcomp.road.road import edge_info, read_net
from predcomp.scenario import TrafficEvent, TrafficSpec, load_scenario
from predcomp.sim import traffic as traffic_mod
from predcomp.sim.demand import DEFAULT_MIX, DemandParams, demand_routes, density_demand
from predcomp.sim.traffic import plan_traffic

REPO = Path(__file__).resolve().parents[1]
SCEN = REPO / "scenarios" / "traffic"
STRAIGHT = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
ONRAMP = REPO / "sumo_nets" / "motorway_onramp" / "motorway_onramp.net.xml"
ROUTE = ("approach", "main", "exit")


def _net(path: Path):
    return edge_info(read_net(path))


def _demand(seed: int, density: float = 1500.0, duration_s: float = 60.0, net=STRAIGHT, route=ROUTE,
            lane: int = 1, pos: float = 250.0):
    return density_demand(_net(net), route, lane, pos, 30.0, 4.8, density, duration_s,
                          np.random.default_rng(seed))


# --------------------------------------------------------------------------------------
# pure planning
# --------------------------------------------------------------------------------------


def test_demand_routes_cover_every_entry_onto_the_ego_road():
    routes = demand_routes(_net(ONRAMP), ("ramp", "merge", "downstream"))
    assert routes == (("ramp", "merge", "downstream"), ("upstream", "merge", "downstream"))
    assert demand_routes(_net(STRAIGHT), ROUTE) == (ROUTE,)


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_prefill_count_matches_density(seed):
    # k = q / v: at 1500 veh/h/lane and the mix's mean desired speed, 3 lanes x 1600 m.
    d = _demand(seed)
    v_mean = DemandParams().mean_desired_speed_mps(36.1111)
    expected = 3 * 1600.0 * 1500.0 / 3600.0 / v_mean
    assert d.expected_prefilled == pytest.approx(expected, rel=1e-3)
    # the clear zone around the ego removes about one vehicle; headways are random
    assert abs(d.prefilled - expected) < 0.2 * expected


def test_inflow_rate_matches_density():
    d = _demand(7, density=1200.0, duration_s=1800.0)
    inflow = [v for v in d.vehicles if v.vehicle_id.startswith("in.")]
    expected = 1200.0 * 3 * 0.5  # veh/h/lane x lanes x h
    assert abs(len(inflow) - expected) < 0.08 * expected
    headways = np.diff(sorted(v.depart_s for v in inflow if v.lane_index == 0))
    assert headways.min() >= DemandParams().min_headway_s - 1e-3  # the shifted exponential's shift


def test_vehicle_mix_shares():
    d = _demand(11, density=2000.0, duration_s=3600.0)
    types = [v.type_id for v in d.vehicles]
    for vt in DEFAULT_MIX:
        share = types.count(vt.type_id) / len(types)
        assert share == pytest.approx(vt.share, abs=0.015)


def _fronts_on_approach(d, lane: int) -> list[float]:
    return sorted(float(v.depart_pos) for v in d.vehicles
                  if v.depart_s == 0.0 and v.edge_id == "approach" and v.lane_index == lane)


@pytest.mark.parametrize("seed", range(1, 9))
def test_leader_and_follower_start_at_1_to_3_s_headway(seed):
    # Ego front at 250 m in lane 1, 30 m/s, 4.8 m long; DemandParams.lead_headway_s = (1, 3).
    d = _demand(seed, density=1500.0)
    types = {t.type_id: t for t in DEFAULT_MIX}
    by_front = {float(v.depart_pos): v for v in d.vehicles if v.depart_s == 0.0
                and v.edge_id == "approach" and v.lane_index == 1}
    fronts = _fronts_on_approach(d, 1)
    ahead = [f for f in fronts if f > 250.0]
    behind = [f for f in fronts if f < 250.0]
    lead_gap_s = (ahead[0] - types[by_front[ahead[0]].type_id].length_m - 250.0) / 30.0
    rear_gap_s = (250.0 - 4.8 - behind[-1]) / 30.0
    assert 1.0 - 1e-3 <= lead_gap_s <= 3.0 + 1e-3
    assert 1.0 - 1e-3 <= rear_gap_s <= 3.0 + 1e-3


def test_nobody_overlaps_the_ego_in_the_other_lanes():
    p = DemandParams()
    for seed in range(1, 6):
        d = _demand(seed, density=2500.0)
        for v in d.vehicles:
            if v.depart_s == 0.0 and v.edge_id == "approach" and v.lane_index != 1:
                d_front = float(v.depart_pos) - 250.0
                length = next(t.length_m for t in DEFAULT_MIX if t.type_id == v.type_id)
                assert not -(4.8 + p.side_clear_m) < d_front < length + p.side_clear_m, v


def test_vehicles_beside_and_behind_the_ego_in_the_neighbour_lanes():
    # Within one 1500 veh/h/lane space headway (about 72 m at 30 m/s x 0.9) behind the ego's
    # front, lanes 0 and 2 hold somebody in most seeds: the clear zone no longer empties them.
    hits = 0
    for seed in range(1, 11):
        d = density_demand(_net(STRAIGHT), ROUTE, 1, 250.0, 30.0, 4.8, 1500.0, 60.0,
                           np.random.default_rng(seed), flow_speed_ratio=0.9)
        for lane in (0, 2):
            hits += any(250.0 - 72.0 < f < 250.0 + 10.0 for f in _fronts_on_approach(d, lane))
    assert hits >= 12  # of 20 lane-seeds; P(no front in 72 m) ~ e^-1 per lane


def test_flow_speed_ratio_sets_slower_right_lanes_around_the_egos_speed():
    # Ego lane 1 at 30 m/s, ratio 0.9: the cars' mean desired speed is 27 m/s there,
    # 8 % of that less in lane 0 and more in lane 2; trucks keep their 25 m/s limiter.
    d = density_demand(_net(STRAIGHT), ROUTE, 1, 250.0, 30.0, 4.8, 2000.0, 600.0,
                       np.random.default_rng(4), flow_speed_ratio=0.9)
    p = DemandParams()
    for lane, factor in ((0, 1 - p.lane_speed_step), (1, 1.0), (2, 1 + p.lane_speed_step)):
        cars = np.array([v.desired_speed_mps for v in d.vehicles if v.type_id == "car" and v.lane_index == lane])
        assert cars.mean() == pytest.approx(27.0 * factor, rel=0.015)
        assert cars.std() / cars.mean() == pytest.approx(0.1, abs=0.015)  # CAR.speed_factor_sd
    trucks = [v.desired_speed_mps for v in d.vehicles if v.type_id == "truck"]
    assert max(trucks) <= 25.0 and min(trucks) < 25.0


def test_without_a_flow_speed_ratio_vehicles_aim_for_the_lane_limit():
    assert all(v.desired_speed_mps is None for v in _demand(2).vehicles)


def test_bad_flow_speed_ratio_is_a_usage_error():
    with pytest.raises(UsageError, match="flow_speed_ratio must be > 0"):
        density_demand(_net(STRAIGHT), ROUTE, 1, 250.0, 30.0, 4.8, 1500.0, 60.0,
                       np.random.default_rng(1), flow_speed_ratio=0.0)


def test_desired_speeds_become_vtype_max_speeds(tmp_path):
    sc = load_scenario(SCEN / "motorway_dense.toml")
    sc = dataclasses.replace(sc, traffic=dataclasses.replace(sc.traffic, flow_speed_ratio=0.9))
    plan = plan_traffic(sc, tmp_path, seed=3)
    import xml.etree.ElementTree as ET

    root = ET.parse(plan.route_files[0]).getroot()
    vtypes = {t.get("id"): t for t in root.iter("vType")}
    for veh in root.iter("vehicle"):
        vt = vtypes[veh.get("type")]
        base, speed = veh.get("type").split("@")
        assert float(vt.get("maxSpeed")) == pytest.approx(float(speed))
        assert vt.get("speedFactor") == "1" and vt.get("vClass") == vtypes[base].get("vClass")
    assert plan.demand.vehicles[0].desired_speed_mps is not None


def test_lanes_that_end_are_not_prefilled():
    d = _demand(1, net=ONRAMP, route=("ramp", "merge", "downstream"), lane=0, pos=60.0)
    on_merge = {v.lane_index for v in d.vehicles if v.edge_id == "merge"}
    assert on_merge == {1, 2}  # merge lane 0 is the acceleration lane (no connection onward)
    assert {e for e, _ in d.inflow_lanes} == {"ramp", "upstream"}


def test_same_seed_same_demand_other_seed_other_demand():
    assert _demand(5) == _demand(5)
    assert _demand(5).vehicles != _demand(6).vehicles


def test_plan_writes_only_into_workdir(tmp_path):
    sc = load_scenario(SCEN / "motorway_dense.toml")
    before = sorted(p.name for p in SCEN.parent.rglob("*"))
    work = tmp_path / "work"
    plan = plan_traffic(sc, work, seed=3)
    assert plan.route_files and all(f.parent == work for f in plan.route_files)
    assert sorted(p.name for p in work.iterdir()) == ["traffic.rou.xml"]
    assert sorted(p.name for p in SCEN.parent.rglob("*")) == before
    text = plan.route_files[0].read_text()
    assert 'speedFactor="normc(1.0,0.1,0.2,2.0)"' in text and 'vClass="truck"' in text


def test_free_flow_is_an_empty_plan(tmp_path):
    sc = dataclasses.replace(load_scenario(SCEN / "lead_brake.toml"),
                             traffic=TrafficSpec("none", 0.0, ()))
    plan = plan_traffic(sc, tmp_path, seed=1)
    assert plan.route_files == () and plan.events == [] and list(tmp_path.iterdir()) == []


def test_cut_in_without_side_lane_is_a_usage_error(tmp_path):
    sc = load_scenario(SCEN / "cut_in.toml")
    sc = dataclasses.replace(sc, ego=dataclasses.replace(sc.ego, start_lane=2))  # left-most lane
    with pytest.raises(UsageError, match="no lane left"):
        plan_traffic(sc, tmp_path, seed=1)


# --------------------------------------------------------------------------------------
# real SUMO
# --------------------------------------------------------------------------------------


@pytest.fixture
def captured(monkeypatch):
    """Run scenarios and keep the TrafficPlan each run used."""
    plans = []
    original = traffic_mod.plan_traffic

    def wrapper(*args, **kwargs):
        plan = original(*args, **kwargs)
        plans.append(plan)
        return plan

    monkeypatch.setattr(traffic_mod, "plan_traffic", wrapper)
    return plans


def _run(sc, seed=None):
    from predcomp.sim.cosim import run_scenario

    return run_scenario(sc, "mpc", seed=seed)


@pytest.mark.sumo
def test_lead_brake_leader_really_decelerates_and_ego_slows(captured):
    sc = load_scenario(SCEN / "lead_brake.toml")
    ev = sc.traffic.events[0]
    result = _run(sc)
    lead = captured[0].events[0]
    s = lead.samples
    t = np.array([x.time_s for x in s])
    v = np.array([x.speed_mps for x in s])
    before = v[t < ev.onset_s - 0.1]
    assert np.allclose(before, sc.ego.speed_mps, atol=0.05)  # held the ego's speed
    braking = (t > ev.onset_s + 0.1) & (t < ev.onset_s + ev.duration_s - 0.1)
    decel = -np.polyfit(t[braking], v[braking], 1)[0]
    assert decel == pytest.approx(ev.decel_mps2, rel=0.02)
    assert lead.record["achieved_decel_mps2"] == pytest.approx(ev.decel_mps2, rel=0.02)
    # after = "hold": keeps the reached speed
    v_end = sc.ego.speed_mps - ev.decel_mps2 * ev.duration_s
    after = v[t > ev.onset_s + ev.duration_s + 0.2]
    if after.size:
        assert np.allclose(after, v_end, atol=0.05)
    # the gap at insertion is gap_m minus SUMO's one-step lag of the ego (at most one step of travel)
    assert lead.record["start_gap_m"] == pytest.approx(ev.gap_m, abs=sc.ego.speed_mps * sc.control_period_s + 0.1)
    # the ego saw the leader and slowed down
    tr = result.trace
    assert tr["lead_gap_m"].notna().any()
    assert tr.loc[tr["time_s"] > ev.onset_s, "vx_mps"].min() < sc.ego.speed_mps - 3.0


@pytest.mark.sumo
def test_lead_brake_ego_does_not_collide():
    sc = load_scenario(SCEN / "lead_brake.toml")
    result = _run(sc)
    assert result.metrics["ego_collisions"] == 0
    assert result.metrics["min_gap_m"] > 0.0
    assert result.outcome.status == "completed"


@pytest.mark.sumo
def test_cut_in_ends_in_ego_lane_ahead(captured):
    sc = load_scenario(SCEN / "cut_in.toml")
    ev = sc.traffic.events[0]
    result = _run(sc)
    cut = captured[0].events[0]
    rec = cut.record
    assert rec["start_gap_m"] < 0.0  # started behind / alongside the ego
    s = cut.samples
    before = [x for x in s if x.time_s < ev.onset_s - 1e-6]
    assert all(x.lane_index == x.ego_lane_index + 1 for x in before)  # in the left lane
    assert all(x.speed_mps > x.ego_speed_mps + 0.5 * ev.speed_delta_mps for x in before)  # faster
    assert rec["end_in_ego_lane"] == 1.0
    assert rec["end_gap_m"] == pytest.approx(ev.gap_m, abs=1.0)
    assert rec["end_s"] == pytest.approx(ev.onset_s + ev.duration_s, abs=0.11)
    # it stays in the ego's lane, ahead, to the end of the run
    after = [x for x in s if x.time_s > rec["end_s"]]
    assert after and all(x.lane_index == x.ego_lane_index and x.gap_m > 0 for x in after)
    assert result.metrics["ego_collisions"] == 0 and result.metrics["min_gap_m"] > 0.0
    tr = result.trace
    assert tr.loc[tr["time_s"] > rec["end_s"], "lead_gap_m"].notna().all()  # the ego sees it as leader


@pytest.mark.sumo
def test_density_traffic_in_sumo_matches_flow(captured):
    sc = load_scenario(SCEN / "motorway_dense.toml")
    sc = dataclasses.replace(sc, duration_s=8.0)
    counts = {}

    def probe(plan):
        orig = plan.on_step

        def on_step(sim, obs):
            orig(sim, obs)
            t = round(obs.time_s, 2)
            if t in (0.1, 6.0):
                api = sim.raw_api
                ids = [i for i in api.vehicle.getIDList() if i != "ego" and api.vehicle.getRoadID(i) in ROUTE]
                counts[t] = (len(ids), float(np.mean([api.vehicle.getSpeed(i) for i in ids])))
        plan.on_step = on_step
        return plan

    original = traffic_mod.plan_traffic
    traffic_mod.plan_traffic = lambda *a, **k: probe(original(*a, **k))
    try:
        result = _run(sc)
    finally:
        traffic_mod.plan_traffic = original
    demand = captured[0].demand if captured else None
    assert result.outcome.status == "completed", result.outcome
    plan_prefilled = sum(1 for v in demand.vehicles if v.depart_s == 0.0) if demand else None
    n0, _ = counts[0.1]
    assert n0 == plan_prefilled  # every pre-placed vehicle got on the road at t = 0
    # fundamental relation q = k * v_s (Wardrop 1952) with SUMO's own speeds at t = 6 s
    n, v_s = counts[6.0]
    k = n / (3 * 1600.0)  # veh/m/lane on the whole route
    q_vphpl = k * v_s * 3600.0
    assert q_vphpl == pytest.approx(sc.traffic.density_vphpl, rel=0.25)
    assert result.metrics["ego_collisions"] == 0 and result.metrics["teleports"] == 0


@pytest.mark.sumo
def test_same_seed_same_trace_other_seed_other_traffic():
    from predcomp.sim.records import TIMING_COLUMNS

    sc = dataclasses.replace(load_scenario(SCEN / "motorway_dense.toml"), duration_s=6.0)
    a, b, c = _run(sc, seed=3), _run(sc, seed=3), _run(sc, seed=4)
    cols = [col for col in a.trace.columns if col not in TIMING_COLUMNS]
    assert a.trace[cols].equals(b.trace[cols])
    gaps_a, gaps_c = a.trace["lead_gap_m"].to_numpy(), c.trace["lead_gap_m"].to_numpy()
    assert not np.array_equal(gaps_a, gaps_c, equal_nan=True)


@pytest.mark.sumo
def test_density_and_event_compose(captured):
    sc = load_scenario(SCEN / "motorway_dense.toml")
    ev = TrafficEvent("lead_brake", onset_s=2.0, gap_m=45.0, decel_mps2=3.0, duration_s=2.0, side="left")
    spec = TrafficSpec("density", sc.traffic.density_vphpl, (ev,))
    sc = dataclasses.replace(sc, traffic=spec, duration_s=6.0)
    result = _run(sc)
    plan = captured[0]
    assert plan.demand is not None and plan.demand.prefilled > 20
    lead = plan.events[0]
    assert lead.record["achieved_decel_mps2"] == pytest.approx(3.0, rel=0.02)
    assert math.isfinite(lead.record["onset_gap_m"]) and lead.record["onset_gap_m"] > 30.0
    assert result.metrics["teleports"] == 0
