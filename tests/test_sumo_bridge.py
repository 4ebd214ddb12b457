"""Tests of predcomp.sim.sumo_bridge against real SUMO (libsumo and TraCI from the wheels).

The nets are built here with netconvert: a straight 2 km road of two 1 km edges
(``e0``, ``e1``), three 3.75 m lanes, heading east. netconvert puts the lanes of a
one-way edge to the right of the node line (y = 0), so lane i has its centre at
y = -(3 - i - 0.5) * 3.75 (lane 0 = rightmost = y -9.375, lane 1 = -5.625, lane 2 = -1.875).
Background vehicles that must sit still use stops, so their front bumpers are exactly
where the file says and every gap can be computed by hand.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from predcomp.errors import SumoError, UsageError
from predcomp.road.nets import find_netconvert
from predcomp.sim.sumo_bridge import (
    INVALID_DOUBLE_VALUE,
    SumoBridge,
    SumoOptions,
    cg_from_front_bumper,
    classify_neighbours,
    front_bumper_from_cg,
    nav_deg_to_yaw,
    yaw_to_nav_deg,
)

LANE_W = 3.75
LANE_Y = {0: -2.5 * LANE_W, 1: -1.5 * LANE_W, 2: -0.5 * LANE_W}  # lane centres, m
EGO_LEN, EGO_W = 4.6, 1.8
DT = 0.05


# --------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------


def _netconvert() -> str:
    """netconvert from the eclipse-sumo wheel (a dependency): missing, it fails loudly."""
    return str(find_netconvert())


@pytest.fixture(scope="module")
def net_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("straight")
    (d / "n.nod.xml").write_text(
        '<nodes><node id="n0" x="0" y="0"/><node id="n1" x="1000" y="0"/>'
        '<node id="n2" x="2000" y="0"/></nodes>'
    )
    (d / "n.edg.xml").write_text(
        "<edges>"
        f'<edge id="e0" from="n0" to="n1" numLanes="3" speed="33.33" width="{LANE_W}"/>'
        f'<edge id="e1" from="n1" to="n2" numLanes="3" speed="33.33" width="{LANE_W}"/>'
        "</edges>"
    )
    env = dict(os.environ)
    try:
        import sumo

        env.setdefault("SUMO_HOME", sumo.SUMO_HOME)
    except ImportError:
        pass
    subprocess.run(
        [_netconvert(), "-n", str(d / "n.nod.xml"), "-e", str(d / "n.edg.xml"), "-o", str(d / "straight.net.xml"),
         "--no-turnarounds", "true"],
        check=True, capture_output=True, env=env,
    )  # fmt: skip
    # stationary vehicles: left lane at 300 m, right lane at 200 m, own lane at 400 m
    (d / "still.rou.xml").write_text(
        """<routes>
  <vType id="still" length="5" minGap="2.5" sigma="0"/>
  <route id="r" edges="e0 e1"/>
  <vehicle id="L2" type="still" route="r" depart="0" departLane="2" departPos="300" departSpeed="0">
    <stop lane="e0_2" endPos="300" duration="10000"/></vehicle>
  <vehicle id="R0" type="still" route="r" depart="0" departLane="0" departPos="200" departSpeed="0">
    <stop lane="e0_0" endPos="200" duration="10000"/></vehicle>
  <vehicle id="S1" type="still" route="r" depart="0" departLane="1" departPos="400" departSpeed="0">
    <stop lane="e0_1" endPos="400" duration="10000"/></vehicle>
</routes>"""
    )
    # a constant-speed leader (sigma 0, departs at its max speed, nobody ahead)
    (d / "lead.rou.xml").write_text(
        """<routes>
  <vType id="cruise" length="5" minGap="2.5" sigma="0" maxSpeed="15"/>
  <route id="r" edges="e0 e1"/>
  <vehicle id="LD" type="cruise" route="r" depart="0" departLane="1" departPos="150" departSpeed="15"/>
