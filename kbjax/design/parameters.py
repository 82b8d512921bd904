"""Which continuous settings of the MPC a design tunes: log-scales of diagonal weight entries.

A tuned parameter `theta_g` multiplies a group of diagonal entries of one weight matrix
(`Q`, `R` or `Q_N`, `kbjax.mpc.problem`) by `exp(theta_g)`:

    W_ii = W0_ii * exp(sum_g theta_g [i in group g of W])

so `theta = 0` is the controller's own tuning, every tuned weight stays positive whatever the
optimizer does, and a step in `theta` is a relative change of the weights. Entries in no group
keep their value. The horizon, the moves and the iteration limits are integers or flags of the
compiled program and cannot be tuned by a gradient; the soft-constraint weights are continuous
but the batched closed loop (`kbjax.montecarlo.batched`) has hard output constraints only.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InvalidInputError
from ..mpc.problem import MPCConfig

__all__ = ["TUNABLE", "LogWeights"]

# The settings a gradient can tune, and why the others cannot.
TUNABLE = ("Q", "R", "Q_N")
_NOT_DIFFERENTIABLE = {
    "horizon": "an integer (the prediction horizon)",
    "moves": "the input parametrization (integer block lengths)",
    "blocks": "the input parametrization (integer block lengths)",
    "iter_max": "an integer (QP iterations per step)",
    "tol": "a stopping threshold (a discrete test)",
    "defect_tol": "a stopping threshold (a discrete test)",
    "max_step_time": "a wall-time bound (not batched)",
}
_HARD_ONLY = ("soft_output_weight", "soft_output_quadratic")


def _refuse(name: object) -> None:
    if name in TUNABLE:
        return
    if name in _NOT_DIFFERENTIABLE:
        raise InvalidInputError(f"{name!r} is {_NOT_DIFFERENTIABLE[name]}, not differentiable: it cannot be tuned "
                                f"by gradient (tunable: {', '.join(TUNABLE)})")
    if name in _HARD_ONLY:
        raise InvalidInputError(f"{name!r}: the batched closed loop has hard output constraints only, so the "
                                f"soft-constraint weights cannot be tuned there (tunable: {', '.join(TUNABLE)})")
    raise InvalidInputError(f"unknown setting {name!r} to tune (tunable: {', '.join(TUNABLE)})")


class LogWeights(eqx.Module):
    """The tuned parameters (module docstring): `groups`, one `(matrix, entries)` per parameter,
    `matrix` one of `TUNABLE` and `entries` the diagonal indices it scales; `names` a label
    per parameter (`"Q[0,1]"`)."""

    groups: tuple[tuple[str, tuple[int, ...]], ...] = eqx.field(static=True)

    @classmethod
    def of(cls, config: MPCConfig, tuned: Sequence[str | tuple[str, Sequence[int]]] = TUNABLE) -> "LogWeights":
        """The parameters `tuned` of `config`'s weights: a matrix name (`"Q"`, `"R"`, `"Q_N"`)
        gives one parameter per nonzero diagonal entry; `(name, entries)` one parameter shared
        by those entries. A tuned matrix must be diagonal, a tuned entry nonzero (its log-scale
        would not change it), and no entry may be in two groups; anything else
        (`"horizon"`, `"moves"`, an integer, a soft-constraint weight) is refused
        (`InvalidInputError`)."""
        if isinstance(tuned, str) or not isinstance(tuned, Sequence) or not tuned:
            raise InvalidInputError(f"tuned must be a non-empty list of settings (of {', '.join(TUNABLE)}), "
                                    f"got {tuned!r}")
        groups, seen = [], set()
        for item in tuned:
            name, entries = (item, None) if isinstance(item, str) else _pair(item)
            _refuse(name)
            diag = _diagonal(config, name)
            if entries is None:
                new = [(name, (i,)) for i in np.flatnonzero(diag)]
            else:
                new = [(name, _entries(name, entries, diag))]
            for matrix, idx in new:
                clash = seen & {(matrix, i) for i in idx}
                if clash:
                    raise InvalidInputError(f"{matrix} entries {sorted(i for _, i in clash)} are tuned twice")
                seen |= {(matrix, i) for i in idx}
            groups += new
        if not groups:
            raise InvalidInputError(f"nothing to tune: the weights {tuned!r} have no nonzero diagonal entry")
        return cls(tuple((m, tuple(int(i) for i in idx)) for m, idx in groups))

    @property
    def size(self) -> int:
        """The number of tuned parameters `P` (the length of `theta`)."""
        return len(self.groups)

    @property
    def names(self) -> tuple[str, ...]:
        """A label per parameter, `"Q[0,1]"`."""
        return tuple(f"{m}[{','.join(map(str, idx))}]" for m, idx in self.groups)

    def check(self, theta: jax.typing.ArrayLike) -> np.ndarray:
        """`theta` as a finite float64 `(P,)` array; `InvalidInputError` otherwise."""
        theta = np.asarray(theta, np.float64)
        if theta.shape != (self.size,) or not np.all(np.isfinite(theta)):
            raise InvalidInputError(f"theta must be {self.size} finite log-scales ({', '.join(self.names)}), "
                                    f"got shape {theta.shape}")
        return theta

    def scales(self, theta: jax.Array, matrix: str, n: int) -> jax.Array:
        """`exp(theta)` spread over the `n` diagonal entries of `matrix`: `(n,)` (1 where untuned)."""
        log = jnp.zeros(n, theta.dtype)
        for g, (m, idx) in enumerate(self.groups):
            if m == matrix:
                log = log.at[jnp.asarray(idx)].add(theta[g])
        return jnp.exp(log)

    def weights(self, Q: jax.Array, R: jax.Array, Q_N: jax.Array, theta: jax.Array) -> tuple[jax.Array, ...]:
        """The diagonal weights `(Q, R, Q_N)` (`(n_y, n_y)`, `(m, m)`, `(n_y, n_y)`) scaled by
        `theta: (P,)` (module docstring); traceable."""
        return tuple(W * self.scales(theta, name, W.shape[0]) for name, W in zip(TUNABLE, (Q, R, Q_N), strict=True))

    def config(self, config: MPCConfig, theta: jax.typing.ArrayLike) -> MPCConfig:
        """`config` with its weights scaled by `theta: (P,)` (every other setting kept)."""
        theta = jnp.asarray(self.check(theta))
        Q, R, Q_N = (np.asarray(W) for W in self.weights(config.Q, config.R, config.Q_N, theta))
        return MPCConfig(config.horizon, Q, R, Q_N, iter_max=config.iter_max, tol=config.tol,
                         defect_tol=config.defect_tol, soft_output_weight=config.soft_output_weight,
                         soft_output_quadratic=config.soft_output_quadratic, max_step_time=config.max_step_time,
                         moves=config.moves)


def _pair(item):
    try:
        name, entries = item
        return name, tuple(entries)
    except (TypeError, ValueError):
        raise InvalidInputError(f"a tuned setting is a name or (name, entries), got {item!r}") from None


def _diagonal(config: MPCConfig, name: str) -> np.ndarray:
    if getattr(config, name) is None:
        raise InvalidInputError(f"{name} is left to the system's defaults in this config: tune the config a "
                                "controller uses (controller.config, or config.for_system(system))")
    W = np.asarray(getattr(config, name))
    if np.any(W != np.diag(np.diag(W))):
        raise InvalidInputError(f"{name} is not diagonal: only diagonal weights are tuned by their log-diagonal")
    return np.diag(W)


def _entries(name: str, entries: tuple, diag: np.ndarray) -> tuple[int, ...]:
    if not entries or any(isinstance(i, bool) or not isinstance(i, int | np.integer) for i in entries):
        raise InvalidInputError(f"{name} entries must be a non-empty list of integers, got {entries!r}")
    bad = [int(i) for i in entries if not 0 <= i < len(diag)]
    if bad:
        raise InvalidInputError(f"{name} has {len(diag)} diagonal entries, got indices {bad}")
    zero = [int(i) for i in entries if diag[i] == 0.0]
    if zero:
        raise InvalidInputError(f"{name} entries {zero} are 0: a log-scale cannot change them")
    if len(set(entries)) != len(entries):
        raise InvalidInputError(f"{name} entries repeat: {entries!r}")
    return tuple(int(i) for i in entries)
