"""The batch report: tables and figures from a results folder's CSVs only.

A synthetic folder (hand-made metrics.csv and traces with known numbers) checks the
arithmetic — reductions, spread over seeds, the estimate's R² — and one real, tiny batch
checks the whole path from SUMO runs to report.md.
"""

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from predcomp.cli import main
from predcomp.errors import UsageError
from predcomp.experiments.report import reduction_table, write_report

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# RMS lateral error per (road type, controller) for seeds 1 and 2: mpc+elm is 30 % and
# stanley -50 % (worse) against mpc on every seed.
RMS = {"mpc": (0.10, 0.12), "mpc+elm": (0.07, 0.084), "stanley": (0.15, 0.18)}


def _trace(rng: np.random.Generator, rms: float, with_estimate: bool) -> pd.DataFrame:
    n = 200
    t = np.arange(n) * 0.05
    s = 20.0 * t
    lat = rms * np.sqrt(2.0) * np.sin(2 * np.pi * t / t[-1] * 3)
    true = 0.01 * np.sin(t)
    est = true + rng.normal(0.0, 0.002, n) if with_estimate else np.full(n, np.nan)
    return pd.DataFrame({
        "time_s": t, "s_m": s, "x_m": s, "y_m": lat, "ref_x_m": s, "ref_y_m": 0.0 * s,
        "lat_err_m": lat, "steer_cmd_rad": 0.01 * np.cos(t), "pred_err_lat_m": true,
        "pred_err_hat_m": est,
    })


@pytest.fixture
def synthetic(tmp_path) -> Path:
    rng = np.random.default_rng(7)
    rows = []
    n = 0
    for road_type, scenario in (("motorway_straight", "dlc"), ("rural_sbend", "bends")):
        for context in ("free", "dense"):
            for controller, values in RMS.items():
                for seed, rms in zip((1, 2), values):
                    run_id = f"{n:012x}"
                    n += 1
                    trace = _trace(rng, rms, controller == "mpc+elm")
                    (tmp_path / "runs" / run_id).mkdir(parents=True)
                    trace.to_csv(tmp_path / "runs" / run_id / "trace.csv", index=False)
                    rows.append({"run_id": run_id, "scenario": scenario, "road_type": road_type,
                                 "controller": controller, "context": context, "seed": seed,
                                 "status": "completed", "reason": "ran the full 10 s",
                                 "rms_lat_err_m": rms, "max_abs_lat_err_m": 3 * rms,
                                 "max_abs_steer_rad": 0.01, "min_gap_m": 20.0 if context == "dense" else np.inf,
                                 "min_ttc_s": np.inf, "ego_collisions": 0})
    rows.append({**rows[0], "run_id": "f" * 12, "context": "lead_brake", "status": "collision",
                 "reason": "ego collided with 'event0_lead_brake' at t = 6.20 s", "ego_collisions": 1})
    pd.DataFrame(rows).to_csv(tmp_path / "metrics.csv", index=False)
    pd.DataFrame([{"scenario": "bends", "road_type": "rural_sbend", "context": "cut_in",
                   "reason": "a cut-in needs a lane beside the ego"}]).to_csv(tmp_path / "skipped.csv", index=False)
    return tmp_path


def test_reduction_is_paired_per_seed(synthetic):
    df = pd.read_csv(synthetic / "metrics.csv")
    red = reduction_table(df)
    elm = red[red["controller"] == "mpc+elm"]["reduction_pct"]
    stanley = red[red["controller"] == "stanley"]["reduction_pct"]
    assert len(elm) == 8 and elm.to_numpy() == pytest.approx(30.0)
    assert stanley.to_numpy() == pytest.approx(-50.0)
    assert "collision" not in set(red.get("status", []))  # the collision run is not paired


def test_report_tables_say_what_the_numbers_are(synthetic):
    path = write_report(synthetic)
    text = path.read_text()
    headline = text.split("## Headline")[1].split("##")[0]
    elm_row = next(line for line in headline.splitlines() if line.startswith("| `mpc+elm`"))
    # 8 pairs (2 road types x 2 contexts x 2 seeds), each 30 % better: -3.0 and -3.6 cm;
    # all 8 negative: exact two-sided signed-rank p = 2 / 2^8
    assert "−3.3 [" in elm_row and "p = 0.008" in elm_row and "−30 [−30, −30] %" in elm_row
    assert "(n=8)" in elm_row
    assert "8/8" in elm_row  # completed / distinct
    stanley_row = next(line for line in headline.splitlines() if line.startswith("| `stanley`"))
    assert "+50 [+50, +50] %" in stanley_row
    mpc_row = next(line for line in headline.splitlines() if line.startswith("| `mpc`"))
    assert "8/9 (1 collision)" in mpc_row  # the collision counts as a failure, not dropped
    section = text.split("### rural_sbend")[1].split("##")[0]
    free_row = next(line for line in section.splitlines() if "| free |" in line)
    # per cell: the median over the two seeds (no CI from 2 pairs) and the paired difference
    assert "| 11.0 (n=2) |" in free_row
    assert "−3.3 cm; −30 % (n=2)" in free_row and "+5.5 cm; +50 % (n=2)" in free_row
    # the collision run is an outcome, not a statistic
    assert "(1/1 collision)" in text.split("### motorway_straight")[1]
    assert "ego collided with 'event0_lead_brake'" in text.split("## Runs that did not complete")[1]
    assert "a cut-in needs a lane beside the ego" in text.split("## Not applicable")[1]
    no_harm = [line for line in text.split("## No harm")[1].split("##")[0].splitlines() if line.startswith("| ")]
    assert "| rural_sbend | free | −30 % (n=2) |" in no_harm  # 2 pairs: no interval
    assert not any("**worse**" in line for line in no_harm)


