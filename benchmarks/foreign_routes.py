"""No harm off the training envelope (issue 16): `mpc+elm` against `mpc` on every route of
the foreign-net corpus (tests/foreign_nets.py: nets built with netconvert and SUMO's own
example nets), free flow, a few perturbed runs per route (cruise speed x 0.9 / 1.0 / 1.1,
start position + 0 / + 20 m).

Per run: the RMS lateral error of both stacks and its change in % (``(elm - mpc) / mpc``),
the share of mpc+elm's steps whose estimate was faded (``comp_gate < 1``) and which
features left the training envelope (in training standard deviations). Per route: the
median change over its runs; overall: the median over routes (issue 16's target: <= +2 %)
and over all runs. Writes ``OUT/foreign_routes.json`` and prints a table.

The model is the one the default evaluation ships (``predcomp collect scenarios/training``,
``predcomp train --features invariant``), trained into ``OUT/elm.npz`` unless ``--model``
names one.

``--floor-scale 1`` runs mpc+elm with the compensator's noise floor on
(``compensator.estimate_floor_scale``; off by default).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/foreign_routes.py --out /tmp/foreign [--model elm.npz] [--floor-scale 1]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the corpus builders

SPEED_FACTORS = (0.9, 1.0, 1.1)
START_OFFSETS_M = (0.0, 20.0)
DURATION_S = 15.0
#: mpc's RMS below this, m, is too small for a percentage (the report's 2 cm rule): such
#: runs are listed but left out of the medians
MIN_RMS_M = 0.02


def shipped_model(out: Path) -> Path:
    """The default evaluation's model (collect the training runs, train invariant), cached."""
    from predcomp.cli import main as cli

    model = out / "elm.npz"
    if not model.is_file():
        data = out / "train.csv"
        if cli(["collect", str(REPO / "scenarios" / "training"), "--out", str(data)]) or \
                cli(["train", str(data), "--out", str(model), "--features", "invariant"]):
            raise SystemExit("collect / train failed")
    return model


def envelope_excess(model, trace) -> tuple[np.ndarray, np.ndarray]:
    """Per step and feature: how far outside the training envelope, training std (0 inside)."""
    from predcomp.learning.features import trace_features

    x = trace_features(trace, model.feature_names)
    z = (x - model.x_scaler.mean) / model.x_scaler.scale
    return np.maximum(np.maximum(z - model.envelope_hi, model.envelope_lo - z), 0.0), x


def run_route(fnet, folder: Path, model, floor_scale: float) -> list[dict]:
    import dataclasses

    import foreign_nets as fn

    from predcomp.errors import ScenarioError
    from predcomp.scenario import load_scenario
    from predcomp.sim.cosim import run_scenario

    rows = []
    for factor in SPEED_FACTORS:
        for offset in START_OFFSETS_M:
            speed, start = round(fnet.speed_mps * factor, 2), fnet.start_pos_m + offset
            row = {"route": fnet.name, "speed_mps": speed, "start_pos_m": start}
            try:
                sc = load_scenario(fn.scenario_file(folder, fnet, DURATION_S, speed_mps=speed, start_pos_m=start))
            except ScenarioError as exc:
                rows.append({**row, "skipped": str(exc)})
                continue
            base = run_scenario(sc, "mpc").metrics
            sc = dataclasses.replace(sc, compensator=dataclasses.replace(sc.compensator,
                                                                         estimate_floor_scale=floor_scale))
            comp = run_scenario(sc, "mpc+elm", estimators={"elm": model})
            m = comp.metrics
            excess, _ = envelope_excess(model, comp.trace)
            gate = comp.trace["comp_gate"].to_numpy(dtype=float)
            worst = excess.max(axis=0)
            out_share = (excess > 0).mean(axis=0)
            row.update(
                status_mpc=base["status"], status_elm=m["status"],
                rms_mpc_m=base["rms_lat_err_m"], rms_elm_m=m["rms_lat_err_m"],
                change_pct=100.0 * (m["rms_lat_err_m"] - base["rms_lat_err_m"]) / base["rms_lat_err_m"]
                if base["rms_lat_err_m"] > 0 else math.nan,
                gated_share=float(np.mean(gate < 1.0)), faded_out_share=float(np.mean(gate <= 0.0)),
                steer_comp_rms_rad=float(np.sqrt(np.mean(comp.trace["steer_comp_rad"].to_numpy(float) ** 2))),
                # the comp's share on steps inside the envelope (gate 1): the harm the gate cannot see
                steer_comp_rms_in_envelope_rad=float(np.sqrt(np.mean(
                    comp.trace["steer_comp_rad"].to_numpy(float)[gate >= 1.0] ** 2))) if (gate >= 1.0).any() else 0.0,
                excess_max_std={n: round(float(v), 2) for n, v in zip(model.feature_names, worst) if v > 0},
                excess_step_share={n: round(float(v), 3) for n, v in zip(model.feature_names, out_share) if v > 0},
            )
            rows.append(row)
    return rows


