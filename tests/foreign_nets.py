"""Small foreign SUMO nets built here with netconvert (not predcomp's netgen): the corpus
the foreign-net tests drive on. Each builder writes plain XML into a folder, runs
netconvert with its defaults (3.2 m lanes unless a lane width is given) and returns the
net file and a route an ego can take (edges, start lane).

Kept small (a few hundred metres each) so a run takes a few seconds.
"""

from __future__ import annotations

import math
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from predcomp.road.nets import find_netconvert


@dataclass(frozen=True)
class ForeignNet:
    name: str
    net_file: Path
    route: tuple[str, ...]
    start_lane: int
    speed_mps: float  # a cruise speed the road is built for
    start_pos_m: float = 20.0  # where on the first edge's lane the ego starts


def _netconvert(folder: Path, name: str, nodes: str, edges: str, connections: str = "",
                options: tuple[str, ...] = ()) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.nod.xml").write_text(f"<nodes>\n{nodes}\n</nodes>\n")
    (folder / f"{name}.edg.xml").write_text(f"<edges>\n{edges}\n</edges>\n")
    cmd = [str(find_netconvert()), "-n", f"{name}.nod.xml", "-e", f"{name}.edg.xml",
           "-o", f"{name}.net.xml", "--no-turnarounds", "--offset.disable-normalization", *options]
    if connections:
        (folder / f"{name}.con.xml").write_text(f"<connections>\n{connections}\n</connections>\n")
        cmd[7:7] = ["-x", f"{name}.con.xml"]
    subprocess.run(cmd, cwd=folder, check=True, capture_output=True)
    return folder / f"{name}.net.xml"


# a lane gained and a lane dropped, a kinked junction (about 11 deg), netconvert's 3.2 m lanes
_GAIN_DROP_NODES = """<node id="a" x="0" y="0"/> <node id="b" x="300" y="0"/>
<node id="c" x="600" y="60"/> <node id="d" x="900" y="60"/>"""
_GAIN_DROP_EDGES = """<edge id="ab" from="a" to="b" numLanes="2" speed="30"/>
<edge id="bc" from="b" to="c" numLanes="3" speed="30"/>
<edge id="cd" from="c" to="d" numLanes="2" speed="30"/>"""


def defaults(folder: Path) -> ForeignNet:
    """netconvert's defaults: 3.2 m lanes, internal junction lanes, lane gain and drop."""
    net = _netconvert(folder, "defaults", _GAIN_DROP_NODES, _GAIN_DROP_EDGES)
    return ForeignNet("defaults", net, ("ab", "bc", "cd"), 0, 25.0)


def no_internal(folder: Path) -> ForeignNet:
    """The same road built with ``--no-internal-links``: no junction lanes at all."""
    net = _netconvert(folder, "no_internal", _GAIN_DROP_NODES, _GAIN_DROP_EDGES,
                      options=("--no-internal-links",))
    return ForeignNet("no_internal", net, ("ab", "bc", "cd"), 0, 25.0)


def forced_merge(folder: Path) -> ForeignNet:
    """Two lanes become one: the ego starts in the right lane, which ends (forced merge)."""
    nodes = """<node id="a" x="0" y="0"/> <node id="b" x="250" y="0"/> <node id="c" x="600" y="0"/>"""
    edges = """<edge id="ab" from="a" to="b" numLanes="2" speed="25"/>
<edge id="bc" from="b" to="c" numLanes="1" speed="25"/>"""
    net = _netconvert(folder, "forced_merge", nodes, edges)
    return ForeignNet("forced_merge", net, ("ab", "bc"), 0, 18.0)


def zigzag(folder: Path) -> ForeignNet:
    """A lane that zig-zags (vertices 1-1.5 m to either side every 3 m, as converted or
    hand-edited nets have) right after a junction, then a gentle left bend."""
    nodes = """<node id="a" x="0" y="0"/> <node id="b" x="200" y="0"/>
<node id="c" x="420" y="60"/>"""
    edges = """<edge id="ab" from="a" to="b" numLanes="1" speed="20"/>
<edge id="bc" from="b" to="c" numLanes="1" speed="20"
      shape="200,0 203,1.2 206,-0.3 209,1.4 212,-0.2 215,1.0 260,4 320,14 420,60"/>"""
    net = _netconvert(folder, "zigzag", nodes, edges)
    return ForeignNet("zigzag", net, ("ab", "bc"), 0, 15.0)


