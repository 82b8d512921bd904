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


def linearize(model, x0, z_hat, u_hat, z0=None):
    """Linearize `model` (a `PredictionModel`) along `(z_hat: (N_p+1, N), u_hat: (N_p, m))`
    from the measured state `x0: (n_x,)`, or its lifted state `z0 = model.lift(x0)` if given
    (a step's later iterations reuse it). Returns a `Linearization`."""
    dz0 = (model.lift(x0) if z0 is None else z0) - z_hat[0]
    if isinstance(model, KBM):
        return _linearize_bilinear(model, dz0, z_hat, u_hat)
    (A, B), f = jax.vmap(lambda z, u: step_jacobians(model, z, u))(z_hat[:-1], u_hat)
    C, y_hat = jax.vmap(jax.jacfwd(lambda z: _twice(model.output(z)), has_aux=True))(z_hat)
    return Linearization(A, B, f - z_hat[1:], dz0, C, y_hat)


def _linearize_bilinear(model, dz0, z_hat, u_hat):
    """Eq. (16) for every stage at once: `jacfwd` would push N basis tangents through `A @ z`
    (N^3 work per stage). `A_k` is a multiply-add over the few inputs (one fused loop, not a
    product with an inner dimension of m)."""
    m, n_y = u_hat.shape[1], model.n_y
    z = z_hat[:-1]
    A = model.A + sum(u_hat[:, j, None, None] * model.H[j] for j in range(m))
    Hz = jnp.einsum("jnk,tk->tnj", model.H, z)  # [H_1 z_k, ..., H_m z_k]
    c = (jnp.einsum("nk,tk->tn", model.A, z) + u_hat @ model.B.T + jnp.einsum("tj,tnj->tn", u_hat, Hz)
         - z_hat[1:])
    N = z.shape[1]
    return Linearization(A, model.B + Hz, c, dz0, jnp.eye(n_y, N), z_hat[:, :n_y], leading_output=True)
