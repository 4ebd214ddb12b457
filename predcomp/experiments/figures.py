"""Figures of the paper reproduction (paper Fig. 5-8 equivalents), drawn from files only.

This module owns the plots: estimated vs true one-step lateral predictive error
for ELM, BP and linear on a test run (Fig. 5), trajectories against the reference
(Fig. 6), heading (Fig. 7) and steering input (Fig. 8) for the MPC alone and
with the compensators. It reads only the CSVs that `predcomp.experiments.reproduce` wrote
(``<prefix>estimation.csv``, ``runs/<scenario>__<controller>/trace.csv``) and
uses matplotlib's non-interactive Agg backend.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd

logger = logging.getLogger(__name__)

SHOWN = ("mpc", "mpc+elm", "mpc+elm-model", "mpc+oracle", "mpc-ideal")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def estimation_figure(estimation_csv: Path, out_png: Path, title: str) -> Path:
    """Fig. 5: true vs estimated one-step lateral predictive error along the run."""
    plt = _plt()
    df = pd.read_csv(estimation_csv)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(df["time_s"], 1e3 * df["true_pred_err_lat_m"], "k-", lw=2, label="true")
    for kind, style in (("elm", "r--"), ("bp", "b:"), ("linear", "g-.")):
        col = f"{kind}_pred_err_lat_m"
        if col in df:
            ax.plot(df["time_s"], 1e3 * df[col], style, lw=1.2, label=kind.upper())
    ax.set_xlabel("time (s)")
    ax.set_ylabel("one-step lateral predictive error (mm)")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def run_figures(runs_dir: Path, scenario: str, out_prefix: Path, controllers=SHOWN) -> list[Path]:
    """Fig. 6-8: trajectory vs reference, heading, steering, from the run traces."""
    plt = _plt()
    traces = {}
    for ctrl in controllers:
        f = runs_dir / f"{scenario}__{ctrl}" / "trace.csv"
        if f.is_file():
            traces[ctrl] = pd.read_csv(f)
    if not traces:
        return []
    ref = next(iter(traces.values()))
    written = []
    panels = (
        ("trajectory", "lateral position y (m)", lambda d: d["y_m"], lambda d: d["ref_y_m"]),
        ("heading", "heading (rad)", lambda d: d["yaw_rad"], lambda d: d["ref_heading_rad"]),
        ("steering", "steering command (rad)", lambda d: d["steer_cmd_rad"], None),
        ("lateral_error", "lateral error (m)", lambda d: d["lat_err_m"], None),
    )
    for name, ylabel, value, reference in panels:
        fig, ax = plt.subplots(figsize=(8, 4))
        if reference is not None:
            ax.plot(ref["x_m"], reference(ref), "k-", lw=2.5, alpha=0.5, label="reference")
        for ctrl, d in traces.items():
            ax.plot(d["x_m"], value(d), lw=1.2, label=ctrl)
        ax.set_xlabel("x (m)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{scenario}: {name}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = Path(f"{out_prefix}_{name}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def draw_all(out_dir: Path, tests: list[tuple[str, str]]) -> list[str]:
    """Every figure of a reproduction folder; returns paths relative to it."""
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    files: list[Path] = []
    for prefix, scenario in tests:
        est = out_dir / f"{prefix}estimation.csv"
        if est.is_file():
            files.append(estimation_figure(est, fig_dir / f"{prefix}fig5_estimation.png",
                                           f"{scenario}: estimated vs true predictive error"))
        files += run_figures(out_dir / "runs", scenario, fig_dir / f"{prefix}fig6-8")
    return [str(f.relative_to(out_dir)) for f in files]
