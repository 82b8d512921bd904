"""The JAX QP solver against OSQP 1.x (the `osqp` package) on random QPs of the MPC's size.

Every QP here has the condensed MPC's shape (`n = 40` variables, `m = 100` rows: 40 input box
rows, 60 dense rows with some equality, one-sided and free rows), so one compilation serves
all tests (tolerances and budgets are traced, not static); OSQP is set up fresh for each QP
with the same settings.
"""

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from helpers import QP_M as M
from helpers import QP_N as N
from helpers import QP_N_BOX as N_BOX
from helpers import QP_TIGHT as TIGHT
from helpers import osqp_solve, random_qp

from kbjax.errors import InvalidInputError
from kbjax.mpc import jax_qp
from kbjax.mpc.jax_qp import JaxQPSettings, WarmStart, solve_qp

SHORT = JaxQPSettings(max_iter=50)  # default tolerances, a small budget


def objective(qp, x):
    P, q = qp[:2]
    return 0.5 * x @ P @ x + q @ x


@pytest.fixture(scope="module")
def problems():
    rng = np.random.default_rng(0)
    return [random_qp(rng) for _ in range(200)]


@pytest.fixture(scope="module")
def solved(problems):
    """`(jax solutions, osqp results)` of the 200 QPs at eps = 1e-7, one jitted call each."""
    ours = [jax.tree.map(np.asarray, solve_qp(*qp, settings=TIGHT)) for qp in problems]
    return ours, [osqp_solve(qp, TIGHT) for qp in problems]


def test_agrees_with_osqp(problems, solved):
    ours, ref = solved
    assert all(r.info.status_val == osqp.SolverStatus.OSQP_SOLVED for r in ref)
    assert all(s.status == jax_qp.SOLVED for s in ours)
    err = np.array([np.linalg.norm(s.x - r.x) / np.linalg.norm(r.x) for s, r in zip(ours, ref)])
    assert np.mean(err < 1e-4) >= 0.99, np.sort(err)[-5:]
    y_err = np.array([np.linalg.norm(s.y - r.y) / np.linalg.norm(r.y) for s, r in zip(ours, ref)])
    assert np.mean(y_err < 1e-4) >= 0.99, np.sort(y_err)[-5:]
    f_ours = np.array([objective(qp, s.x) for qp, s in zip(problems, ours)])
    f_ref = np.array([r.info.obj_val for r in ref])
    np.testing.assert_allclose(f_ours, f_ref, rtol=1e-6, atol=1e-8)
    # The same algorithm step for step: the same iteration counts (the residual tests at every
    # 25th iteration decide them, so rounding differences could rarely shift one).
    same = np.mean([s.iterations == r.info.iter for s, r in zip(ours, ref)])
    assert same >= 0.9, same


def test_solution_is_feasible_and_optimal(problems, solved):
    """KKT conditions of the solution, independently of OSQP, including the equality rows and
    the rows with infinite bounds (whose duals must vanish)."""
    for qp, s in zip(problems, solved[0]):
        P, q, A, l, u = qp
        Ax = A @ s.x
        assert np.all(Ax >= l - 1e-5) and np.all(Ax <= u + 1e-5)
        np.testing.assert_allclose(Ax[-3:], l[-3:], atol=1e-5)
        np.testing.assert_allclose(P @ s.x + q + A.T @ s.y, 0.0, atol=1e-5)
        assert np.all(s.y[np.isneginf(l)] >= -1e-6) and np.all(s.y[np.isposinf(u)] <= 1e-6)
        assert s.primal_residual <= 1e-5 and s.dual_residual <= 1e-5


