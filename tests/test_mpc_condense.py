"""Condensing (dense QP in du) against the stacked formulation in (dz, du), on random data.

The reference is written independently with numpy loops: the linear model is simulated stage by
stage, the cost and the constraints evaluated term by term, and the stacked (sparse) QP with
the dynamics as equality constraints is solved by OSQP to high accuracy.
"""

import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from helpers import CONDENSE_M as M
from helpers import CONDENSE_N as N
from helpers import CONDENSE_N_P as N_P
from helpers import (
    condense_jit,
    random_problem,
    row_offsets,
    sensitivities_jit,
    simulate_linear,
    stacked_cost_and_rows,
)

from kbjax.mpc.condense import constraint_pattern
from kbjax.mpc.osqp_backend import OSQPBackend
from kbjax.mpc.qp import QPStatus

TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200000, "polishing": True}


@pytest.mark.parametrize("linear_output", [False, True])
def test_condensed_equals_stacked_for_random_increments(linear_output):
    args = random_problem(0, linear_output)
    lin, cons = args[0], args[-1]
    sens = sensitivities_jit(lin)
    qp, J0 = condense_jit(lin, sens, *args[1:])
    rng = np.random.default_rng(1)
    for _ in range(5):
        du = rng.normal(size=(N_P, M))
        cost, rows = stacked_cost_and_rows(*args, du)
        x = jnp.asarray(du.reshape(-1))
        np.testing.assert_allclose(qp.objective(x) + J0, cost, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(qp.A) @ du.reshape(-1) + row_offsets(qp, cons), rows,
                                   rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(sens.dz(x), simulate_linear(lin, du), atol=1e-12)


def solve_stacked(lin, u_hat, y_ref, Q, R, Q_N, cons):
    """The stacked QP in `v = [dz_0 .. dz_Np, du_0 .. du_{Np-1}]` (dynamics as equalities)."""
    Q, R, Q_N = (np.asarray(a) for a in (Q, R, Q_N))
    C = np.asarray(lin.C)
    C = np.broadcast_to(C, (N_P + 1, *C.shape)) if C.ndim == 2 else C
    nz, nv = (N_P + 1) * N, (N_P + 1) * N + N_P * M
    iz = lambda k: slice(k * N, (k + 1) * N)  # noqa: E731
    iu = lambda k: slice(nz + k * M, nz + (k + 1) * M)  # noqa: E731
    P, q = np.zeros((nv, nv)), np.zeros(nv)
    for k in range(1, N_P + 1):
        W = Q_N if k == N_P else Q
        P[iz(k), iz(k)] += 2 * C[k].T @ W @ C[k]
        q[iz(k)] += 2 * C[k].T @ W @ (np.asarray(lin.y_hat)[k] - np.asarray(y_ref)[k - 1])
    for k in range(N_P):
        P[iu(k), iu(k)] += 2 * R
        q[iu(k)] += 2 * R @ np.asarray(u_hat)[k]
    rows, lo, hi = [], [], []

    def add(coeffs, low, high):
        row = np.zeros(nv)
        for sl, value in coeffs:
            row[sl] += value
        rows.append(row)
        lo.append(low)
        hi.append(high)

    A, B, c = (np.asarray(a) for a in (lin.A, lin.B, lin.c))
    for i in range(N):
        add([(iz(0), np.eye(N)[i])], float(lin.dz0[i]), float(lin.dz0[i]))
    for k in range(N_P):
        for i in range(N):
            add([(iz(k + 1), np.eye(N)[i]), (iz(k), -A[k][i]), (iu(k), -B[k][i])], c[k][i], c[k][i])
    y_hat, u_hat_np = np.asarray(lin.y_hat), np.asarray(u_hat)
    for k in range(N_P + 1):
        for r in range(cons.E.shape[0]):
            has_u = np.any(cons.F[r] != 0)
            if (has_u and k == N_P) or (not has_u and k == 0):
                continue
            off = cons.E[r] @ y_hat[k] + (cons.F[r] @ u_hat_np[k] if has_u else 0.0)
            coeffs = [(iz(k), cons.E[r] @ C[k])] + ([(iu(k), cons.F[r])] if has_u else [])
            add(coeffs, cons.lower[r] - off, cons.upper[r] - off)
    solver = osqp.OSQP()
    solver.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(np.array(rows)), np.array(lo),
                 np.array(hi), verbose=False, **TIGHT)
    res = solver.solve(raise_error=False)
    assert res.info.status == "solved"
    n_active = int(np.sum(np.abs(res.y[(N_P + 1) * N:]) > 1e-6))
    return res.x[nz:], n_active


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_condensed_qp_solution_equals_stacked(seed):
    args = random_problem(seed)
    lin, cons = args[0], args[-1]
    sens = sensitivities_jit(lin)
    qp, J0 = condense_jit(lin, sens, *args[1:])
    backend = OSQPBackend(N_P * M, constraint_pattern(cons, N_P), **TIGHT)
    sol = backend.solve_qp(qp, np.zeros(backend.n_c))
    assert sol.status == QPStatus.SOLVED
    du_ref, n_active = solve_stacked(*args)
    assert n_active > 0  # the test exercises active constraints
    np.testing.assert_allclose(sol.x, du_ref, atol=1e-6)
    # the stacked objective has the dz-only constant terms that condensing moves into J0
    cost, _ = stacked_cost_and_rows(*args, du_ref.reshape(N_P, M))
    np.testing.assert_allclose(float(qp.objective(jnp.asarray(sol.x)) + J0), cost, rtol=1e-7)


def test_constraint_pattern_covers_every_nonzero():
    args = random_problem(3)
    lin, cons = args[0], args[-1]
    qp, _ = condense_jit(lin, sensitivities_jit(lin), *args[1:])
    pattern = constraint_pattern(cons, N_P)
    A = np.asarray(qp.A)
    assert pattern.shape == A.shape
    assert np.all(A[~pattern] == 0.0)
    # causality makes it strictly sparser than dense, and every allowed entry is used here
    assert 0 < pattern.sum() < pattern.size
    assert np.all(A[pattern] != 0.0)
