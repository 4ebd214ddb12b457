"""A user's controller and estimator: the import-path spec, the adapters in the loop (no
SUMO), and a controller of the user's own through `run`, `batch` (local and Dask) and
`report` (SUMO)."""

from __future__ import annotations

import dataclasses
import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.control.controller_spec import (
    check_controller_names,
    controller_label,
    parse_controller_spec,
    split_controllers,
)
from predcomp.errors import UsageError
from predcomp.learning.features import FEATURE_SETS, TARGETS
from predcomp.scenario import load_scenario
from predcomp.sim.driver import make_driver
from predcomp.sim.records import TIMING_COLUMNS

REPO = Path(__file__).resolve().parents[1]
HALF = REPO / "scenarios" / "paper_dlc_half_75kmh.toml"
EXAMPLE = "examples.lookahead_pursuit:make_controller(lookahead_s=0.9)"


# ------------------------------------------------------------------------------------
# The spec
# ------------------------------------------------------------------------------------

def test_spec_parses_arguments_and_has_one_canonical_label():
    a = parse_controller_spec("pkg.mod:make(b='x', a=1.5)")
    b = parse_controller_spec(" pkg.mod:make( a=1.5 ,b='x' )")
    assert (a.target, a.factory, a.arguments) == ("pkg.mod", "make", {"a": 1.5, "b": "x"})
    assert a.label == b.label == "pkg.mod:make(a=1.5, b='x')"
    assert a.hashed() == b.hashed() == {"import": "pkg.mod:make", "arguments": {"a": 1.5, "b": "x"}}
    assert parse_controller_spec("pkg.mod:make").label == "pkg.mod:make"
    assert parse_controller_spec("pkg.mod:Factory.create(gains=(1, 2))").arguments == {"gains": [1, 2]}


def test_spec_of_a_file_is_absolute_and_hashes_its_content(tmp_path, monkeypatch):
    (tmp_path / "mine.py").write_text("def make(setup):\n    return None\n")
    monkeypatch.chdir(tmp_path)
    spec = parse_controller_spec("mine.py:make")
    assert spec.target == str(tmp_path / "mine.py")
    before = spec.hashed()["file_sha256"]
    (tmp_path / "mine.py").write_text("def make(setup):\n    return 1\n")
    assert parse_controller_spec("mine.py:make").hashed()["file_sha256"] != before


@pytest.mark.parametrize("text, message", [
    ("pkg.mod:", "factory name"),
    (":make", "module:factory"),
    ("pkg.mod:make(1, 2)", "keyword arguments only"),
    ("pkg.mod:make(a=open('x'))", "only literals"),
    ("pkg.mod:make(a=)", "not valid Python"),
    ("pkg.mod:make(a=1", "factory name"),
    ("missing.py:make", "file not found"),
    ("pkg-mod:make", "neither a dotted module name"),
])
def test_bad_specs_say_what_is_wrong(text, message):
    with pytest.raises(UsageError, match=message):
        parse_controller_spec(text)


def test_controller_lists_split_outside_parentheses_and_names_are_checked():
    assert split_controllers("mpc, a.b:f(x=1, y=[1, 2], s='p,q'),stanley") == [
        "mpc", "a.b:f(x=1, y=[1, 2], s='p,q')", "stanley"]
    assert check_controller_names(["mpc", "a.b:f( x=1 )"]) == ["mpc", "a.b:f(x=1)"]
    with pytest.raises(UsageError, match="unknown 'mcp'.*did you mean 'mpc'"):
        check_controller_names(["mcp"])


# ------------------------------------------------------------------------------------
# The adapters in the loop (no SUMO)
# ------------------------------------------------------------------------------------

def drive(scenario, controller, steps=100, estimators=None):
    driver = make_driver(scenario, controller, estimators=estimators)
    rows = []
    for _ in range(steps):
        row, outcome = driver.step()
        rows.append(row)
        assert outcome is None
    return pd.DataFrame(rows), driver