def test_vmap_equals_loop(problems, solved):
    batch = [np.stack(a) for a in zip(*problems[:8])]
    out = jax.vmap(lambda *qp: solve_qp(*qp, settings=TIGHT))(*batch)
    for i, s in enumerate(solved[0][:8]):
        np.testing.assert_allclose(out.x[i], s.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(out.y[i], s.y, rtol=0, atol=1e-9)
        assert out.status[i] == s.status and out.iterations[i] == s.iterations


def test_warm_start_from_solution(problems, solved):
    for qp, s, r in zip(problems[:5], *solved):
        warm = solve_qp(*qp, WarmStart(s.x, s.y), settings=TIGHT)
        assert warm.status == jax_qp.SOLVED
        assert warm.iterations == TIGHT.check_every < s.iterations  # one block of iterations
        np.testing.assert_allclose(warm.x, s.x, atol=1e-6)
        assert osqp_solve(qp, TIGHT, r.x, r.y).info.iter == warm.iterations


def test_rho_carries_over_like_an_osqp_workspace(problems):
    """A second QP solved from the first's adapted `rho` (`rho0 = sol.rho`) takes the steps of
    an OSQP workspace updated to it (which keeps its adapted `rho`)."""
    first, second = problems[1], problems[2]
    P, q, A, l, u = first
    solver = osqp.OSQP()
    solver.setup(P=sp.csc_matrix(np.triu(P)), q=q, A=sp.csc_matrix(A), l=l, u=u,
                 eps_abs=TIGHT.eps_abs, eps_rel=TIGHT.eps_rel, max_iter=TIGHT.max_iter,
                 polishing=False, verbose=False)
    assert solver.solve(raise_error=False).info.rho_updates > 0
    P, q, A, l, u = second
    solver.update(Px=sp.csc_matrix(np.triu(P)).data, Ax=sp.csc_matrix(A).data, q=q, l=l, u=u)
    solver.warm_start(x=np.zeros(N), y=np.zeros(M))
    ref = solver.solve(raise_error=False)
    s = solve_qp(*second, WarmStart(rho=solve_qp(*first, settings=TIGHT).rho), settings=TIGHT)
    assert s.iterations == ref.info.iter != solve_qp(*second, settings=TIGHT).iterations
    np.testing.assert_allclose(s.x, ref.x, atol=1e-9)


def test_primal_infeasible(problems):
    P, q, A, l, u = (a.copy() for a in problems[0])
    A[N_BOX] = A[N_BOX + 1]  # two rows with the same A and disjoint intervals
    l[N_BOX], u[N_BOX] = u[N_BOX + 1] + 1.0, u[N_BOX + 1] + 2.0
    l[N_BOX + 1] = -np.inf
    s = solve_qp(P, q, A, l, u, settings=TIGHT)
    ref = osqp_solve((P, q, A, l, u), TIGHT)
    assert ref.info.status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE
    assert s.status == jax_qp.PRIMAL_INFEASIBLE and s.iterations == ref.info.iter


def test_dual_infeasible(problems):
    """A direction `v` with `P v = 0`, `A v = 0` and `q'v < 0`: the cost is unbounded below."""
    P, q, A, l, u = problems[1]
    v = np.ones(N) / np.sqrt(N)
    proj = np.eye(N) - np.outer(v, v)
    P, A, q = proj @ P @ proj, A @ proj, q - (q @ v + 1.0) * v
    s = solve_qp(P, q, A, l, u, settings=TIGHT)
    ref = osqp_solve((P, q, A, l, u), TIGHT)
    assert ref.info.status_val == osqp.SolverStatus.OSQP_DUAL_INFEASIBLE
    assert s.status == jax_qp.DUAL_INFEASIBLE and s.iterations == ref.info.iter


def test_non_convex(problems):
    P, q, A, l, u = problems[2]
    s = solve_qp(P - 10.0 * np.eye(N), q, A, l, u, settings=TIGHT)
    assert s.status == jax_qp.NON_CVX and s.iterations == 0
    with pytest.raises(osqp.OSQPException):  # OSQP refuses it at setup
        osqp_solve((P - 10.0 * np.eye(N), q, A, l, u), TIGHT)


def test_budget(problems):
    """50 iterations are not enough at the default tolerances: the budget stops the solve with
    OSQP's status for it, at OSQP's iterate."""
    qp = problems[3]
    s = solve_qp(*qp, settings=SHORT)
    ref = osqp_solve(qp, SHORT)
    assert s.iterations == SHORT.max_iter == ref.info.iter
    assert s.status == ref.info.status_val
    assert s.status in (jax_qp.MAX_ITER_REACHED, jax_qp.SOLVED_INACCURATE)
    np.testing.assert_allclose(s.x, ref.x, atol=1e-9)


@pytest.mark.slow
def test_jit_equals_eager(problems):
    """The un-jitted run (every `lax` loop in Python) is the same computation. Slow: each
    primitive is compiled on its own the first time. To rounding: XLA fuses the products of
    the KKT inverse differently, and 50 iterations carry the difference (seen: 4e-10 relative)."""
    qp = problems[3]
    with jax.disable_jit():
        eager = solve_qp(*qp, settings=SHORT)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(solve_qp(*qp, settings=SHORT))):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)


def test_one_compilation_for_values_and_tolerances(problems):
    """New data, a warm start, other tolerances and another budget reuse the compiled solver."""
    solve_qp(*problems[4], settings=SHORT)
    before = jax_qp._solve._cache_size()
    solve_qp(*(jnp.asarray(a) for a in problems[5]), settings=SHORT)
    solve_qp(*problems[6], WarmStart(np.ones(N), np.ones(M)), settings=TIGHT)
    solve_qp(*problems[6], settings=JaxQPSettings(eps_abs=1e-5, eps_rel=0.0, max_iter=100))
    assert jax_qp._solve._cache_size() == before


def test_bad_arguments(problems):
    P, q, A, l, u = problems[0]
    with pytest.raises(InvalidInputError, match="A must have shape"):
        solve_qp(P, q, A[:, :-1], l, u)
    with pytest.raises(InvalidInputError, match="y0 must have shape"):
        solve_qp(P, q, A, l, u, WarmStart(y=np.zeros(3)))
    with pytest.raises(InvalidInputError, match="settings"):
        solve_qp(P, q, A, l, u, settings={"eps_abs": 1e-5})
    with pytest.raises(InvalidInputError, match="multiple of check_every"):
        JaxQPSettings(max_iter=30)
    with pytest.raises(InvalidInputError, match="alpha"):
        JaxQPSettings(alpha=2.0)