def zigzag_junction(folder: Path) -> ForeignNet:
    """A junction whose internal lane zig-zags (issue 16): a motorway (40 m/s limit) leaves
    through a 60 deg junction onto a 15 m/s link road. The junction lane is a 32 m radius
    arc (33.5 m long) with a triangle zig-zag of +-1.45 m laid on it, four half-waves of
    8.4 m (a badly drawn junction lane), given as the connection's ``shape`` inside a
    custom junction outline that makes room for it."""
    radius_m, turn_rad, amp_m, half_waves = 32.0, math.pi / 3.0, 1.45, 4
    x0 = 181.5  # where the approach ends, m: the arc's tangent length R tan 30 deg = 18.5 m before the node
    arc_m = radius_m * turn_rad
    corners = [0.0] + [amp_m * (-1) ** i for i in range(half_waves - 1)] + [0.0]
    pts = []
    for i in range(61):
        phi = turn_rad * i / 60
        u = arc_m * i / 60 / (arc_m / half_waves)  # in half-waves
        k = min(int(u), half_waves - 1)
        off = corners[k] + (u - k) * (corners[k + 1] - corners[k])  # triangle wave, left > 0
        r = radius_m - off
        pts.append(f"{x0 + r * math.sin(phi):.3f},{radius_m - r * math.cos(phi):.3f}")
    # the junction outline crosses the approach at x0 and the link road 18.5 m from the node
    nodes = """<node id="a" x="0" y="0"/>
<node id="b" x="200" y="0" shape="181.5,-4 181.5,4 195,8 205.79,18.02 212.71,14.02 203,-4"/>
<node id="c" x="350" y="259.81"/>"""
    edges = """<edge id="ab" from="a" to="b" numLanes="1" speed="40" spreadType="center"/>
<edge id="bc" from="b" to="c" numLanes="1" speed="15" spreadType="center"/>"""
    con = f'<connection from="ab" to="bc" fromLane="0" toLane="0" shape="{" ".join(pts)}"/>'
    net = _netconvert(folder, "zigzag_junction", nodes, edges, connections=con)
    return ForeignNet("zigzag_junction", net, ("ab", "bc"), 0, 15.0, start_pos_m=100.0)


def lane_jog(folder: Path) -> ForeignNet:
    """A lane-count change with a lateral jog, as OSM imports have: the edges are drawn on
    the carriageway's centre line (``spreadType="center"``), 2 -> 3 -> 2 lanes, and the
    3-lane edge's line lies 3.2 m left of the 2-lane edges' (the lanes' right edge jogs
    1.6 m sideways), over zero-radius junctions (no junction area: SUMO's internal lane
    steps sideways)."""
    nodes = """<node id="a" x="0" y="0"/> <node id="b" x="250" y="0" radius="0"/>
<node id="c" x="420" y="3.2" radius="0"/> <node id="d" x="700" y="3.2"/>"""
    edges = """<edge id="ab" from="a" to="b" numLanes="2" speed="27" spreadType="center"/>
<edge id="bc" from="b" to="c" numLanes="3" speed="27" spreadType="center" shape="250,3.2 420,3.2"/>
<edge id="cd" from="c" to="d" numLanes="2" speed="27" spreadType="center"/>"""
    net = _netconvert(folder, "lane_jog", nodes, edges)
    return ForeignNet("lane_jog", net, ("ab", "bc", "cd"), 0, 25.0, start_pos_m=120.0)


def kinked_junction(folder: Path) -> ForeignNet:
    """Two edges whose shapes meet at 60 deg at a zero-radius junction (a 5 m internal lane
    for the right lane): an OSM corner at city speed (14 m/s limit), two lanes each way
    of the centre line."""
    nodes = """<node id="a" x="0" y="0"/> <node id="b" x="200" y="0" radius="0"/> <node id="c" x="300" y="173.2"/>"""
    edges = """<edge id="ab" from="a" to="b" numLanes="2" speed="14" spreadType="center"/>
<edge id="bc" from="b" to="c" numLanes="2" speed="14" spreadType="center"/>"""
    net = _netconvert(folder, "kinked_junction", nodes, edges)
    return ForeignNet("kinked_junction", net, ("ab", "bc"), 0, 12.0, start_pos_m=120.0)


