"""A cart-pole: the classic underactuated control-affine system.

A cart of mass `m_c` on a horizontal track, pushed by a force `F`, carries a pole of point mass
`m_p` at distance `l` from its pivot; `theta` is measured from the upright (`theta = 0` is the
unstable equilibrium). With `s = sin(theta)`, `c = cos(theta)` and `D = m_c + m_p s^2`:

    p''     = (F + m_p l s thetadot^2 - m_p g s c) / D,
    theta'' = ((m_c + m_p) g s - c (F + m_p l s thetadot^2)) / (l D),

the Lagrange equations of Folkestad et al.'s `CartPole` (github.com/Cafolkes/
koopman_learning_and_control, `core/systems/cart_pole.py`), with their parameters `m_c = 0.5 kg`,
`m_p = 0.2 kg`, `l = 0.4 m` and `|F| <= 10 N`. State `x = [p, theta, pdot, thetadot]` (m, rad,
m/s, rad/s), input `u = [F]` (N), output `y = x`. Unknown parameters: the pole mass `pole_mass`
(kg) and length `pole_length` (m); the training plants' poles are 5-15 % heavier and longer.
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .base import ControlAffineSystem, LinearConstraints

__all__ = ["CartPole", "CartPoleParams"]


class CartPoleParams(eqx.Module):
    """`pole_mass` (kg) and `pole_length` (m); scalars or `(K,)` batches."""

    pole_mass: float = 0.2
    pole_length: float = 0.4


class CartPole(ControlAffineSystem):
    """Cart-pole on a track (module docstring); SI units."""

    cart_mass: float = 0.5
    gravity: float = 9.81
    force_max: float = 10.0
    track_half_length: float = 2.0  # output constraint |p| <= this; data sets: p ~ U[-it, it]
    theta_range: float = 0.8  # data sets: theta ~ U[-r, r]
    velocity_max: float = 2.0  # data sets: pdot, thetadot ~ U[-v, v]

    name: ClassVar[str] = "cart_pole"
    state_names: ClassVar[tuple[str, ...]] = ("p", "theta", "pdot", "thetadot")
    input_names: ClassVar[tuple[str, ...]] = ("F",)
    output_names: ClassVar[tuple[str, ...]] = ("p", "theta", "pdot", "thetadot")
    param_names: ClassVar[tuple[str, ...]] = ("pole_mass", "pole_length")

    def _inertia_terms(self, theta, params):
        """`(sin, cos, 1 / D)` with `D = m_c + m_p sin^2(theta)`."""
        sin, cos = jnp.sin(theta), jnp.cos(theta)
        return sin, cos, 1.0 / (self.cart_mass + params.pole_mass * sin**2)

    def drift(self, x: ArrayLike, params: CartPoleParams) -> jax.Array:
        theta, pdot, thetadot = x[1], x[2], x[3]
        m_p, length = params.pole_mass, params.pole_length
        sin, cos, inv_d = self._inertia_terms(theta, params)
        centrifugal = m_p * length * sin * thetadot**2
        return jnp.stack([
            pdot,
            thetadot,
            (centrifugal - m_p * self.gravity * sin * cos) * inv_d,
            ((self.cart_mass + m_p) * self.gravity * sin - cos * centrifugal) * inv_d / length,
        ])

    def input_matrix(self, x: ArrayLike, params: CartPoleParams) -> jax.Array:
        sin, cos, inv_d = self._inertia_terms(x[1], params)
        zero = jnp.zeros_like(sin)
        return jnp.stack([zero, zero, inv_d, -cos * inv_d / params.pole_length])[:, None]

    def make_params(self, pole_mass: ArrayLike = 0.2, pole_length: ArrayLike = 0.4) -> CartPoleParams:
        return CartPoleParams(pole_mass=pole_mass, pole_length=pole_length)

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return {"pole_mass": (0.0, 100.0), "pole_length": (0.0, 100.0)}

    def training_param_ranges(self) -> dict[str, tuple[float, float]]:
        return {"pole_mass": (0.21, 0.23), "pole_length": (0.42, 0.46)}

    def mpc_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The weights of its study (`kbjax.studies.systems`, whose module docstring says why),
        `(Q: (4,), R: (1,))`."""
        return np.array((10.0, 10.0, 1.0, 1.0)), np.array((1e-2,))

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([-self.force_max]), np.array([self.force_max])

    @property
    def output_constraints(self) -> LinearConstraints:
        G = np.array([[1.0, 0.0, 0.0, 0.0]])
        bound = np.array([self.track_half_length])
        return LinearConstraints(G, -bound, bound, ("p",))

    def state_box(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.velocity_max
        high = np.array([self.track_half_length, self.theta_range, v, v])
        return -high, high
