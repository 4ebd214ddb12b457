"""Executing a batch's runs: one run in this process (`execute_run`), and the executors
that call it — serial, a pool of spawned worker processes (local) and Dask distributed.

Every executor turns a run that raised, or whose worker process died, into a failed
`RunOutcome` instead of ending the batch, and hands each outcome to a callback as it
arrives. Functions a worker process receives (`execute_run`, `guarded`, `_worker_loop`)
are module-level so they pickle by reference.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

from predcomp.errors import UsageError
from predcomp.experiments.batch_plan import RunSpec

logger = logging.getLogger(__name__)

EXECUTORS = ("local", "serial", "dask")
# Statuses of rows without a metrics.json
STATUS_ERROR = "error"
STATUS_WORKER_DIED = "worker_died"


@dataclass(frozen=True)
class RunOutcome:
    """What executing a spec gave: metrics and trace, or an error status and reason."""

    run_id: str
    metrics: dict | None
    trace_csv: str | None
    sumo_command: tuple[str, ...] = ()
    status: str = ""
    reason: str = ""
    detail: str = ""

    @property
    def failed(self) -> bool:
        """True when the run produced no metrics (raised, or its worker died)."""
        return self.metrics is None


# ------------------------------------------------------------------------------------
# Executing one run (in whatever process the executor chose)
# ------------------------------------------------------------------------------------

# libsumo holds one simulation per process and is not thread-safe: a Dask worker with
# several threads must not run two specs at once.
_PROCESS_LOCK = threading.Lock()
# Estimator models loaded in this process, by (path, mtime) of the files.
_MODELS: dict[tuple, dict] = {}


def _estimators(files: tuple[str, ...]) -> dict | None:
    if not files:
        return None
    key = tuple((f, os.stat(f).st_mtime_ns) for f in files)
    if key not in _MODELS:
        from predcomp.learning.estimators import load_estimators

        _MODELS.clear()
        _MODELS[key] = load_estimators(list(files))
    return _MODELS[key]


RunFn = Callable[["RunSpec"], "RunOutcome"]
OnOutcome = Callable[["RunSpec", "RunOutcome"], None]


def execute_run(spec: RunSpec) -> RunOutcome:
    """Run one spec in this process (BLAS pinned to one thread) and return its outcome.

    Expected failures (collision, off road, SUMO error, ...) are outcomes with metrics;
    an exception becomes an outcome with status ``error``, its message as the reason
    and the traceback as the detail (logged), so one bad run never ends a batch.
    """
    from threadpoolctl import threadpool_limits

    from predcomp.sim.cosim import run_scenario

    with _PROCESS_LOCK, threadpool_limits(limits=1):
        try:
            kwargs = {"estimators": _estimators(spec.model_files)} if spec.model_files else {}
            result = run_scenario(spec.scenario, spec.controller, seed=spec.seed, **kwargs)
        except Exception as exc:  # the batch boundary: recorded as a failed row, never lost
            detail = traceback.format_exc()
            logger.error("run %s (%s, %s, %s, seed %d) raised:\n%s", spec.run_id, spec.scenario_name,
                         spec.controller, spec.context, spec.seed, detail)
            return RunOutcome(spec.run_id, None, None, status=STATUS_ERROR,
                              reason=f"{type(exc).__name__}: {exc}", detail=detail)
        trace_csv = result.trace.to_csv(index=False, float_format="%.9g")
        return RunOutcome(spec.run_id, result.metrics, trace_csv, tuple(result.sumo_command))


def guarded(run_fn: RunFn, spec: RunSpec) -> RunOutcome:
    """``run_fn(spec)``, with an exception turned into an ``error`` outcome (never raised)."""
    try:
        return run_fn(spec)
    except Exception as exc:  # the batch boundary: recorded as a failed row, never lost
        detail = traceback.format_exc()
        logger.error("run %s raised:\n%s", spec.run_id, detail)
        return RunOutcome(spec.run_id, None, None, status=STATUS_ERROR,
                          reason=f"{type(exc).__name__}: {exc}", detail=detail)


def _died(spec: RunSpec, reason: str) -> RunOutcome:
    return RunOutcome(spec.run_id, None, None, status=STATUS_WORKER_DIED, reason=reason)


def _exit_reason(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = str(-exitcode)
        return f"the worker process running it was killed by signal {name}"
    return f"the worker process running it exited with code {exitcode}"


def _run_serial(specs: Sequence[RunSpec], run_fn: RunFn, on_outcome: OnOutcome) -> None:
    for spec in specs:
        on_outcome(spec, guarded(run_fn, spec))


def _worker_loop(conn, run_fn: RunFn, log_path: str | None) -> None:
    """A local worker process: receive specs, send outcomes, until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    if log_path:  # SUMO's own messages go to fd 1/2: keep them out of the progress bar
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
    while True:
        try:
            spec = conn.recv()
        except (EOFError, OSError):
            return
        if spec is None:
            return
        conn.send(guarded(run_fn, spec))


