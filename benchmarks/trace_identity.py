"""Fingerprints of shipped runs, to check that a performance change leaves behaviour alone.

Runs the shipped scenarios in the batch's traffic contexts (free, light, dense, lead_brake,
cut_in, overtake, evasive, merge; plus the ``scenarios/traffic`` files' own traffic) with
``mpc`` and ``mpc+elm``, and the plugin mode on the benchmark's generated grid city, and
writes per run the sha256 of its trace (every column but the wall-clock ones) and its
metrics (every key but the wall-clock ones) as JSON. ``--compare OLD.json NEW.json``
reports every difference; columns that only one side has (a new trace column) are left
out of the trace hash, so a run whose old columns are unchanged still compares equal.

    python benchmarks/trace_identity.py --out /tmp/ids.json --model MODEL.npz
    python benchmarks/trace_identity.py --compare /tmp/ids_old.json /tmp/ids_new.json
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import multiprocessing
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
CONTEXTS = ("free", "light", "dense", "lead_brake", "cut_in", "overtake", "evasive", "merge")
CONTROLLERS = ("mpc", "mpc+elm")
# metrics that depend on the trace's column set (recomputed from the common columns)
COLUMN_SET_KEYS = ("ego_trace_sha256",)
PLUGIN_VEHICLES = (100, 1000)
PLUGIN_SIM_S = 20.0


def _trace_fingerprint(csv_text: str) -> dict:
    """Per column, the sha256 of its text as trace.csv has it (timing columns left out)."""
    from predcomp.sim.records import TIMING_COLUMNS

    trace = pd.read_csv(io.StringIO(csv_text), dtype=str, keep_default_na=False)
    return {c: hashlib.sha256("\n".join(trace[c]).encode()).hexdigest()
            for c in trace.columns if c not in TIMING_COLUMNS}


def _plain_metrics(metrics: dict) -> dict:
    from predcomp.experiments.batch_store import is_timing_key

    return {k: v for k, v in metrics.items() if not is_timing_key(k) and k not in COLUMN_SET_KEYS}


def batch_runs(model: str, out_dir: Path) -> dict:
    from predcomp.experiments.batch import run_batch
    from predcomp.experiments.batch_plan import plan_batch

    runs = {}
    plans = [plan_batch([str(p) for p in sorted((REPO / "scenarios").glob("*.toml"))], CONTROLLERS,
                        CONTEXTS, models=[model]),
             plan_batch([str(REPO / "scenarios" / "traffic")], CONTROLLERS, ("scenario",), models=[model])]
    for i, plan in enumerate(plans):
        out = out_dir / f"batch{i}"
        run_batch(plan, out, workers=2)
        for spec in plan.runs:
            d = out / "runs" / spec.run_id
            key = f"{spec.scenario_name}|{spec.context}|{spec.controller}|{spec.seed}"
            if not (d / "metrics.json").is_file():
                runs[key] = {"error": (d / "error.json").read_text() if (d / "error.json").is_file() else "?"}
                continue
            metrics = json.loads((d / "metrics.json").read_text())
            runs[key] = {"trace": _trace_fingerprint((d / "trace.csv").read_text()),
                         "metrics": _plain_metrics(metrics)}
    return runs


def _plugin_run(task: tuple) -> dict:
    """One plugin-mode run in a fresh process (libsumo: one take-over per process)."""
    cfg, takeover, steps, seed = task
    import libsumo

    from predcomp.sim.metrics import interaction_metrics, tracking_metrics
    from predcomp.sim.plugin import TakeOver
    from predcomp.sim.sumo_bridge import sumo_binary

    libsumo.start([str(sumo_binary()), "-c", cfg, "--seed", str(seed), "--no-step-log", "true",
                   "--no-warnings", "true", "--collision.action", "none", "--time-to-teleport", "-1"])
    try:
        ego = TakeOver(libsumo, "ego", takeover)
        for _ in range(steps):
            libsumo.simulationStep()
            ego.step()
            if ego.outcome:
                break
        trace = ego.trace()
    finally:
        libsumo.close()
    metrics = {**tracking_metrics(trace, 0.05), **interaction_metrics(trace),
               "outcome": ego.outcome.status if ego.outcome else "running", "rows": len(trace)}
    return {"trace": _trace_fingerprint(trace.to_csv(index=False, float_format="%.9g")),
            "metrics": _plain_metrics(metrics)}


def plugin_runs(work: Path) -> dict:
    from predcomp.experiments.bench_loop import grid_city

    runs = {}
    ctx = multiprocessing.get_context("spawn")
    for n in PLUGIN_VEHICLES:
        cfg, takeover = grid_city(work, n, 1)
        with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            runs[f"plugin_grid_{n}"] = pool.submit(
                _plugin_run, (str(cfg), str(takeover), int(PLUGIN_SIM_S / 0.05), 1)).result()
    return runs


def compare(old: dict, new: dict) -> list[str]:
    problems = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a is None or b is None:
            problems.append(f"{key}: only in {'new' if a is None else 'old'}")
            continue
        if "error" in a or "error" in b:
            if a != b:
                problems.append(f"{key}: error differs")
            continue
        common = sorted(set(a["trace"]) & set(b["trace"]))
        diff_cols = [c for c in common if a["trace"][c] != b["trace"][c]]
        if diff_cols:
            problems.append(f"{key}: trace columns differ: {diff_cols}")
        ma, mb = a["metrics"], b["metrics"]
        for k in sorted(set(ma) & set(mb)):
            if ma[k] != mb[k] and not (ma[k] != ma[k] and mb[k] != mb[k]):  # NaN == NaN here
                problems.append(f"{key}: metric {k}: {ma[k]!r} -> {mb[k]!r}")
    return problems


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out")
    ap.add_argument("--model", help="ELM model file for mpc+elm")
    ap.add_argument("--compare", nargs=2, metavar=("OLD", "NEW"))
    ap.add_argument("--no-plugin", action="store_true")
    args = ap.parse_args()
    if args.compare:
        old, new = (json.loads(Path(p).read_text()) for p in args.compare)
        problems = compare(old, new)
        print("\n".join(problems) if problems else f"identical: {len(old)} runs")
        return 1 if problems else 0
    if not (args.out and args.model):
        ap.error("--out and --model are needed (or --compare)")
    with tempfile.TemporaryDirectory(prefix="trace-identity-") as tmp:
        runs = batch_runs(args.model, Path(tmp))
        if not args.no_plugin:
            runs |= plugin_runs(Path(tmp))
    Path(args.out).write_text(json.dumps(runs, indent=1, sort_keys=True, default=str))
    print(f"{len(runs)} runs -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
