"""Paired statistics of a batch (predcomp.experiments.stats) on hand-made metrics tables."""

import math

import numpy as np
import pandas as pd
import pytest

from predcomp.experiments import stats


def _runs(rows: list[tuple]) -> pd.DataFrame:
    """(scenario, context, controller, seed, status, rms_m, trace hash) -> a metrics.csv-like table."""
    return pd.DataFrame([{"run_id": f"r{i}", "scenario": sc, "road_type": "rt", "controller": c,
                          "context": ctx, "seed": seed, "status": st, "rms_lat_err_m": rms,
                          "ego_trace_sha256": h} for i, (sc, ctx, c, seed, st, rms, h) in enumerate(rows)])


def test_a_run_repeating_the_free_run_is_marked_once():
    df = _runs([("a", "light", "mpc", 1, "completed", 0.1, "h1"),  # listed before free: still the repeat
                ("a", "free", "mpc", 1, "completed", 0.1, "h1"),
                ("a", "dense", "mpc", 1, "completed", 0.2, "h2"),
                ("a", "light", "mpc", 2, "completed", 0.1, "h1"),  # another seed, the same outcome
                ("a", "free", "mpc", 2, "completed", 0.1, "h1"),  # free flow is the same every seed
                ("a", "dense", "mpc", 2, "completed", 0.2, "h3"),  # another seed, another outcome
                ("a", "lead_brake", "mpc+elm", 1, "completed", 0.1, "h1")])  # another controller
    marked = stats.distinct_runs(df).set_index("run_id")["duplicate_of"]
    assert marked.to_dict() == {"r0": "free", "r1": "", "r2": "", "r3": "free", "r4": "seed 1", "r5": "",
                                "r6": ""}


def test_pairs_keep_failures_and_the_summary_counts_them():
    rows = []
    for seed, (base, new, status) in enumerate([(0.10, 0.08, "completed"), (0.12, 0.09, "completed"),
                                                 (0.11, 0.07, "completed"), (0.10, math.nan, "collision")]):
        rows += [("a", "free", "mpc", seed, "completed", base, f"b{seed}"),
                 ("a", "free", "mpc+elm", seed, status, new, f"e{seed}")]
    pairs = stats.paired_differences(_runs(rows))
    assert len(pairs) == 4 and set(pairs["status"]) == {"completed", "collision"}
    s = stats.summarise_pairs(pairs, ["controller"]).iloc[0]
    assert (s["runs"], s["distinct"], s["completed"], s["compared"]) == (4, 4, 3, 3)
    np.testing.assert_allclose(s["median_diff_cm"], -3.0)  # diffs -2, -3, -4 cm
    assert s["ci_low_cm"] <= -3.0 <= s["ci_high_cm"]
    # three negative differences: the exact two-sided signed-rank p is 2 / 2^3
    assert s["wilcoxon_p"] == pytest.approx(0.25)
    # baselines 10-12 cm are above the 2 cm floor: percentages are given (-20, -25, -36.4 %)
    assert s["median_pct"] == pytest.approx(-25.0)


def test_no_percentage_below_the_floor():
    rows = []
    for seed in range(4):
        rows += [("a", "free", "mpc", seed, "completed", 0.005 + 0.001 * seed, f"b{seed}"),
                 ("a", "free", "mpc+elm", seed, "completed", 0.010 + 0.001 * seed, f"e{seed}")]
    s = stats.summarise_pairs(stats.paired_differences(_runs(rows)), ["controller"]).iloc[0]
    assert math.isnan(s["median_pct"])  # +100 % of half a centimetre says nothing
    assert s["median_diff_cm"] == pytest.approx(0.5)
    assert s["ci_low_cm"] == pytest.approx(0.5) and s["ci_high_cm"] == pytest.approx(0.5)  # no spread


def test_bootstrap_interval_covers_the_median_and_needs_three_values():
    rng = np.random.default_rng(1)
    v = rng.normal(2.0, 1.0, 40)
    lo, hi = stats.bootstrap_ci(v)
    assert lo < np.median(v) < hi and hi - lo < 1.5
    assert all(math.isnan(x) for x in stats.bootstrap_ci([1.0, 2.0]))
    assert math.isnan(stats.wilcoxon_p([0.0, 0.0, 1.0, 2.0]))  # two non-zero differences only


def test_verdict_flags_harm_in_cm_below_the_floor_and_percent_above_it():
    from predcomp.experiments.stats import verdict

    # below the 2 cm floor: +1.8 cm on 1.3 cm and +0.9 cm on 0.9 cm are worse (CI above 0)
    assert verdict(1.8, 1.8, 1.8, 0.013) == "worse"
    assert verdict(0.9, 0.5, 1.2, 0.009) == "worse"
    assert verdict(0.15, 0.1, 0.2, 0.009) == "equal"  # under 0.2 cm
    assert verdict(0.9, -0.1, 1.2, 0.009) == "equal"  # the CI includes 0
    # above it: 2 % of the baseline's median
    assert verdict(0.3, 0.25, 0.35, 0.10) == "worse" and verdict(0.15, 0.1, 0.2, 0.10) == "equal"
    assert verdict(-0.5, -0.7, -0.3, 0.10) == "better"


def test_pooled_road_type_test_can_reach_significance_where_a_cell_cannot():
    from predcomp.experiments.stats import min_attainable_p, pooled_tests, summarise_pairs

    rows = []
    for ctx in ("free", "light", "dense", "cut_in"):
        for seed, base in zip((1, 2, 3), (0.10, 0.11, 0.12)):
            for ctrl, value in (("mpc", base), ("mpc+elm", base * (1.05 + 0.01 * seed))):
                rows.append({"run_id": f"{ctx}{seed}{ctrl}", "scenario": "s", "road_type": "r",
                             "controller": ctrl, "context": ctx, "seed": seed, "status": "completed",
                             "rms_lat_err_m": value, "ego_trace_sha256": f"{ctx}{seed}{ctrl}",
                             "maneuver_started": True, "rms_steer_rate_radps": 0.1})
    df = pd.DataFrame(rows)
    pairs = stats.paired_differences(df)
    cells = summarise_pairs(pairs, ["road_type", "context", "controller"])
    assert (cells["min_p"] == 0.25).all() and (cells["wilcoxon_p"] >= 0.25).all()
    pooled = pooled_tests(pairs, ["road_type", "controller"]).iloc[0]
    assert pooled["pairs"] == 12 and pooled["min_p"] == pytest.approx(min_attainable_p(12))
    assert pooled["p"] < 0.05 and pooled["verdict"] == "worse" and pooled["can_reach"]


def test_runs_without_their_manoeuvre_are_counted_not_compared():
    from predcomp.experiments.stats import summarise_pairs

    rows = [{"run_id": f"{c}{s}", "scenario": "s", "road_type": "r", "controller": c, "context": "dense",
             "seed": s, "status": "completed", "rms_lat_err_m": 1e-6 if s == 1 else 0.1 + 0.01 * s,
             "ego_trace_sha256": f"{c}{s}", "maneuver_started": s != 1}
            for c in ("mpc", "mpc+elm") for s in (1, 2, 3, 4)]
    cell = summarise_pairs(stats.paired_differences(pd.DataFrame(rows)), ["controller"]).iloc[0]
    assert cell["never_started"] == 1 and cell["compared"] == 3
