"""Background demand only where it can drive: lanes that allow the class, a corridor around
the ego's route (issue 16). A net built here with netconvert: a 3-lane road whose right lane
is a bus lane, a side road joining it 300 m from its start, and a 2 km feeder far away."""

import subprocess

import numpy as np
import pytest

from predcomp.road.nets import find_netconvert
from predcomp.road.road import edge_info, read_net
from predcomp.sim.demand import CORRIDOR_M, demand_routes, density_demand

NODES = """<nodes>
  <node id="a" x="0" y="0"/> <node id="b" x="300" y="0"/> <node id="c" x="900" y="0"/>
  <node id="s" x="300" y="-200"/> <node id="f0" x="300" y="-2400"/> <node id="f1" x="300" y="-400"/>
</nodes>"""
EDGES = """<edges>
  <edge id="ab" from="a" to="b" numLanes="3" speed="30">
    <lane index="0" allow="bus"/>
  </edge>
  <edge id="bc" from="b" to="c" numLanes="3" speed="30">
    <lane index="0" allow="bus"/>
  </edge>
  <edge id="sb" from="s" to="b" numLanes="1" speed="20"/>
  <edge id="far" from="f0" to="f1" numLanes="1" speed="20"/>
  <edge id="near" from="f1" to="s" numLanes="1" speed="20"/>
</edges>"""


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    d = tmp_path_factory.mktemp("corridor")
    (d / "c.nod.xml").write_text(NODES)
    (d / "c.edg.xml").write_text(EDGES)
    subprocess.run([str(find_netconvert()), "-n", "c.nod.xml", "-e", "c.edg.xml", "-o", "c.net.xml",
                    "--no-turnarounds"], cwd=d, check=True, capture_output=True)
    return edge_info(read_net(d / "c.net.xml"))


def test_lane_permissions_are_read(net):
    assert not net.edges["ab"].allows(0, "passenger") and net.edges["ab"].allows(0, "bus")
    assert net.edges["ab"].allows(1, "passenger") and net.edges["ab"].allows(2, "truck")


def test_the_far_feeder_is_outside_the_corridor(net):
    routes = demand_routes(net, ("ab", "bc"))
    assert routes[0] == ("ab", "bc")
    # "far" (2 km) + "near" + "sb" run more than CORRIDOR_M off the ego's route: no route from it
    assert all(r[0] != "far" for r in routes)
    off = sum(net.edges[e].lane_lengths_m[0] for e in ("far", "near", "sb"))
    assert off > CORRIDOR_M


def test_no_vehicle_departs_on_the_bus_lane(net):
    demand = density_demand(net, ("ab", "bc"), 1, 50.0, 20.0, 4.6, 1500.0, 30.0, np.random.default_rng(1),
                            flow_speed_ratio=0.9)
    on_road = [v for v in demand.vehicles if v.edge_id in ("ab", "bc")]
    assert len(on_road) > 20
    assert all(v.lane_index != 0 for v in on_road)
