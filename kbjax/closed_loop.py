"""Closed-loop tracking: a controller against the RK4 plant with the true parameters.

At each sample `t = 0 .. T-2` the controller sees the plant's state `x_t` and the reference
window `y_ref[t+1 .. t+N_p]` (padded with the last sample past the end), returns `u_t`, and the
plant (RK4 of the system with the true parameters, `dt` s, zero-order hold) moves to `x_{t+1}`.
The solve time of a step is the wall time of the whole controller step (lifting, linearization,
QPs, shift); the controller is called once before the loop so compilation is not counted.
`LoopOptions` adds measurement noise to the state the controller sees and an actuator
(`AbstractActuator`: a delay, a dead zone) between its command and the plant; the sequential
Monte Carlo engine (`montecarlo.sequential`) runs each episode through this loop.

Metrics (`tracking_metrics`), over the samples `t = 0 .. T-1` of the closed-loop trajectory:
`e_x0y0`, `e_x1y1` the mean Euclidean tractor and trailer position errors (m); `e_th0`, `e_th1`
the mean absolute heading errors (rad, wrapped to [-pi, pi]) (each only for a system with those
outputs); `e_max` the largest absolute output error; `mean_cost` the mean MPC cost (eq. 14) of
the controller's plans, each under its own prediction model; `mean_stage_cost` the mean
realized stage cost `e_{t+1}' Q e_{t+1} + u_t' R u_t` on the plant (the controller's `Q`, `R`);
`solve_ms_median`, `solve_ms_p95`, `solve_ms_max`; `qp_failures`
(steps on the fallback input) and `qp_inaccurate`; `mean_iterations` (QPs per step);
`max_constraint_violation` of the system's output constraints on the plant's outputs and
`max_input_violation` of its input bounds; `out_of_domain_steps` (steps whose state was outside
the controller's model's training domain, `StepInfo.out_of_domain`); `steps`.
"""

import abc
import dataclasses
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import InvalidInputError
from .mpc.controllers import AbstractController
from .progress import iterate
from .simulate import rk4_step
from .systems.base import ControlAffineSystem
from .validation import as_real_array, check_array, check_positive

_plant_step = eqx.filter_jit(rk4_step)
_output = eqx.filter_jit(lambda system, x: system.output(x.T).T)

__all__ = ["AbstractActuator", "ClosedLoopResult", "LoopOptions", "StepStats", "draw_params", "reference_window",
           "run_closed_loop", "tracking_metrics", "wrap_angle"]

_POSITION_ERRORS = {"e_x0y0": ("x0", "y0"), "e_x1y1": ("x1", "y1")}
_ANGLE_ERRORS = {"e_th0": "theta0", "e_th1": "theta1"}


