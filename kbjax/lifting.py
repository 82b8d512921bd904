"""Derivative-based lifting (paper section III-C, eq. 9-12).

For a control-affine system with nominal vector fields `v_0 = f`, `v_j = g_j` (j = 1..m), every
scalar base function `b` (each output `h_i` and each state `x_i`) spawns a tower of Lie
derivatives: level 0 is `[L_f b, L_g1 b, ..., L_gm b]` (for `b = x_i` that is
`F_i^(0) = [f_i, g_i1, ..., g_im]`, eq. 9), and each element of level n spawns m+1 elements of
level n+1 (eq. 10). The raw lifting of order `rho` is

    psi_x(x) = [h(x), L_w b(x) for each base b and each word w of length 1..rho+1],

with `L_w b = L_{w_n} ... L_{w_1} b` (w_1 applied first). It is computed from the nominal
dynamics with `jax.jvp` (`L_v phi(x) = d/de phi(x + e v(x))`), never by hand.

Most raw observables are zero, constant, or linear combinations of others (for the
tractor-trailer at rho = 2, 554 raw, about 48 kept). `build_lifting` keeps the outputs first (so
`C = [I, 0]`) and then, in raw order, each observable whose values on sample states are not
(numerically) in the span of those already kept. Decision rule, on `n_samples` states drawn
from the data distribution with each column scaled to unit RMS: an observable is *zero* if its
RMS is below `zero_tol`; *constant* if its standard deviation is below `zero_tol` times its
RMS; *dependent* if the residual of its least-squares projection onto the kept columns is
below `dependence_tol` (relative). Only the kept observables are evaluated afterwards.
"""

import dataclasses
import itertools
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import InvalidInputError
from .resources import check_fits, check_order, lifting_bytes, raw_lifting_size
from .systems.base import check_system

if TYPE_CHECKING:
    from .systems.base import ControlAffineSystem

__all__ = ["Observable", "raw_observables", "evaluate", "Lifting", "select_observables", "build_lifting"]


@dataclasses.dataclass(frozen=True)
class Observable:
    """`L_w b`: base function `base` (index into `[h_1..h_ny, x_1..x_nx]`) and word `word`
    (vector-field indices, 0 = f, j = g_j, applied left to right); `word == ()` is `b` itself."""

    base: int
    word: tuple[int, ...]

    def name(self, system: "ControlAffineSystem") -> str:
        bases = [f"h_{n}" for n in system.output_names] + list(system.state_names)
        fields = ["f"] + [f"g_{n}" for n in system.input_names]
        return "".join(f"L_{fields[i]} " for i in reversed(self.word)) + bases[self.base]


def raw_observables(system: "ControlAffineSystem", rho: int) -> list[Observable]:
    """The raw lifting's observables in order: outputs, then each base's tower of order rho."""
    rho = int(rho)
    if rho < 0:
        raise InvalidInputError(f"rho must be a non-negative integer, got {rho}")
    n_base, n_fields = system.n_y + system.n_x, system.n_u + 1
    obs = [Observable(i, ()) for i in range(system.n_y)]
    for base in range(n_base):
        for order in range(1, rho + 2):
            obs += [Observable(base, w) for w in itertools.product(range(n_fields), repeat=order)]
    return obs


def _vector_fields(system, params):
    """`[f, g_1, ..., g_m]` as functions `x: (n_x, *batch) -> (n_x, *batch)`."""

    def g_j(j):
        def field(x):
            g = system.input_matrix(x, params)
            col = jnp.asarray(g[:, j])
            return jnp.broadcast_to(col.reshape(col.shape + (1,) * (x.ndim - col.ndim)), x.shape)

        return field

    return [lambda x: system.drift(x, params)] + [g_j(j) for j in range(system.n_u)]


