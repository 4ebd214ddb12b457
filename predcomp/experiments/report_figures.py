"""The batch report's figures: ``DIR/figures/*.png`` and their Markdown captions.

This module owns every figure of `predcomp.experiments.report` (the tables and text are there):
dot plots of the paired RMS lateral-error difference against ``mpc`` and of each
controller's RMS with bootstrap 95 % confidence intervals (`predcomp.experiments.stats`), lateral
error along the path for every scenario, trajectories with the lane boundaries of the
scenario's SUMO net, traffic runs (speed, gaps and lateral error along time, with the
steps whose speed the traffic limited), and the estimated vs true one-step predictive
error per road type with R². Each public function draws its figure(s) from the batch's
files only (metrics.csv rows, ``runs/<id>/trace.csv``, ``runs/<id>/run.json`` for the net
path), writes the PNG atomically and returns the Markdown that references it: an image
link and a caption, or a sentence saying why there is no figure. Drawing uses
matplotlib's object API on the Agg canvas (no pyplot state). Units: lateral error in cm,
one-step predictive error in mm, steering in rad, speed in m/s, gaps in m.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd

from predcomp.experiments import stats
from predcomp.sim.records import COMPLETED

logger = logging.getLogger(__name__)

FIGURES_DIR = "figures"
BASELINE = stats.BASELINE
#: Geometric path followers: no MPC, no estimate; their errors are clipped where they
#: would hide the MPC stacks.
GEOMETRIC = ("pure-pursuit", "stanley")
#: Contexts without traffic (no traffic figure).
NO_TRAFFIC = ("free", "scenario")
#: Contexts drawn first in the traffic figures (the rest follow in the batch's order).
TRAFFIC_FIRST = ("dense", "lead_brake", "cut_in", "evasive")
_PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
            "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


# ------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------

def _colors(controllers: list[str]) -> dict[str, str]:
    """One colour per controller, the same in every figure."""
    return {c: _PALETTE[i % len(_PALETTE)] for i, c in enumerate(controllers)}


def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=110, layout="constrained")


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    tmp.replace(path)


def _safe_name(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in text)


def _is_mpc_family(controller: str) -> bool:
    return controller not in GEOMETRIC


def _trace(out_dir: Path, run_id: str) -> pd.DataFrame | None:
    """A run's trace.csv, or None when it is missing, empty or unreadable (logged)."""
    path = Path(out_dir) / "runs" / str(run_id) / "trace.csv"
    if not path.is_file():
        return None
    try:
        t = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, OSError, UnicodeDecodeError) as exc:
        logger.warning("%s: cannot read (%s); left out of the figures", path, exc)
        return None
    return t if len(t) else None


def _has(t: pd.DataFrame, *cols: str) -> bool:
    return all(c in t.columns for c in cols)


def _representative(df: pd.DataFrame, scenario: str, context: str, sweep: list[str]) -> pd.DataFrame:
    """One run per controller: the scenario's first sweep point, this context, lowest seed."""
    g = df[(df["scenario"] == scenario) & (df["context"] == context)]
    if sweep and len(g):
        first = g.iloc[0]
        for k in sweep:
            g = g[(g[k] == first[k]) | (g[k].isna() & pd.isna(first[k]))]
    return g.sort_values("seed", kind="stable").groupby("controller", sort=False).head(1)


def _run_traces(out_dir: Path, runs: pd.DataFrame, controllers: list[str]) -> list[tuple[str, pd.DataFrame, pd.Series]]:
    out = []
    for c in controllers:
        sel = runs[runs["controller"] == c]
        if not len(sel):
            continue
        t = _trace(out_dir, sel["run_id"].iloc[0])
        if t is not None:
            out.append((c, t, sel.iloc[0]))
    return out


def _link(out_dir: Path, path: Path, alt: str, caption: str) -> list[str]:
    return [f"![{alt}]({path.relative_to(out_dir).as_posix()})", "", f"*{caption}*", ""]


def _num(df: pd.DataFrame, col: str) -> pd.Series:
    if col not in df:
        return pd.Series(np.nan, index=df.index, dtype=float)
    return pd.to_numeric(df[col], errors="coerce").replace([np.inf, -np.inf], np.nan)


# ------------------------------------------------------------------------------------
# Dot plots with confidence intervals
# ------------------------------------------------------------------------------------

