"""Linearization of a prediction model along an estimate trajectory (eq. 15-17).

With the estimate `z_hat: (N_p+1, N)`, `u_hat: (N_p, m)` and `z = z_hat + dz`, `u = u_hat + du`,
`y = y_hat + dy`, the first-order model is

    dz_{k+1} = A_k dz_k + B_k du_k + c_k,    c_k = f(z_hat_k, u_hat_k) - z_hat_{k+1},
    dz_0 = lift(x0) - z_hat_0,               dy_k = C_k dz_k,   y_hat_k = h(z_hat_k).

The defects `c_k` vanish once the estimate is a trajectory of the model. For the KBM
`A_k = A + sum_j u_hat_{j,k} H_j` and `B_k = B + [H_1 z_hat_k, ..., H_m z_hat_k]` (eq. 16) and
`C_k = C = [I, 0]`, all in closed form over the whole horizon at once; for any other model
the Jacobians come from `jax.jacfwd`: each is a method of the model
(`AbstractLiftedModel.linearize_dynamics`, `linearize_output`).
"""

import equinox as eqx
import jax

from ..models import AbstractLiftedModel, step_jacobians

__all__ = ["Linearization", "linearize", "step_jacobians"]


class Linearization(eqx.Module):
    """The model linearized along an estimate (module docstring).

    **Fields:** `A: (N_p, N, N)`, `B: (N_p, N, m)`, `c: (N_p, N)`, `dz0: (N,)`,
    `C: (N_p+1, n_y, N)` or, for a linear output map, `(n_y, N)`; `y_hat: (N_p+1, n_y)`;
    `leading_output` (static): `C = [I, 0]`, the output is the first `n_y` lifted coordinates.
    """

    A: jax.Array
    B: jax.Array
    c: jax.Array
    dz0: jax.Array
    C: jax.Array
    y_hat: jax.Array
    leading_output: bool = eqx.field(static=True, default=False)


def linearize(model: AbstractLiftedModel, x0: jax.Array, z_hat: jax.Array, u_hat: jax.Array,
              z0: jax.Array | None = None) -> Linearization:
    """Linearize `model` along `(z_hat: (N_p+1, N), u_hat: (N_p, m))` from the measured state
    `x0: (n_x,)`, or its lifted state `z0 = model.lift(x0)` if given (a step's later iterations
    reuse it)."""
    dz0 = (model.lift(x0) if z0 is None else z0) - z_hat[0]
    A, B, c = model.linearize_dynamics(z_hat, u_hat)
    C, y_hat, leading_output = model.linearize_output(z_hat)
    return Linearization(A, B, c, dz0, C, y_hat, leading_output=leading_output)
