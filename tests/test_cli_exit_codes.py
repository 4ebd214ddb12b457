"""Exit codes and messages of validate/run for user mistakes and a SUMO that fails (issue 16)."""

from pathlib import Path

from predcomp.cli import main
from predcomp.sim.cosim import RunResult
from predcomp.sim.records import TRACE_COLUMNS, Outcome

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "tests" / "scenarios_broken" / "models"
CURVE = REPO / "scenarios" / "motorway_curve.toml"


def test_os_rejected_scenario_path_exits_2_naming_it(capsys):
    name = "x" * 300 + ".toml"  # longer than any file system's name limit (255)
    assert main(["validate", name]) == 2
    assert main(["run", name, "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert f"{name}: cannot read: File name too long" in err
    assert "Traceback" not in err


MODEL = MODELS / "invariant_elm.npz"
# the same words as for [estimator] model_file (tests/scenarios_broken/model_wrong_feature_set.toml)
FEATURE_MISMATCH = f"--model {MODEL}: model was trained on feature set 'invariant', the scenario asks for 'paper'"


def scenario_asking_for_paper_features(folder: Path) -> Path:
    """The curve scenario, 1 s long, with ``[estimator] features = "paper"``."""
    scenario = folder / "s.toml"
    scenario.write_text(CURVE.read_text().replace("duration_s = 30.0", "duration_s = 1.0")
                        .replace('net = "', f'net = "{REPO}/')
                        + '\n[estimator]\nfeatures = "paper"\n')
    return scenario


def test_model_option_is_checked_against_the_scenarios_features(tmp_path, capsys):
    scenario = scenario_asking_for_paper_features(tmp_path)
    assert main(["run", str(scenario), "--controller", "mpc+elm", "--model", str(MODEL),
                 "--out", str(tmp_path / "o")]) == 2
    assert FEATURE_MISMATCH in capsys.readouterr().err


def test_batch_model_option_is_checked_against_the_scenarios_features(tmp_path, capsys):
    scenario = scenario_asking_for_paper_features(tmp_path)
    assert main(["batch", str(scenario), "--controllers", "mpc,mpc+elm", "--model", str(MODEL),
                 "--out", str(tmp_path / "o")]) == 2
    assert FEATURE_MISMATCH in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before any run
    # without a compensated controller the model is unused, so nothing to refuse
    assert main(["batch", str(scenario), "--controllers", "mpc", "--model", str(MODEL), "--contexts", "free",
                 "--seeds", "1", "--out", str(tmp_path / "p")]) == 0


def test_gui_without_a_display_exits_2_with_the_fix(monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["run", str(CURVE), "--gui", "--out", str(tmp_path / "o")]) == 2
    assert "--gui: no display" in capsys.readouterr().err


def test_a_sumo_that_fails_to_start_exits_1(monkeypatch, tmp_path, capsys):
    import pandas as pd

    import predcomp.sim.cosim as cosim

    def failed(*_args, **_kw):  # what run_scenario returns when SumoBridge.start raises
        outcome = Outcome("sumo_error", "SUMO (libsumo) failed to start: Process Error")
        m = {"status": outcome.status, "reason": outcome.reason, "scenario": "s", "controller": "mpc",
             "rms_lat_err_m": float("nan"), "max_abs_lat_err_m": float("nan"), "max_abs_steer_rad": float("nan"),
             "qp_fail_count": 0, "realtime_factor": float("nan")}
        return RunResult(trace=pd.DataFrame(columns=list(TRACE_COLUMNS)), metrics=m, outcome=outcome,
                         sumo_command=[])

    monkeypatch.setattr(cosim, "run_scenario", failed)
    assert main(["run", str(CURVE), "--out", str(tmp_path / "o")]) == 1
    assert "ended with a SUMO error" in capsys.readouterr().err
