"""Extreme Learning Machine regression (Jiang et al. §IV-A; Huang et al. 2006).

This module owns the ELM itself: input standardisation (`Standardiser`), the
random hidden layer drawn from an explicit `numpy.random.Generator` (eq. 7:
``h_i(x) = G(a_i · x + b_i)``, sigmoid by default), and the ridge closed form of
the output weights (eq. 10: ``beta = (I/C + HᵀH)⁻¹ HᵀL``), solved stably through
the SVD of H (``beta = V diag(s / (s² + 1/C)) Uᵀ L`` — the same solution without
forming HᵀH, whose condition number is the square of H's), which also gives the
solution for a whole grid of C from one factorisation (`ridge_path`). Pure
numerics: no I/O, no global state. The model file format is in
`predcomp.learning.estimators`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from predcomp.errors import UsageError

logger = logging.getLogger(__name__)

ACTIVATIONS = ("sigmoid", "tanh")


def _check_matrix(name: str, a: np.ndarray, ndim: int = 2) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != ndim:
        raise UsageError(f"{name} must be {ndim}-D, got shape {a.shape}")
    if a.size and not np.all(np.isfinite(a)):
        rows = np.flatnonzero(~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1))
        raise UsageError(f"{name} has non-finite values (NaN/inf) in {rows.size} row(s), "
                         f"first at row {int(rows[0])}")
    return a


@dataclass(frozen=True)
class Standardiser:
    """Affine map ``z = (x - mean) / scale`` per column (scale 1 for constant columns)."""

    mean: np.ndarray
    scale: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> Standardiser:
        """Column means and standard deviations of ``x`` (n, f)."""
        x = _check_matrix("x", x)
        if x.shape[0] < 1:
            raise UsageError("cannot standardise an empty table")
        std = x.std(axis=0)
        return cls(mean=x.mean(axis=0), scale=np.where(std > 1e-12 * (1 + np.abs(x).max(axis=0)), std, 1.0))

    def transform(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=float) - self.mean) / self.scale

    def inverse(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, dtype=float) * self.scale + self.mean


def random_hidden_layer(n_features: int, n_hidden: int, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Random input weights a_i and biases b_i (paper eq. 7), uniform on [-1, 1].

    Returns
    -------
    weights (n_hidden, n_features), biases (n_hidden,)
    """
    if n_features < 1 or n_hidden < 1:
        raise UsageError(f"need n_features >= 1 and n_hidden >= 1, got {n_features}, {n_hidden}")
    weights = rng.uniform(-1.0, 1.0, size=(n_hidden, n_features))
    biases = rng.uniform(-1.0, 1.0, size=n_hidden)
    return weights, biases


def hidden_output(z: np.ndarray, weights: np.ndarray, biases: np.ndarray,
                  activation: str = "sigmoid") -> np.ndarray:
    """Hidden layer output H (paper eq. 7) for standardised inputs ``z`` (n, f) or (f,)."""
    a = z @ weights.T + biases
    if activation == "sigmoid":
        # 1 / (1 + e^-a), written with tanh so large |a| never overflows
        return 0.5 * (1.0 + np.tanh(0.5 * a))
    if activation == "tanh":
        return np.tanh(a)
    raise UsageError(f"unknown activation '{activation}'; choose one of {', '.join(ACTIVATIONS)}")


def ridge_path(h: np.ndarray, targets: np.ndarray, c_values) -> list[np.ndarray]:
    """Output weights ``beta(C) = (I/C + HᵀH)⁻¹ HᵀL`` (paper eq. 10) for each C.

    Solved through the thin SVD ``H = U S Vᵀ``: ``beta = V diag(s/(s² + 1/C)) UᵀL``,
    exact for any rank of H (duplicate rows, collinear hidden nodes) and never
    forming the squared-condition matrix HᵀH.

    Parameters
    ----------
    h
        Hidden layer output, (n, l).
    targets
        Labels L, (n, t).
    c_values
        Regularisation coefficients C > 0 (iterable).

    Returns
    -------
    list of numpy.ndarray
        One (l, t) weight matrix per C.
    """
    return _ridge_svd(*_ridge_args(h, targets, c_values))


