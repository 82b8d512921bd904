"""Parameter-dependent Koopman bilinear models: one KBM for each value of the physical parameters.

A `ParametricKBM` holds `P = 2^q` bilinear models `(A_i, B_i, H_i)` over one lifting and
combines them with the multilinear monomials of the `q` variable parameters, scaled to
`s = (p - center) / half_width` in `[-1, 1]` over the identification box:

    A(p) = sum_i c_i(s) A_i   (and B, H alike),   c(s) = [1, s_1, s_2, s_1 s_2]   (q = 2),

so `at(p)` is the KBM `z+ = A(p) z + B(p) u + sum_j u_j H_j(p) z` (eq. 8) of a plant with
parameters `p`. The coefficients are fitted jointly by bilinear EDMD (`kbjax.edmd`) on a data
set whose trajectories each have their own parameters drawn over the box: the regressors are
`c(s_k) (x) phi(z, u)`, `D = P (N + m N + m)` of them. Multilinear in the parameters is what the
tractor-trailer needs: its vector field is linear in the slip `mu` (`mu` scales the drift) and
smooth in `kappa` (through `tan(kappa phi)`); over a box of width 0.15 the fitted family
predicts as well as KBMs identified at a fixed `(mu, kappa)` (`tests/test_parametric.py`).

The lifting is fixed (e.g. the offline KBM's), so the lifted states of every member share
their coordinates and a controller can switch members between steps.
"""

import dataclasses
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .chunks import accumulate, row_blocks
from .dataset import Dataset, generate_dataset
from .edmd import regressors, scaled_ridge_solve
from .errors import InvalidInputError
from .models import KBM
from .progress import iterate
from .systems import TractorTrailer

if TYPE_CHECKING:
    from .lifting import Lifting
    from .systems.base import ControlAffineSystem

__all__ = ["DEFAULT_BOX", "DEFAULT_INPUT_FRACTION", "as_family", "build_family", "family_dataset",
           "identify_parametric",
           "ParametricKBM"]


class ParametricKBM(eqx.Module):
    """KBMs `at(theta)` for the variable parameters `theta: (q,)` (module docstring).

    **Fields:** `A: (P, N, N)`, `B: (P, N, m)`, `H: (P, m, N, N)`, `center, half_width: (q,)`;
    static: `lifting`, `dt`, `names` (the `q` variable parameters, in `system.param_names`
    order), `box` (`((low, high), ...)` of each, the identification box), `fixed` (`((name,
    value), ...)` of the parameters held constant in the data).
    """

    A: jax.Array
    B: jax.Array
    H: jax.Array
    center: jax.Array
    half_width: jax.Array
    lifting: object = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    box: tuple = eqx.field(static=True)
    fixed: tuple = eqx.field(static=True)

    @property
    def system(self) -> "ControlAffineSystem":
        return self.lifting.system

    def coefficients(self, theta: ArrayLike) -> jax.Array:
        """`c: (P,)`, the multilinear monomials of the scaled `theta: (q,)` (subset `i` by bits)."""
        return _monomials((theta - self.center) / self.half_width)

    def at(self, theta: ArrayLike) -> KBM:
        """The `KBM` of the parameters `theta: (q,)` (values of `names`)."""
        c = self.coefficients(jnp.asarray(theta))
        return KBM(jnp.tensordot(c, self.A, 1), jnp.tensordot(c, self.B, 1), jnp.tensordot(c, self.H, 1),
                   self.lifting, self.dt)

    def params(self, theta: ArrayLike) -> Any:
        """The system's parameter pytree for `theta: (q,)` and the fixed values."""
        values = dict(self.fixed) | dict(zip(self.names, theta, strict=True))
        return self.system.make_params(**values)


def _monomials(s):
    """`(2^q, *batch)`: the products of the variables of each subset of the `q` scaled parameters
    `s: (q, *batch)`, subset `i` holding the variables of the set bits of `i`."""
    subsets = [[j for j in range(s.shape[0]) if i >> j & 1] for i in range(2 ** s.shape[0])]
    return jnp.stack([jnp.prod(s[np.array(idx)], axis=0) if idx else jnp.ones(s.shape[1:], s.dtype) for idx in subsets])


@eqx.filter_jit
def _chunk_sums(lifting, x, u, s, mask):
    """Normal-equation sums of one chunk: `x: (C, S+1, n_x)`, `u: (C, S, m)`, scaled parameters
    `s: (C, q)`, `mask: (C,)`."""
    C, S1, n_x = x.shape
    z = lifting.lift(x.reshape(-1, n_x).T).reshape(-1, C, S1)  # (N, C, S+1)
    z_now, z_next = z[:, :, :-1].reshape(z.shape[0], -1), z[:, :, 1:].reshape(z.shape[0], -1)
    phi = regressors(z_now, jnp.moveaxis(u, 2, 0).reshape(u.shape[2], -1))  # (D, C S)
    w = jnp.repeat(_monomials(s.T) * mask, S1 - 1, axis=1)  # (P, C S)
    full = (w[:, None] * phi[None]).reshape(-1, phi.shape[1])  # (P D, C S)
    z_next = z_next * jnp.repeat(mask, S1 - 1)
    return full @ full.T, full @ z_next.T


