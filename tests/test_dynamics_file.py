"""The learned-dynamics residual's model file: bit-exact round trip, every bad file a UsageError,
`load_model` reading it, and ``predcomp run --controller mpc+elm-dynamics --model FILE``."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from predcomp.control.controllers import DYNAMICS_KIND
from predcomp.errors import UsageError
from predcomp.learning.dynamics import (
    DYNAMICS_FORMAT, INPUTS, DynamicsResidual, fit_dynamics_residual, load_dynamics, save_dynamics)
from predcomp.learning.estimators import load_estimators, load_model, role_of
from predcomp.scenario import load_scenario, model_feature_problems

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "scenarios" / "motorway_curve.toml"


def _synthetic(n: int = 300, seed: int = 1):
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(-0.03, 0.03, n), rng.uniform(-0.02, 0.02, n), rng.uniform(-0.05, 0.05, n)])
    y = np.column_stack([0.02 * np.tanh(50 * x[:, 0]) - 0.3 * x[:, 2], 0.01 * np.sin(80 * x[:, 1])])
    runs = np.array(["a", "b", "c", "a@dagger1"])[np.arange(n) % 4]
    return x, y, runs


@pytest.fixture(scope="module")
def model() -> DynamicsResidual:
    x, y, runs = _synthetic()
    fitted = fit_dynamics_residual(x, y, runs, hidden_grid=(20,), c_grid=(1.0, 100.0))
    # numpy values in meta, as a caller's summary may hold: written as JSON lists / numbers
    return dataclasses.replace(fitted, gain=0.75, meta={**fitted.meta, "note": np.float64(0.5),
                                                         "scores": np.array([1.0, 2.0])})


def _assert_identical(a: DynamicsResidual, b: DynamicsResidual) -> None:
    for f in dataclasses.fields(DynamicsResidual):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if f.name in ("inputs", "outputs"):
            for part in ("mean", "scale"):
                pa, pb = getattr(va, part), getattr(vb, part)
                assert pa.dtype == pb.dtype and pa.shape == pb.shape and pa.tobytes() == pb.tobytes(), f.name
        elif isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and va.shape == vb.shape and va.tobytes() == vb.tobytes(), f.name
        elif f.name != "meta":
            assert type(va) is type(vb) and va == vb, f.name


def test_the_file_round_trips_bit_exact(model, tmp_path):
    m = model
    path = save_dynamics(tmp_path / "elm-dynamics.npz", m)
    back = load_dynamics(path)
    _assert_identical(m, back)
    assert back.gain == 0.75
    assert back.meta == {**model.meta, "note": 0.5, "scores": [1.0, 2.0]}
    x = np.array([[0.005, -0.0025, 0.01], [-0.015, 0.01, -0.02]])
    assert back.predict(x).tobytes() == m.predict(x).tobytes()
    assert back.jacobian(x[0]).tobytes() == m.jacobian(x[0]).tobytes()
    header = json.loads(str(np.load(path, allow_pickle=False)["header"]))
    assert header["format"] == DYNAMICS_FORMAT and header["inputs"] == list(INPUTS)


def test_load_model_reads_it_as_the_dynamics_kind(model, tmp_path):
    path = save_dynamics(tmp_path / "elm-dynamics.npz", model)
    loaded = load_model(path)
    assert isinstance(loaded, DynamicsResidual)
    _assert_identical(model, loaded)
    assert loaded.kind == role_of(loaded) == DYNAMICS_KIND and loaded.feature_names == INPUTS
    assert set(load_estimators([path])) == {DYNAMICS_KIND}
    # no error-feature set: a scenario's [estimator] features does not apply to it
    assert isinstance(load_model(path, "paper"), DynamicsResidual)
    sc = load_scenario(SCENARIO)
    sc = dataclasses.replace(sc, estimator=dataclasses.replace(sc.estimator, features="paper"))
    assert model_feature_problems(sc, {str(path): loaded}) == []


def _rewrite(src: Path, dst: Path, *, header=None, drop=(), replace=None) -> Path:
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k not in drop}
    h = json.loads(str(arrays["header"]))
    h.update(header or {})
    arrays["header"] = np.array(json.dumps(h))
    arrays.update(replace or {})
    np.savez(dst, **arrays)
    return dst


def _bad_files(good: Path, tmp: Path) -> dict[str, tuple[Path, str]]:
    """Bad file name -> (path, what its message says)."""
    empty = tmp / "empty.npz"
    empty.write_bytes(b"")
    truncated = tmp / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    foreign = tmp / "foreign.npz"
    np.savez(foreign, a=np.zeros(3))
    text = tmp / "text.npz"
    text.write_text("not an archive\n")
    pickled = tmp / "pickled.npz"
    np.savez(pickled, header=np.array([{"format": DYNAMICS_FORMAT}], dtype=object))
    zipped = tmp / "zipped.npz"
    with zipfile.ZipFile(zipped, "w") as z:
        z.writestr("header.npy", b"garbage")
    l = json.loads(str(np.load(good)["header"]))["n_hidden"]
    return {
        "missing": (tmp / "absent.npz", "not found"),
        "empty": (empty, "not a predcomp"),
        "truncated": (truncated, "not a predcomp"),
        "text": (text, "not a predcomp"),
        "zip of garbage": (zipped, "not a predcomp"),
        "pickled header": (pickled, "not a predcomp"),
        "foreign npz": (foreign, "not a predcomp"),
        "wrong format": (_rewrite(good, tmp / "format.npz", header={"format": "something-else"}), "not a predcomp"),
        "wrong version": (_rewrite(good, tmp / "version.npz", header={"format_version": 99}), "version 99"),
        "wrong inputs": (_rewrite(good, tmp / "inputs.npz", header={"inputs": ["vx_mps", "vy_mps", "x", "y"]}),
                         "inputs"),
        "wrong targets": (_rewrite(good, tmp / "targets.npz", header={"targets": ["a"]}), "targets"),
        "missing array": (_rewrite(good, tmp / "noarray.npz", drop=("beta",)), "beta"),
        "wrong shape": (_rewrite(good, tmp / "shape.npz", replace={"weights": np.zeros((l, len(INPUTS) + 1))}), "weights"),
        "n_hidden off": (_rewrite(good, tmp / "nhidden.npz", header={"n_hidden": l + 1}), "n_hidden"),
        "integer array": (_rewrite(good, tmp / "int.npz", replace={"biases": np.zeros(l, dtype=int)}), "biases"),
        "non-finite": (_rewrite(good, tmp / "nan.npz", replace={"noise_var": np.array([np.nan, 1.0])}), "noise_var"),
        "bad gain": (_rewrite(good, tmp / "gain.npz", header={"gain": "high"}), "gain"),
        "bad n_hidden": (_rewrite(good, tmp / "nh.npz", header={"n_hidden": 2.5}), "n_hidden"),
        "bad c": (_rewrite(good, tmp / "c.npz", header={"c": -1.0}), "c must be"),
        "bad meta": (_rewrite(good, tmp / "meta.npz", header={"meta": [1, 2]}), "meta"),
    }


def test_every_bad_file_is_a_usage_error_naming_it(model, tmp_path):
    good = save_dynamics(tmp_path / "good.npz", model)
    for name, (path, says) in _bad_files(good, tmp_path).items():
        for load in (load_dynamics, load_model):
            with pytest.raises(UsageError) as info:
                load(path)
            assert str(path) in str(info.value), (name, load.__name__, str(info.value))
            assert says in str(info.value), (name, load.__name__, str(info.value))


def test_an_estimator_file_is_not_a_dynamics_file(tmp_path):
    from predcomp.learning.elm import Standardiser
    from predcomp.learning.estimators import LinearRegressor, make_model, save_model
    from predcomp.learning.features import FEATURE_SETS, TARGETS

    names = FEATURE_SETS["invariant"]
    x = np.random.default_rng(0).normal(size=(10, len(names)))
    est = make_model("linear", "invariant", names, TARGETS[:1], Standardiser.fit(x),
                     Standardiser(np.zeros(1), np.ones(1)), LinearRegressor(np.zeros((len(names), 1)), np.zeros(1), 1.0),
                     x, {})
    path = save_model(tmp_path / "linear.npz", est)
    with pytest.raises(UsageError, match="not a predcomp dynamics model file.*predcomp-estimator"):
        load_dynamics(path)


def test_save_refuses_a_missing_folder(model, tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        save_dynamics(tmp_path / "no" / "such" / "m.npz", model)


def test_a_scenario_model_file_feeds_the_stack(model, tmp_path):
    """``[estimator] model_file`` takes the dynamics file (its ``features`` does not apply to it)."""
    from predcomp.control.controllers import LtvStack
    from predcomp.sim.driver import make_controller_stack

    save_dynamics(tmp_path / "elm-dynamics.npz", model)
    text = SCENARIO.read_text(encoding="utf-8")
    net = (REPO / "sumo_nets" / "motorway_curve" / "motorway_curve.net.xml").as_posix()
    text = text.replace('net = "sumo_nets/motorway_curve/motorway_curve.net.xml"', f'net = "{net}"')
    scenario = tmp_path / "curve.toml"
    scenario.write_text(text + '\n[estimator]\nmodel_file = "elm-dynamics.npz"\nfeatures = "paper"\n',
                        encoding="utf-8")
    stack, _, _ = make_controller_stack(load_scenario(scenario), "mpc+elm-dynamics")
    assert isinstance(stack, LtvStack) and stack.name == "mpc+elm-dynamics"


def test_batch_gives_the_file_to_the_dynamics_stack_only(model, tmp_path):
    from predcomp.experiments.batch_plan import plan_batch

    path = str(save_dynamics(tmp_path / "elm-dynamics.npz", model).resolve())
    plan = plan_batch([SCENARIO], controllers=["mpc,mpc+elm-dynamics"], contexts=["free"], models=[path])
    assert {r.controller: r.model_files for r in plan.runs} == {"mpc": (), "mpc+elm-dynamics": (path,)}
    with pytest.raises(UsageError, match="needs a trained elm-dynamics model.*elm-dynamics.npz"):
        plan_batch([SCENARIO], controllers=["mpc+elm-dynamics"], contexts=["free"])


def test_the_stack_without_a_model_says_where_one_comes_from():
    from predcomp.sim.driver import make_controller_stack

    with pytest.raises(UsageError, match="elm-dynamics.npz"):
        make_controller_stack(load_scenario(SCENARIO), "mpc+elm-dynamics")


@pytest.mark.sumo
@pytest.mark.slow
def test_run_drives_the_stack_from_the_file(model, tmp_path):
    from predcomp.cli import main

    path = save_dynamics(tmp_path / "elm-dynamics.npz", dataclasses.replace(model, gain=0.5))
    out = tmp_path / "run"
    assert main(["run", str(SCENARIO), "--controller", "mpc+elm-dynamics", "--model", str(path),
                 "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["controller"] == "mpc+elm-dynamics"
    assert (out / "trace.csv").is_file()
