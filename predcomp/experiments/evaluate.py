"""The default evaluation's models: which stacks it runs, and training every model they need.

This module owns the table behind ``predcomp evaluate``: `STACKS` names the evaluated
stacks, and each stack's estimator kind comes from the stack table of
`predcomp.control.controllers` (``COMPENSATED``: stack -> (kind, mode)); `TRAINERS` says
how a model of each kind is trained on the training scenarios. Nothing here is written
per stack: a stack added to ``COMPENSATED`` is evaluated by naming it (``predcomp evaluate
--controllers``), and needs a trainer only if its kind is new. Every run of the training
uses the settings file in force (the same one the batch then runs with).

- ``elm`` / ``bp`` / ``linear``: the mismatched MPC alone on the training scenarios
  (``train.csv``), then `predcomp train` on the road-frame ``invariant`` features (the
  paper's set has absolute X / Y, which do not transfer across roads): ``elm.npz`` with
  ``elm-bp.npz`` and ``elm-linear.npz`` beside it;
- ``elm-residual``: the residual stack's ELM trained by DAgger on its own loop
  (`predcomp.experiments.residual`): ``elm-residual.npz``;
- ``elm-dynamics``: the learned-dynamics stack's residual on dithered runs and one DAgger
  round, its gain selected on the training runs (`predcomp.experiments.dynamics`):
  ``elm-dynamics.npz``;
- ``oracle`` (the true error) needs no model.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import pandas as pd

from predcomp.errors import UsageError
from predcomp.scenario import Scenario

logger = logging.getLogger(__name__)

#: The stacks of the default evaluation, in report order: the MPC and its ceiling with the
#: plant's own linear model, the paper's feedforward, the best learned stack of the
#: reproduction (``predcomp reproduce``'s robust table) and its true-model ceiling, and the
#: geometric baselines.
STACKS = ("mpc", "mpc-ideal", "mpc+elm", "mpc+elm-dynamics", "mpc-true", "pure-pursuit", "stanley")
#: Estimator kinds that need no model file.
NO_MODEL = ("oracle",)
#: Feature set of the evaluation's feedforward estimators.
FEATURE_SET = "invariant"


@dataclasses.dataclass
class TrainingRun:
    """What the trainers share: the training scenarios (settings in force), the output folder,
    the MPC-only training table once collected, and the files written so far by kind."""

    training: list[Scenario]
    out: Path
    seed: int = 0
    progress: Callable[[str], None] = lambda line: None
    table: pd.DataFrame | None = None
    files: dict[str, Path] = dataclasses.field(default_factory=dict)

    def mpc_table(self) -> pd.DataFrame:
        """The mismatched MPC's training data (collected once, written to ``train.csv``)."""
        if self.table is None:
            from predcomp.experiments.results import write_atomic
            from predcomp.experiments.runs import collect

            self.progress(f"collect: {len(self.training)} training scenarios with mpc")
            self.table, _ = collect(self.training)
            write_atomic(self.out / "train.csv", self.table.to_csv(index=False, float_format="%.9g"))
        return self.table


def _train_feedforward(run: TrainingRun, kind: str) -> Path:
    """ELM, BP and ridge on the MPC-only data (`predcomp train`); the file of ``kind``."""
    if kind not in run.files:
        from predcomp.experiments.reproduce import train_files
        from predcomp.learning.training import TrainSettings

        run.mpc_table()
        run.progress(f"train: ELM / BP / linear on {FEATURE_SET} features")
        _, written, _ = train_files(run.out / "train.csv", run.out / "elm.npz",
                                    TrainSettings(feature_set=FEATURE_SET, seed=run.seed))
        run.files.update({"elm": written[0], "bp": written[1], "linear": written[2]})
    return run.files[kind]


def _train_residual(run: TrainingRun, kind: str) -> Path:
    """The residual stack's ELM by DAgger on its own training runs."""
    from predcomp.experiments import residual
    from predcomp.learning.estimators import save_model
    from predcomp.learning.training import TrainSettings

    _, model, history = residual.dagger(run.training, run.mpc_table(), TrainSettings(seed=run.seed),
                                        progress=run.progress)
    for h in history:
        run.progress(f"dagger: iteration {h['iteration']}: {h['rows_added']} rows, training mean RMS "
                     f"{h['mean_rms_lat_err_m']:.4f} m")
    run.files[kind] = save_model(run.out / f"{residual.KIND}.npz", model)
    return run.files[kind]


def _train_dynamics(run: TrainingRun, kind: str) -> Path:
    """The learned-dynamics residual and its gain, on the training runs at the settings in force."""
    from predcomp.experiments import dynamics
    from predcomp.learning.dynamics import save_dynamics

    model, _ = dynamics.train(run.training, run.seed, progress=run.progress)
    model, _ = dynamics.select_gain(run.training, model, progress=run.progress)
    run.files[kind] = save_dynamics(run.out / f"{kind}.npz", model)
    return run.files[kind]


#: How a model of each estimator kind is trained: kind -> trainer(run, kind) -> model file.
TRAINERS: dict[str, Callable[[TrainingRun, str], Path]] = {
    "elm": _train_feedforward, "bp": _train_feedforward, "linear": _train_feedforward,
    "elm-residual": _train_residual, "elm-dynamics": _train_dynamics,
}


def model_kind(stack: str) -> str | None:
    """The estimator kind ``stack`` needs a model of (None: none), from the stack tables."""
    from predcomp.control.controllers import COMPENSATED, DYNAMICS_KIND, DYNAMICS_STACKS

    kind = DYNAMICS_KIND if stack in DYNAMICS_STACKS else COMPENSATED.get(stack, (None,))[0]
    return None if kind in NO_MODEL else kind


def check_stacks(stacks: Sequence[str]) -> None:
    """Every stack is known and each model it needs has a trainer.

    Raises
    ------
    UsageError
        Naming every unknown stack and every kind without a trainer.
    """
    from predcomp.control.controllers import CONTROLLERS
    from predcomp.tomlcheck import did_you_mean

    problems = [f"--controllers: unknown '{s}'{did_you_mean(s, CONTROLLERS)}; choose from "
                f"{', '.join(CONTROLLERS)}" for s in stacks if s not in CONTROLLERS]
    problems += [f"--controllers: '{s}' needs a {model_kind(s)} model, which the evaluation cannot train "
                 f"(it trains {', '.join(TRAINERS)})"
                 for s in stacks if s in CONTROLLERS and model_kind(s) is not None
                 and model_kind(s) not in TRAINERS]
    if problems:
        raise UsageError("\n".join(problems))


def train_models(stacks: Sequence[str], training: list[Scenario], out: Path, seed: int = 0,
                 progress: Callable[[str], None] | None = None) -> list[Path]:
    """Train every model ``stacks`` need on ``training`` into ``out``.

    Returns
    -------
    list of Path
        One model file per kind needed (the batch's ``--model`` files).
    """
    check_stacks(stacks)
    run = TrainingRun(list(training), Path(out), seed, progress or (lambda line: logger.info("%s", line)))
    kinds = list(dict.fromkeys(k for k in map(model_kind, stacks) if k is not None))
    return [TRAINERS[k](run, k) for k in kinds]