@dataclasses.dataclass(frozen=True)
class ClosedLoopResult:
    """A closed-loop run: `t (T,)`, plant states `x (T, n_x)` and outputs `y (T, n_y)`, inputs
    `u (T-1, m)`, the reference `y_ref (T, n_y)`; per step `cost`, `solve_ms`, `iterations`,
    `failures` (each `(T-1,)`); the plant's `params` (`{name: value}`), the `controller`'s name,
    and `metrics` (module docstring); per step the QPs solved only inaccurately `inaccurate`,
    the ADMM iterations `qp_iterations`, and the inputs the plant applied `u_plant (T-1, m)`
    (`u` itself without a `LoopOptions.actuator`)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    y_ref: np.ndarray
    cost: np.ndarray
    solve_ms: np.ndarray
    iterations: np.ndarray
    failures: np.ndarray
    params: dict
    controller: str
    metrics: dict
    inaccurate: np.ndarray | None = None
    qp_iterations: np.ndarray | None = None
    u_plant: np.ndarray | None = None


class StepStats(NamedTuple):
    """A run's per-step records, each `(T-1,)`: the MPC `cost`, `solve_ms`, `iterations` (QPs
    per step), `failures` (steps on the fallback input), `inaccurate` (QPs solved only
    inaccurately) and, if known, `out_of_domain` (steps outside the model's training domain)."""

    cost: np.ndarray
    solve_ms: np.ndarray
    iterations: np.ndarray
    failures: np.ndarray
    inaccurate: np.ndarray
    out_of_domain: np.ndarray | None = None


class AbstractActuator(eqx.Module):
    """What stands between the controller's command and the plant (a delay, a dead zone...):
    `init()` the actuator's initial memory, `apply(memory, u: (m,)) -> (applied: (m,), memory)`
    the input the plant applies when `u` is commanded."""

    @abc.abstractmethod
    def init(self) -> Any:
        """The actuator's memory before the first command."""

    @abc.abstractmethod
    def apply(self, memory: Any, u: jnp.ndarray) -> tuple[jnp.ndarray, Any]:
        """`(applied input (m,), new memory)` when the controller commands `u: (m,)`."""


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """The options of `run_closed_loop` beyond the plant and the reference.

    `u0: (m,)`: the controller's initial input guess (zeros if omitted); `progress`: `True`
    for a progress bar, or a callable called with 1 after each step; `noise: (steps, n_x)`:
    added to the plant state the controller measures at each sample (none if omitted);
    `actuator` (`AbstractActuator`): the plant applies its output instead of the command;
    `warmup`: call the controller once before the loop, so the step times leave its
    compilation out (a caller that compiled it already passes `False`)."""

    u0: np.ndarray | None = None
    progress: bool | Callable[[int], None] = False
    noise: np.ndarray | None = None
    actuator: AbstractActuator | None = None
    warmup: bool = True


def reference_window(y_ref: np.ndarray, t: int, horizon: int) -> np.ndarray:
    """`y_ref[t+1 .. t+horizon]`, `(horizon, n_y)`, the last sample repeated past the end."""
    return y_ref[np.minimum(np.arange(t + 1, t + 1 + horizon), len(y_ref) - 1)]


def draw_params(system: ControlAffineSystem, seed: int = 0, **given: float | None) -> tuple[Any, dict[str, float]]:
    """The plant's parameters: each of `system.param_names` from `given`, else uniform in
    `system.training_param_ranges()` (tractor-trailer: mu ~ U[0.97, 0.99], kappa = 0.94) from
    `seed`. Returns `(params pytree, {name: float})`."""
    unknown = set(given) - set(system.param_names)
    if unknown:
        raise InvalidInputError(f"unknown parameters {sorted(unknown)}; {system.name} has {system.param_names}")
    rng = np.random.default_rng(seed)
    ranges = system.training_param_ranges()
    values = {}
    for name in system.param_names:
        if given.get(name) is not None:
            values[name] = float(given[name])
        else:
            low, high = ranges[name]
            values[name] = float(rng.uniform(low, high))
    params = system.make_params(**values)
    system.check_params(params)
    return params, values


def wrap_angle(angle: ArrayLike) -> np.ndarray:
    """Angles (any shape, rad) wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def tracking_metrics(system: ControlAffineSystem, y: np.ndarray, y_ref: np.ndarray, u: np.ndarray,
                     stats: StepStats, Q: np.ndarray, R: np.ndarray) -> dict:
    """The metrics of the module docstring from a run's arrays (`y, y_ref: (T, n_y)`,
    `u: (T-1, m)`, its per-step `stats` (`StepStats`)) and the weights `Q: (n_y, n_y)`,
    `R: (m, m)` of the stage cost."""
    cost, solve_ms, iterations, failures, inaccurate, out_of_domain = stats
    names = list(system.output_names)
    err = y - y_ref
    metrics = {}
    for key, (a, b) in _POSITION_ERRORS.items():
        if a in names and b in names:
            metrics[key] = float(np.mean(np.hypot(err[:, names.index(a)], err[:, names.index(b)])))
    for key, a in _ANGLE_ERRORS.items():
        if a in names:
            metrics[key] = float(np.mean(np.abs(wrap_angle(err[:, names.index(a)]))))
    u_min, u_max = (np.asarray(b, np.float64) for b in system.input_bounds)
    metrics.update(
        e_max=float(np.max(np.abs(err))),
        mean_cost=float(np.mean(cost)),
        mean_stage_cost=float(np.mean(np.einsum("ta,ab,tb->t", err[1:], Q, err[1:])
                                      + np.einsum("ta,ab,tb->t", u, R, u))),
        solve_ms_median=float(np.median(solve_ms)),
        solve_ms_p95=float(np.percentile(solve_ms, 95)),
        solve_ms_max=float(np.max(solve_ms)),
        qp_failures=int(np.sum(failures)),
        qp_inaccurate=int(np.sum(inaccurate)),
        mean_iterations=float(np.mean(iterations)),
        max_constraint_violation=float(system.output_constraints.violation(y)),
        max_input_violation=float(max(np.max(u - u_max, initial=0.0), np.max(u_min - u, initial=0.0))),
        out_of_domain_steps=int(np.sum(out_of_domain)) if out_of_domain is not None else 0,
        steps=int(len(u)),
    )
    return metrics


def run_closed_loop(controller: Any, system: ControlAffineSystem, y_ref: np.ndarray, x0: np.ndarray,
                    params: Any = None, dt: float = 0.05, steps: int | None = None,
                    options: LoopOptions | None = None) -> ClosedLoopResult:
    """Track `y_ref: (T, n_y)` from the plant state `x0: (n_x,)` with `controller` (an
    `AbstractController` with a `horizon` and a `config`, e.g. an `IterativeMPC`).

    `params`: the plant's true parameters (nominal if omitted); `dt`: the sampling time (s);
    `steps`: run only the first `steps` steps (all `T-1` if omitted; the windows still see the
    reference beyond); `options` (`LoopOptions`): the initial input guess, a progress display,
    measurement noise, an actuator between the controller and the plant, the warm-up call.
    Returns a `ClosedLoopResult` whose arrays cover the steps run.
    """
    if not isinstance(system, ControlAffineSystem):
        raise InvalidInputError(f"system must be a kbjax system (kbjax.systems), got {type(system).__name__}")
    if not isinstance(controller, AbstractController):
        raise InvalidInputError(f"controller must be a kbjax controller (a kbjax.mpc.AbstractController), got "
                                f"{type(controller).__name__}")
    missing = [a for a in ("horizon", "config") if not hasattr(controller, a)]
    if missing:
        raise InvalidInputError(f"controller {type(controller).__name__} has no {missing}")
    options = LoopOptions() if options is None else options
    if not isinstance(options, LoopOptions):
        raise InvalidInputError(f"options must be a closed_loop.LoopOptions, got {type(options).__name__}")
    y_ref = check_array("y_ref", y_ref, (None, system.n_y), axes=("sample", "output"))
    if len(y_ref) < 2:
        raise InvalidInputError(f"y_ref must hold at least 2 samples, got {len(y_ref)}")
    x0 = check_array("x0", x0, (system.n_x,))
    dt = check_positive("dt", dt)
    model_dt = controller.dt
    if model_dt is not None and abs(model_dt - dt) > 1e-9 * dt:
        raise InvalidInputError(f"the controller's model is sampled every {model_dt} s, the loop (dt) every {dt} s")
    params = system.nominal_params() if params is None else params
    if not all(hasattr(params, name) for name in system.param_names):
        raise InvalidInputError(f"params must be {system.name}'s parameters (system.make_params), got {params!r}")
    for name in system.param_names:
        value = as_real_array(f"parameter {name}", getattr(params, name))
        if value.shape != ():
            raise InvalidInputError(f"parameter {name} must be one number (the plant of one run), got an array of "
                                    f"shape {value.shape}; for many plants run montecarlo.run")
    system.check_params(params)
    horizon, total = controller.horizon, len(y_ref) - 1
    steps = total if steps is None else check_positive("steps", steps, integer=True)
    if steps > total:
        raise InvalidInputError(f"steps must be at most len(y_ref) - 1 = {total}, got {steps}")
    noise = options.noise
    if noise is not None:
        noise = check_array("noise", noise, (steps, system.n_x))
    state = controller.init(x0, options.u0)
    if options.warmup:
        controller.step(state, x0, reference_window(y_ref, 0, horizon))  # compile outside the timing

    x = np.empty((steps + 1, system.n_x))
    u = np.empty((steps, system.n_u))
    u_plant = u if options.actuator is None else np.empty((steps, system.n_u))
    # cost, solve_ms, iterations, failures, inaccurate, out_of_domain, qp_iterations
    per_step = np.zeros((7, steps))
    x[0] = x0
    dt_j = jnp.float64(dt)
    memory = None if options.actuator is None else options.actuator.init()
    count = options.progress if callable(options.progress) else None
    bar = bool(options.progress) and count is None
    for t in iterate(range(steps), desc=controller.name, unit="step", enabled=bar):
        window = reference_window(y_ref, t, horizon)
        measured = x[t] if noise is None else x[t] + noise[t]
        start = time.perf_counter()
        u[t], state, info = controller.step(state, measured, window)
        per_step[:, t] = (info.cost, 1e3 * (time.perf_counter() - start), info.iterations,
                          info.qp_failures, info.qp_inaccurate, info.out_of_domain, info.qp_iterations)
        if options.actuator is None:
            applied = jnp.asarray(u[t])
        else:
            applied, memory = options.actuator.apply(memory, jnp.asarray(u[t]))
            u_plant[t] = applied
        x[t + 1] = np.asarray(_plant_step(system, jnp.asarray(x[t]), applied, params, dt_j))
        if count is not None:
            count(1)
    y = np.asarray(_output(system, jnp.asarray(x)))
    cost, solve_ms, iterations, failures, inaccurate, out_of_domain, qp_iterations = per_step
    y_ref = y_ref[: steps + 1]
    stats = StepStats(cost, solve_ms, iterations, failures, inaccurate, out_of_domain)
    config = controller.config.for_system(system)  # a controller may leave its weights to the system
    metrics = tracking_metrics(system, y, y_ref, u, stats, config.Q, config.R)
    values = {name: float(np.asarray(getattr(params, name))) for name in system.param_names}
    return ClosedLoopResult(np.arange(steps + 1) * dt, x, y, u, y_ref, cost, solve_ms,
                            iterations.astype(int), failures.astype(int), values, controller.name,
                            metrics, inaccurate.astype(int), qp_iterations.astype(int), u_plant)
