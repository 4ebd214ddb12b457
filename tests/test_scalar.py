"""The hot path's scalar look-ups give numpy's results bit for bit."""

import numpy as np
import pytest

from predcomp.scalar import index_at, interp_at, interp_many


@pytest.fixture(scope="module")
def curve():
    rng = np.random.default_rng(3)
    xp = np.cumsum(rng.uniform(0.1, 2.0, 500))
    return xp, np.sin(xp) * 40.0 + rng.normal(0.0, 1.0, xp.size)


def test_interp_and_index_equal_numpy(curve):
    xp, fp = curve
    rng = np.random.default_rng(4)
    # inside, outside both ends, and exactly on samples
    xs = np.concatenate([rng.uniform(xp[0] - 5.0, xp[-1] + 5.0, 2000), xp[::7], [xp[0], xp[-1]]])
    for x in xs.tolist():
        got, want = interp_at(x, xp, fp), float(np.interp(x, xp, fp))
        assert got == want and type(got) is float
        assert index_at(xp, x) == int(np.searchsorted(xp, x))
    assert np.array_equal(interp_many(xs, xp, fp), np.interp(xs, xp, fp))


def test_interp_at_of_a_nan_is_nan(curve):
    xp, fp = curve
    assert np.isnan(interp_at(float("nan"), xp, fp))
