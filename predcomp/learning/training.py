"""Training and honest evaluation of the predictive-error estimators (ELM, BP, linear).

This module owns how models are fitted to a collected data table (one row per
control step, `predcomp.learning.features` columns plus ``run``) and how they are judged:
two splits — a random 20 % of the rows held out for testing, as the paper does,
and a hold-out of whole runs, because neighbouring steps of a run are strongly
correlated and a random split flatters every model; hyper-parameters (ELM: C and
optionally the hidden size; ridge: alpha; BP: the stopping epoch) are chosen on
validation folds inside the training part only, never on the test rows; the
comparison table (test RMSE, MAE, R² of the primary target, training time) for
ELM, BP and linear on both splits; and the final models, fitted on every row
with hyper-parameters chosen by whole-run validation. Pure apart from the
explicit seed: no I/O.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from predcomp.errors import UsageError
from predcomp.learning.dynamics import source_run
from predcomp.learning.elm import Standardiser, fit_elm, hidden_output, ridge_path
from predcomp.learning.estimators import BpSettings, EstimatorModel, data_hash, fit_bp, fit_linear, make_model
from predcomp.learning.features import TARGETS, feature_names, trace_features, trace_targets

logger = logging.getLogger(__name__)

KINDS = ("elm", "bp", "linear")
SPLITS = ("random", "runwise")


@dataclass(frozen=True)
class TrainSettings:
    """What `compare` and `fit_final` do.

    Attributes
    ----------
    feature_set
        ``"paper"`` or ``"invariant"`` (`predcomp.learning.features.FEATURE_SETS`).
    hidden_nodes
        ELM / BP hidden layer size; None = choose from `hidden_grid` on validation.
    c_grid
        ELM regularisation coefficients C tried (eq. 9-10).
    alpha_grid
        Ridge penalties tried for the linear model.
    hidden_grid
        Hidden sizes tried when ``hidden_nodes`` is None.
    test_fraction
        Share of rows (random split) / runs (whole-run split) held out for test.
    test_runs
        Run ids to hold out in the whole-run split (default: a random
        ``test_fraction`` of the runs, at least one).
    folds
        Number of validation folds inside the training part.
    seed
        Seed of every random choice (splits, hidden layers, BP).
    bp
        Backpropagation settings.
    """

    feature_set: str = "paper"
    hidden_nodes: int | None = None
    c_grid: tuple[float, ...] = tuple(float(10.0 ** k) for k in range(-2, 8))
    alpha_grid: tuple[float, ...] = tuple(float(10.0 ** k) for k in range(-4, 4))
    hidden_grid: tuple[int, ...] = (25, 55, 100, 200, 400)
    test_fraction: float = 0.2
    test_runs: tuple[str, ...] | None = None
    folds: int = 5
    seed: int = 0
    bp: BpSettings = field(default_factory=BpSettings)

    def __post_init__(self) -> None:
        feature_names(self.feature_set)
        if not 0.0 < self.test_fraction < 1.0:
            raise UsageError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        if self.hidden_nodes is not None and self.hidden_nodes < 1:
            raise UsageError(f"hidden nodes must be >= 1, got {self.hidden_nodes}")
        if self.folds < 2:
            raise UsageError(f"folds must be >= 2, got {self.folds}")
        if not self.c_grid or any(not c > 0 for c in self.c_grid):
            raise UsageError(f"C values must be > 0, got {self.c_grid}")


@dataclass(frozen=True)
class Dataset:
    """Finite feature/target rows of a data table and the run each came from."""

    x: np.ndarray
    y: np.ndarray
    runs: np.ndarray
    feature_names: tuple[str, ...]
    target_names: tuple[str, ...]
    dropped: int


def dataset(table: pd.DataFrame, feature_set: str) -> Dataset:
    """Features and targets of a collected table; rows with NaN/inf are dropped (counted).

    Raises
    ------
    UsageError
        If the table has no usable row.
    """
    names = feature_names(feature_set)
    x = trace_features(table, names)
    y = trace_targets(table, TARGETS)
    runs = table["run"].astype(str).to_numpy() if "run" in table.columns else np.full(len(table), "0")
    ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
    if not ok.any():
        raise UsageError("the data table has no row with finite features and targets")
    return Dataset(x[ok], y[ok], runs[ok], names, TARGETS, int((~ok).sum()))


def regression_metrics(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """RMSE, MAE and R² (1 - SSE/SST) of one target (1-D arrays)."""
    err = y_pred - y_true
    sst = float(np.sum((y_true - y_true.mean()) ** 2))
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mae": float(np.mean(np.abs(err))),
            "r2": 1.0 - float(np.sum(err ** 2)) / sst if sst > 0 else math.nan}


def random_split(n: int, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) row indices with a random ``fraction`` of the rows in test."""
    order = rng.permutation(n)
    n_test = max(1, round(fraction * n))
    return np.sort(order[n_test:]), np.sort(order[:n_test])