def identify_parametric(data: Dataset, lifting: "Lifting", box: Mapping[str, tuple[float, float]] | None = None,
                        ridge: float = 1e-10, chunk: int = 500, progress: bool = False
                        ) -> tuple["ParametricKBM", dict[str, Any]]:
    """Fit a `ParametricKBM` over `lifting` to `data` (a `Dataset` whose trajectories each
    have their own parameters, e.g. drawn uniform over `box`).

    `box`: `{name: (low, high)}` of the variable parameters (default `data.param_ranges`;
    a parameter with `low == high` is held at that value). `ridge`: Tikhonov term on the
    Jacobi-scaled normal equations. Returns `(model, report)`; `report` holds `N`, `P`, the
    number of samples, the condition number of the scaled Gram matrix and the time.
    """
    start = time.perf_counter()
    if not isinstance(data, Dataset):
        raise InvalidInputError(f"data must be a kbjax.dataset.Dataset, got {type(data).__name__}")
    system = lifting.system
    if system.name != data.system:
        raise InvalidInputError(f"lifting is for {system.name!r}, data for {data.system!r}")
    box = dict(data.param_ranges if box is None else box)
    if set(box) != set(system.param_names):
        raise InvalidInputError(f"box must give a range for each of {system.param_names}, got {sorted(box)}")
    names = tuple(n for n in system.param_names if box[n][1] > box[n][0])
    fixed = tuple((n, float(box[n][0])) for n in system.param_names if n not in names)
    for n, v in fixed:
        if not np.allclose(data.params[n], v, rtol=0, atol=1e-12):
            raise InvalidInputError(f"box holds {n} at {v}, but the data set's {n} varies")
    center = np.array([0.5 * (box[n][0] + box[n][1]) for n in names])
    half = np.array([0.5 * (box[n][1] - box[n][0]) for n in names])
    s = np.zeros((data.n_trajectories, len(names)))
    for j, n in enumerate(names):
        s[:, j] = (data.params[n] - center[j]) / half[j]
    N, m, P = lifting.N, system.n_u, 2 ** len(names)
    D = P * (N + m * N + m)
    K = data.n_trajectories
    chunk = max(1, min(chunk, K))
    blocks = iterate(row_blocks(K, chunk, data.x, data.u, s), desc="identify family", unit="chunk",
                     enabled=progress, total=-(-K // chunk))
    (G, R), _ = accumulate(lambda x, u, s, mask: _chunk_sums(lifting, jnp.asarray(x), jnp.asarray(u),
                                                             jnp.asarray(s), jnp.asarray(mask)), blocks, chunk)
    W, cond = scaled_ridge_solve(G, R, ridge)  # (D, N)
    blocks = W.T.reshape(N, P, N + m * N + m).transpose(1, 0, 2)  # (P, N, N + mN + m): [A, H_1..H_m, B]
    A = blocks[:, :, :N]
    H = np.stack([blocks[:, :, N + j * N : N + (j + 1) * N] for j in range(m)], axis=1)
    B = blocks[:, :, N + m * N :]
    model = ParametricKBM(jnp.asarray(A), jnp.asarray(B), jnp.asarray(H), jnp.asarray(center), jnp.asarray(half),
                          lifting, float(data.dt), names, tuple((float(box[n][0]), float(box[n][1])) for n in names),
                          fixed)
    report = {"N": N, "P": P, "regressors": D, "n_samples": K * data.steps,
              "condition_number": cond,
              "time_s": time.perf_counter() - start}
    return model, report


# The family's default identification set: the box holds the parameters of the adaptation study
# (mu in [0.95, 1.0], kappa in [0.9, 0.98]) with a margin, and the inputs are drawn from half the
# input box: closed-loop tracking uses small inputs, and a KBM fitted there predicts them better
# (parking, mu = 0.95, kappa = 0.9: K-BMPC's e_x0y0 0.0076 m against 0.0086 m from the full box).
DEFAULT_BOX = {"mu": (0.9, 1.05), "kappa": (0.85, 1.05)}
DEFAULT_INPUT_FRACTION = 0.5


def family_dataset(system: TractorTrailer, n: int, steps: int, dt: float,
                   box: Mapping[str, tuple[float, float]] | None = None,
                   input_fraction: float = DEFAULT_INPUT_FRACTION, seed: int = 0) -> Dataset:
    """`n` trajectories of `steps` steps of the tractor-trailer `system` drawn like the training
    set (`kbjax.dataset`) but with the parameters uniform over `box` (`DEFAULT_BOX` if omitted)
    and the inputs uniform over `input_fraction` of the input box."""
    if not 0 < input_fraction <= 1:
        raise InvalidInputError(f"input_fraction must lie in (0, 1], got {input_fraction!r}")
    if not isinstance(system, TractorTrailer):
        raise InvalidInputError(f"family_dataset draws tractor-trailer data, got system {system.name!r}")
    sampler = eqx.tree_at(lambda s: (s.omega_max, s.a_max), system,
                          (input_fraction * system.omega_max, input_fraction * system.a_max))
    data = generate_dataset(sampler, n, steps, dt, seed, DEFAULT_BOX if box is None else box)
    return dataclasses.replace(data, plant=system)



def as_family(value: object, name: str = "family") -> "ParametricKBM":
    """`value` if it is a `ParametricKBM`; `InvalidInputError` naming `name` otherwise."""
    if not isinstance(value, ParametricKBM):
        raise InvalidInputError(f"{name} must be a kbjax.parametric.ParametricKBM, got {type(value).__name__}")
    return value


def build_family(lifting: "Lifting", dt: float, n: int = 5000, steps: int = 40,
                 box: Mapping[str, tuple[float, float]] | None = None, input_fraction: float = DEFAULT_INPUT_FRACTION,
                 seed: int = 0, progress: bool = False) -> tuple["ParametricKBM", dict[str, Any]]:
    """A `ParametricKBM` over `lifting` (e.g. the offline KBM's) identified on `family_dataset`.
    Returns `(model, report)`."""
    data = family_dataset(lifting.system, n, steps, dt, box, input_fraction, seed)
    return identify_parametric(data, lifting, data.param_ranges, progress=progress)
