"""Condensing (dense QP in du) against the stacked formulation in (dz, du), on random data.

The reference is written independently with numpy loops: the linear model is simulated stage by
stage, the cost and the constraints evaluated term by term, and the stacked (sparse) QP with
the dynamics as equality constraints is solved by OSQP to high accuracy.
"""

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from kbjax.mpc.condense import condense, constraint_pattern, state_sensitivities
from kbjax.mpc.linearize import Linearization
from kbjax.mpc.osqp_backend import OSQPBackend
from kbjax.mpc.problem import Constraints
from kbjax.mpc.qp import QPStatus

N_P, N, M, N_Y = 5, 4, 2, 3
sensitivities_jit, condense_jit = jax.jit(state_sensitivities), jax.jit(condense)
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200000, "polishing": True}


def random_problem(seed, linear_output=False):
    rng = np.random.default_rng(seed)
    lin = Linearization(
        A=jnp.asarray(np.eye(N) + 0.3 * rng.normal(size=(N_P, N, N))),
        B=jnp.asarray(rng.normal(size=(N_P, N, M))),
        c=jnp.asarray(0.1 * rng.normal(size=(N_P, N))),
        dz0=jnp.asarray(0.1 * rng.normal(size=N)),
        C=jnp.asarray(rng.normal(size=(N_Y, N)) if linear_output else rng.normal(size=(N_P + 1, N_Y, N))),
        y_hat=jnp.asarray(rng.normal(size=(N_P + 1, N_Y))),
    )
    u_hat = jnp.asarray(0.3 * rng.normal(size=(N_P, M)))
    y_ref = jnp.asarray(rng.normal(size=(N_P, N_Y)))
    Lq = rng.normal(size=(N_Y, N_Y))
    Q = Lq @ Lq.T
    Q_N = 3.0 * Q
    R = np.diag(rng.uniform(0.1, 1.0, size=M))
    # rows: an input box, one mixed row (output and input), two output rows
    E = np.concatenate([np.zeros((M, N_Y)), rng.normal(size=(1, N_Y)), rng.normal(size=(2, N_Y))])
    F = np.concatenate([np.eye(M), rng.normal(size=(1, M)), np.zeros((2, M))])
    # Bounds of the mixed and output rows: just around their values at du = 0 (feasible), so
    # that some are active at the optimum; one side of two rows unbounded.
    args = (lin, u_hat, y_ref, jnp.asarray(Q), jnp.asarray(R), jnp.asarray(Q_N))
    _, rows = stacked_cost_and_rows(*args, Constraints(E, F, -np.ones(5), np.ones(5)),
                                    np.zeros((N_P, M)))
    n_in = M + 1
    per_row = [rows[: N_P * n_in].reshape(N_P, n_in)[:, M], *rows[N_P * n_in:].reshape(N_P, 2).T]
    lower = np.array([-1.0, -1.0, -np.inf] + [v.min() - 0.1 for v in per_row[1:]])
    upper = np.array([1.0, 1.0, per_row[0].max() + 0.1, per_row[1].max() + 0.1, np.inf])
    return (*args, Constraints(E, F, lower, upper))


def simulate_linear(lin, du):
    """`dz: (N_p+1, N)` of eq. (17) by a plain loop."""
    A, B, c = (np.asarray(a) for a in (lin.A, lin.B, lin.c))
    dz = [np.asarray(lin.dz0)]
    for k in range(N_P):
        dz.append(A[k] @ dz[-1] + B[k] @ du[k] + c[k])
    return np.array(dz)


def outputs(lin, dz):
    C = np.asarray(lin.C)
    C = np.broadcast_to(C, (N_P + 1, *C.shape)) if C.ndim == 2 else C
    return np.asarray(lin.y_hat) + np.einsum("kyn,kn->ky", C, dz)


def stacked_cost_and_rows(lin, u_hat, y_ref, Q, R, Q_N, cons, du):
    """Cost (eq. 14 without the k=0 term) and the values `E y_k + F u_k` in condense's order."""
    y = outputs(lin, simulate_linear(lin, du))
    u = np.asarray(u_hat) + du
    Q, R, Q_N = (np.asarray(a) for a in (Q, R, Q_N))
    cost = sum((y[k] - y_ref[k - 1]) @ (Q_N if k == N_P else Q) @ (y[k] - y_ref[k - 1])
               for k in range(1, N_P + 1)) + sum(u[k] @ R @ u[k] for k in range(N_P))
    n_in = cons.n_input_rows
    rows = [cons.E[:n_in] @ y[k] + cons.F[:n_in] @ u[k] for k in range(N_P)]
    rows += [cons.E[n_in:] @ y[k] for k in range(1, N_P + 1)]
    return cost, np.concatenate(rows)


def row_offsets(qp, cons):
    """`E y_k + F u_k - A du` per row: `lower - l` (or `upper - u` where `lower` is -inf)."""
    n_in = cons.n_input_rows
    tile = lambda b: np.concatenate([np.tile(b[:n_in], N_P), np.tile(b[n_in:], N_P)])  # noqa: E731
    lower, upper = tile(cons.lower), tile(cons.upper)
    finite = np.isfinite(lower)
    return np.where(finite, np.where(finite, lower, 0) - np.asarray(qp.l),
                    np.where(finite, 0, upper) - np.asarray(qp.u))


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
