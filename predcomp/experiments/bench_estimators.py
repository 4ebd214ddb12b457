"""`predcomp bench`'s estimator cost: ELM and BP (scikit-learn's MLPRegressor) training
time and held-out error on the same rows of real training data, and one ELM prediction.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from predcomp.experiments.bench_loop import shipped


def training_rows(n: int, seed: int = 0):
    """``n`` rows (drawn without replacement) of real training data: the MPC's predictive
    error on four training scenarios (DLCs and constant turns), paper features; returns
    (x, y, feature names, target names)."""
    from predcomp.experiments.runs import collect
    from predcomp.learning.training import dataset

    names = ("train_dlc_60kmh", "train_turn_54kmh", "train_dlc_67kmh", "train_turn_40kmh")
    table, _ = collect([shipped(f"training/{name}") for name in names])
    data = dataset(table, "paper")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(data.x), size=min(n, len(data.x)), replace=False)
    return data.x[pick], data.y[pick], data.feature_names, data.target_names


#: ELM sizes the estimator benchmark chooses from on validation rows, and its regularisation.
ELM_SIZES = (55, 100, 200, 400)
ELM_C = 1e3


def estimator_cost(n_samples: int = 1250, hidden_nodes: int = 55, bp_max_epochs: int = 1500,
                   seed: int = 0, repeats: int = 5) -> dict[str, Any]:
    """ELM (eq. 10, best of ``repeats``) and BP (scikit-learn's MLPRegressor with
    ``hidden_nodes``, early-stopped Adam, once) training time on the same rows, their lateral
    test RMSE on the same held-out 20 % (the paper's 1250 / 250), and one ELM prediction.

    The last fifth of the training rows is the validation set of both: BP's early
    stopping, and the ELM's size (`ELM_SIZES`, chosen by validation RMSE, then refitted on
    all training rows). The test rows are used for nothing else."""
    from predcomp.learning.elm import Standardiser, fit_elm
    from predcomp.learning.estimators import BpSettings, fit_bp, make_model

    x, y, names, targets = training_rows(n_samples, seed)
    n_val = max(1, len(x) // 5)
    xs, ys = Standardiser.fit(x[n_val:]), Standardiser.fit(y[n_val:])
    z, t = xs.transform(x), ys.transform(y)
    zte, tte = z[:n_val], t[:n_val]  # the test rows
    ztr, ttr = z[n_val:], t[n_val:]
    n_es = max(1, len(ztr) // 5)  # BP's early-stopping rows, out of its training rows
    zva, tva = ztr[-n_es:], ttr[-n_es:]
    def val_mse(n_hidden: int) -> float:
        fit = fit_elm(ztr[:-n_es], ttr[:-n_es], n_hidden, ELM_C, np.random.default_rng([seed, 0]))
        return float(np.mean((fit.predict(zva) - tva) ** 2))
    elm_nodes = min(ELM_SIZES, key=val_mse)
    elm_s = []
    reg = None
    for r in range(repeats):
        t0 = time.perf_counter()
        reg = fit_elm(ztr, ttr, elm_nodes, ELM_C, np.random.default_rng([seed, r]))
        elm_s.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    bp = fit_bp(ztr[:-n_es], ttr[:-n_es], zva, tva, hidden_nodes, np.random.default_rng([seed, 2]),
                BpSettings(max_epochs=bp_max_epochs))
    bp_s = time.perf_counter() - t0
    lat = targets.index("pred_err_lat_m") if "pred_err_lat_m" in targets else 0

    def test_rmse_mm(pred: np.ndarray) -> float:
        err = ys.inverse(pred)[:, lat] - ys.inverse(tte)[:, lat]
        return float(np.sqrt(np.mean(err**2)) * 1e3)
    model = make_model("elm", "paper", names, targets, xs, ys, reg, x[n_val:], {})
    row = x[0].copy()
    model.predict_one(row)
    n_pred = 2000
    t0 = time.perf_counter()
    for _ in range(n_pred):
        model.predict_one(row)
    predict_s = (time.perf_counter() - t0) / n_pred
    return {"samples": int(len(x)), "held_out": int(n_val), "hidden_nodes": hidden_nodes, "elm_hidden_nodes": elm_nodes,
            "elm_train_ms": min(elm_s) * 1e3, "sklearn_mlp_train_ms": bp_s * 1e3, "bp_epochs": int(bp.epochs),
            "elm_test_rmse_mm": test_rmse_mm(reg.predict(zte)), "sklearn_mlp_test_rmse_mm": test_rmse_mm(bp.predict(zte)),
            "elm_predict_us": predict_s * 1e6}


__all__ = ["ELM_SIZES", "estimator_cost", "training_rows"]
