"""A learned residual of the MPC's lateral dynamics: an ELM of what the MPC can evaluate at any predicted state.

The residual ``r(x, u) = x_next - F_d(x, u)`` of the lateral-velocity and yaw-rate rows of the
MPC's own discrete step F_d (DESIGN.md §10: learnt against the QP's discretisation, so
``F_d + r`` is what the QP predicts), as a function of `INPUTS` only (lateral velocity and
yaw rate over the speed, road-wheel angle): nothing positional, nothing of the controller's own
tracking, so the MPC can evaluate and linearise it at every predicted state. This module
owns the model (`DynamicsResidual`: prediction, analytic Jacobian
``∂y/∂z = βᵀ diag(σ'(Wz + b)) W`` through both standardisations, and the ridge posterior
variance ``σ_n² (1 + hᵀ (HᵀH + I/C)⁻¹ h)``) and its fit (`fit_dynamics_residual`: hidden
size and C chosen on folds grouped by source run, DAgger copies of a run in its fold),
and its model file (`save_dynamics`, `load_dynamics`: one ``.npz`` of the arrays plus a JSON
header, which `predcomp.learning.estimators.load_model` also reads, so ``--model FILE`` and
``[estimator] model_file`` take it). The targets are computed by the controller layer
(`predcomp.control.learned_dynamics`), which knows F_d.
"""

from __future__ import annotations

import json
import logging
import math
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from predcomp import __version__
from predcomp.errors import UsageError
from predcomp.learning.elm import Standardiser, hidden_output, ridge_path

logger = logging.getLogger(__name__)

#: What the residual sees: the single-track's slip coordinates, lateral velocity and yaw rate
#: over the (floored) speed and the road-wheel angle, all of them states (or inputs) of the
#: MPC's prediction. A single-track's slip angles are linear in them (whatever its CG
#: position), and tyre forces are functions of slip, not of speed: the residual of a model
#: with wrong stiffness or axle positions is a function of these alone, so it carries to
#: speeds no training run drove (the speed itself as an input did not: 30 m/s on the
#: motorway curve, against training runs up to 25 m/s: `mpc` 2.7 mm RMS, with the speed 4.7 mm, with
#: these 2.8 mm).
INPUTS = ("vy_over_vx", "yaw_rate_over_vx_1pm", "steer_actual_rad")
#: The residual's rows: lateral velocity (m/s per step) and yaw rate (rad/s per step).
TARGETS = ("res_vy_mps", "res_yaw_rate_radps")
HIDDEN_GRID = (20, 40, 80)
C_GRID = (1e-2, 1e-1, 1.0, 10.0, 1e2, 1e3, 1e4)
FOLDS = 5
#: Leverage hᵀ(HᵀH + I/C)⁻¹h up to which the residual acts in full: this quantile of the training rows'.
LEVERAGE_QUANTILE = 0.99

#: Sign of each input under a left-right mirror of the car's motion.
MIRROR = np.array([-1.0, -1.0, -1.0])

#: The estimator kind the residual serves (`predcomp.control.controllers.DYNAMICS_KIND`): its key
#: in a stack's estimators and the stem of the file `predcomp reproduce` writes.
KIND = "elm-dynamics"
DYNAMICS_FORMAT = "predcomp-dynamics-residual"
DYNAMICS_FORMAT_VERSION = 1
#: The model file's arrays besides the standardisers' (``inputs_mean`` ... ``outputs_scale``).
_ARRAYS = ("weights", "biases", "beta", "cov", "noise_var", "nominal_ms", "residual_ms")

_DAGGER = re.compile(r"@dagger\d+$")


def source_run(name: str) -> str:
    """The scenario a table row comes from: the run name without a DAgger suffix ``@dagger<i>``."""
    return _DAGGER.sub("", str(name))


