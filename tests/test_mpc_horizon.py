"""Long look-ahead: move blocking (`MPCConfig.moves`), the terminal weight, and bad horizons.

References: the numpy stacked cost and rows of `helpers` (the linear model simulated stage by
stage) at the held increment; a numpy rollout of the bilinear model for a controller's plan; the
full-resolution controller for single-step blocks.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONDENSE_M as M
from helpers import CONDENSE_N_P as N_P
from helpers import (
    CONTROLLER_HORIZON,
    X0,
    assert_one_error_line,
    bilinear_reference,
    planner_like_reference,
    random_problem,
    row_offsets,
    run_cli,
    simulate_linear,
    stable_kbm,
    stacked_cost_and_rows,
    window,
)

from kbjax.cli._types import MOVES_HELP
from kbjax.closed_loop import reference_window
from kbjax.errors import InvalidInputError
from kbjax.montecarlo import batched
from kbjax.mpc import MPCConfig, kbmpc
from kbjax.mpc.condense import (
    Weights,
    condense,
    constraint_pattern,
    expand_moves,
    hessian_pattern,
    soften,
    state_sensitivities,
)
from kbjax.mpc.controllers import apply_increment, build_qp
from kbjax.mpc.problem import (
    DEFAULT_MOVES,
    FULL_RESOLUTION_UP_TO,
    LONG_TERMINAL_WEIGHT,
    PAPER_Q,
    TERMINAL_WEIGHT,
    move_blocks,
)
from kbjax.planning import save_reference
from kbjax.systems import TractorTrailer

TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 20000}
BLOCKS = (1, 3, 6)  # over CONTROLLER_HORIZON = 10 steps


def controller(model, moves):
    n = model.A.shape[0]
    config = MPCConfig(horizon=CONTROLLER_HORIZON, Q=np.ones(n), R=1e-3 * np.ones(2), Q_N=5 * np.ones(n),
                       iter_max=10, tol=1e-8, defect_tol=None, moves=moves)
    return kbmpc(model, config, osqp_settings=TIGHT)


@pytest.mark.parametrize("blocks", [(1, 2, 2), (2, 3), (5,)])
def test_blocked_qp_is_the_full_cost_and_rows_of_the_held_increment(blocks):
    """Condensing with move blocks: objective + J_0, constraint rows and lifted increments of
    the moves `dv` are the numpy stacked ones at the held increment `du = T dv`."""
    args = random_problem(2)
    lin, cons = args[0], args[-1]
    sens = jax.jit(state_sensitivities, static_argnames=("blocks",))(lin, blocks=blocks)
    lin, u_hat, y_ref, Q, R, Q_N, cons = args
    qp, J0 = jax.jit(condense, static_argnames=("blocks",))(lin, sens, u_hat, y_ref, Weights(Q, R, Q_N), cons,
                                                            blocks=blocks)
    assert qp.P.shape == (len(blocks) * M, len(blocks) * M)
    rng = np.random.default_rng(3)
    for _ in range(3):
        dv = rng.normal(size=len(blocks) * M)
        du = np.repeat(dv.reshape(-1, M), blocks, axis=0)
        np.testing.assert_array_equal(expand_moves(blocks, jnp.asarray(dv), N_P, M), du)
        cost, rows = stacked_cost_and_rows(*args, du)
        np.testing.assert_allclose(qp.objective(jnp.asarray(dv)) + J0, cost, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(qp.A) @ dv + row_offsets(qp, cons), rows, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(sens.dz(jnp.asarray(dv)), simulate_linear(lin, du), atol=1e-12)
    A = np.asarray(qp.A)
    assert not np.any((A != 0) & ~constraint_pattern(cons, N_P, blocks=blocks))
    soft = soften(qp, cons, N_P, 1.0, 1.0)
    assert not np.any((np.asarray(soft.A) != 0) & ~constraint_pattern(cons, N_P, soft=True, blocks=blocks))
    assert not np.any((np.asarray(soft.P) != 0) & ~hessian_pattern(cons, N_P, M, soft=True, blocks=blocks))


def test_single_step_blocks_equal_full_resolution_over_a_closed_loop():
    """`moves = N_p` (the blocked QP, one step per block) against full resolution: the same
    closed loop (the model as the plant) to 1e-6 relative at equal OSQP tolerances."""
    model = stable_kbm()
    z_ref, _ = bilinear_reference(model, 40)
    runs = []
    for moves in ("full", CONTROLLER_HORIZON):
        ctrl = controller(model, moves)
        x, state, xs = z_ref[0] + 0.05, ctrl.init(z_ref[0] + 0.05), []
        for t in range(30):
            u, state, info = ctrl.step(state, x, window(z_ref, t))
            assert info.qp_failures == 0 and info.moves == CONTROLLER_HORIZON
            x = np.asarray(model.step(jnp.asarray(x), jnp.asarray(u)))
            xs.append(x)
        runs.append(np.array(xs))
    assert ctrl.config.blocks == (1,) * CONTROLLER_HORIZON
    np.testing.assert_allclose(runs[1], runs[0], rtol=1e-6, atol=1e-6 * np.abs(runs[0]).max())


def test_blocked_plan_is_held_and_its_cost_is_the_rollout_cost():
    """A blocked controller's plan from `init` is piecewise constant over its blocks, and its
    reported cost is eq. (14) of a numpy rollout of the bilinear model under that plan."""
    model = stable_kbm()
    z_ref, _ = bilinear_reference(model, 20)
    ctrl = controller(model, BLOCKS)
    x = z_ref[0] + 0.1
    y_ref = window(z_ref, 0)
    plan, info = ctrl.solve(ctrl.init(x), x, y_ref)
    assert info.converged and info.moves == len(BLOCKS)
    u = np.asarray(plan.u_hat)
    starts = np.cumsum((0,) + BLOCKS[:-1])
    np.testing.assert_array_equal(u, np.repeat(u[starts], BLOCKS, axis=0))
    assert np.ptp(u[starts], axis=0).max() > 1e-3  # the blocks do differ
    A, B, H = (np.asarray(a) for a in (model.A, model.B, model.H))
    z, cost = x.copy(), 0.0
    Q, R, Q_N = (np.asarray(a) for a in (ctrl.config.Q, ctrl.config.R, ctrl.config.Q_N))
    for k, u_k in enumerate(u):
        z = A @ z + B @ u_k + sum(u_k[j] * H[j] @ z for j in range(len(u_k)))
        e = z - y_ref[k]
        cost += e @ (Q_N if k == len(u) - 1 else Q) @ e + u_k @ R @ u_k
    np.testing.assert_allclose(info.cost, cost, rtol=1e-6)


def test_batched_engine_builds_the_blocked_qp():
    """The batched engine's QP and increment with move blocks are `build_qp`'s and
    `apply_increment`'s."""
    model = stable_kbm()
    problem = controller(model, BLOCKS).problem
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=4))
    z_hat = jnp.asarray(0.1 * rng.normal(size=(CONTROLLER_HORIZON + 1, 4)))
    u_hat = jnp.asarray(0.1 * rng.normal(size=(CONTROLLER_HORIZON, 2)))
    y_ref = jnp.asarray(rng.normal(size=(CONTROLLER_HORIZON, 4)))
    qp, _, sens = jax.jit(build_qp)(problem, x, y_ref, z_hat, u_hat, x)
    ours, lin = jax.jit(batched._qp_at)(problem, x, x, y_ref, z_hat, u_hat)
    assert qp.P.shape == (2 * len(BLOCKS),) * 2
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(qp), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * float(jnp.max(jnp.abs(b))))
    dv = jnp.asarray(0.05 * rng.normal(size=2 * len(BLOCKS)))
    for a, b in zip(jax.jit(batched._apply)(problem, lin, z_hat, u_hat, dv),
                    jax.jit(apply_increment, static_argnums=4)(sens, z_hat, u_hat, dv, BLOCKS), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_default_parametrization_by_horizon():
    """Full resolution up to `FULL_RESOLUTION_UP_TO` steps (the paper's N_p = 20 unchanged),
    `DEFAULT_MOVES` moves beyond, single-step blocks first; stated by the controller."""
    assert MPCConfig(horizon=FULL_RESOLUTION_UP_TO).blocks is None
    assert MPCConfig().n_moves == 20 and MPCConfig().moves == "full"
    long = MPCConfig(horizon=80)
    assert long.n_moves == DEFAULT_MOVES and sum(long.blocks) == 80
    assert list(long.blocks) == sorted(long.blocks) and long.blocks[0] == 1
    assert MPCConfig(horizon=80, moves="full").blocks is None
    assert MPCConfig(horizon=80, moves=None).n_moves == 80
    assert move_blocks(7, 3) == (1, 3, 3) and move_blocks(5, (2, 3)) == (2, 3)
    ctrl = controller(stable_kbm(), BLOCKS)
    assert "moves=3" in repr(ctrl) and "[1, 3, 6]" in repr(ctrl)
    assert f"to {FULL_RESOLUTION_UP_TO} steps, {DEFAULT_MOVES} moves beyond" in MOVES_HELP  # the CLI's help says it


def test_default_terminal_weight_by_horizon():
    """`Q_N = 10 Q` up to `FULL_RESOLUTION_UP_TO` steps (the paper's), `100 Q` beyond; a given
    `Q_N` is kept at any horizon."""
    Q = np.asarray(PAPER_Q)
    for horizon, weight in ((1, TERMINAL_WEIGHT), (FULL_RESOLUTION_UP_TO, TERMINAL_WEIGHT),
                            (FULL_RESOLUTION_UP_TO + 1, LONG_TERMINAL_WEIGHT), (80, LONG_TERMINAL_WEIGHT)):
        np.testing.assert_array_equal(MPCConfig(horizon=horizon, Q=Q).Q_N, np.diag(weight * Q))
        np.testing.assert_array_equal(MPCConfig(horizon=horizon).for_system(TractorTrailer()).Q_N,
                                      np.diag(weight * Q))
    assert (TERMINAL_WEIGHT, LONG_TERMINAL_WEIGHT) == (10.0, 100.0)
    np.testing.assert_array_equal(MPCConfig(horizon=80, Q_N=3 * Q).Q_N, np.diag(3 * Q))


@pytest.mark.parametrize("kwargs", [
    {"horizon": 0}, {"horizon": -3}, {"horizon": 2.5}, {"horizon": 10, "moves": 0},
    {"horizon": 10, "moves": 11}, {"horizon": 10, "moves": (3, 3)}, {"horizon": 4, "moves": (2, 0, 2)},
    {"horizon": 4, "moves": (1.5, 2.5)}, {"horizon": 10, "moves": "coarse"}, {"horizon": 10, "moves": True},
    {"horizon": 10, "Q": np.ones(8), "Q_N": -np.ones(8)},
    {"horizon": 10, "Q": np.ones(2), "Q_N": [[1.0, 2.0], [2.0, 1.0]]},
])
def test_bad_horizon_moves_and_terminal_weight_are_refused(kwargs):
    with pytest.raises(InvalidInputError):
        MPCConfig(**kwargs)


def test_window_past_the_reference_repeats_its_last_sample():
    """A horizon longer than the reference: the window holds the reference's last sample."""
    y = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(reference_window(y, 0, 5), y[[1, 2, 2, 2, 2]])


@pytest.mark.parametrize("moves, words", [("0", ["--moves", "'0'"]), ("11", ["--moves", "[1, horizon = 10]"])])
def test_cli_refuses_moves_that_do_not_fit_the_horizon(capsys, tmp_path, tractor, moves, words):
    reference = tmp_path / "ref.npz"
    save_reference(reference, planner_like_reference(tractor, X0, 2))
    out = tmp_path / "r.json"
    code, _, err = run_cli(capsys, "track", "--reference", reference, "--controller", "lmpc", "--horizon", 10,
                           "--moves", moves, "--out", out)
    assert code == 2
    assert_one_error_line(err, *words)
    assert not out.exists()
