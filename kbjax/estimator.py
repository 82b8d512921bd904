"""Online estimation of a system's physical parameters from its measured transitions.

Each sample brings a transition `(x_t, u_t, x_{t+1})` of the plant (zero-order hold over `dt`).
The estimate `theta_t: (q,)` of the parameters `names` minimizes the exponentially forgotten
one-step prediction error, regularized toward the prior `theta_0`:

    sum_{k<=t} lambda^(t-k) |x_{k+1} - F(x_k, u_k; theta)|^2_W + |theta - theta_0|^2_{I_0},

`F` the RK4 step of the system, `W = diag(1/noise_std^2)`, `I_0 = diag(1/prior_std^2)`,
`lambda` the forgetting factor (a memory of about `1 / (1 - lambda)` samples). Linearizing `F`
at the previous estimate (`J = dF/dtheta`, forward mode) gives the recursive form, a
Gauss-Newton step on the running information:

    I_t = lambda I_{t-1} + (1 - lambda) I_0 + J' W J,
    theta_t = theta_{t-1} + I_t^-1 (J' W r_t + (1 - lambda) I_0 (theta_0 - theta_{t-1})),

`r_t = x_{t+1} - F(x_t, u_t; theta_{t-1})`. The prior term keeps `I_t >= I_0`, so the
information never winds up or collapses when the plant is not excited: the data's weight then
decays, and the estimate relaxes toward the prior. Each step is clipped to `max_step` and the
estimate to `[low, high]`.

**Observability and fallback.** For the tractor-trailer the motion is `mu v` times a function of
the state, so `mu` is unobservable while `v = 0`, and `kappa` (through `tan(kappa phi)`) while
also `phi = 0`. `data_information` is each parameter's marginal information from the data,
`1 / [I_t^-1]_ii - [I_0]_ii` (units 1/parameter^2); `model_params` returns the estimate of the
parameters whose data information reaches `min_information` and the prior of the others, so a
controller falls back to its offline model until the data have pinned the parameter down. A
transition whose residual or Jacobian is not finite is skipped.
"""

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import InvalidInputError
from .simulate import rk4_step
from .validation import check_array, check_positive

if TYPE_CHECKING:
    from .systems.base import ControlAffineSystem

__all__ = ["EstimatorState", "ParamEstimator"]


class EstimatorState(NamedTuple):
    """The estimate `theta: (q,)` and its information matrix `information: (q, q)`."""

    theta: jax.Array
    information: jax.Array