def run_split(runs: np.ndarray, fraction: float, rng: np.random.Generator,
              test_runs: tuple[str, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) row indices holding out whole runs.

    Raises
    ------
    UsageError
        With fewer than two runs, or named test runs that are not in the data.
    """
    ids = list(dict.fromkeys(runs.tolist()))
    if len(ids) < 2:
        raise UsageError("a whole-run hold-out needs data from at least two runs")
    if test_runs is None:
        n_test = min(len(ids) - 1, max(1, round(fraction * len(ids))))
        chosen = set(rng.choice(ids, size=n_test, replace=False).tolist())
    else:
        chosen = set(test_runs)
        unknown = chosen - set(ids)
        if unknown:
            raise UsageError(f"test run(s) {', '.join(sorted(unknown))} not in the data "
                             f"(runs: {', '.join(ids)})")
    test = np.isin(runs, list(chosen))
    return np.flatnonzero(~test), np.flatnonzero(test)


def _folds(n_rows: int, runs: np.ndarray | None, k: int, rng: np.random.Generator
           ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Validation folds over the training part: by source run (grouped; a run's DAgger rows
    ``<run>@dagger<i>`` in its fold, `predcomp.learning.dynamics.source_run`) or by row (random)."""
    if runs is not None:
        runs = np.array([source_run(r) for r in runs.tolist()])
        ids = np.array(list(dict.fromkeys(runs.tolist())))
        if ids.size >= 2:
            groups = np.array_split(rng.permutation(ids), min(k, ids.size))
            return [(np.flatnonzero(~np.isin(runs, g)), np.flatnonzero(np.isin(runs, g)))
                    for g in groups]
    order = rng.permutation(n_rows)
    parts = np.array_split(order, k)
    return [(np.sort(np.concatenate(parts[:i] + parts[i + 1:])), np.sort(parts[i])) for i in range(k)]


def _val_score(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean squared error averaged over the (standardised) targets."""
    return float(np.mean((y_true - y_pred) ** 2))


def _fold_hidden_layer(settings: TrainSettings, h_nodes: int, fold: int, n_inputs: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The random hidden layer (weights, biases) an ELM of ``h_nodes`` gets on validation fold ``fold``."""
    rng = np.random.default_rng([settings.seed, h_nodes, fold])
    return rng.uniform(-1, 1, (h_nodes, n_inputs)), rng.uniform(-1, 1, h_nodes)


def _select_elm(z: np.ndarray, t: np.ndarray, folds, settings: TrainSettings) -> tuple[float, int]:
    hidden = (settings.hidden_nodes,) if settings.hidden_nodes is not None else settings.hidden_grid
    scores: dict[tuple[float, int], list[float]] = {}
    for h_nodes in hidden:
        for fold, (tr, va) in enumerate(folds):
            w, b = _fold_hidden_layer(settings, h_nodes, fold, z.shape[1])
            h_tr, h_va = hidden_output(z[tr], w, b), hidden_output(z[va], w, b)
            mean = t[tr].mean(axis=0)
            for c, beta in zip(settings.c_grid, ridge_path(h_tr, t[tr] - mean, settings.c_grid)):
                scores.setdefault((c, h_nodes), []).append(_val_score(t[va], h_va @ beta + mean))
    (c, h_nodes), _ = min(scores.items(), key=lambda kv: np.mean(kv[1]))
    return c, h_nodes


def _heldout_rmse(kind: str, z: np.ndarray, t: np.ndarray, folds, settings: TrainSettings,
                  choices: dict) -> np.ndarray:
    """Per target: the RMS residual on the validation folds at the chosen hyper-parameters,
    in standardised target units (each fold fitted without its rows, as in the selection)."""
    sq = np.zeros(t.shape[1])
    n = 0
    for fold, (tr, va) in enumerate(folds):
        if kind == "elm":
            w, b = _fold_hidden_layer(settings, choices["hidden_nodes"], fold, z.shape[1])
            mean = t[tr].mean(axis=0)
            [beta] = ridge_path(hidden_output(z[tr], w, b), t[tr] - mean, (choices["c"],))
            pred = hidden_output(z[va], w, b) @ beta + mean
        else:
            pred = fit_linear(z[tr], t[tr], choices["alpha"]).predict(z[va])
        sq += np.sum((t[va] - pred) ** 2, axis=0)
        n += len(va)
    return np.sqrt(sq / max(n, 1))


def _select_alpha(z: np.ndarray, t: np.ndarray, folds, settings: TrainSettings) -> float:
    scores = {a: np.mean([_val_score(t[va], fit_linear(z[tr], t[tr], a).predict(z[va]))
                          for tr, va in folds]) for a in settings.alpha_grid}
    return min(scores, key=scores.get)


@dataclass(frozen=True)
class Fitted:
    """One fitted model with its training wall time (final fit only) and choices."""

    model: EstimatorModel
    train_s: float
    choices: dict


def fit_kind(kind: str, x: np.ndarray, y: np.ndarray, runs: np.ndarray | None, settings: TrainSettings,
             feature_names_: tuple[str, ...], target_names: tuple[str, ...]) -> Fitted:
    """Fit one estimator kind on (x, y): choose its hyper-parameters on validation
    folds of these rows (grouped by ``runs`` when given), then fit.

    ``train_s`` is the wall time of the final fit (for BP: the whole early-stopped
    training, on the rows outside its validation fold); selection is not timed.
    """
    xs, ys = Standardiser.fit(x), Standardiser.fit(y)
    z, t = xs.transform(x), ys.transform(y)
    rng = np.random.default_rng([settings.seed, 7])
    folds = _folds(len(z), runs, settings.folds, rng)
    meta = {"seed": settings.seed, "data_hash": data_hash(x, y), "n_samples": int(len(x))}
    if kind == "elm":
        c, h_nodes = _select_elm(z, t, folds, settings)
        t0 = time.perf_counter()
        mean = t.mean(axis=0)
        reg = fit_elm(z, t - mean, h_nodes, c, np.random.default_rng([settings.seed, 1]))
        # the target mean is folded into the target scaler (eq. 8 has no output bias)
        ys = Standardiser(ys.mean + mean * ys.scale, ys.scale)
        train_s = time.perf_counter() - t0
        choices = {"c": c, "hidden_nodes": h_nodes}
    elif kind == "linear":
        alpha = _select_alpha(z, t, folds, settings)
        t0 = time.perf_counter()
        reg = fit_linear(z, t, alpha)
        train_s = time.perf_counter() - t0
        choices = {"alpha": alpha}
    elif kind == "bp":
        h_nodes = settings.hidden_nodes or 55
        tr, va = folds[0]
        t0 = time.perf_counter()
        reg = fit_bp(z[tr], t[tr], z[va], t[va], h_nodes, np.random.default_rng([settings.seed, 2]),
                     settings.bp)
        train_s = time.perf_counter() - t0
        choices = {"hidden_nodes": h_nodes, "epochs": reg.epochs}
    else:
        raise UsageError(f"unknown estimator kind '{kind}'; choose one of {', '.join(KINDS)}")
    meta.update(choices, train_s=train_s)
    if kind in ("elm", "linear"):
        # the estimate's own noise on runs it was not fitted on, raw units: the compensator
        # does not act on the part of an estimate below it (compensator.shrink_estimate)
        rmse = _heldout_rmse(kind, z, t, folds, settings, choices) * ys.scale
        meta["heldout_rmse"] = {n: float(v) for n, v in zip(target_names, rmse)}
    model = make_model(kind, settings.feature_set, feature_names_, target_names, xs, ys, reg, x, meta)
    return Fitted(model, train_s, choices)


def evaluate(model: EstimatorModel, x: np.ndarray, y: np.ndarray) -> dict[str, dict[str, float]]:
    """Per-target test metrics of a model (`regression_metrics`)."""
    pred = model.predict(x)
    return {name: regression_metrics(y[:, j], pred[:, j]) for j, name in enumerate(model.target_names)}


@dataclass(frozen=True)
class Comparison:
    """The estimator comparison: one row per (split, kind) and the test predictions."""

    rows: list[dict]
    n_rows: int
    n_runs: int
    dropped: int
    test_runs: tuple[str, ...]

    def table(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows)


def compare(table: pd.DataFrame, settings: TrainSettings, kinds: tuple[str, ...] = KINDS) -> Comparison:
    """Fit and test every kind on both splits (`SPLITS`).

    Each row: split, kind, test RMSE / MAE / R² of the primary target
    (``pred_err_lat_m``, m) and the mean R² over all targets, training time, the
    chosen hyper-parameters and the sizes.
    """
    ds = dataset(table, settings.feature_set)
    rows = []
    test_runs: tuple[str, ...] = ()
    for split in SPLITS:
        rng = np.random.default_rng([settings.seed, 3])
        if split == "random":
            tr, te = random_split(len(ds.x), settings.test_fraction, rng)
            groups = None
        else:
            if len(set(ds.runs.tolist())) < 2:
                logger.warning("one run only: no whole-run hold-out")
                continue
            tr, te = run_split(ds.runs, settings.test_fraction, rng, settings.test_runs)
            groups = ds.runs[tr]
            test_runs = tuple(dict.fromkeys(ds.runs[te].tolist()))
        for kind in kinds:
            fitted = fit_kind(kind, ds.x[tr], ds.y[tr], groups, settings, ds.feature_names,
                              ds.target_names)
            m = evaluate(fitted.model, ds.x[te], ds.y[te])
            primary = m[TARGETS[0]]
            rows.append({
                "split": split, "kind": kind, "feature_set": settings.feature_set,
                "test_rmse_m": primary["rmse"], "test_mae_m": primary["mae"], "test_r2": primary["r2"],
                "test_r2_mean_all": float(np.nanmean([v["r2"] for v in m.values()])),
                "train_s": fitted.train_s, "n_train": int(tr.size), "n_test": int(te.size),
                **{f"choice_{k}": v for k, v in fitted.choices.items()},
            })
    return Comparison(rows, len(ds.x), len(set(ds.runs.tolist())), ds.dropped, test_runs)


def fit_final(table: pd.DataFrame, settings: TrainSettings, kinds: tuple[str, ...] = KINDS
              ) -> dict[str, Fitted]:
    """The models to deploy: every row of ``table``, hyper-parameters chosen on
    whole-run validation folds (row folds when the table holds one run)."""
    ds = dataset(table, settings.feature_set)
    groups = ds.runs if len(set(ds.runs.tolist())) >= 2 else None
    return {kind: fit_kind(kind, ds.x, ds.y, groups, settings, ds.feature_names, ds.target_names)
            for kind in kinds}


def format_table(rows: list[dict]) -> str:
    """The comparison as a markdown table."""
    lines = ["| split | estimator | test RMSE (mm) | test MAE (mm) | test R² | mean R² (all targets) "
             "| train time (ms) | n train / test |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['split']} | {r['kind']} | {1e3 * r['test_rmse_m']:.3f} | "
                     f"{1e3 * r['test_mae_m']:.3f} | {r['test_r2']:.3f} | {r['test_r2_mean_all']:.3f} | "
                     f"{1e3 * r['train_s']:.1f} | {r['n_train']} / {r['n_test']} |")
    return "\n".join(lines)
