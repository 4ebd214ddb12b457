"""Batch faults and determinism (issue 8).

A worker killed in the middle of a run, the whole batch killed in the middle of writing
metrics.csv or a run's files, the disk full on the metrics write: never a truncated or
duplicated row, and a rerun completes the batch to the same bytes as an uninterrupted
one. The same batch twice gives byte-identical metrics.csv; TraCI and libsumo give the
same trace for the same seed, in traffic. Each comparison is between two runs on the same
machine, never against a stored result.
"""

from __future__ import annotations

import errno
import io
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.errors import PredcompError
from predcomp.experiments import batch as batch_mod
from predcomp import files as files_mod  # the atomic writes' os.fdopen
from predcomp.experiments.batch import run_batch
from predcomp.experiments.batch_plan import plan_batch
from predcomp.experiments.executors import execute_run
from predcomp.scenario import load_scenario
from predcomp.sim import sumo_bridge as bridge_mod
from predcomp.sim.cosim import run_scenario
from predcomp.sim.records import TIMING_COLUMNS

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
SCENARIO = f"""
name = "batch_faults"
road_type = "motorway_straight"
net = "{NET}"
duration_s = 2.0
[ego]
speed_mps = 25.0
route = ["approach", "main", "exit"]
start_lane = 1
start_pos_m = 20.0
"""
CONTROLLERS = ["mpc"]
CONTEXTS = ["free,light"]
SEEDS = [1, 2, 3]


@pytest.fixture(scope="module")
def scen_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("batch_faults")
    (d / "batch_faults.toml").write_text(SCENARIO)
    return d


@pytest.fixture(scope="module")
def plan(scen_dir):
    return plan_batch([scen_dir], CONTROLLERS, CONTEXTS, SEEDS)


