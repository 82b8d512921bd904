"""Grey-box fitting of a system's physical parameters through the batched RK4 simulator.

Each trajectory `k` of a data set is re-simulated from its recorded initial state `x_0` under
its recorded inputs, and the parameters minimize the multi-step prediction error

    L_k(p) = 1/(S n_x) sum_{s=1..S} sum_i w_i (xhat_{s,i}(p) - x_{s,i})^2,

the mean squared state error over the trajectory, in the state's own units (tractor-trailer:
positions in m, angles in rad, tan(phi) dimensionless, v in m/s) times the weights `w: (n_x,)`
(default 1). The fitted loss is the mean of `L_k` over the data set. Each parameter is

- `"global"`: one value shared by every trajectory (the "fitted nominal" model),
- `"per-trajectory"`: one value per trajectory (e.g. each vehicle's slip), or
- fixed at a given number.

**Method.** Gauss-Newton with a small Levenberg ridge. The data come from the model family
itself, so the residual vanishes at the optimum and Gauss-Newton converges quadratically: about
four passes over the data, where Adam or L-BFGS on the summed loss take tens to hundreds. With
at most a few unknowns per trajectory the Jacobian is cheapest in forward mode: one `jax.jvp`
per free parameter through the whole batch's `lax.scan` rollout (which also compiles several
times faster than reverse mode through the scan). Per-trajectory and global unknowns couple
through block-arrow normal equations, solved exactly by the Schur complement of the
per-trajectory blocks; one iteration is one streamed pass over the data in chunks of `batch`
trajectories, so the JAX memory is bounded by the chunk.

**Observability.** `information[name]: (K,)` is the Gauss-Newton information of a per-trajectory
parameter (`1 / [H^-1]_ii` of the mean-loss Hessian `H = J^T J` of its trajectory, the other
per-trajectory parameters free and the global ones known): the mean squared state change per
unit squared parameter change. A trajectory that barely moves (v close to 0 throughout) carries
no information on the slip mu, nor one that never steers on kappa. With noise-free data any
positive information identifies the parameter; with measurement noise of standard deviation
`sigma` (unit weights) the standard error is `sigma / sqrt(S n_x information)`. Trajectories
below `min_information` (default 1e-6: an error of 1e-3 in the parameter changes the RMS
prediction by less than 1e-6) are flagged as poorly conditioned; their estimates are kept and
reported separately, not hidden. Noise on the recorded `x_0` is not covered by that standard
error: the simulation starts from it, so it biases the estimates (errors in variables); see
`experiments/bench_fit_params.py` for both cases.
"""

import dataclasses
import math
import numbers
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .chunks import pad_rows, row_blocks
from .dataset import Dataset, check_dataset
from .errors import InvalidInputError
from .models import NM
from .progress import iterate
from .simulate import rollout
from .validation import as_real_array, check_array, check_positive

if TYPE_CHECKING:
    from .systems.base import ControlAffineSystem

__all__ = ["MODES", "fit_params", "fitted_nominal", "GaussNewtonSettings", "ParamFit", "prediction_loss", "summarize"]

MODES = ("global", "per-trajectory")


def prediction_loss(system: "ControlAffineSystem", params: Any, x0: ArrayLike, us: ArrayLike, xs: ArrayLike,
                    dt: ArrayLike, weights: ArrayLike | None = None) -> jax.Array:
    """Mean squared multi-step prediction error of each trajectory (components-first layout).

    **Arguments:** `params` with leaves scalar or `(*batch)`; `x0: (n_x, *batch)` the state the
    simulation starts from; `us: (S, m, *batch)`; `xs: (S+1, n_x, *batch)` the recorded states
    (`xs[0]` is not compared); `weights: (n_x,)` (default ones).

    **Returns:** `(*batch)`: `1/(S n_x) sum_{s>=1, i} w_i (xhat_{s,i} - xs_{s,i})^2`.
    """
    weights = jnp.ones(system.n_x) if weights is None else jnp.asarray(weights)
    err = rollout(system, x0, us, params, dt)[1:] - xs[1:]
    w = weights.reshape((1, -1) + (1,) * (err.ndim - 2))
    return jnp.sum(w * err**2, axis=(0, 1)) / (err.shape[0] * err.shape[1])


