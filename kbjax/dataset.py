"""The identification data set: many short RK4 trajectories from random states and inputs.

Distribution (the paper's, section V-A, with what it leaves open made explicit):

- initial state uniform by `system.sample_state` inside the constraint set; for the
  tractor-trailer: x0, y0 ~ U[-10, 10] m, theta0 ~ U[-pi, pi], jack-knife angle
  theta0 - theta1 ~ U[-pi/3, pi/3], tan(phi) ~ U[-tan 0.6, tan 0.6], v ~ U[-1, 1] m/s;
- each step's input uniform in the input box (|omega| <= 2 rad/s, |a| <= 2 m/s^2), held
  over the step (zero-order hold); states are not clipped afterwards, so a trajectory may
  leave the constraint set a little over its 40 steps (|v| grows by at most 0.1 m/s a step);
- each trajectory its own parameters, uniform in `system.training_param_ranges()`
  (tractor-trailer: mu ~ U[0.97, 0.99], kappa = 0.94).

Trajectory `i` is drawn from `fold_in(PRNGKey(seed), i)`, so the data set is deterministic for
a seed and does not depend on the chunk size used to generate it.
"""

import dataclasses
import json
import os
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from . import __version__
from .errors import DataFileError, InvalidInputError
from .io import load_npz, save_npz
from .progress import iterate
from .resources import check_dt, check_fits, dataset_bytes
from .simulate import simulate_batch
from .systems import SYSTEMS, get_system
from .systems.base import ControlAffineSystem, check_system
from .validation import as_real_array, as_real_scalar, check_array, check_finite, check_positive, check_seed

if TYPE_CHECKING:
    from .store import StoredDataset

__all__ = ["UNKNOWN_SYSTEM", "block_rows", "check_dataset", "Dataset", "generate_dataset", "load_dataset",
           "save_dataset", "simulate_chunk"]

