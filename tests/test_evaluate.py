"""`predcomp evaluate` end to end on a reduced scenario set: the training of every model the
stacks need, the batch with the settings in force, and the report."""

import json
import re
from pathlib import Path

import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.control.settings import DEFAULT_SETTINGS_FILE, load_settings
from predcomp.experiments.evaluate import STACKS, check_stacks, model_kind
from predcomp.errors import UsageError

REPO = Path(__file__).resolve().parents[1]


def _copy(src: Path, dst: Path, duration_s: float) -> None:
    text = src.read_text().replace('net = "', f'net = "{REPO}/')
    text = re.sub(r"^duration_s = .*$", f"duration_s = {duration_s}", text, flags=re.M)
    dst.write_text(text)


def test_the_stack_table_says_what_each_stack_needs():
    assert [model_kind(s) for s in STACKS] == [None, None, "elm", "elm-dynamics", None, None, None]
    assert model_kind("mpc+elm-residual") == "elm-residual"
    assert model_kind("mpc+oracle") is None
    with pytest.raises(UsageError, match=re.escape("unknown 'mpc+elmm'")):
        check_stacks(["mpc", "mpc+elmm"])


@pytest.mark.sumo
@pytest.mark.slow
def test_evaluate_end_to_end(tmp_path, capsys):
    root = tmp_path / "scenarios"
    (root / "training").mkdir(parents=True)
    _copy(REPO / "scenarios" / "training" / "train_dlc_60kmh.toml", root / "training" / "dlc.toml", 10.0)
    _copy(REPO / "scenarios" / "training" / "train_turn_40kmh.toml", root / "training" / "turn.toml", 8.0)
    _copy(REPO / "scenarios" / "paper_dlc_half_75kmh.toml", root / "half_dlc.toml", 8.0)
    out = tmp_path / "out"
    code = main(["evaluate", "--out", str(out), "--scenarios", str(root), "--seeds", "1",
                 "--contexts", "free", "--workers", "1"])
    assert code == 0, capsys.readouterr().err
    assert (out / "elm.npz").is_file() and (out / "elm-dynamics.npz").is_file()
    df = pd.read_csv(out / "metrics.csv")
    assert sorted(df["controller"]) == sorted(STACKS)
    assert (df["status"] == "completed").all()
    shipped = load_settings(DEFAULT_SETTINGS_FILE)
    for _, row in df.iterrows():
        m = json.loads((out / "runs" / row["run_id"] / "metrics.json").read_text())
        assert m["settings_file"] == str(DEFAULT_SETTINGS_FILE)
        family = shipped.family_of(m["controller"])
        for key, value in (shipped.family(family) if family else {}).items():
            assert f"mpc.{key}={value:g}" in m["settings_values"]
        # the manoeuvre window's figures under names of their own
        assert m["maneuver_started"] is True and m["maneuver_rms_lat_err_m"] is not None
    report = (out / "report.md").read_text()
    assert "### Verdicts" in report and "Per road type, all contexts pooled" in report
    assert "`mpc+elm-dynamics`" in report and "`mpc-true`" in report and "`mpc-ideal`" in report
