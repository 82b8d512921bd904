"""Condensing the linearized MPC problem (eq. 17) into a dense QP in the input increments.

The decision variable is `du = vec(du_0, ..., du_{N_p-1})` (`n = N_p m`, stage-major). The
linear model of `linearize` gives the lifted increments `dz_k = Z_k du + w_k` (`Z_k` nonzero only
in the columns of `du_0 .. du_{k-1}`: causality), hence the outputs `y_k = y_lin_k + S_k du` with
`S_k = C_k Z_k`, `y_lin_k = y_hat_k + C_k w_k`. Substituting into the cost and the constraints
of `problem` gives

    min 1/2 du' P du + q' du   s.t.   l <= A du <= u,

`P = 2 (sum_k S_k' W_k S_k + R_bar)`, `q = 2 (sum_k S_k' W_k (y_lin_k - y^r_k) + R_bar u_hat)`
(`W_k = Q`, `W_Np = Q_N`), and the constant `J_0` such that `J(du) = 1/2 du'P du + q'du + J_0`.

Constraint rows, in this order: the input rows of `Constraints` at stages `0 .. N_p-1` (stage-
major), then its output rows at stages `1 .. N_p`. `constraint_pattern` gives the structurally
nonzero entries of `A`, so a sparse solver can be set up once with a fixed pattern.

Soft output rows (`soften`): the free slack `e` of each output row at each stage (`n_s =
n_output_rows N_p` of them, in the output rows' order) is split as `e = s_plus - s_minus`,
`s_plus, s_minus >= 0`, so that the exact penalty `rho |e|` is linear. The variables become
`[du, s_plus, s_minus]` (`N_p m + 2 n_s`), the output rows `l <= A_out du + s_plus - s_minus
<= u`, and the rows `s_plus >= 0`, `s_minus >= 0` (stage-major, `n_s` each) follow the hard
rows, whose layout is unchanged. The first `N_p m` entries of a solution are the increment.

Move blocking (`blocks`, `problem.move_blocks`): with block lengths `(L_0, .., L_{n_b-1})` the
increment is held over each block, `du = T dv`, `T = kron(M, I_m)` with `M: (N_p, n_b)` the 0/1
map of each stage to its block; the decision variable is `dv` (`n = n_b m`, block-major),
`Z_k` holds the columns of `Z_k T` and the QP is the one above in `dv` (`R_bar` becomes
`T' R_bar T`). Every stage keeps its tracking term and constraint rows (same rows, same order).
`blocks=None` is full resolution (`T = I`) and computes exactly what it did without blocking.
"""

from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .linearize import Linearization

if TYPE_CHECKING:
    from .problem import Constraints

__all__ = ["QP", "Sensitivities", "Weights", "StageProduct", "state_sensitivities", "linear_rollout", "condense",
           "n_slacks", "n_variables", "block_starts", "stage_blocks", "block_matrix", "expand_moves", "soften",
           "soften_rows",
           "hessian_pattern", "dual_shift_order", "constraint_pattern"]

StageProduct = Callable[[int, jax.Array], jax.Array]


class QP(eqx.Module):
    """`min 1/2 x'Px + q'x  s.t.  l <= A x <= u`: `P: (n, n)` symmetric, `q: (n,)`,
    `A: (n_c, n)`, `l, u: (n_c,)` (infinite entries allowed)."""

    P: jax.Array
    q: jax.Array
    A: jax.Array
    l: jax.Array
    u: jax.Array

    def objective(self, x: ArrayLike) -> jax.Array:
        return 0.5 * x @ self.P @ x + self.q @ x

    def packed(self) -> jax.Array:
        """The QP as one float64 array `[P, A, q, l, u, finite]` (`P`, `A` row-major; `finite`
        1.0 if `P`, `A`, `q` are finite and `l`, `u` have no NaN, else 0.0): a jitted step
        hands it to the host as one array (`OSQPBackend.solve_packed`; each array read costs
        a transfer)."""
        finite = (jnp.all(jnp.isfinite(self.P)) & jnp.all(jnp.isfinite(self.A)) & jnp.all(jnp.isfinite(self.q))
                  & ~jnp.any(jnp.isnan(self.l)) & ~jnp.any(jnp.isnan(self.u)))
        parts = (self.P.ravel(), self.A.ravel(), self.q, self.l, self.u, finite[None])
        return jnp.concatenate([a.astype(jnp.float64) for a in parts])

    @staticmethod
    def unpacked(data: np.ndarray, n: int, n_c: int) -> "QP":
        """The QP of `packed`'s layout `data: (n^2 + n_c n + n + 2 n_c + 1,)` (the flag left
        out): numpy float64 views of `data` (read-only if `data` is a jax result)."""
        data = np.asarray(data, np.float64)
        q_at = n * n + n_c * n
        return QP(data[: n * n].reshape(n, n), data[q_at : q_at + n], data[n * n : q_at].reshape(n_c, n),
                  data[q_at + n : q_at + n + n_c], data[q_at + n + n_c : -1])