class Replay:
    """A controller that records its calls and steers like the built-in pure pursuit."""

    name = "replay"

    def __init__(self, setup):
        from predcomp.control.baselines import PurePursuit

        self.law = PurePursuit(wheelbase_m=setup.plant_model.wheelbase_m, cg_to_rear_m=setup.plant_model.cg_to_rear_m,
                               steer_max_rad=setup.steer_max_rad)
        self.times: list[float] = []
        self.stations: list[int] = []

    def step(self, state, ref, time_s):
        self.times.append(time_s)
        self.stations.append(ref.size)
        return float(self.law.step(state, ref))


def test_a_user_controller_drives_like_the_stack_it_reimplements():
    sc = load_scenario(HALF)
    made: list[Replay] = []

    def factory(setup):
        made.append(Replay(setup))
        return made[-1]

    own, driver = drive(sc, factory)
    builtin, _ = drive(sc, "pure-pursuit")
    cols = [c for c in own.columns if c not in TIMING_COLUMNS]
    pd.testing.assert_frame_equal(own[cols], builtin[cols])
    replay = made[0]
    assert replay.times == pytest.approx([0.05 * k for k in range(100)])  # the run's clock, s
    assert set(replay.stations) == {sc.mpc.horizon_steps + 1}
    assert controller_label(factory) == "factory" and driver.controller.name == "replay"


def test_a_user_controller_with_a_prediction_fills_the_error_columns():
    from predcomp.control.external import SteeringCommand

    sc = load_scenario(HALF)

    class Holding:
        name = "holding"

        def step(self, state, ref, time_s):
            # predicts the state unchanged: the logged error is the state's own one-step change
            path = np.column_stack([ref.x_m, ref.y_m])
            return SteeringCommand(steer_rad=math.nan if time_s < 0.1 else 0.0, predicted_next=state,
                                   predicted_path_xy_m=path)

    trace, driver = drive(sc, Holding(), steps=20)
    dx = trace["x_m"].shift(-1) - trace["x_m"]
    assert np.allclose(trace["pred_err_x_m"].iloc[:-1], dx.iloc[:-1], atol=1e-9)
    assert trace["steer_cmd_rad"].iloc[0] == trace["steer_actual_rad"].iloc[0]  # NaN: held
    assert driver.predicted_path_xy_m.shape == (sc.mpc.horizon_steps + 1, 2)


class ConstantEstimator:
    """A user's estimator: the same error for every row, with an optional uncertainty."""

    feature_names = FEATURE_SETS["paper"]
    target_names = TARGETS

    def __init__(self, value, std=None):
        self.value, self.std = value, std
        if std is not None:
            self.predict_std = lambda x: np.full((len(x), len(TARGETS)), std)

    def predict(self, x):
        return np.full((len(x), len(TARGETS)), self.value)


def test_a_user_estimator_compensates_as_a_predcomp_model_of_the_same_function():
    from test_compensator import constant_model

    sc = load_scenario(HALF)
    own, _ = drive(sc, "mpc+elm", estimators={"elm": ConstantEstimator(0.01)})
    ours, _ = drive(sc, "mpc+elm", estimators={"elm": constant_model(0.01)})
    cols = [c for c in own.columns if c not in TIMING_COLUMNS]
    pd.testing.assert_frame_equal(own[cols], ours[cols])
    assert own["steer_comp_rad"].abs().max() > 1e-3  # the estimate acted


def test_a_user_estimators_uncertainty_sets_the_noise_floor():
    sc = load_scenario(HALF)
    sc = dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator, estimate_floor_scale=1.0))
    sure, _ = drive(sc, "mpc+elm", steps=40, estimators={"elm": ConstantEstimator(0.01, std=0.004)})
    unsure, _ = drive(sc, "mpc+elm", steps=40, estimators={"elm": ConstantEstimator(0.01, std=0.02)})
    assert unsure["steer_comp_rad"].abs().max() == 0.0  # below its own uncertainty: no action
    assert sure["steer_comp_rad"].abs().max() > 1e-3
    assert np.allclose(unsure["pred_err_hat_m"], 0.01)  # the trace keeps the estimate itself