@pytest.fixture(scope="module")
def reference(plan, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference")
    result = run_batch(plan, out, executor="serial")
    assert result.ran == len(plan.runs) == 6 and result.failed == 0
    return out


def _rows_ok(out: Path, plan) -> pd.DataFrame:
    """metrics.csv parses, has one row per run in plan order, no duplicates."""
    df = pd.read_csv(out / "metrics.csv")
    assert list(df["run_id"]) == [r.run_id for r in plan.runs]
    assert not df["run_id"].duplicated().any()
    return df


def kill_mid_run_on_seed_2(spec):
    """A run function whose worker dies (SIGKILL) in the middle of SUMO stepping on seed 2."""
    if spec.seed == 2:
        orig = bridge_mod.SumoBridge.step
        n = {"k": 0}

        def step(self):
            n["k"] += 1
            if n["k"] == 15:
                os.kill(os.getpid(), signal.SIGKILL)
            return orig(self)

        bridge_mod.SumoBridge.step = step
    return execute_run(spec)


def test_worker_killed_mid_run_then_resume(plan, reference, tmp_path):
    result = run_batch(plan, tmp_path, executor="local", workers=2, run_fn=kill_mid_run_on_seed_2)
    df = _rows_ok(tmp_path, plan)
    dead = df[df["seed"] == 2]
    assert set(dead["status"]) == {"worker_died"} and len(dead) == 2
    assert dead["reason"].str.contains("SIGKILL").all()
    assert set(df[df["seed"] != 2]["status"]) == {"completed"}
    assert result.failed == 2
    for run_id in dead["run_id"]:  # no half-written run folder counts as finished
        assert not (tmp_path / "runs" / run_id / "metrics.json").exists()
    again = run_batch(plan, tmp_path, executor="serial")
    assert again.ran == 2 and again.failed == 0
    assert (tmp_path / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


_KILL_IN_WRITE = """
import os, signal, sys
from pathlib import Path
from predcomp import files
from predcomp.experiments.batch import run_batch
from predcomp.experiments.batch_plan import plan_batch

target = sys.argv[3]
orig = files.os.fdopen


class Dying:
    def __init__(self, fh):
        self.fh = fh
    def __enter__(self):
        return self
    def __exit__(self, *exc):
        return self.fh.__exit__(*exc)
    def write(self, text):
        self.fh.write(text[: len(text) // 2])
        self.fh.flush()
        os.kill(os.getpid(), signal.SIGKILL)  # the batch dies half-way through this file
    def __getattr__(self, name):
        return getattr(self.fh, name)


def fdopen(fd, *args, **kwargs):
    fh = orig(fd, *args, **kwargs)
    name = os.readlink(f"/proc/self/fd/{{fd}}")
    if Path(name).name.startswith("." + target + "."):
        return Dying(fh)
    return fh


files.os.fdopen = fdopen
plan = plan_batch([sys.argv[1]], {controllers!r}, {contexts!r}, {seeds!r})
run_batch(plan, sys.argv[2], executor="serial")
"""


@pytest.mark.parametrize("target", ["metrics.csv", "metrics.json"])
def test_batch_killed_mid_write_then_resume(plan, scen_dir, reference, tmp_path, target):
    script = tmp_path / "dying_batch.py"
    script.write_text(textwrap.dedent(_KILL_IN_WRITE.format(
        controllers=CONTROLLERS, contexts=CONTEXTS, seeds=SEEDS)))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(script), str(scen_dir), str(out), target],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    # the half-written file never took the real name
    assert not (out / "metrics.csv").exists()
    finished = list(out.glob("runs/*/metrics.json"))
    assert len(finished) == (len(plan.runs) if target == "metrics.csv" else 0)
    for f in finished:
        assert f.read_text().rstrip().endswith("}")
    result = run_batch(plan, out, executor="serial")
    assert result.ran == len(plan.runs) - len(finished)
    _rows_ok(out, plan)
    assert (out / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


class _DiskFull(io.TextIOBase):
    """A text file whose write stores half of the text and then fails with ENOSPC."""

    def __init__(self, fh):
        self.fh = fh

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.fh.close()
        return False

    def write(self, text):
        self.fh.write(text[: len(text) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def fileno(self):
        return self.fh.fileno()


def _disk_full_on(monkeypatch, name: str, times: int = 1_000_000) -> dict:
    orig = files_mod.os.fdopen
    hits = {"n": 0}

    def fdopen(fd, *args, **kwargs):
        fh = orig(fd, *args, **kwargs)
        if Path(os.readlink(f"/proc/self/fd/{fd}")).name.startswith(f".{name}.") and hits["n"] < times:
            hits["n"] += 1
            return _DiskFull(fh)
        return fh

    monkeypatch.setattr(files_mod.os, "fdopen", fdopen)
    return hits


def test_disk_full_on_the_metrics_csv_write(plan, reference, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    hits = _disk_full_on(monkeypatch, "metrics.csv")
    with pytest.raises(PredcompError, match="metrics.csv: No space left on device") as info:
        run_batch(plan, out, executor="serial")
    assert info.value.__cause__.errno == errno.ENOSPC and hits["n"] == 1
    assert not (out / "metrics.csv").exists()  # no truncated table
    assert not list(out.glob(".metrics.csv.*"))  # and no temporary left behind
    assert len(list(out.glob("runs/*/metrics.json"))) == len(plan.runs)
    monkeypatch.undo()  # space freed: a rerun writes the table, running nothing again
    result = run_batch(plan, out, executor="serial")
    assert result.ran == 0 and result.already_finished == len(plan.runs)
    assert (out / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


def test_disk_full_on_the_metrics_csv_write_is_one_line_from_the_cli(scen_dir, tmp_path, monkeypatch,
                                                                       capsys):
    _disk_full_on(monkeypatch, "metrics.csv")
    code = main(["batch", str(scen_dir), "--out", str(tmp_path / "out"), "--controllers", "mpc",
                 "--contexts", "free", "--seeds", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert "metrics.csv" in err and "No space left on device" in err


def test_disk_full_on_a_runs_metrics_json_then_resume(plan, reference, tmp_path, monkeypatch):
    out = tmp_path / "out"
    calls = {"n": 0}
    orig_store = batch_mod._store

    def store(out_dir, spec, outcome):  # the third run's metrics.json meets a full disk
        calls["n"] += 1
        if calls["n"] == 3:
            with monkeypatch.context() as m:
                _disk_full_on(m, "metrics.json")
                return orig_store(out_dir, spec, outcome)
        return orig_store(out_dir, spec, outcome)

    monkeypatch.setattr(batch_mod, "_store", store)
    with pytest.raises(PredcompError, match="metrics.json: No space left on device"):
        run_batch(plan, out, executor="serial")
    df = _rows_ok(out, plan)  # the table written on the way out lists what is done
    assert list(df["status"]) == ["completed", "completed"] + ["pending"] * (len(plan.runs) - 2)
    assert len(list(out.glob("runs/*/metrics.json"))) == 2
    monkeypatch.undo()
    result = run_batch(plan, out, executor="serial")
    assert result.ran == len(plan.runs) - 2
    assert (out / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


# ---------------------------------------------------------------- determinism

def test_same_batch_twice_gives_identical_metrics_csv(plan, reference, tmp_path):
    run_batch(plan, tmp_path, executor="serial")
    assert (tmp_path / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    df = pd.read_csv(tmp_path / "metrics.csv")
    # and the seeds matter in traffic: not identical because nothing varies
    light = df[df["context"] == "light"]
    assert light["min_gap_m"].nunique() > 1 or light["rms_lat_err_m"].nunique() > 1


def test_traci_and_libsumo_give_the_same_trace_in_traffic(scen_dir, tmp_path):
    text = SCENARIO.replace("duration_s = 2.0", "duration_s = 4.0") + (
        "[traffic]\ncontext = \"density\"\ndensity_vphpl = 1200.0\n")
    path = tmp_path / "traffic.toml"
    path.write_text(text)
    sc = load_scenario(path)
    a = run_scenario(sc, "mpc", seed=7, backend="libsumo")
    b = run_scenario(sc, "mpc", seed=7, backend="traci")
    assert a.outcome == b.outcome and a.outcome.status == "completed"
    assert a.trace["lead_gap_m"].notna().any()  # there was traffic to react to
    pd.testing.assert_frame_equal(a.trace.drop(columns=list(TIMING_COLUMNS)),
                                  b.trace.drop(columns=list(TIMING_COLUMNS)))