</routes>"""
    )
    # a fast follower in the left lane
    (d / "fast.rou.xml").write_text(
        """<routes>
  <vType id="fast" length="5" minGap="2.5" sigma="0" maxSpeed="30"/>
  <route id="r" edges="e0 e1"/>
  <vehicle id="F2" type="fast" route="r" depart="0" departLane="2" departPos="200" departSpeed="30"/>
</routes>"""
    )
    # random traffic (default sigma, random lanes and speeds) and a vehicle to adopt
    (d / "flow.rou.xml").write_text(
        """<routes>
  <route id="r" edges="e0 e1"/>
  <flow id="f" route="r" begin="0" end="3600" vehsPerHour="2400" departLane="random" departSpeed="random"/>
  <vehicle id="foreign" route="r" depart="1.0" departLane="0" departSpeed="10"/>
</routes>"""
    )
    return d


@pytest.fixture(scope="module")
def net(net_dir: Path) -> Path:
    return net_dir / "straight.net.xml"


# --------------------------------------------------------------------------------------
# pure helpers (no SUMO)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("yaw_rad", "nav_deg"),
    [(0.0, 90.0), (math.pi / 2, 0.0), (-math.pi / 2, 180.0), (-math.pi, 270.0), (math.pi / 4, 45.0),
     (3 * math.pi / 4, 315.0), (-3 * math.pi / 4, 225.0), (-math.pi / 4, 135.0)],
)  # fmt: skip
def test_yaw_to_nav_known_values(yaw_rad: float, nav_deg: float) -> None:
    # east = 90 deg, north = 0 deg, clockwise (SUMO TraCI docs, vehicle angle)
    assert yaw_to_nav_deg(yaw_rad) == pytest.approx(nav_deg, abs=1e-12)
    back = nav_deg_to_yaw(nav_deg)
    assert math.isclose(math.remainder(back - yaw_rad, 2 * math.pi), 0.0, abs_tol=1e-12)


@given(st.floats(min_value=-20.0, max_value=20.0, allow_nan=False))
def test_angle_round_trip_property(yaw: float) -> None:
    nav = yaw_to_nav_deg(yaw)
    assert 0.0 <= nav < 360.0
    back = nav_deg_to_yaw(nav)
    assert -math.pi <= back < math.pi
    assert abs(math.remainder(back - yaw, 2 * math.pi)) < 1e-9


@given(
    st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(-math.pi, math.pi), st.floats(0.0, 4.0),
)  # fmt: skip
def test_front_bumper_cg_round_trip(x: float, y: float, yaw: float, d: float) -> None:
    fx, fy = front_bumper_from_cg(x, y, yaw, d)
    assert math.hypot(fx - x, fy - y) == pytest.approx(d, abs=1e-9)
    cx, cy = cg_from_front_bumper(fx, fy, yaw, d)
    assert cx == pytest.approx(x, abs=1e-8) and cy == pytest.approx(y, abs=1e-8)


def test_options_validation_lists_every_problem() -> None:
    with pytest.raises(UsageError) as err:
        SumoOptions(step_length_s=0.0, seed=-1, lateral_resolution_m=-0.5, collision_action="explode")
    text = str(err.value)
    for key in ("step_length_s", "seed", "lateral_resolution_m", "collision_action"):
        assert key in text


def test_options_command_line_has_the_deliberate_choices() -> None:
    args = SumoOptions(step_length_s=0.1, seed=7, lateral_resolution_m=None).sumo_args()
    joined = " ".join(args)
    assert "--seed 7" in joined and "--step-length 0.1" in joined
    assert "--collision.action warn" in joined and "--time-to-teleport -1.0" in joined
    assert "--collision.check-junctions true" in joined
    assert "--lateral-resolution" not in joined and "--random" not in joined and "--no-warnings" not in joined
    assert "--lateral-resolution 0.5" in " ".join(SumoOptions().sumo_args())


def test_classify_neighbours_across_an_edge_uses_geometry() -> None:
    # ego on e0 at 995 m in lane 1 heading east; one car on e1 in the left lane 20 m ahead
    # (front bumper), one on e0 in the right lane 10 m behind.
    ego_xy = (995.0, LANE_Y[1])
    others = {
        "a": {0x40: 12.0, 0x42: (1015.0, LANE_Y[2]), 0x44: 5.0, 0x50: "e1", 0x52: 2, 0x56: 15.0},
        "b": {0x40: 8.0, 0x42: (985.0, LANE_Y[0]), 0x44: 4.0, 0x50: "e0", 0x52: 0, 0x56: 985.0},
        "bad": {0x40: INVALID_DOUBLE_VALUE, 0x42: (990.0, LANE_Y[1]), 0x44: 5.0, 0x50: "e0", 0x52: 1, 0x56: 990.0},
    }
    slots = classify_neighbours("e0", 1, 995.0, ego_xy, 0.0, 0.0, EGO_LEN, LANE_W, others)
    assert set(slots) == {"left_leader", "right_follower"}
    assert slots["left_leader"].vehicle_id == "a"
    assert slots["left_leader"].gap_m == pytest.approx(20.0 - 5.0)
    assert slots["right_follower"].vehicle_id == "b"
    assert slots["right_follower"].gap_m == pytest.approx(10.0 - EGO_LEN)
    assert slots["right_follower"].speed_mps == 8.0


# --------------------------------------------------------------------------------------
# SUMO
# --------------------------------------------------------------------------------------


def _lane_change_y(k: int, n: int) -> float:
    """Cosine lane change from lane 1 to lane 2 over n steps (front-bumper y, m)."""
    t = min(max(k / n, 0.0), 1.0)
    return LANE_Y[1] + LANE_W * (1.0 - math.cos(math.pi * t)) / 2.0


def _drive_lane_change(sim: SumoBridge, x0: float, v: float, n: int, *, keep_route: int = 2) -> list[float]:
    """Push a lane change; return |SUMO position - pushed| after every step, m."""
    errs = []
    for k in range(n + 1):
        x = x0 + v * DT * (k + 1)
        y = _lane_change_y(k, n)
        dy = _lane_change_y(k + 1, n) - y
        yaw = math.atan2(dy, v * DT)
        sim.push_ego(x, y, yaw, v, keep_route=keep_route)
        sim.step()
        obs = sim.ego_observation()
        errs.append(math.hypot(obs.front_bumper_x_m - x, obs.front_bumper_y_m - y))
        assert obs.push_error_m == pytest.approx(errs[-1], abs=1e-12)
    return errs


@pytest.mark.sumo
def test_pushed_position_matches_with_sublane(net: Path) -> None:
    with SumoBridge.start(net, SumoOptions(lateral_resolution_m=0.5)) as sim:
        sim.add_ego("ego", ["e0", "e1"], 1, 100.0, 20.0, EGO_LEN, EGO_W)
        sim.push_ego(100.0, LANE_Y[1], 0.0, 20.0)
        rep = sim.step()
        assert rep.ego_present and "ego" in rep.departed_ids
        # straight, then a 3 s lane change to the left, then straight in lane 2
        errs = _drive_lane_change(sim, 100.0, 20.0, 60)
        assert max(errs) < 0.01
        obs = sim.ego_observation()
        assert obs.lane_index == 2 and obs.lane_id == "e0_2" and obs.lane_count == 3
        assert obs.on_road and abs(obs.lateral_offset_m) < 0.01
        assert obs.speed_mps == pytest.approx(20.0)
        # mid lane change: SUMO's lateral offset is the pushed one (lane centre -5.62 in the net file)
        x = obs.front_bumper_x_m + 1.0
        sim.push_ego(x, LANE_Y[2] - 1.5, 0.0, 20.0)
        sim.step()
        obs = sim.ego_observation()
        assert obs.lane_index == 2 and obs.lateral_offset_m == pytest.approx(-1.5, abs=0.01)
        assert obs.push_error_m < 0.01


@pytest.mark.sumo
def test_without_sublane_route_mapping_snaps_to_lane_centre(net: Path) -> None:
    """keepRoute=1 without sublane snaps the ego laterally (DESIGN §4's 1.25 m); keepRoute=2 does not."""
    with SumoBridge.start(net, SumoOptions(lateral_resolution_m=None)) as sim:
        sim.add_ego("ego", ["e0", "e1"], 1, 100.0, 20.0, EGO_LEN, EGO_W)
        sim.push_ego(100.0, LANE_Y[1], 0.0, 20.0)
        sim.step()
        errs_snap = _drive_lane_change(sim, 100.0, 20.0, 60, keep_route=1)
    # the error is the distance to the nearer lane centre: up to half a lane (1.875 m)
    assert max(errs_snap) > 1.25
    assert max(errs_snap) <= LANE_W / 2 + 0.01
    with SumoBridge.start(net, SumoOptions(lateral_resolution_m=None)) as sim:
        sim.add_ego("ego", ["e0", "e1"], 1, 100.0, 20.0, EGO_LEN, EGO_W)
        sim.push_ego(100.0, LANE_Y[1], 0.0, 20.0)
        sim.step()
        errs_exact = _drive_lane_change(sim, 100.0, 20.0, 60, keep_route=2)
    assert max(errs_exact) < 0.01


@pytest.mark.sumo
@pytest.mark.parametrize("sublane", [True, False])
def test_target_lane_traffic_sees_a_straddling_ego_only_with_sublane(net_dir: Path, sublane: bool) -> None:
    # ego at 20 m/s straddling the lane 1/2 border (offset +1.6 m), a 30 m/s car 25 m behind in lane 2
    opts = SumoOptions(lateral_resolution_m=0.5 if sublane else None)
    with SumoBridge.start(net_dir / "straight.net.xml", opts, route_files=[net_dir / "fast.rou.xml"]) as sim:
        sim.step()
        sim.add_ego("ego", ["e0", "e1"], 1, 230.0, 20.0, EGO_LEN, EGO_W)
        for k in range(20):
            sim.push_ego(231.0 + k, LANE_Y[1] + 1.6, 0.0, 20.0)
            sim.step()
        obs = sim.ego_observation()
    assert obs.left_follower.vehicle_id == "F2"
    if sublane:
        assert obs.left_follower.speed_mps < 25.0  # it brakes for the ego
    else:
        assert obs.left_follower.speed_mps == pytest.approx(30.0)  # it does not see the ego


@pytest.mark.sumo
@pytest.mark.parametrize("yaw_deg", [30.0, 120.0, -150.0, -60.0, 0.0, 90.0, 180.0, -90.0])
def test_angle_round_trips_through_sumo(net: Path, yaw_deg: float) -> None:
    with SumoBridge.start(net) as sim:
        sim.add_ego("ego", ["e0", "e1"], 1, 100.0, 0.0, EGO_LEN, EGO_W)
        for _ in range(2):
            sim.push_ego(100.0, LANE_Y[1], math.radians(yaw_deg), 0.0)
            sim.step()
        obs = sim.ego_observation()
    assert obs.angle_nav_deg == pytest.approx(yaw_to_nav_deg(math.radians(yaw_deg)), abs=1e-9)
    assert abs(math.remainder(obs.yaw_rad - math.radians(yaw_deg), 2 * math.pi)) < 1e-9


@pytest.mark.sumo
@pytest.mark.parametrize(
    "bad", [(math.nan, -5.625, 0.0, 20.0), (101.0, math.inf, 0.0, 20.0), (101.0, -5.625, math.nan, 20.0),
            (101.0, -5.625, 0.0, math.nan), (101.0, -5.625, 0.0, -1.0)],
)  # fmt: skip
def test_bad_push_raises_and_leaves_sumo_untouched(net: Path, bad: tuple[float, float, float, float]) -> None:
    with SumoBridge.start(net) as sim:
        sim.add_ego("ego", ["e0", "e1"], 1, 100.0, 20.0, EGO_LEN, EGO_W)
        sim.push_ego(100.0, LANE_Y[1], 0.0, 20.0)
        sim.step()
        before = sim.ego_observation()
        with pytest.raises(SumoError, match="non-finite|negative"):
            sim.push_ego(*bad)
        assert sim.ego_observation() == before
        sim.step()  # SUMO moves the ego on by itself at the last set speed
        after = sim.ego_observation()
    assert math.isfinite(after.front_bumper_x_m) and math.isfinite(after.front_bumper_y_m)
    assert after.front_bumper_x_m == pytest.approx(before.front_bumper_x_m + 20.0 * DT, abs=1e-6)
    assert after.front_bumper_y_m == pytest.approx(before.front_bumper_y_m, abs=1e-9)
    assert after.speed_mps == pytest.approx(20.0)


@pytest.mark.sumo
def test_neighbours_and_leader_gaps_are_exact_for_still_cars(net_dir: Path) -> None:
    with SumoBridge.start(net_dir / "straight.net.xml", route_files=[net_dir / "still.rou.xml"]) as sim:
        sim.step()
        sim.add_ego("ego", ["e0", "e1"], 1, 250.0, 0.0, EGO_LEN, EGO_W)
        for _ in range(3):
            sim.push_ego(250.0, LANE_Y[1], 0.0, 0.0)
            sim.step()
        obs = sim.ego_observation()
    # gaps: leader rear - ego front; ego rear - follower front (all front bumpers by hand)
    assert obs.leader.vehicle_id == "S1" and obs.leader.gap_m == pytest.approx(400.0 - 5.0 - 250.0, abs=1e-6)
    assert obs.left_leader.vehicle_id == "L2" and obs.left_leader.gap_m == pytest.approx(300.0 - 5.0 - 250.0, abs=1e-6)
    assert obs.right_follower.vehicle_id == "R0"
    assert obs.right_follower.gap_m == pytest.approx(250.0 - EGO_LEN - 200.0, abs=1e-6)
    assert obs.leader.speed_mps == 0.0 and obs.left_leader.speed_mps == 0.0
    assert not obs.follower.present and not obs.left_follower.present and not obs.right_leader.present
    assert math.isinf(obs.follower.gap_m) and math.isnan(obs.follower.speed_mps)


@pytest.mark.sumo
def test_moving_leader_speed_and_gap_rate(net_dir: Path) -> None:
    v_ego = 20.0
    with SumoBridge.start(net_dir / "straight.net.xml", route_files=[net_dir / "lead.rou.xml"]) as sim:
        sim.step()
        sim.add_ego("ego", ["e0", "e1"], 1, 100.0, v_ego, EGO_LEN, EGO_W)
        gaps, times = [], []
        for k in range(40):
            sim.push_ego(100.0 + v_ego * DT * k, LANE_Y[1], 0.0, v_ego)
            sim.step()
            obs = sim.ego_observation()
            assert obs.leader.vehicle_id == "LD"
            assert obs.leader.speed_mps == pytest.approx(15.0)
            gaps.append(obs.leader.gap_m)
            times.append(obs.time_s)
        # closing speed: d(gap)/dt = v_leader - v_ego = -5 m/s
        rate = (gaps[-1] - gaps[1]) / (times[-1] - times[1])
        assert rate == pytest.approx(15.0 - v_ego, abs=0.01)
        # follow speed: below own speed when closing, and SUMO's Krauss model agrees with
        # the continuous Krauss safe speed (Krauss 1998: vs = -tau b + sqrt((tau b)^2 + vl^2 + 2 b g),
        # tau = 1 s, b = 4.5 m/s^2 SUMO defaults) to within one step of braking (b * dt)
        gap = obs.leader.gap_m
        assert sim.follow_speed(v_ego, gap, 15.0, 4.5) < v_ego
        b, tau, min_gap = 4.5, 1.0, 2.5
        for v_lead, g in ((0.0, 20.0), (10.0, 20.0), (20.0, 50.0)):
            vs = -tau * b + math.sqrt((tau * b) ** 2 + v_lead**2 + 2 * b * g)
            assert sim.follow_speed(vs, g + min_gap, v_lead, b) == pytest.approx(vs, abs=b * DT)
        # stopped leader at exactly the standstill gap: SUMO wants (almost) zero speed
        assert sim.follow_speed(0.5, min_gap + 0.01, 0.0, 4.5) < 0.1


@pytest.mark.sumo
def test_collision_with_the_ego_is_counted_once(net_dir: Path) -> None:
    with SumoBridge.start(net_dir / "straight.net.xml", route_files=[net_dir / "still.rou.xml"]) as sim:
        sim.step()
        sim.add_ego("ego", ["e0", "e1"], 1, 390.0, 0.0, EGO_LEN, EGO_W)
        sim.push_ego(390.0, LANE_Y[1], 0.0, 0.0)
        rep = sim.step()
        assert not rep.ego_collision and rep.collisions == ()
        reps = []
        for _ in range(3):
            sim.push_ego(398.0, LANE_Y[1], 0.0, 0.0)  # S1 occupies [395, 400]
            reps.append(sim.step())
        assert sim.ego_collision_partners == {"S1"} and sim.collisions_total >= 1
    hits = [r for r in reps if r.ego_collision]
    assert hits, "moving the ego into S1 was not reported"
    assert sum(r.new_ego_collision for r in reps) == 1
    c = hits[0].collisions[0]
    assert c.involves_ego and {c.collider_id, c.victim_id} == {"ego", "S1"} and c.lane_id == "e0_1"


@pytest.mark.sumo
@pytest.mark.parametrize("backend", ["libsumo", "traci"])
def test_missing_net_raises_sumo_error(tmp_path: Path, net: Path, backend: str) -> None:
    with pytest.raises(SumoError, match="net file not found") as err:
        SumoBridge.start(tmp_path / "nope.net.xml", backend=backend)
    assert "nope.net.xml" in str(err.value)
    with pytest.raises(SumoError, match="route file not found"):
        SumoBridge.start(net, route_files=[tmp_path / "nope.rou.xml"], backend=backend)
    with SumoBridge.start(net, backend=backend) as sim:  # nothing was left half-open
        assert sim.step().time_s == pytest.approx(DT)


@pytest.mark.sumo
@pytest.mark.parametrize("backend", ["libsumo", "traci"])
def test_sumo_refusing_to_start_is_translated(net: Path, backend: str) -> None:
    with pytest.raises(SumoError, match="failed to start") as err:
        SumoBridge.start(net, SumoOptions(extra_args=("--no-such-option", "1")), backend=backend)
    assert err.value.__cause__ is None and err.value.__suppress_context__  # no libsumo traceback
    with SumoBridge.start(net, backend=backend) as sim:  # and SUMO starts cleanly after it
        assert sim.step().time_s == pytest.approx(DT)


@pytest.mark.sumo
def test_backend_errors_are_translated(net: Path) -> None:
    with SumoBridge.start(net) as sim:
        with pytest.raises(SumoError, match="add the ego"):
            sim.add_ego("ego", ["e0", "no_such_edge"], 1, 10.0, 0.0, EGO_LEN, EGO_W)
    with SumoBridge.start(net) as sim:
        with pytest.raises(SumoError, match="no ego"):
            sim.push_ego(1.0, 1.0, 0.0, 1.0)
        with pytest.raises(SumoError, match="no ego"):
            sim.ego_observation()


@pytest.mark.sumo
def test_close_twice_second_bridge_and_restart(net: Path) -> None:
    first = SumoBridge.start(net)
    with pytest.raises(SumoError, match="already running"):
        SumoBridge.start(net)
    assert not first.closed
    first.step()  # the refused start did not disturb the running one
    assert first.time_s() == pytest.approx(DT)
    first.close()
    first.close()
    assert first.closed
    with pytest.raises(SumoError, match="closed"):
        first.step()
    with SumoBridge.start(net) as second:
        assert second.time_s() == 0.0
        second.step()
        assert second.time_s() == pytest.approx(DT)
        # a TraCI bridge may run next to the libsumo one (another process)
        with SumoBridge.start(net, backend="traci") as third:
            third.step()
            assert third.time_s() == pytest.approx(DT)
    assert second.closed


def _record_run(net_dir: Path, backend: str) -> list[tuple[object, ...]]:
    rows: list[tuple[object, ...]] = []
    opts = SumoOptions(seed=7)
    with SumoBridge.start(net_dir / "straight.net.xml", opts, route_files=[net_dir / "flow.rou.xml"], backend=backend) as sim:
        for _ in range(100):
            sim.step()
        sim.add_ego("ego", ["e0", "e1"], 1, 60.0, 20.0, EGO_LEN, EGO_W)
        for k in range(80):
            sim.push_ego(60.0 + 20.0 * DT * k, _lane_change_y(k - 10, 50), 0.0, 20.0)
            rep = sim.step()
            o = sim.ego_observation()
            rows.append((rep.time_s, rep.departed_ids, rep.arrived_ids, o.front_bumper_x_m, o.front_bumper_y_m,
                         o.lane_id, o.lateral_offset_m, o.leader, o.follower, o.left_leader, o.left_follower,
                         o.right_leader, o.right_follower, sim.vehicle_count()))  # fmt: skip
    return rows


@pytest.mark.sumo
def test_libsumo_and_traci_give_identical_runs(net_dir: Path) -> None:
    """Both backends on the same machine, in one test: the same records, bit for bit."""
    a = _record_run(net_dir, "libsumo")
    b = _record_run(net_dir, "traci")
    assert len(a) == len(b) == 80
    assert any(r[7].present for r in a)  # traffic around the ego, so the comparison means something
    for ra, rb in zip(a, b, strict=True):
        assert repr(ra) == repr(rb)


@pytest.mark.sumo
def test_adopt_a_foreign_vehicle_when_it_departs(net_dir: Path) -> None:
    # plugin mode: a SUMO configuration written outside predcomp, one of its vehicles taken over
    cfg = net_dir / "foreign.sumocfg"
    cfg.write_text(
        '<configuration><input><net-file value="straight.net.xml"/>'
        '<route-files value="flow.rou.xml"/></input></configuration>'
    )
    with SumoBridge.start(None, sumocfg=cfg) as sim:
        assert sim.adopt_ego("foreign", length_m=EGO_LEN, width_m=EGO_W) is False
        with pytest.raises(SumoError, match="not departed|not in the simulation"):
            sim.push_ego(10.0, LANE_Y[0], 0.0, 10.0)
        for _ in range(200):
            rep = sim.step()
            if rep.ego_present:
                break
        assert sim.ego_present and rep.time_s <= 1.5
        assert sim.ego_route() == ("e0", "e1")
        obs = sim.ego_observation()
        x = obs.front_bumper_x_m
        for k in range(10):  # now we drive it: straight at 10 m/s, 0.8 m left of its lane centre
            sim.push_ego(x + 0.5 * (k + 1), LANE_Y[0] + 0.8, 0.0, 10.0)
            sim.step()
        obs = sim.ego_observation()
    assert obs.push_error_m < 0.01 and obs.lateral_offset_m == pytest.approx(0.8, abs=0.01)


@pytest.mark.sumo
def test_off_road_and_arrival(net: Path) -> None:
    with SumoBridge.start(net) as sim:
        sim.add_ego("ego", ["e0", "e1"], 1, 100.0, 20.0, EGO_LEN, EGO_W)
        sim.push_ego(100.0, LANE_Y[1], 0.0, 20.0)
        sim.step()
        sim.push_ego(101.0, 30.0, 0.0, 20.0)  # 30 m north of the road
        sim.step()
        obs = sim.ego_observation()
        assert not obs.on_road and obs.lane_index == -1 and math.isnan(obs.lane_pos_m)
        assert obs.push_error_m < 0.01
    with SumoBridge.start(net) as sim:  # left alone, the ego drives to the end of its route and leaves
        sim.add_ego("ego", ["e0", "e1"], 1, 990.0, 30.0, EGO_LEN, EGO_W)
        sim.step()
        sim.push_ego(1985.0, LANE_Y[1], 0.0, 30.0)
        arrived = False
        for _ in range(40):
            rep = sim.step()
            if rep.ego_arrived:
                arrived = True
                break
        assert arrived and not sim.ego_present
        with pytest.raises(SumoError, match="not in the simulation"):
            sim.ego_observation()


@pytest.mark.sumo
def test_sumo_warnings_reach_logging(net: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="predcomp.sim.sumo_bridge"):
        with SumoBridge.start(net) as sim:
            sim.add_ego("ego", ["e0", "e1"], 1, 100.0, 20.0, EGO_LEN, EGO_W)
            sim.push_ego(100.0, LANE_Y[1], 0.0, 20.0)
            sim.step()
            sim.push_ego(600.0, LANE_Y[1], 0.0, 20.0)  # 500 m in one step: SUMO warns
            sim.step()
            cmd = sim.command_line()
    assert any("SUMO: Warning" in r.getMessage() and "implied speed" in r.getMessage() for r in caplog.records)
    assert "--seed" in cmd and "--error-log" in cmd


@pytest.mark.sumo
def test_gui_requires_traci(net: Path) -> None:
    with pytest.raises(UsageError, match="traci"):
        SumoBridge.start(net, SumoOptions(gui=True), backend="libsumo")


@pytest.mark.sumo
def test_gui_command_line_without_a_display() -> None:
    # sumo-gui cannot run headless here; check what would be launched
    from predcomp.sim.sumo_bridge import sumo_binary

    gui = sumo_binary(gui=True)
    assert gui.name.startswith("sumo-gui") and gui.is_file()
    args = SumoOptions(gui=True).sumo_args()
    assert "--start" in args and "--quit-on-end" in args


class _FakeVehicleDomain:
    def __init__(self, results: dict[int, object]) -> None:
        self.results = results

    def getSubscriptionResults(self, vid: str) -> dict[int, object]:  # noqa: N802 - TraCI's name
        return self.results

    def getContextSubscriptionResults(self, vid: str) -> dict[str, object]:  # noqa: N802
        return {}


class _FakeApi:
    def __init__(self, results: dict[int, object]) -> None:
        self.vehicle = _FakeVehicleDomain(results)

    def close(self) -> None:
        pass


@pytest.mark.parametrize(
    "bad", [{0x42: (INVALID_DOUBLE_VALUE, INVALID_DOUBLE_VALUE), 0x43: 90.0, 0x40: 1.0},
            {0x42: (1.0, math.nan), 0x43: 90.0, 0x40: 1.0},
            {0x42: (1.0, 2.0), 0x43: INVALID_DOUBLE_VALUE, 0x40: 1.0},
            {0x42: (1.0, 2.0), 0x43: 90.0, 0x40: math.inf}],
)  # fmt: skip
def test_invalid_values_from_sumo_raise(bad: dict[int, object]) -> None:
    """INVALID_DOUBLE_VALUE / non-finite getter results become SumoError (fake backend)."""
    from predcomp.sim.sumo_bridge.base import _START_TOKEN
    from predcomp.sim.sumo_bridge.records import _EgoState

    bridge = SumoBridge(_FakeApi(bad), "traci", ["sumo"], SumoOptions(), _token=_START_TOKEN)
    bridge._ego = _EgoState("ego", 4.6, 1.8, present=True)
    with pytest.raises(SumoError, match="invalid state"):
        bridge.ego_observation()
    bridge._closed = True


def test_bridge_module_imports_without_loading_sumo() -> None:
    code = (
        "import sys, predcomp.sim.sumo_bridge as b; "
        "bad = [m for m in ('libsumo', 'traci') if m in sys.modules]; "
        "print(','.join(bad)); sys.exit(1 if bad else 0)"
    )
    import sys

    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, f"importing the bridge loaded {res.stdout.strip()}"
