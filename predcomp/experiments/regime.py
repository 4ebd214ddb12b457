"""Where the compensation helps: an operating-point map beside the test runs.

The regime map (`predcomp.experiments.reproduce`) runs the test manoeuvre (the DLC of the
half-amplitude test scenario, same road, vehicle and model mismatch) on a grid of
amplitudes and speeds that are neither test nor training runs, with the MPC alone,
the MPC with the plant's own parameters (the headroom: what a perfect model would
give) and the compensated stacks, including the oracle (the true error: the ceiling
of the compensation structure itself). Its peak lateral acceleration shows how near
the friction limit each point is. One run per point: the spread of a single run is
what `predcomp.experiments.robust` measures. Nothing here chooses a setting; it only measures.
"""

from __future__ import annotations

import dataclasses
import math

import pandas as pd

from predcomp.errors import UsageError
from predcomp.scenario import Scenario

KMH = 1.0 / 3.6  # m/s per km/h
#: (DLC amplitude scale, speed km/h) of the regime map: none is a test run (75 km/h) or a
#: training scenario (full DLC 60 / 67, half 55 / 90, 0.75 at 70 km/h).
REGIME_GRID: tuple[tuple[float, float], ...] = tuple(
    (a, v) for a in (0.25, 0.5, 1.0) for v in (50.0, 65.0, 80.0))
REGIME_CONTROLLERS = ("mpc", "mpc-ideal", "mpc+elm", "mpc+elm-model", "mpc+elm-residual", "mpc+oracle",
                      "mpc+oracle-model")


def dlc_variant(base: Scenario, amplitude_scale: float, speed_mps: float, name: str) -> Scenario:
    """``base`` with its DLC amplitude and ego speed replaced (everything else kept)."""
    if base.reference.maneuver != "double_lane_change":
        raise UsageError(f"the regime map needs a double-lane-change scenario, {base.name} has "
                         f"'{base.reference.maneuver}'")
    return dataclasses.replace(
        base, name=name, reference=dataclasses.replace(base.reference, amplitude_scale=amplitude_scale),
        ego=dataclasses.replace(base.ego, speed_mps=speed_mps))


def regime_map(base: Scenario, tests: list[Scenario], estimators: dict,
               grid: tuple[tuple[float, float], ...] = REGIME_GRID,
               controllers: tuple[str, ...] = REGIME_CONTROLLERS, progress=None,
               adjust=None) -> pd.DataFrame:
    """Every controller on every (amplitude, km/h) point of ``grid``: one row each.

    ``adjust(scenario, controller)`` may replace a controller's scenario (its MPC settings).

    Raises
    ------
    UsageError
        If a grid point is one of the test runs (same amplitude and speed).
    """
    from predcomp.experiments.runs import run_metrics

    say = progress or (lambda line: None)
    taken = {(t.reference.amplitude_scale, round(t.ego.speed_mps, 3)) for t in tests}
    rows = []
    for amplitude, kmh in grid:
        if (amplitude, round(kmh * KMH, 3)) in taken:
            raise UsageError(f"regime point amplitude {amplitude} at {kmh:g} km/h is a test run")
        sc = dlc_variant(base, amplitude, kmh * KMH, f"regime_{amplitude:g}_{kmh:g}kmh")
        say(f"regime map: DLC x{amplitude:g} at {kmh:g} km/h")
        for ctrl in controllers:
            run_sc = adjust(sc, ctrl) if adjust is not None else sc
            rows.append({"amplitude_scale": amplitude, "speed_kmh": kmh, "controller": ctrl,
                         **run_metrics(run_sc, ctrl, estimators)})
    return pd.DataFrame(rows)


def reductions(rows: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    """RMS reduction (%) of every controller against ``mpc`` in the same group ``keys``."""
    base = rows[rows["controller"] == "mpc"].set_index(keys)["rms_lat_err_m"]
    out = rows[rows["controller"] != "mpc"].copy()
    ref = out.set_index(keys).index.map(base)
    out["rms_reduction_pct"] = 100.0 * (ref.to_numpy() - out["rms_lat_err_m"].to_numpy()) / ref.to_numpy()
    return out


def _pct(v: float) -> str:
    return f"{v:+.0f} %" if math.isfinite(v) else "–"


def regime_markdown(rows: pd.DataFrame) -> list[str]:
    """The map as a table: one line per point, RMS reduction per controller (+ = better)."""
    if rows.empty:
        return []
    red = reductions(rows, ["amplitude_scale", "speed_kmh"]).set_index(
        ["amplitude_scale", "speed_kmh", "controller"])
    base = rows[rows["controller"] == "mpc"].set_index(["amplitude_scale", "speed_kmh"])
    others = [c for c in dict.fromkeys(rows["controller"]) if c != "mpc"]
    lines = ["", "## Where compensation helps (regime map, no test or training run)", "",
             "The test manoeuvre at other amplitudes and speeds; RMS lateral-error reduction against "
             "the MPC alone (+ = better); `mpc-ideal` (the plant's own parameters) is the headroom, "
             "the oracle the ceiling of the compensation structure. Peak \\|a_y\\| is the MPC's.", "",
             "| DLC amplitude | km/h | peak \\|a_y\\| (g) | MPC RMS (m) | " + " | ".join(others) + " |",
             "|---|---|---|---|" + "---|" * len(others)]
    for (amp, kmh), b in base.iterrows():
        cells = []
        for c in others:
            key = (amp, kmh, c)
            if key in red.index:
                row = red.loc[key]
                cells.append(_pct(row["rms_reduction_pct"]) + ("" if row["stable"] else " (unstable)"))
            else:
                cells.append("–")
        lines.append(f"| {amp:g} | {kmh:g} | {b['peak_lat_accel_g']:.2f} | {b['rms_lat_err_m']:.4f} | "
                     + " | ".join(cells) + " |")
    return lines