class Sensitivities(eqx.Module):
    """Condensed linear model `dz_k = Z[k] du + w[k]`: `Z: (N_p+1, N, n)` (`n = N_p m`, or `n_b m`
    with move blocking: then `du` is the moves `dv`), `w: (N_p+1, N)`."""

    Z: jax.Array
    w: jax.Array

    def dz(self, du: ArrayLike) -> jax.Array:
        """Lifted increments `(N_p+1, N)` for the stacked input increment (or moves) `du: (n,)`."""
        return self.Z @ du + self.w


def n_variables(horizon: int, m: int, blocks: tuple[int, ...] | None = None) -> int:
    """`n`, the increment's variables: `N_p m`, or `n_b m` with move blocking (`blocks`)."""
    return m * (horizon if blocks is None else len(blocks))


def block_starts(horizon: int, blocks: tuple[int, ...] | None = None) -> np.ndarray:
    """`(N_p,)` bool: whether stage `k` is the first of its block (all, at full resolution)."""
    if blocks is None:
        return np.ones(horizon, bool)
    return np.isin(np.arange(horizon), np.cumsum((0,) + tuple(blocks[:-1])))


def stage_blocks(horizon: int, blocks: tuple[int, ...] | None = None) -> np.ndarray:
    """`(N_p,)` int: the block of each stage."""
    return np.cumsum(block_starts(horizon, blocks)) - 1


def block_matrix(horizon: int, blocks: tuple[int, ...] | None = None) -> np.ndarray:
    """`M: (N_p, n_b)`, the 0/1 map of each stage to its block (`du = (M kron I_m) dv`, module
    docstring); the identity at full resolution."""
    if blocks is None:
        return np.eye(horizon)
    return np.eye(len(blocks))[stage_blocks(horizon, blocks)]


def expand_moves(blocks: tuple[int, ...] | None, dv: jax.Array, horizon: int, m: int) -> jax.Array:
    """The increment `du: (N_p, m)` of the moves `dv: (n_b m,)` (each held over its block);
    `dv.reshape(N_p, m)` at full resolution."""
    if blocks is None:
        return dv.reshape(horizon, m)
    return dv.reshape(len(blocks), m)[stage_blocks(horizon, blocks)]


def _stage_product(lin, stage_product):
    return (lambda k, M: lin.A[k] @ M) if stage_product is None else stage_product


