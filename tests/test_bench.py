"""`predcomp bench --quick`: every key of issue 8 is produced, finite and positive, and the
JSON carries the machine and versions. Never a timed assertion: the figures depend on the
machine and its load."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from predcomp.experiments.bench import TARGETS, format_table

pytestmark = pytest.mark.sumo

REPO = Path(__file__).resolve().parents[1]
KEYS = ("controller_step_p50_ms", "controller_step_p99_ms", "controller_step_p999_ms", "degraded_step_share",
        "solver_share", "cvxpy_rebuild_ratio",
        "plant_substep_us", "plant_sim_second_ms", "realtime_factor_free_flow", "realtime_factor_dense",
        "overhead_vs_bare_sumo_dense", "extra_step_ms_dense", "loop_overhead_ratio",
        "extra_step_ms_100_veh", "extra_step_ms_1000_veh", "extra_step_growth", "elm_train_ms", "sklearn_mlp_train_ms",
        "elm_vs_sklearn_mlp_train_ratio", "elm_test_rmse_mm", "sklearn_mlp_test_rmse_mm",
        "elm_predict_us", "batch_speedup_2_workers", "dynamics_step_p50_ms", "dynamics_step_p99_ms",
        "dynamics_step_p999_ms")

#: Differences of two timings (and their ratio): finite, but of no guaranteed sign in a quick run
#: on a loaded machine (seen: extra_step_ms_1000_veh -7.5 at a load average of 10).
DIFFERENCES = ("extra_step_ms_dense", "extra_step_ms_100_veh", "extra_step_ms_1000_veh", "extra_step_growth")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "predcomp", "bench", "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path_factory.getbasetemp(),
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return json.loads(out.read_text()), proc.stdout


def test_every_key_is_there_finite_and_positive(bench):
    result, _ = bench
    assert set(KEYS) == set(TARGETS)
    for key in KEYS:
        value = result[key]
        if key == "cvxpy_rebuild_ratio" and value is None:  # cvxpy not installed: a reason instead
            assert "cvxpy" in result["cvxpy_rebuild_ratio_reason"]
            continue
        if key in DIFFERENCES:  # our loop's time minus bare SUMO's: under load a quick run can go below 0
            assert isinstance(value, float) and math.isfinite(value), (key, value)
            continue
        if key == "degraded_step_share":  # a share, and 0 when no step hit the limit
            assert isinstance(value, float) and 0.0 <= value <= 1.0, value
            continue
        assert isinstance(value, float) and math.isfinite(value) and value > 0, (key, value)
    assert 0 < result["solver_share"] <= 1
    assert result["controller_step_p50_ms"] <= result["controller_step_p99_ms"] <= result["controller_step_p999_ms"]


def test_solver_comparison_is_side_by_side_in_the_details(bench):
    result, _ = bench
    cmp = result["details"]["mpc_solvers"]
    assert result["details"]["mpc"]["qp_solver"] == "daqp"
    for scenario in ("paper_dlc", "dlc_scale_0.5"):
        per = cmp[scenario]
        assert set(per) == {"daqp", "osqp"}
        for figures in per.values():
            assert 0 < figures["p50_ms"] <= figures["p99_ms"] <= figures["p999_ms"] <= figures["max_ms"]
            assert 0.0 <= figures["degraded_step_share"] <= 1.0 and figures["lateral_rms_m"] > 0
        assert per["osqp"]["lateral_diff_vs_daqp_rms_m"] >= 0.0


def test_machine_versions_and_settings_are_recorded(bench):
    result, _ = bench
    m = result["machine"]
    assert m["cpu_count"] >= 1 and m["python"] == ".".join(map(str, sys.version_info[:3]))
    for name in ("numpy", "osqp", "libsumo", "numba"):
        assert m["versions"][name]
    assert all(lib["num_threads"] == 1 for lib in m["blas_while_measuring"])  # BLAS pinned
    assert result["settings"]["mode"] == "quick"
    assert result["targets"]["cvxpy_rebuild_ratio"] == ">= 50"


def test_table_is_printed_with_every_key(bench):
    result, stdout = bench
    for key in KEYS:
        assert f"`{key}`" in stdout
    assert format_table(result).splitlines()[0] == "| key | value | target |"


def test_missing_cvxpy_is_a_null_with_a_reason(monkeypatch):
    from predcomp.experiments import bench_control

    monkeypatch.setitem(sys.modules, "cvxpy", None)  # import cvxpy now raises ImportError
    timing = bench_control.mpc_closed_loop(repeats=1, cvxpy_steps=2)
    assert timing.cvxpy_s.size == 0 and "not installed" in timing.cvxpy_note
    assert timing.total_s.size > 0 and (timing.total_s > 0).all()
    table = format_table({"cvxpy_rebuild_ratio": None, "cvxpy_rebuild_ratio_reason": timing.cvxpy_note})
    assert "n/a (cvxpy is not installed" in table


def test_bad_out_folder_is_a_usage_error(tmp_path, capsys):
    from predcomp.cli import main

    assert main(["bench", "--quick", "--out", str(tmp_path / "nope" / "b.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_every_blas_library_is_pinned_to_one_thread(bench):
    """Every BLAS / OpenMP pool loaded while measuring runs one thread (the CLI sets the
    thread variables before anything loads; run_bench pins what was loaded)."""
    result, _ = bench
    pools = result["machine"]["blas_while_measuring"]
    assert pools and all(p["num_threads"] == 1 for p in pools), pools
