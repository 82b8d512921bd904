"""Identification of a Koopman bilinear model from a data set: lifting + streamed EDMD.

`identify(data, nominal=system, rho=...)` builds the pruned derivative lifting of the nominal
system (deciding pruning on states of the data set), lifts every state of the data set chunk by
chunk, and accumulates the EDMD normal equations for all used pairs `(x_k, u_k, x_{k+1})`; each chunk is one
jitted call (lift + regressors + Gram), padded to a fixed size so it compiles once. The chunks
come from the data set's `blocks`: slices of arrays in memory (`Dataset`), or of a chunked store
read as it goes, the next chunk read in a thread while this one is lifted (`StoredDataset`).
In a `jax.distributed` run each process accumulates its part of the blocks and the sums are
added across the processes, so every process identifies the same model.
"""

import time
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .chunks import accumulate, row_blocks
from .dataset import Dataset, block_rows, check_dataset
from .edmd import NormalEquations, regressors
from .errors import InvalidInputError
from .lifting import Lifting, build_lifting
from .models import KBM, DataDomain
from .mpc.domain import declared_domain
from .progress import iterate
from .resources import check_fits, edmd_bytes
from .store import StoredDataset
from .systems import ControlAffineSystem
from .validation import check_positive

__all__ = ["Share", "identify", "nominal_system", "normal_equations"]


LIFT_BATCH = 100
"""Trajectories lifted and multiplied out at once inside a chunk's jitted call: the lifting's
intermediates for ~4,000 states stay in the CPU's cache (chunks of 1,000 trajectories lifted at
once took 2.5-3x the CPU time per trajectory)."""


def _sub_batches(C: int, target: int) -> tuple[int, int]:
    """`(k, size)`: `k` sub-batches of `size <= target` rows covering `C` rows (`k size >= C`,
    fewer than `k` rows to spare)."""
    k = -(-C // target)
    return k, -(-C // k)


def _batch_sums(lifting, x, u, w):
    """`(G, R, T, pairs)` of trajectories `x: (c, S+1, n_x)`, `u: (c, S, m)` with the pair
    weights `w: (c, S)` (0/1: used step of a real trajectory)."""
    c, S1, n_x = x.shape
    z = lifting.lift(x.reshape(-1, n_x).T).reshape(-1, c, S1)  # (N, c, S+1)
    w = w.reshape(-1)
    z_now = z[:, :, :-1].reshape(z.shape[0], -1)
    z_next = z[:, :, 1:].reshape(z.shape[0], -1) * w
    phi = regressors(z_now, jnp.moveaxis(u, 2, 0).reshape(u.shape[2], -1)) * w
    return phi @ phi.T, phi @ z_next.T, z_next @ z_next.T, jnp.sum(w)


@eqx.filter_jit
def _chunk_sums(lifting, x, u, valid, mask, batch):
    """Sums of one chunk of trajectories `x: (C, S+1, n_x)`, `u: (C, S, m)`, with the used steps
    `valid: (C, S)` and the real trajectories `mask: (C,)` (0/1); the last sum counts the pairs.
    The chunk is taken at most `batch` trajectories at a time (`lax.scan`, float64 sums); rows
    added to fill the last sub-batch repeat the first trajectory with weight 0."""
    C = x.shape[0]
    k, size = _sub_batches(C, batch)
    w = valid * mask[:, None]
    if k * size > C:
        fill = k * size - C
        x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (fill, *x.shape[1:]))])
        u = jnp.concatenate([u, jnp.broadcast_to(u[:1], (fill, *u.shape[1:]))])
        w = jnp.concatenate([w, jnp.zeros((fill, w.shape[1]), w.dtype)])
    batches = tuple(a.reshape(k, size, *a.shape[1:]) for a in (x, u, w))
    if k == 1:
        return _batch_sums(lifting, *(a[0] for a in batches))

    def add(sums, batch):
        return tuple(s + p for s, p in zip(sums, _batch_sums(lifting, *batch), strict=True)), None

    start = jax.eval_shape(lambda: _batch_sums(lifting, *(a[0] for a in batches)))
    sums, _ = jax.lax.scan(add, tuple(jnp.zeros(s.shape, s.dtype) for s in start), batches)
    return sums


