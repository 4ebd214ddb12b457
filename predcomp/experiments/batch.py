"""Batch runs: scenario × sweep point × traffic context × controller × seed, resumable.

This module owns a batch from its expansion to its files. `plan_batch` expands scenario
files (and each file's ``[sweep]``) with traffic contexts (`predcomp.experiments.contexts`),
controller stacks and seeds into `RunSpec` s, each validated like a hand-written file and
identified by a content hash of its full resolved spec (the scenario's TOML after the
sweep point and context, the controller, the context name and the sha256 of every file
it reads: net, sumocfg, estimator model). `run_batch` runs the specs that are not
finished yet on an executor — in this process (``serial``), in a pool of worker
processes (``local``, one SUMO per process: libsumo holds one simulation per process),
or on Dask distributed (``dask``) — and writes, all atomically:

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

import csv
import dataclasses
import hashlib
import io
import itertools
import json
import logging
import multiprocessing
import os
import platform
import re
import signal
import threading
import time
import tomllib
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

from predcomp.errors import PredcompError, ScenarioError, UsageError
from predcomp.experiments.contexts import DEFAULT_CONTEXTS, ContextNotApplicable, apply_context, parse_context
from predcomp.experiments.results import METRICS_FILE, TRACE_FILE, metrics_json
from predcomp.experiments.results import write_atomic as _write_atomic
from predcomp.scenario import Scenario, load_scenarios, scenario_problems, set_dotted_key

logger = logging.getLogger(__name__)

RUNS_DIR = "runs"
RUN_FILE = "run.json"
ERROR_FILE = "error.json"
METRICS_CSV = "metrics.csv"
TIMING_CSV = "timing.csv"
SKIPPED_CSV = "skipped.csv"
BATCH_JSON = "batch.json"
EXECUTORS = ("local", "serial", "dask")
#: Parameter columns of metrics.csv, before the sweep keys, status and the metrics.
PARAM_COLUMNS = ("run_id", "scenario", "road_type", "controller", "context", "seed")
#: Keys of metrics.json that restate a parameter column (the column wins).
_PARAM_KEYS = ("scenario", "road_type", "controller", "seed")
#: The traffic context whose runs are the free-flow counterparts (metrics.csv same_as_free).
FREE_CONTEXT = "free"
#: The metrics.json key with the hash of the ego's trace (predcomp.sim.records.ego_trace_sha256).
HASH_KEY = "ego_trace_sha256"
# Statuses of rows without a metrics.json
STATUS_ERROR = "error"
STATUS_WORKER_DIED = "worker_died"
STATUS_PENDING = "pending"


def is_timing_key(key: str) -> bool:
    """True for wall-clock metrics (they differ between two runs of the same spec).

    The rule: ``wall_s``, ``*_wall_s``, ``*realtime_factor`` and every ``*_ms`` key.
    """
    return key == "wall_s" or key.endswith(("_wall_s", "realtime_factor", "_ms"))


def default_controllers(have_elm_model: bool = True) -> tuple[str, ...]:
    """The default evaluation's stacks: mpc, the learned one when possible, the baselines.

    ``mpc+elm`` when `predcomp.control.controllers.CONTROLLERS` has it and an ELM model is at
    hand (``have_elm_model``), else ``mpc-ideal`` (the ideal-model bound); then pure
    pursuit and Stanley.
    """
    from predcomp.control.controllers import CONTROLLERS

    learned = tuple(c for c in ("mpc+elm",) if c in CONTROLLERS and have_elm_model) or ("mpc-ideal",)
    return ("mpc", *learned, *(c for c in ("pure-pursuit", "stanley") if c in CONTROLLERS))


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch.

    Attributes
    ----------
    run_id
        First 12 hex digits of the sha256 of ``spec`` (canonical JSON).
    scenario_name, road_type, controller, context, seed
        The run's parameters (``scenario_name`` is the file's scenario name).
    sweep
        ``(dotted key, value)`` of the scenario's sweep point, in the file's order.
    scenario
        The resolved, validated scenario the run executes.
    spec
        The hashed spec: ``{"scenario": TOML data, "controller", "context", "files"}``.
    model_files
        Estimator model files (``--model``) a compensated controller loads; their sha256
        are part of ``spec``.
    """

    run_id: str
    scenario_name: str
    road_type: str
    controller: str
    context: str
    seed: int
    sweep: tuple[tuple[str, Any], ...]
    scenario: Scenario = field(repr=False)
    spec: dict = field(repr=False, compare=False)
    model_files: tuple[str, ...] = ()

    def params(self) -> dict[str, Any]:
        """The parameter columns of this run's metrics.csv row."""
        return {"run_id": self.run_id, "scenario": self.scenario_name, "road_type": self.road_type,
                "controller": self.controller, "context": self.context, "seed": self.seed,
                **dict(self.sweep)}