def summarise(rows: list[dict]) -> dict:
    """Medians of the change: with every completed run (issue 16's target), and with the
    report's rule (only runs whose mpc RMS is at least `MIN_RMS_M`); absolute changes, mm;
    and whether the harm comes from steps inside the envelope (the fade cannot see those)."""
    done = [r for r in rows if "change_pct" in r and r["status_mpc"] == r["status_elm"] == "completed"]
    floor = [r for r in done if r["rms_mpc_m"] >= MIN_RMS_M]
    names = list(dict.fromkeys(r["route"] for r in rows))

    def med(values) -> float:
        values = [v for v in values if math.isfinite(v)]
        return float(np.median(values)) if values else math.nan

    per_route = {n: med(r["change_pct"] for r in done if r["route"] == n) for n in names}
    per_route_mm = {n: med(1e3 * (r["rms_elm_m"] - r["rms_mpc_m"]) for r in done if r["route"] == n) for n in names}
    per_route_floor = {n: med(r["change_pct"] for r in floor if r["route"] == n) for n in names}
    harmed = [r for r in done if r["change_pct"] > 2.0]
    return {
        "median_change_pct_over_routes": med(per_route.values()),
        "median_change_pct_over_runs": med(r["change_pct"] for r in done),
        "per_route_median_change_pct": per_route,
        "per_route_median_change_mm": per_route_mm,
        "max_change_mm": max((1e3 * (r["rms_elm_m"] - r["rms_mpc_m"]) for r in done), default=math.nan),
        f"median_change_pct_over_routes_mpc_rms_ge_{MIN_RMS_M:g}m": med(per_route_floor.values()),
        f"runs_mpc_rms_ge_{MIN_RMS_M:g}m": len(floor),
        "runs": len(rows), "runs_completed_both": len(done),
        "harmed_runs_over_2pct": len(harmed),
        "harmed_runs_entirely_in_envelope": sum(r["gated_share"] == 0.0 for r in harmed),
        "harmed_runs_median_gated_share": med(r["gated_share"] for r in harmed),
        "not_completed": [(r["route"], r["speed_mps"], r["start_pos_m"], r["status_mpc"], r["status_elm"])
                          for r in rows if "status_mpc" in r and not r["status_mpc"] == r["status_elm"] == "completed"],
        "target_pct": 2.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder (the corpus and model go here)")
    ap.add_argument("--model", type=Path, help="ELM model file (default: train the shipped one into OUT)")
    ap.add_argument("--routes", help="comma-separated corpus routes (default: all)")
    ap.add_argument("--floor-scale", type=float, default=0.0,
                    help="compensator.estimate_floor_scale of mpc+elm (default 0: the shipped default, off)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    import foreign_nets as fn

    from predcomp.learning.estimators import load_model

    args.out.mkdir(parents=True, exist_ok=True)
    model = load_model(args.model or shipped_model(args.out))
    builders = fn.BUILDERS
    names = args.routes.split(",") if args.routes else list(builders)
    rows: list[dict] = []
    for name in names:
        fnet = builders[name](args.out / "corpus" / name)
        for r in run_route(fnet, args.out / "corpus" / name, model, args.floor_scale):
            rows.append(r)
            if "skipped" in r:
                print(f"{name:16s} v={r['speed_mps']:5.2f} start={r['start_pos_m']:5.0f}  skipped: {r['skipped'][-90:]}")
                continue
            print(f"{name:16s} v={r['speed_mps']:5.2f} start={r['start_pos_m']:5.0f}  mpc {r['rms_mpc_m']:.4f} m"
                  f"  elm {r['rms_elm_m']:.4f} m  {r['change_pct']:+7.1f} %  gated {r['gated_share']:.2f}"
                  f"  {r['status_mpc']}/{r['status_elm']}  out: {r['excess_max_std']}", flush=True)
    summary = summarise(rows)
    summary["estimate_floor_scale"] = args.floor_scale
    (args.out / "foreign_routes.json").write_text(json.dumps({"summary": summary, "runs": rows,
                                                             "model": str(args.model or args.out / "elm.npz"),
                                                             "model_meta": model.meta}, indent=1, default=str))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