def state_sensitivities(lin: Linearization, stage_product: StageProduct | None = None,
                        output_rows: bool = False, blocks: tuple[int, ...] | None = None) -> Sensitivities:
    """`Sensitivities` of the linearization `lin` by forward recursion.

    `stage_product(k, M)` is `A_k M` (`lin.A[k] @ M` if omitted; a model's own product,
    `AbstractLiftedModel.stage_product`, avoids forming `A_k`). With `output_rows` and
    `lin.leading_output` (`C = [I, 0]`) only the `n_y` output rows of `Z` and `w` are kept, all
    that `condense` reads.

    The recursion is unrolled over the horizon; the free response `w_k` rides along as the
    last column of `[Z_k | w_k]`, which is only as wide as its nonzero columns (`k m + 1`):
    on CPU these small products are bound by the number of operations more than by flops.
    With move blocking (`blocks`, module docstring) the columns are those of the moves: a
    stage inside a block adds its `B_k` to its block's columns, and the width is at most
    `n_b m + 1`.
    """
    horizon, N, m = lin.B.shape
    n = n_variables(horizon, m, blocks)
    rows = lin.C.shape[0] if output_rows and lin.leading_output else N
    times_A = _stage_product(lin, stage_product)
    Zw = lin.dz0[:, None]  # columns du_0 .. du_{k-1} (the moves begun), then w_k
    # Each stage's columns are written into Z in place (one buffer, not a padded copy per stage).
    Z, w = jnp.zeros((horizon + 1, rows, n), lin.dz0.dtype), [lin.dz0[:rows]]
    for k, starts in enumerate(block_starts(horizon, blocks)):
        p = times_A(k, Zw)
        if starts:
            Zw = jnp.concatenate([p[:, :-1], lin.B[k], p[:, -1:] + lin.c[k][:, None]], axis=1)
        else:
            Zw = jnp.concatenate([p[:, : -1 - m], p[:, -1 - m : -1] + lin.B[k], p[:, -1:] + lin.c[k][:, None]],
                                 axis=1)
        Z = Z.at[k + 1, :, : Zw.shape[1] - 1].set(Zw[:rows, :-1])
        w.append(Zw[:rows, -1])
    return Sensitivities(Z, jnp.stack(w))


def linear_rollout(lin: Linearization, du: jax.Array, stage_product: StageProduct | None = None) -> jax.Array:
    """The lifted increments `dz: (N_p+1, N)` of the linear model (eq. 17) under the stacked
    input increment `du: (N_p m,)`: what `Sensitivities.dz(du)` gives, by a rollout (for when
    only the output rows of the sensitivities were kept); `stage_product` as for
    `state_sensitivities`."""
    horizon, _, m = lin.B.shape
    du = du.reshape(horizon, m)
    times_A = _stage_product(lin, stage_product)
    dz = [lin.dz0]
    for k in range(horizon):
        dz.append(times_A(k, dz[-1][:, None])[:, 0] + lin.B[k] @ du[k] + lin.c[k])
    return jnp.stack(dz)


class Weights(NamedTuple):
    """The cost's weights: `Q: (n_y, n_y)` on the outputs at steps 1 .. N_p-1, `R: (m, m)` on the
    inputs, `Q_N: (n_y, n_y)` on the output at the horizon's end (the terminal weight)."""

    Q: jax.Array
    R: jax.Array
    Q_N: jax.Array