def test_a_bad_user_estimator_is_refused_before_it_runs():
    class NoTargets:
        feature_names = ("vx_mps",)
        target_names = ("lateral",)

        def predict(self, x):
            return x

    with pytest.raises(UsageError, match="target_names must be"):
        make_driver(load_scenario(HALF), "mpc+elm", estimators={"elm": NoTargets()})


# ------------------------------------------------------------------------------------
# Through the CLI, batch (local and Dask) and report (SUMO)
# ------------------------------------------------------------------------------------

@pytest.fixture
def short(tmp_path):
    """A 4 s copy of the rural S-bend, in its own folder (its net resolved from the repository)."""
    text = (REPO / "scenarios" / "rural_sbend.toml").read_text().replace("duration_s = 40.0", "duration_s = 4.0")
    text = text.replace('net = "sumo_nets/', f'net = "{REPO}/sumo_nets/')
    path = tmp_path / "sbend_short.toml"
    path.write_text(text)
    return path


@pytest.mark.sumo
@pytest.mark.slow
def test_cli_run_takes_a_user_controller_and_refuses_foreign_out(short, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)  # the example is importable from here
    out = tmp_path / "run"
    assert main(["run", str(short), "--out", str(out), "--controller", EXAMPLE]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed" and m["controller"] == EXAMPLE
    assert m["rms_lat_err_m"] < 0.5
    assert main(["run", str(short), "--out", str(out), "--controller", EXAMPLE]) == 0  # its own result
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["run", str(short), "--out", str(out)]) == 2
    assert "not empty and not an earlier `predcomp run` result (it holds notes.txt)" in capsys.readouterr().err
    assert main(["run", str(short), "--out", str(out), "--overwrite"]) == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert main(["run", str(short), "--out", str(tmp_path / "x"), "--controller", "examples.nothing:make"]) == 2
    assert "cannot import module 'examples.nothing'" in capsys.readouterr().err
    assert main(["run", str(short), "--out", str(tmp_path / "x"),
                 "--controller", "examples.lookahead_pursuit:make_controller(lookahead=1)"]) == 2
    assert "unexpected keyword argument 'lookahead'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.sumo
