"""A linear system `dx/dt = A x + B u` (y = x): the case whose derivative lifting closes exactly."""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .base import ControlAffineSystem

__all__ = ["LinearParams", "LinearSystem"]


class LinearParams(eqx.Module):
    """A linear system has no unknown parameters: an empty pytree."""


def _frozen(a):
    """A nested-tuple copy of an array: hashable, so the system can be static under `jit`."""
    a = np.asarray(a, dtype=np.float64)
    return tuple(_frozen(row) for row in a) if a.ndim else float(a)


class LinearSystem(ControlAffineSystem):
    """`dx/dt = A x + B u`; `A: (n, n)`, `B: (n, m)`; data sets sample states in [-box, box]^n.

    `A` and `B` are stored as nested tuples, not arrays: as static fields (a model's `system`)
    and `jit` arguments the system must be hashable and hold no array leaves."""

    A: tuple = eqx.field(static=True, converter=_frozen)
    B: tuple = eqx.field(static=True, converter=_frozen)
    box: float = 1.0
    u_max: float = 1.0

    name: ClassVar[str] = "linear"
    param_names: ClassVar[tuple[str, ...]] = ()

    def __check_init__(self):
        A, B = np.asarray(self.A), np.asarray(self.B)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"A must be (n, n) and B (n, m), got {A.shape} and {B.shape}")

    # Names depend on the instance's size, so they are properties here, not class constants.
    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(f"x{i}" for i in range(self.n_x))

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(f"u{j}" for j in range(self.n_u))

    @property
    def output_names(self) -> tuple[str, ...]:
        return self.state_names

    @property
    def n_x(self) -> int:
        return np.shape(self.A)[0]

    @property
    def n_u(self) -> int:
        return np.shape(self.B)[1]

    @property
    def n_y(self) -> int:
        return self.n_x

    def drift(self, x: ArrayLike, params: LinearParams) -> jax.Array:
        return jnp.tensordot(jnp.asarray(self.A), x, axes=1)

    def input_matrix(self, x: ArrayLike, params: LinearParams) -> np.ndarray:
        return np.asarray(self.B, dtype=np.float64)

    def make_params(self) -> LinearParams:
        return LinearParams()

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return -self.u_max * np.ones(self.n_u), self.u_max * np.ones(self.n_u)

    def state_box(self) -> tuple[np.ndarray, np.ndarray]:
        return -self.box * np.ones(self.n_x), self.box * np.ones(self.n_x)
