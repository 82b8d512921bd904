"""The randomized episodes of a Monte Carlo study: plant parameters, initial poses, noise.

Episode `i` of a study with seed `s` draws, from `numpy.random.default_rng([s, i])` (so an
episode does not depend on how many others there are, on the batch it runs in, or on the
device or process that runs it):

- the plant's slip `mu ~ U[mu_range]` (default `[0.97, 0.99]`, the paper's) and
  `kappa ~ U[kappa_range]` (default `[0.92, 0.96]`, spread around the paper's 0.94);
- the initial plant state `x0 = reference x0 + offset`, the offset uniform in
  `[-position_offset, position_offset]` (m) for `x0, y0` and `[-heading_offset,
  heading_offset]` (rad) for `theta0, theta1` independently (defaults 0.1 m, 0.02 rad);

and its measurement noise, added to the plant state the controller sees at each sample, is
`noise_std * N(0, I)` from the `jax.random` key `fold_in(key(s), i)` (`batched.
measurement_noise`; off by default). The controller starts from the (noiseless) initial state,
as `closed_loop.run_closed_loop` does.

Two plant-side input disturbances, common to all episodes (`disturbances`; off by default):
an `input_delay` of `d` samples (the plant applies the input the controller computed `d`
samples earlier, zero during the first `d` samples) and an actuator `dead_zone` of width
`w_j` per input (`|u_j| <= w_j` gives 0, larger inputs are shifted towards 0 by `w_j`).
"""

import dataclasses

import jax
import numpy as np

from ..errors import InvalidInputError
from ..systems.base import ControlAffineSystem
from ..validation import check_array

__all__ = ["EpisodeTable", "Randomization", "draw_episodes"]


@dataclasses.dataclass(frozen=True)
class Randomization:
    """The distributions of the module docstring; `noise_std: (n_x,)` or `None` (no noise);
    `input_delay` (samples, >= 0); `dead_zone: (m,)` widths or `None` (none)."""

    mu_range: tuple[float, float] = (0.97, 0.99)
    kappa_range: tuple[float, float] = (0.92, 0.96)
    position_offset: float = 0.1
    heading_offset: float = 0.02
    noise_std: tuple[float, ...] | None = None
    input_delay: int = 0
    dead_zone: tuple[float, ...] | None = None

    def __post_init__(self):
        for name in ("mu_range", "kappa_range"):
            low, high = getattr(self, name)
            if not 0.0 < low <= high:
                raise InvalidInputError(f"{name} must be (low, high) with 0 < low <= high, got {(low, high)}")
        for name in ("position_offset", "heading_offset"):
            if not getattr(self, name) >= 0.0:
                raise InvalidInputError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.noise_std is not None and not np.all(np.asarray(self.noise_std, np.float64) >= 0.0):
            raise InvalidInputError(f"noise_std must be >= 0, got {self.noise_std!r}")
        delay = self.input_delay
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
            raise InvalidInputError(f"input_delay must be an integer >= 0 (samples), got {delay!r}")
        object.__setattr__(self, "input_delay", int(delay))  # a numpy integer would not serialize
        width = None if self.dead_zone is None else np.asarray(self.dead_zone, np.float64)
        if width is not None and not (width.ndim == 1 and np.all(np.isfinite(width) & (width >= 0.0))):
            raise InvalidInputError(f"dead_zone must be one finite width >= 0 per input, got {self.dead_zone!r}")

    def as_dict(self) -> dict:
        """The distributions, JSON-ready."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


@dataclasses.dataclass(frozen=True)
class EpisodeTable:
    """The drawn episodes: `index: (K,)`, `mu, kappa: (K,)`, `x0: (K, n_x)` (initial plant
    states), `offset: (K, n_x)` (`x0` minus the reference's), `noise_std: (n_x,)`, `seed`,
    and the common plant disturbances `input_delay` (samples) and `dead_zone: (m,)`."""

    index: np.ndarray
    mu: np.ndarray
    kappa: np.ndarray
    x0: np.ndarray
    offset: np.ndarray
    noise_std: np.ndarray
    seed: int
    input_delay: int
    dead_zone: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def take(self, rows: np.ndarray) -> "EpisodeTable":
        """The episodes at positions `rows` of this table."""
        rows = np.asarray(rows)
        return dataclasses.replace(self, index=self.index[rows], mu=self.mu[rows], kappa=self.kappa[rows],
                                   x0=self.x0[rows], offset=self.offset[rows])

    def noise_keys(self) -> jax.Array:
        """The episodes' `jax.random` keys of the measurement noise, `(K,)`."""
        root = jax.random.key(self.seed)
        return jax.vmap(jax.random.fold_in, (None, 0))(root, np.asarray(self.index, np.uint32))


def draw_episodes(system: ControlAffineSystem, x0_reference: np.ndarray, episodes: int, seed: int = 0,
                  randomization: Randomization | None = None, first: int = 0) -> EpisodeTable:
    """Episodes `first .. first + episodes - 1` of the study `seed` (module docstring) for
    `system` (the tractor-trailer: state `[x0, y0, theta0, theta1, tan_phi, v]`) starting
    around `x0_reference: (n_x,)` (`randomization`: `Randomization()` if omitted). Returns an
    `EpisodeTable`."""
    if system.state_names[:4] != ("x0", "y0", "theta0", "theta1"):
        raise InvalidInputError(f"the initial-pose offsets need a tractor-trailer state, got {system.state_names}")
    x_ref = check_array("x0_reference", x0_reference, (system.n_x,))
    r = Randomization() if randomization is None else randomization
    scale = np.zeros(system.n_x)
    scale[:2], scale[2:4] = r.position_offset, r.heading_offset
    index = np.arange(first, first + episodes)
    rows = []
    for i in index:
        rng = np.random.default_rng([seed, int(i)])
        rows.append((rng.uniform(*r.mu_range), rng.uniform(*r.kappa_range),
                     scale * rng.uniform(-1.0, 1.0, system.n_x)))
    mu, kappa, offset = (np.array(a, np.float64).reshape(len(index), -1) for a in zip(*rows)) if rows else (
        np.zeros((0, 1)), np.zeros((0, 1)), np.zeros((0, system.n_x)))
    noise = np.zeros(system.n_x) if r.noise_std is None else check_array("noise_std", r.noise_std, (system.n_x,))
    dead_zone = np.zeros(system.n_u) if r.dead_zone is None else check_array("dead_zone", r.dead_zone,
                                                                              (system.n_u,))
    return EpisodeTable(index, mu[:, 0], kappa[:, 0], x_ref + offset, offset, noise, int(seed),
                        int(r.input_delay), dead_zone)
