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
import dataclasses
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ..errors import InvalidInputError

__all__ = ["check_system", "ControlAffineSystem", "LinearConstraints"]


class LinearConstraints(eqx.Module):
    """Two-sided linear constraints `lower <= G @ y <= upper` on a system's output.

    **Fields:** `G: (n_c, n_y)`, `lower: (n_c,)`, `upper: (n_c,)`, `names`: one per row.
    """

    G: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple[str, ...] = eqx.field(static=True)

    def violation(self, y: ArrayLike) -> jax.Array:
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

    # `((name, value), ...)`: nominal parameters other than `make_params`' defaults (`with_nominal`).
    nominal_values: tuple[tuple[str, float], ...] = eqx.field(default=(), static=True, kw_only=True)

    # --- the model -------------------------------------------------------------------------
    @abc.abstractmethod
    def drift(self, x: ArrayLike, params: Any) -> jax.Array:
        """f(x; p): `x: (n_x, *batch)` -> `(n_x, *batch)`."""

    @abc.abstractmethod
    def input_matrix(self, x: ArrayLike, params: Any) -> jax.Array | np.ndarray:
        """g(x; p): `x: (n_x, *batch)` -> `(n_x, m, *batch)`; a numpy `(n_x, m)` if constant."""

    def output(self, x: ArrayLike) -> jax.Array:
        """h(x): `x: (n_x, *batch)` -> `y: (n_y, *batch)`. Defaults to the state itself."""
        return x

    def dynamics(self, x: ArrayLike, u: ArrayLike, params: Any) -> jax.Array:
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
    def make_params(self, **values: Any) -> Any:
        """The parameter pytree; missing values take their nominal value."""

    def nominal_params(self) -> Any:
        """Parameters of the nominal model used for lifting and the nominal controllers:
        `make_params`' defaults, but for those set by `with_nominal`."""
        return self.make_params(**dict(self.nominal_values))

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        """`{name: (low, high)}`: values outside are rejected by `check_params` (low exclusive)."""
        return {}

    def training_param_ranges(self) -> dict[str, tuple[float, float]]:
        """`{name: (low, high)}`: the default uniform ranges of the identification data set."""
        return {}

    def check_params(self, params: Any) -> Any:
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
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """`(u_min, u_max)`, each `(m,)`."""

    @property
    def output_constraints(self) -> LinearConstraints:
        """`LinearConstraints` on `y`; none by default."""
        return LinearConstraints(np.zeros((0, self.n_y)), np.zeros(0), np.zeros(0), ())

    @abc.abstractmethod
    def state_box(self) -> tuple[np.ndarray, np.ndarray]:
        """`(low, high)`, each `(n_x,)`: the box initial states of data sets are drawn from."""

    def state_from_unit(self, r: ArrayLike) -> jax.Array:
        """Map `r: (n_x,)` uniform in [0, 1) to an initial state; uniform in `state_box`
        by default (subclasses may restrict the domain)."""
        low, high = self.state_box()
        return low + (high - low) * r

    def sample_state(self, key: jax.Array) -> jax.Array:
        """One initial state `(n_x,)` drawn with `state_from_unit`."""
        return self.state_from_unit(jax.random.uniform(key, (self.n_x,)))

    def sample_inputs(self, key: jax.Array, steps: int) -> jax.Array:
        """An input sequence `(steps, m)`, each step uniform in `input_bounds` (zero-order hold)."""
        low, high = self.input_bounds
        return low + (high - low) * jax.random.uniform(key, (steps, len(low)))

    @property
    def n_x(self) -> int:
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        return len(self.input_names)

    @property
    def n_y(self) -> int:

        return len(self.output_names)


def with_nominal(system: ControlAffineSystem, **values: float) -> ControlAffineSystem:
    """A copy of `system` whose nominal parameters (`nominal_params`) take `values` (`{name:
    float}`, names from `system.param_names`); the others keep their defaults. Everything built
    on the nominal model follows: the derivative lifting, `NM`, the nominal controllers and a
    checkpoint's system record. `InvalidInputError` for an unknown name or a value that is not a
    real number or lies outside `param_bounds`. `with_nominal(system)` restores the defaults.

    Example: the tractor-trailer's lifting at the training distribution's midpoint,
    `identify(data, nominal=with_nominal(TractorTrailer(), mu=0.98, kappa=0.94))`.
    """
    if not isinstance(system, ControlAffineSystem):
        raise InvalidInputError(f"system must be a kbjax system (kbjax.systems), got {type(system).__name__}")
    unknown = sorted(set(values) - set(system.param_names))
    if unknown:
        raise InvalidInputError(f"system {system.name!r} has no parameter {unknown[0]!r}; "
                                f"its parameters are {list(system.param_names)}")
    pairs = []
    for name in system.param_names:  # in the system's order, so equal values give equal systems
        if name in values:
            value = values[name]
            if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
                raise InvalidInputError(f"nominal {name} must be a real number, got {value!r}")
            pairs.append((name, float(value)))
    renominalized = dataclasses.replace(system, nominal_values=tuple(pairs))
    renominalized.check_params(renominalized.nominal_params())
    return renominalized


