"""The closed-loop objective: one scalar over a batch of Monte Carlo episodes.

An objective (`AbstractObjective`) maps the outputs of a batch of closed loops `y: (B, T, n_y)`
at samples `1 .. T`, the reference at the same samples `y_ref: (T, n_y)` and the controller's
inputs `u: (B, T, m)` at samples `0 .. T-1` to a scalar to minimize, and says which episodes
succeeded. It is JAX code (traced, differentiated in forward mode by `design.closed_loop`).

The default for the tractor-trailer, `ParkingObjective`:

    J = mean_{b, t} (|p0_bt - p0_t^r| + |p1_bt - p1_t^r|)              tractor + trailer position error (m)
      + rate_weight  mean_b sum_{t>=1} |u_bt - u_b,t-1|^2 / T           input rate
      + miss_weight  mean_b sum_j relu(e_bj^2 / tol_j^2 - 1)^2           ending outside the tolerances

with `p0 = (x0, y0)`, `p1 = (x1, y1)` and the final errors `e_bj` the tractor and trailer
position errors (against `position_tol`) and headings (wrapped, against `heading_tol`) at the
last sample, the success test of `kbjax.montecarlo.runner`. The last term is zero for an
episode that succeeds and grows smoothly (continuous slope) with the miss; the squared errors
keep it differentiable where an error is zero. The position error is `sqrt(|e|^2 + 1e-18)`,
which has a slope at zero.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from ..errors import InvalidInputError
from ..systems.base import ControlAffineSystem

__all__ = ["AbstractObjective", "ParkingObjective"]

_POSE = ("x0", "y0", "x1", "y1", "theta0", "theta1")
_EPS2 = 1e-18  # m^2: keeps the slope of |e| finite at e = 0


def _wrap(angle):
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


class AbstractObjective(eqx.Module):
    """A closed-loop objective (module docstring)."""

    @abc.abstractmethod
    def value(self, y: jax.Array, y_ref: jax.Array, u: jax.Array) -> jax.Array:
        """The scalar to minimize from `y: (B, T, n_y)`, `y_ref: (T, n_y)`, `u: (B, T, m)`."""

    @abc.abstractmethod
    def success(self, y: jax.Array, y_ref: jax.Array) -> jax.Array:
        """`(B,)` bool: which episodes end within the tolerances."""


class ParkingObjective(AbstractObjective):
    """The tractor-trailer's default objective (module docstring): `pose` the output indices of
    `x0, y0, x1, y1, theta0, theta1` (static), `position_tol` (m), `heading_tol` (rad),
    `rate_weight` (per (input unit)^2), `miss_weight`."""

    pose: tuple[int, ...] = eqx.field(static=True)
    position_tol: float = 0.3
    heading_tol: float = 0.1
    rate_weight: float = 0.1
    miss_weight: float = 1.0

    @classmethod
    def for_system(cls, system: ControlAffineSystem, position_tol: float = 0.3, heading_tol: float = 0.1, *,
                   rate_weight: float = 0.1, miss_weight: float = 1.0) -> "ParkingObjective":
        """The objective for `system`, which must have the outputs `x0, y0, x1, y1, theta0,
        theta1` (the tractor-trailer; any other system needs its own `AbstractObjective`)."""
        names = tuple(system.output_names)
        missing = [n for n in _POSE if n not in names]
        if missing:
            raise InvalidInputError(f"ParkingObjective needs the outputs {list(_POSE)}; {system.name!r} lacks "
                                    f"{missing}: write an AbstractObjective for it")
        for name, v in (("position_tol", position_tol), ("heading_tol", heading_tol)):
            if not v > 0:
                raise InvalidInputError(f"{name} must be > 0, got {v!r}")
        for name, v in (("rate_weight", rate_weight), ("miss_weight", miss_weight)):
            if not v >= 0:
                raise InvalidInputError(f"{name} must be >= 0, got {v!r}")
        return cls(tuple(names.index(n) for n in _POSE), float(position_tol), float(heading_tol),
                   float(rate_weight), float(miss_weight))

    def _final_misses(self, y, y_ref):
        """`(B, 4)`: the squared final errors over the squared tolerances."""
        e = y[:, -1] - y_ref[-1]
        x0, y0, x1, y1, th0, th1 = (e[:, i] for i in self.pose)
        return jnp.stack([(x0**2 + y0**2) / self.position_tol**2, (x1**2 + y1**2) / self.position_tol**2,
                          _wrap(th0)**2 / self.heading_tol**2, _wrap(th1)**2 / self.heading_tol**2], axis=1)

    def value(self, y: jax.Array, y_ref: jax.Array, u: jax.Array) -> jax.Array:
        e = y - y_ref
        i = self.pose
        tractor = jnp.sqrt(e[..., i[0]]**2 + e[..., i[1]]**2 + _EPS2)
        trailer = jnp.sqrt(e[..., i[2]]**2 + e[..., i[3]]**2 + _EPS2)
        rate = jnp.sum(jnp.diff(u, axis=1)**2, axis=(1, 2)) / u.shape[1]
        miss = jnp.sum(jax.nn.relu(self._final_misses(y, y_ref) - 1.0)**2, axis=1)
        return jnp.mean(tractor + trailer) + self.rate_weight * jnp.mean(rate) + self.miss_weight * jnp.mean(miss)

    def success(self, y: jax.Array, y_ref: jax.Array) -> jax.Array:
        return jnp.all(self._final_misses(y, y_ref) <= 1.0, axis=1)
