"""Results that hold: every test condition as a set of perturbed runs, summarised by medians.

Near the friction limit the compensated loop is so sensitive that one run of it is
no measurement (3e-5 m/s of speed moved a reduction by tens of percent). This module
owns the test conditions of the reproduction (`Condition`, `default_conditions`: the
paper's two DLCs at 75 km/h, a band of milder DLCs where the paper's claim should
hold, the half DLC on the other presets, and every road type's lane-keeping
scenario for the no-harm check), the perturbations of one run (`Perturbation`:
speed within +-0.5 %, start position within +-2 m, the estimator's training seed),
running every condition x perturbation x controller in spawned processes
(`run_conditions`), and the summary (`summarise`): per condition and controller
the median and 10th / 90th percentiles of the RMS error and of its paired
reduction against the MPC alone on the same perturbed run, how many runs beat the
MPC alone, and how many were unstable (lost path, off road, a diverged plant, or a
lateral error above `UNSTABLE_TAIL_M` in the last second: an oscillation that did
not settle). Nothing here chooses a setting; it only measures.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from predcomp.shipped import shipped_root
from predcomp.experiments.regime import KMH, dlc_variant
from predcomp.scenario import Scenario, load_scenario
from predcomp.vehicle.vehicles import DEFAULT_PRESET, preset

REPO = shipped_root()  # the checkout, or the installed package data
SCENARIOS = REPO / "scenarios"
#: Controllers run on every condition (the estimator-free ones are the references:
#: the MPC alone, the MPC with the plant's own parameters, the true error).
CONTROLLERS = ("mpc", "mpc-ideal", "mpc-true", "mpc+elm", "mpc+bp", "mpc+linear", "mpc+elm-model", "mpc+linear-model",
               "mpc+elm-residual", "mpc+elm-dynamics", "mpc+oracle", "mpc+oracle-model")
#: Lane keeping is the no-harm check: the MPC alone and every estimator-driven stack.
LANE_KEEPING_CONTROLLERS = ("mpc", "mpc+elm", "mpc+bp", "mpc+linear", "mpc+elm-model", "mpc+linear-model",
                            "mpc+elm-residual", "mpc+elm-dynamics")
ESTIMATOR_FREE = ("mpc", "mpc-ideal", "mpc-true", "mpc+oracle", "mpc+oracle-model")
SPEED_SPREAD = 0.005  # +-0.5 % of the condition's speed
START_SPREAD_M = 2.0  # +-2 m of start position along the route
DEFAULT_RUNS = 10


@dataclass(frozen=True)
class Condition:
    """One test condition: a scenario, optionally with its DLC amplitude, speed or vehicle replaced.

    ``group`` is "test" (the paper's two runs), "no envelope" (the same without the
    MPC's slip envelope: the paper's MPC has none), "band" (milder DLCs where the claim
    should hold), "vehicle" (another preset, with its own estimators trained on its
    own training runs) or "lane keeping" (no-harm check).
    """

    name: str
    group: str
    scenario: Path
    amplitude_scale: float | None = None
    speed_kmh: float | None = None
    vehicle: str | None = None
    slip_envelope: bool = True

    @property
    def controllers(self) -> tuple[str, ...]:
        return LANE_KEEPING_CONTROLLERS if self.group == "lane keeping" else CONTROLLERS


def default_conditions() -> tuple[Condition, ...]:
    """The reproduction's conditions (none is a training scenario)."""
    full, half = SCENARIOS / "paper_dlc_75kmh.toml", SCENARIOS / "paper_dlc_half_75kmh.toml"
    out = [Condition("paper_dlc_75kmh", "test", full), Condition("half_dlc_75kmh", "test", half)]
    out += [Condition(f"{c.name}_no_envelope", "no envelope", c.scenario, slip_envelope=False) for c in out]
    out += [Condition(f"half_dlc_{v}kmh", "band", half, 0.5, float(v)) for v in (60, 65, 70)]
    out.append(Condition("dlc075_60kmh", "band", half, 0.75, 60.0))
    out += [Condition(f"half_dlc_75kmh_{name}", "vehicle", half, vehicle=name)
            for name in ("compact_car", "suv", "rwd_rear_biased")]
    for path in sorted(SCENARIOS.glob("*.toml")):
        sc = load_scenario(path)
        if sc.reference.maneuver == "lane_centre" and sc.traffic.context == "none":
            out.append(Condition(sc.name, "lane keeping", path))
    return tuple(out)


@dataclass(frozen=True)
class Perturbation:
    """One perturbed run: speed factor, start-position shift (m) and estimator seed."""

    index: int
    speed_factor: float
    start_shift_m: float
    estimator_seed: int


