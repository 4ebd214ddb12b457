"""The estimator baselines (BP network, ridge linear regression) and the model file.

This module owns (1) the paper's baseline: the same single-hidden-layer sigmoid
network as the ELM but with every weight trained by backpropagation (`fit_bp`:
scikit-learn's reference `MLPRegressor`, mini-batch Adam, early stopping on the
caller's validation set); (2) ridge linear regression (`fit_linear`: scikit-learn's
`Ridge`, unpenalised intercept). Both are fitted by the reference implementations
and kept as plain weight arrays, so prediction in the control loop is one numpy
expression and the model file needs no pickles. (3) `EstimatorModel`, a fitted
regressor together with its feature set and names, the input/target standardisers
and the training envelope (per-feature range, for gating), which maps raw features
to the raw predictive error; and (4) the self-describing model file (`save_model`,
`load_model`): one ``.npz`` holding the arrays plus a JSON header (format version,
kind, feature set and names, target names, seed, training data hash,
hyper-parameters), which loads back to bit-identical predictions; `load_model` also reads
the learned-dynamics residual's file (`predcomp.learning.dynamics.save_dynamics`)."""

from __future__ import annotations

import json
import logging
import math
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from predcomp import __version__
from predcomp.errors import UsageError
from predcomp.learning.dynamics import DYNAMICS_FORMAT, DynamicsResidual, dynamics_from
from predcomp.learning.elm import ElmRegressor, Standardiser, _check_matrix, hidden_output
from predcomp.learning.features import FEATURE_SETS

logger = logging.getLogger(__name__)

MODEL_FORMAT = "predcomp-estimator"
MODEL_FORMAT_VERSION = 1
KINDS = ("elm", "bp", "linear")


@dataclass(frozen=True)
class LinearRegressor:
    """``y = z W + b`` on standardised inputs / targets (ridge, intercept unpenalised)."""

    weights: np.ndarray  # (f, t)
    intercept: np.ndarray  # (t,)
    alpha: float

    def predict(self, z: np.ndarray) -> np.ndarray:
        return z @ self.weights + self.intercept


def fit_linear(z: np.ndarray, targets: np.ndarray, alpha: float) -> LinearRegressor:
    """Ridge regression ``min |Z W + b - L|² + alpha |W|²`` (intercept unpenalised), fitted
    by scikit-learn's reference `Ridge` and kept as plain weights for prediction."""
    from sklearn.linear_model import Ridge

    z = _check_matrix("features", z)
    targets = _check_matrix("targets", targets)
    if not (math.isfinite(alpha) and alpha >= 0):
        raise UsageError(f"alpha must be finite and >= 0, got {alpha}")
    ridge = Ridge(alpha=alpha, fit_intercept=True, solver="svd").fit(z, targets)
    t, f = targets.shape[1], z.shape[1]  # coef_ is (t, f), or (f,) for one target
    return LinearRegressor(np.asarray(ridge.coef_, dtype=float).reshape(t, f).T.copy(),
                           np.asarray(ridge.intercept_, dtype=float).reshape(t), float(alpha))


@dataclass(frozen=True)
class BpRegressor:
    """Single hidden layer, sigmoid, linear output; all weights trained by backprop."""

    input_weights: np.ndarray  # (l, f)
    biases: np.ndarray  # (l,)
    output_weights: np.ndarray  # (l, t)
    output_bias: np.ndarray  # (t,)
    epochs: int

    def predict(self, z: np.ndarray) -> np.ndarray:
        return hidden_output(z, self.input_weights, self.biases) @ self.output_weights + self.output_bias


@dataclass(frozen=True)
class BpSettings:
    """Backpropagation training settings of scikit-learn's `MLPRegressor` (Adam, Kingma &
    Ba 2015; its defaults for the moments and the L2 penalty)."""

    learning_rate: float = 3e-3
    batch_size: int = 64
    max_epochs: int = 1500
    patience_epochs: int = 60


