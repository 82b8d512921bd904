"""Fixed-step RK4 simulation with zero-order-hold inputs, for one trajectory or a batch.

`rk4_step` and `rollout` follow the systems' components-first layout (`x: (n_x, *batch)`), so
they serve one trajectory, a `vmap`, `grad`, or a whole batch at once. `simulate` is the
checked, jit-compiled batch entry point in the data layout `(K, S+1, n_x)`: it runs the batch
as `(n_x, K)` arrays inside one `lax.scan` over time, each trajectory with its own parameters.
"""

from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import InvalidInputError
from .systems.base import check_system
from .validation import check_array, check_positive

if TYPE_CHECKING:
    from .systems.base import ControlAffineSystem

__all__ = ["rk4_step", "rollout", "check_batch_params", "simulate"]


def rk4_step(system: "ControlAffineSystem", x: ArrayLike, u: ArrayLike, params: Any, dt: ArrayLike) -> jax.Array:
    """One RK4 step from `x: (n_x, *batch)` holding `u: (m, *batch)` for `dt` seconds."""
    f = lambda x: system.dynamics(x, u, params)  # noqa: E731
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout(system: "ControlAffineSystem", x0: ArrayLike, us: ArrayLike, params: Any, dt: ArrayLike) -> jax.Array:
    """States `(S+1, n_x, *batch)` from `x0: (n_x, *batch)` under `us: (S, m, *batch)`."""

    def step(x, u):
        x_next = rk4_step(system, x, u, params, dt)
        return x_next, x_next

    _, xs = jax.lax.scan(step, x0, us)
    return jnp.concatenate([x0[None], xs])


@eqx.filter_jit
def simulate_batch(system: "ControlAffineSystem", x0: ArrayLike, us: ArrayLike, params: Any,
                   dt: ArrayLike) -> jax.Array:
    """`simulate` without its checks: `x0: (K, n_x)`, `us: (K, S, m)`, `params` leaves scalars or
    `(K,)`, `dt` a float64 scalar; returns `xs: (K, S+1, n_x)`."""
    # The scan runs on (n_x, K) states and emits each step as (K, n_x): transposing one small
    # step at a time is cheaper than transposing the whole (S+1, n_x, K) result at the end.
    def step(x, u):
        x_next = rk4_step(system, x, u, params, dt)
        return x_next, x_next.T

    _, xs = jax.lax.scan(step, x0.T, jnp.transpose(us, (1, 2, 0)))  # (S, K, n_x)
    return jnp.swapaxes(jnp.concatenate([x0[None], xs]), 0, 1)


def check_batch_params(system: "ControlAffineSystem", params: Any, batch: int) -> Any:
    """Validate a parameter pytree for a batch: each leaf a scalar or `(batch,)`; in range."""
    system.check_params(params)
    for name in system.param_names:
        shape = np.shape(getattr(params, name))
        if shape not in ((), (batch,)):
            raise InvalidInputError(f"parameter {name} must be a scalar or have shape ({batch},), got {shape}")
    return jax.tree.map(lambda p: jnp.asarray(p, jnp.float64), params)


def simulate(system: "ControlAffineSystem", x0: ArrayLike, us: ArrayLike, params: Any = None,
             dt: float = 0.05) -> jax.Array:
    """Simulate a batch of trajectories with RK4 (jit-compiled, float64).

    **Arguments:**
    - `system`: a `ControlAffineSystem`.
    - `x0: (K, n_x)` initial states; `us: (K, S, m)` inputs, each held over one step.
    - `params`: parameter pytree whose leaves are scalars or `(K,)` arrays (one value per
      trajectory); the nominal parameters if omitted.
    - `dt`: step in seconds.

    **Returns:** `xs: (K, S+1, n_x)` with `xs[:, 0] == x0`.
    """
    dt = check_positive("dt", dt)
    check_system(system)
    x0 = check_array("x0", x0, (None, system.n_x))
    k = x0.shape[0]
    if k == 0:
        raise InvalidInputError("x0 must hold at least one initial state, got 0")
    us = check_array("us", us, (k, None, system.n_u))
    params = system.nominal_params() if params is None else params
    params = check_batch_params(system, params, k)
    return simulate_batch(system, jnp.asarray(x0), jnp.asarray(us), params, jnp.float64(dt))
