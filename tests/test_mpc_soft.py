"""Soft output rows solved through hard QPs (`kbjax.mpc.qp.ExactPenaltyBackend`) against the softened QP
solved by OSQP to tight tolerances (the QP built here in numpy), and the soft controllers that
use it."""

import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from helpers import CONTROLLER_HORIZON as HORIZON
from helpers import CONTROLLER_M as M
from helpers import CONTROLLER_N as N
from helpers import stable_kbm, window

from kbjax.errors import InvalidInputError
from kbjax.montecarlo.batched import BatchedMPC
from kbjax.mpc import DAQPBackend, MPCConfig, constraints_from_system, kbmpc
from kbjax.mpc.condense import QP
from kbjax.mpc.qp import ExactPenaltyBackend, QPStatus
from kbjax.systems.base import LinearConstraints

N_VARS, N_HARD, N_SOFT = 6, 3, 8


def random_qp(rng, scale):
    """A hard QP of `N_VARS` variables: `N_HARD` box rows `|x_j| <= 1`, then `N_SOFT` random
    rows with random bounds; its linear term `scale` times a random vector pushes the
    unconstrained minimizer out of the soft rows."""
    G = rng.normal(size=(N_VARS, N_VARS))
    P = G @ G.T + 0.5 * np.eye(N_VARS)
    A = np.concatenate([np.eye(N_HARD, N_VARS), rng.normal(size=(N_SOFT, N_VARS))])
    centre, width = rng.normal(scale=0.3, size=N_SOFT), rng.uniform(0.1, 1.0, N_SOFT)
    l = np.concatenate([-np.ones(N_HARD), centre - width])
    u = np.concatenate([np.ones(N_HARD), centre + width])
    l[N_HARD + 1] = -np.inf  # a one-sided row
    return QP(P, scale * rng.normal(size=N_VARS), A, l, u)


def reference(qp, rho, sigma):
    """The softened QP (`[x, s_plus, s_minus]`, cost `+ rho (s_plus + s_minus) + sigma
    (s_plus^2 + s_minus^2)`, soft rows `l <= a x + s_plus - s_minus <= u`) built in numpy and
    solved by OSQP, polished: `(x, y)` in OSQP's sign convention."""
    n, n_s = N_VARS, N_SOFT
    P = np.zeros((n + 2 * n_s, n + 2 * n_s))
    P[:n, :n], P[n:, n:] = qp.P, 2 * sigma * np.eye(2 * n_s)
    q = np.concatenate([qp.q, np.full(2 * n_s, rho)])
    slack = np.zeros((N_HARD + n_s, 2 * n_s))
    slack[N_HARD:, :n_s], slack[N_HARD:, n_s:] = np.eye(n_s), -np.eye(n_s)
    A = np.block([[qp.A, slack], [np.zeros((2 * n_s, n)), np.eye(2 * n_s)]])
    l = np.concatenate([qp.l, np.zeros(2 * n_s)])
    u = np.concatenate([qp.u, np.full(2 * n_s, np.inf)])
    solver = osqp.OSQP()
    solver.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(A), np.maximum(l, -1e30), np.minimum(u, 1e30),
                 eps_abs=1e-11, eps_rel=1e-11, max_iter=200000, polishing=True, verbose=False)
    result = solver.solve()
    assert result.info.status_val == 1
    return result.x, result.y


def exact_penalty(rho, sigma, **options):
    soft_n, soft_c = N_VARS + 2 * N_SOFT, N_HARD + 3 * N_SOFT
    return ExactPenaltyBackend(DAQPBackend(N_VARS, np.ones((N_HARD + N_SOFT, N_VARS), bool)),
                               DAQPBackend(soft_n, np.ones((soft_c, soft_n), bool)), N_SOFT, rho, sigma, **options)


