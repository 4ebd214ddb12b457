"""Planning a batch: scenario files × sweep points × traffic contexts × controllers × seeds
expanded into `RunSpec` s, before anything runs.

`plan_batch` validates every combination like a hand-written scenario file, records the
combinations a context cannot be built on (`Skipped`) and identifies each run by a
content hash of its full resolved spec (`run_id_of`); the ``--controllers``,
``--contexts``, ``--seeds`` and ``--model`` options are checked here, so a bad batch
fails before its first run. What the plan's runs write is `predcomp.experiments.batch`'s.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from predcomp.errors import ScenarioError, UsageError
from predcomp.experiments.contexts import DEFAULT_CONTEXTS, ContextNotApplicable, apply_context, parse_context
from predcomp.scenario import Scenario, load_scenarios, scenario_problems, set_dotted_key

logger = logging.getLogger(__name__)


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
    if sc.settings is not None and sc.settings.source is not None:  # editing the settings reruns
        files["settings"] = _sha256_file(sc.settings.source, cache)
    if sc.sumocfg is not None:
        files["sumocfg"] = _sha256_file(sc.sumocfg, cache)
    if sc.estimator.model_file is not None:
        files["estimator_model"] = _sha256_file(sc.estimator.model_file, cache)
    if sc.ego.vehicle_file is not None:  # editing the vehicle file invalidates finished runs
        files["vehicle"] = _sha256_file(sc.ego.vehicle_file, cache)
    return files


def _parse_names(values: Sequence[str] | None, default: Sequence[str]) -> tuple[str, ...]:
    """Comma-separated and repeated option values, in order, without duplicates (commas
    inside a controller's ``(arguments)`` do not split)."""
    from predcomp.control.controller_spec import split_controllers

    if not values:
        return tuple(default)
    out: list[str] = []
    for v in values:
        for part in split_controllers(v):
            if part not in out:
                out.append(part)
    return tuple(out)


def _user_controllers(controllers: Sequence[str], scenario: Scenario) -> tuple[dict[str, dict], list[str]]:
    """The hashed data of each ``module:factory`` controller by its canonical label, and the
    problems of those that do not parse, import or build (tried once on ``scenario``)."""
    from predcomp.control.controller_spec import is_import_spec, parse_controller_spec
    from predcomp.sim.driver import make_controller_stack

    hashed: dict[str, dict] = {}
    problems: list[str] = []
    for c in controllers:
        if not is_import_spec(c):
            continue
        try:
            spec = parse_controller_spec(c)
            make_controller_stack(scenario, c)
        except UsageError as exc:
            problems.append(str(exc))
            continue
        hashed[spec.label] = spec.hashed()
    return hashed, problems


def _is_compensated(controller: str) -> bool:
    from predcomp.control import controllers as ctl

    compensated = getattr(ctl, "COMPENSATED", None)
    return controller in compensated if compensated is not None else controller.startswith("mpc+")


def _uses_models(controller: str) -> bool:
    """Whether the stack's runs get the ``--model`` files: the compensated and learned-dynamics stacks."""
    from predcomp.control.controllers import DYNAMICS_STACKS

    return _is_compensated(controller) or controller in DYNAMICS_STACKS


def _model_kind_needed(controller: str) -> str | None:
    """The estimator kind a compensated (or learned-dynamics) stack loads (None: no model, e.g. the oracle)."""
    from predcomp.control import controllers as ctl

    if controller in ctl.DYNAMICS_STACKS:
        return ctl.DYNAMICS_KIND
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
               models: Sequence[str | Path] = (), settings: str | Path | None = None) -> BatchPlan:
    """Expand scenario files into the batch's runs.

    Parameters
    ----------
    paths
        Scenario files or folders (searched recursively for ``*.toml``).
    controllers
        Controller stack names, or a user's ``module:factory(k=v)``
        (`predcomp.control.controller_spec`; comma-separated values allowed); default
        `default_controllers`. A user's controller is imported and built once here, so a
        bad one fails before the first run; its run ids hash its import path and
        arguments (and a file's sha256).
    contexts
        Traffic context names, ``a+b`` composes; default `DEFAULT_CONTEXTS`.
    seeds
        Seeds of every run; default each scenario's own ``seed``.
    models
        Estimator model files for the compensated controllers (``predcomp train``);
        without them a compensated controller uses the scenario's ``[estimator]
        model_file``.
    settings
        A controller settings file (``--settings``; ``"none"``: the built-in defaults) in
        force in every run instead of the scenario's ``settings`` (or the shipped file);
        its sha256 is part of each run's spec.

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
    from predcomp.learning.estimators import role_of

    kinds = {m.kind for m in models_by_path.values()} | {role_of(m) for m in models_by_path.values()}
    problems += model_problems
    requested = controllers
    controllers = _parse_names(controllers, default_controllers("elm" in kinds))
    context_names = _parse_names(contexts, DEFAULT_CONTEXTS)
    problems += [f"--controllers: unknown '{c}'{did_you_mean(c, CONTROLLERS)}; choose from "
                 f"{', '.join(CONTROLLERS)} or give module:factory" for c in controllers
                 if c not in CONTROLLERS and ":" not in c]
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
    settings_value = None
    if settings is not None:
        from predcomp.control.settings import NO_SETTINGS, load_settings

        settings_value = NO_SETTINGS if str(settings) == NO_SETTINGS else str(load_settings(settings).source)
    scenarios = load_scenarios(list(paths))
    if not scenarios:
        raise UsageError("no scenarios to run")
    user_controllers, problems = _user_controllers(controllers, scenarios[0])
    if problems:
        raise UsageError("\n".join(problems))
    from predcomp.control.controller_spec import controller_label
    from predcomp.control.controllers import DYNAMICS_STACKS

    controllers = tuple(dict.fromkeys(controller_label(c) for c in controllers))
    for c in controllers:
        kind = _model_kind_needed(c)
        lacking = [sc.name for sc in scenarios if sc.estimator.model_file is None]
        if kind is not None and kind not in kinds and lacking:
            writer = ("`predcomp reproduce` writes elm-dynamics.npz" if c in DYNAMICS_STACKS
                      else "`predcomp train` writes one")
            problems.append(f"--controllers: '{c}' needs a trained {kind} model: give --model FILE "
                            f"({writer}) or [estimator] model_file in "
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
        if settings_value is not None:
            base["settings"] = settings_value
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
                            uses_models = bool(model_files) and _uses_models(controller)
                            if uses_models:
                                files["models"] = sorted(_sha256_file(Path(m), hashes)
                                                         for m in model_files)
                            # a user's controller: its import path, arguments (and file's sha256)
                            spec = {"scenario": cdata, "controller": user_controllers.get(controller, controller),
                                    "context": cname, "files": files}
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
    "BatchPlan", "RunSpec", "Skipped", "default_controllers", "parse_seeds", "plan_batch",
    "run_id_of",
]
