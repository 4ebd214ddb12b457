"""The README's Python snippets run as written (in a directory holding the files they name)."""

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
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
    [snippet] = [b for b in readme_blocks("python", "Python API") if "result.trace " in b]
    monkeypatch.chdir(REPO)  # its scenario path is relative to the repository
    scope: dict = {}
    exec(compile(snippet, "README.md (Python API)", "exec"), scope)  # noqa: S102 - our README
    result = scope["result"]
    assert result.metrics["status"] == "completed", result.metrics["reason"]
    assert len(result.trace) == 200  # 10 s at 0.05 s


def test_own_controller_snippet_runs(monkeypatch, capsys):
    [snippet] = [b for b in readme_blocks("python", "Python API") if "class CurvaturePursuit" in b]
    monkeypatch.chdir(REPO)
    scope: dict = {}
    exec(compile(snippet, "README.md (Your own controller)", "exec"), scope)  # noqa: S102 - our README
    mine, mpc = scope["mine"], scope["mpc"]
    assert mine.metrics["status"] == "completed", mine.metrics["reason"]
    assert mine.metrics["controller"] == "curvature-pursuit"
    assert len(mine.trace) == len(mpc.trace) == 200
    # measured 0.094 m (the MPC 0.049 m): a working law, not a tuned one
    assert 0.02 < mine.metrics["rms_lat_err_m"] < 0.3
    assert "curvature-pursuit" in capsys.readouterr().out


def test_own_estimator_snippet_runs(monkeypatch):
    [snippet] = [b for b in readme_blocks("python", "Python API") if "class RidgeEstimator" in b]
    monkeypatch.chdir(REPO)
    scope: dict = {}
    exec(compile(snippet, "README.md (Your own estimator)", "exec"), scope)  # noqa: S102 - our README
    result = scope["result"]
    assert result.metrics["status"] == "completed", result.metrics["reason"]
    hat = result.trace["pred_err_hat_m"].to_numpy(dtype=float)
    assert np.isfinite(hat).all() and np.abs(hat).max() > 1e-4  # the user's estimate was used
    assert result.metrics["rms_lat_err_m"] < 0.1  # measured 0.046 m


def test_own_controller_batch_and_report_commands_run(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    from predcomp.cli import main

    [block] = [b for b in readme_blocks("bash", "Python API") if "examples.lookahead_pursuit" in b]
    monkeypatch.chdir(REPO)  # "from the repository root"
    out = tmp_path / "own"
    for line in block.strip().splitlines():
        argv = shlex.split(line.replace("results/own", str(out)))
        assert argv[0] == "predcomp"
        assert main(argv[1:]) == 0, line
    label = "examples.lookahead_pursuit:make_controller(lookahead_s=0.9)"
    metrics = pd.read_csv(out / "metrics.csv")
    assert sorted(set(metrics["controller"])) == sorted({"mpc", label})
    assert (metrics["status"] == "completed").all()
    report = (out / "report.md").read_text()
    assert f"`{label}` − `mpc`" in report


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
