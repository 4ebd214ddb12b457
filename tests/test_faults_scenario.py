"""Bad input (issue 8): the malformed scenario corpus through `run` and `batch`, files that
are not text or not files, and hypothesis fuzzing of the scenario and model loaders.

Every broken file gives exit 2, one line per problem naming the file and the key, no
traceback, and nothing written to the output folder. The loaders raise only
`ScenarioError` / `UsageError`, whatever the input.

The model files in ``tests/scenarios_broken/models/`` are regenerated with
``.venv/bin/python tests/test_faults_scenario.py --regenerate``.
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from predcomp.cli import main
from predcomp.errors import ScenarioError, UsageError
from predcomp.learning.estimators import load_model
from predcomp.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
BROKEN_DIR = REPO / "tests" / "scenarios_broken"
BROKEN = sorted(BROKEN_DIR.glob("*.toml"))
MODELS = BROKEN_DIR / "models"
SHIPPED = REPO / "scenarios" / "paper_dlc_half_75kmh.toml"


def expected_message(path: Path) -> str:
    first = path.read_text().splitlines()[:1]
    if first and first[0].startswith("# expect: "):
        return first[0].removeprefix("# expect: ")
    return "file is empty"


def _check_usage_failure(code: int, err: str, path: Path, expected: str) -> None:
    assert code == 2
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines, "no message"
    assert f"{path}: {expected}" in err
    # one line per problem, each naming the file first
    assert all(line.startswith(f"{path}: ") for line in lines), lines


def test_corpus_covers_the_issue_classes():
    names = {p.stem for p in BROKEN}
    assert len(BROKEN) >= 20
    for needed in ("syntax_error", "unknown_key_hint", "wrong_type", "negative_speed", "missing_net",
                   "route_not_connected", "start_beyond_edge", "dlc_longer_than_road",
                   "contradictory_traffic", "model_wrong_feature_set", "empty", "net_is_directory",
                   "model_file_is_directory"):
        assert needed in names


@pytest.mark.parametrize("command", ["run", "batch"])
@pytest.mark.parametrize("path", BROKEN, ids=lambda p: p.stem)
def test_broken_file_exits_2_and_writes_nothing(path, command, tmp_path, capsys):
    out = tmp_path / "out"
    code = main([command, str(path), "--out", str(out), "--no-progress"][:4 if command == "run" else 5])
    _check_usage_failure(code, capsys.readouterr().err, path, expected_message(path))
    assert not out.exists()


def test_existing_output_folder_is_left_untouched(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    bad = BROKEN_DIR / "negative_speed.toml"
    assert main(["run", str(bad), "--out", str(out)]) == 2
    assert main(["batch", str(bad), "--out", str(out), "--no-progress"]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    capsys.readouterr()


def test_one_bad_file_among_good_ones_runs_nothing(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text(SHIPPED.read_text().replace('net = "', f'net = "{REPO}/'))
    bad = BROKEN_DIR / "unknown_edge.toml"
    out = tmp_path / "out"
    assert main(["run", str(good), str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and str(good) not in err
    assert not out.exists()


@pytest.mark.parametrize("content", [b"# expect nothing\n\xff\xfe\x00r\x00o\x00a\x00d\n", b"\x00" * 64,
                                     b"PK\x03\x04" + bytes(range(256))],
                         ids=["not_utf8", "nul_bytes", "binary"])
def test_non_text_file_is_a_one_line_usage_error(content, tmp_path, capsys):
    path = tmp_path / "bin.toml"
    path.write_bytes(content)
    code = main(["validate", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and err.startswith(f"{path}: ")


def test_directory_given_as_the_scenario_file(tmp_path, capsys):
    folder = tmp_path / "looks_like.toml"
    folder.mkdir()
    with pytest.raises(ScenarioError, match="is a directory"):
        load_scenario(folder)
    out = tmp_path / "out"
    assert main(["run", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{folder}: ") and "Traceback" not in err
    assert not out.exists()


# ---------------------------------------------------------------- scenario loader fuzzing

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _toml(doc: dict) -> str:
    lines = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in doc.items()]
    return "\n".join(lines) + "\n"


def _base_doc() -> dict:
    doc = tomllib.loads(SHIPPED.read_text())
    doc["net"] = str(REPO / doc["net"])
    doc.setdefault("traffic", {})["context"] = "none"
    return doc


BASE_DOC = _base_doc()
KEYS = [(top, None) for top in BASE_DOC if not isinstance(BASE_DOC[top], dict)] + [
    (top, sub) for top, table in BASE_DOC.items() if isinstance(table, dict) for sub in table] + [
    ("estimator", "model_file"), ("estimator", "features"), ("sweep", "ego.speed_mps"),
    ("traffic", "events"), ("traffic", "density_vphpl"), ("ego", "take_over"), ("sumocfg", None),
    ("reference", "amplitude_scale"), ("compensator", "kind"), ("mpc", "frame")]

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from(["", "approach", "main", "left", "dry", "ice", "paper", "p", "lane_change",
                     "double_lane_change", str(MODELS / "invariant_elm.npz"), str(REPO), "x" * 300]))
values = st.recursive(scalars.filter(lambda v: v is not None),
                      lambda inner: st.one_of(st.lists(inner, max_size=3),
                                              st.dictionaries(st.sampled_from(["kind", "gap_m", "a", "onset_s"]),
                                                              inner, max_size=3)),
                      max_leaves=6)


@st.composite
def mutated_documents(draw) -> dict:
    doc = json.loads(json.dumps(BASE_DOC))
    for _ in range(draw(st.integers(1, 4))):
        top, sub = draw(st.sampled_from(KEYS))
        value = draw(st.one_of(st.none(), values))  # None: delete the key
        if sub is None:
            if value is None:
                doc.pop(top, None)
            else:
                doc[top] = value
        else:
            table = doc.get(top)
            if not isinstance(table, dict):
                table = doc[top] = {}
            if value is None:
                table.pop(sub, None)
            else:
                table[sub] = value
    return doc


def _load_must_not_crash(path: Path) -> None:
    try:
        load_scenario(path)
    except ScenarioError as exc:
        assert exc.problems and all(p.startswith(f"{path}: ") for p in exc.problems)


FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                        HealthCheck.too_slow])


@FUZZ
@given(doc=mutated_documents())
def test_fuzz_mutated_scenarios_give_only_scenario_errors(doc, tmp_path):
    path = tmp_path / "fuzz.toml"
    path.write_text(_toml(doc), encoding="utf-8")
    _load_must_not_crash(path)


@FUZZ
@given(text=st.one_of(st.text(max_size=200),
                      st.lists(st.sampled_from(['road_type = "other"', "[ego]", "[mpc]", "[[traffic.events]]",
                                                'net = "x"', "speed_mps = 1e400", "a.b.c = 1", "[sweep]",
                                                '"ego.speed_mps" = [1, 2]', "route = []", "= 3", "[",
                                                "duration_s = 0x10", "seed = -1"]),
                               max_size=8).map("\n".join)))
@example(text="[ego]\n[ego]\n")
@example(text='road_type = "other"\n[sweep]\n"" = [1]\n')
def test_fuzz_text_gives_only_scenario_errors(text, tmp_path):
    path = tmp_path / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    _load_must_not_crash(path)


@FUZZ
@given(data=st.binary(max_size=300))
def test_fuzz_bytes_give_only_scenario_errors(data, tmp_path):
    path = tmp_path / "fuzz.toml"
    path.write_bytes(data)
    _load_must_not_crash(path)


# ---------------------------------------------------------------- model loader fuzzing

def _valid_model_arrays() -> dict:
    with np.load(MODELS / "invariant_elm.npz", allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


VALID = _valid_model_arrays()
VALID_HEADER = json.loads(str(VALID["header"]))


def _load_model_must_not_crash(path: Path) -> None:
    try:
        load_model(path)
    except UsageError as exc:
        assert str(exc)


def _write_npz(path: Path, arrays: dict) -> None:
    with path.open("wb") as fh:
        np.savez(fh, **arrays)


def test_the_valid_model_file_loads():
    assert load_model(MODELS / "invariant_elm.npz").feature_set == "invariant"


@FUZZ
@given(data=st.binary(max_size=400), prefix=st.sampled_from([b"", b"PK\x03\x04", b"\x93NUMPY"]))
@example(data=b"", prefix=b"")
def test_fuzz_model_bytes_give_only_usage_errors(data, prefix, tmp_path):
    path = tmp_path / "m.npz"
    path.write_bytes(prefix + data)
    _load_model_must_not_crash(path)


@FUZZ
@example(cut=0)
@given(cut=st.integers(0, (MODELS / "invariant_elm.npz").stat().st_size - 1))
def test_fuzz_truncated_model_files_give_only_usage_errors(cut, tmp_path):
    path = tmp_path / "m.npz"
    path.write_bytes((MODELS / "invariant_elm.npz").read_bytes()[:cut])
    _load_model_must_not_crash(path)


header_values = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                          st.text(max_size=8), st.lists(st.text(max_size=6), max_size=3),
                          st.sampled_from(["elm", "bp", "linear", "paper", "invariant", "predcomp-estimator"]))


@st.composite
def mutated_models(draw) -> dict:
    arrays = dict(VALID)
    header = dict(VALID_HEADER)
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.sampled_from(["header_key", "drop_array", "reshape_array", "header_json"]))
        if what == "header_key":
            key = draw(st.sampled_from(sorted(header) + ["extra"]))
            value = draw(st.one_of(st.just("<delete>"), header_values))
            if value == "<delete>":
                header.pop(key, None)
            else:
                header[key] = value
        elif what == "drop_array":
            arrays.pop(draw(st.sampled_from(sorted(k for k in arrays if k != "header"))), None)
        elif what == "reshape_array":
            key = draw(st.sampled_from(sorted(k for k in arrays if k != "header")))
            arrays[key] = np.zeros(draw(st.sampled_from([(0,), (3,), (2, 2), (1, 1, 1)])))
        else:
            arrays["header"] = np.array(draw(st.sampled_from(["[]", "3", "null", "{", '"x"'])))
            return arrays
    arrays["header"] = np.array(json.dumps(header))
    return arrays


@FUZZ
@given(arrays=mutated_models())
@example(arrays={**VALID, "header": np.array("[]")})
def test_fuzz_mutated_model_files_give_only_usage_errors(arrays, tmp_path):
    path = tmp_path / "m.npz"
    _write_npz(path, arrays)
    _load_model_must_not_crash(path)


def test_scenario_naming_an_empty_model_file_is_a_usage_error(tmp_path, capsys):
    (tmp_path / "empty.npz").write_bytes(b"")
    path = tmp_path / "s.toml"
    path.write_text((BROKEN_DIR / "model_wrong_feature_set.toml").read_text()
                    .replace("models/invariant_elm.npz", str(tmp_path / "empty.npz"))
                    .replace('net = "', f'net = "{REPO}/'))
    assert main(["validate", str(path)]) == 2
    assert "estimator.model_file: " in capsys.readouterr().err


def _regenerate() -> None:
    from predcomp.learning.elm import Standardiser, fit_elm
    from predcomp.learning.estimators import make_model, save_model
    from predcomp.learning.features import FEATURE_SETS, TARGETS

    rng = np.random.default_rng(8)
    names = FEATURE_SETS["invariant"]
    x = rng.normal(size=(40, len(names)))
    y = np.tanh(x[:, :len(TARGETS)]) * 1e-3
    xs, ys = Standardiser.fit(x), Standardiser.fit(y)
    reg = fit_elm(xs.transform(x), ys.transform(y), 4, 10.0, np.random.default_rng(1))
    meta = {"seed": 8, "purpose": "tests/scenarios_broken (a model of the other feature set)"}
    save_model(MODELS / "invariant_elm.npz", make_model("elm", "invariant", names, TARGETS, xs, ys, reg, x, meta))
    (MODELS / "not_a_model.npz").write_text("this is not a model\n")
    with zipfile.ZipFile(MODELS / "invariant_elm.npz") as z:
        print("wrote", MODELS, z.namelist())


if __name__ == "__main__" and "--regenerate" in sys.argv:
    _regenerate()