@pytest.mark.slow
def test_user_controller_through_batch_local_and_dask_and_report(short, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.chdir(REPO)
    other = "examples.lookahead_pursuit:make_controller(lookahead_s=1.2)"
    args = [str(short), "--contexts", "free", "--seeds", "1,2", "--controllers", f"mpc,{EXAMPLE},{other}",
            "--no-progress"]
    local, dask = tmp_path / "local", tmp_path / "dask"
    assert main(["batch", *args, "--out", str(local), "--workers", "2"]) == 0
    assert main(["batch", *args, "--out", str(dask), "--workers", "2", "--executor", "dask"]) == 0
    a = pd.read_csv(local / "metrics.csv")
    b = pd.read_csv(dask / "metrics.csv")
    assert (local / "metrics.csv").read_bytes() == (dask / "metrics.csv").read_bytes()
    assert sorted(set(a["controller"])) == sorted({"mpc", EXAMPLE, other})
    assert (a["status"] == "completed").all(), a[["controller", "status", "reason"]]
    assert a["run_id"].nunique() == 6  # the arguments are part of the id
    own = a[a["controller"] == EXAMPLE]
    assert (own["rms_lat_err_m"] > a[a["controller"] == "mpc"]["rms_lat_err_m"].max()).all()
    assert len(b) == 6
    # resume: nothing reruns
    before = {p: p.stat().st_mtime_ns for p in (local / "runs").glob("*/metrics.json")}
    assert main(["batch", *args, "--out", str(local), "--workers", "2"]) == 0
    assert {p: p.stat().st_mtime_ns for p in (local / "runs").glob("*/metrics.json")} == before
    assert main(["report", str(dask)]) == 0
    report = (dask / "report.md").read_text()
    assert f"`{EXAMPLE}` − `mpc`" in report and "`mpc` RMS, cm" in report


@pytest.mark.sumo
@pytest.mark.slow
def test_takeover_drives_with_a_user_controller_object(tmp_path):
    import subprocess
    import sys

    from test_readme_snippets import city

    toml = textwrap.dedent('''\
        road_type = "other"
        sumocfg = "my_city.sumocfg"
        duration_s = 60.0
        [ego]
        take_over = "veh42"
        speed_mps = 15.0
        ''')
    city(tmp_path, toml)
    script = textwrap.dedent(f'''\
        import json, sys
        sys.path.insert(0, {str(REPO)!r})
        import libsumo as traci
        from predcomp import TakeOver
        from examples.lookahead_pursuit import make_controller

        calls = []
        def factory(setup):
            made = make_controller(setup, lookahead_s=0.9)
            step = made.step
            made.step = lambda state, ref, time_s: calls.append(time_s) or step(state, ref, time_s)
            return made

        traci.start(["sumo", "-c", "my_city.sumocfg", "--step-length", "0.05", "--lateral-resolution", "0.5"])
        ego = TakeOver(traci, "veh42", "takeover.toml", controller=factory)
        while traci.simulation.getMinExpectedNumber() > 0 and not ego.outcome:
            traci.simulationStep()
            ego.step()
        trace = ego.trace()
        traci.close()
        print(json.dumps({{"status": ego.outcome.status if ego.outcome else None, "rows": len(trace),
                          "calls": len(calls), "qp": sorted(set(trace["qp_status"])),
                          "max_abs_lat_err_m": float(trace["lat_err_m"].abs().max())}}))
        ''')
    (tmp_path / "drive.py").write_text(script)
    proc = subprocess.run([sys.executable, "drive.py"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = json.loads(proc.stdout.strip().splitlines()[-1])
    assert run["status"] == "route_end", run
    assert run["calls"] == run["rows"] > 400 and run["qp"] == ["none"]
    assert run["max_abs_lat_err_m"] < 1.0  # measured 0.51 m: pure pursuit cuts the bends


@pytest.mark.sumo
def test_show_path_draws_and_replaces_one_polygon():
    import libsumo

    from predcomp.sim.sumo_bridge import SumoBridge, SumoOptions

    with SumoBridge.start(REPO / "sumo_nets" / "rural_sbend" / "rural_sbend.net.xml", SumoOptions()) as sim:
        sim.show_path([(0.0, 0.0), (10.0, 1.0), (math.nan, 2.0), (20.0, 3.0)])
        assert [tuple(p) for p in libsumo.polygon.getShape("predcomp.predicted_path")] == [
            (0.0, 0.0), (10.0, 1.0), (20.0, 3.0)]
        sim.show_path(np.array([[1.0, 1.0], [2.0, 2.0]]))
        sim.show_path([(5.0, 5.0)])  # too short: the last path stays
        assert [tuple(p) for p in libsumo.polygon.getShape("predcomp.predicted_path")] == [(1.0, 1.0), (2.0, 2.0)]
        assert list(libsumo.polygon.getIDList()) == ["predcomp.predicted_path"]


def test_a_user_controller_that_raises_is_named_with_the_time():
    class Broken:
        name = "broken"

        def step(self, state, ref, time_s):
            if time_s > 0.2:
                raise ZeroDivisionError("division by zero")
            return 0.0

    with pytest.raises(UsageError, match=r"controller 'broken' raised ZeroDivisionError at t = 0.25 s"):
        drive(load_scenario(HALF), Broken(), steps=10)

    class Wrong:
        name = "wrong"

        def step(self, state, ref, time_s):
            return "left"

    with pytest.raises(UsageError, match="must return a float or a SteeringCommand, got str"):
        drive(load_scenario(HALF), Wrong(), steps=1)
