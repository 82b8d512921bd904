"""The state domain an identified model was trained on, and the test that a state is inside it.

A KBM is a regression over the states of its data set; away from them its predictions are
extrapolation. Its training domain is what its data spanned when that is recorded (a model
`identify` fitted: `KBM.data_domain`, bounds measured on the rows described below); otherwise
the domain its system declares (`declared_domain`), which describes a simulated data set.

The declared domain: a simulated data set's initial states are `system.state_from_unit(r)`
with `r` uniform in the unit cube; when that map is affine, `x = a + M r`, they fill
`0 <= M^-1 (x - a) <= 1`: one row per coordinate of the cube (tractor-trailer: x0, y0, theta0,
the jack-knife angle theta0 - theta1, tan phi, v; any other system: its `state_box()` if the
map is not affine).

A row is left out when moving a state across the whole width of its coordinate (the column of
`M`) changes the nominal drift and input matrix by nothing and the output by a constant: then
every Lie derivative is unchanged, so the lifting changes by a constant offset only, and the
model sees an equivalent state (a symmetry of the lifting: the tractor-trailer's position, and
its heading over a full turn). What remains is the declared domain; for the tractor-trailer
`|theta0 - theta1| <= pi/3`, `|tan phi| <= tan 0.6`, `|v| <= 1`, whatever the position and
heading. The data set's trajectories run on from their initial states, so its data covers a
little more than this. A state outside a training domain (by more than `MARGIN` of a row's
width) is no longer interpolated, not certainly mispredicted.
"""

import functools
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..lifting import Lifting
from ..systems.base import ControlAffineSystem, LinearConstraints

if TYPE_CHECKING:
    from ..models import AbstractPredictionModel

__all__ = ["MARGIN", "OutOfDomainWarning", "declared_domain", "training_domain", "outside_test", "outside",
           "warn_outside"]


class OutOfDomainWarning(UserWarning):
    """A controller's measured state left its model's training domain."""


@eqx.filter_jit
def _probe(system, R, X, D):
    """In one compiled call: `state_from_unit` at the rows of `R: (B, n_x)`; the nominal drift,
    input matrix and output at the states `X: (n_x, K)`, and the same at `X` shifted by each
    column of `D: (n_x, n_x)` (a leading axis over the shifts)."""
    params = system.nominal_params()

    def evaluate(x):
        return system.drift(x, params), jnp.asarray(system.input_matrix(x, params)), system.output(x)

    return (jax.vmap(system.state_from_unit)(R), evaluate(X),
            jax.vmap(lambda d: evaluate(X + d[:, None]), in_axes=1)(D))