def fit_bp(z: np.ndarray, targets: np.ndarray, z_val: np.ndarray, targets_val: np.ndarray,
           n_hidden: int, rng: np.random.Generator, settings: BpSettings | None = None) -> BpRegressor:
    """Train the single-hidden-layer sigmoid network by backpropagation with scikit-learn's
    reference `MLPRegressor` (logistic hidden layer, identity output, mini-batch Adam,
    Glorot-uniform initial weights).

    One `partial_fit` per epoch (a pass over the shuffled training set); after each the
    MSE on the given validation set (never the test set) is evaluated and training stops
    when it has not improved for ``patience_epochs``; the best weights are kept. The
    split is the caller's, the same as the ELM's and the ridge's (MLPRegressor's own
    ``early_stopping`` would carve its own validation set out of the training data).

    Parameters
    ----------
    z, targets
        Training inputs (n, f) and targets (n, t), standardised.
    z_val, targets_val
        Validation set for early stopping.
    n_hidden
        Hidden nodes.
    rng
        Seeds the network's initial weights and batch order.
    settings
        Optimiser settings.
    """
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor

    s = settings or BpSettings()
    z = _check_matrix("features", z)
    targets = _check_matrix("targets", targets)
    z_val = _check_matrix("validation features", z_val)
    targets_val = _check_matrix("validation targets", targets_val)
    net = MLPRegressor(hidden_layer_sizes=(n_hidden,), activation="logistic", solver="adam",
                       learning_rate_init=s.learning_rate, batch_size=min(s.batch_size, len(z)),
                       shuffle=True, random_state=int(rng.integers(2**31 - 1)), max_iter=1)

    def snapshot() -> list[np.ndarray]:
        return [net.coefs_[0].T.copy(), net.intercepts_[0].copy(), net.coefs_[1].copy(), net.intercepts_[1].copy()]

    best, best_params, best_epoch, epoch = math.inf, None, 0, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for epoch in range(1, s.max_epochs + 1):
            net.partial_fit(z, targets)
            pred = net.predict(z_val).reshape(targets_val.shape)
            loss = float(np.mean((pred - targets_val) ** 2))
            if loss < best:
                best, best_epoch, best_params = loss, epoch, snapshot()
            elif epoch - best_epoch >= s.patience_epochs:
                break
    logger.debug("BP: stopped after %d epochs, best %d (val MSE %.4g)", epoch, best_epoch, best)
    return BpRegressor(*best_params, epochs=best_epoch)


Regressor = ElmRegressor | BpRegressor | LinearRegressor