@dataclasses.dataclass(frozen=True)
class ParamFit:
    """A fit of `system`'s parameters to a data set of `K` trajectories.

    - `modes`: `{name: "global" | "per-trajectory" | "fixed"}`;
    - `params`: `{name: float}` for global and fixed parameters, `{name: (K,)}` per trajectory;
    - `information`: `{name: (K,)}` for the per-trajectory parameters (module docstring; the
      `ridge` is included, so it is never below it);
      `well_conditioned: (K,)`: every per-trajectory parameter's information >= `min_information`;
    - `loss: (K,)` each trajectory's `L_k`, and `loss_history` the mean loss of every pass,
      both evaluated at the start of the pass (the last pass's step is below `tol`);
    - `iterations` (passes over the data), `converged`, `time_s` (wall time, compilation included).
    """

    system: str
    modes: dict
    params: dict
    information: dict
    well_conditioned: np.ndarray
    min_information: float
    loss: np.ndarray
    loss_history: list
    iterations: int
    converged: bool
    time_s: float
    weights: np.ndarray

    def global_params(self) -> dict[str, float]:
        """`{name: float}` of the global and fixed parameters (a fit without per-trajectory ones)."""
        per = [n for n, m in self.modes.items() if m == "per-trajectory"]
        if per:
            raise InvalidInputError(f"fit has per-trajectory parameters {per}; fit them globally for one model")
        return dict(self.params)


@eqx.filter_jit
def _gram(system, free, theta, fixed, x, u, dt, scale, mask):
    """Per-trajectory Gram matrices `[J r]^T [J r]: (K, q+1, q+1)` of the scaled residuals `r`
    and their Jacobian `J` w.r.t. the `q` free parameters `theta: (q, K)` (forward mode)."""
    xs, us = jnp.moveaxis(x, 0, -1), jnp.moveaxis(u, 0, -1)  # (S+1, n_x, K), (S, m, K)
    q, k = theta.shape

    def residual(theta):
        params = system.make_params(**fixed, **dict(zip(free, theta, strict=True)))
        return (rollout(system, xs[0], us, params, dt)[1:] - xs[1:]) * scale[:, None]

    # Trajectory k's residual depends only on theta[:, k], so a tangent of ones in parameter i
    # gives every trajectory's Jacobian column i in one jvp.
    basis = jnp.broadcast_to(jnp.eye(q)[:, :, None], (q, q, k))
    r, jac = jax.vmap(lambda t: jax.jvp(residual, (theta,), (t,)), out_axes=(None, 0))(basis)
    a = jnp.concatenate([jac, r[None]]).reshape(q + 1, -1, k) * mask
    return jnp.einsum("aik,bik->kab", a, a)


def _gauss_newton_step(gram, per, glob, ridge):
    """Steps `(K, p)` and `(g,)` of the per-trajectory and global unknowns (column indices
    `per`, `glob` of `gram: (K, q+1, q+1)`), and the per-trajectory blocks' information `(K, p)`."""
    hess, grad = gram[:, :-1, :-1], gram[:, :-1, -1]
    h_pp = hess[:, per][:, :, per] + ridge * np.eye(len(per))
    h_pg = hess[:, per][:, :, glob]
    s = hess[:, glob][:, :, glob].sum(0) + ridge * np.eye(len(glob))
    t = grad[:, glob].sum(0)
    if per:
        # Eliminate each trajectory's own unknowns: Schur complement onto the global ones.
        sol = np.linalg.solve(h_pp, np.concatenate([grad[:, per, None], h_pg], axis=2))
        s = s - np.einsum("kpg,kph->gh", h_pg, sol[:, :, 1:])
        t = t - np.einsum("kpg,kp->g", h_pg, sol[:, :, 0])
        info = 1.0 / np.diagonal(np.linalg.inv(h_pp), axis1=1, axis2=2)
    else:
        info = np.zeros((gram.shape[0], 0))
    d_glob = -np.linalg.solve(s, t) if glob else np.zeros(0)
    d_per = -(sol[:, :, 0] + sol[:, :, 1:] @ d_glob) if per else np.zeros((gram.shape[0], 0))
    return d_per, d_glob, info