def gaps_after_merge(folder: Path) -> ForeignNet:
    """``--no-internal-links`` with two junction gaps: the ego's right lane ends (a forced
    merge into the left lane over the edge) right before the first gap, 2 -> 1 lanes with
    a bend; the second gap, 1 -> 2 lanes, follows a 9 deg kink."""
    nodes = """<node id="a" x="0" y="0"/> <node id="b" x="160" y="0"/> <node id="c" x="270" y="20"/>
<node id="d" x="500" y="20"/>"""
    edges = """<edge id="ab" from="a" to="b" numLanes="2" speed="22"/>
<edge id="bc" from="b" to="c" numLanes="1" speed="22"/>
<edge id="cd" from="c" to="d" numLanes="2" speed="22"/>"""
    net = _netconvert(folder, "gaps_after_merge", nodes, edges, options=("--no-internal-links",))
    return ForeignNet("gaps_after_merge", net, ("ab", "bc", "cd"), 0, 18.0)


#: the corners' distances off the arc, m (left > 0): OSM digitising
_OSM_CORNER_OFFSETS_M = (0.0, 0.3, -0.4, 0.2, -0.3, 0.4, -0.2, 0.35, -0.4, 0.1, -0.3, 0.4, -0.1, 0.3, -0.35,
                         0.2, -0.4, 0.0)


def osm_corners(folder: Path) -> ForeignNet:
    """A motorway bend drawn as OSM draws one: a corner every 25 m on a 600 m radius arc,
    each up to 0.4 m off it, two lanes, 27 m/s (a 10 m-knot fit of it bends as a wave)."""
    radius_m, pts = 600.0, ["0,0", "150,0"]
    for i, off in enumerate(_OSM_CORNER_OFFSETS_M):
        phi, r = 25.0 * (i + 1) / radius_m, radius_m - off
        pts.append(f"{150 + r * math.sin(phi):.2f},{radius_m - r * math.cos(phi):.2f}")
    end_x, end_y = pts[-1].split(",")
    nodes = f'<node id="a" x="0" y="0"/> <node id="b" x="{end_x}" y="{end_y}"/>'
    edges = f'<edge id="ab" from="a" to="b" numLanes="2" speed="27" shape="{" ".join(pts)}"/>'
    net = _netconvert(folder, "osm_corners", nodes, edges)
    return ForeignNet("osm_corners", net, ("ab",), 0, 25.0)


def sumo_example(relative: str) -> Path:
    """A net of SUMO's own examples (``tools/game`` of the installed eclipse-sumo wheel),
    copied so tests never write next to it.

    Raises
    ------
    FileNotFoundError
        If the installed SUMO has no such file (eclipse-sumo is a declared dependency:
        a missing example is an installation problem, not a reason to skip).
    """
    import sumo

    src = Path(sumo.SUMO_HOME) / "tools" / "game" / relative
    if not src.is_file():
        raise FileNotFoundError(f"{src}: SUMO example net missing from the installed eclipse-sumo "
                                f"{getattr(sumo, '__version__', '')} (SUMO_HOME {sumo.SUMO_HOME})")
    return src


