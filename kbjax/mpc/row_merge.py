"""The repeated constraint rows of a move-blocked QP, merged into one row each.

With move blocking (`condense`, `MPCConfig.moves`) an input row that does not involve the
outputs (`E` row zero: a bound or a linear combination of the inputs) has the same
coefficients at every stage of a block: `F dv_b`, with bounds `lower - F u_hat_k <= F dv_b <=
upper - F u_hat_k` that differ by stage. Those rows are one constraint with the tightest of their
bounds, `max_k (lower - F u_hat_k) <= F dv_b <= min_k (upper - F u_hat_k)`: the merged QP has
the same feasible set and the same solution, with fewer rows. At 80 steps with 12 moves and the
tractor-trailer's two input bounds, `condense`'s 400 rows become 264.

The duals stay in `condense`'s layout (what the warm start shifts by one stage,
`dual_shift_order`): `merge` sums a group's duals into its merged row, `spread_duals` gives a
merged row's dual to the rows of its group that attain the binding bound (split evenly among
ties), so that `A' y` and the multipliers' signs are those of the merged solution.
"""

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .condense import QP, stage_blocks

if TYPE_CHECKING:
    from .problem import Constraints

__all__ = ["repeated_row_groups", "merge", "spread_duals"]


def repeated_row_groups(constraints: "Constraints", horizon: int,
                        blocks: tuple[int, ...] | None) -> tuple[int, ...] | None:
    """`(n_c,)`: the merged row of each of `condense`'s rows (merged rows numbered in order of
    their first row), or `None` when no row repeats (full resolution, or every input row
    involves the outputs)."""
    if blocks is None:
        return None
    n_in = constraints.n_input_rows
    input_only = ~np.any(np.asarray(constraints.E)[:n_in] != 0, axis=1)
    if not input_only.any():
        return None
    block = stage_blocks(horizon, blocks)
    keys = [("in", int(block[k]) if input_only[r] else (k,), r) for k in range(horizon) for r in range(n_in)]
    keys += [("out", i) for i in range(constraints.n_output_rows * horizon)]
    index: dict[tuple, int] = {}
    groups = tuple(index.setdefault(key, len(index)) for key in keys)
    return None if len(index) == len(groups) else groups


def merge(qp: QP, y: jax.Array, groups: tuple[int, ...]) -> tuple[QP, jax.Array]:
    """The merged QP of one problem (module docstring) and its dual warm start: the sum of
    each group's duals `y: (n_c,)`. Returns `(QP with (n_g, n) rows, (n_g,))`."""
    firsts = np.unique(np.asarray(groups), return_index=True)[1]  # a group's first row, by group
    g, n_g = jnp.asarray(groups), len(firsts)
    lower = jax.ops.segment_max(qp.l, g, n_g)
    upper = jax.ops.segment_min(qp.u, g, n_g)
    return QP(qp.P, qp.q, qp.A[firsts], lower, upper), jax.ops.segment_sum(y, g, n_g)


def spread_duals(qp: QP, merged: QP, y: jax.Array, groups: tuple[int, ...]) -> jax.Array:
    """`(n_c,)` duals of `qp` (one problem, `condense`'s rows) from those `y: (n_g,)` of its
    `merged` QP: a positive (upper) dual goes to the rows whose upper bound is the merged one,
    a negative (lower) dual to those whose lower bound is, split evenly among ties."""
    g = jnp.asarray(groups)
    n_g = merged.l.shape[0]
    at_upper = (qp.u == merged.u[g]).astype(y.dtype)
    at_lower = (qp.l == merged.l[g]).astype(y.dtype)
    share_upper = at_upper / jnp.maximum(jax.ops.segment_sum(at_upper, g, n_g), 1.0)[g]
    share_lower = at_lower / jnp.maximum(jax.ops.segment_sum(at_lower, g, n_g), 1.0)[g]
    y_rows = y[g]
    return jnp.where(y_rows > 0, y_rows * share_upper, y_rows * share_lower)