def _check_modes(system, modes):
    modes = {} if modes is None else dict(modes)
    unknown = sorted(set(modes) - set(system.param_names))
    if unknown:
        raise InvalidInputError(
            f"modes names unknown parameters {unknown}; {system.name} has {list(system.param_names)}"
        )
    out = {}
    for name in system.param_names:
        mode = modes.get(name, "global")
        if isinstance(mode, str):
            if mode not in MODES:
                raise InvalidInputError(f"modes[{name!r}] must be one of {list(MODES)} or a number, got {mode!r}")
        elif isinstance(mode, bool) or not isinstance(mode, numbers.Real) or not math.isfinite(mode):
            raise InvalidInputError(f"modes[{name!r}] must be one of {list(MODES)} or a finite number, got {mode!r}")
        else:
            system.check_params(system.make_params(**{name: float(mode)}))
        out[name] = mode
    if all(not isinstance(m, str) for m in out.values()):
        raise InvalidInputError(f"every parameter is fixed by modes {modes}: nothing to fit")
    return out


@dataclasses.dataclass(frozen=True)
class GaussNewtonSettings:
    """The iteration of `fit_params`: `batch` trajectories per chunk (bounds memory); at most
    `max_iter` passes over the data, stopping when no parameter moves by more than `tol` in a
    pass; `ridge`, the Levenberg term added to each Gauss-Newton block (keeps unobservable
    directions still); `max_step`, the largest change of a parameter in one pass (a trust
    region); `min_information`, the threshold below which a trajectory is flagged poorly
    conditioned."""

    batch: int = 5000
    max_iter: int = 20
    tol: float = 1e-10
    ridge: float = 1e-12
    max_step: float = 0.1
    min_information: float = 1e-6

    def __post_init__(self):
        for name in ("batch", "max_iter"):
            check_positive(name, getattr(self, name), integer=True)
        for name in ("tol", "ridge", "max_step", "min_information"):
            check_positive(name, getattr(self, name))