def _close(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.allclose(a, b, rtol=1e-9, atol=1e-9 * (1.0 + np.max(np.abs(a), initial=0.0)))


def _row_name(g, names):
    """`g @ x` in words, e.g. "theta0 - theta1"."""
    out = ""
    for c, name in zip(g, names):
        if c != 0.0:
            sign = ("-" if c < 0 else "") if not out else (" - " if c < 0 else " + ")
            out += sign + ("" if abs(c) == 1.0 else f"{abs(c):.6g}*") + name
    return out


def training_domain(model: "AbstractPredictionModel") -> LinearConstraints | None:
    """The training domain of `model` (module docstring) as `LinearConstraints` on the state
    (`G: (n_d, n_x)`, each row scaled to a largest entry of 1, named after its combination of
    states): its identification data's (`KBM.data_domain`) if recorded, else its system's
    `declared_domain`; `None` for a model without a derivative `Lifting` (its lifting has no data
    set's domain to leave) or when every row is a symmetry."""
    kbm = model.identified_model()
    if not isinstance(getattr(kbm, "lifting", None), Lifting):
        return None
    return declared_domain(kbm.lifting.system) if kbm.data_domain is None else kbm.data_domain.states()


def declared_domain(system: ControlAffineSystem) -> LinearConstraints | None:
    """The domain `system` declares (module docstring) as `LinearConstraints` on the state;
    `None` when every row is a symmetry. Computed once per system."""
    return _domain(system)


@functools.cache
def _domain(system, n_samples=32, seed=0):
    n_x = system.n_x
    rng = np.random.default_rng(seed)
    low, high = (np.asarray(b, np.float64) for b in system.state_box())
    box = np.diag(high - low)
    # `state_from_unit` is `a + M r` if its values at 0, at the unit vectors and at two random
    # points agree with that form; else the state box stands in for it.
    R = np.concatenate([np.zeros((1, n_x)), np.eye(n_x), rng.uniform(size=(2, n_x))])
    X = low[:, None] + box @ rng.uniform(size=(n_x, n_samples))
    units = np.asarray(_probe(system, R, X, box)[0])
    a, M = units[0], (units[1 : n_x + 1] - units[0]).T
    if not (_close(units[n_x + 1 :], a + R[n_x + 1 :] @ M.T) and np.linalg.matrix_rank(M) == n_x):
        a, M = low, box
    X = a[:, None] + M @ rng.uniform(size=(n_x, n_samples))
    _, base, shifted = _probe(system, R, X, M)
    rows, lower, upper, names = [], [], [], []
    M_inv = np.linalg.inv(M)
    drift, g, y = (np.asarray(v) for v in base)
    for j in range(n_x):
        drift_j, g_j, y_j = (np.asarray(v[j]) for v in shifted)
        # the output may change by a constant: compare its differences from the first state
        if _close(drift, drift_j) and _close(g, g_j) and _close(y - y[:, :1], y_j - y_j[:, :1]):
            continue
        g_row = M_inv[j]
        scale = g_row[np.argmax(np.abs(g_row))]
        ends = sorted(((g_row @ a) / scale, (g_row @ a + 1.0) / scale))
        g_row = np.where(np.abs(g_row / scale) < 1e-12, 0.0, g_row / scale)
        rows.append(g_row)
        lower.append(ends[0])
        upper.append(ends[1])
        names.append(_row_name(g_row, system.state_names))
    if not rows:
        return None
    return LinearConstraints(np.array(rows), np.array(lower), np.array(upper), tuple(names))


# A state counts as outside once it is beyond a row's bounds by this fraction of the row's
# width: a plant that rides an active constraint exceeds it by the QP's tolerance (1e-5 and
# more), which is not leaving the data, and the data's trajectories run past the box anyway.
MARGIN = 0.01


def outside_test(domain: LinearConstraints | None) -> Callable[[np.ndarray], bool]:
    """The function `x: (n_x,) numpy -> bool`: whether `x` is outside `domain` by more than
    `MARGIN` times a row's width (`False` for `domain = None` or a non-finite `x`). The bounds
    are widened once here: a controller runs the test every step."""
    if domain is None:
        return lambda x: False
    G, lower, upper = (np.asarray(a, np.float64) for a in (domain.G, domain.lower, domain.upper))
    margin = MARGIN * (upper - lower)
    lower, upper = lower - margin, upper + margin

    def test(x):
        g = G @ x
        return bool((g < lower).any() or (g > upper).any())

    return test


def outside(domain: LinearConstraints | None, x: np.ndarray) -> bool:
    """`outside_test(domain)(x)`."""
    return outside_test(domain)(x)


def warn_outside(name: str, domain: LinearConstraints, x: np.ndarray) -> None:
    """Warn (`OutOfDomainWarning`) that controller `name`'s state `x` left `domain`."""
    g = domain.G @ x
    worst = int(np.argmax(np.maximum(domain.lower - g, g - domain.upper)))
    warnings.warn(f"{name}: the state left the model's training domain ({domain.names[worst]} = "
                  f"{g[worst]:.4g}, trained on [{domain.lower[worst]:.4g}, {domain.upper[worst]:.4g}]); "
                  "its predictions are extrapolated (warned once per controller, counted in "
                  "StepInfo.out_of_domain)", OutOfDomainWarning, stacklevel=4)