def nominal_system(data: Dataset | StoredDataset, nominal: ControlAffineSystem | None = None) -> ControlAffineSystem:
    """The system `identify` builds the lifting on: `nominal`, checked against `data` (its sizes,
    and the state and input names of the data's own system when known; its parameters may
    differ), or the data's own system (`Dataset.own_system`) at its nominal parameters."""
    own = data.own_system()
    if nominal is None:
        if own is None:
            raise InvalidInputError(f"the data set's system {data.system!r} is not a registered one and the data set "
                                    f"does not carry it: pass the nominal system, identify(data, nominal=...)")
        return own
    if not isinstance(nominal, ControlAffineSystem):
        raise InvalidInputError(f"nominal must be a kbjax system (kbjax.systems), got {type(nominal).__name__}")
    n_x, m = data.x.shape[-1], data.u.shape[-1]
    if (nominal.n_x, nominal.n_u) != (n_x, m):
        raise InvalidInputError(f"nominal system {nominal.name!r} has {nominal.n_x} states and {nominal.n_u} inputs, "
                                f"the data set {n_x} and {m}")
    if own is not None and (own.state_names, own.input_names) != (nominal.state_names, nominal.input_names):
        raise InvalidInputError(f"nominal system {nominal.name!r} has states {list(nominal.state_names)} and inputs "
                                f"{list(nominal.input_names)}, the data set's system {own.name!r} "
                                f"{list(own.state_names)} and {list(own.input_names)}")
    return nominal


def _step_blocks(data, chunk, part):
    """`(x, u, valid)` blocks of `data.blocks(chunk, part)`, `valid: (n, S)` the used steps."""
    valid = data.valid
    if valid is None:
        return ((x, u, np.ones(u.shape[:2])) for x, u in data.blocks(chunk, part))
    rows = block_rows(data.n_trajectories, chunk, part)
    steps = row_blocks(len(rows), chunk, valid[rows.start : rows.stop].astype(np.float64))
    return ((x, u, v) for (x, u), (v,) in zip(data.blocks(chunk, part), steps, strict=True))