def fit_params(data: Dataset, modes: Mapping[str, str | float] | None = None, *,
               init: Mapping[str, ArrayLike] | None = None, weights: ArrayLike | None = None,
               settings: "GaussNewtonSettings | None" = None, system: "ControlAffineSystem | None" = None,
               progress: bool = False) -> "ParamFit":
    """Fit the physical parameters of `data`'s system by Gauss-Newton on the prediction error.

    **Arguments:**
    - `data`: a `Dataset` (`x: (K, S+1, n_x)`, `u: (K, S, m)`).
    - `modes`: `{name: "global" | "per-trajectory" | number}` (a number fixes the parameter);
      parameters not named are global.
    - `init`: `{name: float or (K,)}` starting values (default: the system's nominal values).
    - `weights: (n_x,)` state weights of the loss (default ones).
    - `settings`: a `GaussNewtonSettings` (chunk size, passes, tolerance, damping, trust
      region, conditioning threshold; its defaults if None).
    - `system`: the system instance (default: the data set's own, `Dataset.own_system`).

    **Returns:** a `ParamFit`.
    """
    start_time = time.perf_counter()
    if not isinstance(data, Dataset):
        raise InvalidInputError(f"data must be a kbjax.dataset.Dataset, got {type(data).__name__}")
    check_dataset(data)  # again: its arrays may have been changed in place since it was made
    if data.valid is not None:
        raise InvalidInputError("fit_params re-simulates whole trajectories: it needs episodes of one length "
                                "(the data set's valid marks unused steps)")
    system = data.own_system() if system is None else system
    if system is None:
        raise InvalidInputError(f"the data set's system {data.system!r} is not a registered one and the data set "
                                f"does not carry it: pass system=")
    if system.name != data.system:
        raise InvalidInputError(f"system {system.name!r} does not match the data set's system {data.system!r}")
    settings = GaussNewtonSettings() if settings is None else settings
    if not isinstance(settings, GaussNewtonSettings):
        raise InvalidInputError(f"settings must be a GaussNewtonSettings, got {type(settings).__name__}")
    batch, max_iter, tol = settings.batch, settings.max_iter, settings.tol
    ridge, max_step, min_information = settings.ridge, settings.max_step, settings.min_information
    modes = _check_modes(system, modes)
    n, s_plus_1, n_x = data.x.shape
    weights = np.ones(n_x) if weights is None else check_array("weights", weights, (n_x,))
    if np.any(weights < 0) or not np.any(weights > 0):
        raise InvalidInputError(f"weights must be >= 0 and not all zero, got {weights.tolist()}")

    free = tuple(name for name, mode in modes.items() if isinstance(mode, str))
    per = [i for i, name in enumerate(free) if modes[name] == "per-trajectory"]
    glob = [i for i, name in enumerate(free) if modes[name] == "global"]
    fixed = {name: jnp.float64(mode) for name, mode in modes.items() if not isinstance(mode, str)}
    theta = _initial_values(system, free, init, n)  # (q, K)
    low, high = _bounds(system, free)

    chunk = min(batch, n)
    scale = np.sqrt(weights / ((s_plus_1 - 1) * n_x))
    history, converged = [], False
    for _ in iterate(range(max_iter), desc="fit-params", unit="pass", enabled=progress):
        gram = []
        for block in row_blocks(n, chunk, theta.T, data.x, data.u):
            (t, x, u), mask = pad_rows(block, chunk)
            g = _gram(system, free, jnp.asarray(t.T), fixed, jnp.asarray(x), jnp.asarray(u), float(data.dt),
                      jnp.asarray(scale), jnp.asarray(mask))
            gram.append(np.asarray(g)[: len(block[0])])
        gram = np.concatenate(gram)
        history.append(float(gram[:, -1, -1].mean()))
        d_per, d_glob, info = _gauss_newton_step(gram, per, glob, ridge)
        step = np.zeros_like(theta)
        step[per] = d_per.T
        step[glob] = d_glob[:, None]
        step = np.clip(step, -max_step, max_step)
        theta = np.clip(theta + step, low[:, None], high[:, None])
        if np.max(np.abs(step)) <= tol:
            converged = True
            break

    params = {name: float(mode) for name, mode in modes.items() if not isinstance(mode, str)}
    for i, name in enumerate(free):
        params[name] = theta[i].copy() if i in per else float(theta[i, 0])
    information = {free[i]: info[:, j] for j, i in enumerate(per)}
    well = np.all(info >= min_information, axis=1)
    return ParamFit(
        system=system.name,
        modes={name: mode if isinstance(mode, str) else "fixed" for name, mode in modes.items()},
        params=params, information=information, well_conditioned=well,
        min_information=min_information, loss=gram[:, -1, -1].copy(), loss_history=history,
        iterations=len(history), converged=converged, time_s=time.perf_counter() - start_time,
        weights=weights,
    )


def _initial_values(system, free, init, n):
    init = {} if init is None else dict(init)
    unknown = sorted(set(init) - set(free))
    if unknown:
        raise InvalidInputError(f"init names parameters that are not fitted: {unknown} (fitted: {list(free)})")
    nominal = system.nominal_params()
    theta = np.empty((len(free), n))
    for i, name in enumerate(free):
        value = as_real_array(f"init[{name!r}]", init.get(name, getattr(nominal, name)))
        if value.shape not in ((), (n,)):
            raise InvalidInputError(f"init[{name!r}] must be a scalar or have shape ({n},), got {value.shape}")
        system.check_params(system.make_params(**{name: value}))
        theta[i] = value
    return theta