def condense(lin: Linearization, sens: Sensitivities, u_hat: jax.Array, y_ref: jax.Array, weights: Weights,
             constraints: "Constraints", blocks: tuple[int, ...] | None = None) -> tuple[QP, jax.Array]:
    """The dense QP of the increment `du` (module docstring) and its constant `J_0`.

    **Arguments:** `lin` (`Linearization`), `sens` (its `Sensitivities`, of the same `blocks`),
    `u_hat: (N_p, m)`, `y_ref: (N_p, n_y)` (`y^r_1 .. y^r_Np`), `weights` (`Weights`: `Q, Q_N:
    (n_y, n_y)`, `R: (m, m)`), `constraints` (`Constraints`), `blocks` the move blocks (`None`: full
    resolution; else the QP is in the moves `dv`).

    **Returns:** `(QP, J_0)`.
    """
    Q, R, Q_N = weights
    horizon, m = u_hat.shape
    n = n_variables(horizon, m, blocks)
    if lin.leading_output:  # C = [I, 0]: a slice, not a product
        n_y = lin.C.shape[0]
        S, y_lin = sens.Z[:, :n_y], lin.y_hat + sens.w[:, :n_y]
    elif lin.C.ndim == 2:  # a linear output map: one product for the whole horizon
        S = jnp.einsum("yn,knd->kyd", lin.C, sens.Z)
        y_lin = lin.y_hat + sens.w @ lin.C.T
    else:
        S = jnp.einsum("kyn,knd->kyd", lin.C, sens.Z)  # (N_p+1, n_y, n)
        y_lin = lin.y_hat + jnp.einsum("kyn,kn->ky", lin.C, sens.w)
    n_y = y_lin.shape[1]
    e = y_lin[1:] - y_ref
    # W_k S_k and W_k e_k with W_k = Q, and Q_N at the last stage.
    WS = jnp.concatenate([jnp.einsum("ab,kbd->kad", Q, S[1:-1]), (Q_N @ S[-1])[None]])
    We = jnp.concatenate([e[:-1] @ Q, (e[-1] @ Q_N)[None]])
    S_flat, WS_flat = S[1:].reshape(horizon * n_y, n), WS.reshape(horizon * n_y, n)
    # The input weight R_bar = I (x) R and the input rows' selection I (x) F in the variables:
    # with move blocks (du = T dv, T = M (x) I), T' R_bar T = (M'M) (x) R = diag(block lengths) (x) R
    # and (I (x) F) T = M (x) F, formed without the (N_p m)-square products.
    M = block_matrix(horizon, blocks)
    Ru = u_hat @ R.T  # (N_p, m): R u_k
    J0 = jnp.sum(e * We) + jnp.sum(u_hat * Ru)
    R_bar = jnp.kron(jnp.asarray(np.diag(M.sum(axis=0)), R.dtype), R)
    P = 2.0 * (S_flat.T @ WS_flat + R_bar)
    q = 2.0 * (S_flat.T @ We.reshape(-1) + (jnp.asarray(M.T, Ru.dtype) @ Ru).reshape(-1))

    n_in = constraints.n_input_rows
    E_in, F_in, E_out = constraints.E[:n_in], constraints.F[:n_in], constraints.E[n_in:]
    # Input rows at k = 0..N_p-1: E S_k + F (selecting du_k); offsets E y_lin_k + F u_hat_k.
    F_sel = jnp.kron(jnp.asarray(M, F_in.dtype), F_in)
    A_in = jnp.einsum("ry,kyd->krd", E_in, S[:-1]).reshape(-1, n) + F_sel
    off_in = y_lin[:-1] @ E_in.T + u_hat @ F_in.T
    # Output rows at k = 1..N_p.
    A_out = jnp.einsum("ry,kyd->krd", E_out, S[1:]).reshape(-1, n)
    off_out = y_lin[1:] @ E_out.T
    offset = jnp.concatenate([off_in.reshape(-1), off_out.reshape(-1)])
    lower = jnp.concatenate([jnp.tile(constraints.lower[:n_in], horizon),
                             jnp.tile(constraints.lower[n_in:], horizon)])
    upper = jnp.concatenate([jnp.tile(constraints.upper[:n_in], horizon),
                             jnp.tile(constraints.upper[n_in:], horizon)])
    A = jnp.concatenate([A_in, A_out])
    return QP(0.5 * (P + P.T), q, A, lower - offset, upper - offset), J0


def n_slacks(constraints: "Constraints", horizon: int) -> int:
    """`n_s`, the number of free slacks of `soften` (one per output row and stage)."""
    return constraints.n_output_rows * horizon


def soften(qp: QP, constraints: "Constraints", horizon: int, weight: ArrayLike, quadratic: ArrayLike) -> QP:
    """`condense`'s `qp` with soft output rows (module docstring): the cost gains
    `weight (s_plus + s_minus) + quadratic (s_plus^2 + s_minus^2)` summed over the slacks, i.e.
    `rho |e| + sigma e^2` per row and stage (`s_plus s_minus = 0` at a solution)."""
    return soften_rows(qp, n_slacks(constraints, horizon), weight, quadratic)


def soften_rows(qp: QP, n_s: int, weight: ArrayLike, quadratic: ArrayLike) -> QP:
    """`soften` of the last `n_s` rows of `qp` (`P: (n, n)`, `A: (n_c, n)`): the QP of `n + 2 n_s`
    variables and `n_c + 2 n_s` rows of the module docstring."""
    n = qp.P.shape[0]
    hard_rows = qp.A.shape[0]
    first_out = hard_rows - n_s
    eye = jnp.eye(n_s)
    slack_cols = jnp.zeros((hard_rows, 2 * n_s)).at[first_out:].set(jnp.concatenate([eye, -eye], axis=1))
    A = jnp.concatenate([jnp.concatenate([qp.A, slack_cols], axis=1),
                         jnp.concatenate([jnp.zeros((2 * n_s, n)), jnp.eye(2 * n_s)], axis=1)])
    P = jnp.zeros((n + 2 * n_s, n + 2 * n_s)).at[:n, :n].set(qp.P)
    P = P.at[n:, n:].set(2.0 * quadratic * jnp.eye(2 * n_s))
    q = jnp.concatenate([qp.q, jnp.full(2 * n_s, weight, qp.q.dtype)])
    l = jnp.concatenate([qp.l, jnp.zeros(2 * n_s)])
    u = jnp.concatenate([qp.u, jnp.full(2 * n_s, jnp.inf)])
    return QP(P, q, A, l, u)