def _grid(n: int, cols_max: int = 3) -> tuple[int, int]:
    cols = max(1, min(cols_max, n))
    return math.ceil(n / cols), cols


def paired_summary(df: pd.DataFrame) -> pd.DataFrame:
    """`stats.summarise_pairs` of the RMS lateral error per road type × context × controller."""
    if BASELINE not in set(df["controller"]) or "rms_lat_err_m" not in df:
        return pd.DataFrame()
    pairs = stats.paired_differences(df.assign(rms_lat_err_m=_num(df, "rms_lat_err_m")))
    if pairs.empty:
        return pd.DataFrame()
    return stats.summarise_pairs(pairs, ["road_type", "context", "controller"])


def _dot_panel(ax, rows: list[str], series: list[tuple[str, str, list[float], list[float], list[float]]]) -> None:
    """Horizontal dot plot: one row per context, one offset point per controller."""
    k = max(len(series), 1)
    step = 0.7 / k
    y0 = np.arange(len(rows), dtype=float)
    for i, (label, color, med, lo, hi) in enumerate(series):
        y = y0 + (i - (k - 1) / 2) * step
        med_a, lo_a, hi_a = (np.asarray(v, dtype=float) for v in (med, lo, hi))
        xerr = np.vstack([np.where(np.isfinite(lo_a), med_a - lo_a, 0.0),
                          np.where(np.isfinite(hi_a), hi_a - med_a, 0.0)])
        xerr = np.where(np.isfinite(xerr), np.maximum(xerr, 0.0), 0.0)
        has_ci = np.isfinite(lo_a) & np.isfinite(hi_a)
        ax.errorbar(med_a[has_ci], y[has_ci], xerr=xerr[:, has_ci], fmt="o", ms=4, color=color, capsize=2,
                    lw=1.0, label=label)
        # a point without an interval (one run, or too few pairs) is drawn hollow, apart from those with one
        ax.plot(med_a[~has_ci], y[~has_ci], "o", ms=4, mfc="none", color=color,
                label=None if has_ci.any() else label)
    ax.set_yticks(y0, rows, fontsize=7)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xscale("linear")
    ax.grid(True, axis="x", lw=0.3)


def _dot_figure(data: pd.DataFrame, road_types: list[str], contexts: list[str], series_for,
                xlabel: str, title: str, from_zero: bool = False):
    """Small multiples of `_dot_panel`: one panel per road type that has rows in ``data``,
    one row per context; ``series_for(rows of the road type, contexts)`` gives the panel's
    series. None when no road type has data."""
    panels = [rt for rt in road_types if (data["road_type"] == rt).any()]
    if not panels:
        return None
    nr, nc = _grid(len(panels))
    fig = _figure(4.0 * nc, 0.35 * max(len(contexts), 3) * nr + 1.2)
    axes = np.atleast_1d(fig.subplots(nr, nc, squeeze=False)).ravel()
    for ax, rt in zip(axes, panels):
        s = data[data["road_type"] == rt]
        rows = [c for c in contexts if (s["context"] == c).any()]
        _dot_panel(ax, rows, series_for(s, rows))
        ax.axvline(0.0, color="black", lw=0.8)
        if from_zero:
            ax.set_xlim(left=0.0)
        ax.set_title(rt, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=7)
        ax.tick_params(axis="x", labelsize=7)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=9)
    return fig


def paired_dot_figure(df: pd.DataFrame, road_types: list[str], contexts: list[str],
                      controllers: list[str], summary: pd.DataFrame | None = None):
    """The paired-difference dot plot (a Figure), or None when nothing can be compared.

    One panel per road type; per context, each MPC-family controller's median paired RMS
    difference against `BASELINE` in cm (negative = better) with its bootstrap 95 % CI.
    """
    summary = paired_summary(df) if summary is None else summary
    others = [c for c in controllers if c != BASELINE and _is_mpc_family(c)]
    if summary.empty or not others:
        return None
    summary = summary[summary["controller"].isin(others) & summary["compared"].gt(0) & summary["median_diff_cm"].notna()]
    color = _colors(controllers)

    def series_for(s: pd.DataFrame, rows: list[str]) -> list:
        series = []
        for c in others:
            sc = s[s["controller"] == c].set_index("context")
            get = lambda col: [float(sc.at[r, col]) if r in sc.index else math.nan for r in rows]  # noqa: E731
            series.append((c, color[c], get("median_diff_cm"), get("ci_low_cm"), get("ci_high_cm")))
        return series
    return _dot_figure(summary, road_types, contexts, series_for, f"RMS lateral error − {BASELINE}'s, cm",
                       f"Paired RMS lateral-error difference against {BASELINE} (median over distinct "
                       "paired runs, whiskers: bootstrap 95 % CI; left of 0 = better)")