def perturbations(n: int = DEFAULT_RUNS, seed: int = 0) -> tuple[Perturbation, ...]:
    """``n`` perturbations drawn from ``seed`` (the same for every condition: paired runs)."""
    if n < 1:
        raise ValueError(f"need at least one run per condition, got {n}")
    rng = np.random.default_rng(seed)
    speed = rng.uniform(-SPEED_SPREAD, SPEED_SPREAD, n)
    shift = rng.uniform(-START_SPREAD_M, START_SPREAD_M, n)
    return tuple(Perturbation(i, 1.0 + float(speed[i]), float(shift[i]), seed * 1000 + i) for i in range(n))


def on_vehicle(sc: Scenario, name: str) -> Scenario:
    """``sc`` with the ego replaced by the preset ``name``."""
    return dataclasses.replace(sc, ego=dataclasses.replace(sc.ego, vehicle=name, vehicle_params=preset(name)))


def condition_scenario(c: Condition, p: Perturbation, base: Scenario | None = None) -> Scenario:
    """The scenario of condition ``c`` under perturbation ``p``."""
    sc = base if base is not None else load_scenario(c.scenario)
    speed = (c.speed_kmh * KMH if c.speed_kmh is not None else sc.ego.speed_mps) * p.speed_factor
    if c.amplitude_scale is not None or c.speed_kmh is not None:
        amplitude = c.amplitude_scale if c.amplitude_scale is not None else sc.reference.amplitude_scale
        sc = dlc_variant(sc, amplitude, speed, c.name)
    if c.vehicle is not None:
        sc = on_vehicle(sc, c.vehicle)
    if not c.slip_envelope:
        sc = dataclasses.replace(sc, mpc=dataclasses.replace(sc.mpc, slip_envelope=False))
    ego = dataclasses.replace(sc.ego, speed_mps=speed, start_pos_m=max(0.0, sc.ego.start_pos_m + p.start_shift_m))
    return dataclasses.replace(sc, name=f"{c.name}__p{p.index}", ego=ego)


def run_task(task: tuple) -> dict:
    """Worker: one run's manoeuvre metrics (a spawned process; nothing written)."""
    condition, perturbation, controller, scenario, estimators = task
    from predcomp.experiments.runs import run_metrics

    return {"condition": condition, "run": perturbation, "controller": controller,
            **run_metrics(scenario, controller, estimators or {})}


def fit_task(task: tuple) -> tuple:
    """Worker: the deployed estimators of one (vehicle, seed): the paper-feature models on the
    MPC-only table, the residual stack's ELM on its aggregated (DAgger) table if there is one."""
    vehicle, seed, tables, settings = task
    from predcomp.experiments import residual
    from predcomp.learning.training import fit_final

    seeded = dataclasses.replace(settings, seed=seed)
    models = {k: f.model for k, f in fit_final(tables["paper"], seeded).items()}
    if tables.get("residual") is not None:
        models[residual.KIND] = residual.fit(tables["residual"], seeded)
    if tables.get("dynamics") is not None:  # trained once per vehicle (its DAgger and gain are runs)
        models["elm-dynamics"] = tables["dynamics"]
    return vehicle, seed, models


def map_tasks(fn: Callable, tasks: list, workers: int, progress: Callable[[str], None], what: str) -> list:
    if workers <= 1:
        return [fn(t) for t in tasks]
    ctx = multiprocessing.get_context("spawn")
    out = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        for i, r in enumerate(pool.map(fn, tasks, chunksize=1)):
            out.append(r)
            if (i + 1) % 100 == 0:
                progress(f"{what}: {i + 1} / {len(tasks)}")
    return out