def _level_functions(system, nodes_per_level, params):
    """Functions evaluating each level of the tower, restricted to the given nodes.

    `nodes_per_level[n]` lists the observables (words of length n+1) wanted at level n; each
    one's parent must be in the level before. Level n+1 is computed from level n by one
    `jax.jvp`, `vmap`ped over the vector fields it needs as tangents, so shared prefixes are
    differentiated once and the primal is traced once per level: one `jvp` per field would
    nest `(m+1)^rho` copies of the dynamics into the program (the tractor-trailer's lifting at
    rho = 2 took tens of seconds to trace and compile).
    Returns functions `x: (n_x, *batch) -> (len(nodes_per_level[n]), *batch)`.
    """
    fields = _vector_fields(system, params)
    n_base = system.n_y + system.n_x
    prev_fn = lambda x: jnp.concatenate([system.output(x), x], axis=0)  # noqa: E731
    prev_index = {(b, ()): b for b in range(n_base)}
    fns = []
    for nodes in nodes_per_level:
        rows = [(fields_idx, prev_index[(o.base, o.word[:-1])]) for o in nodes for fields_idx in [o.word[-1]]]

        def level(x, prev_fn=prev_fn, rows=rows):
            if not rows:
                return jnp.zeros((0,) + x.shape[1:])
            used = sorted({j for j, _ in rows})
            tangents = jnp.stack([fields[j](x) for j in used])
            derivs = jax.vmap(lambda t, prev_fn=prev_fn: jax.jvp(prev_fn, (x,), (t,))[1])(tangents)
            slot = {j: i for i, j in enumerate(used)}
            return derivs[np.array([slot[j] for j, _ in rows]), np.array([r for _, r in rows])]

        fns.append(level)
        prev_fn, prev_index = level, {(o.base, o.word): i for i, o in enumerate(nodes)}
    return fns


def evaluate(system: "ControlAffineSystem", observables: Sequence[Observable], x: ArrayLike,
             params: Any = None) -> jax.Array:
    """Observables at states `x: (n_x, *batch)` -> `(len(observables), *batch)`."""
    params = system.nominal_params() if params is None else params
    wanted = set(observables)
    for o in observables:  # every ancestor of a wanted node is needed
        wanted |= {Observable(o.base, o.word[:k]) for k in range(1, len(o.word))}
    depth = max((len(o.word) for o in observables), default=0)
    per_level = [sorted((o for o in wanted if len(o.word) == n + 1), key=_order) for n in range(depth)]
    fns = _level_functions(system, per_level, params)
    values = {}
    base_values = jnp.concatenate([system.output(x), x], axis=0)
    for b in range(system.n_y + system.n_x):
        values[Observable(b, ())] = base_values[b]
    for nodes, fn in zip(per_level, fns):
        if nodes:
            out = fn(x)
            values.update({o: out[i] for i, o in enumerate(nodes)})
    return jnp.stack([values[o] for o in observables])


def _order(o):
    return (o.base, o.word)


@dataclasses.dataclass(frozen=True)
class Lifting:
    """A pruned derivative lifting `psi_x: (n_x, *batch) -> (N, *batch)` of order `rho`.

    `observables` are the kept ones (outputs first); `n_raw` the raw count. Call it or use
    `lift`. Hashable, so it can be a static field of a model.
    """

    system: object
    rho: int
    observables: tuple[Observable, ...]
    n_raw: int

    @property
    def N(self) -> int:
        return len(self.observables)

    def lift(self, x: ArrayLike) -> jax.Array:
        """`z = psi_x(x)`: `x: (n_x, *batch)` -> `(N, *batch)`."""
        return evaluate(self.system, self.observables, x)

    __call__ = lift

    def names(self) -> list[str]:
        return [o.name(self.system) for o in self.observables]

    def __hash__(self):
        return hash((self.system.name, self.rho, self.observables))

    def __eq__(self, other):
        return (isinstance(other, Lifting) and self.system == other.system and self.rho == other.rho
                and self.observables == other.observables)