def rms_dot_figure(df: pd.DataFrame, road_types: list[str], contexts: list[str], controllers: list[str]):
    """Each controller's RMS lateral error (cm, median over completed runs with bootstrap
    95 % CI) per road type and context, or None when no run completed."""
    ok = df[(df["status"] == COMPLETED)].assign(rms_cm=100.0 * _num(df, "rms_lat_err_m"))
    ok = ok[ok["rms_cm"].notna()]
    color = _colors(controllers)

    def series_for(s: pd.DataFrame, rows: list[str]) -> list:
        series = []
        for c in controllers:
            med, lo, hi = [], [], []
            for r in rows:
                v = s[(s["context"] == r) & (s["controller"] == c)]["rms_cm"].to_numpy(dtype=float)
                m = float(np.median(v)) if v.size else math.nan
                a, b = stats.bootstrap_ci(v) if v.size else (math.nan, math.nan)
                med.append(m)
                lo.append(a)
                hi.append(b)
            if np.isfinite(med).any():
                series.append((c, color[c], med, lo, hi))
        return series
    return _dot_figure(ok, road_types, contexts, series_for, "RMS lateral error, cm",
                       "RMS lateral error per road type, context and controller (median over completed "
                       "runs, whiskers: bootstrap 95 % CI where a cell has ≥ 3 runs)", from_zero=True)


def dot_plots(out_dir: Path, df: pd.DataFrame, road_types: list[str], contexts: list[str],
              controllers: list[str], summary: pd.DataFrame | None = None) -> list[str]:
    """Draw ``paired_rms_diff_cm.png`` and ``rms_lat_err_cm.png``; their Markdown.
    ``summary``: `paired_summary` of ``df`` if the caller has it already."""
    out_dir = Path(out_dir)
    lines: list[str] = []
    fig = paired_dot_figure(df, road_types, contexts, controllers, summary)
    if fig is not None:
        path = out_dir / FIGURES_DIR / "paired_rms_diff_cm.png"
        _save(fig, path)
        lines += _link(out_dir, path, "paired RMS difference against mpc", (
            f"Paired RMS lateral-error difference of each MPC-family stack against `{BASELINE}`, in cm "
            "(linear scale; negative = smaller error than the plain MPC), per road type (panel) and "
            "context (row): the median over the road type's paired runs (same scenario, context and "
            "seed, both completed, runs repeating another context's outcome counted once), whiskers the "
            f"bootstrap 95 % CI; a hollow point has no interval (fewer than {stats.MIN_PAIRS} distinct pairs, or one run for every seed). "
            "The geometric baselines are in the next figure."))
    else:
        lines += [f"No paired-difference figure: no run of another MPC stack has a completed "
                  f"`{BASELINE}` run of the same setup.", ""]
    fig = rms_dot_figure(df, road_types, contexts, controllers)
    if fig is not None:
        path = out_dir / FIGURES_DIR / "rms_lat_err_cm.png"
        _save(fig, path)
        lines += _link(out_dir, path, "RMS lateral error per controller", (
            "RMS lateral error of every controller in cm (linear scale), per road type (panel) and "
            "context (row): the median over the completed runs of the cell (seeds and the road type's "
            f"scenarios), whiskers the bootstrap 95 % CI; cells with fewer than {stats.MIN_PAIRS} runs "
            "have none. Runs that ended early are not in this figure; the tables count them."))
    else:
        lines += ["No RMS figure: no completed run has an RMS lateral error.", ""]
    return lines


# ------------------------------------------------------------------------------------
# Lateral error along the path, every scenario
# ------------------------------------------------------------------------------------

def _path_context(df: pd.DataFrame, scenario: str, contexts: list[str]) -> str | None:
    here = set(df[df["scenario"] == scenario]["context"])
    for c in ("free", "scenario", *contexts):
        if c in here:
            return c
    return None