@dataclass(frozen=True)
class DynamicsResidual:
    """A fitted residual ELM (SI in, SI out).

    Attributes
    ----------
    inputs, outputs
        Standardisers of `INPUTS` and `TARGETS`.
    weights, biases, beta
        Hidden layer (L, 3), (L,) and output weights (L, 2), standardised units.
    cov
        ``(HᵀH + I/C)⁻¹`` (L, L) of the final fit (the ridge posterior's shape).
    noise_var
        σ_n² per output: held-out mean squared error on the grouped folds, standardised.
    leverage_ref
        `LEVERAGE_QUANTILE` of the training rows' leverage: beyond it the residual is scaled
        down by ``leverage_ref / leverage`` (`weight`).
    nominal_ms, residual_ms
        Held-out mean square of the nominal error e0 (the target) and of e1 = e0 - r, SI per
        output: the online trust starts from them.
    c, n_hidden
        The ridge coefficient and hidden size chosen.
    gain
        Multiplier of the whole residual in the MPC (selected on the training runs, 0 among
        the candidates).
    meta
        Training summary (rows, runs, validation scores).
    """

    inputs: Standardiser
    outputs: Standardiser
    weights: np.ndarray
    biases: np.ndarray
    beta: np.ndarray
    cov: np.ndarray
    noise_var: np.ndarray
    leverage_ref: float
    nominal_ms: np.ndarray
    residual_ms: np.ndarray
    c: float
    n_hidden: int
    gain: float = 1.0
    meta: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        """`KIND`: the key the residual goes under in a stack's estimators (as a model file's kind)."""
        return KIND

    @property
    def feature_names(self) -> tuple[str, ...]:
        """`INPUTS`, the residual's inputs."""
        return INPUTS

    @property
    def feature_set(self) -> None:
        """None: the residual has no error-feature set, so ``[estimator] features`` does not apply to it."""
        return None

    def hidden(self, x: np.ndarray) -> np.ndarray:
        """Hidden layer output h for SI inputs x (n, 3) or (3,)."""
        return hidden_output(self.inputs.transform(x), self.weights, self.biases)

    def _raw(self, x: np.ndarray) -> np.ndarray:
        return self.outputs.inverse(self.hidden(x) @ self.beta)

    def _raw_jacobian(self, x: np.ndarray) -> np.ndarray:
        h = self.hidden(np.asarray(x, dtype=float))
        inner = (self.beta * (h * (1.0 - h))[:, None]).T @ self.weights  # (2, 3), standardised
        return self.outputs.scale[:, None] * inner / self.inputs.scale[None, :]

    def predict(self, x: np.ndarray) -> np.ndarray:
        """r(x) in SI, (n, 2) or (2,): the ELM made odd in the lateral states, ``(f(x) - f(Sx)) / 2``
        (`MIRROR`: the car is left-right symmetric, so the residual of a mirrored state is the
        mirrored residual, and it is exactly zero driving straight)."""
        x = np.asarray(x, dtype=float)
        return 0.5 * (self._raw(x) - self._raw(x * MIRROR))

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂r/∂x (2, 3) in SI at one input x (3,): ``βᵀ diag(h(1 - h)) W`` through the standardisations,
        at x and at its mirror (`predict`)."""
        x = np.asarray(x, dtype=float)
        return 0.5 * (self._raw_jacobian(x) - self._raw_jacobian(x * MIRROR) * MIRROR[None, :])

    def leverage(self, x: np.ndarray) -> np.ndarray:
        """hᵀ (HᵀH + I/C)⁻¹ h per row (the larger of x's and its mirror's)."""
        def lev(v):
            h = np.atleast_2d(self.hidden(v))
            return np.einsum("ij,jk,ik->i", h, self.cov, h)
        x = np.asarray(x, dtype=float)
        return np.maximum(lev(x), lev(x * MIRROR))

    def variance(self, x: np.ndarray) -> np.ndarray:
        """Ridge posterior predictive variance ``σ_n² (1 + hᵀ(HᵀH + I/C)⁻¹h)`` in SI, (n, 2)."""
        return (self.noise_var * self.outputs.scale ** 2)[None, :] * (1.0 + self.leverage(x))[:, None]

    def weight(self, x: np.ndarray) -> np.ndarray:
        """The uncertainty weight of each row: 1 within the training leverage, ``leverage_ref / leverage`` past it."""
        return np.minimum(1.0, self.leverage_ref / np.maximum(self.leverage(x), 1e-300))


def _check(x: np.ndarray, y: np.ndarray, runs: np.ndarray) -> None:
    if x.ndim != 2 or x.shape[1] != len(INPUTS):
        raise UsageError(f"dynamics residual: inputs must be (n, {len(INPUTS)}), got {x.shape}")
    if y.shape != (x.shape[0], len(TARGETS)) or runs.shape != (x.shape[0],):
        raise UsageError(f"dynamics residual: targets / runs do not match {x.shape[0]} rows")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise UsageError("dynamics residual: non-finite inputs or targets")
    if len(set(source_run(r) for r in runs)) < 2:
        raise UsageError("dynamics residual: needs rows from at least two source runs (grouped folds)")


def fit_dynamics_residual(x: np.ndarray, y: np.ndarray, runs, *, seed: int = 0,
                          hidden_grid: tuple[int, ...] = HIDDEN_GRID, c_grid: tuple[float, ...] = C_GRID,
                          folds: int = FOLDS) -> DynamicsResidual:
    """Fit the residual ELM; hidden size and C by the grouped-fold mean squared error.

    Parameters
    ----------
    x
        `INPUTS` per row, SI (n, 3).
    y
        `TARGETS` per row: x_next - F_d(x, u) of the vy (m/s) and r (rad/s) rows, (n, 2).
    runs
        Run name of each row (DAgger rows ``<run>@dagger<i>`` are grouped with ``<run>``).
        The rows are fitted with their mirror images (`MIRROR`).
    seed
        Seed of the random hidden layers.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    runs = np.asarray([str(r) for r in runs])
    _check(x, y, runs)
    # every row and its mirror image (`MIRROR`; the residual is odd): one group in the folds
    x, y, runs = np.r_[x, x * MIRROR], np.r_[y, -y], np.r_[runs, runs]
    source = np.array([source_run(r) for r in runs])
    ids = np.array(sorted(set(source.tolist())))
    rng = np.random.default_rng([seed, 24])
    groups = np.array_split(rng.permutation(ids), min(folds, ids.size))
    fin, fout = Standardiser.fit(x), Standardiser.fit(y)
    z, t = fin.transform(x), fout.transform(y)
    scores: dict[tuple[int, float], np.ndarray] = {}
    for n_hidden in hidden_grid:
        for fold, g in enumerate(groups):
            va = np.isin(source, g)
            w_rng = np.random.default_rng([seed, n_hidden, fold])
            w, b = w_rng.uniform(-1, 1, (n_hidden, z.shape[1])), w_rng.uniform(-1, 1, n_hidden)
            h_tr, h_va = hidden_output(z[~va], w, b), hidden_output(z[va], w, b)
            for c, beta in zip(c_grid, ridge_path(h_tr, t[~va], c_grid)):
                err = np.mean((t[va] - h_va @ beta) ** 2, axis=0)
                scores[(n_hidden, c)] = scores.get((n_hidden, c), 0.0) + err * va.sum() / len(z)
    (n_hidden, c), best = min(scores.items(), key=lambda kv: float(np.mean(kv[1])))
    w_rng = np.random.default_rng([seed, n_hidden])
    w, b = w_rng.uniform(-1, 1, (n_hidden, z.shape[1])), w_rng.uniform(-1, 1, n_hidden)
    h = hidden_output(z, w, b)
    gram = h.T @ h + np.eye(n_hidden) / c
    cov = np.linalg.inv(gram)
    beta = cov @ (h.T @ t)
    lev = np.einsum("ij,jk,ik->i", h, cov, h)
    model = DynamicsResidual(
        inputs=fin, outputs=fout, weights=w, biases=b, beta=beta, cov=cov, noise_var=np.asarray(best),
        leverage_ref=float(np.quantile(lev, LEVERAGE_QUANTILE)), nominal_ms=np.mean(y ** 2, axis=0),
        residual_ms=np.asarray(best) * fout.scale ** 2, c=float(c), n_hidden=int(n_hidden),
        meta={"rows": int(len(z)), "runs": int(ids.size), "heldout_r2": (1.0 - np.asarray(best)).tolist()},
    )
    logger.info("dynamics residual: L = %d, C = %g, held-out R^2 %s on %d rows / %d runs", n_hidden, c,
                np.round(1.0 - np.asarray(best), 3).tolist(), len(z), ids.size)
    return model


