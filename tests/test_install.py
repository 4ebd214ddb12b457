"""predcomp without a checkout: the wheel carries the shipped scenarios and nets, and an
installed predcomp runs a scenario from a folder outside the repository.

The install test builds the wheel (`pip wheel --no-deps`, setuptools from pip's configured
index in the build's isolated environment), installs it with ``--no-deps --no-index`` into a
fresh virtual environment whose dependencies come from this interpreter's site-packages
(a ``.pth`` file: fast and offline; the editable predcomp there is not picked up, as a
``.pth`` inside an added folder is not processed), and runs it from a temporary folder.
"""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from predcomp.files import atomic_file, current_umask

REPO = Path(__file__).resolve().parents[1]


def test_pyproject_lists_every_package_folder():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "predcomp").rglob("__init__.py")}
    assert found <= listed, f"add to pyproject.toml [tool.setuptools] packages: {sorted(found - listed)}"
    assert listed - found == {"predcomp.data.scenarios", "predcomp.data.sumo_nets"}


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_atomic_files_get_the_umask_mode(tmp_path, mask, mode):
    from predcomp.experiments.results import write_run
    from predcomp.learning.estimators import save_model
    from test_compensator import constant_model

    old = os.umask(mask)
    try:
        assert current_umask() == mask
        import pandas as pd

        write_run(tmp_path / "run", pd.DataFrame({"time_s": [0.0]}), {"status": "completed"})
        save_model(tmp_path / "m.npz", constant_model(0.0))
        with atomic_file(tmp_path / "b.bin", "wb") as fh:
            fh.write(b"x")
    finally:
        os.umask(old)
    for f in (tmp_path / "run" / "trace.csv", tmp_path / "run" / "metrics.json", tmp_path / "m.npz",
              tmp_path / "b.bin"):
        assert f.stat().st_mode & 0o777 == mode, f
    assert sorted(p.name for p in tmp_path.rglob(".*")) == []  # no temporary file left


def test_a_failed_atomic_write_leaves_the_old_file(tmp_path):
    target = tmp_path / "x.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(target) as fh:
            fh.write("new, half")
            raise RuntimeError("disk full")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["x.csv"]


@pytest.mark.sumo
@pytest.mark.slow
def test_the_wheel_runs_a_shipped_scenario_outside_the_repository(tmp_path):
    import shutil

    source = tmp_path / "source"  # a copy: the build leaves build/ and *.egg-info beside its sources
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    for name in ("predcomp", "scenarios", "sumo_nets"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(source)],
                   check=True, capture_output=True, timeout=600)
    [wheel] = wheels.glob("predcomp-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    (Path(purelib) / "host_site_packages.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
                   check=True, capture_output=True, timeout=300)
    work = tmp_path / "work"  # outside the repository, no pyproject.toml above it
    work.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)

    def predcomp(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(venv / "bin" / "predcomp"), *args], cwd=work, env=env, capture_output=True,
                              text=True, timeout=600)

    where = subprocess.run([str(py), "-c", "import predcomp, predcomp.experiments.reproduce as r; "
                            "print(predcomp.__file__); print(r.TRAINING_DIR)"],
                           cwd=work, env=env, check=True, capture_output=True, text=True).stdout.split()
    assert all(Path(p).is_relative_to(venv) for p in where), where  # the wheel, not the checkout
    assert Path(where[1]).is_dir()
    # a shipped scenario copied on its own finds its net among the installed files
    (work / "alone.toml").write_text((REPO / "scenarios" / "rural_sbend.toml").read_text())
    assert predcomp("validate", "alone.toml").returncode == 0
    init = predcomp("init", ".")
    assert init.returncode == 0, init.stderr
    ok = predcomp("validate", "scenarios/")
    assert ok.returncode == 0, ok.stderr
    shipped = [p for p in (REPO / "scenarios").rglob("*.toml") if "vehicles" not in p.parts]
    assert f"{len(shipped)} scenario file(s) valid" in ok.stdout
    short = work / "scenarios" / "rural_sbend.toml"
    short.write_text(short.read_text().replace("duration_s = 40.0", "duration_s = 3.0"))
    run = predcomp("run", "scenarios/rural_sbend.toml", "--out", "out")
    assert run.returncode == 0, run.stderr
    m = json.loads((work / "out" / "metrics.json").read_text())
    assert m["status"] == "completed" and m["rms_lat_err_m"] < 0.1
    assert predcomp("init", ".").returncode == 2  # never over the user's copy without --force
