"""Multi-step refinement of a Koopman bilinear model: fit A, B, H to the simulation error.

EDMD (`kbjax.identify`) fits `z+ = A z + B u + sum_j u_j H_j z` to one-step pairs; its errors
compound over a long prediction. `refine` starts from such a model and lowers the *rollout*
loss, the mean squared output error of predictions of `L` steps from lifted data states,

    loss(A, B, H) = mean over windows (i, s), k = 1..L of || w * (C z_k - y_{i, s+k}) ||^2,
    z_0 = psi_x(x_{i, s}),  z_k = A z_{k-1} + B u_{i, s+k-1} + sum_j u_{i, s+k-1, j} H_j z_{k-1},

plus `one_step_weight` times the mean squared change of the (scaled) one-step predictions on the
training pairs from those of `kbm` (a quadratic penalty, through their Gram matrix, that keeps
the short-range fit of EDMD), by gradient through the bilinear rollout (`jax.value_and_grad` of
a `lax.scan`, L-BFGS from optax, full batch), with the lifting `psi_x` kept. The horizon grows
over a curriculum (`horizons`, e.g. 20, 40, 80 steps): each stage runs `iterations` L-BFGS
steps on one window of its horizon per training trajectory, its start drawn from `seed`.
The model with the lowest loss on the `validation` trajectories (full `horizons[-1]`-step
windows from each trajectory's first state) over all stages is returned, the EDMD model itself
if nothing beats it (early stopping on validation data).

Adam on random minibatches of windows made the validation loss worse from its first steps at
every learning rate tried (3e-6 .. 3e-2): the 80-step loss is dominated by a few diverging
windows and the rollout is very sensitive to every entry, which Adam's sign-like first steps all
move at once.

Parametrization: the optimizer works on the matrices of the lifted state scaled to unit RMS
over the training states, `A~ = D^-1 A D`, `B~ = D^-1 B`, `H~_j = D^-1 H_j D` with
`D = diag(rms(z))`, so the optimizer's steps suit observables of very different magnitudes.
Everything is float64; the result is a pure function of its arguments and `seed`.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

from .dataset import Dataset
from .edmd import regressors
from .errors import InvalidInputError
from .models import KBM
from .validation import check_array, check_positive, check_seed

__all__ = ["refine", "rollout_loss"]

EVAL_EVERY = 5  # L-BFGS steps between evaluations of the validation loss


def _windows_loss(kbm, z0, us, y_true, weights):
    """Rollout loss of `kbm` from `z0: (W, N)` under `us: (W, L, m)` against `y_true: (W, L, n_y)`."""

    def one(z, u_seq, y):
        zs = kbm.rollout(z, u_seq)[1:]
        return jnp.sum(jnp.square((zs[:, : kbm.n_y] - y) * weights))

    return jnp.mean(jax.vmap(one)(z0, us, y_true)) / us.shape[1]


def _lifted_trajectories(kbm, data):
    """Lifted states `(K, S+1, N)` and true outputs `(K, S+1, n_y)` of the trajectories of `data`."""
    K, S1, n_x = data.x.shape
    flat = jnp.asarray(data.x.reshape(-1, n_x).T)
    z = jax.jit(kbm.lifting.lift)(flat).T.reshape(K, S1, -1)
    y = jnp.asarray(kbm.system.output(flat)).T.reshape(K, S1, -1)
    return z, y


def rollout_loss(kbm: KBM, data: Dataset, horizon: int, output_weights: ArrayLike | None = None) -> float:
    """The rollout loss (module docstring) of `kbm` on the windows of `horizon` steps that start at
    the first state of each trajectory of `data` (`x: (K, S+1, n_x)`, `S >= horizon`); `output_weights:
    (n_y,)`, ones by default."""
    horizon, weights = _check_common(kbm, data, "data", horizon, output_weights)
    z, y = _lifted_trajectories(kbm, data)
    u = jnp.asarray(data.u[:, :horizon])
    return float(_windows_loss(kbm, z[:, 0], u, y[:, 1 : horizon + 1], weights))


def _check_common(kbm, data, name, horizon, output_weights):
    if not isinstance(kbm, KBM):
        raise InvalidInputError(f"kbm must be a KBM (kbjax.identify), got {type(kbm).__name__}")
    horizon = check_positive("horizon", horizon, integer=True)
    if not isinstance(data, Dataset):
        raise InvalidInputError(f"{name} must be a Dataset (kbjax.dataset.generate_dataset), got {type(data).__name__}")
    if data.system != kbm.system.name:
        raise InvalidInputError(f"{name} is of system {data.system!r}, the model of {kbm.system.name!r}")
    if data.steps < horizon:
        raise InvalidInputError(f"{name} has trajectories of {data.steps} steps, fewer than the horizon {horizon}")
    if output_weights is None:
        weights = np.ones(kbm.n_y)
    else:
        weights = check_array("output_weights", output_weights, (kbm.n_y,))
        if np.any(weights < 0) or not np.any(weights > 0):
            raise InvalidInputError(f"output_weights must be >= 0 and not all 0, got {weights}")
    return horizon, jnp.asarray(weights)


def _scaled(kbm, d):
    """The matrices of `kbm` in the lifted coordinates `z / d` (module docstring)."""
    return {"A": kbm.A * d[None, :] / d[:, None], "B": kbm.B / d[:, None],
            "H": kbm.H * d[None, None, :] / d[None, :, None]}


def _unscaled(kbm, theta, d):
    """`kbm` with the matrices `theta` of the scaled coordinates mapped back (inverse of `_scaled`)."""
    return eqx.tree_at(lambda m: (m.A, m.B, m.H), kbm,
                       (theta["A"] * d[:, None] / d[None, :], theta["B"] * d[:, None],
                        theta["H"] * d[None, :, None] / d[None, None, :]))


def _one_step_gram(z, u, d):
    """`G = mean phi phi^T: (D, D)` of the scaled regressors of all one-step pairs of `z: (K, S+1, N)`,
    `u: (K, S, m)` (`kbjax.edmd.regressors` of `z / d`)."""
    phi = regressors((z[:, :-1] / d).reshape(-1, z.shape[-1]).T, u.reshape(-1, u.shape[-1]).T)
    return phi @ phi.T / phi.shape[1]


def _one_step_penalty(theta, theta0, G):
    """Mean squared change of the scaled one-step predictions between `theta` and `theta0`."""
    m = theta["H"].shape[0]
    dK = jnp.concatenate([theta["A"] - theta0["A"]] + [theta["H"][j] - theta0["H"][j] for j in range(m)]
                         + [theta["B"] - theta0["B"]], axis=1)
    return jnp.sum((dK @ G) * dK)


def refine(kbm: KBM, data: Dataset, validation: Dataset, horizons: Sequence[int] = (20, 40, 80),
           iterations: int = 20, one_step_weight: float = 1e5, output_weights: ArrayLike | None = None,
           seed: int = 0) -> KBM:
    """The KBM `kbm` with A, B, H refined on the rollout loss (module docstring).

    **Arguments:** `kbm` the starting model (EDMD); `data` training trajectories `x: (K, S+1, n_x)`,
    `u: (K, S, m)` with `S >= max(horizons)`; `validation` trajectories with at least
    `horizons[-1]` steps; `horizons` the curriculum of loss horizons L (positive integers);
    `iterations` L-BFGS steps per horizon; `one_step_weight` (>= 0) the weight of the one-step
    penalty; `output_weights: (n_y,)` the weights w of the outputs (ones: metres and radians count
    alike); the validation loss is evaluated every `EVAL_EVERY` steps; `seed` draws the start of
    each training window.

    **Returns:** a `KBM` with the lifting and `dt` of `kbm` and the refined `A: (N, N)`,
    `B: (N, m)`, `H: (m, N, N)`: the one of lowest validation loss seen (possibly `kbm`).
    """
    if isinstance(horizons, int | np.integer) or not hasattr(horizons, "__len__") or len(horizons) == 0:
        raise InvalidInputError(f"horizons must be a non-empty sequence of positive integers, got {horizons!r}")
    horizons = [check_positive("horizons entry", h, integer=True) for h in horizons]
    _, weights = _check_common(kbm, data, "data", max(horizons), output_weights)
    _check_common(kbm, validation, "validation", horizons[-1], output_weights)
    iterations = check_positive("iterations", iterations, integer=True)
    if not (isinstance(one_step_weight, int | float | np.floating) and np.isfinite(one_step_weight)
            and one_step_weight >= 0):
        raise InvalidInputError(f"one_step_weight must be a finite number >= 0, got {one_step_weight!r}")
    rng = np.random.default_rng(check_seed("seed", seed))

    z, y = _lifted_trajectories(kbm, data)
    u = jnp.asarray(data.u)
    d = jnp.sqrt(jnp.mean(jnp.square(z), axis=(0, 1)))
    d = jnp.where(d > 0, d, 1.0)
    G = _one_step_gram(z, u, d)
    zv, yv = _lifted_trajectories(kbm, validation)
    L_val = horizons[-1]
    val_args = (zv[:, 0], jnp.asarray(validation.u[:, :L_val]), yv[:, 1 : L_val + 1], weights)
    theta0 = _scaled(kbm, d)

    @jax.jit
    def val_loss(theta, args):
        return _windows_loss(_unscaled(kbm, theta, d), *args)

    def objective(theta, args):
        return _windows_loss(_unscaled(kbm, theta, d), *args) + one_step_weight * _one_step_penalty(theta, theta0, G)

    optimizer = optax.lbfgs()

    @jax.jit
    def lbfgs_step(theta, state, args):
        value_fn = lambda t: objective(t, args)  # noqa: E731
        value, grad = optax.value_and_grad_from_state(value_fn)(theta, state=state)
        updates, state = optimizer.update(grad, state, theta, value=value, grad=grad, value_fn=value_fn)
        return optax.apply_updates(theta, updates), state

    theta = theta0
    best, best_loss = theta, float(val_loss(theta, val_args))
    K = z.shape[0]
    for L in horizons:
        s = rng.integers(0, data.steps - L + 1, size=K)
        rows, steps = np.arange(K)[:, None], s[:, None] + np.arange(L)
        window = (z[rows[:, 0], s], u[rows, steps], y[rows, steps + 1], weights)
        state = optimizer.init(theta)
        for it in range(1, iterations + 1):
            theta, state = lbfgs_step(theta, state, window)
            if it % EVAL_EVERY == 0 or it == iterations:
                current = float(val_loss(theta, val_args))
                if np.isfinite(current) and current < best_loss:
                    best, best_loss = theta, current
        theta = best
    return _unscaled(kbm, best, d)
