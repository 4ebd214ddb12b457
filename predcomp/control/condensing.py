"""Per-step data of `predcomp.control.mpc.PathTrackingMpc`'s condensed QP (compiled kernels).

Condensing the Δu-augmented prediction model (Jiang et al. eqs. (4)-(5)) into the QP's
cost (P, q) and the slip envelope's rows of A (`_assemble`, `_condense`; with one model per
predicted step, `_assemble_ltv`, `_condense_ltv`), the envelope
rows' bounds and the check of a solution against the rows left loose
(`_envelope_bounds`, `_envelope_misses`), the shifted warm start (`_shift`) and the
finiteness check of the reference arrays the data are built from (`_all_finite`). The
QP's sparsity pattern is fixed by the controller; these only fill its changing values.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _slack_and_hessian(Hq, slack_w, P_rows, P_cols, nc, q_out, Px_out):
    """The slack variables' linear cost, and P's stored entries (upper triangle) from the input
    block Hq and the slack weights."""
    for k in range(slack_w.shape[0]):
        q_out[nc + k] = slack_w[k]
    for t in range(P_rows.shape[0]):
        rr = P_rows[t]
        cc = P_cols[t]
        if rr >= nc:
            Px_out[t] = slack_w[rr - nc] if rr == cc else 0.0
        else:
            Px_out[t] = Hq[rr, cc]


@numba.njit(cache=True)
def _condense(At, Bt, xi0, Hh, y_ref, qbar, r_weight, nc, P_rows, P_cols, slack_w, Cc, q_out, Px_out,
              Gc_out, fc_out):
    """Condensed QP data of the Δu-augmented model (paper eq. (4)-(5)), in place.

    Prediction ``xi_{i+1} = At xi_i + Bt Δu_i + Hh[i]`` (Δu_i = 0 for i >= nc), outputs
    y_i = xi_i[0:2]. With Theta the Δu-to-output map and y_free the response to
    ``xi0`` and Hh: ``P = Theta' Q Theta + R``, ``q = Theta' Q (y_free - y_ref)``.
    The slack variables (indices >= nc) get ``P_ss = q_s = slack_w[s - nc]``. Writes
    q_out and the upper triangle values Px_out in the order (P_rows, P_cols). For the
    constrained outputs ``c_i = Cc xi_i`` it writes their Markov parameters
    ``Gc_out[k] = Cc At^k Bt`` and free response ``fc_out[i] = Cc xi_free_{i+1}``.
    """
    np_ = Hh.shape[0]
    n = At.shape[0]
    nco = Cc.shape[0]
    # M_k = C A^k (C = first two rows) and Cc A^k; G_k = M_k B (Markov parameters), k = 0..Np-1
    M = np.zeros((2 + nco, n))
    M[0, 0] = 1.0
    M[1, 1] = 1.0
    for o in range(nco):
        for c in range(n):
            M[2 + o, c] = Cc[o, c]
    no = 2 + nco
    G = np.zeros((np_, 2))
    Mn = np.zeros((no, n))
    for k in range(np_):
        for o in range(no):
            acc = 0.0
            for c in range(n):
                acc += M[o, c] * Bt[c]
            if o < 2:
                G[k, o] = acc
            else:
                Gc_out[k, o - 2] = acc
        for o in range(no):
            for c in range(n):
                acc = 0.0
                for e in range(n):
                    acc += M[o, e] * At[e, c]
                Mn[o, c] = acc
        M, Mn = Mn, M
    # free response and output error
    err = np.zeros((np_, 2))
    xf = xi0.copy()
    xn = np.empty(n)
    for i in range(np_):
        for a in range(n):
            acc = Hh[i, a]
            for c in range(n):
                acc += At[a, c] * xf[c]
            xn[a] = acc
        xf, xn = xn, xf
        err[i, 0] = xf[0] - y_ref[i, 0]
        err[i, 1] = xf[1] - y_ref[i, 1]
        for o in range(nco):
            acc = 0.0
            for c in range(n):
                acc += Cc[o, c] * xf[c]
            fc_out[i, o] = acc
    # Theta[i, o, j] = G[i - j, o] for j <= i  (output of step i+1)
    Hq = np.zeros((nc, nc))
    for j1 in range(nc):
        acc_q = 0.0
        for i in range(j1, np_):
            for o in range(2):
                acc_q += G[i - j1, o] * qbar[o] * err[i, o]
        q_out[j1] = acc_q
        for j2 in range(j1, nc):
            acc = 0.0
            for i in range(j2, np_):
                for o in range(2):
                    acc += G[i - j1, o] * qbar[o] * G[i - j2, o]
            Hq[j1, j2] = acc
        Hq[j1, j1] += r_weight
    _slack_and_hessian(Hq, slack_w, P_rows, P_cols, nc, q_out, Px_out)


@numba.njit(cache=True)
def _assemble(Ad, Bd, Ed, z0, dz, kappa, idx, widx, u_prev, y_ref, qw, r_weight, nc, P_rows, P_cols,
              slack_w, Cc, env_c, env_pos, env_ri, env_col, env_eo, q_out, Px_out, Ax_out, Tc, fc, zw_out, bw_out):
    """Select the QP sub-model from the full 8-state model, augment it with the previous
    input (paper eq. (4)), condense it (`_condense`; the envelope outputs' response
    ``Tc[i, j, o]`` to Δu_j at predicted step i+1, here ``Gc[i - j, o]``, and their free
    response ``fc``), write the envelope's entries of A into ``Ax_out`` (entry t is
    ``Tc[env_ri[t], env_col[t], env_eo[t]]`` at position ``env_pos[t]``), and prepare the
    world-frame one-step prediction ``z_w(k+1) = zw_out + bw_out * u`` (all in place)."""
    nx = idx.shape[0]
    nxi = nx + 1
    np_ = y_ref.shape[0]
    At = np.zeros((nxi, nxi))
    Bt = np.zeros(nxi)
    xi0 = np.zeros(nxi)
    Hh = np.zeros((np_, nxi))
    for a in range(nx):
        ia = idx[a]
        for c in range(nx):
            At[a, c] = Ad[ia, idx[c]]
        At[a, nx] = Bd[ia]
        Bt[a] = Bd[ia]
        xi0[a] = z0[ia]
        for k in range(np_):
            # exogenous term h_k = E w_k + d, w_k = (1, kappa_k)
            Hh[k, a] = Ed[ia, 0] + Ed[ia, 1] * kappa[k] + dz[ia]
    At[nx, nx] = 1.0
    Bt[nx] = 1.0
    xi0[nx] = u_prev
    _envelope_outputs(Cc, env_c)
    Gc = np.empty((np_, Cc.shape[0]))
    _condense(At, Bt, xi0, Hh, y_ref, qw, r_weight, nc, P_rows, P_cols, slack_w, Cc, q_out, Px_out, Gc, fc)
    for i in range(np_):
        for j in range(nc):
            for o in range(Cc.shape[0]):
                Tc[i, j, o] = Gc[i - j, o] if j <= i else 0.0
    for t in range(env_pos.shape[0]):
        Ax_out[env_pos[t]] = Tc[env_ri[t], env_col[t], env_eo[t]]
    for a in range(widx.shape[0]):
        ia = widx[a]
        acc = Ed[ia, 0] + Ed[ia, 1] * kappa[0] + dz[ia]
        for c in range(widx.shape[0]):
            acc += Ad[ia, widx[c]] * z0[widx[c]]
        zw_out[a] = acc
        bw_out[a] = Bd[ia]


@numba.njit(cache=True)
def _envelope_outputs(Cc, env_c):
    """The envelope's output rows ``Cc`` (in place): normalised slip angles of the QP state
    (.., vy, r[, δ], u_prev), Rajamani 2012 eq. 2.23-2.24: alpha_f = δ - (vy + a r)/vx (δ: lag
    state, or the held input u), alpha_r = (b r - vy)/vx; env_c = (a, b, vx, 1/limit_f,
    1/limit_r, column of δ)."""
    if Cc.shape[0]:
        a_cg, b_cg, vxt, inv_f, inv_r = env_c[0], env_c[1], env_c[2], env_c[3], env_c[4]
        Cc[0, 2], Cc[0, 3], Cc[0, int(env_c[5])] = -inv_f / vxt, -a_cg * inv_f / vxt, inv_f
        Cc[1, 2], Cc[1, 3] = -inv_r / vxt, b_cg * inv_r / vxt


@numba.njit(cache=True)
def _condense_ltv(At, Bt, xi0, Hh, y_ref, qbar, r_weight, nc, P_rows, P_cols, slack_w, Cc, q_out, Px_out,
                  Tc_out, fc_out, Th_out, yf_out):
    """`_condense` of a time-varying model: one (At[i], Bt[i], Hh[i]) per predicted step.

    Prediction ``xi_{i+1} = At[i] xi_i + Bt[i] Δu_i + Hh[i]`` (Δu_i = 0 for i >= nc). The
    response of xi_{i+1} to Δu_j (j <= i) is ``Φ(i+1, j+1) Bt[j]`` with the transition
    ``Φ(i+1, j+1) = At[i] ... At[j+1]`` in place of a power of one A. Writes, besides
    `_condense`'s q and P, the outputs' response ``Th_out[i, j] = C Φ Bt[j]`` (C: the
    first two rows) and free response ``yf_out``, and the envelope outputs' ``Tc_out``
    and ``fc_out``. Cost O(Nc Np n²), the products never formed as matrices.
    """
    np_ = Hh.shape[0]
    n = Hh.shape[1]
    nco = Cc.shape[0]
    v = np.empty(n)
    w = np.empty(n)
    for i in range(np_):
        for j in range(nc):
            Th_out[i, j, 0] = 0.0
            Th_out[i, j, 1] = 0.0
            for o in range(nco):
                Tc_out[i, j, o] = 0.0
    for j in range(nc):
        for a in range(n):
            v[a] = Bt[j, a]
        for i in range(j, np_):
            if i > j:
                for a in range(n):
                    acc = 0.0
                    for c in range(n):
                        acc += At[i, a, c] * v[c]
                    w[a] = acc
                for a in range(n):
                    v[a] = w[a]
            Th_out[i, j, 0] = v[0]
            Th_out[i, j, 1] = v[1]
            for o in range(nco):
                acc = 0.0
                for c in range(n):
                    acc += Cc[o, c] * v[c]
                Tc_out[i, j, o] = acc
    xf = xi0.copy()
    for i in range(np_):
        for a in range(n):
            acc = Hh[i, a]
            for c in range(n):
                acc += At[i, a, c] * xf[c]
            w[a] = acc
        for a in range(n):
            xf[a] = w[a]
        yf_out[i, 0] = xf[0]
        yf_out[i, 1] = xf[1]
        for o in range(nco):
            acc = 0.0
            for c in range(n):
                acc += Cc[o, c] * xf[c]
            fc_out[i, o] = acc
    Hq = np.zeros((nc, nc))
    for j1 in range(nc):
        acc_q = 0.0
        for i in range(j1, np_):
            for o in range(2):
                acc_q += Th_out[i, j1, o] * qbar[o] * (yf_out[i, o] - y_ref[i, o])
        q_out[j1] = acc_q
        for j2 in range(j1, nc):
            acc = 0.0
            for i in range(j2, np_):
                for o in range(2):
                    acc += Th_out[i, j1, o] * qbar[o] * Th_out[i, j2, o]
            Hq[j1, j2] = acc
        Hq[j1, j1] += r_weight
    _slack_and_hessian(Hq, slack_w, P_rows, P_cols, nc, q_out, Px_out)


@numba.njit(cache=True)
def _assemble_ltv(Ad, Bd, hz, z0, idx, widx, u_prev, y_ref, qw, r_weight, nc, P_rows, P_cols, slack_w, Cc, env_c,
                  env_pos, env_ri, env_col, env_eo, q_out, Px_out, Ax_out, Tc, fc, zw_out, bw_out, Th, yf):
    """`_assemble` of a per-step model of the full 8-state z: ``z_{k+1} = Ad[k] z_k + Bd[k] u_k +
    hz[k]`` (hz: every exogenous and affine term of the step, curvature feed-forward and
    linearisation offset d_k included), condensed by `_condense_ltv`."""
    nx = idx.shape[0]
    nxi = nx + 1
    np_ = y_ref.shape[0]
    At = np.zeros((np_, nxi, nxi))
    Bt = np.zeros((np_, nxi))
    xi0 = np.zeros(nxi)
    Hh = np.zeros((np_, nxi))
    for k in range(np_):
        for a in range(nx):
            ia = idx[a]
            for c in range(nx):
                At[k, a, c] = Ad[k, ia, idx[c]]
            At[k, a, nx] = Bd[k, ia]
            Bt[k, a] = Bd[k, ia]
            Hh[k, a] = hz[k, ia]
        At[k, nx, nx] = 1.0
        Bt[k, nx] = 1.0
    for a in range(nx):
        xi0[a] = z0[idx[a]]
    xi0[nx] = u_prev
    _envelope_outputs(Cc, env_c)
    _condense_ltv(At, Bt, xi0, Hh, y_ref, qw, r_weight, nc, P_rows, P_cols, slack_w, Cc, q_out, Px_out, Tc, fc,
                  Th, yf)
    for t in range(env_pos.shape[0]):
        Ax_out[env_pos[t]] = Tc[env_ri[t], env_col[t], env_eo[t]]
    for a in range(widx.shape[0]):
        ia = widx[a]
        acc = hz[0, ia]
        for c in range(widx.shape[0]):
            acc += Ad[0, ia, widx[c]] * z0[widx[c]]
        zw_out[a] = acc
        bw_out[a] = Bd[0, ia]


@numba.njit(cache=True)
def _shift(prev, src, out):
    """out[j] = prev[src[j]], or 0 where src[j] < 0 (the shifted warm start)."""
    for j in range(src.shape[0]):
        out[j] = prev[src[j]] if src[j] >= 0 else 0.0


@numba.njit(cache=True)
def _all_finite(a, b, c, d):
    """True iff every entry of the four arrays is finite."""
    for arr in (a, b, c, d):
        for v in arr:
            if not math.isfinite(v):
                return False
    return True


@numba.njit(cache=True)
def _envelope_value(Tc, fc, du, i, o):
    """Envelope output o at predicted step i+1 for the increments du (condensed model)."""
    acc = fc[i, o]
    for j in range(min(i + 1, du.shape[0])):
        acc += Tc[i, j, o] * du[j]
    return acc


@numba.njit(cache=True)
def _envelope_bounds(Tc, fc, du_a, du_b, margin, step_mask, enabled, env_row, env_ri, env_ro, env_up, l_out, u_out):
    """Bounds of the envelope rows ``-1 - s <= c <= 1 + s`` (normalised outputs).

    A row pair (step i, output o) is enforced if ``enabled[o, i]`` is set on entry or
    its value under either increment sequence (e.g. zero and the previous plan
    shifted) reaches ``margin``; otherwise both bounds are infinite, which OSQP treats
    as a loose row (minimal step size), so rows far from the envelope do not slow
    its convergence. Writes ``enabled`` and the bounds; returns the count enforced.
    """
    np_ = fc.shape[0]
    count = 0
    for o in range(fc.shape[1]):
        for i in range(np_):
            if not step_mask[o, i]:
                continue
            if not enabled[o, i]:
                va = abs(_envelope_value(Tc, fc, du_a, i, o))
                vb = abs(_envelope_value(Tc, fc, du_b, i, o))
                enabled[o, i] = 1 if max(va, vb) >= margin else 0
            count += enabled[o, i]
    for t in range(env_row.shape[0]):
        o, i, r = env_ro[t], env_ri[t], env_row[t]
        if env_up[t]:
            l_out[r] = -np.inf
            u_out[r] = 1.0 - fc[i, o] if enabled[o, i] else np.inf
        else:
            l_out[r] = -1.0 - fc[i, o] if enabled[o, i] else -np.inf
            u_out[r] = np.inf
    return count


@numba.njit(cache=True)
def _envelope_misses(Tc, fc, du, slack, tol, step_mask, enabled):
    """Enable the loose row pairs that the solution ``du`` violates (``|c| > 1 + s + tol``,
    s the axle's slack); returns how many were enabled."""
    added = 0
    for o in range(fc.shape[1]):
        for i in range(fc.shape[0]):
            if step_mask[o, i] and not enabled[o, i] and abs(_envelope_value(Tc, fc, du, i, o)) > 1.0 + slack[o] + tol:
                enabled[o, i] = 1
                added += 1
    return added