def test_percentages_stop_at_the_floor_and_harm_is_flagged(synthetic):
    df = pd.read_csv(synthetic / "metrics.csv")
    small = df["road_type"] == "motorway_straight"
    df.loc[small, "rms_lat_err_m"] /= 10.0  # mpc at 1.0 / 1.2 cm: below the 2 cm floor
    worse = (df["road_type"] == "rural_sbend") & (df["controller"] == "mpc+elm")
    df.loc[worse, "rms_lat_err_m"] = [0.103, 0.1236] * 2  # +3 % on both seeds, both contexts
    df.to_csv(synthetic / "metrics.csv", index=False)
    text = write_report(synthetic).read_text()
    dlc = text.split("### motorway_straight")[1].split("##")[0]
    free_row = next(line for line in dlc.splitlines() if "| free |" in line)
    assert " %" not in free_row.split("|", 8)[-1]  # differences in cm only, no percentages
    no_harm = text.split("## No harm")[1].split("##")[0].splitlines()
    assert "(below floor)" in next(line for line in no_harm if "| motorway_straight | free |" in line)
    # +3 % on both seeds, but 2 pairs give no confidence interval: not a verdict of worse
    assert "+3 % (n=2)" in next(line for line in no_harm if "| rural_sbend | free |" in line)
    assert "worse where the median paired change" not in text  # the rule is stated as a rule
    assert "is **worse** where the median paired change" in text


def test_estimate_r2_matches_a_hand_computation(synthetic):
    text = write_report(synthetic).read_text()
    df = pd.read_csv(synthetic / "metrics.csv")
    true, est = [], []
    for run_id in df[(df["controller"] == "mpc+elm") & (df["status"] == "completed")]["run_id"]:
        t = pd.read_csv(synthetic / "runs" / run_id / "trace.csv")
        true.append(t["pred_err_lat_m"].to_numpy())
        est.append(t["pred_err_hat_m"].to_numpy())
    true, est = np.concatenate(true), np.concatenate(est)
    r2 = 1 - np.sum((est - true) ** 2) / np.sum((true - true.mean()) ** 2)
    row = next(line for line in text.splitlines() if line.startswith("| `mpc+elm` | all | 1600 |"))
    assert row.endswith(f"| {r2:.3f} |")
    assert 0.5 < r2 < 1.0


def test_every_figure_in_the_report_is_a_png(synthetic):
    text = write_report(synthetic).read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    names = {Path(p).name for p in links}
    assert {"paired_rms_diff_cm.png", "rms_lat_err_cm.png", "lat_err_along_path.png",
            "pred_err_estimate_hexbin.png", "scenario_dlc_free.png", "scenario_bends_free.png",
            "traffic_dense.png"} <= names
    for link in links:
        data = (synthetic / link).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000


def test_missing_metrics_csv_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(UsageError, match="no metrics.csv"):
        write_report(tmp_path)
    assert main(["report", str(tmp_path)]) == 2
    assert "no metrics.csv" in capsys.readouterr().err


@pytest.mark.sumo
def test_report_of_a_real_batch(tmp_path):
    from predcomp.experiments.batch import run_batch
    from predcomp.experiments.batch_plan import plan_batch

    scen = tmp_path / "paper_dlc_half_75kmh.toml"
    scen.write_text((REPO / "scenarios" / "paper_dlc_half_75kmh.toml").read_text()
                    .replace("net = \"sumo_nets/", f"net = \"{REPO}/sumo_nets/"))
    plan = plan_batch([scen], ["mpc,pure-pursuit"], ["free"], [1])
    out = tmp_path / "out"
    run_batch(plan, out, executor="serial")
    text = write_report(out).read_text()
    df = pd.read_csv(out / "metrics.csv")
    mpc, pp = (df[df["controller"] == c]["rms_lat_err_m"].iloc[0] for c in ("mpc", "pure-pursuit"))
    # the mpc's half-DLC error (about 4 cm) is above the 2 cm floor: cm and percent, one pair
    assert mpc >= 0.02
    diff = f"{100 * (pp - mpc):+.1f} cm; {100 * (pp - mpc) / mpc:+.0f} % (n=1)".replace("-", "−")
    assert diff in text
    assert (out / "figures" / "scenario_paper_dlc_half_75kmh_free.png").read_bytes()[:8] == PNG_MAGIC
    assert "No run logged an estimate" in text
