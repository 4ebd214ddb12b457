"""The files of a batch's results folder (layout: `predcomp.experiments.batch`).

Writes a run's folder (run.json, trace.csv, metrics.json or error.json), tells a finished
run by its metrics.json (`is_finished`), collects the run folders into metrics.csv,
timing.csv and skipped.csv (`write_tables`) and writes batch.json; every file atomically.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from predcomp.errors import PredcompError
from predcomp.experiments.batch_plan import BatchPlan, RunSpec
from predcomp.experiments.executors import STATUS_ERROR, RunOutcome
from predcomp.experiments.results import METRICS_FILE, TRACE_FILE, metrics_json
from predcomp.experiments.results import write_atomic as _write_atomic

RUNS_DIR = "runs"
RUN_FILE = "run.json"
ERROR_FILE = "error.json"
METRICS_CSV = "metrics.csv"
TIMING_CSV = "timing.csv"
SKIPPED_CSV = "skipped.csv"
BATCH_JSON = "batch.json"
#: Parameter columns of metrics.csv, before the sweep keys, status and the metrics.
PARAM_COLUMNS = ("run_id", "scenario", "road_type", "controller", "context", "seed")
#: Keys of metrics.json that restate a parameter column (the column wins).
_PARAM_KEYS = ("scenario", "road_type", "controller", "seed")
#: The traffic context whose runs are the free-flow counterparts (metrics.csv same_as_free).
FREE_CONTEXT = "free"
#: The metrics.json key with the hash of the ego's trace (predcomp.sim.records.ego_trace_sha256).
HASH_KEY = "ego_trace_sha256"
# Status of rows without a metrics.json or an error.json
STATUS_PENDING = "pending"


def is_timing_key(key: str) -> bool:
    """True for wall-clock metrics (they differ between two runs of the same spec).

    The rule: ``wall_s``, ``*_wall_s``, ``*realtime_factor`` and every ``*_ms`` key.
    """
    return key == "wall_s" or key.endswith(("_wall_s", "realtime_factor", "_ms"))


# ------------------------------------------------------------------------------------
# Files
# ------------------------------------------------------------------------------------

def write_atomic(path: Path, text: str) -> None:
    """`predcomp.experiments.results.write_atomic`, with a failing write (disk full, read-only, ...)
    reported as a `PredcompError` naming the file (exit 1): the old file, if any, is
    intact, finished runs are kept, and rerunning the same command completes the batch."""
    try:
        _write_atomic(path, text)
    except OSError as exc:
        raise PredcompError(f"cannot write {path}: {exc.strerror or exc}; finished runs are kept, "
                            "rerun the same command to complete the batch") from exc


def _run_dir(out_dir: Path, run_id: str) -> Path:
    return out_dir / RUNS_DIR / run_id


def is_finished(out_dir: Path, run_id: str) -> bool:
    """A run is finished when its metrics.json exists (it is written last, atomically)."""
    return (_run_dir(out_dir, run_id) / METRICS_FILE).is_file()


def _store(out_dir: Path, spec: RunSpec, outcome: RunOutcome) -> None:
    run_dir = _run_dir(out_dir, spec.run_id)
    record = {"run_id": spec.run_id, **spec.spec, "seed": spec.seed,
              "sweep": dict(spec.sweep), "sumo_command": list(outcome.sumo_command)}
    write_atomic(run_dir / RUN_FILE, json.dumps(record, indent=2, default=str) + "\n")
    if outcome.failed:
        write_atomic(run_dir / ERROR_FILE, json.dumps(
            {"status": outcome.status, "reason": outcome.reason, "detail": outcome.detail},
            indent=2) + "\n")
        return
    write_atomic(run_dir / TRACE_FILE, outcome.trace_csv or "")
    write_atomic(run_dir / METRICS_FILE, metrics_json(outcome.metrics or {}))
    (run_dir / ERROR_FILE).unlink(missing_ok=True)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return format(value, ".12g")
    if isinstance(value, (list, dict)):
        return json.dumps(value, sort_keys=True)
    return str(value)


def _csv_text(columns: Sequence[str], rows: Sequence[dict]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue()


def collect_rows(plan: BatchPlan, out_dir: Path) -> tuple[list[dict], list[dict]]:
    """metrics.csv and timing.csv rows of the plan, from the files in ``out_dir``.

    A run with a metrics.json gives its metrics; one with only an error.json its error
    status and reason; any other is ``pending``.
    """
    rows, timing = [], []
    for spec in plan.runs:
        run_dir = _run_dir(out_dir, spec.run_id)
        row: dict[str, Any] = spec.params()
        metrics_path, error_path = run_dir / METRICS_FILE, run_dir / ERROR_FILE
        if metrics_path.is_file():
            metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
            row["status"], row["reason"] = metrics.get("status"), metrics.get("reason")
            t = {"run_id": spec.run_id}
            for k, v in metrics.items():
                if k in _PARAM_KEYS or k in ("status", "reason"):
                    continue
                (t if is_timing_key(k) else row)[k] = v
            timing.append(t)
        elif error_path.is_file():
            err = json.loads(error_path.read_text(encoding="utf-8"))
            row["status"], row["reason"] = err.get("status", STATUS_ERROR), err.get("reason", "")
        else:
            row["status"], row["reason"] = STATUS_PENDING, "not run yet"
        rows.append(row)
    mark_same_as_free(plan, rows)
    return rows, timing


def mark_same_as_free(plan: BatchPlan, rows: list[dict]) -> None:
    """Set ``same_as_free`` on each metrics.csv row (in place, rows in plan order).

    True / False where the run and its free-flow counterpart (same scenario, sweep
    point, controller and seed; context `FREE_CONTEXT`) both have an
    ``ego_trace_sha256`` (`predcomp.sim.records.ego_trace_sha256`: the ego's trace columns,
    not the traffic's view) and they are / are not equal; None (an empty cell) for the
    free runs themselves and where the counterpart is missing, not run or failed.
    """
    def key(spec: RunSpec) -> tuple:
        return spec.scenario_name, spec.sweep, spec.controller, spec.seed

    free = {key(spec): row.get(HASH_KEY) for spec, row in zip(plan.runs, rows)
            if spec.context == FREE_CONTEXT}
    for spec, row in zip(plan.runs, rows):
        own, other = row.get(HASH_KEY), free.get(key(spec))
        if spec.context == FREE_CONTEXT or not own or not other:
            row["same_as_free"] = None
        else:
            row["same_as_free"] = own == other


def _columns(rows: Sequence[dict], first: Sequence[str]) -> list[str]:
    cols = list(first)
    for row in rows:
        cols += [k for k in row if k not in cols]
    return cols


def write_tables(plan: BatchPlan, out_dir: Path) -> tuple[list[dict], Path]:
    """Write metrics.csv, timing.csv and skipped.csv from the run folders (atomically)."""
    rows, timing = collect_rows(plan, out_dir)
    first = [*PARAM_COLUMNS, *plan.sweep_keys, "status", "reason"]
    path = out_dir / METRICS_CSV
    write_atomic(path, _csv_text(_columns(rows, first), rows))
    write_atomic(out_dir / TIMING_CSV, _csv_text(_columns(timing, ["run_id"]), timing))
    skipped = [{"scenario": s.scenario_name, "road_type": s.road_type, "context": s.context,
                **dict(s.sweep), "reason": s.reason} for s in plan.skipped]
    write_atomic(out_dir / SKIPPED_CSV, _csv_text(
        _columns(skipped, ["scenario", "road_type", "context", *plan.sweep_keys, "reason"]), skipped))
    return rows, path


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    from predcomp import __version__

    out = {"predcomp": __version__, "python": platform.python_version(),
           "platform": platform.platform()}
    for name in ("libsumo", "sumolib", "eclipse-sumo", "numpy", "scipy", "osqp", "pandas",
                 "numba", "dask", "distributed"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


def _batch_json(plan: BatchPlan, executor: str, workers: int, scheduler: str | None,
                summary: dict | None) -> str:
    from predcomp.sim.sumo_bridge import SumoOptions

    sumo = dataclasses.asdict(SumoOptions())
    sumo.update(step_length_s="each scenario's control_period_s", seed="each run's seed",
                lateral_resolution_m="each scenario's sumo.lateral_resolution_m")
    doc = {
        "spec": {"inputs": [{"file": f, "sha256": h} for f, h in plan.inputs],
                 "controllers": list(plan.controllers), "contexts": list(plan.contexts),
                 "seeds": list(plan.seeds) if plan.seeds is not None else "each scenario's seed",
                 "sweep_keys": list(plan.sweep_keys),
                 "models": sorted({m for r in plan.runs for m in r.model_files})},
        "executor": {"kind": executor, "workers": workers, "scheduler": scheduler},
        "versions": _versions(),
        "sumo_options": sumo,
        "sumo_command": "per run in runs/<id>/run.json",
        "files": {METRICS_CSV: "one row per run (parameters, status, reason, metrics without "
                               "wall-clock keys); identical for every executor",
                  TIMING_CSV: "wall-clock keys per finished run (wall_s, realtime_factor, *_ms)",
                  SKIPPED_CSV: "scenario x context combinations a context cannot be built on",
                  "runs/<id>/": "run.json, trace.csv, metrics.json (or error.json)"},
        "runs": [{"run_id": r.run_id, "scenario": r.scenario_name, "controller": r.controller,
                  "context": r.context, "seed": r.seed, "sweep": dict(r.sweep)} for r in plan.runs],
        "skipped": [dataclasses.asdict(s) | {"sweep": dict(s.sweep)} for s in plan.skipped],
    }
    if summary is not None:
        doc["summary"] = summary
    return json.dumps(doc, indent=2, default=str) + "\n"


__all__ = [
    "collect_rows", "is_finished", "is_timing_key", "mark_same_as_free", "write_atomic",
    "write_tables",
]
