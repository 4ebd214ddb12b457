"""Batch runs: expansion and ids, identical metrics.csv for every executor, resume after a
SIGKILL, failed runs as rows (a raising run, a worker process that dies), contexts in SUMO.

Short scenarios (3 s) on the shipped straight motorway net keep the file fast. Identical
means two batches run here, on the same machine: never a stored file, whose last bits
would hold only on the CPU that wrote it.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.errors import ScenarioError, UsageError
from predcomp.experiments import batch_plan, batch_store
from predcomp.experiments.batch import run_batch
from predcomp.experiments.batch_plan import plan_batch
from predcomp.experiments.contexts import parse_context
from predcomp.experiments.executors import execute_run

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
RAMP_NET = REPO / "sumo_nets" / "motorway_onramp" / "motorway_onramp.net.xml"

SHORT = f"""
name = "short"
road_type = "motorway_straight"
net = "{NET}"
duration_s = 3.0
[ego]
speed_mps = 25.0
route = ["approach", "main", "exit"]
start_lane = 1
start_pos_m = 20.0
[mpc.mismatch]
cg_shift_m = 0.25
cornering_stiffness_scale = 1.3
[sweep]
ego.speed_mps = [20.0, 25.0]
"""

RAMP = f"""
name = "ramp"
road_type = "motorway_onramp"
net = "{RAMP_NET}"
duration_s = 3.0
[ego]
speed_mps = 20.0
route = ["ramp", "merge", "downstream"]
start_lane = 0
start_pos_m = 20.0
"""

CONTROLLERS = ["mpc,stanley"]
CONTEXTS = ["free,cut_in,lead_brake"]
SEEDS = [1, 2]


def _scenarios(folder: Path, ramp: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "short.toml").write_text(SHORT)
    if ramp:
        (folder / "ramp.toml").write_text(RAMP)
    return folder


@pytest.fixture(scope="module")
def scen_dir(tmp_path_factory) -> Path:
    return _scenarios(tmp_path_factory.mktemp("scenarios"))


@pytest.fixture(scope="module")
def plan(scen_dir):
    return plan_batch([scen_dir], CONTROLLERS, CONTEXTS, SEEDS)


@pytest.fixture(scope="module")
def reference(plan, tmp_path_factory) -> Path:
    """The uninterrupted serial batch every other result is compared with."""
    out = tmp_path_factory.mktemp("serial")
    result = run_batch(plan, out, executor="serial")
    assert result.ran == len(plan.runs) == 24
    return out


# ---------------------------------------------------------------- expansion and ids

def test_expansion_order_and_parameters(plan):
    runs = plan.runs
    assert len(runs) == 2 * 3 * 2 * 2  # sweep points x contexts x controllers x seeds
    keys = [(dict(r.sweep)["ego.speed_mps"], r.context, r.controller, r.seed) for r in runs]
    assert keys[:4] == [(20.0, "free", "mpc", 1), (20.0, "free", "mpc", 2),
                        (20.0, "free", "stanley", 1), (20.0, "free", "stanley", 2)]
    assert keys[-1] == (25.0, "lead_brake", "stanley", 2)
    # the sweep value and the context really are in the resolved scenario
    r = runs[-1]
    assert r.scenario.ego.speed_mps == 25.0
    assert r.scenario.traffic.context == "events"
    assert r.scenario.traffic.events[0].kind == "lead_brake"
    assert r.scenario.seed == 2


def test_run_ids_are_content_hashes(plan, scen_dir, tmp_path):
    ids = [r.run_id for r in plan.runs]
    assert len(set(ids)) == len(ids)
    assert all(len(i) == 12 and int(i, 16) >= 0 for i in ids)
    again = plan_batch([scen_dir], CONTROLLERS, CONTEXTS, SEEDS)
    assert [r.run_id for r in again.runs] == ids  # stable across expansions
    # a copy of the scenario in another folder is the same spec: same ids
    other = _scenarios(tmp_path / "copy")
    assert [r.run_id for r in plan_batch([other], CONTROLLERS, CONTEXTS, SEEDS).runs] == ids
    # changing any value of the scenario changes every id
    (other / "short.toml").write_text(SHORT.replace("cg_shift_m = 0.25", "cg_shift_m = 0.3"))
    changed = [r.run_id for r in plan_batch([other], CONTROLLERS, CONTEXTS, SEEDS).runs]
    assert not set(changed) & set(ids)


def test_context_not_applicable_is_skipped_not_run(tmp_path):
    folder = _scenarios(tmp_path / "s", ramp=True)
    p = plan_batch([folder], ["mpc"], ["free,cut_in,merge"], [1])
    got = {(r.scenario_name, r.context) for r in p.runs}
    assert got == {("ramp", "free"), ("ramp", "merge"), ("short", "free"), ("short", "cut_in")}
    skipped = {(s.scenario_name, s.context): s.reason for s in p.skipped}
    assert "lane beside" in skipped[("ramp", "cut_in")]
    assert "motorway_onramp only" in skipped[("short", "merge")]
    assert set(skipped) == {("ramp", "cut_in"), ("short", "merge")}


def test_composed_context_resolves_both_parts(tmp_path):
    folder = _scenarios(tmp_path / "s")
    p = plan_batch([folder], ["mpc"], ["light+lead_brake"], [3])
    traffic = p.runs[0].scenario.traffic
    assert traffic.context == "density" and traffic.density_vphpl == 600.0
    assert [e.kind for e in traffic.events] == ["lead_brake"]
    with pytest.raises(UsageError, match="two traffic densities"):
        parse_context("light+dense")
    with pytest.raises(UsageError, match="did you mean 'cut_in'"):
        plan_batch([folder], ["mpc"], ["cutin"], [1])


def test_seeded_event_onsets_differ_between_seeds_and_repeat(plan):
    onsets = {}
    for r in plan.runs:
        if r.context == "cut_in" and r.controller == "mpc":
            onsets.setdefault(r.seed, set()).add(r.scenario.traffic.events[0].onset_s)
    assert onsets[1] != onsets[2]  # jittered from the seed
    assert all(len(v) == 1 for v in onsets.values())  # same seed, same onset at both speeds


def test_sweep_combination_problems_name_the_point(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    # each value is valid alone, the combination drives past the end of the route
    (folder / "long.toml").write_text(SHORT.replace(
        "ego.speed_mps = [20.0, 25.0]", "ego.speed_mps = [20.0, 60.0]\nduration_s = [3.0, 28.0]"))
    with pytest.raises(ScenarioError, match=r"sweep point ego.speed_mps = 60.0, duration_s = 28.0"):
        plan_batch([folder], ["mpc"], ["free"], [1])


def test_compensated_controller_without_model_fails_before_running(scen_dir):
    with pytest.raises(UsageError, match="'mpc\\+elm' needs a trained elm model"):
        plan_batch([scen_dir], ["mpc+elm"], ["free"], [1])
    # without a model the default evaluation falls back to the ideal-model MPC
    assert plan_batch([scen_dir], None, ["free"], [1]).controllers == (
        "mpc", "mpc-ideal", "pure-pursuit", "stanley")


def test_bad_options_are_usage_errors(plan, tmp_path):
    with pytest.raises(UsageError, match="--workers"):
        run_batch(plan, tmp_path / "x", workers=0)
    with pytest.raises(UsageError, match="--scheduler: only with --executor dask"):
        run_batch(plan, tmp_path / "x", scheduler="tcp://127.0.0.1:1")
    assert main(["batch", str(tmp_path), "--out", str(tmp_path / "o"), "--seeds", "3-1"]) == 2
    assert main(["batch", str(tmp_path / "nothing.toml"), "--out", str(tmp_path / "o")]) == 2


# ---------------------------------------------------------------- files and executors

def test_metrics_csv_one_row_per_run_without_wall_clock(plan, reference):
    df = pd.read_csv(reference / "metrics.csv")
    assert list(df["run_id"]) == [r.run_id for r in plan.runs]
    assert list(df.columns[:9]) == ["run_id", "scenario", "road_type", "controller", "context",
                                    "seed", "ego.speed_mps", "status", "reason"]
    assert not [c for c in df.columns if batch_store.is_timing_key(c)]
    timing = pd.read_csv(reference / "timing.csv")
    assert "wall_s" in timing.columns and len(timing) == len(df)
    for r in plan.runs:
        run_dir = reference / "runs" / r.run_id
        metrics = json.loads((run_dir / "metrics.json").read_text())
        row = df[df["run_id"] == r.run_id].iloc[0]
        assert row["status"] == metrics["status"]
        assert row["rms_lat_err_m"] == pytest.approx(metrics["rms_lat_err_m"], rel=1e-11)
        spec = json.loads((run_dir / "run.json").read_text())
        assert batch_plan.run_id_of({k: spec[k] for k in ("scenario", "controller", "context", "files")}) == r.run_id
        assert spec["sumo_command"] and "--seed" in spec["sumo_command"]
    info = json.loads((reference / "batch.json").read_text())
    assert info["versions"]["libsumo"] and info["summary"]["runs"] == len(plan.runs)
    assert (df["status"] == "completed").sum() >= 20


def test_local_pool_gives_identical_metrics_csv(plan, reference, tmp_path):
    result = run_batch(plan, tmp_path, executor="local", workers=2)
    assert result.ran == len(plan.runs) and result.failed == 0
    assert (tmp_path / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


def test_dask_local_cluster_gives_identical_metrics_csv(plan, reference, tmp_path):
    result = run_batch(plan, tmp_path, executor="dask", workers=2)
    assert result.ran == len(plan.runs) and result.failed == 0
    assert (tmp_path / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


def test_rerun_skips_finished_runs(plan, reference):
    before = {p: p.stat().st_mtime_ns for p in (reference / "runs").glob("*/metrics.json")}
    csv = (reference / "metrics.csv").read_bytes()
    result = run_batch(plan, reference, executor="serial")
    assert result.ran == 0 and result.already_finished == len(plan.runs)
    assert {p: p.stat().st_mtime_ns for p in (reference / "runs").glob("*/metrics.json")} == before
    assert (reference / "metrics.csv").read_bytes() == csv


_KILL_SCRIPT = """
import sys, time
from predcomp.experiments.batch import run_batch
from predcomp.experiments.batch_plan import plan_batch
from predcomp.experiments.executors import execute_run