def run_conditions(conditions: tuple[Condition, ...], training: dict[str, pd.DataFrame], settings,
                   runs: tuple[Perturbation, ...], workers: int = 2,
                   progress: Callable[[str], None] | None = None,
                   controllers: tuple[str, ...] | None = None,
                   adjust: Callable[[Scenario, str], Scenario] | None = None) -> pd.DataFrame:
    """Every condition x perturbation x controller: one row of `maneuver_metrics` each.

    Parameters
    ----------
    conditions
        What to run.
    training
        Per vehicle preset name, ``{"paper": table, "residual": table or None}``
        (`predcomp.experiments.reproduce.collect`; the residual one aggregated by
        `predcomp.experiments.residual.dagger`), or just the paper table: the estimators of a
        perturbation are fitted on its vehicle's tables with the perturbation's seed.
    settings
        `predcomp.learning.training.TrainSettings` of the estimators.
    runs
        The perturbations (the same for every condition).
    workers
        Spawned processes (1: run in this process).
    controllers
        Only these of each condition's controllers (None: all; must include ``mpc``,
        the reference of the paired reductions).
    adjust
        ``adjust(scenario, controller)`` -> the scenario that controller runs (e.g. its
        tuned MPC settings); None: as built.
    """
    say = progress or (lambda line: None)
    if controllers is not None and "mpc" not in controllers:
        raise ValueError("the perturbed runs need mpc: every reduction is against it")
    vehicles = sorted({c.vehicle or DEFAULT_PRESET for c in conditions})
    missing = [v for v in vehicles if v not in training]
    if missing:
        raise ValueError(f"no training table for vehicle(s) {', '.join(missing)}")
    tables = {v: t if isinstance(t, dict) else {"paper": t} for v, t in training.items()}
    fit_tasks = [(v, p.estimator_seed, tables[v], settings) for v in vehicles for p in runs]
    say(f"robust: fitting {len(fit_tasks)} estimator sets ({len(vehicles)} vehicle(s) x {len(runs)} seeds)")
    models = {(v, s): m for v, s, m in map_tasks(fit_task, fit_tasks, workers, say, "fit")}
    tasks = []
    for c in conditions:
        base = load_scenario(c.scenario)
        for p in runs:
            sc = condition_scenario(c, p, base)
            est = models[(c.vehicle or DEFAULT_PRESET, p.estimator_seed)]
            for ctrl in (k for k in c.controllers if controllers is None or k in controllers):
                run_sc = adjust(sc, ctrl) if adjust is not None else sc
                tasks.append((c.name, p.index, ctrl, run_sc, None if ctrl in ESTIMATOR_FREE else est))
    tasks.sort(key=lambda t: -t[3].duration_s)  # longest first: the pool ends together
    say(f"robust: {len(tasks)} runs ({len(conditions)} conditions x {len(runs)} perturbations)")
    rows = map_tasks(run_task, tasks, workers, say, "robust runs")
    df = pd.DataFrame(rows)
    df["group"] = df["condition"].map({c.name: c.group for c in conditions})
    df["condition"] = pd.Categorical(df["condition"], [c.name for c in conditions], ordered=True)
    df["controller"] = pd.Categorical(df["controller"], list(dict.fromkeys(
        k for c in conditions for k in c.controllers if k in set(df["controller"]))), ordered=True)
    df = df.sort_values(["condition", "controller", "run"]).reset_index(drop=True)
    return df.astype({"condition": str, "controller": str})


def _pct_reduction(base: np.ndarray, new: np.ndarray) -> np.ndarray:
    return 100.0 * (base - new) / base


def summarise(rows: pd.DataFrame) -> dict[str, dict[str, dict]]:
    """``robust[condition][controller]``: medians, percentiles, unstable runs (JSON-ready).

    Reductions are paired: each perturbed run against the MPC alone on the same
    perturbation (+ = better). An unstable run keeps its (large) error in the
    statistics and is counted in ``unstable_runs``.
    """
    out: dict[str, dict[str, dict]] = {}
    for cond, part in rows.groupby("condition", sort=False):
        base = part[part["controller"] == "mpc"].set_index("run")
        entry: dict[str, dict] = {}
        for ctrl, c_rows in part.groupby("controller", sort=False):
            c_rows = c_rows.set_index("run").loc[base.index.intersection(c_rows["run"])]
            rms = c_rows["rms_lat_err_m"].to_numpy(dtype=float)
            mx = c_rows["max_abs_lat_err_m"].to_numpy(dtype=float)
            d = {"runs": int(len(c_rows)), "unstable_runs": int((~c_rows["stable"].astype(bool)).sum()),
                 "rms_median_m": float(np.median(rms)), "rms_p10_m": float(np.percentile(rms, 10)),
                 "rms_p90_m": float(np.percentile(rms, 90)), "max_median_m": float(np.median(mx)),
                 "lat_err_x80_median_m": float(np.nanmedian(c_rows["lat_err_x80_m"].to_numpy(dtype=float)))
                 if c_rows["lat_err_x80_m"].notna().any() else None,
                 "peak_steer_median_rad": float(np.median(c_rows["peak_steer_rad"].to_numpy(dtype=float))),
                 "peak_lat_accel_median_g": float(np.median(c_rows["peak_lat_accel_g"].to_numpy(dtype=float)))}
            if ctrl != "mpc":
                b = base.loc[c_rows.index]
                red = _pct_reduction(b["rms_lat_err_m"].to_numpy(dtype=float), rms)
                red_max = _pct_reduction(b["max_abs_lat_err_m"].to_numpy(dtype=float), mx)
                d.update(rms_reduction_median_pct=float(np.median(red)),
                         rms_reduction_p10_pct=float(np.percentile(red, 10)),
                         rms_reduction_p90_pct=float(np.percentile(red, 90)),
                         max_reduction_median_pct=float(np.median(red_max)),
                         max_reduction_p10_pct=float(np.percentile(red_max, 10)),
                         beats_mpc_runs=int((red > 0).sum()))
            entry[ctrl] = d
        out[cond] = entry
        for ctrl, d in entry.items():
            if ctrl not in ("mpc", CEILING):
                d["gap_closed"] = gap_closed(out, cond, ctrl)
    return out


