"""The batch report: ``DIR/report.md`` and ``DIR/figures/*.png`` from a batch's CSV files.

This module owns turning a finished (or partly finished) batch folder into something a
reader who never opened the code can follow: comparison tables per road type and
traffic context (each controller's lateral error with its spread over seeds, and the
reduction in percent against the plain ``mpc``), the runs' outcomes and safety metrics,
and figures (small multiples across road types, lateral error along the path,
trajectory vs reference, steering, and the estimated vs true predictive error when a
run logged an estimate). It reads only ``metrics.csv``, ``skipped.csv`` and the runs'
``trace.csv`` files — never live objects — and draws with matplotlib's object API on
the Agg canvas (no pyplot state, no display).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd

from predcomp.errors import UsageError
from predcomp.experiments import report_figures as figures
from predcomp.experiments.results import write_atomic
from predcomp.experiments.stats import (
    ALPHA,
    HARM_CM,
    HARM_PCT,
    OSCILLATION_RATIO,
    PERCENT_FLOOR_M,
    bootstrap_ci,
    distinct_runs,
    paired_differences,
    pooled_tests,
    summarise_pairs,
)
from predcomp.sim.records import COMPLETED

logger = logging.getLogger(__name__)

REPORT_FILE = "report.md"
FIGURES_DIR = "figures"
BASELINE = "mpc"
# Columns of metrics.csv before the sweep keys (see predcomp.experiments.batch_store.PARAM_COLUMNS).
_PARAMS = ("run_id", "scenario", "road_type", "controller", "context", "seed")
_CONTEXT_ORDER = ("scenario", "free", "light", "dense", "lead_brake", "cut_in", "overtake", "evasive", "merge")
_CONTROLLER_ORDER = ("mpc", "mpc+elm", "mpc+elm-model", "mpc+bp", "mpc+linear", "mpc+oracle",
                     "mpc-ideal", "pure-pursuit", "stanley")


def _ordered(values, order) -> list:
    values = list(dict.fromkeys(values))
    return sorted(values, key=lambda v: (order.index(v) if v in order else len(order), str(v)))


def _sweep_keys(df: pd.DataFrame) -> list[str]:
    cols = list(df.columns)
    if "seed" not in cols or "status" not in cols:
        return []
    return cols[cols.index("seed") + 1:cols.index("status")]


def _label(row: pd.Series | dict, sweep: list[str]) -> str:
    parts = [f"{k}={row[k]:g}" if isinstance(row[k], float) else f"{k}={row[k]}"
             for k in sweep if pd.notna(row[k])]
    return str(row["scenario"]) + (f" [{', '.join(parts)}]" if parts else "")


def _fmt(x: float, digits: int = 3) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def read_batch(out_dir: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """metrics.csv (and skipped.csv, empty if absent) of a batch folder.

    Raises
    ------
    UsageError
        If ``out_dir/metrics.csv`` is missing or lacks the parameter columns.
    """
    path = Path(out_dir) / "metrics.csv"
    if not path.is_file():
        raise UsageError(f"{out_dir}: no metrics.csv (run `predcomp batch ... --out {out_dir}` first)")
    df = pd.read_csv(path, keep_default_na=True)
    missing = [c for c in (*_PARAMS, "status", "reason") if c not in df.columns]
    if missing:
        raise UsageError(f"{path}: not a batch metrics.csv (missing columns {', '.join(missing)})")
    skipped_path = Path(out_dir) / "skipped.csv"
    skipped = pd.read_csv(skipped_path) if skipped_path.is_file() and skipped_path.stat().st_size else pd.DataFrame()
    return df, skipped


def reduction_table(df: pd.DataFrame, metric: str = "rms_lat_err_m") -> pd.DataFrame:
    """Per-seed reduction of ``metric`` against `BASELINE`, in percent, paired by run setup.

    Only runs that completed on both sides are paired. Returns the columns of the
    pairing key, ``controller``, ``baseline``, ``value`` and ``reduction_pct`` (positive
    = smaller than the baseline).
    """
    pairs = paired_differences(df, metric, BASELINE)
    pairs = pairs[pairs["both_completed"]].copy()
    pairs["reduction_pct"] = -pairs["pct"]
    return pairs


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _signed(x: float, digits: int = 1) -> str:
    if x is None or not np.isfinite(x):
        return "–"
    if abs(x) < 0.5 * 10.0**-digits:
        return f"{0.0:.{digits}f}"  # no sign on what rounds to zero
    return f"{x:+.{digits}f}".replace("-", "−")


def _ci(med: float, lo: float, hi: float, digits: int = 1) -> str:
    """'−0.3 [−0.5, +0.1]'; the median alone where there is no interval."""
    if not np.isfinite(med):
        return "–"
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return _signed(med, digits)
    return f"{_signed(med, digits)} [{_signed(lo, digits)}, {_signed(hi, digits)}]"


def _p(p: float) -> str:
    return "–" if not np.isfinite(p) else ("p < 0.001" if p < 0.001 else f"p = {p:.3f}")


def _diff_cell(row: pd.Series) -> str:
    """The paired difference in cm with its CI, the test, and the percentage above the floor."""
    if row["compared"] == 0:
        return "–"
    text = f"{_ci(row['median_diff_cm'], row['ci_low_cm'], row['ci_high_cm'])} cm"
    if np.isfinite(row["wilcoxon_p"]):
        text += f", {_p(row['wilcoxon_p'])}"
        if row.get("min_p", 0.0) >= ALPHA:
            text += f" (cannot reach {ALPHA:g}: smallest attainable {row['min_p']:.2g})"
    if np.isfinite(row["median_pct"]):
        text += f"; {_ci(row['median_pct'], row['pct_ci_low'], row['pct_ci_high'], 0)} %"
    return text + f" (n={int(row['compared'])})"


def _rms_cm(done: pd.DataFrame) -> str:
    v = 100.0 * done["rms_lat_err_m"].dropna().to_numpy(dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "–"
    lo, hi = bootstrap_ci(v)
    med = float(np.median(v))
    return (f"{med:.1f} [{lo:.1f}, {hi:.1f}]" if np.isfinite(lo) else f"{med:.1f}") + f" (n={v.size})"


def _headline(df: pd.DataFrame, controllers: list[str]) -> list[str]:
    marked = distinct_runs(df)
    pairs = paired_differences(df)
    summary = summarise_pairs(pairs, ["controller"]).set_index("controller") if len(pairs) else pd.DataFrame()
    rows = []
    for c in controllers:
        runs = marked[marked["controller"] == c]
        distinct = runs[runs["duplicate_of"] == ""]
        done = distinct[distinct["status"] == COMPLETED]
        failed = distinct[distinct["status"] != COMPLETED]["status"].value_counts()
        outcome = f"{len(done)}/{len(distinct)}" + (
            f" ({', '.join(f'{n} {s}' for s, n in failed.items())})" if len(failed) else "")
        repeats = len(runs) - len(distinct)
        rows.append([
            f"`{c}`", f"{len(runs)}" + (f" ({repeats} repeat another run)" if repeats else ""), outcome,
            _rms_cm(done),
            "–" if c == BASELINE or c not in summary.index else _diff_cell(summary.loc[c]),
            str(int(distinct["ego_collisions"].fillna(0).astype(bool).sum())) if "ego_collisions" in df else "–",
        ])
    return _md_table(["controller", "runs", "completed / distinct runs (outcomes)",
                      "RMS lateral error of completed runs, cm: median [95 % CI]",
                      f"paired Δ RMS vs `{BASELINE}`: median [95 % CI], Wilcoxon; % above the floor",
                      "runs with ego collision"], rows)


def _verdicts(by_cell: pd.DataFrame, pooled: pd.DataFrame, controllers: list[str]) -> list[str]:
    """Per stack: cells better / equal / worse, oscillating cells, the road types' pooled
    tests, and a paragraph in words."""
    if by_cell.empty:
        return []
    rows, words = [], []
    for c in controllers:
        cells = by_cell[(by_cell["controller"] == c) & (by_cell["compared"] > 0)]
        if c == BASELINE or cells.empty:
            continue
        n = cells["verdict"].value_counts()
        osc = cells[cells["steer_rate_ratio"] >= OSCILLATION_RATIO]
        pt = pooled[pooled["controller"] == c] if not pooled.empty else pooled
        rt = {v: sorted(pt[pt["verdict"] == v]["road_type"]) for v in ("better", "worse", "equal")}
        unreachable = sorted(pt[~pt["can_reach"]]["road_type"]) if len(pt) else []
        rows.append([f"`{c}`", str(int(n.get("better", 0))), str(int(n.get("equal", 0))),
                     str(int(n.get("worse", 0))), str(len(osc)),
                     ", ".join(rt["better"]) or "–", ", ".join(rt["worse"]) or "–"])
        sentence = (f"`{c}` is better than `{BASELINE}` in {int(n.get('better', 0))} of {len(cells)} road type × "
                    f"context cells, equal in {int(n.get('equal', 0))} and worse in {int(n.get('worse', 0))}")
        if len(pt):
            sentence += (f"; pooled over each road type's contexts it is better on "
                         f"{len(rt['better'])} of {len(pt)} road types "
                         f"({', '.join(rt['better']) or 'none'}) and worse on {len(rt['worse'])} "
                         f"({', '.join(rt['worse']) or 'none'})")
        sentence += "."
        if len(osc):
            sentence += (f" Its steering oscillates (steering-rate RMS ≥ {OSCILLATION_RATIO:g}× `{BASELINE}`'s) "
                         f"in {len(osc)} cell(s): " + ", ".join(f"{r.road_type} {r.context}"
                                                              for r in osc.itertuples()) + ".")
        if unreachable:
            sentence += (f" On {', '.join(unreachable)} too few pairs differ for a test at {ALPHA:g}.")
        words.append(sentence)
    if not rows:
        return []
    return [*_md_table(["stack", f"cells better than `{BASELINE}`", "equal", "worse", "oscillating cells",
                        "road types better (pooled test)", "road types worse (pooled test)"], rows), "",
            " ".join(words), ""]


def _pooled_table(pooled: pd.DataFrame, road_types: list[str], controllers: list[str]) -> list[str]:
    """Road type × stack: the pooled paired test over the road type's contexts."""
    if pooled.empty:
        return ["No pairs to test."]
    stacks = [c for c in controllers if c != BASELINE and c in set(pooled["controller"])]
    rows = []
    for rt in road_types:
        cells = [rt]
        for c in stacks:
            r = pooled[(pooled["road_type"] == rt) & (pooled["controller"] == c)]
            if not len(r) or r.iloc[0]["pairs"] == 0:
                cells.append("–")
                continue
            r = r.iloc[0]
            text = f"{_ci(r['median_pct'], r['pct_ci_low'], r['pct_ci_high'], 0)} %, {_p(r['p'])}"
            min_p = f"{r['min_p']:.2g}" if np.isfinite(r["min_p"]) else "– (no pair differs)"
            text += f" (n={int(r['pairs'])}, smallest attainable p {min_p})"
            if not r["can_reach"]:
                text += f" cannot reach {ALPHA:g}"
            cells.append(text + {"worse": " **worse**", "better": " better"}.get(r["verdict"], ""))
        rows.append(cells)
    return _md_table(["road type"] + [f"`{c}` vs `{BASELINE}`" for c in stacks], rows)


