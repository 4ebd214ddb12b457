"""The MPC's QP backend (`MpcConfig.qp_solver`): DAQP against OSQP on the same QPs of a
closed-loop DLC, the degraded-step flag, and the scenario key ``[mpc] qp_solver``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from predcomp.control.mpc import MpcConfig, PathTrackingMpc
from predcomp.errors import UsageError
from predcomp.experiments.bench_control import FIELDS, dlc_course
from predcomp.scenario import ScenarioError, load_scenario
from predcomp.vehicle import plant as plantmod
from predcomp.vehicle import vehicles
from predcomp.vehicle.state import VehicleState

REPO = Path(__file__).resolve().parents[1]
SPEED = 75.0 / 3.6


def _paired_first_moves(scale: float, steps: int) -> tuple[np.ndarray, np.ndarray, int]:
    """First moves of a DAQP and an OSQP MPC (tight eps) on the same states and the same
    input memory, the loop driven by DAQP; returns (du0 daqp, du0 osqp, envelope steps)."""
    veh = vehicles.preset("d_class_sedan")
    params = vehicles.bicycle_params(veh)
    daqp_mpc = PathTrackingMpc(params, MpcConfig(qp_solver="daqp"))
    osqp_mpc = PathTrackingMpc(params, MpcConfig(qp_solver="osqp", osqp_eps=1e-7, osqp_max_iter=50000))
    course = dlc_course(scale)
    idx = [plantmod.STATE_NAMES.index(f) for f in FIELDS]
    plant = plantmod.Plant(veh)
    x = plant.initial_state(0.0, 0.0, 0.0, SPEED)
    s_hint = 0.0
    a, b, env = [], [], 0
    for _ in range(steps):
        state = VehicleState(*(float(x[j]) for j in idx))
        ref, s_hint = course.horizon(state, s_hint, 25, 0.05)
        osqp_mpc._u_prev = daqp_mpc.previous_input_rad  # the same QP: the same input memory
        rd = daqp_mpc.step(state, ref)
        ro = osqp_mpc.step(state, ref)
        assert rd.ok and ro.ok and not rd.degraded
        env += bool(daqp_mpc._enabled.any())
        a.append(rd.du_sequence_rad[0])
        b.append(ro.du_sequence_rad[0])
        x = plant.step(x, rd.steer_rad, SPEED, 0.05).state
    return np.array(a), np.array(b), env


@pytest.mark.parametrize("scale", [1.0, 0.5], ids=["paper_dlc", "half_dlc"])
def test_daqp_first_move_matches_a_tight_osqp_on_the_dlc(scale):
    """Measured over the first 9 s at 75 km/h: |Δu0 daqp - osqp(eps 1e-7)| p50 2e-10 rad,
    max 2.1e-5 (paper) / 2.2e-5 rad (half) against a rate bound of 0.025 rad per step,
    with envelope rows enforced on 101 / 42 of the 180 steps. DAQP is exact to its 1e-6
    tolerance; the difference is OSQP's, whose tolerance is relative to |q| (~1e4 here)."""
    du_daqp, du_osqp, env = _paired_first_moves(scale, 180)
    assert env > 30  # the comparison covers slip-envelope steps, where OSQP used to spike
    np.testing.assert_allclose(du_daqp, du_osqp, rtol=0.0, atol=5e-5)
    assert np.median(np.abs(du_daqp - du_osqp)) < 1e-8


def test_unknown_qp_solver_is_a_clear_error():
    with pytest.raises(UsageError, match=r"qp_solver must be one of osqp, daqp, got 'gurobi'"):
        MpcConfig(qp_solver="gurobi")
    with pytest.raises(UsageError, match=r"daqp_max_iter must be >= 1"):
        MpcConfig(daqp_max_iter=0)


def _scenario(tmp_path: Path, mpc_lines: str) -> Path:
    f = tmp_path / "s.toml"
    f.write_text(
        'road_type = "motorway_straight"\n'
        f'net = "{REPO}/sumo_nets/motorway_straight/motorway_straight.net.xml"\n'
        '[ego]\nroute = ["approach", "main", "exit"]\n'
        f"[mpc]\n{mpc_lines}\n"
    )
    return f


def test_scenario_key_selects_the_solver_and_rejects_unknown_names(tmp_path):
    assert load_scenario(_scenario(tmp_path, "")).mpc.qp_solver == "daqp"
    assert load_scenario(_scenario(tmp_path, 'qp_solver = "osqp"')).mpc.qp_solver == "osqp"
    with pytest.raises(ScenarioError) as info:
        load_scenario(_scenario(tmp_path, 'qp_solver = "piqp"'))
    assert any("mpc.qp_solver" in p and "osqp" in p and "daqp" in p for p in info.value.problems)
