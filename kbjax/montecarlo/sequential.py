"""The reference backend: the episodes one after another with the OSQP controller.

Each episode is `closed_loop.run_closed_loop`'s loop with the Monte Carlo's randomization: the
controller (`IterativeMPC`, one OSQP workspace for all episodes) sees the plant state plus the
episode's measurement noise (`batched.measurement_noise`, the same numbers as the batched
backend), the plant is the same RK4 step with the episode's `mu`, `kappa`, under the same
input delay and dead zone (`disturbances`). Each episode starts from a fresh OSQP workspace
(`OSQPBackend.reset`: OSQP adapts its step size `rho` from solve to solve), so an episode's
result does not depend on the episodes run before it in the same call.
"""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..closed_loop import reference_window
from ..simulate import rk4_step
from .batched import measurement_noise
from .distributed import BatchResult
from .disturbances import delay_buffer, plant_input

_plant_step = eqx.filter_jit(rk4_step)
_noise = jax.jit(jax.vmap(measurement_noise, (None, 0, None)))
_plant_input = jax.jit(plant_input)


def run_sequential(controller, system, y_ref, dt, table, steps=None, progress=None):
    """Run the episodes of `table` (`EpisodeTable`) with `controller` (an `IterativeMPC`, or
    anything with its `init`, `step` and `horizon`: `mpc.adaptive.AdaptiveKBMPC`) against
    `system` along `y_ref: (T, n_y)` for `steps` samples (all `T - 1` if omitted); `progress`
    is called with 1 after each episode-step; the controller's `backend` (if it has one, as an
    `IterativeMPC` does) is reset before each episode. Returns a `BatchResult` (`compile_s`:
    the first two, compiling, controller steps and the plant's first, compiling, step)."""
    start = time.perf_counter()
    y_ref = np.asarray(y_ref, np.float64)
    steps = len(y_ref) - 1 if steps is None else int(steps)
    horizon, m = controller.horizon, system.n_u
    windows = [reference_window(y_ref, t, horizon) for t in range(steps)]
    tic = time.perf_counter()
    # Compile outside the loop. Two steps: the second is the first after a transition, which a
    # stateful controller may compile apart (adaptive K-BMPC's estimator update).
    state = controller.init(table.x0[0])
    for _ in range(2):
        _, state, _ = controller.step(state, table.x0[0], windows[0])
    K = len(table)
    dead_zone = jnp.asarray(table.dead_zone)
    dt_j = jnp.float64(dt)
    keys = table.noise_keys()
    if K:  # the plant's programs too, or the first episode's steps would time their compilation
        applied, _ = _plant_input(delay_buffer((), table.input_delay, m), jnp.zeros(m), dead_zone)
        params = system.make_params(mu=float(table.mu[0]), kappa=float(table.kappa[0]))
        jax.block_until_ready(_plant_step(system, jnp.asarray(table.x0[0]), applied, params, dt_j))
        jax.block_until_ready(_noise(keys[0], jnp.arange(steps), jnp.asarray(table.noise_std)))
    compile_s = time.perf_counter() - tic
    x = np.empty((K, steps + 1, system.n_x))
    u = np.empty((K, steps, m))
    u_plant = np.empty((K, steps, m))
    per_step = np.zeros((5, K, steps))  # cost, iterations, failures, inaccurate, qp_iterations
    solver = getattr(controller, "backend", None)
    for k in range(K):
        if solver is not None:
            solver.reset()
        params = system.make_params(mu=float(table.mu[k]), kappa=float(table.kappa[k]))
        noise = np.asarray(_noise(keys[k], jnp.arange(steps), jnp.asarray(table.noise_std)))
        state = controller.init(table.x0[k])
        buffer = delay_buffer((), table.input_delay, m)
        x[k, 0] = table.x0[k]
        for t in range(steps):
            u[k, t], state, info = controller.step(state, x[k, t] + noise[t], windows[t])
            per_step[:, k, t] = (info.cost, info.iterations, info.qp_failures, info.qp_inaccurate,
                                 info.qp_iterations)
            applied, buffer = _plant_input(buffer, jnp.asarray(u[k, t]), dead_zone)
            u_plant[k, t] = applied
            x[k, t + 1] = np.asarray(_plant_step(system, jnp.asarray(x[k, t]), applied, params, dt_j))
            if progress is not None:
                progress(1)
    cost, iterations, failures, inaccurate, qp_iterations = per_step
    return BatchResult(x, u, u_plant, cost, iterations.astype(int), failures.astype(int), inaccurate.astype(int),
                       qp_iterations.astype(int), time.perf_counter() - start, compile_s)


def sequential_chunks(controller, system, y_ref, dt, table, steps=None, chunk=8, progress=None, skip=()):
    """`run_sequential` one chunk at a time: yield `(first, BatchResult)` for the chunk of the
    `chunk` episodes of `table` from row `first` on (the last chunk shorter), in order, except
    the chunks whose `first` is in `skip` (already done)."""
    for first in range(0, len(table), chunk):
        if first not in skip:
            rows = np.arange(first, min(first + chunk, len(table)))
            yield first, run_sequential(controller, system, y_ref, dt, table.take(rows), steps, progress)