def along_path_figure(out_dir: Path, df: pd.DataFrame, scenarios: list[str], contexts: list[str],
                      controllers: list[str], sweep: list[str]):
    """(Figure, clipped) — one panel per scenario, lateral error in cm vs distance; the
    y-limits come from the MPC-family traces, ``clipped`` maps each scenario to the
    geometric baselines whose trace leaves them (with its largest |error|, cm)."""
    color = _colors(controllers)
    panels = []
    for sc in scenarios:
        ctx = _path_context(df, sc, contexts)
        if ctx is None:
            continue
        traces = [(c, t) for c, t, _ in _run_traces(out_dir, _representative(df, sc, ctx, sweep), controllers)
                  if _has(t, "s_m", "lat_err_m")]
        if traces:
            panels.append((sc, ctx, traces))
    if not panels:
        return None, {}
    nr, nc = _grid(len(panels))
    fig = _figure(4.2 * nc, 2.7 * nr + 0.6)
    axes = np.atleast_1d(fig.subplots(nr, nc, squeeze=False)).ravel()
    clipped: dict[str, list[tuple[str, float]]] = {}
    for ax, (sc, ctx, traces) in zip(axes, panels):
        mpc_max = 0.0
        for c, t in traces:
            e = 100.0 * _num(t, "lat_err_m").to_numpy(dtype=float)
            ax.plot(_num(t, "s_m") - float(t["s_m"].iloc[0]), e, lw=0.9, label=c, color=color[c])
            if _is_mpc_family(c) and np.isfinite(e).any():
                mpc_max = max(mpc_max, float(np.nanmax(np.abs(e))))
        if mpc_max > 0:
            lim = 1.15 * mpc_max
            ax.set_ylim(-lim, lim)
            for c, t in traces:
                e = 100.0 * _num(t, "lat_err_m").to_numpy(dtype=float)
                if not _is_mpc_family(c) and np.isfinite(e).any() and np.nanmax(np.abs(e)) > lim:
                    clipped.setdefault(sc, []).append((c, float(np.nanmax(np.abs(e)))))
        ax.axhline(0.0, color="grey", lw=0.5)
        title = f"{sc} ({ctx})"
        if sc in clipped:
            title += "\nclipped: " + ", ".join(f"{c} (max {m:.0f} cm)" for c, m in clipped[sc])
        ax.set_title(title, fontsize=7)
        ax.set_xlabel("distance along the path, m", fontsize=7)
        ax.set_ylabel("lateral error, cm", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.grid(True, lw=0.3)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=6)
    fig.suptitle("Lateral error along the path (left positive), every scenario, one run per controller "
                 "(lowest seed); y-limits from the MPC stacks", fontsize=9)
    return fig, clipped


def along_path(out_dir: Path, df: pd.DataFrame, scenarios: list[str], contexts: list[str],
               controllers: list[str], sweep: list[str]) -> list[str]:
    """Draw ``lat_err_along_path.png``; its Markdown."""
    out_dir = Path(out_dir)
    fig, clipped = along_path_figure(out_dir, df, scenarios, contexts, controllers, sweep)
    if fig is None:
        return ["No lateral error along the path: no run has a readable trace.", ""]
    path = out_dir / FIGURES_DIR / "lat_err_along_path.png"
    _save(fig, path)
    note = ""
    if clipped:
        note = (" The y-limits are set by the MPC-family stacks (1.15 × their largest |error|); "
                "geometric baselines that leave them are clipped and named in the panel title ("
                + "; ".join(f"{sc}: " + ", ".join(f"`{c}` up to {m:.0f} cm" for c, m in v)
                            for sc, v in clipped.items()) + ").")
    return _link(out_dir, path, "lateral error along the path", (
        "Lateral error in cm along the path, one panel per scenario (its free-flow run, else its first "
        "context), one run per controller (lowest seed, first sweep point)." + note))


# ------------------------------------------------------------------------------------
# Trajectory with lane boundaries, per scenario
# ------------------------------------------------------------------------------------

def _net_path(out_dir: Path, run_id: str) -> Path | None:
    """The SUMO net a run used: ``-n`` of the SUMO command in its run.json."""
    path = Path(out_dir) / "runs" / str(run_id) / "run.json"
    try:
        cmd = json.loads(path.read_text(encoding="utf-8")).get("sumo_command") or []
    except (OSError, ValueError):
        return None
    for flag, value in zip(cmd, cmd[1:]):
        if flag in ("-n", "--net-file") and Path(value).is_file():
            return Path(value)
    return None