COMPENSATED = ("mpc+elm", "mpc+bp", "mpc+linear", "mpc+elm-model", "mpc+linear-model", "mpc+elm-residual",
               "mpc+elm-dynamics")
CEILING = "mpc-true"


def gap_closed(robust: dict, cond: str, ctrl: str) -> float | None:
    """``(e_mpc - e_stack) / (e_mpc - e_ceiling)`` on the median RMS errors (None where the ceiling
    does not beat ``mpc``: then there is no gap to close)."""
    e = robust.get(cond, {})
    if not all(k in e for k in ("mpc", CEILING, ctrl)):
        return None
    gap = e["mpc"]["rms_median_m"] - e[CEILING]["rms_median_m"]
    return (e["mpc"]["rms_median_m"] - e[ctrl]["rms_median_m"]) / gap if gap > 0 else None


def gap_table(robust: dict, conditions: tuple[Condition, ...],
              controllers: tuple[str, ...] = ("mpc-ideal", "mpc+elm", "mpc+elm-residual", "mpc+elm-dynamics")) -> str:
    """Conditions x stacks: median RMS of ``mpc`` and of the ceiling ``mpc-true`` (same weights), then
    each stack's median RMS and the gap it closes, `gap_closed` ("no gap": the ceiling does not beat ``mpc``)."""
    lines = ["| condition | group | `mpc` RMS (m) | `mpc-true` RMS (m) | "
             + " | ".join(f"`{c}` RMS (m), gap closed" for c in controllers) + " |",
             "|" + "---|" * (4 + len(controllers))]
    for c in conditions:
        e = robust.get(c.name)
        if not e or "mpc" not in e or CEILING not in e:
            continue
        cells = []
        for k in controllers:
            if k not in e:
                cells.append("")
                continue
            g = gap_closed(robust, c.name, k)
            cells.append(f"{e[k]['rms_median_m']:.4f}, " + (f"{g:+.2f}" if g is not None else "no gap"))
        lines.append(f"| {c.name} | {c.group} | {e['mpc']['rms_median_m']:.4f} | {e[CEILING]['rms_median_m']:.4f} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def targets(robust: dict, conditions: tuple[Condition, ...]) -> dict[str, dict]:
    """The reproduction's targets on the medians, each with the measured values beside it."""
    def best(cond: str) -> tuple[str | None, dict]:
        cands = {k: v for k, v in robust.get(cond, {}).items() if k in COMPENSATED}
        if not cands:
            return None, {}
        name = max(cands, key=lambda k: min(cands[k]["rms_reduction_median_pct"],
                                            cands[k]["max_reduction_median_pct"]))
        return name, cands[name]

    out: dict[str, dict] = {}
    name, h = best("half_dlc_75kmh")
    if name:
        out["half_dlc_median_rms_and_max_minus_40pct_p10_beats_mpc"] = {
            "reached": bool(h["rms_reduction_median_pct"] >= 40 and h["max_reduction_median_pct"] >= 40
                            and h["rms_reduction_p10_pct"] > 0), "stack": name,
            "rms_median_pct": h["rms_reduction_median_pct"], "max_median_pct": h["max_reduction_median_pct"],
            "rms_p10_pct": h["rms_reduction_p10_pct"]}
    if "paper_dlc_75kmh" in robust:
        cands = {k: v for k, v in robust["paper_dlc_75kmh"].items() if k in COMPENSATED}
        name = max(cands, key=lambda k: cands[k]["rms_reduction_median_pct"])
        p = cands[name]
        out["paper_dlc_median_rms_minus_25pct_no_unstable"] = {
            "reached": bool(p["rms_reduction_median_pct"] >= 25 and p["unstable_runs"] == 0), "stack": name,
            "rms_median_pct": p["rms_reduction_median_pct"], "unstable_runs": p["unstable_runs"]}
    band = [c.name for c in conditions if c.group == "band" and c.name in robust]
    if band:
        worst = {cond: {k: robust[cond][k]["runs"] - robust[cond][k]["beats_mpc_runs"]
                        for k in ("mpc+elm", "mpc+elm-residual") if k in robust[cond]} for cond in band}
        out["band_every_run_beats_mpc"] = {
            "reached": all(v == 0 for w in worst.values() for v in w.values()),
            "runs_not_beating_mpc": worst}
    lane = [c.name for c in conditions if c.group == "lane keeping" and c.name in robust]
    if lane:
        changes = {cond: {k: -robust[cond][k]["rms_reduction_median_pct"]
                          for k in COMPENSATED if k in robust[cond]} for cond in lane}
        out["lane_keeping_no_harm_2pct"] = {
            "reached": all(v <= 2.0 for w in changes.values() for v in w.values()),
            "median_rms_change_pct": changes}
    return out


def dynamics_targets(robust: dict, conditions: tuple[Condition, ...], stack: str = "mpc+elm-dynamics") -> dict[str, dict]:
    """The learned-dynamics stack's targets on the medians and 10th percentiles: no harm on every
    condition (p10 >= -2 %), gap closed >= 0.6 on the band and vehicle conditions (None where the
    ceiling does not beat ``mpc``), the half DLC's RMS and max >= +40 %, the paper DLC's RMS >= +25 %
    with no unstable run."""
    names = [c.name for c in conditions if stack in robust.get(c.name, {})]
    if not names:
        return {}
    out: dict[str, dict] = {}
    p10 = {n: robust[n][stack]["rms_reduction_p10_pct"] for n in names}
    out["no_harm_p10_minus_2pct"] = {"reached": all(v >= -2.0 for v in p10.values()), "rms_p10_pct": p10}
    wide = [c.name for c in conditions if c.group in ("band", "vehicle") and c.name in names]
    gaps = {n: gap_closed(robust, n, stack) for n in wide}
    ceiling = {n: robust[n]["mpc"]["rms_median_m"] - robust[n][CEILING]["rms_median_m"]
               for n in wide if CEILING in robust[n]}
    out["gap_closed_0.6_band_and_vehicle"] = {
        "reached": bool(gaps) and all(g is not None and g >= 0.6 for g in gaps.values()),
        "gap_closed": gaps, "ceiling_gain_over_mpc_m": ceiling}
    if "half_dlc_75kmh" in names:
        h = robust["half_dlc_75kmh"][stack]
        out["half_dlc_rms_and_max_40pct"] = {
            "reached": bool(h["rms_reduction_median_pct"] >= 40 and h["max_reduction_median_pct"] >= 40),
            "rms_median_pct": h["rms_reduction_median_pct"], "max_median_pct": h["max_reduction_median_pct"]}
    if "paper_dlc_75kmh" in names:
        p = robust["paper_dlc_75kmh"][stack]
        out["paper_dlc_rms_25pct_no_unstable"] = {
            "reached": bool(p["rms_reduction_median_pct"] >= 25 and p["unstable_runs"] == 0),
            "rms_median_pct": p["rms_reduction_median_pct"], "unstable_runs": p["unstable_runs"]}
    return out


def _cell(d: dict) -> str:
    text = f"{d['rms_reduction_median_pct']:+.0f} % [{d['rms_reduction_p10_pct']:+.0f}, {d['rms_reduction_p90_pct']:+.0f}]"
    if d["unstable_runs"]:
        text += f" ({d['unstable_runs']} unstable)"
    return text


def markdown_table(robust: dict, conditions: tuple[Condition, ...],
                   controllers: tuple[str, ...] = ("mpc-ideal", "mpc-true", "mpc+elm", "mpc+elm-model",
                                                   "mpc+elm-residual", "mpc+elm-dynamics", "mpc+oracle")) -> str:
    """Conditions (rows) x controllers: the MPC's median RMS, then each stack's median RMS
    reduction [10th, 90th percentile] over the perturbed runs (+ = better)."""
    lines = ["| condition | group | runs | `mpc` RMS over the manoeuvre, median [p10, p90] (m) | "
             + " | ".join(f"`{c}` RMS reduction" for c in controllers) + " |",
             "|" + "---|" * (4 + len(controllers))]
    for c in conditions:
        e = robust.get(c.name)
        if not e or "mpc" not in e:
            continue
        m = e["mpc"]
        cells = [_cell(e[k]) if k in e else "" for k in controllers]
        mpc = f"{m['rms_median_m']:.3f} [{m['rms_p10_m']:.3f}, {m['rms_p90_m']:.3f}]"
        if m["unstable_runs"]:
            mpc += f" ({m['unstable_runs']} unstable)"
        lines.append(f"| {c.name} | {c.group} | {m['runs']} | {mpc} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
