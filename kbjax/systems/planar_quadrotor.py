"""A planar quadrotor: the 6-state, 2-thrust example of the bilinear Koopman literature.

Model, parameters and sampling box as in Folkestad, Castaneda, Burdick, "Koopman NMPC:
Koopman-based learning and nonlinear model predictive control of control-affine systems"
(ICRA 2021) and their public code (github.com/Cafolkes/koopman_learning_and_control,
`examples/planar_quad_closed_loop.py`, `PlanarQuadrotorForceInput`):

    x'' = -(T1 + T2) sin(theta) / m,   z'' = (T1 + T2) cos(theta) / m - g,
    theta'' = arm (T2 - T1) / J,

with `m = 2 kg`, `J = 1 kg m^2`, arm `0.2 m`, `g = 9.81 m/s^2` and rotor thrusts in [0, 20] N
(hover at `T1 = T2 = m g / 2`). State `x = [x, z, theta, xdot, zdot, thetadot]` (m, rad, m/s,
rad/s), input `u = [T1, T2]` (N), output `y = x`. Unknown parameters: the mass `m` (kg) and the
inertia `J` (kg m^2), absolute values as the pendulum's; the training plants are 5-15 % heavier
and 5-15 % more inert than the nominal model (a payload).
"""

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .base import ControlAffineSystem, LinearConstraints

__all__ = ["PlanarQuadrotor", "PlanarQuadrotorParams"]


class PlanarQuadrotorParams(eqx.Module):
    """`mass` (kg) and `inertia` (kg m^2); scalars or `(K,)` batches."""

    mass: float = 2.0
    inertia: float = 1.0


class PlanarQuadrotor(ControlAffineSystem):
    """Planar quadrotor with two rotor thrusts (module docstring); SI units."""

    arm: float = 0.2
    gravity: float = 9.81
    thrust_max: float = 20.0
    position_range: float = 2.0  # data sets: x, z ~ U[-r, r]
    theta_max: float = math.pi / 3
    velocity_max: float = 2.0  # data sets: xdot, zdot, thetadot ~ U[-v, v]

    name: ClassVar[str] = "planar_quadrotor"
    state_names: ClassVar[tuple[str, ...]] = ("x", "z", "theta", "xdot", "zdot", "thetadot")
    input_names: ClassVar[tuple[str, ...]] = ("T1", "T2")
    output_names: ClassVar[tuple[str, ...]] = ("x", "z", "theta", "xdot", "zdot", "thetadot")
    param_names: ClassVar[tuple[str, ...]] = ("mass", "inertia")

    def drift(self, x: ArrayLike, params: PlanarQuadrotorParams) -> jax.Array:
        xdot, zdot, thetadot = x[3], x[4], x[5]
        zero = jnp.zeros_like(xdot)
        return jnp.stack([xdot, zdot, thetadot, zero, zero - self.gravity, zero])

    def input_matrix(self, x: ArrayLike, params: PlanarQuadrotorParams) -> jax.Array:
        batch = x.shape[1:]
        sin, cos = jnp.sin(x[2]), jnp.cos(x[2])
        inv_m = 1.0 / params.mass
        torque = jnp.broadcast_to(self.arm / params.inertia, batch)
        zero = jnp.zeros(batch, x.dtype)
        both = lambda v: jnp.stack([v, v])  # noqa: E731  (the two thrusts push alike)
        return jnp.stack([
            both(zero), both(zero), both(zero),
            both(-sin * inv_m), both(cos * inv_m), jnp.stack([-torque, torque]),
        ])

    def make_params(self, mass: ArrayLike = 2.0, inertia: ArrayLike = 1.0) -> PlanarQuadrotorParams:
        return PlanarQuadrotorParams(mass=mass, inertia=inertia)

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return {"mass": (0.0, 100.0), "inertia": (0.0, 100.0)}

    def training_param_ranges(self) -> dict[str, tuple[float, float]]:
        return {"mass": (2.1, 2.3), "inertia": (1.05, 1.15)}

    def mpc_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The weights of its study (`kbjax.studies.systems`, whose module docstring says why),
        `(Q: (6,), R: (2,))`."""
        return np.array((10.0, 10.0, 1.0, 1.0, 1.0, 0.1)), np.array((1e-4, 1e-4))

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(2), np.full(2, self.thrust_max)

    @property
    def output_constraints(self) -> LinearConstraints:
        G = np.zeros((1, 6))
        G[0, 2] = 1.0
        return LinearConstraints(G, np.array([-self.theta_max]), np.array([self.theta_max]), ("theta",))

    def state_box(self) -> tuple[np.ndarray, np.ndarray]:
        r, v = self.position_range, self.velocity_max
        high = np.array([r, r, self.theta_max, v, v, v])
        return -high, high
