"""The multiple-shooting planning problem of the nominal tractor-trailer.

Decision variables: the node states `x_1 .. x_N` (`x_0` is the given start) and the inputs
`u_0 .. u_{N-1}`, held over each interval of `dt_plan` seconds; `z = [x_1..x_N, u_0..u_{N-1}]`
flattened, `(8 N,)`. With `lim` the limits of the system times `margin`:

    min   sum_k dt_plan (|u_k / u_lim|^2 + w tan(phi_k)^2)
    s.t.  x_{k+1} = RK4(x_k, u_k, dt_plan)       nominal model (mu = kappa = 1), k < N
          x_N = goal
          |tan phi_k|, |v_k|, |theta0_k - theta1_k| <= lim,  |u_k| <= u_lim
          signed_distance(disc_d(x_k), wall_j) >= radius_d + buffer,  for all k, d, j.

`ShootingProblem(z) -> (f, h, g)` is the form `augmented_lagrangian.minimize` solves.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ..simulate import rk4_step
from . import geometry

__all__ = ["STEER_WEIGHT", "ShootingProblem"]

STEER_WEIGHT = 0.1  # w: keeps tan(phi) near zero where the manoeuvre allows it


class ShootingProblem(eqx.Module):
    """One planning instance: `start (6,)`, `goal (6,)`, `walls (n_w, 2, 2)`, `N` intervals."""

    system: eqx.Module
    footprint: geometry.Footprint = eqx.field(static=True)
    start: jnp.ndarray
    goal: jnp.ndarray
    walls: jnp.ndarray
    n_intervals: int = eqx.field(static=True)
    dt_plan: float = eqx.field(static=True)
    margin: float = eqx.field(static=True)
    buffer: float = eqx.field(static=True)

    @property
    def state_limits(self) -> np.ndarray:
        """`(3,)` bounds on tan(phi), v and the jack-knife angle."""
        s = self.system
        return self.margin * np.array([math.tan(s.phi_max), s.v_max, s.jackknife_max])

    @property
    def input_limits(self) -> np.ndarray:
        return self.margin * np.asarray(self.system.input_bounds[1])

    def unpack(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`z (8 N,)` -> node states `(N+1, 6)` (with the start) and inputs `(N, 2)`."""
        n = self.n_intervals
        x = jnp.concatenate([self.start[None], z[: 6 * n].reshape(n, 6)])
        return x, z[6 * n:].reshape(n, 2)

    def pack(self, x: ArrayLike, u: ArrayLike) -> jax.Array:
        """Inverse of `unpack` (drops `x[0]`)."""
        return jnp.concatenate([jnp.asarray(x)[1:].ravel(), jnp.asarray(u).ravel()])

    def defects(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """`(N, 6)`: RK4 of each interval from its start node minus its end node."""
        params = self.system.nominal_params()
        return (rk4_step(self.system, x[:-1].T, u.T, params, self.dt_plan) - x[1:].T).T

    def limit_constraints(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """`(N, 10)` values `<= 0` when the limits hold at nodes 1..N and on the inputs."""
        xn = x[1:]
        s = jnp.stack([xn[:, 4], xn[:, 5], xn[:, 2] - xn[:, 3]], axis=1)
        return jnp.concatenate([s - self.state_limits, -s - self.state_limits,
                                u - self.input_limits, -u - self.input_limits], axis=1)

    def collision_constraints(self, x: jax.Array) -> jax.Array:
        """`(n_d, n_w, N)` values `<= 0` when every disc clears every wall by the buffer."""
        _, radii, _ = geometry.discs(self.system, self.footprint)
        centers = geometry.disc_centers(self.system, self.footprint, self.system.output(x[1:].T))
        # (n_w, n_d, N)
        distance = geometry.box_signed_distance(jnp.moveaxis(centers, 0, 1), self.walls)
        return jnp.moveaxis(radii[None, :, None] + self.buffer - distance, 0, 1)

    def __call__(self, z: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        x, u = self.unpack(z)
        effort = jnp.sum((u / self.input_limits) ** 2) + STEER_WEIGHT * jnp.sum(x[1:, 4] ** 2)
        h = jnp.concatenate([self.defects(x, u).ravel(), x[-1] - self.goal])
        g = jnp.concatenate([self.limit_constraints(x, u).ravel(),
                             self.collision_constraints(x).ravel()])
        return self.dt_plan * effort, h, g
