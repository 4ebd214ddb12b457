"""The report's figures (predcomp.experiments.report_figures): right content, and a report on bad input.

A synthetic batch folder (hand-made metrics.csv, traces and run.json with known numbers,
three seeds, traffic contexts) checks what each figure draws: the dot plot's points are
`stats.summarise_pairs`' medians on a linear axis, the trajectory has the net's lane
boundaries, the traffic figure shades the traffic-limited steps, the along-path limits
come from the MPC stacks. Broken folders (missing traces, NaN metrics, one seed, no
traffic) must still give a report.
"""

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from predcomp.experiments import report_figures as rf
from predcomp.experiments import stats
from predcomp.experiments.report import write_report

REPO = Path(__file__).resolve().parents[1]
NET = REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONTEXTS = ("free", "dense", "lead_brake", "cut_in", "evasive")
# RMS lateral error (m) per controller and seed; mpc+elm better by 1, 2, 3 mm.
RMS = {"mpc": (0.030, 0.040, 0.050), "mpc+elm": (0.029, 0.038, 0.047), "stanley": (0.10, 0.20, 0.30)}
N = 120


def _trace(rms: float, controller: str, context: str) -> pd.DataFrame:
    t = np.arange(N) * 0.05
    s = 15.0 * t
    lat = rms * np.sqrt(2.0) * np.sin(2 * np.pi * t / t[-1] * 2)
    limited = np.where((t >= 2.0) & (t < 4.0), "traffic", "cruise") if context != "free" else "cruise"
    true = 1e-3 * np.sin(t)
    est = true + 2e-4 * np.cos(3 * t) if controller == "mpc+elm" else np.full(N, np.nan)
    return pd.DataFrame({
        "time_s": t, "s_m": s, "x_m": 20.0 + s, "y_m": lat, "ref_x_m": 20.0 + s, "ref_y_m": 0.0 * s,
        "lat_err_m": lat, "steer_cmd_rad": 0.01 * np.cos(t), "vx_mps": 15.0 - 0.2 * (limited == "traffic"),
        "speed_target_mps": np.full(N, 15.0), "speed_limited_by": limited,
        "lead_gap_m": np.full(N, 30.0 if context != "free" else np.nan),
        "gap_any_m": np.full(N, 25.0 if context != "free" else np.inf),
        "pred_err_lat_m": true, "pred_err_hat_m": est,
    })


def make_batch(root: Path, seeds=(1, 2, 3), contexts=CONTEXTS, traces: bool = True) -> Path:
    rows = []
    n = 0
    for road_type, scenario in (("motorway_straight", "dlc"), ("rural_sbend", "bends")):
        for context in contexts:
            for controller, values in RMS.items():
                for seed, rms in zip(seeds, values):
                    run_id = f"{n:012x}"
                    n += 1
                    run_dir = root / "runs" / run_id
                    run_dir.mkdir(parents=True)
                    if traces:
                        _trace(rms, controller, context).to_csv(run_dir / "trace.csv", index=False)
                    (run_dir / "run.json").write_text(json.dumps({"sumo_command": ["sumo", "-n", str(NET)]}))
                    rows.append({"run_id": run_id, "scenario": scenario, "road_type": road_type,
                                 "controller": controller, "context": context, "seed": seed,
                                 "status": "completed", "reason": "ran the full 6 s",
                                 "rms_lat_err_m": rms, "max_abs_lat_err_m": 3 * rms,
                                 "max_abs_steer_rad": 0.01, "min_gap_m": np.inf, "min_ttc_s": np.inf,
                                 "ego_collisions": 0,
                                 "traffic_limited_share": 0.0 if context == "free" else 0.33,
                                 "ego_trace_sha256": f"{run_id}-hash"})
    pd.DataFrame(rows).to_csv(root / "metrics.csv", index=False)
    return root


@pytest.fixture
def batch(tmp_path) -> Path:
    return make_batch(tmp_path)


def _df(root: Path) -> pd.DataFrame:
    return pd.read_csv(root / "metrics.csv")


def _controllers(df):
    return list(dict.fromkeys(df["controller"]))


