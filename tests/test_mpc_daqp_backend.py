"""The DAQP backend: solutions, duals and statuses, and the controllers that solve with it.

References: OSQP set up from scratch on the same data at tolerance 1e-10, and the KKT
conditions of the QP checked directly."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from kbjax.closed_loop import run_closed_loop
from kbjax.errors import InvalidInputError
from kbjax.mpc import DAQPBackend, MPCConfig, OSQPBackend, kbmpc, lmpc, nmpc
from kbjax.mpc.condense import QP
from kbjax.mpc.qp import AbstractQPBackend, QPStatus, accepted
from kbjax.planning import plan

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "tractor_trailer_rho2"
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 100000}


def random_qp(rng: np.random.Generator, n: int = 8, n_c: int = 12) -> QP:
    """A strictly convex QP with a feasible box around a random point, some rows one-sided, and
    a cost that pulls the solution onto some of them."""
    S = rng.normal(size=(n, n))
    P = S @ S.T + 0.1 * np.eye(n)
    A = rng.normal(size=(n_c, n))
    x_feasible = 0.1 * rng.normal(size=n)
    l, u = A @ x_feasible - rng.uniform(0.05, 0.3, n_c), A @ x_feasible + rng.uniform(0.05, 0.3, n_c)
    u[0], l[1] = np.inf, -np.inf
    return QP(*(jnp.asarray(a) for a in (P, 5 * rng.normal(size=n), A, l, u)))


def osqp_reference(qp: QP) -> np.ndarray:
    solver = osqp.OSQP()
    solver.setup(sp.csc_matrix(np.triu(np.asarray(qp.P))), np.asarray(qp.q), sp.csc_matrix(np.asarray(qp.A)),
                 np.asarray(qp.l), np.asarray(qp.u), verbose=False, polishing=True, **TIGHT)
    result = solver.solve(raise_error=False)
    assert result.info.status_val == 1
    return result.x


def test_solutions_and_duals_satisfy_the_kkt_conditions_and_match_osqp():
    rng = np.random.default_rng(0)
    backend = DAQPBackend(8, np.ones((12, 8), bool))
    active_rows = 0
    for _ in range(20):
        qp = random_qp(rng)
        sol = backend.solve_qp(qp, np.zeros(12))
        assert sol.status == QPStatus.SOLVED and sol.status_name == "solved"
        P, q, A, l, u = (np.asarray(a) for a in (qp.P, qp.q, qp.A, qp.l, qp.u))
        np.testing.assert_allclose(sol.x, osqp_reference(qp), rtol=0, atol=1e-6)
        # stationarity with OSQP's sign convention; y > 0 only at an upper bound, < 0 at a lower one
        np.testing.assert_allclose(P @ sol.x + q + A.T @ sol.y, 0.0, atol=1e-9)
        Ax = A @ sol.x
        assert np.all(Ax >= l - 1e-7) and np.all(Ax <= u + 1e-7)
        assert np.all(sol.y[sol.y > 1e-9] >= 0) and np.all(np.abs(Ax - u)[sol.y > 1e-9] < 1e-7)
        assert np.all(np.abs(Ax - l)[sol.y < -1e-9] < 1e-7)
        active_rows += np.count_nonzero(np.abs(sol.y) > 1e-9)
    assert active_rows >= 20  # the cost pulls onto the bounds: the duals are exercised


def test_failures_are_statuses_not_exceptions():
    backend = DAQPBackend(2, np.ones((2, 2), bool))
    P, A = jnp.eye(2), jnp.array([[1.0, 0.0], [1.0, 0.0]])
    infeasible = QP(P, jnp.zeros(2), A, jnp.array([1.0, -jnp.inf]), jnp.array([jnp.inf, 0.0]))  # x0 >= 1, x0 <= 0
    sol = backend.solve_qp(infeasible, np.zeros(2))
    assert sol.status == QPStatus.PRIMAL_INFEASIBLE and not accepted(sol.status)
    nonconvex = QP(-P, jnp.ones(2), jnp.eye(2), -jnp.ones(2), jnp.ones(2))
    assert not accepted(backend.solve_qp(nonconvex, np.zeros(2)).status)
    nan = QP(P, jnp.array([jnp.nan, 0.0]), jnp.eye(2), -jnp.ones(2), jnp.ones(2))
    sol = backend.solve_qp(nan, np.ones(2))
    assert sol.status == QPStatus.NON_FINITE_DATA and np.all(sol.x == 0)


def test_bad_arguments_are_refused():
    with pytest.raises(InvalidInputError, match="unknown DAQP settings"):
        DAQPBackend(2, np.ones((2, 2), bool), eps_abs=1e-6)  # an OSQP setting
    with pytest.raises(InvalidInputError, match="A_pattern"):
        DAQPBackend(2, np.ones((2, 3), bool))
    with pytest.raises(InvalidInputError, match="packed QP data"):
        DAQPBackend(2, np.ones((2, 2), bool)).update(np.zeros(3))


@pytest.fixture(scope="module")
def shipped_kbm():  # noqa: ANN201 (the test module's fixture)
    if not (CHECKPOINT / "kbjax.json").is_file():
        pytest.skip("the default checkpoint is not in this checkout")
    from kbjax.checkpoint import load_model

    return load_model(CHECKPOINT)[0]


def test_controllers_pick_their_backend(shipped_kbm, tractor):
    assert isinstance(kbmpc(shipped_kbm).backend, DAQPBackend)
    assert isinstance(lmpc(tractor).backend, DAQPBackend)
    assert isinstance(kbmpc(shipped_kbm, osqp_settings=TIGHT).backend, OSQPBackend)
    assert isinstance(kbmpc(shipped_kbm, qp_backend=OSQPBackend).backend, OSQPBackend)
    assert isinstance(nmpc(tractor).backend, OSQPBackend)
    with pytest.raises(InvalidInputError, match="osqp_settings apply to OSQPBackend"):
        kbmpc(shipped_kbm, osqp_settings=TIGHT, qp_backend=DAQPBackend)
    with pytest.raises(InvalidInputError, match="AbstractQPBackend"):
        kbmpc(shipped_kbm, qp_backend=lambda *args, **kwargs: object())
    assert issubclass(DAQPBackend, AbstractQPBackend)


def test_kbmpc_with_daqp_follows_kbmpc_with_a_tight_osqp(shipped_kbm, tractor):
    """The same closed loop on the reverse-parking reference (60 steps, the plant's slip off the
    model's) with DAQP and with OSQP at 1e-10: the QPs' exact solutions, so the same states."""
    reference = plan("reverse_parking")
    params = tractor.make_params(mu=0.98, kappa=0.94)
    runs = [run_closed_loop(kbmpc(shipped_kbm, MPCConfig(horizon=20), **backend), tractor, reference.y,
                            reference.x0, params, reference.dt, steps=60)
            for backend in ({}, {"osqp_settings": TIGHT})]
    daqp_run, osqp_run = runs
    np.testing.assert_allclose(daqp_run.x, osqp_run.x, rtol=0, atol=1e-7)
    assert np.max(np.abs(daqp_run.x[-1] - daqp_run.x[0])) > 0.1  # the plant moved
    assert np.sum(daqp_run.failures) == 0
