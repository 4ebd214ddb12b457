"""Convex QP solving through OSQP or DAQP: the project's only import of either.

This module owns one thing: a quadratic program of fixed size and fixed sparsity,
``minimise 1/2 x'Px + q'x subject to l <= Ax <= u``, set up once and re-solved many
times with changed data. The backend is `QpSettings.solver`: ``"osqp"`` (ADMM, sparse,
warm-started through OSQP's ``update()``), ``"daqp"`` (a dual active-set method on the
dense data, Arnström et al. 2022, IEEE TAC 67(8); exact to roundoff once it stops, and
fast when the QP is small and dense, like the condensed MPC's 13 x 133). Whatever the
backend, the data and the result go through the same checks. (PIQP, a dense proximal
interior point, was measured too: 2.3x DAQP's p99 in the closed loop, and it prints a
warning on every solve with a row whose bounds are both infinite, which the MPC's loose
envelope rows are; finite stand-ins for them made it stop at its iteration limit.) It guards against
the OSQP 1.1.3 pitfalls measured in ``DESIGN.md`` §5: every vector is validated
*before* it reaches OSQP (length, finiteness, ``l <= u``; an invalid update is refused
and reported, never half-applied), and every solution is checked *after* ``solve()``
(status compared with `osqp.SolverStatus` members, finite ``x``, constraints satisfied
within a tolerance). A failed or refused solve is returned as a `QpResult` with
``ok=False`` and a human reason — never as a stale "solved".
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import daqp
import numba
import numpy as np
import osqp
import scipy.sparse as sp

from predcomp.errors import UsageError

logger = logging.getLogger(__name__)

_OSQP_INFTY = 1e30  # osqp.constant("OSQP_INFTY"); bounds beyond it are infinite for OSQP

#: Status strings of `QpResult.status` (OSQP enum names, lower case, without "osqp_"),
#: plus ``"invalid_data"`` (refused before OSQP saw it) and ``"constraint_violation"`` /
#: ``"non_finite_solution"`` (OSQP said solved, the check after the solve disagreed).
_STATUS_NAMES = {member: member.name.lower().removeprefix("osqp_") for member in osqp.SolverStatus}

#: Backends of `QpSettings.solver`.
QP_SOLVERS = ("osqp", "daqp")

_DAQP_INFTY = 1e30  # DAQP_INF: a bound at or beyond it is absent
#: DAQP exit flags (daqp/include/constants.h, 0.11): > 0 is a solution.
_DAQP_STATUS = {1: "solved", 2: "solved_soft", -1: "primal_infeasible", -2: "cycling",
                -3: "dual_infeasible", -4: "max_iter_reached", -5: "non_convex",
                -6: "overdetermined_initial_active_set", -7: "time_limit_reached"}
# DAQP's constraint state bits (sense): active, and active at its lower bound
_DAQP_ACTIVE, _DAQP_LOWER = 1, 2


class QpDataError(UsageError):
    """The QP given at set-up is malformed (shapes, non-square P, non-finite data)."""


@dataclass(frozen=True)
class QpSettings:
    """OSQP settings the wrapper exposes, with the wrapper's own checks.

    Attributes
    ----------
    max_iter
        OSQP's iteration limit (ADMM iterations).
    eps_abs, eps_rel
        OSQP's absolute / relative termination tolerances.
    polishing
        Run OSQP's solution polishing (more accurate active set, costs time).
    warm_starting
        Start each solve from the previous primal/dual solution.
    check_termination
        Check the termination criteria every this many iterations.
    constraint_tol_factor
        After a solve, ``A x`` may leave ``[l, u]`` by at most
        ``factor * (eps_abs + eps_rel * max(1, |A x|_inf))`` — OSQP's own primal
        residual criterion scaled by this factor (OSQP checks a scaled residual, so
        the unscaled one can be a few times larger).
    accept_inaccurate
        Treat OSQP's "solved inaccurate" as usable if the constraint check passes.
    solver
        Backend, one of `QP_SOLVERS`. For ``"daqp"`` ``max_iter`` limits active-set
        changes, the warm start is the given dual's active set (or the previous
        solve's), and the eps settings only scale the constraint check (DAQP solves to
        its own tolerances, 1e-6 primal); polishing, warm_starting and
        check_termination are OSQP's only.
    """

    max_iter: int = 4000
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    polishing: bool = False
    warm_starting: bool = True
    check_termination: int = 10
    constraint_tol_factor: float = 10.0
    accept_inaccurate: bool = False
    solver: str = "osqp"

    def __post_init__(self) -> None:
        problems = []
        if self.solver not in QP_SOLVERS:
            problems.append(f"solver must be one of {', '.join(QP_SOLVERS)}, got {self.solver!r}")
        if self.max_iter < 1:
            problems.append(f"max_iter must be >= 1, got {self.max_iter}")
        if not (self.eps_abs >= 0.0 and self.eps_rel >= 0.0) or self.eps_abs + self.eps_rel <= 0.0:
            problems.append(f"eps_abs/eps_rel must be >= 0 and not both 0, got {self.eps_abs}/{self.eps_rel}")
        if self.check_termination < 1:
            problems.append(f"check_termination must be >= 1, got {self.check_termination}")
        if not self.constraint_tol_factor > 0.0:
            problems.append(f"constraint_tol_factor must be > 0, got {self.constraint_tol_factor}")
        if problems:
            raise UsageError("QpSettings: " + "; ".join(problems))


@dataclass(frozen=True)
class QpResult:
    """Outcome of one QP solve.

    Attributes
    ----------
    x
        Primal solution (a copy; NaN-filled when no solution was produced).
    status
        ``"solved"``, ``"solved_inaccurate"``, ``"max_iter_reached"``,
        ``"primal_infeasible"``, ... (OSQP's status names), or the wrapper's own
        ``"invalid_data"``, ``"non_finite_solution"``, ``"constraint_violation"``.
    ok
        True only if ``x`` is a usable solution (status accepted and all checks passed).
    reason
        Human-readable explanation (empty when ok).
    iterations
        OSQP iterations (0 when OSQP was not called).
    solve_s
        Wall time inside OSQP's ``update()`` + ``solve()``, s.
    y
        Dual solution (a copy; empty when OSQP was not called), one entry per row of A.
    """

    x: np.ndarray
    status: str
    ok: bool
    reason: str
    iterations: int
    solve_s: float
    y: np.ndarray = field(default_factory=lambda: np.zeros(0))


@numba.njit(cache=True)
def _fast_valid(q: np.ndarray, Px: np.ndarray, Ax: np.ndarray, l: np.ndarray, u: np.ndarray,
                x0: np.ndarray, y0: np.ndarray) -> bool:
    """True iff q, Px, Ax, x0, y0 are finite, l has no NaN/+inf, u no NaN/-inf, and l <= u."""
    for v in q:
        if not np.isfinite(v):
            return False
    for v in x0:
        if not np.isfinite(v):
            return False
    for v in y0:
        if not np.isfinite(v):
            return False
    for v in Px:
        if not np.isfinite(v):
            return False
    for v in Ax:
        if not np.isfinite(v):
            return False
    for i in range(l.shape[0]):
        lo, hi = l[i], u[i]
        if np.isnan(lo) or np.isnan(hi) or lo == np.inf or hi == -np.inf or lo > hi:
            return False
    return True


@numba.njit(cache=True)
def _residual(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, x: np.ndarray, l: np.ndarray,
              u: np.ndarray) -> tuple[float, float, int]:
    """(max |A x|, worst bound violation of A x, its row) for A in CSC form."""
    m = l.shape[0]
    ax = np.zeros(m)
    for j in range(indptr.shape[0] - 1):
        xj = x[j]
        for t in range(indptr[j], indptr[j + 1]):
            ax[indices[t]] += data[t] * xj
    scale = 0.0
    worst = -np.inf
    row = -1
    for i in range(m):
        acc = ax[i]
        if abs(acc) > scale:
            scale = abs(acc)
        viol = max(l[i] - acc, acc - u[i])
        if viol > worst:
            worst = viol
            row = i
    return scale, worst, row


def _describe_bad(name: str, v: np.ndarray, bad: np.ndarray) -> str:
    idx = np.flatnonzero(bad)
    return f"{name}[{idx[0]}]={v[idx[0]]!r} ({idx.size} bad entr{'y' if idx.size == 1 else 'ies'})"


class QpSolver:
    """A QP of fixed size and sparsity pattern, solved repeatedly with OSQP.

    ``minimise 1/2 x'Px + q'x  subject to  l <= A x <= u``

    Parameters
    ----------
    P
        Symmetric positive semidefinite cost matrix (n, n), sparse or dense. Its upper
        triangle's *pattern* is fixed for the solver's life: every position stored here
        (including explicit zeros) is one entry of ``Px`` in `solve`. Store every
        position whose value can ever become nonzero.
    q
        Linear cost (n,).
    A
        Constraint matrix (m, n); its stored pattern is fixed likewise (``Ax``).
    l, u
        Constraint bounds (m,); ``-inf`` / ``+inf`` allowed for one-sided rows.
    settings
        Solver settings; defaults if None.
    use_binding
        Call the compiled binding object under `osqp.OSQP` directly for ``update`` /
        ``solve`` (the same calls `osqp.OSQP.update` / `osqp.OSQP.solve` make, minus
        their Python bookkeeping); falls back to the public methods if the binding
        does not look as in osqp 1.1.3, or when False.

    Raises
    ------
    QpDataError
        If shapes disagree, data are not finite, P is not square, or ``l > u``.
    """

    def __init__(
        self,
        P: sp.spmatrix | np.ndarray,
        q: np.ndarray,
        A: sp.spmatrix | np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
        settings: QpSettings | None = None,
        *,
        use_binding: bool = True,
    ) -> None:
        self.settings = settings if settings is not None else QpSettings()
        P_up = sp.triu(sp.csc_matrix(P), format="csc")
        A_csc = sp.csc_matrix(A, dtype=float)
        P_up.sort_indices()
        A_csc.sort_indices()
        n = P_up.shape[0]
        if P_up.shape != (n, n):
            raise QpDataError(f"P must be square, got shape {P_up.shape}")
        if A_csc.shape[1] != n:
            raise QpDataError(f"A has {A_csc.shape[1]} columns but P is {n}x{n}")
        self.n = n
        self.m = A_csc.shape[0]
        self._P = P_up.astype(float)
        self._A = A_csc
        problem = self._validate(q=q, l=l, u=u, Px=self._P.data, Ax=self._A.data, require_all=True)
        if problem:
            raise QpDataError(f"invalid QP at set-up: {problem}")
        self._q = np.array(q, dtype=float)
        self._l = np.array(l, dtype=float)
        self._u = np.array(u, dtype=float)
        self._P_nnz = int(self._P.nnz)
        self._A_nnz = int(self._A.nnz)
        self._empty = np.zeros(0)
        self._kind = self.settings.solver
        if self._kind == "osqp":
            self._setup_osqp(use_binding)
        else:
            self._setup_dense()

    def _setup_osqp(self, use_binding: bool) -> None:
        self._l_osqp = np.maximum(self._l, -_OSQP_INFTY)
        self._u_osqp = np.minimum(self._u, _OSQP_INFTY)
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P,
            self._q,
            self._A,
            np.maximum(self._l, -_OSQP_INFTY),
            np.minimum(self._u, _OSQP_INFTY),
            verbose=False,
            max_iter=self.settings.max_iter,
            eps_abs=self.settings.eps_abs,
            eps_rel=self.settings.eps_rel,
            polishing=self.settings.polishing,
            warm_starting=self.settings.warm_starting,
            check_termination=self.settings.check_termination,
        )
        self._status_by_value = {int(m.value): m for m in osqp.SolverStatus}
        raw = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "warm_start", "info", "solution")
        self._raw = raw if use_binding and raw is not None and all(hasattr(raw, a) for a in needed) else None
        self._accepted = {osqp.SolverStatus.OSQP_SOLVED}
        if self.settings.accept_inaccurate:
            self._accepted.add(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)

    def _setup_dense(self) -> None:
        """DAQP: dense H (both triangles) and A, kept in step with ``Px`` / ``Ax``."""
        n, m = self.n, self.m
        self._P_rc = self.P_pattern
        self._A_rc = self.A_pattern
        self._H = np.zeros((n, n), order="F")
        self._Ad = np.zeros((m, n), order="F")
        self._write_dense(self._P.data, self._A.data)
        self._lb = np.maximum(self._l, -_DAQP_INFTY)
        self._ub = np.minimum(self._u, _DAQP_INFTY)
        s = self.settings
        self._daqp = daqp.Model()
        flag, _ = self._daqp.setup(self._H, self._q, self._Ad, self._ub, self._lb)
        if flag < 0:
            raise QpDataError(f"DAQP refused the QP at set-up (exit flag {flag})")
        # DAQP stops at its own (tight) tolerances; max_iter bounds its active-set changes
        self._daqp.settings = {"iter_limit": s.max_iter}
        self._sense = np.zeros(m, dtype=np.int32)

    def _write_dense(self, Px: np.ndarray | None, Ax: np.ndarray | None) -> None:
        if Px is not None:
            r, c = self._P_rc
            self._H[r, c] = Px
            self._H[c, r] = Px
        if Ax is not None:
            r, c = self._A_rc
            self._Ad[r, c] = Ax

    @property
    def P_nnz(self) -> int:
        """Number of stored upper-triangle entries of P (length of ``Px``)."""
        return int(self._P.nnz)

    @property
    def A_nnz(self) -> int:
        """Number of stored entries of A (length of ``Ax``)."""
        return int(self._A.nnz)

    @property
    def P_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the stored upper-triangle entries of P, in ``Px`` order."""
        cols = np.repeat(np.arange(self.n), np.diff(self._P.indptr))
        return self._P.indices.copy(), cols

    @property
    def A_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the stored entries of A, in ``Ax`` order."""
        cols = np.repeat(np.arange(self.n), np.diff(self._A.indptr))
        return self._A.indices.copy(), cols

    def _quick_valid(
        self, q: np.ndarray | None, l: np.ndarray | None, u: np.ndarray | None,
        Px: np.ndarray | None, Ax: np.ndarray | None, x0: np.ndarray | None = None,
        y0: np.ndarray | None = None,
    ) -> bool:
        """Cheap sufficient check (one compiled pass); False means "look closer"."""
        n, m = self.n, self.m
        for v, size in ((q, n), (Px, self._P_nnz), (Ax, self._A_nnz), (l, m), (u, m), (x0, n), (y0, m)):
            if v is not None and (type(v) is not np.ndarray or v.dtype != np.float64 or v.shape != (size,)):
                return False
        e = self._empty
        return _fast_valid(
            e if q is None else q, e if Px is None else Px, e if Ax is None else Ax,
            self._l if l is None else l, self._u if u is None else u, e if x0 is None else x0,
            e if y0 is None else y0,
        )

    def _validate(
        self,
        *,
        q: np.ndarray | None,
        l: np.ndarray | None,
        u: np.ndarray | None,
        Px: np.ndarray | None,
        Ax: np.ndarray | None,
        require_all: bool = False,
    ) -> str:
        """Return "" if the given data are valid, else a reason (all problems found)."""
        if not require_all and self._quick_valid(q, l, u, Px, Ax):
            return ""
        problems: list[str] = []
        finite_vectors = (("q", q, self.n), ("Px", Px, self._P.nnz), ("Ax", Ax, self._A.nnz))
        for name, v, size in finite_vectors:
            if v is None:
                continue
            v = np.asarray(v)
            if v.shape != (size,):
                problems.append(f"{name} has shape {v.shape}, expected ({size},)")
                continue
            bad = ~np.isfinite(v)
            if bad.any():
                problems.append(f"{name} not finite: {_describe_bad(name, v, bad)}")
        l_eff = l if l is not None else (None if require_all else self._l)
        u_eff = u if u is not None else (None if require_all else self._u)
        shapes_ok = True
        for name, v in (("l", l), ("u", u)):
            if v is None:
                continue
            v = np.asarray(v)
            if v.shape != (self.m,):
                problems.append(f"{name} has shape {v.shape}, expected ({self.m},)")
                shapes_ok = False
                continue
            if np.isnan(v).any():
                problems.append(f"{name} has NaN: {_describe_bad(name, v, np.isnan(v))}")
        if l is not None and np.asarray(l).shape == (self.m,) and (np.asarray(l) == np.inf).any():
            problems.append("l has +inf")
        if u is not None and np.asarray(u).shape == (self.m,) and (np.asarray(u) == -np.inf).any():
            problems.append("u has -inf")
        if shapes_ok and l_eff is not None and u_eff is not None and (l is not None or u is not None):
            crossed = np.asarray(l_eff) > np.asarray(u_eff)
            if crossed.any():
                i = int(np.flatnonzero(crossed)[0])
                problems.append(
                    f"l > u in {int(crossed.sum())} row(s), first row {i}: l={l_eff[i]!r} > u={u_eff[i]!r}"
                )
        return "; ".join(problems)

    def solve(
        self,
        *,
        q: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
        Px: np.ndarray | None = None,
        Ax: np.ndarray | None = None,
        cold: bool = False,
        x0: np.ndarray | None = None,
        y0: np.ndarray | None = None,
    ) -> QpResult:
        """Apply changed data (validated first) and solve.

        Parameters
        ----------
        q, l, u
            New linear cost / bounds (full vectors) or None to keep the current ones.
        Px, Ax
            New values of the stored entries of P's upper triangle / of A, in the
            order of `P_pattern` / `A_pattern`, or None to keep them.
        cold
            Start from zero primal and dual iterates instead of the previous solution.
        x0, y0
            Start from these primal (n,) / dual (m,) iterates instead (e.g. the previous
            solution shifted by one step in an MPC); ignored when ``cold``. A vector of
            the wrong shape or with non-finite entries is refused like invalid data.

        Returns
        -------
        QpResult
            ``ok=False`` with status ``"invalid_data"`` if the data were refused; in
            that case nothing was passed to OSQP and the previous data stay in force.
        """
        problem = ""
        if not self._quick_valid(q, l, u, Px, Ax, x0, y0):
            problem = self._validate(q=q, l=l, u=u, Px=Px, Ax=Ax)
            for name, v, size in (("x0", x0, self.n), ("y0", y0, self.m)):
                if v is not None and (np.shape(v) != (size,) or not np.all(np.isfinite(v))):
                    problem = (problem + "; " if problem else "") + f"{name} must be finite with shape ({size},)"
        if problem:
            logger.debug("QP data refused: %s", problem)
            return QpResult(
                x=np.full(self.n, np.nan), status="invalid_data", ok=False,
                reason=f"QP data refused before solve: {problem}", iterations=0, solve_s=0.0,
            )
        t0 = time.perf_counter()
        # copies into the wrapper's own arrays (callers may reuse their buffers)
        if q is not None:
            np.copyto(self._q, q)
        if l is not None:
            np.copyto(self._l, l)
        if u is not None:
            np.copyto(self._u, u)
        if Px is not None:
            np.copyto(self._P.data, Px)
        if Ax is not None:
            np.copyto(self._A.data, Ax)
        if self._kind != "osqp":
            return self._solve_dense(t0, q=q, l=l, u=u, Px=Px, Ax=Ax, cold=cold, y0=y0)
        l_osqp = np.maximum(self._l, -_OSQP_INFTY, out=self._l_osqp) if l is not None else None
        u_osqp = np.minimum(self._u, _OSQP_INFTY, out=self._u_osqp) if u is not None else None
        if self._raw is not None:
            # the binding object under osqp.OSQP: same calls osqp.OSQP.update()/solve() make,
            # without their Python-side bookkeeping (≈ 20 µs per step)
            if q is not None or l is not None or u is not None:
                self._raw.update_data_vec(q=self._q if q is not None else None, l=l_osqp, u=u_osqp)
            if Px is not None or Ax is not None:
                self._raw.update_data_mat(P_x=self._P.data if Px is not None else None, P_i=None,
                                          A_x=self._A.data if Ax is not None else None, A_i=None)
            if cold:
                self._raw.warm_start(np.zeros(self.n), np.zeros(self.m))
            elif x0 is not None or y0 is not None:
                self._raw.warm_start(None if x0 is None else np.asarray(x0, dtype=float),
                                     None if y0 is None else np.asarray(y0, dtype=float))
            self._raw.solve()
            info = self._raw.info
            x_buf = self._raw.solution.x
            y_buf = self._raw.solution.y
        else:
            kwargs: dict[str, np.ndarray] = {}
            if q is not None:
                kwargs["q"] = self._q
            if l_osqp is not None:
                kwargs["l"] = l_osqp
            if u_osqp is not None:
                kwargs["u"] = u_osqp
            if Px is not None:
                kwargs["Px"] = self._P.data
            if Ax is not None:
                kwargs["Ax"] = self._A.data
            if kwargs:
                self._solver.update(**kwargs)
            if cold:
                self._solver.warm_start(x=np.zeros(self.n), y=np.zeros(self.m))
            elif x0 is not None or y0 is not None:
                self._solver.warm_start(x=None if x0 is None else np.asarray(x0, dtype=float),
                                        y=None if y0 is None else np.asarray(y0, dtype=float))
            res = self._solver.solve(raise_error=False)
            info = res.info
            x_buf = res.x
            y_buf = res.y
        solve_s = time.perf_counter() - t0
        x = np.array(x_buf, dtype=float)  # a copy: OSQP's buffer is reused by the next solve
        y = np.array(y_buf, dtype=float)
        iterations = int(info.iter)
        status_val = int(info.status_val)
        status_enum = self._status_by_value.get(status_val)
        if status_enum is None:
            return QpResult(x=np.full(self.n, np.nan), status="unknown", ok=False,
                            reason=f"unknown OSQP status value {status_val}",
                            iterations=iterations, solve_s=solve_s, y=y)
        return self._checked(x, y, _STATUS_NAMES[status_enum], status_enum in self._accepted, iterations, solve_s)

    def _checked(self, x: np.ndarray, y: np.ndarray, status: str, accepted: bool, iterations: int,
                 solve_s: float) -> QpResult:
        """The backend's answer after the checks every backend gets (status, finite, bounds)."""
        name = self._kind.upper()
        if not accepted:
            return QpResult(x=x, status=status, ok=False, reason=f"{name} status {status}",
                            iterations=iterations, solve_s=solve_s, y=y)
        if x.shape != (self.n,) or not math.isfinite(x.sum()):
            return QpResult(x=x, status="non_finite_solution", ok=False,
                            reason=f"{name} reported {status} but x is not finite",
                            iterations=iterations, solve_s=solve_s, y=y)
        if self.m == 0:
            scale, worst, i = 0.0, 0.0, -1
        else:
            scale, worst, i = _residual(self._A.indptr, self._A.indices, self._A.data, x, self._l, self._u)
        tol = self.settings.constraint_tol_factor * (self.settings.eps_abs + self.settings.eps_rel * max(1.0, scale))
        if worst > tol:
            return QpResult(x=x, status="constraint_violation", ok=False,
                            reason=(f"{name} reported {status} but row {i} violates its bounds by "
                                    f"{worst:.3g} > tol {tol:.3g}"),
                            iterations=iterations, solve_s=solve_s, y=y)
        return QpResult(x=x, status=status, ok=True, reason="", iterations=iterations, solve_s=solve_s, y=y)

    def _solve_dense(self, t0: float, *, q, l, u, Px, Ax, cold: bool, y0) -> QpResult:
        """DAQP on the dense copies (the data are validated and copied already)."""
        self._write_dense(Px, Ax)
        if l is not None:
            np.maximum(self._l, -_DAQP_INFTY, out=self._lb)
        if u is not None:
            np.minimum(self._u, _DAQP_INFTY, out=self._ub)
        # Warm start = an initial working set. From y0: the rows with a nonzero dual, at the
        # bound its sign names (y > 0 upper, as OSQP's). Cold: none. Neither: the working set
        # the previous solve ended with (DAQP keeps it across update()).
        sense = None
        if cold:
            sense = self._sense
            sense[:] = 0
        elif y0 is not None:
            sense = self._sense
            _daqp_sense(y0, self._lb, self._ub, sense)
        self._daqp.update(H=self._H if Px is not None else None, f=self._q if q is not None else None,
                          A=self._Ad if Ax is not None else None,
                          bupper=self._ub if (u is not None or l is not None) else None,
                          blower=self._lb if (u is not None or l is not None) else None, sense=sense)
        x, _, flag, info = self._daqp.solve()
        iterations = int(info["iterations"])
        if flag == -6 and sense is not None and not cold:
            # the warm working set was linearly dependent: start again from none
            self._sense[:] = 0
            self._daqp.update(sense=self._sense)
            x, _, flag, info = self._daqp.solve()
            iterations += int(info["iterations"])
        solve_s = time.perf_counter() - t0
        status = _DAQP_STATUS.get(int(flag), f"daqp_exit_{int(flag)}")
        return self._checked(np.array(x, dtype=float), np.array(info["lam"], dtype=float), status,
                             int(flag) == 1, iterations, solve_s)


@numba.njit(cache=True)
def _daqp_sense(y0: np.ndarray, lb: np.ndarray, ub: np.ndarray, sense: np.ndarray) -> None:
    """DAQP working set from a dual: active at the upper bound where y0 > 0, at the lower
    where y0 < 0, only if that bound is finite."""
    for i in range(y0.shape[0]):
        if y0[i] > 0.0 and ub[i] < 1e30:
            sense[i] = 1
        elif y0[i] < 0.0 and lb[i] > -1e30:
            sense[i] = 3
        else:
            sense[i] = 0