@dataclass(frozen=True)
class EstimatorModel:
    """A fitted predictive-error estimator: raw features in, raw error out.

    Attributes
    ----------
    kind
        ``"elm"``, ``"bp"`` or ``"linear"``.
    feature_set, feature_names
        The feature set (`predcomp.learning.features.FEATURE_SETS`) and its column names.
    target_names
        The predicted error components (`predcomp.learning.features.TARGETS`).
    x_scaler, y_scaler
        Standardisers of inputs and targets (fitted on the training rows).
    regressor
        The fitted network / regression on standardised data.
    envelope_lo, envelope_hi
        Per-feature min / max of the training inputs, standardised units.
    meta
        Seed, training data hash, hyper-parameters, sample count, train time
        (JSON-able values).
    """

    kind: str
    feature_set: str
    feature_names: tuple[str, ...]
    target_names: tuple[str, ...]
    x_scaler: Standardiser
    y_scaler: Standardiser
    regressor: Regressor
    envelope_lo: np.ndarray
    envelope_hi: np.ndarray
    meta: dict = field(default_factory=dict)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Predicted error (n, t) for raw features x (n, f); NaN/inf raise UsageError."""
        x = _check_matrix("features", x)
        if x.shape[1] != len(self.feature_names):
            raise UsageError(f"model expects {len(self.feature_names)} features "
                             f"({', '.join(self.feature_names)}), got {x.shape[1]}")
        return self.y_scaler.inverse(self.regressor.predict(self.x_scaler.transform(x)))

    def predict_one(self, x: np.ndarray) -> tuple[np.ndarray, float]:
        """One step: (predicted error (t,), envelope excess) for a raw feature vector.

        The excess is how far the standardised input lies outside the training
        range, in training standard deviations (0 inside). The caller checks
        finiteness first (the loop must not raise).
        """
        zs = (x - self.x_scaler.mean) / self.x_scaler.scale
        excess = float(np.max(np.maximum(np.maximum(zs - self.envelope_hi, self.envelope_lo - zs), 0.0)))
        y = self.regressor.predict(zs[None, :])[0]
        return y * self.y_scaler.scale + self.y_scaler.mean, excess


def make_model(kind: str, feature_set: str, feature_names, target_names, x_scaler: Standardiser,
               y_scaler: Standardiser, regressor: Regressor, x_train: np.ndarray, meta: dict
               ) -> EstimatorModel:
    """Bundle a regressor with its scalers and the envelope of its training inputs."""
    z = x_scaler.transform(x_train)
    return EstimatorModel(kind, feature_set, tuple(feature_names), tuple(target_names), x_scaler,
                          y_scaler, regressor, z.min(axis=0), z.max(axis=0), dict(meta))


def data_hash(x: np.ndarray, y: np.ndarray) -> str:
    """SHA-256 (hex, first 16) of the training arrays' bytes: which data a model saw."""
    import hashlib

    h = hashlib.sha256()
    for a in (x, y):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def save_model(path: str | Path, model: EstimatorModel) -> Path:
    """Write the model to ``path`` (``.npz``) atomically; returns the path written.

    The archive holds the arrays (``x_mean``, ``x_scale``, ``y_mean``, ``y_scale``,
    ``envelope_lo``, ``envelope_hi`` and the regressor's: ``input_weights``,
    ``biases``, ``output_weights`` [, ``output_bias``] or ``weights``,
    ``intercept``) and ``header``: a JSON string with ``format``,
    ``format_version``, ``predcomp_version``, ``kind``, ``feature_set``,
    ``feature_names``, ``target_names``, ``activation`` and ``meta``.
    """
    from predcomp.files import atomic_file

    path = Path(path)
    r = model.regressor
    arrays = {"x_mean": model.x_scaler.mean, "x_scale": model.x_scaler.scale,
              "y_mean": model.y_scaler.mean, "y_scale": model.y_scaler.scale,
              "envelope_lo": model.envelope_lo, "envelope_hi": model.envelope_hi}
    header = {"format": MODEL_FORMAT, "format_version": MODEL_FORMAT_VERSION,
              "predcomp_version": __version__, "kind": model.kind, "feature_set": model.feature_set,
              "feature_names": list(model.feature_names), "target_names": list(model.target_names),
              "meta": model.meta}
    if isinstance(r, ElmRegressor):
        arrays.update(input_weights=r.input_weights, biases=r.biases, output_weights=r.output_weights)
        header.update(activation=r.activation, c=r.c)
    elif isinstance(r, BpRegressor):
        arrays.update(input_weights=r.input_weights, biases=r.biases, output_weights=r.output_weights,
                      output_bias=r.output_bias)
        header.update(activation="sigmoid", epochs=r.epochs)
    else:
        arrays.update(weights=r.weights, intercept=r.intercept)
        header.update(alpha=r.alpha)
    arrays["header"] = np.array(json.dumps(header, sort_keys=True))
    if not path.parent.is_dir():
        raise UsageError(f"--out {path}: folder {path.parent} does not exist")
    with atomic_file(path, "wb") as fh:  # the user's umask, not mkstemp's 0600
        np.savez(fh, **arrays)
    return path