def test_dot_plot_points_are_the_paired_medians_with_their_cis(batch):
    df = _df(batch)
    fig = rf.paired_dot_figure(df, sorted(df["road_type"].unique()), list(CONTEXTS), _controllers(df))
    summary = stats.summarise_pairs(stats.paired_differences(df), ["road_type", "context", "controller"])
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in axes] == ["motorway_straight", "rural_sbend"]
    for ax in axes:
        assert ax.get_xscale() == "linear" and ax.get_yscale() == "linear"
        assert any(np.allclose(line.get_xdata(), 0.0) for line in ax.lines)  # the zero line
        (container,) = ax.containers  # only mpc+elm: stanley is no MPC stack, mpc the baseline
        assert container.get_label() == "mpc+elm"
        s = summary[(summary["road_type"] == ax.get_title()) & (summary["controller"] == "mpc+elm")]
        s = s.set_index("context").loc[list(CONTEXTS)]
        x = container.lines[0].get_xdata()
        np.testing.assert_allclose(x, s["median_diff_cm"].to_numpy())
        np.testing.assert_allclose(x, -0.2)  # 1, 2, 3 mm better: median 2 mm = -0.2 cm
        # whisker ends are the bootstrap CI
        segs = container.lines[2][0].get_segments()
        np.testing.assert_allclose([seg[0][0] for seg in segs], s["ci_low_cm"].to_numpy())
        np.testing.assert_allclose([seg[1][0] for seg in segs], s["ci_high_cm"].to_numpy())


def test_rms_dot_plot_is_linear_from_zero_in_cm(batch):
    df = _df(batch)
    fig = rf.rms_dot_figure(df, sorted(df["road_type"].unique()), list(CONTEXTS), _controllers(df))
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear" and ax.get_xlim()[0] == 0.0
    by_label = {c.get_label(): c.lines[0].get_xdata() for c in ax.containers}
    np.testing.assert_allclose(by_label["stanley"], 100 * np.median(RMS["stanley"]))
    np.testing.assert_allclose(by_label["mpc"], 100 * np.median(RMS["mpc"]))


def test_trajectory_has_the_nets_lane_boundaries(batch):
    df = _df(batch)
    fig, n_lanes = rf.scenario_figure(batch, df, "dlc", "free", _controllers(df), [])
    lanes = [line for line in fig.axes[0].lines if line.get_gid() == "lane_boundary"]
    # the approach edge's 3 lanes of 3.75 m around y = -3.75, 0, 3.75: both edges of each
    assert n_lanes == len(lanes) == 6
    ys = sorted(round(float(np.mean(line.get_ydata())), 3) for line in lanes)
    assert ys == [-5.625, -1.875, -1.875, 1.875, 1.875, 5.625]
    assert fig.axes[2].get_ylabel() == "steering command, rad"
    assert fig.axes[1].get_ylabel() == "lateral error, cm"


def test_trajectory_without_a_net_says_so(batch):
    df = _df(batch)
    for run_json in batch.glob("runs/*/run.json"):
        run_json.unlink()
    lines = rf.scenario_section(batch, df, "dlc", "free", _controllers(df), [])
    assert any("no lane boundaries" in line for line in lines)
    assert (batch / "figures" / "scenario_dlc_free.png").read_bytes()[:8] == PNG_MAGIC


def test_traffic_figure_marks_the_traffic_limited_steps(batch):
    df = _df(batch)
    fig, scenario, spans = rf.traffic_figure(batch, df, "cut_in", _controllers(df), [])
    assert scenario in ("dlc", "bends")
    assert spans == [(pytest.approx(2.0), pytest.approx(4.0))]
    ax_v, ax_g, ax_e = fig.axes
    assert [ax.get_ylabel() for ax in fig.axes] == ["speed, m/s", "gap, m", "lateral error, cm"]
    for ax in fig.axes:
        assert sum(p.get_gid() == "traffic_limited" for p in ax.patches) == 1
    labels = {line.get_label() for line in ax_g.lines}
    assert {"mpc leader gap", "mpc nearest vehicle"} <= labels
    assert not any("stanley" in line.get_label() for line in ax_v.lines)  # MPC stacks only
    lines = rf.traffic_figures(batch, df, list(CONTEXTS), _controllers(df), [])
    for ctx in ("dense", "lead_brake", "cut_in", "evasive"):
        assert (batch / "figures" / f"traffic_{ctx}.png").read_bytes()[:8] == PNG_MAGIC
        assert f"![traffic run {ctx}](figures/traffic_{ctx}.png)" in lines
    assert not (batch / "figures" / "traffic_free.png").exists()