def _json_safe(value):
    """``value`` with numpy scalars / arrays as Python numbers / lists and tuples as lists (for JSON)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def save_dynamics(path: str | Path, model: DynamicsResidual) -> Path:
    """Write the residual to ``path`` (``.npz``) atomically; returns the path written.

    The archive holds the arrays ``inputs_mean``, ``inputs_scale``, ``outputs_mean``,
    ``outputs_scale``, ``weights``, ``biases``, ``beta``, ``cov``, ``noise_var``,
    ``nominal_ms``, ``residual_ms`` and ``header``: a JSON string with ``format``
    (`DYNAMICS_FORMAT`), ``format_version``, ``predcomp_version``, ``inputs`` (`INPUTS`),
    ``targets`` (`TARGETS`), ``gain``, ``c``,
    ``n_hidden``, ``leverage_ref`` and ``meta`` (numpy values as lists). `load_dynamics`
    reads it back bit-identical.
    """
    from predcomp.files import atomic_file

    path = Path(path)
    arrays = {"inputs_mean": model.inputs.mean, "inputs_scale": model.inputs.scale,
              "outputs_mean": model.outputs.mean, "outputs_scale": model.outputs.scale,
              **{name: getattr(model, name) for name in _ARRAYS}}
    header = {"format": DYNAMICS_FORMAT, "format_version": DYNAMICS_FORMAT_VERSION,
              "predcomp_version": __version__, "inputs": list(INPUTS), "targets": list(TARGETS),
              "gain": float(model.gain), "c": float(model.c), "n_hidden": int(model.n_hidden), "leverage_ref": float(model.leverage_ref),
              "meta": _json_safe(model.meta)}
    arrays["header"] = np.array(json.dumps(header, sort_keys=True))
    if not path.parent.is_dir():
        raise UsageError(f"{path}: folder {path.parent} does not exist")
    with atomic_file(path, "wb") as fh:  # the user's umask, not mkstemp's 0600
        np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})
    return path


def load_dynamics(path: str | Path) -> DynamicsResidual:
    """Read a residual written by `save_dynamics` (`predcomp.learning.estimators.load_model`
    reads it too, beside the error estimators' files).

    Raises
    ------
    UsageError
        Missing / empty / truncated file, not a dynamics model file (an error estimator's
        included), unknown version, other inputs or targets, or arrays of the wrong shape.
    """
    from predcomp.files import read_archive

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"dynamics model file not found: {path} (`predcomp reproduce` writes {KIND}.npz)")
    try:
        header, arrays = read_archive(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:  # empty, truncated, foreign
        raise UsageError(f"{path}: not a predcomp dynamics model file ({type(exc).__name__}: {exc})") from None
    fmt = header.get("format") if isinstance(header, dict) else None
    if fmt != DYNAMICS_FORMAT:
        raise UsageError(f"{path}: not a predcomp dynamics model file (format {fmt!r})")
    return dynamics_from(path, header, arrays)


def dynamics_from(path: Path, header: dict, arrays: dict) -> DynamicsResidual:
    """The `DynamicsResidual` a parsed model file of format `DYNAMICS_FORMAT` describes
    (`predcomp.learning.estimators.load_model` reads the archive and calls this)."""
    def problem(what: str) -> UsageError:
        return UsageError(f"{path}: {what}")

    if header.get("format_version") != DYNAMICS_FORMAT_VERSION:
        raise problem(f"dynamics model format version {header.get('format_version')} is not supported "
                      f"(this predcomp reads {DYNAMICS_FORMAT_VERSION}); refit it (`predcomp reproduce`)")
    for key, names in (("inputs", INPUTS), ("targets", TARGETS)):
        if header.get(key) != list(names):
            raise problem(f"dynamics model {key} {header.get(key)} are not this predcomp's "
                          f"({', '.join(names)}); refit it")

    def number(key: str) -> float:
        v = header.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise problem(f"header {key} must be a finite number, got {v!r}")
        return float(v)

    gain, c, leverage_ref = number("gain"), number("c"), number("leverage_ref")
    n_hidden = header.get("n_hidden")
    if isinstance(n_hidden, bool) or not isinstance(n_hidden, int) or n_hidden < 1:
        raise problem(f"header n_hidden must be an integer >= 1, got {n_hidden!r}")
    if c <= 0:
        raise problem(f"header c must be > 0, got {c!r}")
    f, t, hid = len(INPUTS), len(TARGETS), n_hidden
    shapes = {"inputs_mean": (f,), "inputs_scale": (f,), "outputs_mean": (t,), "outputs_scale": (t,),
              "weights": (hid, f), "biases": (hid,), "beta": (hid, t), "cov": (hid, hid),
              "noise_var": (t,), "nominal_ms": (t,), "residual_ms": (t,)}
    missing = [k for k in shapes if k not in arrays]
    if missing:
        raise problem(f"dynamics model file lacks the arrays {', '.join(missing)}")
    for key, shape in shapes.items():
        a = arrays[key]
        if a.dtype != np.float64 or a.shape != shape:
            raise problem(f"array {key} is {a.dtype} {a.shape}, expected float64 {shape} "
                          f"(n_hidden {n_hidden})")
        if not np.all(np.isfinite(a)):
            raise problem(f"array {key} has non-finite values")
    meta = header.get("meta", {})
    if not isinstance(meta, dict):
        raise problem(f"header meta must be a JSON object, got {type(meta).__name__}")
    return DynamicsResidual(
        inputs=Standardiser(arrays["inputs_mean"], arrays["inputs_scale"]),
        outputs=Standardiser(arrays["outputs_mean"], arrays["outputs_scale"]),
        **{name: arrays[name] for name in _ARRAYS}, leverage_ref=leverage_ref, c=c, n_hidden=n_hidden,
        gain=gain, meta=meta)