def hessian_pattern(constraints: "Constraints", horizon: int, m: int, soft: bool = False,
                    blocks: tuple[int, ...] | None = None) -> np.ndarray:
    """Boolean `(n, n)`: the entries of the QP's `P` that can be nonzero (the increment's block
    is dense; a slack only has its diagonal entry); `blocks` as for `condense`."""
    n = n_variables(horizon, m, blocks)
    if not soft:
        return np.ones((n, n), bool)
    n_all = n + 2 * n_slacks(constraints, horizon)
    pattern = np.eye(n_all, dtype=bool)
    pattern[:n, :n] = True
    return pattern


def dual_shift_order(constraints: "Constraints", horizon: int, soft: bool = False) -> np.ndarray:
    """`(n_c,)` indices that move the duals of `condense`'s rows (`soften`'s, if `soft`) one
    stage earlier within each block of rows (input, output and, if `soft`, the two slack
    blocks), the last stage repeated: `y[order]` is the warm start matching the shifted
    estimate of eq. (19)."""
    n_in, n_out = constraints.n_input_rows, constraints.n_output_rows
    blocks = [(n_in, n_in * horizon), (n_out, n_out * horizon)] + [(n_out, n_out * horizon)] * (2 * soft)
    order, start = [], 0
    for rows, size in blocks:
        index = np.arange(start, start + size)
        order.append(np.concatenate([index[rows:], index[size - rows :]]) if rows else index)
        start += size
    return np.concatenate(order)


def constraint_pattern(constraints: "Constraints", horizon: int, soft: bool = False,
                       blocks: tuple[int, ...] | None = None) -> np.ndarray:
    """Boolean `(n_c, n)`: the entries of `condense`'s `A` (`soften`'s, if `soft`) that can
    be nonzero; `blocks` as for `condense`.

    An input row at stage `k` depends on `du_j`, `j < k`, through `E` (if its `E` row is nonzero)
    and on `du_k` through the nonzero entries of its `F` row; an output row at stage `k` on
    `du_j`, `j < k` (and on its two slacks, if soft). With move blocking a move's column counts
    as `du_j` from the first stage `j` of its block on.
    """
    E, F = np.asarray(constraints.E), np.asarray(constraints.F)
    n_in, m = constraints.n_input_rows, F.shape[1]
    of_stage = stage_blocks(horizon, blocks)
    first = np.flatnonzero(block_starts(horizon, blocks))
    start = np.repeat(first, m)  # the first stage of each column's block
    column_block = np.repeat(np.arange(first.size), m)
    F_cols = np.tile(F[:n_in] != 0, first.size)
    rows = []
    for k in range(horizon):
        past = np.any(E[:n_in] != 0, axis=1)[:, None] & (start < k)[None]
        rows.append(past | ((column_block == of_stage[k])[None] & F_cols))
    for k in range(1, horizon + 1):
        rows.append(np.broadcast_to((start < k)[None], (E.shape[0] - n_in, start.size)))
    pattern = np.concatenate(rows)
    if not soft:
        return pattern
    n_s = n_slacks(constraints, horizon)
    eye = np.eye(n_s, dtype=bool)
    slack_cols = np.zeros((pattern.shape[0], 2 * n_s), bool)
    slack_cols[pattern.shape[0] - n_s:] = np.concatenate([eye, eye], axis=1)
    return np.block([[pattern, slack_cols], [np.zeros((2 * n_s, start.size), bool), np.eye(2 * n_s, dtype=bool)]])