UNKNOWN_SYSTEM = "unknown"


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Trajectories `x: (K, S+1, n_x)` under inputs `u: (K, S, m)` with parameters `params`
    (`{name: (K,)}`), sampled every `dt` seconds from `seed`; `system` is the system's name.

    `plant`: the system object the data come from (`generate_dataset` records it, so a user's
    unregistered system and its constructor fields travel with the data in memory); `None` for
    a data set read from a file, whose registered `system` name says which it is. Measured data
    (`from_arrays`) have `seed = None`, no `params` and no `param_ranges`, and may hold episodes
    of different lengths padded to one: `valid: (K, S)` bool marks the steps `k` whose pair
    `(x_k, u_k, x_{k+1})` was measured (`None`: every step).
    """

    x: np.ndarray
    u: np.ndarray
    params: dict
    dt: float
    seed: int
    system: str
    state_low: np.ndarray
    state_high: np.ndarray
    input_low: np.ndarray
    input_high: np.ndarray
    param_ranges: dict
    plant: ControlAffineSystem | None = None
    valid: np.ndarray | None = None

    @classmethod
    def from_arrays(cls, x: ArrayLike | list, u: ArrayLike | list, dt: float, *, mask: ArrayLike | list | None = None,
                    system: "ControlAffineSystem | str | None" = None) -> "Dataset":
        """A data set of measured trajectories; no simulator parameters are needed.

        **Arguments:**
        - `x: (K, S+1, n_x)` states and `u: (K, S, m)` inputs (`u[:, k]` held from `x[:, k]` to
          `x[:, k+1]`), or lists of `K` episodes `x_i: (S_i+1, n_x)`, `u_i: (S_i, m)` of
          different lengths (padded here to the longest);
        - `dt`: the sampling period in seconds;
        - `mask: (K, S+1)` bool, with padded arrays: the measured states (what lies outside is
          ignored, NaN included); a step is used only when both of its states are measured;
        - `system`: the system object or the name of the system the data come from (what
          `identify` builds its nominal model on unless told another), or `None`.

        A NaN/inf in a measured state or in the input of a used step is refused, naming the
        trajectory and the step. Returns a `Dataset`.
        """
        x, u, mask = _padded_episodes(x, u, mask)
        if not np.any(mask):
            raise InvalidInputError("the data set holds no measured state")
        valid = mask[:, :-1] & mask[:, 1:]
        finite = mask & np.all(np.isfinite(x), axis=-1)
        fill = x[finite][0] if np.any(finite) else 0.0  # what the unused entries are set to: finite, in range
        x = np.where(mask[:, :, None], x, fill)
        u = np.where(valid[:, :, None], u, 0.0)
        axes = ("trajectory", "step", "component")
        check_finite("x", x, axes)
        check_finite("u", u, axes)
        states, inputs = x[mask], u[valid] if np.any(valid) else np.zeros((1, u.shape[-1]))
        plant = system if isinstance(system, ControlAffineSystem) else None
        name = plant.name if plant is not None else UNKNOWN_SYSTEM if system is None else system
        return cls(x, u, {}, dt, None, name, states.min(0), states.max(0), inputs.min(0), inputs.max(0), {},
                   plant, None if valid.all() else valid)

    def __post_init__(self):
        """Check every field (`check_dataset`); the arrays are stored as float64."""
        for name, value in check_dataset(self).items():
            object.__setattr__(self, name, value)

    @property
    def n_trajectories(self) -> int:
        return self.x.shape[0]

    @property
    def steps(self) -> int:
        return self.u.shape[1]

    @property
    def n_pairs(self) -> int:
        """The number of used steps `(x_k, u_k, x_{k+1})`."""
        return self.n_trajectories * self.steps if self.valid is None else int(np.count_nonzero(self.valid))

    def own_system(self) -> ControlAffineSystem | None:
        """The system the data come from: `plant`, else the registered system of that name, else `None`."""
        if self.plant is not None:
            return self.plant
        return get_system(self.system) if self.system in SYSTEMS else None

    def blocks(self, size: int, part: tuple[int, int] = (0, 1)) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """`(x, u)` of trajectories `0..size-1`, `size..2 size-1`, ... (the last may be shorter);
        with `part = (index, count)` only the `index`-th of `count` contiguous runs of them."""
        rows = block_rows(self.n_trajectories, size, part)
        for start in range(rows.start, rows.stop, size):
            yield self.x[start : min(start + size, rows.stop)], self.u[start : min(start + size, rows.stop)]


def block_rows(n: int, size: int, part: tuple[int, int]) -> range:
    """The trajectories `range(start, stop)` of part `part = (index, count)` of `n` trajectories
    cut into blocks of `size`: the blocks are split into `count` contiguous runs as evenly as
    can be, and every block belongs to exactly one part."""
    index, count = part
    blocks = -(-n // size)
    return range(min(n, blocks * index // count * size), min(n, blocks * (index + 1) // count * size))


def _padded_episodes(x, u, mask):
    """`x: (K, S+1, n_x)`, `u: (K, S, m)` float64 and `mask: (K, S+1)` bool from padded arrays
    and a mask, or from lists of episodes (then `mask` marks each one's length)."""
    if isinstance(x, list | tuple) or isinstance(u, list | tuple):
        if mask is not None:
            raise InvalidInputError("mask goes with padded arrays; lists of episodes need none")
        if not (isinstance(x, list | tuple) and isinstance(u, list | tuple)) or len(x) != len(u) or not x:
            raise InvalidInputError("x and u must both be non-empty lists of the same number of episodes")
        xs = [as_real_array(f"x[{i}]", a) for i, a in enumerate(x)]
        us = [as_real_array(f"u[{i}]", a) for i, a in enumerate(u)]
        for i, (a, b) in enumerate(zip(xs, us, strict=True)):
            if a.ndim != 2 or b.ndim != 2 or len(a) != len(b) + 1 or a.shape[1] != xs[0].shape[1] \
                    or b.shape[1] != us[0].shape[1]:
                raise InvalidInputError(f"episode {i}: x {a.shape} and u {b.shape} do not fit (S+1, "
                                        f"{xs[0].shape[1]}), (S, {us[0].shape[1]})")
        S = max(len(b) for b in us)
        mask = np.zeros((len(xs), S + 1), bool)
        xp, up = np.zeros((len(xs), S + 1, xs[0].shape[1])), np.zeros((len(xs), S, us[0].shape[1]))
        for i, (a, b) in enumerate(zip(xs, us, strict=True)):
            xp[i, : len(a)], up[i, : len(b)], mask[i, : len(a)] = a, b, True
        return xp, up, mask
    x, u = as_real_array("x", x), as_real_array("u", u)
    if x.ndim != 3 or u.ndim != 3 or u.shape[:2] != (x.shape[0], x.shape[1] - 1) or x.shape[1] < 2:
        raise InvalidInputError(f"x {x.shape} and u {u.shape} do not fit (K, S+1, n_x), (K, S >= 1, m)")
    if mask is None:
        return x, u, np.ones(x.shape[:2], bool)
    mask = np.asarray(mask)
    if mask.shape != x.shape[:2] or mask.dtype.kind not in "bui":
        raise InvalidInputError(f"mask must be a bool array of shape {x.shape[:2]}, got {mask.dtype} {mask.shape}")
    return x, u, mask.astype(bool)


def check_dataset(data: "Dataset") -> dict[str, Any]:
    """The fields of `data` as checked: raises `InvalidInputError` naming the field (and the
    trajectory and step of a NaN/inf) unless `x: (K, S+1, n_x)` and `u: (K, S, m)` (S >= 1) and
    each parameter `(K,)` hold finite real numbers, `dt` is a positive finite number, `seed` a
    non-negative integer, and the sampling bounds `(n_x,)`, `(m,)` and `param_ranges`
    (`{name: (low, high)}`) are finite. For a known system (`plant`, or a registered name,
    `kbjax.systems.get_system`) the sizes and parameter names are the system's and the
    parameters inside its bounds; measured data (`seed = None`) may hold no parameters, and
    `valid` is `(K, S)` bool or `None`. Returns `{field: checked value}` (arrays as float64)."""
    if not isinstance(data.system, str):
        raise InvalidInputError(f"system must be a system's name, got {data.system!r}")
    if data.plant is not None and not isinstance(data.plant, ControlAffineSystem):
        raise InvalidInputError(f"plant must be a kbjax system (kbjax.systems), got {type(data.plant).__name__}")
    if data.plant is not None and data.plant.name != data.system:
        raise InvalidInputError(f"plant is system {data.plant.name!r}, but the data set names {data.system!r}")
    system = data.own_system()  # None: a system known by its name only
    measured = data.seed is None
    x, u = as_real_array("x", data.x), as_real_array("u", data.u)
    if system is not None:
        n_x, m = system.n_x, system.n_u
    else:
        n_x, m = x.shape[-1] if x.ndim else 0, u.shape[-1] if u.ndim else 0
    if x.ndim != 3 or u.ndim != 3 or x.shape[1] < 2 or u.shape != (x.shape[0], x.shape[1] - 1, m) \
            or x.shape[2] != n_x:
        raise InvalidInputError(f"x {x.shape} and u {u.shape} do not fit (K, S+1, {n_x}), (K, S >= 1, {m})")
    axes = ("trajectory", "step", "component")
    check_finite("x", x, axes)
    check_finite("u", u, axes)
    if not isinstance(data.params, dict):
        raise InvalidInputError(f"params must be a dict of parameter arrays, got {type(data.params).__name__}")
    names = system.param_names if system is not None and not measured else tuple(data.params)
    got = sorted(map(str, data.params))
    if got != sorted(names):
        raise InvalidInputError(f"params must hold the parameter arrays {list(names)}, got {got}")
    params = {name: check_array(f"parameter array {name!r}", data.params[name], (x.shape[0],),
                                axes=("trajectory",)) for name in names}
    if system is not None and params:
        system.check_params(system.make_params(**params))
    bounds = {name: check_array(name, getattr(data, name), (size,))
              for name, size in (("state_low", n_x), ("state_high", n_x), ("input_low", m), ("input_high", m))}
    if not isinstance(data.param_ranges, dict):
        raise InvalidInputError(f"param_ranges must be a dict {{name: (low, high)}}, got {data.param_ranges!r}")
    ranges = {}
    for name, pair in data.param_ranges.items():
        lo, hi = check_array(f"param_ranges[{name!r}]", pair, (2,))
        if not lo <= hi:
            raise InvalidInputError(f"param_ranges[{name!r}] must have low <= high, got ({lo}, {hi})")
        ranges[name] = (float(lo), float(hi))
    valid = None
    if data.valid is not None:
        valid = np.asarray(data.valid)
        if valid.shape != u.shape[:2] or valid.dtype != bool:
            raise InvalidInputError(f"valid must be a bool array of shape {u.shape[:2]}, "
                                    f"got {valid.dtype} {valid.shape}")
    return dict(x=x, u=u, params=params, dt=check_positive("dt", data.dt),
                seed=None if measured else check_seed("seed", data.seed), **bounds, param_ranges=ranges, valid=valid)


def _unit_uniform(key, n):
    """`n` uniforms in (0, 1) from 32 random bits each: half the cost of float64 draws, and a
    2^-32 resolution is far finer than anything the data set needs."""
    bits = jax.random.bits(key, (n,), jnp.uint32)
    return (bits.astype(jnp.float64) + 0.5) * 2.0**-32


def _sample_chunk(system, param_ranges, steps, seed, start, size):
    """States `(size, n_x)`, inputs `(size, steps, m)`, params `{name: (size,)}` of trajectories
    `start .. start+size-1`."""
    n_x, m, n_p = system.n_x, system.n_u, len(param_ranges)
    u_low, u_high = system.input_bounds

    def one(i):
        r = _unit_uniform(jax.random.fold_in(jax.random.key(seed), i), n_x + steps * m + n_p)
        x0 = system.state_from_unit(r[:n_x])
        us = u_low + (u_high - u_low) * r[n_x : n_x + steps * m].reshape(steps, m)
        p = [lo + (hi - lo) * r[n_x + steps * m + j] for j, (lo, hi) in enumerate(param_ranges.values())]
        return x0, us, p

    x0, us, p = jax.vmap(one)(start + jnp.arange(size))
    return x0, us, dict(zip(param_ranges, p))


_sample = jax.jit(_sample_chunk, static_argnums=(0, 1, 2, 5))


def simulate_chunk(system: ControlAffineSystem, param_ranges: Mapping[str, tuple[float, float]], steps: int,
                   dt: float, seed: int, start: int, size: int
                   ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Trajectories `start .. start+size-1` of the data set of `seed` (each from `(seed, i)`
    alone): states `x: (size, steps+1, n_x)`, inputs `u: (size, steps, m)` and parameters
    `{name: (size,)}` as float64 numpy arrays."""
    x0, us, p = _sample(system, _frozen(param_ranges), steps, seed, start, size)
    xs = simulate_batch(system, x0, us, system.make_params(**p), jnp.float64(dt))
    return np.asarray(xs), np.asarray(us), {name: np.asarray(v) for name, v in p.items()}


def generate_dataset(system: ControlAffineSystem, n: int, steps: int, dt: float, seed: int = 0,
                     param_ranges: Mapping[str, tuple[float, float]] | None = None, chunk: int = 10_000,
                     progress: bool = False) -> "Dataset":
    """Generate `n` trajectories of `steps` RK4 steps of `dt` seconds (see module docstring).

    Memory stays bounded by `chunk` trajectories of JAX work at a time; the result arrays are
    filled in place, and a data set larger than the available memory is refused beforehand
    (`ResourceError`, `kbjax.resources`); `dt` must lie in `resources.DT_RANGE`. Returns a `Dataset`.
    """
    if not isinstance(system, ControlAffineSystem):
        raise InvalidInputError(f"system must be a kbjax system (kbjax.systems), got {type(system).__name__}")
    check_system(system)
    n = check_positive("n", n, integer=True)
    steps = check_positive("steps", steps, integer=True)
    dt = check_dt(check_positive("dt", dt))
    chunk = check_positive("chunk", chunk, integer=True)
    seed = check_seed("seed", seed)
    param_ranges = system.training_param_ranges() if param_ranges is None else param_ranges
    if not isinstance(param_ranges, Mapping) or set(param_ranges) != set(system.param_names):
        got = sorted(map(str, param_ranges)) if isinstance(param_ranges, Mapping) else repr(param_ranges)
        raise InvalidInputError(f"param_ranges must give a range for each of {system.param_names}, got {got}")
    param_ranges = {name: tuple(check_array(f"param_ranges[{name!r}]", pair, (2,)).tolist())
                    for name, pair in param_ranges.items()}
    for name, (lo, hi) in param_ranges.items():
        if not lo <= hi:
            raise InvalidInputError(f"param_ranges[{name!r}] must have low <= high, got ({lo}, {hi})")
        system.check_params(system.make_params(**{name: np.array([lo, hi])}))

    check_fits(f"generate_dataset(n={n}, steps={steps})",
               dataset_bytes(n, steps, system.n_x, system.n_u, len(param_ranges)))
    x = np.empty((n, steps + 1, system.n_x))
    u = np.empty((n, steps, system.n_u))
    params = {name: np.empty(n) for name in param_ranges}
    starts = range(0, n, chunk)
    for start in iterate(starts, desc="generate", unit="chunk", enabled=progress):
        size = min(chunk, n - start)
        xs, us, p = simulate_chunk(system, param_ranges, steps, dt, seed, start, size)
        x[start : start + size], u[start : start + size] = xs, us
        for name in params:
            params[name][start : start + size] = p[name]
    s_low, s_high = system.state_box()
    i_low, i_high = system.input_bounds
    return Dataset(x, u, params, dt, int(seed), system.name, np.asarray(s_low), np.asarray(s_high),
                   np.asarray(i_low), np.asarray(i_high), param_ranges, plant=system)


class _frozen(dict):
    """A hashable dict, so parameter ranges can be a static jit argument."""

    def __hash__(self):
        return hash(tuple(sorted(self.items())))


def save_dataset(path: str | os.PathLike, data: "Dataset") -> None:
    """Write `data` to the `.npz` file `path` atomically (arrays `x`, `u`, one per parameter,
    `dt`, `seed`, `system` (the name), the sampling bounds, and `meta` as JSON). Measured data
    (`Dataset.from_arrays`) are written as `x`, `u`, `dt`, `system` and, for episodes of
    different lengths, `mask: (K, S+1)`, the states of the used steps."""
    if data.seed is None:
        extra = {}
        if data.valid is not None:
            mask = np.zeros(data.x.shape[:2], bool)
            mask[:, :-1] |= data.valid
            mask[:, 1:] |= data.valid
            extra["mask"] = mask
        save_npz(path, x=data.x, u=data.u, dt=np.float64(data.dt), system=np.array(data.system), **extra)
        return
    meta = {"kbjax_version": __version__, "param_ranges": data.param_ranges,
            "distribution": __doc__.split("Distribution")[1].split("Trajectory `i`")[0].strip()}
    save_npz(
        path, x=data.x, u=data.u, **data.params, dt=np.float64(data.dt), seed=np.int64(data.seed),
        system=np.array(data.system), state_low=data.state_low, state_high=data.state_high,
        input_low=data.input_low, input_high=data.input_high, meta=np.array(json.dumps(meta)),
    )


def load_dataset(path: str | os.PathLike, system: ControlAffineSystem | None = None) -> "Dataset | StoredDataset":
    """Read and check a data set: a `.npz` file written by `save_dataset`, or any `.npz` of
    measured trajectories with arrays `x: (K, S+1, n_x)`, `u: (K, S, m)`, `dt` and optionally
    `mask: (K, S+1)` and `system` (a name) (`Dataset.from_arrays`; a file without `seed` is
    read so), or open a chunked store written by `kbjax.store.write_store` (a `.zarr`
    directory) lazily; raise `DataFileError` if it is none of these.

    A file names its system; `system`, a system of that name, reads the file of a user's own
    (unregistered) class; without it the name must be registered (`kbjax.systems.SYSTEMS`).
    A store records its system's dynamics too, and is read as `open_store(path, system=system)`
    does."""
    if str(path).rstrip("/").endswith(".zarr"):
        from .store import open_store

        return open_store(path, system=system)
    arrays = load_npz(path, "data file")
    if "seed" not in arrays:
        return _load_measured(path, arrays)
    required = ["x", "u", "dt", "seed", "system", "meta",
                "state_low", "state_high", "input_low", "input_high"]
    missing = [k for k in required if k not in arrays]
    if missing:
        raise DataFileError(f"data file {str(path)!r} is missing arrays {missing}")
    try:
        name = str(arrays["system"])
        system = system if system is not None and system.name == name else get_system(name)
        meta = json.loads(str(arrays["meta"]))
        param_ranges = {k: tuple(v) for k, v in meta["param_ranges"].items()}
    except (InvalidInputError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise DataFileError(
            f"data file {str(path)!r} has an unknown system or unreadable meta ({err}; a system of your own: "
            "load_dataset(path, system=...), kbjax identify --system package.module:Class)"
        ) from None
    params = {name: arrays[name] for name in system.param_names if name in arrays}
    try:
        seed = arrays["seed"]
        if seed.shape != () or seed.dtype.kind not in "iu":
            raise InvalidInputError(f"seed must be one integer, got {seed!r}")
        return Dataset(arrays["x"], arrays["u"], params, as_real_scalar("dt", arrays["dt"]), seed[()],
                       system.name, arrays["state_low"], arrays["state_high"], arrays["input_low"],
                       arrays["input_high"], param_ranges)
    except InvalidInputError as err:
        raise DataFileError(f"data file {str(path)!r}: {err}") from None


def _load_measured(path, arrays):
    missing = [k for k in ("x", "u", "dt") if k not in arrays]
    if missing:
        raise DataFileError(f"data file {str(path)!r} is missing arrays {missing} (a data set needs x, u and dt)")
    try:
        system = str(arrays["system"]) if "system" in arrays and arrays["system"].shape == () else None
        return Dataset.from_arrays(arrays["x"], arrays["u"], as_real_scalar("dt", arrays["dt"]),
                                   mask=arrays.get("mask"), system=system)
    except InvalidInputError as err:
        raise DataFileError(f"data file {str(path)!r}: {err}") from None
