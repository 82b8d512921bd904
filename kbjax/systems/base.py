"""The control-affine system abstraction every other module builds on.

A system is `dx/dt = f(x; p) + g(x; p) u`, `y = h(x)`, with

- known constants (geometry, limits) as fields of the system module, and
- the physical parameters `p` that may be unknown (slip, mass, ...) as a separate pytree, so a
  batch of trajectories can carry one parameter value each and `jax.grad` can differentiate
  with respect to them.

Array layout: components first. `x: (n_x, *batch)`, `u: (m, *batch)`, `y: (n_y, *batch)` and
parameter leaves scalar or `(*batch)`; one sample is the case of an empty batch, `x: (n_x,)`.
Systems are written with elementwise operations on `x[i]`, so the same code serves one sample,
`jax.vmap`, `jax.jvp`, and a whole batch at once. The batch form exists for speed: on CPU, an
RK4 over `(n_x, K)` arrays runs about 4x faster than `vmap` over `(K, n_x)` samples, because
each state component is then one contiguous vector.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InvalidInputError


class LinearConstraints(eqx.Module):
    """Two-sided linear constraints `lower <= G @ y <= upper` on a system's output.

    **Fields:** `G: (n_c, n_y)`, `lower: (n_c,)`, `upper: (n_c,)`, `names`: one per row.
    """

    G: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple[str, ...] = eqx.field(static=True)

    def violation(self, y):
        """Largest constraint violation of outputs `y: (..., n_y)` (0 when satisfied)."""
        gy = jnp.asarray(y) @ jnp.asarray(self.G).T
        return jnp.maximum(jnp.max(gy - self.upper, initial=0.0), jnp.max(self.lower - gy, initial=0.0))


class ControlAffineSystem(eqx.Module):
    """Abstract control-affine system; subclasses define `drift`, `input_matrix`, parameters.

    Class variables: `name`, `state_names (n_x)`, `input_names (m)`, `output_names (n_y)`,
    `param_names` (the fields of the parameter pytree).
    """

    name: ClassVar[str]
    state_names: ClassVar[tuple[str, ...]]
    input_names: ClassVar[tuple[str, ...]]
    output_names: ClassVar[tuple[str, ...]]
    param_names: ClassVar[tuple[str, ...]]

    # --- the model -------------------------------------------------------------------------
    @abc.abstractmethod
    def drift(self, x, params):
        """f(x; p): `x: (n_x, *batch)` -> `(n_x, *batch)`."""

    @abc.abstractmethod
    def input_matrix(self, x, params):
        """g(x; p): `x: (n_x, *batch)` -> `(n_x, m, *batch)`; a numpy `(n_x, m)` if constant."""

    def output(self, x):
        """h(x): `x: (n_x, *batch)` -> `y: (n_y, *batch)`. Defaults to the state itself."""
        return x

    def dynamics(self, x, u, params):
        """dx/dt = f(x; p) + g(x; p) u for `x: (n_x, *batch)`, `u: (m, *batch)`."""
        # The products g u are written out as multiply-adds, not as `g @ u` or a reduction:
        # XLA fuses them with the drift, while a reduction splits the RK4 step (4x slower).
        f, g = self.drift(x, params), self.input_matrix(x, params)
        if isinstance(g, np.ndarray):  # a constant g: add only its nonzero entries
            return jnp.stack([
                f[i] + sum(g[i, j] * u[j] for j in range(g.shape[1]) if g[i, j] != 0)
                for i in range(g.shape[0])
            ])
        for j in range(g.shape[1]):
            f = f + g[:, j] * u[j]
        return f

    # --- parameters ------------------------------------------------------------------------
    @abc.abstractmethod
    def make_params(self, **values):
        """The parameter pytree; missing values take their nominal value."""

    def nominal_params(self):
        """Parameters of the nominal model used for lifting and the nominal controllers."""
        return self.make_params()

    def param_bounds(self):
        """`{name: (low, high)}`: values outside are rejected by `check_params` (low exclusive)."""
        return {}

    def training_param_ranges(self):
        """`{name: (low, high)}`: the default uniform ranges of the identification data set."""
        return {}

    def check_params(self, params):
        """Raise `InvalidInputError` if a parameter is NaN/inf or outside `param_bounds`."""
        for name, (low, high) in self.param_bounds().items():
            value = np.asarray(getattr(params, name), dtype=np.float64)
            if not np.all(np.isfinite(value)):
                raise InvalidInputError(f"parameter {name} contains NaN/inf")
            if np.any(value <= low) or np.any(value > high):
                bad = float(value[(value <= low) | (value > high)].ravel()[0])
                raise InvalidInputError(f"parameter {name} must lie in ({low}, {high}], got {bad!r}")
        return params

    # --- constraints and the sampling domain -----------------------------------------------
    @property
    @abc.abstractmethod
    def input_bounds(self):
        """`(u_min, u_max)`, each `(m,)`."""

    @property
    def output_constraints(self):
        """`LinearConstraints` on `y`; none by default."""
        return LinearConstraints(np.zeros((0, self.n_y)), np.zeros(0), np.zeros(0), ())

    @abc.abstractmethod
    def state_box(self):
        """`(low, high)`, each `(n_x,)`: the box initial states of data sets are drawn from."""

    def state_from_unit(self, r):
        """Map `r: (n_x,)` uniform in [0, 1) to an initial state; uniform in `state_box`
        by default (subclasses may restrict the domain)."""
        low, high = self.state_box()
        return low + (high - low) * r

    def sample_state(self, key):
        """One initial state `(n_x,)` drawn with `state_from_unit`."""
        return self.state_from_unit(jax.random.uniform(key, (self.n_x,)))

    def sample_inputs(self, key, steps):
        """An input sequence `(steps, m)`, each step uniform in `input_bounds` (zero-order hold)."""
        low, high = self.input_bounds
        return low + (high - low) * jax.random.uniform(key, (steps, len(low)))

    @property
    def n_x(self):
        return len(self.state_names)

    @property
    def n_u(self):
        return len(self.input_names)

    @property
    def n_y(self):
        return len(self.output_names)