def slow(spec):
    time.sleep(0.25)
    return execute_run(spec)

if __name__ == "__main__":
    plan = plan_batch([sys.argv[1]], {controllers!r}, {contexts!r}, {seeds!r})
    run_batch(plan, sys.argv[2], executor="local", workers=1, run_fn=slow)
"""


def test_sigkill_midway_then_resume(plan, scen_dir, reference, tmp_path):
    script = tmp_path / "slow_batch.py"
    script.write_text(textwrap.dedent(_KILL_SCRIPT.format(
        controllers=CONTROLLERS, contexts=CONTEXTS, seeds=SEEDS)))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, str(script), str(scen_dir), str(out)],
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 60
    try:
        while len(list(out.glob("runs/*/metrics.json"))) < 4:
            if time.monotonic() > deadline or proc.poll() is not None:
                pytest.fail("the batch did not reach 4 finished runs while running")
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the batch process and its worker
        proc.wait()
    finished = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("runs/*/metrics.json")}
    assert 4 <= len(finished) < len(plan.runs)
    assert not (out / "metrics.csv").exists()  # killed before the end: never a partial file
    result = run_batch(plan, out, executor="serial")
    assert result.already_finished == len(finished)
    assert result.ran == len(plan.runs) - len(finished)
    assert {k: (out / "runs" / k / "metrics.json").stat().st_mtime_ns for k in finished} == finished
    assert (out / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


def kill_stanley_seed2(spec):
    """A run function whose worker process dies (SIGKILL) on the stanley / seed 2 runs."""
    if spec.controller == "stanley" and spec.seed == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return execute_run(spec)


def raise_on_lead_brake(spec):
    if spec.context == "lead_brake":
        raise RuntimeError("injected failure")
    return execute_run(spec)


def test_dying_worker_is_a_row_and_the_batch_goes_on(plan, reference, tmp_path):
    result = run_batch(plan, tmp_path, executor="local", workers=2, run_fn=kill_stanley_seed2)
    df = pd.read_csv(tmp_path / "metrics.csv")
    dead = df[(df["controller"] == "stanley") & (df["seed"] == 2)]
    assert len(dead) == 6 and set(dead["status"]) == {"worker_died"}
    assert dead["reason"].str.contains("SIGKILL").all()
    assert set(df.drop(dead.index)["status"]) <= {"completed", "collision"}
    assert result.failed == 6 and result.ran == len(plan.runs)
    for run_id in dead["run_id"]:
        assert (tmp_path / "runs" / run_id / "error.json").is_file()
        assert not (tmp_path / "runs" / run_id / "metrics.json").exists()
    # failed runs are not finished: a rerun retries exactly them and heals the table
    again = run_batch(plan, tmp_path, executor="serial")
    assert again.ran == 6 and again.failed == 0
    assert (tmp_path / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    assert not list(tmp_path.glob("runs/*/error.json"))


def test_raising_run_is_an_error_row(plan, tmp_path):
    result = run_batch(plan, tmp_path, executor="serial", run_fn=raise_on_lead_brake)
    df = pd.read_csv(tmp_path / "metrics.csv")
    bad = df[df["context"] == "lead_brake"]
    assert set(bad["status"]) == {"error"} and (bad["reason"] == "RuntimeError: injected failure").all()
    assert result.failed == len(bad) == 8
    err = json.loads((tmp_path / "runs" / bad["run_id"].iloc[0] / "error.json").read_text())
    assert "Traceback" in err["detail"] and "injected failure" in err["detail"]


# ---------------------------------------------------------------- the contexts in SUMO

@pytest.fixture(scope="module")
def context_runs(tmp_path_factory):
    """8 s runs of the cut_in and lead_brake contexts (long enough for both events to end)."""
    folder = tmp_path_factory.mktemp("ctx")
    (folder / "eight.toml").write_text(SHORT.replace("duration_s = 3.0", "duration_s = 8.0")
                                       .split("[sweep]")[0])
    p = plan_batch([folder], ["mpc"], ["cut_in,lead_brake"], [1])
    out = tmp_path_factory.mktemp("ctx_out")
    run_batch(p, out, executor="serial")
    return {r.context: (pd.read_csv(out / "runs" / r.run_id / "trace.csv"), r.scenario.traffic.events[0])
            for r in p.runs}


def test_cut_in_vehicle_ends_in_the_egos_lane_at_the_gap(context_runs):
    trace, ev = context_runs["cut_in"]
    t = trace["time_s"].to_numpy()
    assert trace.loc[t < ev.onset_s, "lead_gap_m"].isna().all()  # nobody ahead before the onset
    end = ev.onset_s + ev.duration_s
    assert end + 0.5 < t[-1]
    after = trace[(t >= end + 0.2) & (t <= end + 0.5)]
    assert after["lead_gap_m"].notna().all()  # now a leader in the ego's lane...
    assert after["lead_gap_m"].mean() == pytest.approx(ev.gap_m, abs=2.0)  # ...12 m ahead


def test_lead_brake_leader_really_brakes_at_the_context_deceleration(context_runs):
    trace, ev = context_runs["lead_brake"]
    t = trace["time_s"].to_numpy()
    v = trace["lead_speed_mps"].to_numpy()
    early = (t > 0.1) & (t < ev.onset_s - 0.1)  # inserted after the ego's first step
    assert np.isfinite(v[early]).all() and v[early] == pytest.approx(25.0, abs=0.3)
    window = (t > ev.onset_s + 0.2) & (t < ev.onset_s + ev.duration_s - 0.1) & np.isfinite(v)
    assert window.sum() >= 20
    slope = np.polyfit(t[window], v[window], 1)[0]
    assert -slope == pytest.approx(ev.decel_mps2, rel=0.1)  # 6 m/s^2 (Euro NCAP CCRb)


# ---------------------------------------------------------------- CLI

def test_cli_batch_then_report(tmp_path, capsys):
    folder = _scenarios(tmp_path / "s")
    out = tmp_path / "out"
    args = ["batch", str(folder), "--out", str(out), "--controllers", "mpc", "--contexts", "free",
            "--seeds", "1", "--executor", "serial", "--no-progress"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "2 runs of 1 scenario file(s), 0 already finished" in text
    assert "2 ran now" in text
    assert main(args) == 0
    assert "0 ran now, 2 already finished" in capsys.readouterr().out
    assert main(["report", str(out)]) == 0
    assert (out / "report.md").is_file()


def test_same_as_free_compares_the_ego_trace_hash_with_the_free_run(plan):
    rows = [{"ego_trace_sha256": "h-" + (r.controller if r.context in ("free", "cut_in") else r.run_id)}
            for r in plan.runs]
    missing = next(i for i, r in enumerate(plan.runs) if r.context == "free" and r.controller == "stanley")
    rows[missing] = {"status": "error"}  # a failed free run: no counterpart for its runs
    batch_store.mark_same_as_free(plan, rows)
    for spec, row in zip(plan.runs, rows):
        has_free = not (spec.controller == "stanley" and spec.seed == plan.runs[missing].seed
                        and spec.sweep == plan.runs[missing].sweep)
        if spec.context == "free" or not has_free:
            assert row["same_as_free"] is None
        else:
            assert row["same_as_free"] is (spec.context == "cut_in")


def test_metrics_csv_same_as_free_matches_the_run_hashes(plan, reference):
    df = pd.read_csv(reference / "metrics.csv", keep_default_na=False)
    assert df.columns[-1] == "same_as_free"
    free = {
        (row["scenario"], row["ego.speed_mps"], row["controller"], row["seed"]): row["ego_trace_sha256"]
        for _, row in df[df["context"] == "free"].iterrows()}
    for _, row in df.iterrows():
        if row["context"] == "free":
            assert row["same_as_free"] == ""
        else:
            same = row["ego_trace_sha256"] == free[(row["scenario"], row["ego.speed_mps"], row["controller"],
                                                     row["seed"])]
            assert row["same_as_free"] == ("true" if same else "false")