def _offset(shape: np.ndarray, d: float) -> np.ndarray:
    """The polyline ``shape`` (n × 2) offset by ``d`` metres to its left."""
    tan = np.gradient(shape, axis=0)
    norm = np.hypot(tan[:, 0], tan[:, 1])
    norm[norm == 0] = 1.0
    left = np.column_stack([-tan[:, 1], tan[:, 0]]) / norm[:, None]
    return shape + d * left


def lane_boundaries(net_file: Path, bbox: tuple[float, float, float, float]) -> list[np.ndarray]:
    """Both edges (lane centre ± half its width) of every normal lane of the net whose shape
    comes into ``bbox`` = (xmin, ymin, xmax, ymax); [] when the net cannot be read."""
    from predcomp.errors import UsageError
    from predcomp.road.road import read_net

    try:
        net = read_net(net_file)
    except UsageError as exc:
        logger.warning("%s; figures without lane boundaries", exc)
        return []
    xmin, ymin, xmax, ymax = bbox
    lines = []
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            shape = np.asarray(lane.getShape(), dtype=float)
            if shape.ndim != 2 or len(shape) < 2:
                continue
            shape = shape[:, :2]
            if (shape[:, 0].max() < xmin or shape[:, 0].min() > xmax
                    or shape[:, 1].max() < ymin or shape[:, 1].min() > ymax):
                continue
            w = float(lane.getWidth())
            lines += [_offset(shape, w / 2.0), _offset(shape, -w / 2.0)]
    return lines


def scenario_figure(out_dir: Path, df: pd.DataFrame, scenario: str, context: str,
                    controllers: list[str], sweep: list[str]):
    """(Figure, lane-boundary lines drawn) of one scenario and context, or (None, 0)."""
    traces = [(c, t, r) for c, t, r in _run_traces(out_dir, _representative(df, scenario, context, sweep),
                                                     controllers) if _has(t, "x_m", "y_m")]
    if not traces:
        return None, 0
    color = _colors(controllers)
    fig = _figure(8.0, 8.5)
    ax_xy, ax_e, ax_u = fig.subplots(3, 1)
    xs = np.concatenate([t["x_m"].to_numpy(float) for _, t, _ in traces])
    ys = np.concatenate([t["y_m"].to_numpy(float) for _, t, _ in traces])
    ok = np.isfinite(xs) & np.isfinite(ys)
    xs, ys = xs[ok], ys[ok]
    n_lanes = 0
    if xs.size:
        margin = 8.0
        bbox = (xs.min() - margin, ys.min() - margin, xs.max() + margin, ys.max() + margin)
        net = _net_path(out_dir, traces[0][2]["run_id"])
        for i, line in enumerate(lane_boundaries(net, bbox) if net is not None else []):
            ax_xy.plot(line[:, 0], line[:, 1], color="0.55", lw=0.6, gid="lane_boundary",
                       label="lane boundaries (SUMO net)" if i == 0 else None)
            n_lanes += 1
        ax_xy.set_xlim(bbox[0], bbox[2])
        ax_xy.set_ylim(bbox[1], bbox[3])
        if (bbox[3] - bbox[1]) >= 0.2 * (bbox[2] - bbox[0]):
            ax_xy.set_aspect("equal", adjustable="box")
    ref = traces[0][1]
    if _has(ref, "ref_x_m", "ref_y_m"):
        ax_xy.plot(ref["ref_x_m"], ref["ref_y_m"], color="black", lw=1.6, ls="--", label="reference")
    for c, t, _ in traces:
        ax_xy.plot(t["x_m"], t["y_m"], lw=1.0, label=c, color=color[c])
        if _has(t, "s_m", "lat_err_m"):
            ax_e.plot(t["s_m"] - t["s_m"].iloc[0], 100.0 * _num(t, "lat_err_m"), lw=1.0, label=c, color=color[c])
        if _has(t, "time_s", "steer_cmd_rad"):
            ax_u.plot(t["time_s"], t["steer_cmd_rad"], lw=1.0, label=c, color=color[c])
    ax_xy.set(xlabel="x, m (east)", ylabel="y, m (north)",
              title=f"{scenario} — {context}: trajectory (CG) vs reference"
                    + ("" if n_lanes else " (no lane boundaries: net not found)"))
    ax_e.axhline(0.0, color="grey", lw=0.5)
    ax_e.set(xlabel="distance along the path, m", ylabel="lateral error, cm",
             title="lateral error along the path (left positive)")
    ax_u.set(xlabel="time, s", ylabel="steering command, rad", title="road-wheel steering command")
    for ax in (ax_xy, ax_e, ax_u):
        ax.grid(True, lw=0.3)
    ax_xy.legend(fontsize=7, ncols=3)
    return fig, n_lanes


