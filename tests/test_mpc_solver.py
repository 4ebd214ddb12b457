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


def _paired_first_moves(scale: float, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First moves of a DAQP and an OSQP MPC (tight eps) on the same states and the same
    input memory, the loop driven by DAQP. Returns (du0 daqp, du0 osqp, envelope enforced,
    osqp degraded), one entry per step."""
    veh = vehicles.preset("d_class_sedan")
    params = vehicles.bicycle_params(veh)
    daqp_mpc = PathTrackingMpc(params, MpcConfig(qp_solver="daqp"))
    osqp_mpc = PathTrackingMpc(params, MpcConfig(qp_solver="osqp", osqp_eps=1e-7, osqp_max_iter=50000))
    course = dlc_course(scale)
    idx = [plantmod.STATE_NAMES.index(f) for f in FIELDS]
    plant = plantmod.Plant(veh)
    x = plant.initial_state(0.0, 0.0, 0.0, SPEED)
    s_hint = 0.0
    a, b, env, osqp_degraded = [], [], [], []
    for _ in range(steps):
        state = VehicleState(*(float(x[j]) for j in idx))
        ref, s_hint = course.horizon(state, s_hint, 25, 0.05)
        osqp_mpc._u_prev = daqp_mpc.previous_input_rad  # the same QP: the same input memory
        rd = daqp_mpc.step(state, ref)
        ro = osqp_mpc.step(state, ref)
        assert rd.ok and not rd.degraded, rd.reason  # DAQP solves every one of these QPs
        env.append(bool(daqp_mpc._enabled.any()))
        osqp_degraded.append(ro.degraded)
        a.append(rd.du_sequence_rad[0])
        b.append(ro.du_sequence_rad[0])
        x = plant.step(x, rd.steer_rad, SPEED, 0.05).state
    return np.array(a), np.array(b), np.array(env), np.array(osqp_degraded)


@pytest.mark.parametrize("scale", [1.0, 0.5], ids=["paper_dlc", "half_dlc"])
def test_daqp_first_move_matches_a_tight_osqp_on_the_dlc(scale):
    """DAQP against OSQP (eps 1e-7) on the QPs of the first 9 s at 75 km/h, compared only
    where both solved the same full QP. Measured with numpy's X86_V2 and X86_V3 kernels:
    |Δu0 daqp - osqp| p50 2.0-2.7e-10 rad, max 2.1-2.2e-5 rad against a rate bound of
    0.025 rad per step; the envelope is enforced on 101 (paper) / 42 (half) of the 180
    steps. OSQP degrades on 0 of the 180 paper-DLC steps at X86_V3 and on 1 (step 109: it
    fails on the envelope QP and drops the envelope) at X86_V2 and with AVX-512: the
    trajectory's last bits differ between the kernels, and that QP is at OSQP's edge.
    DAQP is exact to its 1e-6 tolerance; the difference is OSQP's, whose tolerance is
    relative to |q| (~1e4 here)."""
    du_daqp, du_osqp, env, osqp_degraded = _paired_first_moves(scale, 180)
    both = ~osqp_degraded
    assert osqp_degraded.sum() <= 3  # OSQP's share of degraded steps stays small
    assert (env & both).sum() > 30  # the comparison covers slip-envelope steps, where OSQP used to spike
    np.testing.assert_allclose(du_daqp[both], du_osqp[both], rtol=0.0, atol=5e-5)
    assert np.median(np.abs(du_daqp[both] - du_osqp[both])) < 1e-8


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