class ParamEstimator(eqx.Module):
    """Recursive estimator of the parameters `names` of `system` (module docstring).

    **Arguments:** `system`, `dt` (s); `names`: the estimated parameters (default all of
    `system.param_names`); `prior: (q,)` the offline values (default: the midpoint of
    `system.training_param_ranges()`); `fixed`: `{name: value}` of the others (default their
    midpoint); `prior_std: (q,)` (default 0.05: the training range and a margin); `noise_std:
    (n_x,)` the measurement noise in the state's units (default 1e-4 m, rad, m/s; the simulated
    plant is noise-free); scalars broadcast; `forgetting` lambda in (0, 1] (default 0.995, a
    memory of 10 s at 0.05 s); `low, high: (q,)` the bounds of the estimate (default
    `system.param_bounds()`); `max_step: (q,)` the largest change in one sample (default 0.02);
    `min_information` (module docstring; default the prior's information, `prior_std^-2`).
    """

    system: object = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    fixed: tuple = eqx.field(static=True)
    prior: jax.Array
    prior_information: jax.Array
    weights: jax.Array
    low: jax.Array
    high: jax.Array
    max_step: jax.Array
    forgetting: jax.Array
    min_information: jax.Array

    def __init__(self, system: "ControlAffineSystem", dt: float, names: Sequence[str] | None = None,
                 prior: ArrayLike | None = None, fixed: Mapping[str, float] | None = None,
                 prior_std: ArrayLike = 0.05, noise_std: ArrayLike = 1e-4, forgetting: float = 0.995,
                 low: ArrayLike | None = None, high: ArrayLike | None = None, max_step: ArrayLike = 0.02,
                 min_information: ArrayLike | None = None) -> None:
        names = tuple(system.param_names if names is None else names)
        unknown = sorted(set(names) - set(system.param_names))
        if unknown or not names or len(set(names)) != len(names):
            raise InvalidInputError(f"names must be distinct parameters of {system.name} "
                                    f"{list(system.param_names)}, got {list(names)}")
        ranges = system.training_param_ranges()
        midpoint = {n: 0.5 * (ranges[n][0] + ranges[n][1]) for n in system.param_names}
        q = len(names)
        prior = np.array([midpoint[n] for n in names]) if prior is None else check_array("prior", prior, (q,))
        fixed = dict({n: midpoint[n] for n in system.param_names if n not in names}, **(fixed or {}))
        if set(fixed) != set(system.param_names) - set(names):
            raise InvalidInputError(f"fixed must name the parameters that are not estimated, got {sorted(fixed)}")
        bounds = system.param_bounds()
        low = np.array([bounds[n][0] for n in names]) if low is None else check_array("low", low, (q,))
        high = np.array([bounds[n][1] for n in names]) if high is None else check_array("high", high, (q,))
        if not np.all((low <= prior) & (prior <= high)):
            raise InvalidInputError(f"prior {prior.tolist()} must lie within [low, high] = "
                                    f"[{low.tolist()}, {high.tolist()}]")
        prior_std = check_array("prior_std", np.broadcast_to(prior_std, (q,)), (q,))
        noise_std = check_array("noise_std", np.broadcast_to(noise_std, (system.n_x,)), (system.n_x,))
        max_step = check_array("max_step", np.broadcast_to(max_step, (q,)), (q,))
        if np.any(prior_std <= 0) or np.any(noise_std <= 0) or np.any(max_step <= 0):
            raise InvalidInputError("prior_std, noise_std and max_step must be positive")
        if not 0 < forgetting <= 1:
            raise InvalidInputError(f"forgetting must lie in (0, 1], got {forgetting!r}")
        self.system, self.dt, self.names = system, check_positive("dt", dt), names
        self.fixed = tuple((n, float(fixed[n])) for n in system.param_names if n in fixed)
        self.prior, self.prior_information = jnp.asarray(prior), jnp.diag(jnp.asarray(prior_std**-2.0))
        self.weights = jnp.asarray(noise_std**-2.0)
        self.low, self.high, self.max_step = jnp.asarray(low), jnp.asarray(high), jnp.asarray(max_step)
        self.forgetting = jnp.asarray(float(forgetting))
        # By default the data must carry at least the prior's information (a posterior std at
        # most 1/sqrt(2) of the prior's) before the estimate replaces the prior.
        self.min_information = jnp.asarray(float(np.max(prior_std**-2.0)) if min_information is None
                                           else check_positive("min_information", min_information))

    def init(self) -> EstimatorState:
        """The state before any data: the prior and its information."""
        return EstimatorState(self.prior, self.prior_information)

    def params(self, theta: ArrayLike) -> Any:
        """The system's parameter pytree for `theta: (q,)` and the fixed values."""
        return self.system.make_params(**dict(self.fixed), **dict(zip(self.names, theta, strict=True)))

    def update(self, state: EstimatorState, x: ArrayLike, u: ArrayLike, x_next: ArrayLike) -> EstimatorState:
        """The state after the transition `x: (n_x,)` -> `x_next: (n_x,)` under `u: (m,)`."""
        step = lambda theta: rk4_step(self.system, x, u, self.params(theta), self.dt)  # noqa: E731
        jac, pred = jax.jacfwd(lambda theta: (step(theta),) * 2, has_aux=True)(state.theta)  # (n_x, q)
        r = x_next - pred
        lam, I0 = self.forgetting, self.prior_information
        info = lam * state.information + (1 - lam) * I0 + jac.T @ (self.weights[:, None] * jac)
        grad = jac.T @ (self.weights * r) + (1 - lam) * I0 @ (self.prior - state.theta)
        delta = jnp.clip(jnp.linalg.solve(info, grad), -self.max_step, self.max_step)
        theta = jnp.clip(state.theta + delta, self.low, self.high)
        ok = jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(info))
        return EstimatorState(jnp.where(ok, theta, state.theta), jnp.where(ok, info, state.information))

    def data_information(self, state: EstimatorState) -> jax.Array:
        """`(*batch, q)`: each parameter's marginal information from the data (module docstring);
        `state` one estimate or a batch (e.g. from `run`)."""
        inverse = jnp.linalg.inv(state.information)
        return 1.0 / jnp.diagonal(inverse, axis1=-2, axis2=-1) - jnp.diag(self.prior_information)

    def model_params(self, state: EstimatorState) -> jax.Array:
        """`(*batch, q)`: the estimate where `data_information >= min_information`, else the prior."""
        return jnp.where(self.data_information(state) >= self.min_information, state.theta, self.prior)

    def run(self, x: ArrayLike, u: ArrayLike, state: EstimatorState | None = None) -> EstimatorState:
        """Estimates along a recorded trajectory `x: (T, n_x)`, `u: (T-1, m)`: the states after
        each transition, `EstimatorState` with leaves `(T-1, ...)` (one `lax.scan`)."""
        x = check_array("x", x, (None, self.system.n_x))
        u = check_array("u", u, (len(x) - 1, self.system.n_u))
        return _run(self, self.init() if state is None else state, jnp.asarray(x), jnp.asarray(u))


@eqx.filter_jit
def _run(estimator, state, x, u):
    def body(s, xu):
        s = estimator.update(s, *xu)
        return s, s

    return jax.lax.scan(body, state, (x[:-1], u, x[1:]))[1]