@dataclass(frozen=True)
class Skipped:
    """A scenario × sweep point × context combination the context cannot be built on."""

    scenario_name: str
    road_type: str
    context: str
    sweep: tuple[tuple[str, Any], ...]
    reason: str


@dataclass(frozen=True)
class BatchPlan:
    """The expanded batch: runs in a fixed order, skipped combinations, inputs."""

    runs: tuple[RunSpec, ...]
    skipped: tuple[Skipped, ...]
    sweep_keys: tuple[str, ...]
    controllers: tuple[str, ...]
    contexts: tuple[str, ...]
    seeds: tuple[int, ...] | None
    inputs: tuple[tuple[str, str], ...]  # (scenario file, sha256)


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


# ------------------------------------------------------------------------------------
# Expansion
# ------------------------------------------------------------------------------------

def _sha256_file(path: Path, cache: dict[Path, str]) -> str:
    if path not in cache:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        cache[path] = h.hexdigest()
    return cache[path]


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str, allow_nan=False)


def run_id_of(spec: dict) -> str:
    """The content-hash id of a resolved run spec (12 hex digits of its sha256)."""
    return hashlib.sha256(_canonical(spec).encode()).hexdigest()[:12]


def _files_of(sc: Scenario, cache: dict[Path, str]) -> dict[str, str]:
    files = {"net": _sha256_file(sc.net_file, cache)}
    if sc.sumocfg is not None:
        files["sumocfg"] = _sha256_file(sc.sumocfg, cache)
    if sc.estimator.model_file is not None:
        files["estimator_model"] = _sha256_file(sc.estimator.model_file, cache)
    if sc.ego.vehicle_file is not None:  # editing the vehicle file invalidates finished runs
        files["vehicle"] = _sha256_file(sc.ego.vehicle_file, cache)
    return files


def _parse_names(values: Sequence[str] | None, default: Sequence[str]) -> tuple[str, ...]:
    """Comma-separated and repeated option values, in order, without duplicates."""
    if not values:
        return tuple(default)
    out: list[str] = []
    for v in values:
        for part in v.split(","):
            part = part.strip()
            if part and part not in out:
                out.append(part)
    return tuple(out)


def _is_compensated(controller: str) -> bool:
    from predcomp.control import controllers as ctl

    compensated = getattr(ctl, "COMPENSATED", None)
    return controller in compensated if compensated is not None else controller.startswith("mpc+")


def _model_kind_needed(controller: str) -> str | None:
    """The estimator kind a compensated stack loads (None: no model, e.g. the oracle)."""
    from predcomp.control import controllers as ctl

    kind = getattr(ctl, "COMPENSATED", {}).get(controller, (None,))[0]
    kind = ctl.MODEL_FILE_KIND.get(kind, (kind,))[0]  # e.g. the residual stack's file is an ELM's
    return None if kind in (None, "oracle") else kind


