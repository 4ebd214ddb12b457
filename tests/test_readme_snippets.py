"""The README's Python snippets run as written (in a directory holding the files they name)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from predcomp.road.nets import find_netconvert

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]


def readme_blocks(language: str, section: str) -> list[str]:
    """The ``language`` code blocks of the README section whose heading contains ``section``."""
    text = (REPO / "README.md").read_text()
    m = re.search(rf"^#+ [^\n]*{re.escape(section)}[^\n]*\n(.*?)(?=^## )", text, re.S | re.M)
    if m is None:
        raise LookupError(f"README has no section {section!r}")
    return re.findall(rf"```{language}\n(.*?)```", m.group(1), re.S)


def test_python_api_snippet_runs(monkeypatch):
    [snippet] = [b for b in readme_blocks("python", "Python API") if "run_scenario" in b]
    monkeypatch.chdir(REPO)  # its scenario path is relative to the repository
    scope: dict = {}
    exec(compile(snippet, "README.md (Python API)", "exec"), scope)  # noqa: S102 - our README
    result = scope["result"]
    assert result.metrics["status"] == "completed", result.metrics["reason"]
    assert len(result.trace) == 200  # 10 s at 0.05 s


def city(d: Path, toml: str) -> None:
    """The files the plugin snippets name: my_city.sumocfg (no step length set: SUMO's
    1 s default, as a user's configuration may have) with a veh42, and takeover.toml."""
    (d / "c.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="b" x="300" y="0"/>'
                                 '<node id="c" x="500" y="40"/></nodes>')
    (d / "c.edg.xml").write_text('<edges><edge id="ab" from="a" to="b" numLanes="2" speed="20"/>'
                                 '<edge id="bc" from="b" to="c" numLanes="2" speed="20"/></edges>')
    subprocess.run([str(find_netconvert()), "-n", "c.nod.xml", "-e", "c.edg.xml", "-o", "my_city.net.xml",
                    "--no-turnarounds"], cwd=d, check=True, capture_output=True)
    (d / "my_city.rou.xml").write_text(
        '<routes><vType id="car" length="4.5"/><route id="r" edges="ab bc"/>'
        '<vehicle id="veh42" type="car" route="r" depart="1" departLane="0" departSpeed="max"/></routes>')
    (d / "my_city.sumocfg").write_text(
        '<configuration><input><net-file value="my_city.net.xml"/>'
        '<route-files value="my_city.rou.xml"/></input></configuration>')
    (d / "takeover.toml").write_text(toml)


def test_plugin_snippets_run(tmp_path):
    [toml] = readme_blocks("toml", "Plugin mode")
    [snippet] = readme_blocks("python", "Plugin mode")
    city(tmp_path, toml)
    # in a fresh process, as the README advises: libsumo may crash on a later start in a
    # process that has run a TakeOver (tests/test_plugin.py)
    report = ('\nimport json\nprint(json.dumps({"status": ego.outcome.status if ego.outcome else None, '
              '"rows": len(trace), "max_abs_lat_err_m": float(trace["lat_err_m"].abs().max())}))\n')
    (tmp_path / "snippet.py").write_text(snippet + report)
    proc = subprocess.run([sys.executable, "snippet.py"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = json.loads(proc.stdout.strip().splitlines()[-1])
    # the 500 m route at 15 m/s ends before the scenario's 60 s: the vehicle's own route end
    assert run["status"] == "route_end", run
    assert run["rows"] > 400  # about 33 s of driving at 0.05 s
    assert run["max_abs_lat_err_m"] < 0.3


def test_takeover_refuses_sumo_default_step_with_the_fix(tmp_path, monkeypatch):
    import libsumo

    from predcomp.errors import UsageError
    from predcomp.sim.plugin import TakeOver
    from predcomp.sim.sumo_bridge import sumo_binary

    [toml] = readme_blocks("toml", "Plugin mode")
    city(tmp_path, toml)
    monkeypatch.chdir(tmp_path)
    libsumo.start([str(sumo_binary()), "-c", "my_city.sumocfg", "--no-step-log", "true"])
    try:
        with pytest.raises(UsageError, match=r'steps 1 s .* "--step-length", "0.05"'):
            TakeOver(libsumo, "veh42", "takeover.toml")
    finally:
        libsumo.close()