def _pruning_samples(data, n_prune_samples):
    """Up to `n_prune_samples` states of the used steps of `data`, drawn without replacement."""
    rng = np.random.default_rng(0)
    S1 = data.steps + 1
    valid = data.valid
    if valid is None:
        n_states = data.n_trajectories * S1
        flat = rng.choice(n_states, size=min(n_prune_samples, n_states), replace=False)
    else:
        used = np.zeros((data.n_trajectories, S1), bool)
        used[:, :-1] |= valid
        used[:, 1:] |= valid
        candidates = np.flatnonzero(used)
        flat = candidates[rng.choice(len(candidates), size=min(n_prune_samples, len(candidates)), replace=False)]
    return data.x[flat // S1, flat % S1]


def _checked(data, nominal, chunk, n_prune_samples):
    """`(system, chunk, n_prune_samples)` checked for `identify` and `normal_equations`."""
    if not isinstance(data, Dataset | StoredDataset):
        raise InvalidInputError(f"data must be a Dataset or a StoredDataset (generate_dataset, load_dataset), "
                                f"got {type(data).__name__}")
    if isinstance(data, Dataset):  # a store checks each chunk as it is read
        check_dataset(data)  # again: its arrays may have been changed in place since it was made
    system = nominal_system(data, nominal)
    if data.n_trajectories == 0:
        raise InvalidInputError("the data set holds no trajectories")
    if isinstance(data, Dataset) and data.n_pairs == 0:
        raise InvalidInputError("the data set holds no step with both of its states measured")
    chunk = check_positive("chunk", chunk, integer=True)
    n_prune_samples = check_positive("n_prune_samples", n_prune_samples, integer=True)
    return system, max(1, min(chunk, data.n_trajectories)), n_prune_samples


def normal_equations(data: Dataset | StoredDataset, rho: int = 2, chunk: int = 1000, n_prune_samples: int = 2000,
                     progress: bool = False, *, nominal: ControlAffineSystem | None = None,
                     part: tuple[int, int] = (0, 1)) -> tuple[Lifting, NormalEquations, float, float]:
    """The lifting of `identify(data, rho, ...)` and the EDMD normal equations of part `part =
    (index, count)` of `data`'s blocks of `chunk` trajectories (`Dataset.blocks`): the sums one
    of `count` processes adds; the sums of every part, added, are those of the whole data set.
    The lifting depends on `data`, `rho`, `n_prune_samples` and `nominal` only, so every part
    builds the same one. Returns `(lifting, eqs: NormalEquations, lifting_s, accumulate_s)`."""
    system, chunk, n_prune_samples = _checked(data, nominal, chunk, n_prune_samples)
    return _normal_equations(data, system, rho, chunk, n_prune_samples, progress, part)


def _normal_equations(data, system, rho, chunk, n_prune_samples, progress, part):
    t0 = time.perf_counter()
    lifting = build_lifting(system, rho, samples=_pruning_samples(data, n_prune_samples))
    check_fits(f"identify's EDMD (N = {lifting.N}, chunks of {chunk} trajectories of {data.steps} steps)",
               edmd_bytes(lifting.N, system.n_u, chunk, data.steps))
    t1 = time.perf_counter()
    rows = _domain_rows(system)
    eqs = NormalEquations(lifting.N, system.n_u, len(rows) + system.n_u)
    n_blocks = -(-len(block_rows(data.n_trajectories, chunk, part)) // chunk)
    blocks = iterate(_spanned(_step_blocks(data, chunk, part), rows, eqs), desc="identify", unit="chunk",
                     enabled=progress, total=n_blocks)
    sums, _ = accumulate(lambda x, u, valid, mask: _chunk_sums(lifting, jnp.asarray(x), jnp.asarray(u),
                                                               jnp.asarray(valid), jnp.asarray(mask), LIFT_BATCH),
                         blocks, chunk)
    if sums is not None:
        eqs.add(sums[:3], int(sums[3]))
    return lifting, eqs, t1 - t0, time.perf_counter() - t1


def _domain_rows(system):
    """The rows `G: (n_d, n_x)` of `system`'s declared domain, on which `identify` measures what
    its data spanned (`kbjax.mpc.domain`)."""
    domain = declared_domain(system)
    return np.zeros((0, system.n_x)) if domain is None else np.asarray(domain.G, np.float64)


def _spanned(blocks, rows, eqs):
    """The `(x, u, valid)` blocks, each covered in `eqs`'s range first: `rows @ x` over the states
    of its used pairs, then `u` over its used steps."""
    for x, u, valid in blocks:
        used = np.asarray(valid) > 0
        if used.any():
            states = np.zeros(used.shape[:1] + (used.shape[1] + 1,), bool)
            states[:, :-1] |= used
            states[:, 1:] |= used
            g, inputs = np.asarray(x, np.float64)[states] @ rows.T, np.asarray(u, np.float64)[used]
            eqs.cover(np.concatenate([g.min(0), inputs.min(0)]), np.concatenate([g.max(0), inputs.max(0)]))
        yield x, u, valid


def _data_domain(system, eqs):
    """The `DataDomain` of the range `eqs` tracked (`_spanned`)."""
    domain, rows = declared_domain(system), _domain_rows(system)
    lower, upper, n_d = tuple(eqs.lower.tolist()), tuple(eqs.upper.tolist()), len(rows)
    return DataDomain(tuple(tuple(r) for r in rows.tolist()), lower[:n_d], upper[:n_d],
                      () if domain is None else domain.names, lower[n_d:], upper[n_d:])


def _sum_across_processes(eqs):
    eqs.sum_across_processes()
    return eqs


class Share(NamedTuple):
    """This process's share of a data set identified by several: the blocks of part
    `part = (index, count)`, and `reduce(eqs)`, which returns the sums of every part's
    `NormalEquations` from this one's."""

    part: tuple[int, int]
    reduce: Callable[[NormalEquations], NormalEquations] | None = None


def identify(data: Dataset | StoredDataset, rho: int = 2, ridge: float = 0.0, chunk: int = 1000,
             n_prune_samples: int = 2000, progress: bool = False, *, nominal: ControlAffineSystem | None = None,
             share: Share | None = None) -> tuple[KBM, dict[str, Any]]:
    """Identify a `KBM` of order `rho` from a `Dataset` (or a `StoredDataset`).

    `nominal`: the system the derivative lifting is built on, at its nominal parameters (the
    paper's nominal model); its sizes and state names must be the data's, its parameters need
    not (default: the data set's own system, `nominal_system`). Only the used steps of the
    data set enter the fit (`Dataset.valid`).

    Several processes: `share` (a `Share`): this one accumulates part `share.part = (index,
    count)` of the blocks (`normal_equations`), then `share.reduce(eqs)` returns the sums of
    every part. Default: in a `jax.distributed` run of `count` processes, this process's part,
    reduced by `NormalEquations.sum_across_processes`; else the whole data set.

    The model records what its data spanned (`KBM.data_domain`: its training domain, on which
    predictions and controllers warn when they leave it).

    Returns `(model, report)`; `report` holds `N`, `n_raw`, the fit's residuals and condition
    number, the number of samples, and the time of each stage in seconds. Raises `ResourceError`
    (`kbjax.resources`) before a lifting or an EDMD chunk that would not fit in memory, and
    `InvalidInputError` if the data do not determine the model (fewer samples than regressors,
    or repeated ones: `NormalEquations.solve`) and `ridge` does not regularize it.
    """
    system, chunk, n_prune_samples = _checked(data, nominal, chunk, n_prune_samples)
    if not (isinstance(ridge, int | float | np.floating) and np.isfinite(ridge) and ridge >= 0):
        # checked here, not only by the solve: that comes after the whole data set is lifted
        raise InvalidInputError(f"ridge must be a finite number >= 0, got {ridge!r}")
    if share is None:
        part = (jax.process_index(), jax.process_count())
        reduce = _sum_across_processes if part[1] > 1 else None
    else:
        part, reduce = share
    lifting, eqs, lifting_s, accumulate_s = _normal_equations(data, system, rho, chunk, n_prune_samples, progress,
                                                              part)
    t1 = time.perf_counter()
    if reduce is not None:
        eqs = reduce(eqs)
    t2 = time.perf_counter()
    if not (np.all(np.isfinite(eqs.G)) and np.all(np.isfinite(eqs.R))):
        raise InvalidInputError(f"the lifted data set is not finite: its states (largest |x| = "
                                f"{np.max(np.abs(data.x)):.3g}) are too large for the lifting of order {rho}")
    fit = eqs.solve(ridge)
    t3 = time.perf_counter()
    model = KBM(jnp.asarray(fit.A), jnp.asarray(fit.B), jnp.asarray(fit.H), lifting, float(data.dt),
                _data_domain(system, eqs))
    report = {
        "N": lifting.N, "n_raw": lifting.n_raw, "rho": int(rho), "n_samples": fit.n_samples,
        "condition_number": fit.condition_number,
        "residual_rms_outputs": fit.residual_rms[: system.n_y].tolist(),
        "relative_residual_max": float(np.max(fit.relative_residual)),
        "lifting_s": lifting_s, "edmd_accumulate_s": accumulate_s + t2 - t1, "solve_s": t3 - t2,
    }
    return model, report