def test_exact_penalty_solves_the_softened_qp_on_random_problems_by_every_branch():
    """Random QPs, penalties from far below to far above the hard duals: the solution and the
    duals are the softened QP's (OSQP, polished), whether the hard QP is certified at once, the
    regions take more QPs, or the softened QP is solved (the fallback)."""
    rng = np.random.default_rng(0)
    branches = {"certified": 0, "rounds": 0, "fallback": 0}
    for trial in range(60):
        qp = random_qp(rng, scale=rng.choice([0.5, 3.0, 10.0]))
        rho, sigma = rng.choice([1e-2, 0.3, 3.0, 100.0]), rng.choice([1e-3, 1.0, 30.0])
        backend = exact_penalty(rho, sigma, max_rounds=1 if trial % 4 == 0 else 8)
        sol = backend.solve_qp(qp, np.zeros(backend.n_c))
        x, y = reference(qp, rho, sigma)
        assert sol.status == QPStatus.SOLVED
        np.testing.assert_allclose(sol.x, x, atol=1e-6 * max(1.0, np.abs(x).max()))
        np.testing.assert_allclose(sol.y, y, atol=1e-6 * max(1.0, np.abs(y).max()))
        branch = "fallback" if backend.fell_back else "certified" if backend.rounds == 1 else "rounds"
        branches[branch] += 1
    assert min(branches.values()) >= 5, branches


def test_a_certified_hard_solution_has_zero_slacks_and_the_hard_duals():
    """A penalty above every hard dual: one QP, the hard QP's solution with zero slacks."""
    rng = np.random.default_rng(1)
    qp = random_qp(rng, scale=3.0)
    hard = DAQPBackend(N_VARS, np.ones((N_HARD + N_SOFT, N_VARS), bool)).solve_qp(qp, np.zeros(N_HARD + N_SOFT))
    assert hard.status == QPStatus.SOLVED and np.abs(hard.y[N_HARD:]).max() > 1e-3  # a soft row is active
    backend = exact_penalty(2.0 * np.abs(hard.y).max(), 1.0)
    sol = backend.solve_qp(qp, np.zeros(backend.n_c))
    assert backend.rounds == 1 and not backend.fell_back
    np.testing.assert_array_equal(sol.x[:N_VARS], hard.x)
    np.testing.assert_array_equal(sol.x[N_VARS:], 0.0)
    np.testing.assert_array_equal(sol.y[: N_HARD + N_SOFT], hard.y)


def test_the_warm_start_duals_choose_the_regions():
    """Started from the duals of its own solution, a problem whose soft rows are violated is
    certified at its first QP."""
    rng = np.random.default_rng(2)
    qp = random_qp(rng, scale=10.0)
    backend = exact_penalty(0.3, 1.0)
    sol = backend.solve_qp(qp, np.zeros(backend.n_c))
    assert backend.rounds > 1 and np.max(sol.x[N_VARS:]) > 1e-3
    again = backend.solve_qp(qp, sol.y)
    assert backend.rounds == 1 and not backend.fell_back
    np.testing.assert_allclose(again.x, sol.x, atol=1e-9)


@pytest.mark.parametrize("max_rounds", [1, 8])
def test_an_infeasible_hard_qp_is_solved_from_the_rows_the_zero_increment_violates(max_rounds):
    """A soft row no input can satisfy (`x_0 >= 2` with `|x_0| <= 1`): the hard QP is
    infeasible; the QP with that row in its violated region is solved (or, with one QP allowed,
    the softened QP), with the violation as its slack."""
    rng = np.random.default_rng(3)
    qp = random_qp(rng, scale=0.5)
    qp = QP(qp.P, qp.q, qp.A.copy(), qp.l.copy(), qp.u.copy())
    qp.A[N_HARD], qp.l[N_HARD], qp.u[N_HARD] = np.eye(N_VARS)[0], 2.0, 3.0
    backend = exact_penalty(100.0, 1.0, max_rounds=max_rounds)
    sol = backend.solve_qp(qp, np.zeros(backend.n_c))
    x, y = reference(qp, 100.0, 1.0)
    assert sol.status == QPStatus.SOLVED and backend.fell_back == (max_rounds == 1)
    np.testing.assert_allclose(sol.x, x, atol=1e-6)
    np.testing.assert_allclose(sol.y, y, atol=1e-6 * np.abs(y).max())
    assert sol.x[N_VARS] == pytest.approx(1.0, abs=1e-6)  # s_plus of the row: 2 - x_0 with x_0 = 1


def test_exact_penalty_checks_its_sizes():
    with pytest.raises(InvalidInputError, match="soft must be"):
        ExactPenaltyBackend(DAQPBackend(2, np.ones((3, 2), bool)), DAQPBackend(2, np.ones((3, 2), bool)), 1, 1.0, 1.0)
    with pytest.raises(InvalidInputError, match="weight and quadratic"):
        exact_penalty(0.0, 1.0)
    with pytest.raises(InvalidInputError, match="packed QP data"):
        exact_penalty(1.0, 1.0).update(np.zeros(3))