@dataclass
class _Worker:
    process: Any
    conn: Any
    spec: RunSpec | None = None


def _run_local(specs: Sequence[RunSpec], workers: int, run_fn: RunFn, on_outcome: OnOutcome,
               log_dir: Path | None) -> None:
    """A pool of ``workers`` spawned processes, one run at a time each; a worker that dies
    costs its run (recorded) and is replaced."""
    ctx = multiprocessing.get_context("spawn")
    pending = deque(specs)
    pool: list[_Worker] = []
    started = 0

    def start() -> _Worker:
        nonlocal started
        parent, child = ctx.Pipe()
        log = str(log_dir / f"worker-{started}.log") if log_dir is not None else None
        started += 1
        proc = ctx.Process(target=_worker_loop, args=(child, run_fn, log), daemon=True,
                           name=f"predcomp-batch-worker-{started}")
        proc.start()
        child.close()
        return _Worker(proc, parent)

    def assign(w: _Worker) -> None:
        w.spec = pending.popleft() if pending else None
        if w.spec is not None:
            w.conn.send(w.spec)

    try:
        for _ in range(min(workers, len(pending))):
            w = start()
            pool.append(w)
            assign(w)
        while any(w.spec is not None for w in pool):
            busy = [w for w in pool if w.spec is not None]
            wait([w.conn for w in busy] + [w.process.sentinel for w in busy])
            for i, w in enumerate(pool):
                if w.spec is None:
                    continue
                spec = w.spec
                outcome = None
                if w.conn.poll():
                    try:
                        outcome = w.conn.recv()
                    except (EOFError, OSError):
                        outcome = None
                if outcome is None and w.process.is_alive():
                    continue
                if outcome is None:  # died without an answer
                    w.process.join()
                    reason = _exit_reason(w.process.exitcode)
                    logger.error("run %s: %s", spec.run_id, reason)
                    outcome = _died(spec, reason)
                    w.conn.close()
                    w = pool[i] = start()
                on_outcome(spec, outcome)
                assign(w)
    finally:
        for w in pool:
            try:
                if w.process.is_alive() and w.spec is None:
                    w.conn.send(None)
            except OSError:
                pass
        for w in pool:
            w.process.join(timeout=2.0)
            if w.process.is_alive():
                w.process.terminate()
                w.process.join(timeout=2.0)


def _run_dask(specs: Sequence[RunSpec], workers: int, scheduler: str | None, run_fn: RunFn,
              on_outcome: OnOutcome, log_level: int = logging.WARNING) -> None:
    """Submit every spec to Dask distributed (a LocalCluster of ``workers`` single-threaded
    processes when no scheduler address is given) and collect as they finish.

    Distributed's loggers (its import configures them at INFO with their own handler) are
    set to ``log_level`` in this process and the LocalCluster's workers while the batch
    runs, and restored afterwards.
    """
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UsageError("--executor dask needs Dask distributed: pip install 'predcomp[dask]'") from None
    dask_logger = logging.getLogger("distributed")
    old_level = dask_logger.level
    dask_logger.setLevel(log_level)
    cluster = None
    try:
        if scheduler is None:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=log_level)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=30)
            except (OSError, TimeoutError) as exc:
                raise UsageError(f"--scheduler {scheduler}: cannot connect: {exc}") from exc
        try:
            by_key = {}
            futures = []
            for spec in specs:
                fut = client.submit(guarded, run_fn, spec, key=f"predcomp-run-{spec.run_id}",
                                    pure=False)
                by_key[fut.key] = spec
                futures.append(fut)
            for fut in as_completed(futures):
                spec = by_key[fut.key]
                try:
                    outcome = fut.result()
                except Exception as exc:  # KilledWorker and friends: the run's row says why
                    outcome = _died(spec, f"Dask: {type(exc).__name__}: {exc}")
                on_outcome(spec, outcome)
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
        dask_logger.setLevel(old_level)


__all__ = ["EXECUTORS", "RunOutcome", "execute_run", "guarded"]
