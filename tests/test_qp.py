"""Tests of predcomp.control.qp: validation before update, status checks after solve."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from predcomp.control.qp import QpDataError, QpSettings, QpSolver
from predcomp.errors import UsageError


@pytest.fixture(params=[True, False], ids=["binding", "public_api"])
def use_binding(request) -> bool:
    return request.param


def _box_qp(settings_: QpSettings | None = None, use_binding: bool = True) -> QpSolver:
    """min 1/2 |x - c|^2 s.t. -1 <= x_i <= 1, x0 + x1 <= 1.5 (c given via q = -c)."""
    P = sp.identity(2, format="csc")
    A = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    return QpSolver(P, np.array([-0.5, 0.2]), A, np.array([-1.0, -1.0, -np.inf]),
                    np.array([1.0, 1.0, 1.5]), settings_, use_binding=use_binding)


def test_solves_simple_box_qp_to_the_analytic_minimiser(use_binding):
    qp = _box_qp(use_binding=use_binding)
    assert (qp._raw is not None) == use_binding  # the binding path is really taken when asked
    res = qp.solve()
    assert res.ok and res.status == "solved"
    np.testing.assert_allclose(res.x, [0.5, -0.2], atol=1e-3)
    # c outside the box: the solution is the projection onto the feasible set
    res = qp.solve(q=np.array([-3.0, 3.0]))
    assert res.ok
    np.testing.assert_allclose(res.x, [1.0, -1.0], atol=1e-3)


def test_active_coupling_constraint_matches_kkt_solution():
    qp = _box_qp()
    # c = (0.9, 0.9): x0 + x1 <= 1.5 active -> x = (0.75, 0.75)
    res = qp.solve(q=np.array([-0.9, -0.9]))
    assert res.ok
    np.testing.assert_allclose(res.x, [0.75, 0.75], atol=1e-3)


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"q": np.array([1.0, np.nan])}, "q not finite"),
        ({"q": np.array([1.0, 2.0, 3.0])}, "q has shape"),
        ({"l": np.array([2.0, -1.0, -1.0])}, "l > u"),
        ({"u": np.array([1.0, 1.0])}, "u has shape"),
        ({"u": np.array([1.0, -np.inf, 1.0])}, "u has -inf"),
        ({"l": np.array([np.inf, 0.0, 0.0])}, "l has +inf"),
        ({"Px": np.array([1.0])}, "Px has shape"),
        ({"Ax": np.array([1.0, 1.0, np.inf, 1.0])}, "Ax not finite"),
    ],
)
def test_invalid_update_is_refused_and_never_reported_solved(kwargs, fragment, use_binding):
    qp = _box_qp(use_binding=use_binding)
    assert qp.solve().ok
    res = qp.solve(**kwargs)
    assert not res.ok
    assert res.status == "invalid_data"
    assert fragment in res.reason
    assert np.all(np.isnan(res.x))
    # the refused data were not applied: the old problem still solves to its minimiser
    res = qp.solve()
    assert res.ok
    np.testing.assert_allclose(res.x, [0.5, -0.2], atol=1e-3)


def test_partially_invalid_update_applies_nothing():
    qp = _box_qp()
    res = qp.solve(q=np.array([-3.0, 3.0]), l=np.array([5.0, 0.0, 0.0]))
    assert res.status == "invalid_data"
    res = qp.solve()
    np.testing.assert_allclose(res.x, [0.5, -0.2], atol=1e-3)  # q was not applied either


def test_max_iter_is_not_reported_as_solved(use_binding):
    qp = _box_qp(QpSettings(max_iter=1, check_termination=1), use_binding=use_binding)
    res = qp.solve(q=np.array([-0.9, -0.9]))
    assert not res.ok
    assert res.status != "solved"
    assert res.status in {"max_iter_reached", "constraint_violation", "solved_inaccurate"}
    assert res.reason


def test_primal_infeasible_after_a_solved_problem_is_not_stale(use_binding):
    P = sp.identity(1, format="csc")
    A = sp.csc_matrix(np.array([[1.0], [1.0]]))
    qp = QpSolver(P, np.array([0.0]), A, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), use_binding=use_binding)
    assert qp.solve().ok
    # x >= 2 and x <= 0: each row valid (l <= u) but jointly infeasible
    res = qp.solve(l=np.array([2.0, -np.inf]), u=np.array([np.inf, 0.0]))
    assert not res.ok
    assert res.status in {"primal_infeasible", "primal_infeasible_inaccurate"}
    # back to a feasible problem: solved again
    res = qp.solve(l=np.array([0.5, -np.inf]), u=np.array([np.inf, 3.0]))
    assert res.ok
    np.testing.assert_allclose(res.x, [0.5], atol=1e-3)


def test_setup_validation_raises_usage_error():
    with pytest.raises(QpDataError, match="l > u"):
        QpSolver(sp.identity(1, format="csc"), np.zeros(1), sp.identity(1, format="csc"),
                 np.array([1.0]), np.array([0.0]))
    with pytest.raises(QpDataError, match="columns"):
        QpSolver(sp.identity(2, format="csc"), np.zeros(2), sp.identity(1, format="csc"),
                 np.zeros(1), np.ones(1))
    with pytest.raises(UsageError):
        QpSettings(max_iter=0)


def test_explicit_zero_pattern_entries_are_updatable(use_binding):
    # P stored with an explicit zero off-diagonal entry: its value can be set later
    P = sp.csc_matrix((np.array([1.0, 0.0, 1.0]), np.array([0, 0, 1]), np.array([0, 1, 3])), shape=(2, 2))
    A = sp.identity(2, format="csc")
    qp = QpSolver(P, np.array([-1.0, 0.0]), A, -10 * np.ones(2), 10 * np.ones(2), use_binding=use_binding)
    assert qp.P_nnz == 3
    rows, cols = qp.P_pattern
    assert list(zip(rows, cols)) == [(0, 0), (0, 1), (1, 1)]
    # P = [[2, 1], [1, 2]], q = (-1, 0): x = P^-1 (1, 0) = (2/3, -1/3)
    res = qp.solve(Px=np.array([2.0, 1.0, 2.0]))
    assert res.ok
    np.testing.assert_allclose(res.x, [2 / 3, -1 / 3], atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(
    c=st.lists(st.floats(-5, 5), min_size=4, max_size=4),
    lo=st.floats(-2, 0),
    width=st.floats(0.0, 3.0),
)
def test_warm_and_cold_solves_agree_and_respect_bounds(c, lo, width):
    n = 4
    diag = np.array([1.0, 2.0, 0.5, 3.0])
    P = sp.diags(diag, format="csc")
    A = sp.vstack([sp.identity(n), sp.csc_matrix(np.ones((1, n)))], format="csc")
    l = np.r_[np.full(n, lo), -np.inf]
    u = np.r_[np.full(n, lo + width), 1.0]
    if lo * n > 1.0:  # keep the coupling row feasible
        return
    qp_warm = QpSolver(P, np.zeros(n), A, l, u, QpSettings(eps_abs=1e-7, eps_rel=1e-7))
    qp_warm.solve(q=np.ones(n))  # previous, different problem: the warm start is "wrong"
    q = -diag * np.asarray(c)
    warm = qp_warm.solve(q=q)
    cold = QpSolver(P, q, A, l, u, QpSettings(eps_abs=1e-7, eps_rel=1e-7)).solve()
    cold2 = qp_warm.solve(cold=True)
    assert warm.ok and cold.ok and cold2.ok
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-4)
    np.testing.assert_allclose(cold2.x, cold.x, atol=1e-4)
    assert np.all(warm.x >= lo - 1e-4) and np.all(warm.x <= lo + width + 1e-4)
    assert warm.x.sum() <= 1.0 + 1e-4


def test_solution_is_a_copy_not_osqps_reused_buffer(use_binding):
    qp = _box_qp(use_binding=use_binding)
    first = qp.solve()
    kept = first.x.copy()
    qp.solve(q=np.array([-3.0, 3.0]))
    np.testing.assert_array_equal(first.x, kept)


def test_warm_start_vectors_are_validated_and_used(use_binding):
    qp = _box_qp(QpSettings(eps_abs=1e-8, eps_rel=1e-8), use_binding=use_binding)
    first = qp.solve(q=np.array([-0.9, -0.9]))
    assert first.ok and first.y.shape == (3,)
    # the coupling row is active: its dual is the KKT multiplier, x - c + y_2 (1, 1) = 0 → y_2 = 0.15
    assert first.y[2] == pytest.approx(0.15, abs=1e-6)
    # starting from the exact primal/dual solution OSQP stops at its first termination check
    again = qp.solve(x0=first.x, y0=first.y)
    assert again.ok and again.iterations <= QpSettings().check_termination
    np.testing.assert_allclose(again.x, first.x, atol=1e-7)
    for bad in ({"x0": np.array([0.0, np.nan])}, {"x0": np.zeros(3)}, {"y0": np.zeros(2)}):
        res = qp.solve(**bad)
        assert not res.ok and res.status == "invalid_data" and ("x0" in res.reason or "y0" in res.reason)


def test_matrix_value_update_through_the_fast_path_changes_the_solution(use_binding):
    qp = _box_qp(QpSettings(eps_abs=1e-7, eps_rel=1e-7), use_binding=use_binding)
    rows, cols = qp.A_pattern
    Ax = np.ones(qp.A_nnz)
    Ax[(rows == 2) & (cols == 1)] = 2.0  # coupling row becomes x0 + 2 x1 <= 1.5
    res = qp.solve(q=np.array([-0.9, -0.9]), Ax=Ax)
    assert res.ok
    # KKT on x0 + 2 x1 = 1.5 with x = c - y (1, 2): y = (0.9 + 1.8 - 1.5) / 5 = 0.24
    np.testing.assert_allclose(res.x, [0.66, 0.42], atol=1e-5)


# ---------------------------------------------------------------- DAQP backend
DAQP = QpSettings(solver="daqp")


def test_daqp_solves_the_box_qp_exactly_with_osqps_dual_sign():
    qp = _box_qp(DAQP)
    res = qp.solve(q=np.array([-0.9, -0.9]))
    assert res.ok and res.status == "solved"
    # active-set solution: exact up to roundoff, unlike ADMM's eps
    np.testing.assert_allclose(res.x, [0.75, 0.75], atol=1e-12)
    # the same multiplier and sign convention as OSQP's y (upper bound active: positive)
    assert res.y[2] == pytest.approx(0.15, abs=1e-12) and res.y.shape == (3,)
    res = qp.solve(q=np.array([3.0, -3.0]))  # projection onto the box corner (-1, 1)
    assert res.ok
    np.testing.assert_allclose(res.x, [-1.0, 1.0], atol=1e-12)
    assert res.y[0] < 0 and res.y[1] > 0  # lower bound active: negative


def test_daqp_matrix_update_and_warm_starts_agree_with_cold():
    qp = _box_qp(DAQP)
    rows, cols = qp.A_pattern
    Ax = np.ones(qp.A_nnz)
    Ax[(rows == 2) & (cols == 1)] = 2.0  # x0 + 2 x1 <= 1.5, as in the OSQP test above
    first = qp.solve(q=np.array([-0.9, -0.9]), Ax=Ax)
    np.testing.assert_allclose(first.x, [0.66, 0.42], atol=1e-12)
    warm = qp.solve(y0=first.y)  # the optimal working set: nothing left to change
    cold = qp.solve(cold=True)
    own = qp.solve()  # DAQP's own last working set
    for r in (warm, cold, own):
        assert r.ok
        np.testing.assert_allclose(r.x, first.x, atol=1e-12)
    assert warm.iterations <= cold.iterations


def test_daqp_refuses_bad_data_before_solving_and_reports_its_limit():
    qp = _box_qp(DAQP)
    res = qp.solve(l=np.array([2.0, -1.0, -1.0]))
    assert not res.ok and res.status == "invalid_data" and "l > u" in res.reason
    # an infeasible problem is a status with a reason, never a stale "solved"
    res = qp.solve(l=np.array([0.9, 0.9, -np.inf]), u=np.array([1.0, 1.0, 1.5]))
    assert not res.ok and res.status == "primal_infeasible" and "DAQP" in res.reason
    tight = _box_qp(QpSettings(solver="daqp", max_iter=1))
    res = tight.solve(q=np.array([-3.0, 3.0]), cold=True)  # two bounds to activate: 2 iterations
    assert not res.ok and res.status == "max_iter_reached"


def test_unknown_solver_is_a_usage_error_naming_the_choices():
    with pytest.raises(UsageError, match=r"solver must be one of osqp, daqp, got 'cplex'"):
        QpSettings(solver="cplex")
