"""`predcomp batch` progress and logs: lines on a non-terminal stderr, Dask quiet by default,
the ``pending`` status documented, the run summary's real-time factor. The batch itself is replaced by a stub (no SUMO)."""

import io
import logging
from types import SimpleNamespace

import pytest

import predcomp.experiments.batch as batch_mod
import predcomp.experiments.batch_plan as batch_plan_mod
import predcomp.experiments.batch_store as batch_store_mod
from predcomp import cli
from predcomp.experiments.batch import BatchProgress


def _progress(done: int, total: int, already: int = 0, failed: int = 0) -> BatchProgress:
    spec = SimpleNamespace(scenario_name="dlc", scenario=object(), controller="mpc", context="dense", seed=done)
    return BatchProgress(done, failed, total, already, spec, "completed")


def _stub_batch(monkeypatch, n_runs: int, already: int = 0) -> dict:
    seen: dict = {}
    runs = [SimpleNamespace(run_id=f"r{i}") for i in range(n_runs)]
    plan = SimpleNamespace(runs=runs, inputs=["a.toml"], skipped=[])
    monkeypatch.setattr(batch_plan_mod, "plan_batch", lambda *a, **k: plan)
    monkeypatch.setattr(batch_store_mod, "is_finished", lambda out, run_id: int(run_id[1:]) < already)

    def fake_run_batch(plan, out, **kwargs):
        seen.update(kwargs)
        todo = n_runs - already
        for i in range(1, todo + 1):
            if kwargs["progress"] is not None:
                kwargs["progress"](_progress(i, todo, already, failed=int(i >= 3)))
        return SimpleNamespace(total=n_runs, ran=todo, already_finished=already, failed=1,
                               not_completed=1, wall_s=1.0, metrics_csv=out / "metrics.csv")

    monkeypatch.setattr(batch_mod, "run_batch", fake_run_batch)
    return seen


def test_progress_line_every_tenth_and_the_last():
    stream = io.StringIO()
    lines = cli.ProgressLines(total=45, already=5, stream=stream)
    assert lines.every == 4  # 10 % of the 40 runs to do
    for i in range(1, 41):
        lines(_progress(i, 40, already=5, failed=max(0, i - 30)))
    out = stream.getvalue().splitlines()
    assert len(out) == 10
    assert out[0].startswith("batch: 9/45 runs (20 %), 4 of 40 this time, 0 failed,")
    assert out[-1].startswith("batch: 45/45 runs (100 %), 40 of 40 this time, 10 failed,")
    assert out[-1].endswith("; last: dlc mpc dense seed 40 -> completed")
    assert cli.ProgressLines(total=500, already=0, stream=stream).every == 10


def test_batch_on_a_non_terminal_prints_lines_and_quiets_dask(monkeypatch, tmp_path, capsys):
    seen = _stub_batch(monkeypatch, n_runs=25)
    assert cli.main(["batch", "x.toml", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err  # pytest's captured stderr is not a terminal
    lines = [line for line in err.splitlines() if line.startswith("batch: ")]
    assert [line.split(" runs")[0] for line in lines] == ["batch: 3/25", "batch: 6/25", "batch: 9/25",
                                                         "batch: 12/25", "batch: 15/25", "batch: 18/25",
                                                         "batch: 21/25", "batch: 24/25", "batch: 25/25"]
    assert "\r" not in err  # no bar redrawn in place
    assert seen["dask_log_level"] == logging.WARNING


def test_verbose_and_no_progress(monkeypatch, tmp_path, capsys):
    seen = _stub_batch(monkeypatch, n_runs=5, already=2)
    assert cli.main(["-v", "batch", "x.toml", "--out", str(tmp_path), "--no-progress"]) == 0
    assert "batch: " not in capsys.readouterr().err
    assert seen["progress"] is None and seen["dask_log_level"] == logging.INFO


def test_pending_is_documented(capsys):
    with pytest.raises(SystemExit):
        cli.main(["batch", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "pending for a run not run yet" in help_text
    assert "worker_died" in help_text
    assert "``pending`` for a run not run yet" in " ".join(batch_mod.__doc__.split())


def test_summary_shows_a_slow_real_time_factor_instead_of_0x():
    from predcomp.cli import _times

    assert _times(0.21) == "0.21x"  # a large net at 0.2x real time printed "0x" before
    assert _times(3.456) == "3.5x"
    assert _times(67.4) == "67x"