def _example(folder: Path, relative: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / Path(relative).name
    shutil.copyfile(sumo_example(relative), dst)
    return dst


def bremen_motorway(folder: Path) -> ForeignNet:
    """SUMO's highway example (a Bremen motorway, OSM-derived, 160 km/h limit): the main
    carriageway past the on-ramp's lane gain, 3 -> 4 -> 3 lanes, from the middle lane."""
    net = _example(folder, "highway/highway.net.xml")
    return ForeignNet("bremen_motorway", net, ("145354574", "189597495", "E0", "191842213"), 1, 30.0,
                      start_pos_m=100.0)


def bremen_onramp(folder: Path) -> ForeignNet:
    """The same net's on-ramp (70 km/h, one lane, OSM kinks) into the motorway's
    acceleration lane, which ends: a forced merge at motorway speed."""
    net = _example(folder, "highway/highway.net.xml")
    return ForeignNet("bremen_onramp", net,
                      ("153180751", "201283198", "201283198.145", "201283198.145.16", "E0", "191842213"),
                      0, 18.0, start_pos_m=550.0)


def ramp_exit(folder: Path) -> ForeignNet:
    """SUMO's ramp example: a three-lane road whose right lane leaves as an off-ramp
    (its own "offramp" route), a curve of about 60 m radius."""
    net = _example(folder, "ramp/ramp.net.xml")
    return ForeignNet("ramp_exit", net, ("gneE2", "offramp", "gneE4", "gneE16", "gneE18", "gneE9"),
                      0, 13.0, start_pos_m=250.0)


def corridor_city(folder: Path) -> ForeignNet:
    """SUMO's corridor example: one-lane city streets (50 km/h) through three junctions."""
    net = _example(folder, "corridor/corridor.net.xml")
    return ForeignNet("corridor_city", net, ("gneE12", "gneE10", "gneE11", "gneE16"), 0, 10.0)


def scenario_file(folder: Path, fnet: ForeignNet, duration_s: float, extra: str = "",
                  speed_mps: float | None = None, start_pos_m: float | None = None) -> Path:
    """A scenario TOML that drives ``fnet``'s route from its start position (default
    ``fnet``'s); ``extra`` is appended (e.g. a ``[traffic]`` table). It runs the built-in MPC
    settings (``settings = "none"``), which the corpus's bounds were measured with: the shipped
    settings, tuned on motorway manoeuvres, steer the corridor city's turn to 0.33 m of max
    lateral error against 0.10 m (the README's *Plugin mode*)."""
    route = ", ".join(f'"{e}"' for e in fnet.route)
    path = folder / f"{fnet.name}.toml"
    speed = fnet.speed_mps if speed_mps is None else speed_mps
    start = fnet.start_pos_m if start_pos_m is None else start_pos_m
    path.write_text(f'road_type = "other"\nsettings = "none"\nnet = "{fnet.net_file}"\nduration_s = {duration_s}\n'
                    f'[ego]\nspeed_mps = {speed}\nroute = [{route}]\n'
                    f'start_lane = {fnet.start_lane}\nstart_pos_m = {start}\n{extra}')
    return path


def takeover_files(folder: Path, fnet: ForeignNet, duration_s: float, flow_vph: float = 0.0,
                   speed_mps: float | None = None) -> Path:
    """A user's SUMO configuration on ``fnet`` (step 0.05 s) whose route file has a normal
    SUMO vehicle ``ego0`` on ``fnet``'s route (departing at 1 s from the start position),
    and optionally a flow on the same route; returns the take-over scenario for ``ego0``."""
    folder.mkdir(parents=True, exist_ok=True)
    route = " ".join(fnet.route)
    flow = (f'<flow id="bg" type="car" route="r" begin="0" end="{duration_s + 5:g}" '
            f'vehsPerHour="{flow_vph:g}" departLane="best" departSpeed="max"/>' if flow_vph > 0 else "")
    (folder / f"{fnet.name}.rou.xml").write_text(
        f'<routes>\n<vType id="car" length="4.5" sigma="0.5"/>\n<route id="r" edges="{route}"/>\n'
        f'{flow}\n<vehicle id="ego0" type="car" route="r" depart="1" departLane="{fnet.start_lane}" '
        f'departPos="{fnet.start_pos_m:g}" departSpeed="max"/>\n</routes>\n')
    (folder / f"{fnet.name}.sumocfg").write_text(
        f'<configuration><input><net-file value="{fnet.net_file}"/>'
        f'<route-files value="{fnet.name}.rou.xml"/></input>'
        f'<time><step-length value="0.05"/></time></configuration>\n')
    speed = fnet.speed_mps if speed_mps is None else speed_mps
    toml = folder / f"{fnet.name}_takeover.toml"
    toml.write_text(f'road_type = "other"\nsettings = "none"\nsumocfg = "{fnet.name}.sumocfg"\nduration_s = {duration_s}\n'
                    f'[ego]\ntake_over = "ego0"\nspeed_mps = {speed}\n')
    return toml


#: every net of the corpus, by name (the tests and benchmarks/foreign_routes.py drive them all)
BUILDERS = {"defaults": defaults, "no_internal": no_internal, "forced_merge": forced_merge,
            "zigzag": zigzag, "zigzag_junction": zigzag_junction, "lane_jog": lane_jog,
            "kinked_junction": kinked_junction, "gaps_after_merge": gaps_after_merge,
            "osm_corners": osm_corners, "bremen_motorway": bremen_motorway, "bremen_onramp": bremen_onramp,
            "ramp_exit": ramp_exit, "corridor_city": corridor_city}