def _load_models(model_files: Sequence[str]) -> tuple[dict[str, object], list[str]]:
    """The loaded models by path, and the problems of those that do not load."""
    models: dict[str, object] = {}
    problems: list[str] = []
    if not model_files:
        return models, problems
    from predcomp.learning.estimators import load_model

    for f in model_files:
        try:
            models[f] = load_model(f)
        except UsageError as exc:
            problems.append(f"--model {f}: {exc}")
    return models, problems


def plan_batch(paths: Sequence[str | Path], controllers: Sequence[str] | None = None,
               contexts: Sequence[str] | None = None, seeds: Sequence[int] | None = None,
               models: Sequence[str | Path] = ()) -> BatchPlan:
    """Expand scenario files into the batch's runs.

    Parameters
    ----------
    paths
        Scenario files or folders (searched recursively for ``*.toml``).
    controllers
        Controller stack names (comma-separated values allowed); default
        `default_controllers`.
    contexts
        Traffic context names, ``a+b`` composes; default `DEFAULT_CONTEXTS`.
    seeds
        Seeds of every run; default each scenario's own ``seed``.
    models
        Estimator model files for the compensated controllers (``predcomp train``);
        without them a compensated controller uses the scenario's ``[estimator]
        model_file``.

    Returns
    -------
    BatchPlan
        Runs ordered by scenario file, sweep point, context, controller, seed.

    Raises
    ------
    ScenarioError
        A scenario file (or a combination of its sweep values) is invalid.
    UsageError
        Unknown controller or context, bad seeds, or nothing to run.
    """
    from predcomp.control.controllers import CONTROLLERS
    from predcomp.tomlcheck import did_you_mean

    model_files = tuple(str(Path(m).resolve()) for m in models)
    problems = [f"--model: file not found: {m}" for m in model_files if not Path(m).is_file()]
    models_by_path, model_problems = _load_models([m for m in model_files if Path(m).is_file()])
    kinds = {m.kind for m in models_by_path.values()}
    problems += model_problems
    requested = controllers
    controllers = _parse_names(controllers, default_controllers("elm" in kinds))
    context_names = _parse_names(contexts, DEFAULT_CONTEXTS)
    problems += [f"--controllers: unknown '{c}'{did_you_mean(c, CONTROLLERS)}; choose from "
                 f"{', '.join(CONTROLLERS)}" for c in controllers if c not in CONTROLLERS]
    parsed = {}
    for name in context_names:
        try:
            parsed[name] = parse_context(name)
        except UsageError as exc:
            problems.append(str(exc))
    seed_list = tuple(seeds) if seeds else None
    if seed_list is not None:
        bad = [s for s in seed_list if not 0 <= s <= 2**31 - 1]
        if bad:
            problems.append(f"--seeds: must be in 0..2147483647, got {bad}")
        if len(set(seed_list)) != len(seed_list):
            problems.append(f"--seeds: repeated seeds in {list(seed_list)}")
    if problems:
        raise UsageError("\n".join(problems))
    scenarios = load_scenarios(list(paths))
    if not scenarios:
        raise UsageError("no scenarios to run")
    for c in controllers:
        kind = _model_kind_needed(c)
        lacking = [sc.name for sc in scenarios if sc.estimator.model_file is None]
        if kind is not None and kind not in kinds and lacking:
            problems.append(f"--controllers: '{c}' needs a trained {kind} model: give --model FILE "
                            f"(`predcomp train` writes one) or [estimator] model_file in "
                            f"{', '.join(lacking)}")
    if any(_is_compensated(c) for c in controllers):  # as `run --model` checks them
        from predcomp.scenario import model_feature_problems

        problems += [p for sc in scenarios for p in model_feature_problems(sc, models_by_path)]
    if problems:
        raise UsageError("\n".join(problems))
    if requested is None and "mpc+elm" not in controllers:
        logger.info("no ELM model given (--model): the default controllers use mpc-ideal instead "
                    "of mpc+elm")

    hashes: dict[Path, str] = {}
    runs: list[RunSpec] = []
    skipped: list[Skipped] = []
    sweep_keys: list[str] = []
    combo_problems: list[str] = []
    for sc in scenarios:
        data = tomllib.loads(sc.source.read_text(encoding="utf-8"))
        base = {k: v for k, v in data.items() if k != "sweep"}
        base["name"] = sc.name
        keys = [k for k, _ in sc.sweep]
        sweep_keys += [k for k in keys if k not in sweep_keys]
        for values in itertools.product(*(vals for _, vals in sc.sweep)):
            point = tuple(zip(keys, values))
            pdata = base
            for k, v in point:
                pdata = set_dotted_key(pdata, k, v)
            psc, probs = scenario_problems(sc.source, pdata)
            if psc is None:
                where = ", ".join(f"{k} = {v!r}" for k, v in point)
                combo_problems += [f"{p} (sweep point {where})" for p in probs]
                continue
            for cname in context_names:
                per_seed: list[tuple[int, Scenario, dict]] = []
                for seed in seed_list or (psc.seed,):
                    try:
                        cdata = apply_context(pdata, psc, parsed[cname], seed)
                    except ContextNotApplicable as exc:
                        skipped.append(Skipped(sc.name, sc.road_type, cname, point, str(exc)))
                        break
                    cdata["seed"] = seed
                    rsc, probs = scenario_problems(sc.source, cdata)
                    if rsc is None:
                        reason = "; ".join(p.split(": ", 1)[-1] for p in probs)
                        skipped.append(Skipped(sc.name, sc.road_type, cname, point, reason))
                        break
                    per_seed.append((seed, rsc, cdata))
                else:
                    for controller in controllers:
                        for seed, rsc, cdata in per_seed:
                            files = _files_of(rsc, hashes)
                            uses_models = bool(model_files) and _is_compensated(controller)
                            if uses_models:
                                files["models"] = sorted(_sha256_file(Path(m), hashes)
                                                         for m in model_files)
                            spec = {"scenario": cdata, "controller": controller, "context": cname,
                                    "files": files}
                            runs.append(RunSpec(run_id_of(spec), sc.name, sc.road_type, controller,
                                                cname, seed, point, rsc, spec,
                                                model_files if uses_models else ()))
    if combo_problems:
        raise ScenarioError(combo_problems)
    seen: dict[str, RunSpec] = {}
    for r in runs:
        if r.run_id in seen:
            raise UsageError(f"two runs resolve to the same spec ({r.scenario_name}, {r.controller}, "
                             f"{r.context}, seed {r.seed}); remove the duplicate input")
        seen[r.run_id] = r
    if not runs:
        raise UsageError("nothing to run: every scenario × context combination was skipped:\n" +
                         "\n".join(f"  {s.scenario_name} × {s.context}: {s.reason}" for s in skipped))
    inputs = tuple((str(sc.source), _sha256_file(sc.source, hashes)) for sc in scenarios)
    return BatchPlan(tuple(runs), tuple(skipped), tuple(sweep_keys), controllers, context_names,
                     seed_list, inputs)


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


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"1,2,5"`` or ``"1-4"`` (inclusive) or a mix, as seeds.

    Raises
    ------
    UsageError
        For anything else.
    """
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if part and (m is None or (m.group(2) is not None and int(m.group(2)) < int(m.group(1)))):
            raise UsageError(f"--seeds: expected integers or ranges like 1-5, got '{part}'")
        if m is not None:
            lo = int(m.group(1))
            seeds.extend(range(lo, int(m.group(2) or lo) + 1))
    if not seeds:
        raise UsageError(f"--seeds: no seeds in '{text}'")
    return tuple(seeds)


__all__ = [
    "BatchPlan", "BatchProgress", "BatchResult", "EXECUTORS", "RunOutcome", "RunSpec", "Skipped",
    "collect_rows", "default_controllers", "execute_run", "is_finished", "is_timing_key",
    "parse_seeds", "plan_batch", "run_batch", "run_id_of", "write_tables",
]

