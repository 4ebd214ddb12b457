"""Paired statistics of a batch: differences against the baseline with uncertainty.

This module owns the numbers the report states about controllers (`predcomp.experiments.report`
lays them out; the figures draw them). Every comparison is paired: a controller's run
against the baseline's run of the same scenario, sweep point, context and seed.

- `distinct_runs` marks runs whose ego trace equals another run of the same scenario and
  controller (``ego_trace_sha256``): another context's (the traffic never reached the
  ego) or another seed's (a free-flow run is deterministic). Such a run is one outcome
  counted twice, so each distinct outcome is counted once.
- `paired_differences` pairs the runs; a run that ended early stays in the table with
  its outcome (a failure), never dropped.
- `summarise_pairs` gives, per group, the median difference in centimetres with a
  bootstrap 95 % confidence interval (`bootstrap_ci`, scipy.stats.bootstrap, BCa, fixed
  seed), a Wilcoxon signed-rank p-value (scipy.stats.wilcoxon) and the median percentage
  change, stated only where the baseline's median is above `PERCENT_FLOOR_M`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd

from predcomp.sim.records import COMPLETED

BASELINE = "mpc"
#: Below this baseline RMS lateral error a percentage means nothing (millimetres), m.
PERCENT_FLOOR_M = 0.02
#: Confidence level of every interval.
CONFIDENCE = 0.95
#: Bootstrap resamples and seed (fixed: the report is a pure function of the batch).
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
#: Fewest pairs a confidence interval / test is computed from.
MIN_PAIRS = 3
#: A cell's verdict (`verdict`): worse (better) where the median paired change is above
#: (below minus) max(HARM_PCT % of the baseline's median, HARM_CM) and its CI excludes 0.
HARM_PCT = 2.0
HARM_CM = 0.2
#: Significance level of the tests the report states.
ALPHA = 0.05
#: A stack oscillates where its median steering-rate RMS is this multiple of the baseline's
#: on the same runs (`summarise_pairs` ``steer_rate_ratio``).
OSCILLATION_RATIO = 2.0


def _setup_key(df: pd.DataFrame) -> list[str]:
    """Columns that identify a run's setup apart from its controller (sweep keys included)."""
    cols = list(df.columns)
    sweep = cols[cols.index("seed") + 1:cols.index("status")] if "seed" in cols and "status" in cols else []
    return ["scenario", "road_type", *sweep, "context", "seed"]