def select_observables(values: np.ndarray, n_keep_first: int, zero_tol: float = 1e-10,
                       dependence_tol: float = 1e-7) -> list[int]:
    """Indices of the columns of `values: (M, R)` to keep (see the module docstring).

    The first `n_keep_first` columns (the outputs) are kept unconditionally.
    """
    values = np.asarray(values, np.float64)
    rms = np.sqrt(np.mean(values**2, axis=0))
    keep, basis = [], np.zeros((values.shape[0], 0))
    scale_ref = max(np.max(rms), 1.0)
    for r in range(values.shape[1]):
        col = values[:, r]
        if r >= n_keep_first:
            if rms[r] <= zero_tol * scale_ref or np.std(col) <= zero_tol * rms[r] * 1e3:
                continue
        unit = col / max(rms[r], 1e-300)
        resid = unit - basis @ (basis.T @ unit)
        resid = resid - basis @ (basis.T @ resid)  # re-orthogonalize once (Gram-Schmidt twice)
        norm = np.linalg.norm(resid)
        rel = norm / max(np.linalg.norm(unit), 1e-300)
        if r >= n_keep_first and rel <= dependence_tol:
            continue
        keep.append(r)
        if rel > dependence_tol:  # a forced (output) column in the span adds no direction
            basis = np.column_stack([basis, resid / norm])
    return keep


def _live_values(system, rho, samples, zero_tol):
    """Values `{observable: (M,)}` of every raw observable that is not constant on `samples`.

    The tower is grown level by level and only non-constant nodes are differentiated further:
    the Lie derivative of a constant is zero, so a constant node's whole subtree is zero or
    constant and is dropped by the pruning rule anyway.
    """
    params = system.nominal_params()
    n_fields = system.n_u + 1
    x = samples.T
    base = np.asarray(jnp.concatenate([system.output(x), x], axis=0))
    values = {Observable(i, ()): base[i] for i in range(system.n_y)}
    live = [Observable(b, ()) for b in range(system.n_y + system.n_x)]
    per_level = []
    for _ in range(rho + 1):
        nodes = sorted((Observable(o.base, o.word + (j,)) for o in live for j in range(n_fields)), key=_order)
        per_level.append(nodes)
        out = np.asarray(jax.jit(_level_functions(system, per_level, params)[-1])(x))
        if not np.all(np.isfinite(out)):
            raise InvalidInputError(f"the order-{len(per_level) - 1} Lie derivatives of {system.name} are not finite "
                                    f"on the pruning samples (states up to {np.max(np.abs(samples)):.3g} in size)")
        live = []
        for o, v in zip(nodes, out):
            if np.std(v) > zero_tol * max(np.sqrt(np.mean(v**2)), 1.0):
                values[o] = v
                live.append(o)
        per_level[-1] = live
    return values


def build_lifting(system: "ControlAffineSystem", rho: int = 2, samples: ArrayLike | None = None,
                  n_samples: int = 2000, seed: int = 12345, zero_tol: float = 1e-10,
                  dependence_tol: float = 1e-7) -> Lifting:
    """Build the pruned derivative lifting of order `rho` for `system` (nominal parameters).

    `samples: (M, n_x)` are states to decide pruning on; if omitted, `n_samples` states are
    drawn with `system.sample_state` from `seed`. `rho <= resources.MAX_ORDER`; a raw lifting
    that would not fit in memory is refused (`ResourceError`) before it is listed.
    """
    rho = check_order(rho)
    check_system(system)
    n_prune = n_samples if samples is None else len(samples)
    check_fits(f"the derivative lifting of order {rho} ({raw_lifting_size(system.n_x, system.n_y, system.n_u, rho)} "
               f"raw observables on {n_prune} states)",
               lifting_bytes(system.n_x, system.n_y, system.n_u, rho, n_prune))
    raw = raw_observables(system, rho)
    if samples is None:
        keys = jax.random.split(jax.random.key(seed), n_samples)
        samples = jax.vmap(system.sample_state)(keys)
    samples = jnp.asarray(samples, jnp.float64)
    try:
        with np.errstate(over="raise"):  # the pruning's sums of squares must stay finite
            live = _live_values(system, int(rho), samples, zero_tol)
            candidates = [o for o in raw if o in live]
            values = np.stack([live[o] for o in candidates], axis=1)
            if not np.all(np.isfinite(values)):
                raise InvalidInputError("raw observables are not finite on the sample states")
            keep = select_observables(values, system.n_y, zero_tol, dependence_tol)
    except FloatingPointError:
        raise InvalidInputError(f"the derivative lifting of {system.name} overflows float64 on the pruning samples "
                                f"(states up to {np.max(np.abs(np.asarray(samples))):.3g} in size)") from None
    return Lifting(system, int(rho), tuple(candidates[i] for i in keep), len(raw))
