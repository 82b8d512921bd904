"""Identification of a Koopman bilinear model from a data set: lifting + streamed EDMD.

`identify(data, rho)` builds the pruned derivative lifting of the data's system (deciding
pruning on states of the data set), lifts every state of the data set chunk by chunk, and
accumulates the EDMD normal equations for all pairs `(x_k, u_k, x_{k+1})`; each chunk is one
jitted call (lift + regressors + Gram), padded to a fixed size so it compiles once. The chunks
come from the data set's `blocks`: slices of arrays in memory (`Dataset`), or of a chunked store
read as it goes, the next chunk read in a thread while this one is lifted (`StoredDataset`).
In a `jax.distributed` run each process accumulates its part of the blocks and the sums are
added across the processes, so every process identifies the same model.
"""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .dataset import Dataset, block_rows, check_dataset
from .edmd import NormalEquations, regressors
from .errors import InvalidInputError
from .lifting import build_lifting
from .models import KBM
from .progress import iterate
from .resources import check_fits, edmd_bytes
from .store import StoredDataset
from .systems import get_system
from .validation import check_positive


@eqx.filter_jit
def _chunk_sums(lifting, x, u, mask):
    """Sums of one chunk of trajectories `x: (C, S+1, n_x)`, `u: (C, S, m)`, `mask: (C,)`."""
    C, S1, n_x = x.shape
    z = lifting.lift(x.reshape(-1, n_x).T).reshape(-1, C, S1)  # (N, C, S+1)
    w = jnp.repeat(mask, S1 - 1)
    z_now = z[:, :, :-1].reshape(z.shape[0], -1)
    z_next = z[:, :, 1:].reshape(z.shape[0], -1) * w
    phi = regressors(z_now, jnp.moveaxis(u, 2, 0).reshape(u.shape[2], -1)) * w
    return phi @ phi.T, phi @ z_next.T, z_next @ z_next.T


def identify(data, rho=2, ridge=0.0, chunk=1000, n_prune_samples=2000, progress=False):
    """Identify a `KBM` of order `rho` from a `Dataset`.

    Returns `(model, report)`; `report` holds `N`, `n_raw`, the fit's residuals and condition
    number, the number of samples, and the time of each stage in seconds. Raises `ResourceError`
    (`kbjax.resources`) before a lifting or an EDMD chunk that would not fit in memory.
    """
    if not isinstance(data, Dataset | StoredDataset):
        raise InvalidInputError(f"data must be a Dataset or a StoredDataset (generate_dataset, load_dataset), "
                                f"got {type(data).__name__}")
    if isinstance(data, Dataset):  # a store checks each chunk as it is read
        check_dataset(data)  # again: its arrays may have been changed in place since it was made
    system = get_system(data.system)
    if data.n_trajectories == 0:
        raise InvalidInputError("the data set holds no trajectories")
    chunk = check_positive("chunk", chunk, integer=True)
    n_prune_samples = check_positive("n_prune_samples", n_prune_samples, integer=True)
    if not (isinstance(ridge, int | float | np.floating) and np.isfinite(ridge) and ridge >= 0):
        # checked here, not only by the solve: that comes after the whole data set is lifted
        raise InvalidInputError(f"ridge must be a finite number >= 0, got {ridge!r}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    n_states = data.n_trajectories * (data.steps + 1)
    flat = rng.choice(n_states, size=min(n_prune_samples, n_states), replace=False)
    samples = data.x[flat // (data.steps + 1), flat % (data.steps + 1)]
    lifting = build_lifting(system, rho, samples=samples)
    K = data.n_trajectories
    chunk = max(1, min(chunk, K))
    check_fits(f"identify's EDMD (N = {lifting.N}, chunks of {chunk} trajectories of {data.steps} steps)",
               edmd_bytes(lifting.N, system.n_u, chunk, data.steps))
    t1 = time.perf_counter()
    eqs = NormalEquations(lifting.N, system.n_u)
    part = (jax.process_index(), jax.process_count())
    n_blocks = -(-len(block_rows(K, chunk, part)) // chunk)
    for x, u in iterate(data.blocks(chunk, part), desc="identify", unit="chunk", enabled=progress, total=n_blocks):
        n = len(x)
        if n < chunk:  # pad so every chunk has the compiled shape
            x = np.concatenate([x, np.repeat(x[:1], chunk - n, axis=0)])
            u = np.concatenate([u, np.repeat(u[:1], chunk - n, axis=0)])
        mask = (np.arange(chunk) < n).astype(np.float64)
        eqs.add(_chunk_sums(lifting, jnp.asarray(x), jnp.asarray(u), jnp.asarray(mask)), n * data.steps)
    if part[1] > 1:
        eqs.sum_across_processes()
    t2 = time.perf_counter()
    if not (np.all(np.isfinite(eqs.G)) and np.all(np.isfinite(eqs.R))):
        raise InvalidInputError(f"the lifted data set is not finite: its states (largest |x| = "
                                f"{np.max(np.abs(data.x)):.3g}) are too large for the lifting of order {rho}")
    try:
        fit = eqs.solve(ridge)
    except np.linalg.LinAlgError:
        raise InvalidInputError("the data set does not determine the model (its normal equations are "
                                "singular): give more varied trajectories or a ridge > 0") from None
    t3 = time.perf_counter()
    model = KBM(jnp.asarray(fit.A), jnp.asarray(fit.B), jnp.asarray(fit.H), lifting, float(data.dt))
    report = {
        "N": lifting.N, "n_raw": lifting.n_raw, "rho": int(rho), "n_samples": fit.n_samples,
        "condition_number": fit.condition_number,
        "residual_rms_outputs": fit.residual_rms[: system.n_y].tolist(),
        "relative_residual_max": float(np.max(fit.relative_residual)),
        "lifting_s": t1 - t0, "edmd_accumulate_s": t2 - t1, "solve_s": t3 - t2,
    }
    return model, report