def distinct_runs(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with ``duplicate_of``: the run this one repeats (same scenario, sweep point and
    controller, identical ego trace), named by its context, or ``seed N`` within the same
    context (a free-flow run is the same for every seed); "" for the first of each.

    Runs are taken ``free`` first, then in table order; runs without a trace hash are
    never duplicates.
    """
    out = df.copy()
    out["duplicate_of"] = ""
    if "ego_trace_sha256" not in out:
        return out
    key = [k for k in _setup_key(out) if k not in ("context", "seed")] + ["controller"]
    order = out["context"].map(lambda c: 0 if c == "free" else 1)
    first: dict[tuple, tuple[str, object]] = {}
    for i in out.assign(_o=order).sort_values("_o", kind="stable").index:
        h = out.at[i, "ego_trace_sha256"]
        if not isinstance(h, str) or not h:
            continue
        k = (*(out.at[i, c] for c in key), h)
        if k in first:
            ctx, seed = first[k]
            out.at[i, "duplicate_of"] = ctx if ctx != out.at[i, "context"] else f"seed {seed}"
        else:
            first[k] = (str(out.at[i, "context"]), out.at[i, "seed"])
    return out


def paired_differences(df: pd.DataFrame, metric: str = "rms_lat_err_m",
                       baseline: str = BASELINE) -> pd.DataFrame:
    """One row per (controller run, baseline run) of the same setup.

    Columns: the setup key, ``controller``, ``status``, ``baseline_status``,
    ``baseline`` and ``value`` (the metric, m), ``diff_cm`` (value − baseline, cm: negative =
    better), ``pct`` (100 (value − baseline) / baseline), ``both_completed`` and
    ``duplicate_of`` (of the controller's run). Runs that ended early keep their metric
    (NaN if it has none) and their status: the caller decides how a failure counts.
    """
    key = _setup_key(df)
    marked = distinct_runs(df)
    base = marked[marked["controller"] == baseline][key + [metric, "status"]].rename(
        columns={metric: "baseline", "status": "baseline_status"})
    other = marked[marked["controller"] != baseline][key + ["controller", metric, "status", "duplicate_of"]].rename(
        columns={metric: "value"})
    extra = [c for c in ("rms_steer_rate_radps", "maneuver_started") if c in marked.columns]
    base = base.join(marked.loc[base.index, extra].add_prefix("baseline_"))
    other = other.join(marked.loc[other.index, extra])
    pairs = other.merge(base, on=key, how="inner")
    pairs["diff_cm"] = 100.0 * (pairs["value"] - pairs["baseline"])
    pairs["pct"] = 100.0 * (pairs["value"] - pairs["baseline"]) / pairs["baseline"]
    pairs["both_completed"] = (pairs["status"] == COMPLETED) & (pairs["baseline_status"] == COMPLETED)
    # a run whose scripted manoeuvre never started tracked another task: counted, not compared
    never = pd.Series(False, index=pairs.index)
    if "maneuver_started" in pairs:
        never = _is_false(pairs["maneuver_started"]) | _is_false(pairs["baseline_maneuver_started"])
    pairs["maneuver_never_started"] = never
    pairs["comparable"] = pairs["both_completed"] & ~never
    if "rms_steer_rate_radps" in pairs:
        with np.errstate(divide="ignore", invalid="ignore"):
            pairs["steer_rate_ratio"] = (pairs["rms_steer_rate_radps"].astype(float)
                                         / pairs["baseline_rms_steer_rate_radps"].astype(float))
    else:
        pairs["steer_rate_ratio"] = math.nan
    return pairs


def _is_false(values: pd.Series) -> pd.Series:
    """True where a metrics.csv boolean column says False (it reads back as bool or text)."""
    return values.map(lambda v: v is False or v is np.False_ or str(v).strip().lower() == "false")


def min_attainable_p(n: int) -> float:
    """The smallest two-sided p a signed-rank (or sign-flip) test of ``n`` non-zero paired
    differences can give: all of one sign, 2 / 2^n (NaN for n = 0)."""
    return 2.0 ** (1 - n) if n > 0 else math.nan


def verdict(median_cm: float, ci_low_cm: float, ci_high_cm: float, baseline_median_m: float) -> str:
    """``"worse"`` / ``"better"`` where the median paired change exceeds max(`HARM_PCT` % of the
    baseline's median, `HARM_CM`) and its confidence interval excludes 0, else ``"equal"``
    (no difference shown); ``""`` without a median."""
    if not math.isfinite(median_cm):
        return ""
    floor_cm = max(HARM_PCT / 100.0 * 100.0 * baseline_median_m, HARM_CM) if math.isfinite(
        baseline_median_m) else HARM_CM
    if median_cm > floor_cm and ci_low_cm > 0.0:
        return "worse"
    if median_cm < -floor_cm and ci_high_cm < 0.0:
        return "better"
    return "equal"


def bootstrap_ci(values: Sequence[float], statistic=np.median) -> tuple[float, float]:
    """Bootstrap confidence interval (BCa, `CONFIDENCE`) of ``statistic``; NaNs if fewer
    than `MIN_PAIRS` values or all equal (no spread to resample)."""
    from scipy import stats

    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if v.size < MIN_PAIRS:
        return math.nan, math.nan
    if np.ptp(v) <= 1e-12 * max(1.0, float(np.abs(v).max())):  # no spread (up to rounding)
        return float(np.median(v)), float(np.median(v))
    with warnings.catch_warnings():  # BCa on a near-degenerate sample: the percentile fallback below
        warnings.simplefilter("ignore")
        res = stats.bootstrap((v,), statistic, n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=CONFIDENCE,
                              method="BCa", random_state=np.random.default_rng(BOOTSTRAP_SEED))
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(lo) and math.isfinite(hi)):  # BCa degenerate on tiny samples
        res = stats.bootstrap((v,), statistic, n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=CONFIDENCE,
                              method="percentile", random_state=np.random.default_rng(BOOTSTRAP_SEED))
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return lo, hi


def wilcoxon_p(diffs: Sequence[float]) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired differences (NaN below `MIN_PAIRS`
    non-zero differences)."""
    from scipy import stats

    d = np.asarray([x for x in diffs if np.isfinite(x) and x != 0.0], dtype=float)
    if d.size < MIN_PAIRS:
        return math.nan
    return float(stats.wilcoxon(d).pvalue)


def summarise_pairs(pairs: pd.DataFrame, by: Sequence[str]) -> pd.DataFrame:
    """Per group of ``by``: counts, success and the paired difference with its uncertainty.

    Columns: ``runs`` (pairs, duplicates included), ``distinct`` (pairs whose run is no
    other context's repeat), ``completed`` (distinct pairs in which the controller's run
    completed), ``compared`` (distinct pairs in which both completed: the conditional
    error statistics use these), ``median_diff_cm`` with ``ci_low_cm`` / ``ci_high_cm``,
    ``wilcoxon_p``, ``baseline_median_m``, ``median_pct`` (NaN where the baseline's median is
    below `PERCENT_FLOOR_M`) with ``pct_ci_low`` / ``pct_ci_high``.
    """
    rows = []
    for key, g in pairs.groupby(list(by), sort=False, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        distinct = g[g["duplicate_of"] == ""]
        comparable = distinct["comparable"] if "comparable" in distinct else distinct["both_completed"]
        both = distinct[comparable]
        d = both["diff_cm"].to_numpy(dtype=float)
        lo, hi = bootstrap_ci(d)
        # every seed gave the same run (free flow is deterministic): the one difference is
        # exact, there is no seed-to-seed spread to put an interval on
        deterministic = len(both) == 1 and len(g) > len(distinct)
        exact = (float(d[0]),) * 2 if deterministic else (lo, hi)  # what the verdict takes as the CI
        base_med = float(both["baseline"].median()) if len(both) else math.nan
        pct_ok = math.isfinite(base_med) and base_med >= PERCENT_FLOOR_M
        p = both["pct"].to_numpy(dtype=float)
        plo, phi = bootstrap_ci(p) if pct_ok else (math.nan, math.nan)
        rows.append({**dict(zip(by, key)), "runs": len(g), "distinct": len(distinct),
                     "completed": int((distinct["status"] == COMPLETED).sum()), "compared": len(both),
                     "median_diff_cm": float(np.median(d)) if d.size else math.nan,
                     "ci_low_cm": lo, "ci_high_cm": hi, "wilcoxon_p": wilcoxon_p(d),
                     "baseline_median_m": base_med,
                     "median_pct": float(np.median(p)) if pct_ok and p.size else math.nan,
                     "pct_ci_low": plo, "pct_ci_high": phi,
                     "min_p": min_attainable_p(int(np.count_nonzero(d[np.isfinite(d)]))),
                     "deterministic": deterministic,
                     "never_started": int(distinct["maneuver_never_started"].sum())
                     if "maneuver_never_started" in distinct else 0,
                     "steer_rate_ratio": float(np.nanmedian(both["steer_rate_ratio"].to_numpy(dtype=float)))
                     if "steer_rate_ratio" in both and np.isfinite(both["steer_rate_ratio"].to_numpy(
                         dtype=float)).any() else math.nan,
                     "verdict": verdict(float(np.median(d)) if d.size else math.nan, *exact, base_med)})
    return pd.DataFrame(rows)


def pooled_tests(pairs: pd.DataFrame, by: Sequence[str]) -> pd.DataFrame:
    """Per group of ``by`` (a road type and controller): one paired test over all its
    contexts' comparable, distinct pairs.

    The differences are relative to each pair's baseline (``pct``), so contexts with larger
    errors do not outweigh the others (a stratified comparison: every pair against its own
    baseline), and tested with the two-sided Wilcoxon signed-rank test (exact up to 50
    non-zero differences). Columns: ``pairs``, ``nonzero``, ``median_pct`` with its bootstrap
    ``pct_ci_low`` / ``pct_ci_high``, ``p``, ``min_p`` (the smallest p these pairs can give,
    `min_attainable_p`), ``can_reach`` (``min_p < ALPHA``) and ``verdict`` (``worse`` /
    ``better`` where p < `ALPHA` and the median change is over `HARM_PCT` %, else ``equal``).
    """
    rows = []
    for key, g in pairs.groupby(list(by), sort=False, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        comparable = g["comparable"] if "comparable" in g else g["both_completed"]
        both = g[(g["duplicate_of"] == "") & comparable]
        rel = both["pct"].to_numpy(dtype=float)
        rel = rel[np.isfinite(rel)]
        nonzero = int(np.count_nonzero(rel))
        lo, hi = bootstrap_ci(rel)
        p = wilcoxon_p(rel)
        med = float(np.median(rel)) if rel.size else math.nan
        v = ""
        if math.isfinite(med):
            v = "equal"
            if math.isfinite(p) and p < ALPHA and abs(med) > HARM_PCT:
                v = "worse" if med > 0 else "better"
        rows.append({**dict(zip(by, key)), "pairs": int(rel.size), "nonzero": nonzero, "median_pct": med,
                     "pct_ci_low": lo, "pct_ci_high": hi, "p": p, "min_p": min_attainable_p(nonzero),
                     "can_reach": bool(min_attainable_p(nonzero) < ALPHA), "verdict": v})
    return pd.DataFrame(rows)
