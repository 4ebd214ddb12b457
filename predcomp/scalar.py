"""Scalar helpers for the per-step hot path: look-ups on sampled curves, angle wrapping.

`numpy.interp` and `numpy.searchsorted` on one scalar spend most of their time in their
Python wrappers (argument conversion, dtype dispatch): a few microseconds each, a dozen
times per step. These call the same compiled routines directly, so their results are
numpy's bit for bit; inputs must be 1-d float64 arrays (the paths' samples are).
"""

from __future__ import annotations

import math

import numpy as np

try:  # numpy >= 2: the routine numpy.interp calls for real input
    from numpy._core.multiarray import interp as _compiled_interp
except ImportError:  # pragma: no cover - older numpy
    _compiled_interp = np.interp


def interp_at(x: float, xp: np.ndarray, fp: np.ndarray) -> float:
    """``float(numpy.interp(x, xp, fp))`` for a scalar ``x`` and float64 ``xp``, ``fp``."""
    return float(_compiled_interp(x, xp, fp))


def interp_many(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """``numpy.interp(x, xp, fp)`` for float64 arrays."""
    return _compiled_interp(x, xp, fp)


def index_at(xp: np.ndarray, x: float) -> int:
    """``int(numpy.searchsorted(xp, x))`` (side ``"left"``)."""
    return int(xp.searchsorted(x))


def wrap_angle_rad(angle: float) -> float:
    """``angle`` wrapped to [-pi, pi), rad (Python floats: no numpy call)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
