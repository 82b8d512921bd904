"""The randomized episodes of a Monte Carlo study: plant parameters, initial states, noise.

Episode `i` of a study with seed `s` draws, from `numpy.random.default_rng([s, i])` (so an
episode does not depend on how many others there are, on the batch it runs in, or on the
device or process that runs it), in this order:

- each plant parameter `p ~ U[low, high]` of the ranges `{name: (low, high)}`, in the order of
  `system.param_names` (the parameters without a range keep their nominal value,
  `system.make_params()`'s). The ranges are `Randomization.param_ranges` if given, else, for
  the tractor-trailer (parameters `mu, kappa`), its slip `mu ~ U[mu_range]` (default
  `[0.97, 0.99]`, the paper's) and `kappa ~ U[kappa_range]` (default `[0.92, 0.96]`, spread
  around the paper's 0.94), and for any other system `system.training_param_ranges()`;
- the initial plant state `x0 = reference x0 + offset`, each state's offset uniform in
  `[-w, w]` independently, the half-widths `w: (n_x,)` `Randomization.state_offset` if given,
  else, for a tractor-trailer state `[x0, y0, theta0, theta1, ...]`, `position_offset` (m) for
  `x0, y0` and `heading_offset` (rad) for `theta0, theta1` (defaults 0.1 m, 0.02 rad, the
  other states 0), and for any other system 0 (every episode starts at the reference's `x0`);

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
from typing import Any

import jax
import numpy as np

from ..errors import InvalidInputError
from ..systems.base import ControlAffineSystem
from ..validation import check_array

__all__ = ["EpisodeTable", "Randomization", "draw_episodes", "episode_param_ranges", "episode_state_offset"]

_TRACTOR_POSE = ("x0", "y0", "theta0", "theta1")


@dataclasses.dataclass(frozen=True)
class Randomization:
    """The distributions of the module docstring; `param_ranges: {name: (low, high)}` or `None`
    (the system's default ranges); `state_offset: (n_x,)` half-widths or `None` (the system's
    default offsets); `noise_std: (n_x,)` or `None` (no noise); `input_delay` (samples, >= 0);
    `dead_zone: (m,)` widths or `None` (none). `mu_range`, `kappa_range`, `position_offset`,
    `heading_offset`: the tractor-trailer's defaults."""

    mu_range: tuple[float, float] = (0.97, 0.99)
    kappa_range: tuple[float, float] = (0.92, 0.96)
    position_offset: float = 0.1
    heading_offset: float = 0.02
    noise_std: tuple[float, ...] | None = None
    input_delay: int = 0
    dead_zone: tuple[float, ...] | None = None
    param_ranges: dict[str, tuple[float, float]] | None = None
    state_offset: tuple[float, ...] | None = None

    def __post_init__(self):
        for name in ("mu_range", "kappa_range"):
            low, high = getattr(self, name)
            if not 0.0 < low <= high:
                raise InvalidInputError(f"{name} must be (low, high) with 0 < low <= high, got {(low, high)}")
        for name in ("position_offset", "heading_offset"):
            if not getattr(self, name) >= 0.0:
                raise InvalidInputError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("noise_std", "state_offset"):
            value = getattr(self, name)
            if value is not None and not np.all(np.asarray(value, np.float64) >= 0.0):
                raise InvalidInputError(f"{name} must be >= 0, got {value!r}")
        if self.state_offset is not None:
            object.__setattr__(self, "state_offset", tuple(float(w) for w in np.ravel(self.state_offset)))
        if self.param_ranges is not None:
            object.__setattr__(self, "param_ranges", _checked_ranges(self.param_ranges))
        delay = self.input_delay
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
            raise InvalidInputError(f"input_delay must be an integer >= 0 (samples), got {delay!r}")
        object.__setattr__(self, "input_delay", int(delay))  # a numpy integer would not serialize
        width = None if self.dead_zone is None else np.asarray(self.dead_zone, np.float64)
        if width is not None and not (width.ndim == 1 and np.all(np.isfinite(width) & (width >= 0.0))):
            raise InvalidInputError(f"dead_zone must be one finite width >= 0 per input, got {self.dead_zone!r}")

    def as_dict(self) -> dict:
        """The distributions, JSON-ready (`param_ranges` and `state_offset` only when given)."""
        out = {}
        for k, v in dataclasses.asdict(self).items():
            if k in ("param_ranges", "state_offset") and v is None:
                continue
            out[k] = {n: list(r) for n, r in v.items()} if isinstance(v, dict) else (
                list(v) if isinstance(v, tuple) else v)
        return out


def _checked_ranges(ranges) -> dict[str, tuple[float, float]]:
    if not isinstance(ranges, dict):
        raise InvalidInputError(f"param_ranges must be a dict {{name: (low, high)}}, got {type(ranges).__name__}")
    out = {}
    for name, bounds in ranges.items():
        try:
            low, high = (float(b) for b in bounds)
        except (TypeError, ValueError):
            raise InvalidInputError(f"param_ranges[{name!r}] must be (low, high), got {bounds!r}") from None
        if not (np.isfinite(low) and np.isfinite(high) and low <= high):
            raise InvalidInputError(f"param_ranges[{name!r}] must be finite (low, high) with low <= high, "
                                    f"got {(low, high)}")
        out[str(name)] = (low, high)
    return out