# --- the check at first use ----------------------------------------------------------------
_PROBE_FRACTIONS = (0.3, 0.7)  # probe states at these fractions of the state box, per component
_checked: set = set()  # systems that passed `check_system` (hashable ones; others are checked each time)


def _probe_states(system):
    """`(n_x, 2)` states inside `system.state_box()`, none at its centre (often a singular point
    of nothing, but a zero state hides sign and layout errors)."""
    low, high = (np.asarray(b, dtype=np.float64) for b in system.state_box())
    stagger = np.arange(system.n_x) % 2  # alternate components so no two probes are proportional
    r = np.stack([np.where(stagger, 1 - f, f) for f in _PROBE_FRACTIONS], axis=1)
    return low[:, None] + (high - low)[:, None] * r


def _evaluate(system, what, fn, *args):
    """`fn(*args)` as a float64 numpy array; an exception becomes an `InvalidInputError` naming
    the system and the function."""
    try:
        return np.asarray(fn(*args), dtype=np.float64)
    except InvalidInputError:
        raise
    except Exception as e:  # a user's model may fail in any way: report it against the system
        raise InvalidInputError(f"system {_label(system)}: {what} raised {type(e).__name__}: {e}") from e


def _trace(system, what, fn, *args):
    """Trace `fn(*args)` as `jit` and `grad` do; an exception becomes an `InvalidInputError`
    saying how to write the function so that it traces."""
    try:
        jax.eval_shape(fn, *args)
    except Exception as e:  # it ran eagerly: what fails now is tracing
        raise InvalidInputError(
            f"system {_label(system)}: {what} cannot be traced by jax ({type(e).__name__}): it calls numpy or "
            "Python on a jax value (np.sin(x[0]), float(x), if x[0] > 0); write it with jax.numpy, elementwise "
            "on the components: jnp.sin(x[0]), jnp.stack([...]), jnp.where(x[0] > 0, a, b)") from None


def _label(system):
    return f"{getattr(system, 'name', '?')!r} ({type(system).__name__})"


def check_system(system: ControlAffineSystem) -> ControlAffineSystem:
    """Evaluate `f`, `g` and `h` of `system` at its nominal parameters on two probe states inside
    its state box, one at a time and as a batch of 2, eagerly (outside `jit`), then trace them
    (as `jit` does); raise `InvalidInputError` naming the system and the function if one returns
    the wrong shape (`f: (n_x, *batch)`, `g: (n_x, m, *batch)` or a constant `(n_x, m)`,
    `h: (n_y, *batch)`) or a NaN/inf, or cannot be traced (numpy on a jax value). A system that
    passed is remembered and not checked again. Returns `system`."""
    try:
        if system in _checked:
            return system
        remember = True
    except TypeError:  # an unhashable system (array fields): check it every time, it is cheap
        remember = False
    params = system.nominal_params()
    probes = _probe_states(system)
    for x in (jnp.asarray(probes[:, 0]), jnp.asarray(probes)):
        batch = x.shape[1:]
        where = f"x of shape {x.shape}"
        outputs = (
            ("the drift f(x)", "drift", system.drift, (x, params), [(system.n_x, *batch)]),
            ("the input matrix g(x)", "input_matrix", system.input_matrix, (x, params),
             list(dict.fromkeys([(system.n_x, system.n_u, *batch), (system.n_x, system.n_u)]))),
            ("the output h(x)", "output", system.output, (x,), [(system.n_y, *batch)]),
        )
        for what, method, fn, args, shapes in outputs:
            value = _evaluate(system, f"{method} ({what})", fn, *args)
            if value.shape not in shapes:
                raise InvalidInputError(
                    f"system {_label(system)}: {method} ({what}) returned shape {value.shape} for {where}, "
                    f"expected {' or '.join(map(str, shapes))} (n_x = {system.n_x}, m = {system.n_u}, "
                    f"n_y = {system.n_y})")
            if not np.all(np.isfinite(value)):
                raise InvalidInputError(f"system {_label(system)}: {method} ({what}) returned NaN/inf for {where} "
                                        f"= {np.asarray(x).tolist()} at the nominal parameters")
            _trace(system, f"{method} ({what})", fn, *args)
    if remember:
        _checked.add(system)
    return system
