"""Plant-side input disturbances of an episode: an input delay and an actuator dead zone.

At sample `t` the controller returns `u_t` and the plant applies

    dead_zone(u_{t-d}, w)          (zero for t < d: nothing was commanded before the start)

with `d` the input delay in samples and, per input `j`, the standard (shifted) dead zone

    dead_zone(u, w)_j = sign(u_j) * max(|u_j| - w_j, 0)

(an actuator that needs `w_j` of command before it moves, then follows with that offset; it
is continuous, the identity for `w = 0`, and keeps an input inside symmetric bounds). The
delay is a first-in first-out buffer of the last `d` commands, `buffer: (..., d, m)` oldest
first, started at zero (`delay_buffer`). Both act elementwise over any leading batch axes.
"""

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["dead_zone", "delay_buffer", "delay_step", "plant_input"]


def delay_buffer(batch_shape: tuple[int, ...], delay: int, m: int) -> jax.Array:
    """The initial delay buffer: zeros `(*batch_shape, delay, m)`."""
    return jnp.zeros((*batch_shape, delay, m))


def delay_step(buffer: jax.Array, u: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Push the command `u: (..., m)` into `buffer: (..., d, m)`. Returns `(applied: (..., m),
    new buffer)`: the command of `d` samples ago (`u` itself for `d = 0`)."""
    if buffer.shape[-2] == 0:
        return u, buffer
    return buffer[..., 0, :], jnp.concatenate([buffer[..., 1:, :], u[..., None, :]], axis=-2)


def dead_zone(u: ArrayLike, width: ArrayLike) -> jax.Array:
    """`sign(u) * max(|u| - width, 0)` elementwise; `width: (m,)` (>= 0) per input."""
    return jnp.sign(u) * jnp.maximum(jnp.abs(u) - width, 0.0)


def plant_input(buffer: jax.Array, u: jax.Array, width: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """The input the plant applies now (module docstring) when the controller commands `u`,
    and the new delay buffer: `(dead_zone(delayed u, width), buffer)`."""
    applied, buffer = delay_step(buffer, u)
    return dead_zone(applied, width), buffer
