"""Merging the repeated input rows of a move-blocked QP (`kbjax.mpc.row_merge`), against OSQP
on the unmerged QP.

The QP is K-BMPC's (the shipped model, N_p = 12 with 4 moves: blocks (1, 1, 5, 5)) at an
estimate whose inputs vary within each block, so the stages of a block bound the move
differently and the merged bounds are the tightest of them; its cost pulls one move against
its bounds, so that a merged row is active at the solution.
"""

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from helpers import CHECKPOINT, X0, planner_like_reference

from kbjax.closed_loop import reference_window
from kbjax.mpc import MPCConfig, kbmpc
from kbjax.mpc.condense import QP
from kbjax.mpc.controllers import IterativeMPC, build_qp
from kbjax.mpc.row_merge import merge, repeated_row_groups, spread_duals
from kbjax.systems import TractorTrailer

HORIZON, MOVES = 12, 4


@pytest.fixture(scope="module")
def blocked_qp(tractor: TractorTrailer) -> tuple[IterativeMPC, QP]:
    if not (CHECKPOINT / "kbjax.json").is_file():
        pytest.skip("the default checkpoint is not in this checkout")
    from kbjax.checkpoint import load_model

    controller = kbmpc(load_model(CHECKPOINT)[0], MPCConfig(horizon=HORIZON, moves=MOVES))
    problem = controller.problem
    reference = planner_like_reference(tractor, X0, 8)
    state = controller.init(reference.x0)
    rng = np.random.default_rng(1)
    u_hat = jnp.asarray(np.clip(0.4 * rng.standard_normal(state.u_hat.shape), -0.8, 0.8))
    x = jnp.asarray(reference.x0)
    z0 = problem.model.lift(x)
    qp, _, _ = jax.jit(build_qp)(problem, x, jnp.asarray(reference_window(reference.y, 3, HORIZON)), state.z_hat,
                                 u_hat, z0)
    push = np.zeros(qp.q.shape)
    push[4] = 3.0  # the cost pulls the third move's first input against one of its bounds
    return controller, QP(qp.P, qp.q - qp.P @ push, qp.A, qp.l, qp.u)


def _osqp(qp, eps=1e-10):
    solver = osqp.OSQP()
    P, q, A, l, u = (np.asarray(a) for a in (qp.P, qp.q, qp.A, qp.l, qp.u))
    solver.setup(P=sp.csc_matrix(np.triu(P)), q=q, A=sp.csc_matrix(A), l=l, u=u, eps_abs=eps, eps_rel=eps,
                 max_iter=200000, polishing=False, verbose=False)
    result = solver.solve()
    assert result.info.status == "solved"
    return result.x, result.y


def test_groups_merge_the_input_rows_of_each_block(blocked_qp):
    controller, qp = blocked_qp
    constraints, blocks = controller.problem.constraints, controller.problem.blocks
    assert blocks == (1, 1, 5, 5)
    n_in, n_out = constraints.n_input_rows, constraints.n_output_rows
    groups = np.asarray(repeated_row_groups(constraints, HORIZON, blocks))
    assert groups.shape == (qp.A.shape[0],) == (HORIZON * (n_in + n_out),)
    assert len(set(groups)) == len(blocks) * n_in + HORIZON * n_out
    for g in set(groups):  # a group's rows have the same coefficients
        rows = np.asarray(qp.A)[groups == g]
        np.testing.assert_array_equal(rows, np.broadcast_to(rows[0], rows.shape))
    assert repeated_row_groups(constraints, HORIZON, None) is None


def test_merged_qp_has_the_solution_and_the_duals_of_the_full_one(blocked_qp):
    controller, qp = blocked_qp
    groups = repeated_row_groups(controller.problem.constraints, HORIZON, controller.problem.blocks)
    x_full, y_full = _osqp(qp)
    merged, y_sum = merge(qp, jnp.asarray(y_full), groups)
    assert merged.A.shape[0] < qp.A.shape[0]
    g = np.asarray(groups)
    # The bounds of a block's move are the tightest of its stages', which differ here.
    assert np.any(np.asarray(merged.u)[g] < np.asarray(qp.u) - 1e-3)
    assert np.any(np.asarray(merged.l)[g] > np.asarray(qp.l) + 1e-3)
    np.testing.assert_allclose(y_sum, jax.ops.segment_sum(jnp.asarray(y_full), jnp.asarray(g), merged.l.shape[0]))
    x_merged, y_merged = _osqp(merged)
    np.testing.assert_allclose(x_merged, x_full, rtol=0, atol=1e-7)
    y = np.asarray(spread_duals(qp, merged, jnp.asarray(y_merged), groups))
    P, q, A, l, u = (np.asarray(a) for a in (qp.P, qp.q, qp.A, qp.l, qp.u))
    np.testing.assert_allclose(P @ x_merged + q + A.T @ y, 0.0, atol=1e-7)
    Ax = A @ x_merged
    assert np.all(Ax >= l - 1e-7) and np.all(Ax <= u + 1e-7)
    active = np.abs(y) > 1e-6
    assert np.any(active & (np.bincount(g)[g] > 1))  # a merged row is active
    assert np.all(np.where(y > 1e-6, np.abs(u - Ax) < 1e-6, True))  # an upper dual sits on its upper bound
    assert np.all(np.where(y < -1e-6, np.abs(Ax - l) < 1e-6, True))
    np.testing.assert_allclose(jax.ops.segment_sum(jnp.asarray(y), jnp.asarray(g), merged.l.shape[0]), y_merged,
                               atol=1e-12)


def test_merge_is_exact_for_a_random_move(blocked_qp):
    """The merged rows hold a move exactly when all of its stages' rows do."""
    controller, qp = blocked_qp
    groups = repeated_row_groups(controller.problem.constraints, HORIZON, controller.problem.blocks)
    merged, _ = merge(qp, jnp.zeros(qp.l.shape), groups)
    A, l, u = (np.asarray(a) for a in (qp.A, qp.l, qp.u))
    A_m, l_m, u_m = (np.asarray(a) for a in (merged.A, merged.l, merged.u))
    x = np.random.default_rng(2).uniform(-1.5, 1.5, (2000,) + qp.q.shape)
    full = np.all((x @ A.T >= l) & (x @ A.T <= u), axis=1)
    ours = np.all((x @ A_m.T >= l_m) & (x @ A_m.T <= u_m), axis=1)
    np.testing.assert_array_equal(ours, full)
    assert 0 < full.sum() < len(full)
    assert isinstance(merged, QP)
