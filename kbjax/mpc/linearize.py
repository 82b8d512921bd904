"""Linearization of a prediction model along an estimate trajectory (eq. 15-17).

With the estimate `z_hat: (N_p+1, N)`, `u_hat: (N_p, m)` and `z = z_hat + dz`, `u = u_hat + du`,
`y = y_hat + dy`, the first-order model is

    dz_{k+1} = A_k dz_k + B_k du_k + c_k,    c_k = f(z_hat_k, u_hat_k) - z_hat_{k+1},
    dz_0 = lift(x0) - z_hat_0,               dy_k = C_k dz_k,   y_hat_k = h(z_hat_k).

The defects `c_k` vanish once the estimate is a trajectory of the model. For the KBM
`A_k = A + sum_j u_hat_{j,k} H_j` and `B_k = B + [H_1 z_hat_k, ..., H_m z_hat_k]` (eq. 16) and
`C_k = C = [I, 0]`, all in closed form over the whole horizon at once; for any other model
the Jacobians come from `jax.jacfwd` (`step_jacobians`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ..models import KBM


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


def step_jacobians(model, z, u):
    """`((df/dz: (N, N), df/du: (N, m)), f: (N,))`: the Jacobians of `model.step` at one
    `(z: (N,), u: (m,))` by `jax.jacfwd`, and the step itself from the same pass."""
    return jax.jacfwd(lambda z, u: _twice(model.step(z, u)), argnums=(0, 1), has_aux=True)(z, u)


def _twice(y):
    return y, y


def linearize(model, x0, z_hat, u_hat):
    """Linearize `model` (a `PredictionModel`) along `(z_hat: (N_p+1, N), u_hat: (N_p, m))`
    from the measured state `x0: (n_x,)`. Returns a `Linearization`."""
    dz0 = model.lift(x0) - z_hat[0]
    if isinstance(model, KBM):
        return _linearize_bilinear(model, dz0, z_hat, u_hat)
    (A, B), f = jax.vmap(lambda z, u: step_jacobians(model, z, u))(z_hat[:-1], u_hat)
    C, y_hat = jax.vmap(jax.jacfwd(lambda z: _twice(model.output(z)), has_aux=True))(z_hat)
    return Linearization(A, B, f - z_hat[1:], dz0, C, y_hat)


def _linearize_bilinear(model, dz0, z_hat, u_hat):
    """Eq. (16) for every stage at once, as plain matrix products: `jacfwd` would push N basis
    tangents through `A @ z` (N^3 work per stage) and XLA's small batched products are slow."""
    (horizon, m), N = u_hat.shape, z_hat.shape[1]
    z = z_hat[:-1]
    A = model.A + (u_hat @ model.H.reshape(m, N * N)).reshape(horizon, N, N)
    Hz = (z @ model.H.reshape(m * N, N).T).reshape(horizon, m, N)  # [H_j z_k]
    B = model.B + jnp.swapaxes(Hz, 1, 2)
    c = z @ model.A.T + u_hat @ model.B.T + jnp.einsum("kj,kjn->kn", u_hat, Hz) - z_hat[1:]
    n_y = model.n_y
    return Linearization(A, B, c, dz0, jnp.eye(n_y, N), z_hat[:, :n_y], leading_output=True)