def episode_param_ranges(system: ControlAffineSystem, randomization: Randomization) -> dict[str, tuple]:
    """The ranges `{name: (low, high)}` the episodes draw `system`'s parameters from (module
    docstring), in the order of `system.param_names`; a name `system` does not have is refused."""
    r = randomization
    if r.param_ranges is not None:
        ranges = r.param_ranges
    elif tuple(system.param_names) == ("mu", "kappa"):
        ranges = {"mu": r.mu_range, "kappa": r.kappa_range}
    else:
        ranges = _checked_ranges(dict(system.training_param_ranges()))
    unknown = sorted(set(ranges) - set(system.param_names))
    if unknown:
        raise InvalidInputError(f"param_ranges names {unknown}, not parameters of {system.name!r} "
                                f"(its parameters: {list(system.param_names)})")
    return {name: tuple(ranges[name]) for name in system.param_names if name in ranges}


def episode_state_offset(system: ControlAffineSystem, randomization: Randomization) -> np.ndarray:
    """The half-widths `(n_x,)` of the episodes' initial-state offsets (module docstring)."""
    r = randomization
    if r.state_offset is not None:
        return check_array("state_offset", np.asarray(r.state_offset, np.float64), (system.n_x,))
    scale = np.zeros(system.n_x)
    if tuple(system.state_names[:4]) == _TRACTOR_POSE:
        scale[:2], scale[2:4] = r.position_offset, r.heading_offset
    return scale


@dataclasses.dataclass(frozen=True)
class EpisodeTable:
    """The drawn episodes: `index: (K,)`, `params: {name: (K,)}` (every plant parameter, in
    the order of `system.param_names`), `x0: (K, n_x)` (initial plant states), `offset: (K,
    n_x)` (`x0` minus the reference's), `noise_std: (n_x,)`, `seed`, and the common plant
    disturbances `input_delay` (samples) and `dead_zone: (m,)`."""

    index: np.ndarray
    params: dict
    x0: np.ndarray
    offset: np.ndarray
    noise_std: np.ndarray
    seed: int
    input_delay: int
    dead_zone: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    @property
    def mu(self) -> np.ndarray:
        """The tractor-trailer's `params["mu"]: (K,)`."""
        return self.params["mu"]

    @property
    def kappa(self) -> np.ndarray:
        """The tractor-trailer's `params["kappa"]: (K,)`."""
        return self.params["kappa"]

    def take(self, rows: np.ndarray) -> "EpisodeTable":
        """The episodes at positions `rows` of this table."""
        rows = np.asarray(rows)
        return dataclasses.replace(self, index=self.index[rows], params={k: v[rows] for k, v in self.params.items()},
                                   x0=self.x0[rows], offset=self.offset[rows])

    def plant_params(self, system: ControlAffineSystem, row: int) -> Any:
        """`system.make_params` of the episode at position `row` (scalar leaves)."""
        return system.make_params(**{k: float(v[row]) for k, v in self.params.items()})

    def noise_keys(self) -> jax.Array:
        """The episodes' `jax.random` keys of the measurement noise, `(K,)`."""
        root = jax.random.key(self.seed)
        return jax.vmap(jax.random.fold_in, (None, 0))(root, np.asarray(self.index, np.uint32))


def draw_episodes(system: ControlAffineSystem, x0_reference: np.ndarray, episodes: int, seed: int = 0,
                  randomization: Randomization | None = None, first: int = 0) -> EpisodeTable:
    """Episodes `first .. first + episodes - 1` of the study `seed` (module docstring) for
    `system` starting around `x0_reference: (n_x,)` (`randomization`: `Randomization()` if
    omitted). Returns an `EpisodeTable`; drawn parameters outside `system.param_bounds()` are
    refused (`InvalidInputError`)."""
    x_ref = check_array("x0_reference", x0_reference, (system.n_x,))
    r = Randomization() if randomization is None else randomization
    ranges = episode_param_ranges(system, r)
    scale = episode_state_offset(system, r)
    index = np.arange(first, first + episodes)
    drawn = np.zeros((len(index), len(ranges)))
    offset = np.zeros((len(index), system.n_x))
    for row, i in enumerate(index):
        rng = np.random.default_rng([seed, int(i)])
        drawn[row] = [rng.uniform(*bounds) for bounds in ranges.values()]
        offset[row] = scale * rng.uniform(-1.0, 1.0, system.n_x)
    nominal = system.make_params()
    params = {name: drawn[:, list(ranges).index(name)].copy() if name in ranges
              else np.full(len(index), float(getattr(nominal, name))) for name in system.param_names}
    if len(index):
        system.check_params(system.make_params(**params))
    noise = np.zeros(system.n_x) if r.noise_std is None else check_array("noise_std", r.noise_std, (system.n_x,))
    dead_zone = np.zeros(system.n_u) if r.dead_zone is None else check_array("dead_zone", r.dead_zone,
                                                                              (system.n_u,))
    return EpisodeTable(index, params, x_ref + offset, offset, noise, int(seed), int(r.input_delay), dead_zone)