def load_model(path: str | Path, feature_set: str | None = None) -> EstimatorModel | DynamicsResidual:
    """Read a model file written by `save_model`, or a learned-dynamics residual's written by
    `predcomp.learning.dynamics.save_dynamics` (its `DynamicsResidual`, kind ``elm-dynamics``).

    Parameters
    ----------
    path
        The ``.npz`` file.
    feature_set
        If given, the feature set the caller will feed (e.g. the scenario's
        ``[estimator] features``); a model trained on another set is refused. A dynamics
        residual has no error-feature set (its inputs are fixed, checked against the file's
        header), so this does not apply to it.

    Raises
    ------
    UsageError
        Missing / unreadable file, not a predcomp model, unknown version, or a
        feature set that does not match.
    """
    from predcomp.files import read_archive

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"model file not found: {path} (train one with `predcomp train`)")
    try:
        header, arrays = read_archive(path)
        if not isinstance(header, dict):
            raise ValueError("its header is not a JSON object")
        if header.get("format") == DYNAMICS_FORMAT:
            return dynamics_from(path, header, arrays)
        return _model_from(path, header, arrays, feature_set)
    except (OSError, ValueError, KeyError, TypeError, AttributeError, EOFError,
            zipfile.BadZipFile) as exc:  # empty, truncated or foreign files, missing fields
        raise UsageError(f"{path}: not a predcomp model file ({type(exc).__name__}: {exc})") from None


def _model_from(path: Path, header: dict, arrays: dict, feature_set: str | None) -> EstimatorModel:
    """The `EstimatorModel` a parsed model file describes (see `load_model`)."""
    if header.get("format") != MODEL_FORMAT:
        raise UsageError(f"{path}: not a predcomp model file (format {header.get('format')!r})")
    if header.get("format_version") != MODEL_FORMAT_VERSION:
        raise UsageError(f"{path}: model format version {header.get('format_version')} is not "
                         f"supported (this predcomp reads {MODEL_FORMAT_VERSION}); retrain it")
    fs, names = header["feature_set"], tuple(header["feature_names"])
    if fs not in FEATURE_SETS or FEATURE_SETS[fs] != names:
        raise UsageError(f"{path}: feature set '{fs}' with features {', '.join(names)} is not "
                         f"one this predcomp builds; retrain the model")
    if feature_set is not None and fs != feature_set:
        raise UsageError(f"{path}: model was trained on feature set '{fs}', the scenario asks "
                         f"for '{feature_set}' ([estimator] features)")
    kind = header["kind"]
    if kind == "elm":
        reg: Regressor = ElmRegressor(arrays["input_weights"], arrays["biases"],
                                      arrays["output_weights"], header["activation"], header["c"])
    elif kind == "bp":
        reg = BpRegressor(arrays["input_weights"], arrays["biases"], arrays["output_weights"],
                          arrays["output_bias"], header["epochs"])
    elif kind == "linear":
        reg = LinearRegressor(arrays["weights"], arrays["intercept"], header["alpha"])
    else:
        raise UsageError(f"{path}: unknown estimator kind {kind!r}")
    return EstimatorModel(kind, fs, names, tuple(header["target_names"]),
                          Standardiser(arrays["x_mean"], arrays["x_scale"]),
                          Standardiser(arrays["y_mean"], arrays["y_scale"]), reg,
                          arrays["envelope_lo"], arrays["envelope_hi"], header.get("meta", {}))


def timed(fn, *args, **kwargs):
    """(result, wall seconds) of ``fn(*args, **kwargs)``."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def load_estimators(paths) -> dict[str, EstimatorModel | DynamicsResidual]:
    """Model files by the kind they serve (``--model FILE``, repeatable; `role_of`): one per kind
    (a dynamics residual's file under ``elm-dynamics``).

    Raises
    ------
    UsageError
        For unreadable files or two models of the same kind.
    """
    models: dict[str, EstimatorModel | DynamicsResidual] = {}
    for path in paths or ():
        model = load_model(path)
        kind = role_of(model)
        if kind in models:
            raise UsageError(f"--model: two {kind} models given ({path}); give one per kind")
        models[kind] = model
    return models


def role_of(model: EstimatorModel | DynamicsResidual) -> str:
    """The estimator kind a model serves: its ``meta["role"]`` when its training gave it one
    (the residual stack's ELM: ``"elm-residual"``), else its own kind (a dynamics residual's:
    ``"elm-dynamics"``)."""
    return str(model.meta.get("role", model.kind))