def _ridge_args(h, targets, c_values) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Checked (H, L, [C, ...]) of `ridge_path` / `ridge_solve`."""
    h = _check_matrix("H", h)
    targets = _check_matrix("targets", targets)
    if h.shape[0] != targets.shape[0]:
        raise UsageError(f"H has {h.shape[0]} rows, targets {targets.shape[0]}")
    cs = [float(c) for c in c_values]
    if not cs or any(not c > 0 or not np.isfinite(c) for c in cs):
        raise UsageError(f"C must be finite and > 0, got {cs}")
    return h, targets, cs


def _ridge_svd(h: np.ndarray, targets: np.ndarray, cs: list[float]) -> list[np.ndarray]:
    u, s, vt = np.linalg.svd(h, full_matrices=False)
    ut_l = u.T @ targets
    return [vt.T @ ((s / (s * s + 1.0 / c))[:, None] * ut_l) for c in cs]


#: Largest condition bound ``1 + C trace(HᵀH)`` solved by Cholesky (relative error ~ bound x 1e-16).
CHOLESKY_MAX_CONDITION = 1e10


def ridge_solve(h: np.ndarray, targets: np.ndarray, c: float) -> np.ndarray:
    """``beta = (I/C + HᵀH)⁻¹ HᵀL`` (eq. 10) for one C: Cholesky of the regularised Gram
    matrix when its condition bound ``1 + C trace(HᵀH)`` is at most
    `CHOLESKY_MAX_CONDITION`, else `ridge_path` (SVD). Same arguments as `ridge_path`."""
    import scipy.linalg

    h, targets, (c,) = _ridge_args(h, targets, [c])
    gram = h.T @ h
    if 1.0 + c * float(np.trace(gram)) <= CHOLESKY_MAX_CONDITION:
        gram[np.diag_indices_from(gram)] += 1.0 / c
        try:
            factor = scipy.linalg.cho_factor(gram, lower=True, check_finite=False)
            return scipy.linalg.cho_solve(factor, h.T @ targets, check_finite=False)
        except np.linalg.LinAlgError:  # not numerically positive definite after all
            logger.debug("ridge_solve: Cholesky failed, using the SVD")
    return _ridge_svd(h, targets, [c])[0]


@dataclass(frozen=True)
class ElmRegressor:
    """A fitted single-hidden-layer ELM on standardised inputs and targets.

    Attributes
    ----------
    input_weights, biases
        Hidden layer (l, f) and (l,), random (eq. 7).
    output_weights
        beta, (l, t) (eq. 10).
    activation
        G of eq. 7.
    c
        The regularisation coefficient C the weights were solved with.
    """

    input_weights: np.ndarray
    biases: np.ndarray
    output_weights: np.ndarray
    activation: str
    c: float

    @property
    def n_hidden(self) -> int:
        return int(self.biases.size)

    def predict(self, z: np.ndarray) -> np.ndarray:
        """Standardised outputs f_L(z) = H beta (eq. 8) for standardised inputs."""
        return hidden_output(z, self.input_weights, self.biases, self.activation) @ self.output_weights


def fit_elm(z: np.ndarray, targets: np.ndarray, n_hidden: int, c: float, rng: np.random.Generator,
            activation: str = "sigmoid") -> ElmRegressor:
    """Fit an ELM: draw the hidden layer from ``rng``, solve eq. 10 for ``c``.

    Parameters
    ----------
    z
        Standardised inputs, (n, f); finite.
    targets
        Standardised (zero-mean) targets, (n, t).
    n_hidden
        Hidden nodes l (the paper: 55).
    c
        Regularisation coefficient C of eq. 9-10.
    rng
        Source of the random hidden layer (same seed, same weights).
    activation
        ``"sigmoid"`` (default) or ``"tanh"``.

    Raises
    ------
    UsageError
        On non-finite inputs, mismatched shapes, or bad C / size.
    """
    z = _check_matrix("features", z)
    targets = _check_matrix("targets", targets)
    weights, biases = random_hidden_layer(z.shape[1], n_hidden, rng)
    h = hidden_output(z, weights, biases, activation)
    beta = ridge_solve(h, targets, c)
    return ElmRegressor(weights, biases, beta, activation, float(c))
