"""Plugin mode: predcomp takes over a vehicle of a SUMO configuration it did not create."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from predcomp.cli import main
from predcomp.road.nets import find_netconvert
from predcomp.scenario import load_scenario
from predcomp.sim.cosim import run_scenario

pytestmark = pytest.mark.sumo

NODES = """<nodes>
  <node id="a" x="0" y="0"/> <node id="b" x="400" y="0"/>
  <node id="c" x="800" y="80"/> <node id="d" x="1300" y="80"/>
</nodes>"""
# netconvert's defaults (3.2 m lanes), a lane added and dropped, a kinked junction
EDGES = """<edges>
  <edge id="ab" from="a" to="b" numLanes="2" speed="30"/>
  <edge id="bc" from="b" to="c" numLanes="3" speed="30"/>
  <edge id="cd" from="c" to="d" numLanes="2" speed="30"/>
</edges>"""
ROUTES = """<routes>
  <vType id="car" accel="2.6" decel="4.5" sigma="0.5" length="4.5"/>
  <route id="r" edges="ab bc cd"/>
  <flow id="bg" type="car" route="r" begin="0" end="60" vehsPerHour="900" departLane="best"
        departSpeed="max"/>
  <vehicle id="veh0" type="car" route="r" depart="3" departLane="0" departSpeed="max"/>
</routes>"""
CONFIG = """<configuration>
  <input><net-file value="foreign.net.xml"/><route-files value="foreign.rou.xml"/></input>
  <time><step-length value="0.05"/></time>
</configuration>"""


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    """A SUMO scenario written outside the project, and a take-over scenario file for it."""
    return write_foreign(tmp_path_factory.mktemp("foreign"))


def write_foreign(d: Path) -> Path:
    """Write the foreign net, routes, .sumocfg and take-over scenario (of ``veh0``) into ``d``."""
    (d / "foreign.nod.xml").write_text(NODES)
    (d / "foreign.edg.xml").write_text(EDGES)
    subprocess.run([str(find_netconvert()), "-n", "foreign.nod.xml", "-e", "foreign.edg.xml",
                    "-o", "foreign.net.xml", "--no-turnarounds"], cwd=d, check=True,
                   capture_output=True)
    (d / "foreign.rou.xml").write_text(ROUTES)
    (d / "foreign.sumocfg").write_text(CONFIG)
    (d / "takeover.toml").write_text(
        'road_type = "other"\nsumocfg = "foreign.sumocfg"\nduration_s = 45.0\n'
        '[ego]\ntake_over = "veh0"\nspeed_mps = 25.0\n')
    return d


def test_take_over_scenario_validates_and_unknown_vehicle_is_caught(foreign, capsys):
    assert main(["validate", str(foreign / "takeover.toml")]) == 0
    bad = foreign / "bad.toml"
    bad.write_text('road_type = "other"\nsumocfg = "foreign.sumocfg"\n[ego]\ntake_over = "vehX"\n')
    assert main(["validate", str(bad)]) == 2
    assert "ego.take_over: no vehicle 'vehX' in the route files of foreign.sumocfg" in \
        capsys.readouterr().err


def test_run_takes_over_a_foreign_vehicle(foreign):
    sc = load_scenario(foreign / "takeover.toml")
    result = run_scenario(sc, "mpc")
    m = result.metrics
    assert m["status"] == "completed", m["reason"]
    assert len(result.trace) == sc.steps
    assert m["max_abs_lat_err_m"] < 0.3
    assert m["max_sumo_pos_err_m"] < 0.01
    # it drove through the lane-count changes of the foreign net
    assert {"bc", "cd"} <= set(result.trace["ref_edge_id"])
    # SUMO had the ego on the same edges as the reference path
    assert {"bc", "cd"} <= set(result.trace["sumo_edge_id"])
    assert m["ego_collisions"] == 0


# Each user loop runs in a fresh process: with libsumo 1.28, a simulation started by the
# user's own libsumo.start after one with a TakeOver crashed (segfault or "This is not a
# string vector-option") in about one process in four of eight such simulations
# (benchmarks/libsumo_restart.py); predcomp's own runs in one process are not affected.
USER_LOOP = """
import json, sys
import libsumo
from pathlib import Path
from predcomp.sim.plugin import TakeOver
from predcomp.sim.sumo_bridge import sumo_binary

foreign, vehicle_id, max_steps, stop_on_outcome = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
libsumo.start([str(sumo_binary()), "-c", str(foreign / "foreign.sumocfg"), "--seed", "3",
               "--lateral-resolution", "0.5", "--no-step-log", "true"])
try:
    ego = TakeOver(libsumo, vehicle_id, foreign / "takeover.toml")
    for _ in range(max_steps):
        if stop_on_outcome and (libsumo.simulation.getMinExpectedNumber() == 0 or ego.outcome):
            break
        libsumo.simulationStep()
        ego.step()
    trace = ego.trace()
    out = {"status": ego.outcome.status if ego.outcome else None,
           "reason": ego.outcome.reason if ego.outcome else None,
           "rows": len(trace), "columns": list(trace.columns),
           "last_time_s": float(trace["time_s"].iloc[-1]) if len(trace) else None,
           "max_abs_lat_err_m": float(trace["lat_err_m"].abs().max()) if len(trace) else None,
           "sumo_time_s": libsumo.simulation.getTime(), "vehicles": libsumo.vehicle.getIDCount()}
finally:
    libsumo.close()
print(json.dumps(out))
"""


def user_loop(foreign: Path, vehicle_id: str, max_steps: int = 2000, stop_on_outcome: bool = True) -> dict:
    """The README's loop around a TakeOver of ``vehicle_id``, in a fresh process: what the
    TakeOver ended with, its trace's size and clock, SUMO's time and vehicle count at the end."""
    proc = subprocess.run([sys.executable, "-c", USER_LOOP, str(foreign), vehicle_id, str(max_steps),
                           "1" if stop_on_outcome else "0"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_take_over_inside_a_user_loop(foreign):
    run = user_loop(foreign, "veh0", max_steps=400, stop_on_outcome=False)
    assert run["status"] is None
    assert run["rows"] > 300  # taken over once it departed at t = 3 s
    assert run["max_abs_lat_err_m"] < 0.3
    assert run["vehicles"] > 1  # the user's own traffic kept running


def test_take_over_to_the_route_end_on_the_trace_clock(foreign):
    run = user_loop(foreign, "veh0")
    # the 1.3 km route at 25 m/s ends after about 52 s: SUMO's end of the last lane is route_end
    assert run["status"] == "route_end", run["reason"]
    t_reason = float(re.search(r"t = ([0-9.]+) s", run["reason"]).group(1))
    # the reason's time is the trace's (0 at the take-over, 3 s into SUMO's clock), at the
    # end of its last step
    assert t_reason == pytest.approx(run["last_time_s"] + 0.05, abs=1e-6)
    assert run["sumo_time_s"] - t_reason > 2.9


def test_take_over_of_a_vehicle_that_never_appears_is_no_ego(foreign):
    run = user_loop(foreign, "vehX")
    assert run["status"] == "no_ego"
    assert "vehX" in run["reason"]
    assert run["rows"] == 0 and "lat_err_m" in run["columns"]
