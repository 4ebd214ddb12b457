"""Tests for predcomp.road.netgen / predcomp.road.nets and the committed networks in sumo_nets/.

Tests marked ``sumo`` run netconvert or the sumo binary from the eclipse-sumo wheel.
Regenerate the committed sources and nets with ``predcomp nets generate && predcomp nets build``.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from predcomp.cli import main
from predcomp.errors import NetBuildError, UsageError
from predcomp.road import netgen, nets
from predcomp.road.road import edge_info, lane_centre_path, read_net

NETS = Path(__file__).resolve().parents[1] / "sumo_nets"
NAMES = list(netgen.NETWORKS)


def test_folder_names_are_the_road_types() -> None:
    assert set(NAMES) == {"motorway_straight", "motorway_curve", "rural_sbend", "motorway_onramp", "exit_loop_ramp", "constant_radius"}
    assert [p.name for p in nets.net_folders(NETS)] == sorted(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_committed_sources_equal_netgen_output(name: str) -> None:
    rendered = netgen.render_sources(netgen.NETWORKS[name]())
    assert rendered == netgen.render_sources(netgen.NETWORKS[name]())  # deterministic
    for fname, text in rendered.items():
        assert (NETS / name / fname).read_text(encoding="utf-8") == text, f"{fname} is stale: run `predcomp nets generate`"


@pytest.mark.parametrize("name", NAMES)
def test_built_nets_have_explicit_widths_and_speeds(name: str) -> None:
    spec = netgen.NETWORKS[name]()
    info = edge_info(read_net(NETS / name / f"{name}.net.xml"))
    assert set(info.edges) == {e.id for e in spec.edges}
    for e in spec.edges:
        built = info.edges[e.id]
        assert built.lane_count == e.num_lanes
        assert all(3.5 <= w <= 3.75 for w in built.lane_widths_m)
        assert built.speed_mps == pytest.approx(e.speed_mps, abs=1e-3)


def _speeds(name: str) -> dict[str, float]:
    return {e.id: e.speed_mps for e in netgen.NETWORKS[name]().edges}


def test_road_type_requirements() -> None:
    kmh = 1 / 3.6
    ms = netgen.motorway_straight()
    assert sum(e.shape[-1, 0] - e.shape[0, 0] for e in ms.edges) >= 1500.0 and len(ms.edges) >= 3
    assert all(e.num_lanes == 3 and e.width_m == 3.75 and e.speed_mps == pytest.approx(130 * kmh) for e in ms.edges)
    mc = {e.id: e for e in netgen.motorway_curve().edges}
    assert mc["curve"].design_radius_m == pytest.approx(600.0) and mc["curve"].speed_mps < mc["approach"].speed_mps
    assert mc["approach"].speed_mps == pytest.approx(120 * kmh)
    rs = {e.id: e for e in netgen.rural_sbend().edges}
    assert all(e.num_lanes == 1 and e.width_m == 3.5 for e in rs.values())
    for d in ("east", "west"):
        assert rs[f"{d}_approach"].speed_mps == pytest.approx(100 * kmh)
        for b in ("bend1", "bend2"):
            assert rs[f"{d}_{b}"].speed_mps == pytest.approx(70 * kmh)
            assert 100.0 <= rs[f"{d}_{b}"].design_radius_m + 1.75 + 1e-6 and rs[f"{d}_{b}"].design_radius_m - 1.75 <= 200.0
    ex = {e.id: e for e in netgen.exit_loop_ramp().edges}
    assert 50.0 <= ex["loop"].design_radius_m <= 80.0 and ex["loop"].speed_mps == pytest.approx(40 * kmh)
    cr = {e.id: e for e in netgen.constant_radius().edges}
    assert cr["curve"].design_radius_m == pytest.approx(100.0) and cr["curve"].num_lanes == 2


def test_onramp_has_an_acceleration_lane_that_ends() -> None:
    info = edge_info(read_net(NETS / "motorway_onramp" / "motorway_onramp.net.xml"))
    merge = info.edges["merge"]
    assert merge.lane_count == 3 and info.edges["upstream"].lane_count == 2 and info.edges["downstream"].lane_count == 2
    assert merge.lane_successors[0] == ()  # acceleration lane ends
    assert ("merge", 0) in info.edges["ramp"].lane_successors[0]
    assert all(ls for ls in merge.lane_successors[1:])


def test_constant_radius_turns_more_than_270_degrees_on_its_arc() -> None:
    net = read_net(NETS / "constant_radius" / "constant_radius.net.xml")
    p = lane_centre_path(net, ["approach", "curve", "exit"], 0)
    on_arc = np.abs(p.curvature_1pm * 100.0 - 1.0) < 0.01
    turned = float(np.sum(p.curvature_1pm[:-1][on_arc[:-1]] * np.diff(p.s_m)[on_arc[:-1]]))
    assert math.degrees(turned) >= 265.0  # the arc is 270°; the spline rounds ~±5 m at its ends
    assert math.degrees(p.heading_rad[-1] - p.heading_rad[0]) == pytest.approx(270.0 + math.degrees(0.4), abs=0.05)


def test_compare_ignores_comments_and_reports_changes(tmp_path: Path) -> None:
    a = tmp_path / "a.net.xml"
    b = tmp_path / "b.net.xml"
    a.write_text('<?xml version="1.0"?>\n<!-- generated on 2020 -->\n<net>\n  <edge id="x" speed="1"/>\n</net>\n')
    b.write_text('<?xml version="1.0"?>\n<!-- generated on 2026\n by someone -->\n<net>\n  <edge id="x" speed="1"/>\n</net>\n')
    assert nets.compare_net_files(a, b) == []
    b.write_text('<?xml version="1.0"?>\n<net>\n  <edge id="x" speed="2"/>\n</net>\n')
    diff = nets.compare_net_files(a, b)
    assert any('speed="2"' in line for line in diff) and any('speed="1"' in line for line in diff)
    assert "missing" in nets.compare_net_files(tmp_path / "nope.net.xml", b)[0]


def test_net_folders_rejects_empty_root(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="no network folders"):
        nets.net_folders(tmp_path)
    with pytest.raises(UsageError, match="not a directory"):
        nets.net_folders(tmp_path / "missing")


def test_generate_writes_every_network(tmp_path: Path) -> None:
    assert main(["nets", "generate", str(tmp_path)]) == 0
    assert sorted(p.name for p in nets.net_folders(tmp_path)) == sorted(NAMES)
    for name in NAMES:
        assert {p.name for p in (tmp_path / name).iterdir()} == {
            f"{name}.{s}" for s in ("nod.xml", "edg.xml", "con.xml", "typ.xml", "netccfg")
        }
    with pytest.raises(UsageError, match="unknown network"):
        netgen.generate_all(tmp_path, ["no_such_road"])


# --------------------------------------------------------------------------- needs netconvert / sumo


@pytest.mark.sumo
def test_committed_nets_equal_a_fresh_build() -> None:
    results = nets.check_all(NETS)
    assert [r.name for r in results] == sorted(NAMES)
    bad = {r.name: r.differences for r in results if not r.ok}
    assert not bad, f"stale nets (run `predcomp nets build`): {bad}"


@pytest.mark.sumo
def test_two_builds_are_byte_identical(tmp_path: Path) -> None:
    folder = NETS / "rural_sbend"
    a = nets.build_net(folder, output=tmp_path / "a.net.xml")
    b = nets.build_net(folder, output=tmp_path / "b.net.xml")
    assert a.read_bytes() == b.read_bytes()
    assert b"generated on" not in a.read_bytes()  # volatile header stripped


@pytest.mark.sumo
def test_netconvert_failure_is_a_net_build_error_with_stderr(tmp_path: Path) -> None:
    bad = tmp_path / "broken"
    bad.mkdir()
    for f in (NETS / "motorway_straight").iterdir():
        if not f.name.endswith(".net.xml"):
            text = f.read_text().replace("motorway_straight", "broken").replace('from="west_end"', 'from="no_such_node"')
            (bad / f.name.replace("motorway_straight", "broken")).write_text(text)
    with pytest.raises(NetBuildError, match="(?s)netconvert failed.*no_such_node"):
        nets.build_net(bad)


@pytest.mark.sumo
def test_cli_check_reports_a_stale_net_and_build_fixes_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    shutil.copytree(NETS / "motorway_straight", tmp_path / "motorway_straight")
    net = tmp_path / "motorway_straight" / "motorway_straight.net.xml"
    net.write_text(net.read_text().replace('speed="36.111"', 'speed="30.000"', 1))
    assert main(["nets", "build", "--check", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "DIFF  motorway_straight" in out and 'speed="30.000"' in out
    assert main(["nets", "build", str(tmp_path)]) == 0
    assert main(["nets", "build", "--check", str(tmp_path)]) == 0
    assert "1 net(s) match a fresh build" in capsys.readouterr().out


def _sumo_binary() -> Path:
    return nets.find_netconvert().with_name("sumo")


@pytest.mark.sumo
@pytest.mark.parametrize("name", NAMES)
def test_sumo_drives_every_intended_route(name: str, tmp_path: Path) -> None:
    spec = netgen.NETWORKS[name]()
    rou = ['<routes>', '  <vType id="car" maxSpeed="40" length="4.5"/>']
    for i, r in enumerate(spec.routes):
        rou.append(
            f'  <vehicle id="{r.name}" type="car" depart="{10 * i}" departLane="{r.start_lane}" departSpeed="max">'
            f'<route edges="{" ".join(r.edges)}"/></vehicle>'
        )
    rou.append("</routes>")
    (tmp_path / "r.rou.xml").write_text("\n".join(rou) + "\n")
    trip = tmp_path / "trip.xml"
    cmd = [
        str(_sumo_binary()), "-n", str(NETS / name / f"{name}.net.xml"), "-r", str(tmp_path / "r.rou.xml"),
        "--tripinfo-output", str(trip), "--end", "600", "--no-step-log", "true", "--seed", "1",
        "--time-to-teleport", "-1",
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    arrived = {t.get("id"): t for t in ET.parse(trip).getroot().iter("tripinfo")}
    assert set(arrived) == {r.name for r in spec.routes}, proc.stderr
    for r in spec.routes:
        assert arrived[r.name].get("arrivalLane").rsplit("_", 1)[0] == r.edges[-1]
    assert "teleport" not in proc.stderr.lower()