def _never_started(runs: pd.DataFrame) -> pd.Series:
    """True for runs whose scripted manoeuvre never started (`maneuver_started` false)."""
    if "maneuver_started" not in runs:
        return pd.Series(False, index=runs.index)
    return runs["maneuver_started"].map(lambda v: str(v).strip().lower() == "false").astype(bool)


def _cells(df: pd.DataFrame, road_type: str, sweep: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Runs of one road type (duplicates marked) and their paired summary per cell."""
    sub = distinct_runs(df[df["road_type"] == road_type])
    pairs = paired_differences(df[df["road_type"] == road_type])
    by = ["scenario", *sweep, "context", "controller"]
    return sub, (summarise_pairs(pairs, by) if len(pairs) else pd.DataFrame(columns=by))


def _road_type_table(df: pd.DataFrame, road_type: str, controllers: list[str], sweep: list[str]) -> list[str]:
    sub, summary = _cells(df, road_type, sweep)
    header = ["scenario", "context"] + [f"`{c}` RMS, cm" for c in controllers] + [
        f"`{c}` − `{BASELINE}`" for c in controllers if c != BASELINE]
    rows = []
    groups = sub.groupby(["scenario", *sweep, "context"], sort=False, dropna=False)
    keys = sorted(groups.groups.keys(), key=lambda k: (
        k[0], tuple(str(x) for x in k[1:-1]), _CONTEXT_ORDER.index(k[-1]) if k[-1] in _CONTEXT_ORDER else 99))
    for key in keys:
        g = groups.get_group(key)
        first = g.iloc[0]
        cells = [_label(first, sweep), str(first["context"])]
        for c in controllers:
            gc = g[g["controller"] == c]
            dup = sorted(set(gc["duplicate_of"]) - {""})
            distinct = gc[gc["duplicate_of"] == ""]
            never = _never_started(distinct)
            text = _rms_cm(distinct[(distinct["status"] == COMPLETED) & ~never])
            bad = distinct[distinct["status"] != COMPLETED]
            if len(bad):
                text += f" ({len(bad)}/{len(distinct)} {', '.join(sorted(set(bad['status'])))})"
            if never.any():
                text += f" ({int(never.sum())} without the manoeuvre, not in the median)"
            if dup:
                text += f" ({len(gc) - len(distinct)} = {', '.join(dup)})"
            cells.append(text)
        mask = np.ones(len(summary), dtype=bool)
        for k, v in zip(["scenario", *sweep, "context"], key):
            mask &= ((summary[k] == v) | (summary[k].isna() & pd.isna(v))).to_numpy()
        for c in controllers:
            if c == BASELINE:
                continue
            row = summary[mask & (summary["controller"] == c).to_numpy()]
            cells.append(_diff_cell(row.iloc[0]) if len(row) else "–")
        rows.append(cells)
    return _md_table(header, rows)


def _flags(r: pd.Series) -> str:
    """The verdict and findings of one cell of the no-harm table."""
    text = {"worse": " **worse**", "better": " better", "equal": ""}.get(r.get("verdict", ""), "")
    ratio = r.get("steer_rate_ratio", math.nan)
    if np.isfinite(ratio) and ratio >= OSCILLATION_RATIO:
        text += f" **oscillates** (steering rate ×{ratio:.1f})"
    if r.get("deterministic", False):
        text += " (every seed the same run)"
    if r.get("never_started", 0):
        text += f" ({int(r['never_started'])} without the manoeuvre, not compared)"
    return text


def _no_harm_table(by_cell: pd.DataFrame, road_types: list[str], controllers: list[str]) -> list[str]:
    """Road type × context: each compensated stack's median change (%) with its CI, flagged
    by `stats.verdict` and for oscillation; in cm where the baseline is below the floor.
    ``by_cell``: the paired summary per road type × context × controller
    (`predcomp.experiments.report_figures.paired_summary`, which the dot plot draws too)."""
    stacks = [c for c in controllers if c.startswith(f"{BASELINE}+")]
    summary = by_cell[by_cell["controller"].isin(stacks)] if not by_cell.empty else by_cell
    if not stacks or summary.empty:
        return ["No compensated stack in this batch."]
    rows = []
    for rt in road_types:
        for ctx in _ordered(summary[summary["road_type"] == rt]["context"], _CONTEXT_ORDER):
            cells = [rt, ctx]
            for c in stacks:
                r = summary[(summary["road_type"] == rt) & (summary["context"] == ctx) & (summary["controller"] == c)]
                if not len(r) or r.iloc[0]["compared"] == 0:
                    cells.append("–")
                    continue
                r = r.iloc[0]
                if np.isfinite(r["median_pct"]):
                    text = f"{_ci(r['median_pct'], r['pct_ci_low'], r['pct_ci_high'], 0)} %"
                else:
                    text = (f"{_ci(r['median_diff_cm'], r['ci_low_cm'], r['ci_high_cm'], 2)} cm on "
                            f"{100 * r['baseline_median_m']:.1f} cm (below floor)")
                cells.append(text + _flags(r) + f" (n={int(r['compared'])})")
            rows.append(cells)
    return _md_table(["road type", "context"] + [f"`{c}` change vs `{BASELINE}`" for c in stacks], rows)


def _safety_table(df: pd.DataFrame, contexts: list[str]) -> list[str]:
    rows = []
    for ctx in contexts:
        g = df[df["context"] == ctx]
        statuses = g["status"].value_counts()
        gaps = g["min_gap_m"].replace([np.inf], np.nan) if "min_gap_m" in g else pd.Series(dtype=float)
        ttc = g["min_ttc_s"].replace([np.inf], np.nan) if "min_ttc_s" in g else pd.Series(dtype=float)
        coll = int(g["ego_collisions"].fillna(0).astype(bool).sum()) if "ego_collisions" in g else 0
        rows.append([ctx, str(len(g)), ", ".join(f"{s} {n}" for s, n in statuses.items()),
                     _fmt(float(gaps.min()) if gaps.notna().any() else math.nan, 1),
                     _fmt(float(ttc.min()) if ttc.notna().any() else math.nan, 1), str(coll)])
    return _md_table(["context", "runs", "outcomes", "smallest min gap, m", "smallest min TTC, s",
                      "runs with ego collision"], rows)


def write_report(out_dir: Path) -> Path:
    """Write ``out_dir/report.md`` and ``out_dir/figures/*.png`` from the batch's CSVs.

    Parameters
    ----------
    out_dir
        A `predcomp batch` results folder.

    Returns
    -------
    Path
        The report file.

    Raises
    ------
    UsageError
        If the folder has no (valid) metrics.csv.
    """
    out_dir = Path(out_dir)
    df, skipped = read_batch(out_dir)
    sweep = _sweep_keys(df)
    controllers = _ordered(df["controller"], _CONTROLLER_ORDER)
    contexts = _ordered(df["context"], _CONTEXT_ORDER)
    road_types = sorted(df["road_type"].unique())
    seeds = sorted(df["seed"].unique())
    statuses = df["status"].value_counts()
    lines = [
        "# predcomp batch report", "",
        f"{len(df)} runs: {df['scenario'].nunique()} scenarios on {len(road_types)} road types × "
        f"{len(contexts)} traffic contexts × {len(controllers)} controllers × {len(seeds)} seed(s) "
        f"({', '.join(str(s) for s in seeds)})" + (f"; swept: {', '.join(sweep)}" if sweep else "") + ".",
        "Outcomes: " + ", ".join(f"{s} {n}" for s, n in statuses.items()) + ".", "",
        "## How to read this", "",
        "- **Lateral error**: the distance of the car's centre of gravity from the reference path, "
        "left positive. *RMS* in every table is `rms_lat_err_m`, over the whole run, in centimetres "
        "(not the manoeuvre window's `maneuver_rms_lat_err_m` that `predcomp reproduce` reports).",
        f"- **Paired difference vs `{BASELINE}`** (Δ): a controller's RMS error minus `{BASELINE}`'s on the "
        "same scenario, context and seed, in cm (negative = better than the plain MPC with its "
        "deliberately mismatched model). Cells give the median over the pairs with a bootstrap "
        f"95 % confidence interval (BCa, 2000 resamples), the two-sided Wilcoxon signed-rank p-value "
        f"and the number of pairs; a CI and a test need at least 3 pairs. The median change in "
        f"percent is given only where `{BASELINE}`'s median RMS is at least "
        f"{100 * PERCENT_FLOOR_M:g} cm: below it a percentage rests on millimetres.",
        "- **Counting**: a run whose ego trace is identical to another run of the same scenario "
        "and controller (another context's: the traffic never reached the ego; or another seed's: "
        "free flow is deterministic) is one outcome: it is counted once and marked `= context` or "
        "`= seed N`. Runs that ended early (collision, off_road, "
        "lost_path, stalled, ...) count in *completed / distinct runs*; the error statistics are "
        "those of the completed runs (a conditional error beside the success rate).",
        "- Controllers: `mpc` (mismatched model), `mpc+…` (with a learned or oracle compensation), "
        "`mpc-ideal` (the MPC with the plant's own linearised model), `pure-pursuit` and `stanley` "
        "(geometric baselines).",
        "- Contexts: `free` (empty road), `light`/`dense` (background traffic), `lead_brake` (a "
        "leader brakes and resumes), `cut_in` (a faster car cuts in ahead and slows), `overtake` "
        "(the ego overtakes a slow leader in traffic), `evasive` (a swerve around a stopped car), "
        "`merge` (on-ramp merge into traffic).", "",
        "## Headline", "",
        *_headline(df, controllers), "",
    ]
    by_cell = figures.paired_summary(df)  # the no-harm table's and the dot plot's statistics
    pairs_all = paired_differences(df) if BASELINE in set(df["controller"]) else pd.DataFrame()
    pooled = pooled_tests(pairs_all, ["road_type", "controller"]) if len(pairs_all) else pd.DataFrame()
    never = pairs_all[pairs_all["maneuver_never_started"] & (pairs_all["duplicate_of"] == "")] if len(
        pairs_all) else pairs_all
    lines += ["### Verdicts", "",
              f"A cell (road type × context) is **worse** where the median paired change of "
              f"`rms_lat_err_m` is more than max({HARM_PCT:g} % of `{BASELINE}`'s median, {HARM_CM:g} cm) "
              f"and its 95 % CI excludes 0, **better** where it is that far below with the CI below 0, "
              f"else equal. Where every seed gave the same run (free flow is deterministic), the one "
              f"difference is exact and stands for its CI. Each road type is also tested as a whole: "
              f"the two-sided Wilcoxon signed-rank test on the relative paired changes of all its "
              f"contexts' distinct pairs (each pair against its own `{BASELINE}` run, so contexts are "
              f"compared within themselves; worse / better where p < {ALPHA:g} and the median change "
              f"exceeds {HARM_PCT:g} %). A single cell's test of n pairs cannot give p below 2/2^n "
              f"(0.25 for 3 seeds); the tables say so where that is above {ALPHA:g}. Steering "
              f"**oscillates** where the median ratio of the stack's `rms_steer_rate_radps` to "
              f"`{BASELINE}`'s on the same runs is at least {OSCILLATION_RATIO:g}; each run's "
              f"`post_maneuver_steer_p2p_rad` (peak to peak after the manoeuvre) is in metrics.csv.",
              "", *_verdicts(by_cell, pooled, controllers),
              "#### Per road type, all contexts pooled", "", *_pooled_table(pooled, road_types, controllers), ""]
    if len(never):
        lines += [f"{len(never)} distinct pair(s) include a run whose scripted manoeuvre never started "
                  f"(`maneuver_started` false: postponed by traffic to the end, or not reached): they are "
                  f"counted in the outcomes and left out of every comparison: "
                  + ", ".join(f"{k[0]} {k[1]} ×{n}" for k, n in
                              never.groupby(["scenario", "context"]).size().items()) + ".", ""]
    lines += figures.dot_plots(out_dir, df, road_types, contexts, controllers, summary=by_cell)
    lines += figures.along_path(out_dir, df, _ordered(df["scenario"], ()), contexts, controllers, sweep)
    lines += ["## Per road type and context", "",
              "RMS lateral error in cm (median [95 % CI] over the seeds' completed runs; runs that "
              "ended early counted in brackets), then each controller's paired difference against "
              f"`{BASELINE}` (a Wilcoxon signed-rank test per cell).", ""]
    for rt in road_types:
        lines += [f"### {rt}", "", *_road_type_table(df, rt, controllers, sweep), ""]
    lines += ["## No harm", "",
              f"Each compensated stack's median change of `rms_lat_err_m` against `{BASELINE}` per road "
              f"type and context, with its 95 % CI and the verdict of *Verdicts* (**worse**: more than "
              f"max({HARM_PCT:g} %, {HARM_CM:g} cm) worse with the CI above 0). Where `{BASELINE}`'s "
              f"median is below {100 * PERCENT_FLOOR_M:g} cm the change is in cm, beside that median.",
              "", *_no_harm_table(by_cell, road_types, controllers), ""]
    lines += ["## Outcomes and safety per context", "", *_safety_table(df, contexts), ""]
    estimate_lines = figures.estimate_section(out_dir, df, controllers)
    lines += ["## Predictive-error estimate", ""]
    if estimate_lines:
        lines += ["The compensators' estimate of the MPC's one-step lateral prediction error "
                  "against the error the run really had (pooled over completed runs).", "",
                  *estimate_lines]
    else:
        lines += ["No run logged an estimate (`pred_err_hat_m`): no compensated controller "
                  "was part of this batch.", ""]
    lines += ["## Traffic runs", "",
              "One run per traffic context: speed, gaps and lateral error along time.", "",
              *figures.traffic_figures(out_dir, df, contexts, controllers, sweep)]
    lines += ["## Runs per scenario", "",
              "Trajectory vs reference, lateral error along the path and steering, one run per "
              "controller (lowest seed, first sweep point).", ""]
    for scenario in _ordered(df["scenario"], ()):
        for ctx in contexts:
            if not ((df["scenario"] == scenario) & (df["context"] == ctx)).any():
                continue
            if ctx not in ("free", "scenario") and ctx != contexts[0]:
                continue  # figures for the baseline context; the tables cover the rest
            lines += figures.scenario_section(out_dir, df, scenario, ctx, controllers, sweep)
    failed = df[~df["status"].isin([COMPLETED])]
    if len(failed):
        lines += ["## Runs that did not complete", "",
                  *_md_table(["run_id", "scenario", "controller", "context", "seed", "status", "reason"],
                             [[str(r.run_id), _label(r, sweep), str(r.controller), str(r.context),
                               str(r.seed), str(r.status), str(r.reason).replace("|", "/")]
                              for r in failed.itertuples(index=False)
                              for r in [pd.Series(r._asdict())]]), ""]
    if len(skipped):
        lines += ["## Not applicable", "",
                  "Scenario × context combinations a context cannot be built on (not run):", "",
                  *_md_table(["scenario", "road type", "context", "reason"],
                             [[str(r["scenario"]), str(r["road_type"]), str(r["context"]),
                               str(r["reason"])] for _, r in skipped.iterrows()]), ""]
    path = out_dir / REPORT_FILE
    write_atomic(path, "\n".join(lines) + "\n")
    return path