def scenario_section(out_dir: Path, df: pd.DataFrame, scenario: str, context: str,
                     controllers: list[str], sweep: list[str]) -> list[str]:
    """Draw ``scenario_<scenario>_<context>.png``; its Markdown (empty without traces)."""
    out_dir = Path(out_dir)
    fig, n_lanes = scenario_figure(out_dir, df, scenario, context, controllers, sweep)
    if fig is None:
        return []
    path = out_dir / FIGURES_DIR / _safe_name(f"scenario_{scenario}_{context}.png")
    _save(fig, path)
    lanes = ("grey lines: the lane boundaries, each lane's centre line from the scenario's SUMO net "
             "offset by ± half its width" if n_lanes else "no lane boundaries (the run's SUMO net was not found)")
    return [f"### {scenario} — {context}", "", *_link(out_dir, path, scenario, (
        f"{scenario}, context {context}: the trajectory of the centre of gravity against the reference "
        f"({lanes}); lateral error in cm along the path; road-wheel steering command in rad. One run per "
        "controller (lowest seed, first sweep point)."))]


# ------------------------------------------------------------------------------------
# Traffic runs: speed, gaps, lateral error along time
# ------------------------------------------------------------------------------------

def _spans(mask: np.ndarray, t: np.ndarray) -> list[tuple[float, float]]:
    """Time spans [t_start, t_end] of consecutive True steps."""
    out = []
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return out
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], m.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        out.append((float(t[a]), float(t[b - 1]) + dt))
    return out


def _traffic_scenario(df: pd.DataFrame, context: str) -> str | None:
    """The scenario whose baseline runs the traffic limited most in this context."""
    g = df[df["context"] == context]
    if g.empty:
        return None
    base = g[g["controller"] == BASELINE] if (g["controller"] == BASELINE).any() else g
    share = _num(base, "traffic_limited_share").fillna(-1.0)
    order = base.assign(_share=share).groupby("scenario", sort=False)["_share"].max()
    order = order.sort_index(kind="stable").sort_values(ascending=False, kind="stable")
    return str(order.index[0])


def traffic_figure(out_dir: Path, df: pd.DataFrame, context: str, controllers: list[str], sweep: list[str]):
    """(Figure, scenario, traffic-limited spans of the first controller) for one traffic
    context, or (None, scenario, []) when no MPC-family run of it has a trace."""
    scenario = _traffic_scenario(df, context)
    if scenario is None:
        return None, None, []
    shown = [c for c in controllers if _is_mpc_family(c)] or controllers
    traces = [(c, t) for c, t, _ in _run_traces(out_dir, _representative(df, scenario, context, sweep), shown)
              if _has(t, "time_s")]
    if not traces:
        return None, scenario, []
    color = _colors(controllers)
    fig = _figure(8.0, 7.5)
    ax_v, ax_g, ax_e = fig.subplots(3, 1, sharex=True)
    first_t = traces[0][1]
    spans = []
    if "speed_limited_by" in first_t:
        spans = _spans((first_t["speed_limited_by"].astype(str) == "traffic").to_numpy(),
                       first_t["time_s"].to_numpy(float))
    for ax in (ax_v, ax_g, ax_e):
        for i, (a, b) in enumerate(spans):
            ax.axvspan(a, b, color="0.85", lw=0, gid="traffic_limited",
                       label=f"speed limited by traffic ({traces[0][0]})" if i == 0 and ax is ax_v else None)
    for c, t in traces:
        tt = t["time_s"]
        ax_v.plot(tt, _num(t, "vx_mps"), lw=1.0, color=color[c], label=f"{c} vx")
        if "speed_target_mps" in t:
            ax_v.plot(tt, _num(t, "speed_target_mps"), lw=0.8, ls="--", color=color[c], label=f"{c} target")
        ax_g.plot(tt, _num(t, "lead_gap_m"), lw=1.0, color=color[c], label=f"{c} leader gap")
        ax_g.plot(tt, _num(t, "gap_any_m"), lw=0.8, ls=":", color=color[c], label=f"{c} nearest vehicle")
        ax_e.plot(tt, 100.0 * _num(t, "lat_err_m"), lw=1.0, color=color[c], label=c)
    ax_v.set(ylabel="speed, m/s", title=f"{scenario} — {context}: speed (solid vx, dashed target)")
    ax_g.set(ylabel="gap, m", title="gap to the leader (solid) and to the nearest vehicle (dotted), bumper to bumper")
    ax_g.set_ylim(bottom=0.0)
    ax_e.axhline(0.0, color="grey", lw=0.5)
    ax_e.set(xlabel="time, s", ylabel="lateral error, cm", title="lateral error (left positive)")
    for ax in (ax_v, ax_g, ax_e):
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=6, ncols=3, loc="best")
    return fig, scenario, spans


