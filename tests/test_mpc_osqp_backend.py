"""The OSQP backend: fixed CSC pattern with explicit zeros, updates, statuses, warm starts.

References: the KKT conditions of the QP checked directly, and OSQP set up from scratch on the
same data (no fixed pattern, no update)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from kbjax.errors import InvalidInputError
from kbjax.mpc.condense import QP, dual_shift_order
from kbjax.mpc.osqp_backend import OSQPBackend
from kbjax.mpc.problem import Constraints
from kbjax.mpc.qp import QPStatus

TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 100000}


def random_qp(rng, n=6, n_c=8, pattern=None):
    S = rng.normal(size=(n, n))
    P = S @ S.T + 0.1 * np.eye(n)
    A = rng.normal(size=(n_c, n)) * (1.0 if pattern is None else pattern)
    x_feasible = 0.1 * rng.normal(size=n)
    l, u = A @ x_feasible - rng.uniform(0.1, 0.5, n_c), A @ x_feasible + rng.uniform(0.1, 0.5, n_c)
    u[0] = np.inf
    return QP(*(jnp.asarray(a) for a in (P, 3 * rng.normal(size=n), A, l, u)))


def test_updates_solve_each_qp_like_a_fresh_osqp():
    rng = np.random.default_rng(0)
    pattern = rng.uniform(size=(8, 6)) < 0.6
    backend = OSQPBackend(6, pattern, **TIGHT)
    y = np.zeros(8)
    for _ in range(4):  # the same workspace, new numbers every time (some entries exactly zero)
        qp = random_qp(rng, pattern=pattern)
        sol = backend.solve_qp(qp, y)
        assert sol.status == QPStatus.SOLVED and sol.status_name == "solved"
        fresh = osqp.OSQP()
        A = np.asarray(qp.A)
        fresh.setup(sp.csc_matrix(np.triu(np.asarray(qp.P))), np.asarray(qp.q), sp.csc_matrix(A),
                    np.asarray(qp.l), np.asarray(qp.u), verbose=False, **TIGHT)
        ref = fresh.solve(raise_error=False)
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-7)
        # KKT: stationarity P x + q + A'y = 0, y > 0 only at the upper bound, < 0 at the lower
        P, q = np.asarray(qp.P), np.asarray(qp.q)
        np.testing.assert_allclose(P @ sol.x + q + A.T @ sol.y, 0.0, atol=1e-6)
        Ax = A @ sol.x
        assert np.all(Ax >= np.asarray(qp.l) - 1e-7) and np.all(Ax <= np.asarray(qp.u) + 1e-7)
        assert np.all(np.abs(sol.y[(Ax > np.asarray(qp.l) + 1e-6) & (Ax < np.asarray(qp.u) - 1e-6)]) < 1e-6)
        y = sol.y


def test_dual_warm_start_is_used():
    """A QP whose solution is x = 0 with active rows and known duals `y*`; the primal start is
    always 0 (an increment), so warm-starting from `y*` must be faster than from 0."""
    rng = np.random.default_rng(1)
    n, n_c = 6, 8
    S = rng.normal(size=(n, n))
    P, A = S @ S.T + 0.1 * np.eye(n), rng.normal(size=(n_c, n))
    y_star = np.array([1.0, -2.0, 0.5, -0.3, 0, 0, 0, 0])  # rows 0, 2 at u; 1, 3 at l
    l, u = -np.ones(n_c), np.ones(n_c)
    u[[0, 2]], l[[1, 3]] = 0.0, 0.0
    qp = QP(*(jnp.asarray(a) for a in (P, -A.T @ y_star, A, l, u)))
    backend = OSQPBackend(n, np.ones((n_c, n), bool), check_termination=1)
    cold = backend.solve_qp(qp, np.zeros(n_c))
    warm = backend.solve_qp(qp, y_star)
    assert cold.status == warm.status == QPStatus.SOLVED
    np.testing.assert_allclose(warm.x, 0.0, atol=1e-4)
    assert warm.iterations < cold.iterations


def test_infeasible_and_non_finite_qps_fail_without_raising():
    backend = OSQPBackend(2, np.ones((2, 2), bool))
    # x0 + x1 >= 1 and x0 + x1 <= -1
    qp = QP(jnp.eye(2), jnp.zeros(2), jnp.ones((2, 2)), jnp.array([1.0, -np.inf]), jnp.array([np.inf, -1.0]))
    sol = backend.solve_qp(qp, np.zeros(2))
    assert sol.status == QPStatus.PRIMAL_INFEASIBLE and sol.status_name == "primal infeasible"
    bad = QP(jnp.eye(2), jnp.array([np.nan, 0.0]), jnp.eye(2), -jnp.ones(2), jnp.ones(2))
    sol = backend.solve_qp(bad, np.zeros(2))
    assert sol.status == QPStatus.NON_FINITE_DATA and sol.status_name == "non-finite QP data"
    assert np.all(np.isfinite(sol.x))
    # a non-convex P is rejected at the update (OSQP's public wrapper would solve the previous QP)
    nonconvex = QP(-jnp.eye(2), jnp.zeros(2), jnp.eye(2), -jnp.ones(2), jnp.ones(2))
    sol = backend.solve_qp(nonconvex, np.zeros(2))
    assert sol.status == QPStatus.DATA_REJECTED and sol.status_name == "QP data rejected by OSQP"
    # the workspace still solves a good QP afterwards
    good = QP(jnp.eye(2), jnp.array([1.0, -1.0]), jnp.eye(2), -10 * jnp.ones(2), 10 * jnp.ones(2))
    sol = backend.solve_qp(good, np.zeros(2))
    assert sol.status == QPStatus.SOLVED
    np.testing.assert_allclose(sol.x, [-1.0, 1.0], atol=1e-4)


def test_dual_shift_order_moves_each_block_one_stage():
    horizon = 3
    # two input rows (u_0, u_1 in [-1, 1]) and one output row (y_0 <= 1)
    inputs = Constraints(np.zeros((2, 1)), np.eye(2), -np.ones(2), np.ones(2))
    both = Constraints(np.array([[0.0], [0.0], [1.0]]), np.vstack([np.eye(2), np.zeros((1, 2))]),
                       [-1, -1, -np.inf], [1, 1, 1])
    y = np.array([1, 2, 3, 4, 5, 6, 10, 20, 30.0])  # input rows (2 per stage), output rows (1)
    np.testing.assert_array_equal(y[dual_shift_order(both, horizon)], [3, 4, 5, 6, 5, 6, 20, 30, 30])
    np.testing.assert_array_equal(y[:6][dual_shift_order(inputs, horizon)], [3, 4, 5, 6, 5, 6])


def test_a_qp_of_other_sizes_is_refused():
    """The values are gathered by flat index: a QP of other sizes must not be read silently."""
    backend = OSQPBackend(2, np.ones((3, 2), bool))
    good = QP(jnp.eye(2), jnp.zeros(2), jnp.ones((3, 2)), -jnp.ones(3), jnp.ones(3))
    assert backend.solve_qp(good, np.zeros(3)).status == QPStatus.SOLVED
    for P, A in ((jnp.eye(3), jnp.ones((3, 2))), (jnp.eye(2), jnp.ones((2, 3))), (jnp.eye(2), jnp.ones((6,)))):
        with pytest.raises(InvalidInputError, match="the QP must have P"):
            backend.solve_qp(QP(P, jnp.zeros(2), A, -jnp.ones(3), jnp.ones(3)), np.zeros(3))


def test_packed_qp_solves_like_the_qp():
    """`QP.packed` (what a controller's jitted call hands to the host) and `solve_packed`: the
    same solution as `solve_qp` of the QP, jitted or not; its finiteness flag catches a NaN in any
    part (a NaN bound too; infinite bounds are allowed), and data of another size is refused."""
    rng = np.random.default_rng(3)
    pattern = rng.uniform(size=(8, 6)) < 0.6
    backend = OSQPBackend(6, pattern, **TIGHT)
    qp = random_qp(rng, pattern=pattern)
    packed = np.asarray(jax.jit(QP.packed)(qp))
    np.testing.assert_array_equal(packed, np.asarray(qp.packed()))
    assert packed.dtype == np.float64 and packed.shape == (6 * 6 + 8 * 6 + 6 + 2 * 8 + 1,) and packed[-1] == 1.0
    # two fresh workspaces (OSQP adapts its step size from solve to solve): the same numbers
    np.testing.assert_array_equal(backend.solve_packed(packed, np.zeros(8)).x,
                                  OSQPBackend(6, pattern, **TIGHT).solve_qp(qp, np.zeros(8)).x)
    for field, index in (("P", (0, 1)), ("A", (2, 3)), ("q", (4,)), ("l", (5,)), ("u", (1,))):
        broken = eqx.tree_at(lambda q, f=field: getattr(q, f), qp, getattr(qp, field).at[index].set(jnp.nan))
        assert broken.packed()[-1] == 0.0, field
        sol = backend.solve_packed(np.asarray(broken.packed()), np.zeros(8))
        assert sol.status == QPStatus.NON_FINITE_DATA and sol.status_name == "non-finite QP data", field
    with pytest.raises(InvalidInputError, match="packed QP data"):
        backend.solve_packed(packed[:-1], np.zeros(8))