def soft_controllers(weight):
    """K-BMPC of the bilinear test model with the soft output row `|y_0| <= 0.2` (the reference
    asks for 0.5): by default (DAQP) and with OSQP on the softened QP to tight tolerances."""
    model = stable_kbm()
    rows = constraints_from_system(model.lifting.system,
                                   output_constraints=LinearConstraints(np.eye(1, N), [-0.2], [0.2], ("y0",)))
    config = MPCConfig(horizon=HORIZON, Q=np.ones(N), R=1e-2 * np.ones(M), Q_N=np.ones(N), iter_max=1,
                       defect_tol=None, soft_output_weight=weight, soft_output_quadratic=1.0)
    tight = {"eps_abs": 1e-11, "eps_rel": 1e-11, "max_iter": 200000, "polishing": True}
    return model, kbmpc(model, config, rows, domain=None), kbmpc(model, config, rows, osqp_settings=tight, domain=None)


@pytest.mark.parametrize("weight", [0.05, 50.0])
def test_soft_kbmpc_solves_through_hard_qps_and_steps_as_osqp_on_the_softened_qp(weight):
    """The default soft K-BMPC loads QPs of the increment alone (its backend says so in the
    controller's repr) and applies OSQP's inputs on the softened QP: with a penalty below the
    row's duals (the plans violate it: region QPs) and above them (the hard QP certified)."""
    model, daqp_ctrl, osqp_ctrl = soft_controllers(weight)
    backend = daqp_ctrl.backend
    assert isinstance(backend, ExactPenaltyBackend) and backend.loaded_shape() == (HORIZON * M, (M + 1) * HORIZON)
    assert "ExactPenaltyBackend" in repr(daqp_ctrl) and "OSQPBackend" in repr(osqp_ctrl)
    assert backend.n_c == osqp_ctrl.backend.n_c
    z_ref = np.full((40, N), 0.5)
    x = np.array([0.1, -0.2, 0.1, 0.4])
    states = daqp_ctrl.init(x), osqp_ctrl.init(x)
    rounds, slacks = [], []
    for t in range(12):
        (u, s_daqp, info), (u_osqp, s_osqp, info_osqp) = (ctrl.step(state, x, window(z_ref, t)) for ctrl, state
                                                          in zip((daqp_ctrl, osqp_ctrl), states, strict=True))
        assert info.qp_failures == 0 and info_osqp.qp_failures == 0
        np.testing.assert_allclose(u, u_osqp, atol=1e-6)
        assert info.slack == pytest.approx(info_osqp.slack, abs=1e-6)
        rounds.append(backend.rounds)
        slacks.append(info.slack)
        states = s_daqp, s_osqp
        x = np.asarray(model.step(jnp.asarray(x), jnp.asarray(u)))
    assert not backend.fell_back
    if weight < 1:
        assert max(slacks) > 1e-2 and max(rounds) > 1
    else:
        assert max(slacks) < 1e-9 and rounds == [1] * 12


def test_soft_kbmpc_from_beyond_the_constraints_needs_no_softened_qp():
    """From `y_0 = 1.5` (the row bounds it at 0.2: no input brings it inside at the next stage,
    the hard QP is infeasible) the first step takes the hard QP and the QP of the violated rows,
    not the softened QP, and applies OSQP's input on the softened QP."""
    model, daqp_ctrl, osqp_ctrl = soft_controllers(50.0)
    x = np.array([1.5, 0.0, 0.0, 0.0])
    z_ref = np.full((40, N), 0.5)
    states = daqp_ctrl.init(x), osqp_ctrl.init(x)
    for t in range(4):
        (u, s_daqp, info), (u_osqp, s_osqp, _) = (ctrl.step(state, x, window(z_ref, t)) for ctrl, state
                                                  in zip((daqp_ctrl, osqp_ctrl), states, strict=True))
        assert (daqp_ctrl.backend.rounds, daqp_ctrl.backend.fell_back) == ((2 if t == 0 else 1), False)
        assert info.slack > 1e-2
        np.testing.assert_allclose(u, u_osqp, atol=1e-6)
        states = s_daqp, s_osqp
        x = np.asarray(model.step(jnp.asarray(x), jnp.asarray(u)))


def test_the_batched_engine_still_refuses_soft_output_rows():
    _, daqp_ctrl, _ = soft_controllers(1.0)
    with pytest.raises(InvalidInputError, match="soft_output_weight must be None"):
        BatchedMPC.from_controller(daqp_ctrl)