def _bounds(system, free):
    """Per free parameter `(low, high)`: `param_bounds` with the open low end nudged inside."""
    bounds = system.param_bounds()
    low = np.array([bounds.get(name, (-np.inf, np.inf))[0] for name in free], dtype=np.float64)
    high = np.array([bounds.get(name, (-np.inf, np.inf))[1] for name in free], dtype=np.float64)
    return np.nextafter(low, np.inf), high


def _stats(values):
    if values.size == 0:
        return dict.fromkeys(("mean", "std", "min", "max"))
    return {"mean": float(np.mean(values)), "std": float(np.std(values)),
            "min": float(np.min(values)), "max": float(np.max(values))}


def _errors(estimate, true):
    if estimate.size == 0:
        return {"n": 0, "mae": None, "max_abs_error": None, "correlation": None}
    err = np.abs(estimate - true)
    corr = None
    if estimate.size > 1 and np.ptp(estimate) > 0 and np.ptp(true) > 0:
        corr = float(np.corrcoef(estimate, true)[0, 1])
    return {"n": int(err.size), "mae": float(err.mean()), "max_abs_error": float(err.max()),
            "correlation": corr}


def summarize(fit: "ParamFit", true_params: Mapping[str, ArrayLike] | None = None) -> dict[str, Any]:
    """A JSON-ready report of `fit`: each parameter's estimate (per-trajectory: mean, std, min,
    max over the well-conditioned trajectories, and the information), the loss, and, given the
    true values `{name: (K,)}` (e.g. `data.params`), the errors against them (per-trajectory:
    MAE, max error and correlation over the well-conditioned trajectories, and over all)."""
    well = fit.well_conditioned
    report = {
        "system": fit.system, "n_trajectories": int(fit.loss.size), "modes": fit.modes,
        "iterations": fit.iterations, "converged": fit.converged, "time_s": fit.time_s,
        "loss_initial": fit.loss_history[0], "loss_final": fit.loss_history[-1],
        "loss_history": fit.loss_history, "weights": fit.weights.tolist(),
        "min_information": fit.min_information,
        "n_poorly_conditioned": int(np.count_nonzero(~well)), "params": {},
    }
    for name, mode in fit.modes.items():
        value = fit.params[name]
        true = None if true_params is None else np.asarray(true_params[name], dtype=np.float64)
        if mode == "per-trajectory":
            info = fit.information[name]
            entry = {"mode": mode, **_stats(value[well]),
                     "n_poorly_conditioned": int(np.count_nonzero(info < fit.min_information)),
                     "information": {"min": float(info.min()), "median": float(np.median(info))}}
            if true is not None:
                entry["vs_true"] = _errors(value[well], true[well])
                entry["vs_true_all"] = _errors(value, true)
        else:
            entry = {"mode": mode, "estimate": value}
            if true is not None:
                entry["true"] = _stats(true)
                entry["error_vs_true_mean"] = float(value - true.mean())
        report["params"][name] = entry
    return report


def fitted_nominal(system: "ControlAffineSystem", dt: float, fit: "ParamFit | Mapping[str, float]") -> NM:
    """The nominal model `NM(system, dt)` with the fitted global parameters of `fit` (a `ParamFit`
    without per-trajectory parameters, or a mapping `{name: float}`)."""
    values = fit.global_params() if isinstance(fit, ParamFit) else dict(fit)
    missing = sorted(set(system.param_names) - set(values))
    if missing:
        raise InvalidInputError(f"fit lacks parameters {missing} of {system.name}")
    params = system.check_params(system.make_params(**{n: float(values[n]) for n in system.param_names}))
    return NM(system, check_positive("dt", dt), params=params)
