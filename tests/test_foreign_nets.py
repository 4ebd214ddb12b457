"""The corpus of foreign nets (tests/foreign_nets.py: built here with netconvert, and nets
of SUMO's own examples): the reference path, validate, and runs of mpc, mpc+elm and
pure-pursuit on each, in free flow, in traffic and in plugin mode."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # tests/foreign_nets.py

import foreign_nets as fn  # noqa: E402

from predcomp.cli import main  # noqa: E402
from predcomp.road.road import (  # noqa: E402
    _concat_pieces,
    geometry_curvature_bound_1pm,
    is_junction_gap,
    lane_centre_path,
    read_net,
    route_lane_pieces,
)
from predcomp.scenario import load_scenario  # noqa: E402
from predcomp.sim.cosim import run_scenario  # noqa: E402

pytestmark = pytest.mark.sumo

BUILDERS = fn.BUILDERS
CONTROLLERS = ("mpc", "mpc+elm", "pure-pursuit")
#: outcomes of a run that drove its path: the full duration, or to the route's end
DROVE = ("completed", "route_end")
#: the one way pure pursuit fails on these nets: it cuts a corner or a lane-count jog
PP_OFF_ROAD = "beyond the drivable area"
DENSE = '[traffic]\ncontext = "density"\ndensity_vphpl = 1500\nflow_speed_ratio = 0.9\n'


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> dict[str, fn.ForeignNet]:
    root = tmp_path_factory.mktemp("corpus")
    return {name: build(root / name) for name, build in BUILDERS.items()}


@pytest.fixture(scope="module")
def elm_model(tmp_path_factory) -> Path:
    """An ELM on the invariant features, trained on two of the shipped training runs (a
    small stand-in for the evaluation's model: ~3 s instead of ~1 min)."""
    from predcomp.experiments.runs import collect
    from predcomp.learning.estimators import save_model
    from predcomp.learning.training import TrainSettings, fit_final
    from predcomp.scenario import load_scenarios

    repo = Path(__file__).resolve().parents[1]
    runs = load_scenarios([str(repo / "scenarios/training/train_dlc_half_55kmh.toml"),
                           str(repo / "scenarios/training/train_turn_54kmh.toml")])
    table, _ = collect(runs, "mpc")
    fitted = fit_final(table, TrainSettings(feature_set="invariant", hidden_nodes=30), kinds=("elm",))
    return save_model(tmp_path_factory.mktemp("model") / "elm.npz", fitted["elm"].model)


def drive_all(sc, model: Path) -> dict[str, dict]:
    from predcomp.learning.estimators import load_model

    elm = {"elm": load_model(model)}
    return {c: run_scenario(sc, c, estimators=elm if c == "mpc+elm" else None).metrics for c in CONTROLLERS}


def check_targets(metrics: dict[str, dict], expect: str = "completed") -> None:
    """The corpus targets on one net: the MPC drives it (``expect``: completed, or
    route_end where the route ends within the run), mpc+elm too, and pure pursuit either
    drives it as well or leaves the lane with the outcome naming where."""
    mpc, elm, pp = metrics["mpc"], metrics["mpc+elm"], metrics["pure-pursuit"]
    assert mpc["status"] == expect, mpc["reason"]
    assert elm["status"] == expect, elm["reason"]
    if pp["status"] in DROVE:  # the MPC never loses a path that pure pursuit drives
        assert pp["status"] == expect, pp["reason"]
    else:  # the footprint measured outside the drivable area, the place and overhang named
        assert pp["status"] == "off_road" and PP_OFF_ROAD in pp["reason"], pp["reason"]
        assert "m along its path on edge" in pp["reason"] and pp["max_off_road_overhang_m"] > 0.0


def test_geometry_bound_of_an_arc_is_its_curvature():
    # a 60 m radius arc sampled every 2 m (hand case): every window's mean curvature is 1/60
    phi = np.arange(0.0, 1.5, 2.0 / 60.0)
    pts = np.column_stack([60.0 * np.sin(phi), 60.0 * (1 - np.cos(phi))])
    bound = geometry_curvature_bound_1pm(pts, np.array([20.0, 45.0]), 20.0)
    assert bound == pytest.approx(1 / 60.0, rel=0.02)


def test_sumo_examples_come_from_the_installed_sumo(tmp_path):
    import sumo

    src = fn.sumo_example("highway/highway.net.xml")
    assert src.is_relative_to(Path(sumo.SUMO_HOME))
    net = fn.bremen_motorway(tmp_path)
    assert net.net_file.read_bytes() == src.read_bytes()
    # a missing example is an installation problem: it fails loudly, naming the file
    with pytest.raises(FileNotFoundError, match="nowhere/none.net.xml: SUMO example net missing"):
        fn.sumo_example("nowhere/none.net.xml")


def test_kinked_lane_drop_path_bends_as_the_geometry_supports(corpus):
    net = corpus["defaults"]
    sumo_net = read_net(net.net_file)
    raw = lane_centre_path(sumo_net, list(net.route), 0, curvature_window_s=None)
    path = lane_centre_path(sumo_net, list(net.route), 0)
    pts, _ = _concat_pieces(route_lane_pieces(sumo_net, list(net.route), 0))
    # measured: the 10 m-knot fit copies the junction kink at c (s = 618 m) with R 15.4 m;
    # the geometry's mean curvature over the 30 m window (1 s at 30 m/s) there is 1/42 m
    assert np.abs(raw.curvature_1pm).max() > 0.06
    k = np.abs(path.curvature_1pm)
    assert k.max() < 0.029  # measured 0.0266 (R 37.6 m, at junction b)
    bound = geometry_curvature_bound_1pm(pts, path.s_m, 30.0)
    # within the flagging rule (1.5 x bound + 2e-3 1/m) up to 6e-3 1/m: measured 4.6e-3 at
    # s = 343 m, past junction b, where the blended fit turns back onto the lane (R 150 m)
    # on a stretch whose mean heading does not change (one refit does not guarantee the rule)
    assert np.max(k - (1.5 * bound + 2e-3)) < 6e-3


def test_zigzag_junction_lane_is_not_copied_by_the_path(corpus):
    net = corpus["zigzag_junction"]
    sumo_net = read_net(net.net_file)
    # netconvert kept the connection's shape: the junction lane is the zig-zag arc
    [via] = [ln for e in sumo_net.getEdges(withInternal=True) if e.getID().startswith(":b")
             for ln in e.getLanes()]
    assert len(via.getShape()) == 61 and via.getLength() == pytest.approx(34.3, abs=0.5)
    raw = lane_centre_path(sumo_net, list(net.route), 0, curvature_window_s=None)
    path = lane_centre_path(sumo_net, list(net.route), 0)
    in_junction = np.array([str(e).startswith(":b") for e in raw.edge_id])
    # the unbounded fit copies the zig-zag: R 8.47 m measured (the 8.5 m), in the junction
    k_raw = np.abs(raw.curvature_1pm)
    assert 1 / k_raw.max() == pytest.approx(8.5, abs=0.3)
    assert in_junction[np.argmax(k_raw)]
    # the geometry over 40 m (1 s at the approach's 40 m/s) supports R 32 m (the arc's) to
    # 41 m (the 33.5 m arc averaged with straight road): measured 40.7 m at the raw peak
    pts, _ = _concat_pieces(route_lane_pieces(sumo_net, list(net.route), 0))
    bound = geometry_curvature_bound_1pm(pts, raw.s_m[[np.argmax(k_raw)]], 40.0)[0]
    assert 32.0 <= 1 / bound <= 42.0
    # the bounded path bends at most about as the geometry over the window: R 22.7 m measured
    # (the rule's 1.5 x bound + 2e-3 allows 1/(1.5/40.7 + 2e-3) = 25.7 m; one refit gets near it)
    assert 1 / np.abs(path.curvature_1pm).max() > 21.0
    # and it turns the same 60 deg through the junction
    assert path.heading_rad[-1] - path.heading_rad[0] == pytest.approx(np.pi / 3, abs=0.01)


def test_zigzag_junction_raw_path_costs_speed_and_accuracy(corpus, tmp_path, monkeypatch):
    # the MPC on the bounded path against the MPC on the raw (zig-zag copying) path: the raw
    # one makes the course slow for R 8.5 m (sqrt(0.5 g x 8.5) = 6.5 m/s) and tracks worse
    import functools

    import predcomp.sim.driver as driver

    sc = load_scenario(fn.scenario_file(tmp_path, corpus["zigzag_junction"], 20.0))
    bounded = run_scenario(sc, "mpc")
    monkeypatch.setattr(driver, "lane_centre_path", functools.partial(lane_centre_path, curvature_window_s=None))
    raw = run_scenario(sc, "mpc")
    assert bounded.metrics["status"] == raw.metrics["status"] == "completed"
    # measured: min speed 11.6 vs 6.x m/s; max lateral error 0.086 vs 0.136 m
    assert bounded.trace["vx_mps"].min() > raw.trace["vx_mps"].min() + 3.0
    assert bounded.metrics["max_abs_lat_err_m"] < 0.1 < raw.metrics["max_abs_lat_err_m"]


def test_no_internal_links_path_crosses_the_junction_gaps(corpus):
    net = corpus["no_internal"]
    path = lane_centre_path(read_net(net.net_file), list(net.route), 0)
    gaps = sorted({e for e in path.edge_id if is_junction_gap(str(e))})
    assert gaps == [":b#gap", ":c#gap"]
    # continuous across the 8.9 m gaps: no step much longer than the 0.5 m sampling
    assert np.hypot(np.diff(path.x_m), np.diff(path.y_m)).max() < 0.6


@pytest.mark.parametrize("name", list(BUILDERS))
def test_each_net_in_free_flow(corpus, elm_model, tmp_path, name):
    sc = load_scenario(fn.scenario_file(tmp_path, corpus[name], 15.0))
    metrics = drive_all(sc, elm_model)
    check_targets(metrics)
    # measured up to 0.102 (corridor_city's turn); 0.132 at the 60 deg corner of kinked_junction
    assert metrics["mpc"]["max_abs_lat_err_m"] < (0.15 if name == "kinked_junction" else 0.11)
    if metrics["pure-pursuit"]["status"] == "completed":
        assert metrics["mpc"]["max_abs_lat_err_m"] <= metrics["pure-pursuit"]["max_abs_lat_err_m"]


@pytest.mark.parametrize("name", list(BUILDERS))
def test_each_net_in_dense_traffic(corpus, elm_model, tmp_path, name):
    sc = load_scenario(fn.scenario_file(tmp_path, corpus[name], 12.0, DENSE))
    check_targets(drive_all(sc, elm_model))


def test_stall_before_a_forced_merge_in_traffic(corpus, tmp_path):
    # 2200 veh/h in the one continuing lane at 0.9 x 12 m/s: gaps of ~18 m, none the ego
    # accepts; it stops before its lane ends, with nobody ahead in it (measured: stalled
    # at t = 22.65 s, 23.15 s, 23.30 s for seeds 1-3)
    traffic = '[traffic]\ncontext = "density"\ndensity_vphpl = 2200\nflow_speed_ratio = 0.9\n'
    sc = load_scenario(fn.scenario_file(tmp_path, corpus["forced_merge"], 40.0, traffic, speed_mps=12.0))
    result = run_scenario(sc, "mpc", seed=1)
    m, t = result.metrics, result.trace
    assert m["status"] == "stalled", m["reason"]
    assert "without a standing leader" in m["reason"]
    last_10s = t.iloc[-200:]
    assert (last_10s["vx_mps"] < 0.5).all() and last_10s["lead_gap_m"].isna().all()
    assert set(t["ref_edge_id"]) == {"ab"}  # stopped in the lane that ends, before the merge
    # at 1500 veh/h it waits 10 s, then merges: that run completes (not stalled)
    dense = load_scenario(fn.scenario_file(tmp_path, corpus["forced_merge"], 40.0, DENSE, speed_mps=12.0))
    assert run_scenario(dense, "mpc", seed=1).metrics["status"] == "completed"


PLUGIN_SCRIPT = """
import json, sys
sys.path.insert(0, {tests!r})
from pathlib import Path
import foreign_nets as fn
from predcomp.sim.cosim import run_scenario
from predcomp.learning.estimators import load_model
from predcomp.scenario import load_scenario
elm = {{"elm": load_model({model!r})}}
out = {{}}
for name, folder, duration_s, flow in {cases!r}:
    net = getattr(fn, name)(Path(folder))
    sc = load_scenario(fn.takeover_files(Path(folder) / "cfg", net, duration_s, flow))
    out[name] = {{c: run_scenario(sc, c, estimators=elm if c == "mpc+elm" else None).metrics
                 for c in {controllers!r}}}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def plugin_runs(tmp_path_factory, elm_model) -> dict[str, dict[str, dict]]:
    """Every net in plugin mode: a normal SUMO vehicle of a user's configuration (with a
    600 veh/h flow on its route) taken over, each controller; the zig-zag junction
    driven to its route's end. In a subprocess: libsumo may crash starting a simulation
    after a take-over in the same process."""
    root = tmp_path_factory.mktemp("plugin")
    cases = [(name, str(root / name), 40.0 if name == "zigzag_junction" else 12.0, 600.0)
             for name in BUILDERS]
    code = PLUGIN_SCRIPT.format(tests=str(Path(__file__).parent), model=str(elm_model), cases=cases,
                                controllers=CONTROLLERS)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name", list(BUILDERS))
def test_each_net_in_plugin_mode(plugin_runs, name):
    # the take-over ends at the vehicle's own route end on the zig-zag junction (394 m
    # from the start position: about 28 s of the 40)
    check_targets(plugin_runs[name], expect="route_end" if name == "zigzag_junction" else "completed")


def test_no_internal_links_run_was_off_road_at_the_first_junction_before(corpus, tmp_path):
    # the speed at the junctions of the lane-count changes: at least 14 m/s of the 25
    # (measured 14.3 m/s; 10.0 m/s before the curvature bound, and off_road at junction b)
    net = corpus["no_internal"]
    result = run_scenario(load_scenario(fn.scenario_file(tmp_path, net, 30.0)), "mpc")
    assert result.metrics["status"] == "completed", result.metrics["reason"]
    assert result.trace["vx_mps"].min() > 14.0
    assert any(is_junction_gap(e) for e in result.trace["ref_edge_id"].astype(str))


def test_validate_refuses_a_start_lane_the_ego_may_not_use(tmp_path, capsys):
    nodes = '<node id="a" x="0" y="0"/> <node id="b" x="500" y="0"/>'
    edges = ('<edge id="ab" from="a" to="b" numLanes="2" speed="20">'
             '<lane index="0" allow="bus"/></edge>')
    net = fn._netconvert(tmp_path, "bus", nodes, edges)
    fnet = fn.ForeignNet("bus", net, ("ab",), 0, 15.0)
    assert main(["validate", str(fn.scenario_file(tmp_path, fnet, 10.0))]) == 2
    err = capsys.readouterr().err
    assert "ego.start_lane: lane 'ab_0' does not allow the ego's class 'passenger' (it allows: bus)" in err
    ok = fn.ForeignNet("bus1", net, ("ab",), 1, 15.0)
    assert main(["validate", str(fn.scenario_file(tmp_path, ok, 10.0))]) == 0


def test_validate_counts_the_slowdown_for_curves(tmp_path):
    # a 300 m straight then a 90 deg arc of R 30 m (47 m) and 30 m more: 30 m/s x 14 s
    # = 420 m > the 360 m ahead, but the ego slows to sqrt(0.5 g x 30 m) = 12.1 m/s for the arc
    arc = " ".join(f"{300 + 30 * np.sin(p):.3f},{30 - 30 * np.cos(p):.3f}"
                   for p in np.linspace(0.0, np.pi / 2, 24))
    nodes = '<node id="a" x="0" y="0"/> <node id="b" x="330" y="60"/>'
    edges = f'<edge id="ab" from="a" to="b" numLanes="1" speed="30" shape="0,0 {arc} 330,60"/>'
    net = fn._netconvert(tmp_path, "curve", nodes, edges)
    fnet = fn.ForeignNet("curve", net, ("ab",), 0, 30.0)
    assert main(["validate", str(fn.scenario_file(tmp_path, fnet, 14.0))]) == 0
    assert main(["validate", str(fn.scenario_file(tmp_path, fnet, 30.0))]) == 2


def test_lane_jog_taper_keeps_the_right_edge_off_the_path(corpus, monkeypatch):
    # the right lanes' edge jogs 1.6 m left over a zero-radius junction (b) and back (c); the
    # smoothed path takes the jog over about a window, so per edge the lanes' edge comes
    # within 0.9 m of it (measured 0.86 m: a 1.8 m wide car centred on the path is over it);
    # the taper (hull of both edges' lanes within 10 m of the joint) keeps 1.4 m
    import predcomp.road.drivable as drivable

    net = corpus["lane_jog"]
    sumo_net = read_net(net.net_file)
    path = lane_centre_path(sumo_net, list(net.route), 0)
    span = drivable.drivable_span(path, sumo_net)
    assert (span.right_m > -drivable.NO_LIMIT_M).all()
    assert -span.right_m.max() > 1.4  # measured 1.43
    monkeypatch.setattr(drivable, "TAPER_MAX_TURN_DEG", -1.0)  # no taper anywhere
    lanes_only = drivable.drivable_polygons(sumo_net, list(net.route))
    right, _ = drivable.ray_spans(path.x_m[1:-1], path.y_m[1:-1], path.heading_rad[1:-1], lanes_only)
    assert -right.max() < 0.9


def test_kinked_junction_area_is_bounded_by_its_outline(corpus):
    # the 60 deg corner: no taper (a turn, not a jog), the junction bounded by its outline
    # and internal lanes (before: no limit on junctions), both sides within the road's width
    from predcomp.road.drivable import drivable_span

    net = corpus["kinked_junction"]
    sumo_net = read_net(net.net_file)
    path = lane_centre_path(sumo_net, list(net.route), 0)
    span = drivable_span(path, sumo_net)
    at_b = np.array([str(e).startswith(":b") for e in path.edge_id])
    assert at_b.any()
    # two 3.2 m lanes: 6.4 m across; in the corner up to the outline's diagonal (measured 6.81 m)
    width = span.left_m - span.right_m
    assert (width[at_b] < 8.0).all() and (width > 6.3).all()


def test_junction_gap_steps_without_a_sumo_lane_are_driven_and_counted(corpus, tmp_path, monkeypatch):
    import predcomp.sim.session as session

    sc = load_scenario(fn.scenario_file(tmp_path, corpus["gaps_after_merge"], 15.0))
    result = run_scenario(sc, "mpc")
    m, t = result.metrics, result.trace
    assert m["status"] == "completed", m["reason"]
    # SUMO had no lane for the ego at both gaps (measured 14 steps), the car on its path (3.6 cm)
    unplaced = t["sumo_edge_id"].astype(str) == ""
    assert m["sumo_unplaced_steps"] == int(unplaced.sum()) > 10
    assert t.loc[unplaced, "lat_err_m"].abs().max() < 0.05
    gaps = sorted({e for e in t.loc[unplaced, "ref_edge_id"].astype(str) if is_junction_gap(e)})
    assert gaps == [":b#gap", ":c#gap"]
    # without the margin beyond the connector SUMO's view ends the run (at the first gap,
    # right after the merge), naming the place
    monkeypatch.setattr(session, "JUNCTION_GAP_MARGIN_M", 0.0)
    short = run_scenario(sc, "mpc").metrics
    assert short["status"] == "off_road", short["reason"]
    assert "SUMO has the ego off the road" in short["reason"] and "along its path on edge" in short["reason"]


def test_leaving_a_foreign_road_still_ends_off_road_naming_the_place(corpus, tmp_path):
    # a lane change to the right out of the rightmost lane (refused in a file, changed in
    # memory) on the lane-jog net's first edge
    import dataclasses

    extra = '[reference]\nmaneuver = "lane_change"\nstart_s_m = 20.0\nlength_m = 60.0\ndirection = "left"\n'
    sc = load_scenario(fn.scenario_file(tmp_path, corpus["lane_jog"], 10.0, extra))
    sc = dataclasses.replace(sc, reference=dataclasses.replace(sc.reference, direction="right"))
    result = run_scenario(sc, "mpc")
    reason = result.metrics["reason"]
    assert result.metrics["status"] == "off_road", reason
    assert PP_OFF_ROAD in reason and "along its path on edge 'ab' lane 0" in reason
    tr = result.trace
    assert 0.0 < tr["off_road_overhang_m"].iloc[-1] < 0.5  # one step past the edge
    assert (tr["off_road_overhang_m"].iloc[:-1] <= 0.0).all()


def test_a_polyline_of_corners_becomes_a_curve(corpus, monkeypatch):
    # corners every 25 m on a 600 m arc, 0.4 m off it: the curvature-bounded fit waves
    # about the arc's 1/600 m; the dκ/ds bound (2 m/s³ at 27 m/s over the geometry's) smooths it
    import predcomp.road.road as road

    net = corpus["osm_corners"]
    sumo_net = read_net(net.net_file)
    path = lane_centre_path(sumo_net, list(net.route), 0)
    monkeypatch.setattr(road, "CURVATURE_RATE_SLACK_1PM2", np.inf)  # no dκ/ds bound
    wave = lane_centre_path(sumo_net, list(net.route), 0)
    on_arc = (path.s_m > 200.0) & (path.s_m < 550.0)
    k, k_wave = path.curvature_1pm[on_arc], wave.curvature_1pm[on_arc]
    # measured: the wave spans -0.0022..0.0072 1/m, the bounded path -0.0003..0.0040
    assert k_wave.min() < -0.0015 and k_wave.max() > 0.006
    assert k.min() > -0.001 and k.max() < 0.005
    # and its dκ/ds halves (measured 4.4e-4 against 9.2e-4 1/m²)
    rate = np.abs(np.gradient(k, path.s_m[on_arc])).max()
    assert rate < 0.6 * np.abs(np.gradient(k_wave, wave.s_m[on_arc])).max()


def test_shipped_paths_need_no_curvature_rate_refit(monkeypatch):
    # the dκ/ds bound flags no sample on any shipped route: their paths are bit for bit those
    # without it
    import predcomp.road.road as road
    from test_road import ROUTES, net_path

    paths = {r: lane_centre_path(read_net(net_path(r[0])), list(r[1]), r[2]) for r in ROUTES}
    monkeypatch.setattr(road, "CURVATURE_RATE_SLACK_1PM2", np.inf)
    for (name, route, lane), path in paths.items():
        plain = lane_centre_path(read_net(net_path(name)), list(route), lane)
        for field in ("s_m", "x_m", "y_m", "heading_rad", "curvature_1pm"):
            assert np.array_equal(getattr(path, field), getattr(plain, field)), (name, route, lane, field)
