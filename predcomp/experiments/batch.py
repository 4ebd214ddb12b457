"""Batch runs: scenario × sweep point × traffic context × controller × seed, resumable.

This module runs a planned batch and owns its results folder's layout. `plan_batch`
(`predcomp.experiments.batch_plan`) expands scenario files (and each file's ``[sweep]``)
with traffic contexts (`predcomp.experiments.contexts`), controller stacks and seeds into
`RunSpec` s, each validated like a hand-written file and identified by a content hash of
its full resolved spec (the scenario's TOML after the sweep point and context, the
controller, the context name and the sha256 of every file it reads: net, sumocfg,
estimator model). `run_batch` runs the specs that are not finished yet on an executor
(`predcomp.experiments.executors`) — in this process (``serial``), in a pool of worker
processes (``local``, one SUMO per process: libsumo holds one simulation per process),
or on Dask distributed (``dask``) — and writes (`predcomp.experiments.batch_store`),
all atomically:

``DIR/runs/<id>/run.json``
    the resolved spec and SUMO's command line;
``DIR/runs/<id>/trace.csv``, ``DIR/runs/<id>/metrics.json``
    as `predcomp run` writes them, metrics.json last: a run is finished when its
    metrics.json exists, and a rerun skips it;
``DIR/runs/<id>/error.json``
    a run that raised or whose worker process died (retried by a rerun);
``DIR/metrics.csv``
    one row per run in expansion order: the run's parameters, ``status`` and
    ``reason`` (``status`` is the run's outcome — ``completed``, ``collision``,
    ``off_road``, ``lost_path``, ... —, ``error`` or ``worker_died`` for a run that
    raised or whose worker process died, retried by a rerun, or ``pending`` for a run
    not run yet: the batch was interrupted or is still running, and a rerun of the same
    command resumes it), then every key of metrics.json except the wall-clock ones, then
    ``same_as_free`` (the ego's trace hash equals its free-flow run's; empty without
    one), so serial, local and Dask batches, and an interrupted-and-resumed one, write
    identical bytes;
``DIR/timing.csv``
    the wall-clock keys (``wall_s``, ``realtime_factor``, ``*_ms``) per finished run;
``DIR/skipped.csv``
    scenario × context combinations a context cannot be built on (not runs);
``DIR/batch.json``
    the batch's spec, input file hashes, package versions and SUMO options.

A failed run is a row with its status and reason, never a crashed batch. Progress goes
to an optional callback (the CLI draws a bar on a terminal, progress lines otherwise).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from predcomp.errors import UsageError
from predcomp.experiments.batch_plan import BatchPlan, RunSpec
from predcomp.experiments.batch_store import (
    BATCH_JSON,
    RUNS_DIR,
    _batch_json,
    _store,
    is_finished,
    write_atomic,
    write_tables,
)
from predcomp.experiments.executors import (
    EXECUTORS,
    STATUS_ERROR,
    STATUS_WORKER_DIED,
    RunFn,
    RunOutcome,
    _run_dask,
    _run_local,
    _run_serial,
    execute_run,
)
from predcomp.experiments.results import write_atomic as _write_atomic

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BatchProgress:
    """Progress of `run_batch` after each run: counts over the runs still to do."""

    done: int
    failed: int
    total: int
    already_finished: int
    last: RunSpec | None
    last_status: str


@dataclass(frozen=True)
class BatchResult:
    """Summary of a batch: counts over the whole plan and the files written."""

    out_dir: Path
    total: int
    ran: int
    already_finished: int
    failed: int
    not_completed: int
    skipped: int
    wall_s: float
    metrics_csv: Path


def run_batch(plan: BatchPlan, out_dir: str | Path, *, executor: str = "local", workers: int = 1,
              scheduler: str | None = None,
              progress: Callable[[BatchProgress], None] | None = None,
              run_fn: RunFn = execute_run, dask_log_level: int = logging.WARNING) -> BatchResult:
    """Run the plan's unfinished runs and write the batch's files.

    Parameters
    ----------
    plan
        From `plan_batch`.
    out_dir
        Results folder (created); finished runs in it are kept and not rerun.
    executor
        ``"local"`` (a pool of ``workers`` processes), ``"serial"`` (this process) or
        ``"dask"`` (Dask distributed).
    workers
        Worker processes (local) or LocalCluster workers (dask without ``scheduler``).
    scheduler
        Dask scheduler address; a LocalCluster when None.
    progress
        Called after every run.
    run_fn
        Executes one spec (default `execute_run`); must be importable by reference for
        the local and Dask executors.
    dask_log_level
        Level of Dask distributed's loggers while a ``dask`` batch runs (default WARNING:
        its INFO lines about workers and the scheduler are quiet; the CLI passes INFO with
        ``-v``).

    Returns
    -------
    BatchResult
        Counts and the metrics.csv path.

    Raises
    ------
    UsageError
        Bad executor options, an output folder that cannot be written, or no Dask.
    """
    out_dir = Path(out_dir)
    problems = []
    if executor not in EXECUTORS:
        problems.append(f"--executor: must be one of {', '.join(EXECUTORS)}, got '{executor}'")
    if not isinstance(workers, int) or workers < 1:
        problems.append(f"--workers: must be >= 1, got {workers}")
    if scheduler is not None and executor != "dask":
        problems.append("--scheduler: only with --executor dask")
    if out_dir.exists() and not out_dir.is_dir():
        problems.append(f"--out {out_dir}: exists and is not a folder")
    if problems:
        raise UsageError("\n".join(problems))
    t0 = time.perf_counter()
    try:
        (out_dir / RUNS_DIR).mkdir(parents=True, exist_ok=True)
        _write_atomic(out_dir / BATCH_JSON, _batch_json(plan, executor, workers, scheduler, None))
    except OSError as exc:
        raise UsageError(f"--out {out_dir}: cannot write: {exc.strerror or exc}") from exc
    todo = [r for r in plan.runs if not is_finished(out_dir, r.run_id)]
    already = len(plan.runs) - len(todo)
    if already:
        logger.info("%d of %d runs already finished in %s", already, len(plan.runs), out_dir)
    counts = {"done": 0, "failed": 0}

    def on_outcome(spec: RunSpec, outcome: RunOutcome) -> None:
        _store(out_dir, spec, outcome)
        counts["done"] += 1
        counts["failed"] += outcome.failed
        status = outcome.status if outcome.failed else str((outcome.metrics or {}).get("status", ""))
        if progress is not None:
            progress(BatchProgress(counts["done"], counts["failed"], len(todo), already, spec, status))

    try:
        if todo:
            if executor == "serial":
                _run_serial(todo, run_fn, on_outcome)
            elif executor == "local":
                log_dir = out_dir / "logs"
                log_dir.mkdir(exist_ok=True)
                _run_local(todo, workers, run_fn, on_outcome, log_dir)
            else:
                _run_dask(todo, workers, scheduler, run_fn, on_outcome, dask_log_level)
    finally:  # also on Ctrl-C: the tables show what is done and what is pending
        rows, path = write_tables(plan, out_dir)
    statuses = [r["status"] for r in rows]
    summary = {"runs": len(rows), "ran_now": counts["done"], "already_finished": already,
               "failed_now": counts["failed"],
               "status_counts": {s: statuses.count(s) for s in sorted(set(statuses))},
               "wall_s": round(time.perf_counter() - t0, 3)}
    write_atomic(out_dir / BATCH_JSON, _batch_json(plan, executor, workers, scheduler, summary))
    return BatchResult(
        out_dir=out_dir, total=len(plan.runs), ran=counts["done"], already_finished=already,
        failed=sum(s in (STATUS_ERROR, STATUS_WORKER_DIED) for s in statuses),
        not_completed=sum(s != "completed" for s in statuses), skipped=len(plan.skipped),
        wall_s=time.perf_counter() - t0, metrics_csv=path,
    )


__all__ = ["BatchProgress", "BatchResult", "run_batch"]
