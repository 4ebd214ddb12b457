"""ELM, BP and ridge estimators and the model file: determinism, fits, robustness, round trip."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from predcomp.errors import UsageError
from predcomp.learning.elm import (
    Standardiser,
    fit_elm,
    hidden_output,
    random_hidden_layer,
    ridge_path,
    ridge_solve,
)
from predcomp.learning.estimators import (
    BpSettings,
    fit_bp,
    fit_linear,
    load_estimators,
    load_model,
    make_model,
    save_model,
)
from predcomp.learning.features import FEATURE_SETS, TARGETS


def smooth_data(n, rng):
    x = rng.uniform(-2.0, 2.0, size=(n, 2))
    y = np.c_[np.sin(x[:, 0]) + 0.5 * x[:, 1] ** 2, np.cos(x[:, 1]) * x[:, 0]]
    return x, y


def r2(y, p):
    return 1.0 - np.sum((y - p) ** 2, axis=0) / np.sum((y - y.mean(axis=0)) ** 2, axis=0)


def test_same_seed_same_weights_other_seed_other_weights():
    a = random_hidden_layer(8, 55, np.random.default_rng(3))
    b = random_hidden_layer(8, 55, np.random.default_rng(3))
    c = random_hidden_layer(8, 55, np.random.default_rng(4))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    x, y = smooth_data(200, np.random.default_rng(0))
    m1 = fit_elm(x, y, 40, 1e3, np.random.default_rng(9))
    m2 = fit_elm(x, y, 40, 1e3, np.random.default_rng(9))
    assert np.array_equal(m1.output_weights, m2.output_weights)


def test_elm_fits_a_known_smooth_function():
    rng = np.random.default_rng(1)
    x, y = smooth_data(1250, rng)  # the paper's sample count
    xt, yt = smooth_data(250, rng)
    xs = Standardiser.fit(x)
    m = fit_elm(xs.transform(x), y - y.mean(0), 100, 1e4, np.random.default_rng(2))
    pred = m.predict(xs.transform(xt)) + y.mean(0)
    assert np.all(r2(yt, pred) > 0.99)


def test_ridge_path_is_eq_10_and_c_regularises():
    rng = np.random.default_rng(5)
    h = hidden_output(rng.normal(size=(300, 4)), *random_hidden_layer(4, 20, rng))
    l = rng.normal(size=(300, 2))
    for c, beta in zip((0.1, 10.0, 1e4), ridge_path(h, l, (0.1, 10.0, 1e4))):
        direct = np.linalg.solve(np.eye(20) / c + h.T @ h, h.T @ l)  # paper eq. (10) as written
        assert np.allclose(beta, direct, rtol=1e-6, atol=1e-9)
    small, large = ridge_path(h, l, (1e-3, 1e3))
    assert np.linalg.norm(small) < np.linalg.norm(large)


def test_ridge_solve_equals_the_svd_path_both_ways():
    """The one-C solve (Cholesky of eq. 10, or the SVD past the condition bound) against
    the SVD path, from a well-conditioned C to one that takes the SVD branch."""
    rng = np.random.default_rng(8)
    h = hidden_output(rng.normal(size=(400, 5)), *random_hidden_layer(5, 30, rng))
    l = rng.normal(size=(400, 3))
    for c in (0.1, 10.0, 1e4, 1e9):  # 1e9: 1 + C trace(H'H) > 1e10, the SVD branch
        (want,) = ridge_path(h, l, (c,))
        assert np.allclose(ridge_solve(h, l, c), want, rtol=1e-6, atol=1e-8 * np.abs(want).max())
    with pytest.raises(UsageError, match="C must be"):
        ridge_solve(h, l, 0.0)


def test_duplicate_rows_and_collinear_nodes_do_not_break_the_solve():
    rng = np.random.default_rng(6)
    x, y = smooth_data(50, rng)
    x_dup, y_dup = np.repeat(x, 20, axis=0), np.repeat(y, 20, axis=0)  # rank 50 < 200 hidden
    m = fit_elm(x_dup, y_dup, 200, 1e8, np.random.default_rng(0))
    assert np.all(np.isfinite(m.output_weights))
    assert np.all(r2(y, m.predict(x)) > 0.9)
    h = np.ones((10, 3))  # identical hidden columns: H'H singular
    (beta,) = ridge_path(h, np.arange(10.0)[:, None], (1e6,))
    assert np.all(np.isfinite(beta)) and np.allclose(beta[0], beta[1])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_features_raise(bad):
    x, y = smooth_data(30, np.random.default_rng(0))
    x[7, 1] = bad
    with pytest.raises(UsageError, match="non-finite.*row 7"):
        fit_elm(x, y, 10, 1.0, np.random.default_rng(0))
    with pytest.raises(UsageError, match="non-finite"):
        fit_linear(x, y, 1.0)


def test_bad_c_raises():
    with pytest.raises(UsageError, match="C must be"):
        ridge_path(np.ones((3, 2)), np.ones((3, 1)), (0.0,))


@settings(max_examples=20, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(1e-3, 1e3))
def test_standardiser_round_trip(shift, scale):
    x = np.random.default_rng(0).normal(size=(20, 3)) * scale + shift
    s = Standardiser.fit(x)
    z = s.transform(x)
    assert np.allclose(z.mean(0), 0, atol=1e-9) and np.allclose(z.std(0), 1, rtol=1e-9)
    assert np.allclose(s.inverse(z), x, rtol=1e-12, atol=1e-9 * scale)


def test_linear_ridge_matches_normal_equations():
    rng = np.random.default_rng(2)
    z = rng.normal(size=(100, 3))
    y = z @ np.array([[1.0], [-2.0], [0.5]]) + 3.0 + 0.01 * rng.normal(size=(100, 1))
    m = fit_linear(z, y, 5.0)
    zc, yc = z - z.mean(0), y - y.mean(0)
    w = np.linalg.solve(zc.T @ zc + 5.0 * np.eye(3), zc.T @ yc)  # ridge normal equations
    assert np.allclose(m.weights, w) and np.allclose(m.predict(z).mean(), y.mean())


def test_bp_learns_and_stops_early():
    rng = np.random.default_rng(3)
    x, y = smooth_data(600, rng)
    xv, yv = smooth_data(200, rng)
    xs, ys = Standardiser.fit(x), Standardiser.fit(y)
    m = fit_bp(xs.transform(x), ys.transform(y), xs.transform(xv), ys.transform(yv), 30,
               np.random.default_rng(0), BpSettings(learning_rate=1e-2, max_epochs=150, patience_epochs=10))
    pred = ys.inverse(m.predict(xs.transform(xv)))
    assert np.all(r2(yv, pred) > 0.9)
    assert 1 <= m.epochs <= 150


def fitted_models(feature_set="paper"):
    rng = np.random.default_rng(4)
    names = FEATURE_SETS[feature_set]
    x = rng.normal(size=(300, len(names)))
    y = np.c_[np.tanh(x[:, :len(TARGETS)])] * 1e-3
    xs, ys = Standardiser.fit(x), Standardiser.fit(y)
    z, t = xs.transform(x), ys.transform(y)
    regs = {"elm": fit_elm(z, t, 30, 100.0, np.random.default_rng(1)),
            "bp": fit_bp(z, t, z, t, 10, np.random.default_rng(1), BpSettings(max_epochs=3)),
            "linear": fit_linear(z, t, 1.0)}
    return x, {k: make_model(k, feature_set, names, TARGETS, xs, ys, r, x, {"seed": 1}) for k, r in regs.items()}


def test_save_load_round_trip_gives_identical_predictions(tmp_path):
    x, models = fitted_models()
    for kind, model in models.items():
        path = save_model(tmp_path / f"{kind}.npz", model)
        back = load_model(path, "paper")
        assert back.kind == kind and back.feature_names == model.feature_names
        assert back.meta["seed"] == 1
        assert np.array_equal(back.predict(x), model.predict(x))
        y1, ex1 = model.predict_one(x[3])
        assert np.allclose(y1, model.predict(x[3:4])[0], rtol=1e-12, atol=0)
        assert ex1 == 0.0  # a training row lies inside the envelope
    assert set(load_estimators([tmp_path / "elm.npz", tmp_path / "bp.npz"])) == {"elm", "bp"}


def test_model_file_errors_are_usage_errors(tmp_path):
    _, models = fitted_models("invariant")
    path = save_model(tmp_path / "m.npz", models["elm"])
    with pytest.raises(UsageError, match="feature set 'invariant'.*asks for 'paper'"):
        load_model(path, "paper")
    with pytest.raises(UsageError, match="not found"):
        load_model(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(UsageError, match="not a predcomp model"):
        load_model(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(2))
    with pytest.raises(UsageError, match="not a predcomp model"):
        load_model(tmp_path / "other.npz")
    with pytest.raises(UsageError, match="two elm models"):
        load_estimators([path, path])


def test_predict_checks_width_and_finiteness():
    x, models = fitted_models()
    with pytest.raises(UsageError, match="expects 8 features"):
        models["elm"].predict(x[:, :3])
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(UsageError, match="non-finite"):
        models["elm"].predict(bad)