def traffic_figures(out_dir: Path, df: pd.DataFrame, contexts: list[str], controllers: list[str],
                    sweep: list[str]) -> list[str]:
    """Draw ``traffic_<context>.png`` for every traffic context of the batch; their Markdown."""
    out_dir = Path(out_dir)
    traffic = [c for c in TRAFFIC_FIRST if c in contexts] + [
        c for c in contexts if c not in TRAFFIC_FIRST and c not in NO_TRAFFIC]
    if not traffic:
        return ["No traffic runs in this batch (only free-flow contexts): no traffic figure.", ""]
    lines = []
    for ctx in traffic:
        fig, scenario, spans = traffic_figure(out_dir, df, ctx, controllers, sweep)
        if fig is None:
            lines += [f"Context `{ctx}`: no MPC run with a readable trace, no figure.", ""]
            continue
        path = out_dir / FIGURES_DIR / _safe_name(f"traffic_{ctx}.png")
        _save(fig, path)
        share = f"{sum(b - a for a, b in spans):.1f} s" if spans else "no step"
        lines += [f"### {ctx}", "", *_link(out_dir, path, f"traffic run {ctx}", (
            f"Context `{ctx}` on {scenario} (the scenario whose `{BASELINE}` run the traffic limited "
            "longest; lowest seed), MPC stacks only: the ego's speed vx and its speed target (m/s), the "
            "bumper-to-bumper gap to its leader and to the nearest vehicle in any lane (m; gaps beyond "
            "the context range are not drawn), and the lateral error (cm) along time. Grey: the steps in "
            f"which the traffic set the speed target of the first stack ({share})."))]
    return lines


# ------------------------------------------------------------------------------------
# Estimated vs true one-step predictive error, per road type
# ------------------------------------------------------------------------------------

def _r2(true: np.ndarray, est: np.ndarray) -> float:
    ss = float(np.sum((true - true.mean()) ** 2))
    return 1.0 - float(np.sum((est - true) ** 2)) / ss if ss > 0 else math.nan


def _fmt(x: float, digits: int = 3) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def estimate_data(out_dir: Path, df: pd.DataFrame, controllers: list[str]) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """(controller, road type) → (true, estimate) one-step lateral predictive errors in m,
    pooled over the completed runs that logged an estimate."""
    pooled: dict[tuple[str, str], tuple[list, list]] = {}
    for c in controllers:
        if not _is_mpc_family(c):
            continue
        runs = df[(df["controller"] == c) & (df["status"] == COMPLETED)]
        for run_id, rt in zip(runs["run_id"], runs["road_type"]):
            t = _trace(out_dir, run_id)
            if t is None or not _has(t, "pred_err_hat_m", "pred_err_lat_m"):
                continue
            true, est = _num(t, "pred_err_lat_m"), _num(t, "pred_err_hat_m")
            ok = true.notna() & est.notna()
            if ok.any():
                xs, ys = pooled.setdefault((c, str(rt)), ([], []))
                xs.append(true[ok].to_numpy(float))
                ys.append(est[ok].to_numpy(float))
    return {k: (np.concatenate(x), np.concatenate(y)) for k, (x, y) in pooled.items()}