def test_along_path_limits_come_from_the_mpc_stacks(batch):
    df = _df(batch)
    fig, clipped = rf.along_path_figure(batch, df, ["dlc", "bends"], list(CONTEXTS), _controllers(df), [])
    ax = fig.axes[0]
    mpc_peak = 100 * RMS["mpc"][0] * np.sqrt(2.0)  # seed 1, the larger of the two MPC stacks
    hi = ax.get_ylim()[1]
    assert hi == pytest.approx(1.15 * mpc_peak, rel=0.01)
    assert [c for c, _ in clipped["dlc"]] == ["stanley"]
    assert "clipped: stanley" in ax.get_title()


def test_estimate_r2_per_road_type(batch):
    df = _df(batch)
    lines = rf.estimate_section(batch, df, _controllers(df))
    t = _trace(RMS["mpc+elm"][0], "mpc+elm", "free")
    true, est = t["pred_err_lat_m"].to_numpy(), t["pred_err_hat_m"].to_numpy()
    r2 = 1 - np.sum((est - true) ** 2) / np.sum((true - true.mean()) ** 2)
    row = next(line for line in lines if line.startswith("| `mpc+elm` | rural_sbend |"))
    assert f"| {3 * 5 * N} |" in row and row.endswith(f"| {r2:.3f} |")
    assert any("R² = 1 − RMSE² / variance" in line for line in lines)
    assert (batch / "figures" / "pred_err_estimate_hexbin.png").is_file()


def test_report_references_every_figure_and_is_deterministic(batch):
    text = write_report(batch).read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(Path(p).name for p in links) == sorted(p.name for p in (batch / "figures").glob("*.png"))
    for link in links:
        assert (batch / link).read_bytes()[:8] == PNG_MAGIC
        caption = text.split(f"]({link})")[1].split("\n")[2]
        assert caption.startswith("*") and len(caption) > 40
    assert "log" not in text.split("## Headline")[1].split("## Per road type")[0].replace("log count", "")
    assert write_report(batch).read_text() == text


@pytest.mark.parametrize("case", ["missing_traces", "nan_metrics", "one_seed", "no_traffic", "no_baseline"])
def test_bad_input_still_gives_a_report(tmp_path, case):
    if case == "one_seed":
        root = make_batch(tmp_path, seeds=(1,))
    elif case == "no_traffic":
        root = make_batch(tmp_path, contexts=("free",))
    elif case == "missing_traces":
        root = make_batch(tmp_path, contexts=("free", "dense"), traces=False)
    else:
        root = make_batch(tmp_path, contexts=("free", "dense"))
    df = _df(root)
    if case == "nan_metrics":
        df["rms_lat_err_m"] = np.nan
        df.to_csv(root / "metrics.csv", index=False)
    if case == "no_baseline":
        df[df["controller"] != "mpc"].to_csv(root / "metrics.csv", index=False)
    text = write_report(root).read_text()
    assert text.startswith("# predcomp batch report")
    if case == "missing_traces":
        assert "No lateral error along the path: no run has a readable trace." in text
        assert "Context `dense`: no MPC run with a readable trace, no figure." in text
    if case == "nan_metrics":
        assert "No paired-difference figure" in text and "No RMS figure: no completed run has an RMS lateral error." in text
    if case == "one_seed":
        assert (root / "figures" / "paired_rms_diff_cm.png").is_file()
        assert "a hollow point has no interval (fewer than 3 distinct pairs" in text
    if case == "no_traffic":
        assert "No traffic runs in this batch" in text
    if case == "no_baseline":
        assert "No paired-difference figure" in text
