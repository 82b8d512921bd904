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
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from .errors import DataFileError, InvalidInputError
from .io import load_npz, save_npz
from .progress import iterate
from .resources import check_dt, check_fits, dataset_bytes
from .simulate import _simulate
from .systems import SYSTEMS, get_system
from .systems.base import ControlAffineSystem, check_system
from .validation import as_real_array, as_real_scalar, check_array, check_finite, check_positive, check_seed


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Trajectories `x: (K, S+1, n_x)` under inputs `u: (K, S, m)` with parameters `params`
    (`{name: (K,)}`), sampled every `dt` seconds from `seed`; `system` is the system's name."""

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

    def __post_init__(self):
        """Check every field (`check_dataset`); the arrays are stored as float64."""
        for name, value in check_dataset(self).items():
            object.__setattr__(self, name, value)

    @property
    def n_trajectories(self):
        return self.x.shape[0]

    @property
    def steps(self):
        return self.u.shape[1]

    def blocks(self, size, part=(0, 1)):
        """`(x, u)` of trajectories `0..size-1`, `size..2 size-1`, ... (the last may be shorter);
        with `part = (index, count)` only the `index`-th of `count` contiguous runs of them."""
        rows = block_rows(self.n_trajectories, size, part)
        for start in range(rows.start, rows.stop, size):
            yield self.x[start : min(start + size, rows.stop)], self.u[start : min(start + size, rows.stop)]


def block_rows(n, size, part):
    """The trajectories `range(start, stop)` of part `part = (index, count)` of `n` trajectories
    cut into blocks of `size`: the blocks are split into `count` contiguous runs as evenly as
    can be, and every block belongs to exactly one part."""
    index, count = part
    blocks = -(-n // size)
    return range(min(n, blocks * index // count * size), min(n, blocks * (index + 1) // count * size))


def check_dataset(data):
    """The fields of `data` as checked: raises `InvalidInputError` naming the field (and the
    trajectory and step of a NaN/inf) unless `x: (K, S+1, n_x)` and `u: (K, S, m)` (S >= 1) and
    each parameter `(K,)` hold finite real numbers, `dt` is a positive finite number, `seed` a
    non-negative integer, and the sampling bounds `(n_x,)`, `(m,)` and `param_ranges`
    (`{name: (low, high)}`) are finite. For a registered system (`kbjax.systems.get_system`;
    `identify` needs one) the sizes and parameter names are the system's and the parameters
    inside its bounds. Returns `{field: checked value}` (arrays as float64)."""
    if not isinstance(data.system, str):
        raise InvalidInputError(f"system must be a system's name, got {data.system!r}")
    system = get_system(data.system) if data.system in SYSTEMS else None  # else a user-defined system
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
    names = system.param_names if system is not None else tuple(data.params)
    got = sorted(map(str, data.params))
    if got != sorted(names):
        raise InvalidInputError(f"params must hold the parameter arrays {list(names)}, got {got}")
    params = {name: check_array(f"parameter array {name!r}", data.params[name], (x.shape[0],),
                                axes=("trajectory",)) for name in names}
    if system is not None:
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
    return dict(x=x, u=u, params=params, dt=check_positive("dt", data.dt), seed=check_seed("seed", data.seed),
                **bounds, param_ranges=ranges)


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


def simulate_chunk(system, param_ranges, steps, dt, seed, start, size):
    """Trajectories `start .. start+size-1` of the data set of `seed` (each from `(seed, i)`
    alone): states `x: (size, steps+1, n_x)`, inputs `u: (size, steps, m)` and parameters
    `{name: (size,)}` as float64 numpy arrays."""
    x0, us, p = _sample(system, _frozen(param_ranges), steps, seed, start, size)
    xs = _simulate(system, x0, us, system.make_params(**p), jnp.float64(dt))
    return np.asarray(xs), np.asarray(us), {name: np.asarray(v) for name, v in p.items()}


def generate_dataset(system, n, steps, dt, seed=0, param_ranges=None, chunk=10_000, progress=False):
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
                   np.asarray(i_low), np.asarray(i_high), param_ranges)


class _frozen(dict):
    """A hashable dict, so parameter ranges can be a static jit argument."""

    def __hash__(self):
        return hash(tuple(sorted(self.items())))


def save_dataset(path, data):
    """Write `data` to the `.npz` file `path` atomically (arrays `x`, `u`, one per parameter,
    `dt`, `seed`, `system`, the sampling bounds, and `meta` as JSON)."""
    meta = {"kbjax_version": __version__, "param_ranges": data.param_ranges,
            "distribution": __doc__.split("Distribution")[1].split("Trajectory `i`")[0].strip()}
    save_npz(
        path, x=data.x, u=data.u, **data.params, dt=np.float64(data.dt), seed=np.int64(data.seed),
        system=np.array(data.system), state_low=data.state_low, state_high=data.state_high,
        input_low=data.input_low, input_high=data.input_high, meta=np.array(json.dumps(meta)),
    )


def load_dataset(path):
    """Read and check a data set written by `save_dataset` (a `.npz` file), or open a chunked
    store written by `kbjax.store.write_store` (a `.zarr` directory) lazily; raise
    `DataFileError` if it is not one."""
    if str(path).rstrip("/").endswith(".zarr"):
        from .store import open_store

        return open_store(path)
    arrays = load_npz(path, "data file")
    required = ["x", "u", "dt", "seed", "system", "meta",
                "state_low", "state_high", "input_low", "input_high"]
    missing = [k for k in required if k not in arrays]
    if missing:
        raise DataFileError(f"data file {str(path)!r} is missing arrays {missing}")
    try:
        system = get_system(str(arrays["system"]))
        meta = json.loads(str(arrays["meta"]))
        param_ranges = {k: tuple(v) for k, v in meta["param_ranges"].items()}
    except (InvalidInputError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise DataFileError(
            f"data file {str(path)!r} has an unknown system or unreadable meta ({err})"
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