def _training_r2(out_dir: Path) -> str:
    """The training R² sentence from ``elm-comparison.csv`` (written by `predcomp train` in
    `predcomp evaluate`), or "" without it."""
    path = Path(out_dir) / "elm-comparison.csv"
    if not path.is_file():
        return ""
    try:
        cmp_ = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, OSError):
        return ""
    if not {"split", "kind", "test_r2"} <= set(cmp_.columns):
        return ""
    elm = cmp_[cmp_["kind"] == "elm"].set_index("split")["test_r2"]
    parts = [f"{name} split {float(elm[name]):.3f}" for name in ("random", "runwise") if name in elm.index]
    return f" The training R² in `elm-comparison.csv` (ELM, held-out test data) was {', '.join(parts)}." if parts else ""


def estimate_figure(out_dir: Path, data: dict):
    """Hexbin of estimate vs truth (mm), one column per road type, one row per controller."""
    ctrls = list(dict.fromkeys(c for c, _ in data))
    rts = sorted({rt for _, rt in data})
    fig = _figure(3.2 * len(rts), 3.1 * len(ctrls) + 0.4)
    axes = np.atleast_2d(fig.subplots(len(ctrls), len(rts), squeeze=False))
    for i, c in enumerate(ctrls):
        for j, rt in enumerate(rts):
            ax = axes[i, j]
            if (c, rt) not in data:
                ax.set_visible(False)
                continue
            true, est = (1e3 * v for v in data[(c, rt)])
            lim = float(np.nanmax(np.abs(np.concatenate([true, est])))) or 1.0
            ax.hexbin(true, est, gridsize=40, mincnt=1, bins="log", cmap="viridis",
                      extent=(-lim, lim, -lim, lim))
            ax.plot([-lim, lim], [-lim, lim], color="red", lw=0.7, ls="--")
            ax.set_title(f"{c} — {rt}\nR² = {_fmt(_r2(true, est))}, n = {true.size}", fontsize=7)
            ax.set_xlabel("true error, mm", fontsize=7)
            ax.set_ylabel("estimate, mm", fontsize=7)
            ax.tick_params(labelsize=6)
            ax.grid(True, lw=0.3)
    fig.suptitle("Estimated vs true one-step lateral prediction error per road type (hexbin, colour: "
                 "log count; dashed: estimate = true)", fontsize=8)
    return fig


def estimate_section(out_dir: Path, df: pd.DataFrame, controllers: list[str]) -> list[str]:
    """The R² table per road type, the sentence on the training R², the hexbin figure
    ``pred_err_estimate_hexbin.png``; [] when no run logged an estimate."""
    out_dir = Path(out_dir)
    data = estimate_data(out_dir, df, controllers)
    if not data:
        return []
    rows = []
    for c in dict.fromkeys(c for c, _ in data):
        keys = sorted(k for k in data if k[0] == c)
        for k in [*keys, None]:
            if k is None:
                true = np.concatenate([data[x][0] for x in keys])
                est = np.concatenate([data[x][1] for x in keys])
                rt = "all"
            else:
                (true, est), rt = data[k], k[1]
            rmse = float(np.sqrt(np.mean((est - true) ** 2)))
            rows.append(f"| `{c}` | {rt} | {true.size} | {1e3 * float(np.std(true)):.3f} | "
                        f"{1e3 * rmse:.3f} | {_fmt(_r2(true, est))} |")
    path = out_dir / FIGURES_DIR / "pred_err_estimate_hexbin.png"
    _save(estimate_figure(out_dir, data), path)
    flattest = min(data, key=lambda k: (float(np.std(data[k][0])), k))
    f_true, f_est = data[flattest]
    example = (f" (here `{flattest[0]}` on {flattest[1]}: the true error's sd is "
               f"{1e3 * float(np.std(f_true)):.3f} mm and R² {_fmt(_r2(f_true, f_est))})")
    return [
        "| controller | road type | steps | sd of the true error, mm | RMSE, mm | R² |", "|---|---|---|---|---|---|",
        *rows, "",
        "R² = 1 − RMSE² / variance of the true error, so it falls where the true error barely varies: on a "
        "road where the one-step error stays within a fraction of a millimetre a small RMSE still leaves a "
        "low or negative R²" + example + ", while the RMSE column is the error in millimetres. These roads, speeds and traffic also differ from the training scenarios "
        "(`scenarios/training`) the estimator was fitted and tested on." + _training_r2(out_dir), "",
        *_link(out_dir, path, "estimate vs true", (
            "The compensators' estimate against the one-step lateral prediction error the run really had "
            "(mm), pooled over the completed runs of each road type (columns) and compensated stack (rows); "
            "hexagon colour: log number of steps; the title gives R² and the steps.")),
    ]
