"""A torque-driven damped pendulum: a small second system proving the abstraction is general.

State `x = [theta, omega]` (rad, rad/s), input `u = [tau]` (N m), output `y = x`. Unknown
parameters: the bob mass `m` (kg) and viscous damping `b` (N m s/rad); the input gain
`1/(m l^2)` depends on them, so `g(x; p)` is parameter dependent, unlike the tractor-trailer's.
"""

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .base import ControlAffineSystem, LinearConstraints

__all__ = ["Pendulum", "PendulumParams"]


class PendulumParams(eqx.Module):
    mass: float = 1.0
    damping: float = 0.1


class Pendulum(ControlAffineSystem):
    length: float = 1.0
    gravity: float = 9.81
    tau_max: float = 5.0
    omega_max: float = 8.0

    name: ClassVar[str] = "pendulum"
    state_names: ClassVar[tuple[str, ...]] = ("theta", "omega")
    input_names: ClassVar[tuple[str, ...]] = ("tau",)
    output_names: ClassVar[tuple[str, ...]] = ("theta", "omega")
    param_names: ClassVar[tuple[str, ...]] = ("mass", "damping")

    def drift(self, x: ArrayLike, params: PendulumParams) -> jax.Array:
        theta, omega = x
        inertia = params.mass * self.length**2
        return jnp.stack([omega, -self.gravity / self.length * jnp.sin(theta) - params.damping * omega / inertia])

    def input_matrix(self, x: ArrayLike, params: PendulumParams) -> jax.Array:
        batch = x.shape[1:]
        gain = jnp.broadcast_to(1.0 / (params.mass * self.length**2), batch)
        return jnp.stack([jnp.zeros(batch, x.dtype), gain])[:, None]

    def make_params(self, mass: ArrayLike = 1.0, damping: ArrayLike = 0.1) -> PendulumParams:
        return PendulumParams(mass=mass, damping=damping)

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return {"mass": (0.0, 100.0), "damping": (-1e-12, 100.0)}

    def training_param_ranges(self) -> dict[str, tuple[float, float]]:
        return {"mass": (0.9, 1.1), "damping": (0.1, 0.1)}

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([-self.tau_max]), np.array([self.tau_max])

    @property
    def output_constraints(self) -> LinearConstraints:
        G = np.array([[0.0, 1.0]])
        return LinearConstraints(G, np.array([-self.omega_max]), np.array([self.omega_max]), ("omega",))

    def state_box(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([-math.pi, -self.omega_max / 2]), np.array([math.pi, self.omega_max / 2])
