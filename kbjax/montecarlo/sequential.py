"""The reference backend: the episodes one after another with the OSQP controller.

Each episode is `closed_loop.run_closed_loop`'s loop with the Monte Carlo's randomization: the
controller (`IterativeMPC`, one OSQP workspace for all episodes) sees the plant state plus the
episode's measurement noise (`batched.measurement_noise`, the same numbers as the batched
backend), the plant is the same RK4 step with the episode's parameters, under the same
input delay and dead zone (`disturbances`). Each episode starts from a fresh OSQP workspace
(`OSQPBackend.reset`: OSQP adapts its step size `rho` from solve to solve), so an episode's
result does not depend on the episodes run before it in the same call.
"""

import time
from collections.abc import Callable, Collection, Iterator
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..closed_loop import AbstractActuator, LoopOptions, reference_window, run_closed_loop
from ..simulate import rk4_step
from ..systems.base import ControlAffineSystem
from ..validation import check_positive
from .batched import measurement_noise
from .distributed import BatchResult
from .disturbances import delay_buffer, plant_input
from .engine import AbstractEngine, Track
from .episodes import EpisodeTable

__all__ = ["DelayedDeadZone", "Sequential", "run_sequential"]

_plant_step = eqx.filter_jit(rk4_step)
_noise = jax.jit(jax.vmap(measurement_noise, (None, 0, None)))
_plant_input = jax.jit(plant_input)


class DelayedDeadZone(AbstractActuator):
    """The episodes' actuator (`disturbances`): the command of `delay` samples ago, through a
    dead zone of `width: (m,)`."""

    width: jnp.ndarray
    delay: int = eqx.field(static=True)

    def init(self) -> jnp.ndarray:
        return delay_buffer((), self.delay, self.width.shape[0])

    def apply(self, memory: jnp.ndarray, u: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        return _plant_input(memory, u, self.width)


def run_sequential(controller: Any, system: ControlAffineSystem, y_ref: np.ndarray, dt: float,
                   table: EpisodeTable, steps: int | None = None,
                   progress: Callable[[int], None] | None = None) -> BatchResult:
    """Run the episodes of `table` (`EpisodeTable`) with `controller` (an `IterativeMPC`, or
    anything `closed_loop.run_closed_loop` drives: `mpc.adaptive.AdaptiveKBMPC`) against
    `system` along `y_ref: (T, n_y)` for `steps` samples (all `T - 1` if omitted); `progress`
    is called with 1 after each episode-step; the controller's `backend` (if it has one, as an
    `IterativeMPC` does) is reset before each episode. Returns a `BatchResult` (`compile_s`:
    the first two, compiling, controller steps and the plant's first, compiling, step)."""
    start = time.perf_counter()
    y_ref = np.asarray(y_ref, np.float64)
    steps = len(y_ref) - 1 if steps is None else int(steps)
    m = system.n_u
    tic = time.perf_counter()
    # Compile outside the loop. Two steps: the second is the first after a transition, which a
    # stateful controller may compile apart (adaptive K-BMPC's estimator update).
    state = controller.init(table.x0[0])
    for _ in range(2):
        _, state, _ = controller.step(state, table.x0[0], reference_window(y_ref, 0, controller.horizon))
    K = len(table)
    actuator = DelayedDeadZone(jnp.asarray(table.dead_zone), table.input_delay)
    dt_j = jnp.float64(dt)
    keys = table.noise_keys()
    if K:  # the plant's programs too, or the first episode's steps would time their compilation
        applied, _ = actuator.apply(actuator.init(), jnp.zeros(m))
        params = table.plant_params(system, 0)
        jax.block_until_ready(_plant_step(system, jnp.asarray(table.x0[0]), applied, params, dt_j))
        jax.block_until_ready(_noise(keys[0], jnp.arange(steps), jnp.asarray(table.noise_std)))
    compile_s = time.perf_counter() - tic
    runs = []
    for k in range(K):
        controller.reset()
        params = table.plant_params(system, k)
        noise = np.asarray(_noise(keys[k], jnp.arange(steps), jnp.asarray(table.noise_std)))
        options = LoopOptions(progress=progress or False, noise=noise, actuator=actuator, warmup=False)
        runs.append(run_closed_loop(controller, system, y_ref, table.x0[k], params, dt, steps, options))

    def stack(field, shape):
        return np.stack([getattr(r, field) for r in runs]) if runs else np.zeros(shape)

    per_step = [stack(f, (0, steps)) for f in ("cost", "iterations", "failures", "inaccurate", "qp_iterations")]
    return BatchResult(stack("x", (0, steps + 1, system.n_x)), stack("u", (0, steps, m)),
                       stack("u_plant", (0, steps, m)), *per_step, time.perf_counter() - start, compile_s)


class Sequential(AbstractEngine):
    """The sequential engine (module docstring): the episodes one after another with the
    controller itself (`run_sequential`), in chunks of `chunk` episodes (a chunk is the unit an
    interrupted run keeps: short enough to lose little). The engine of any controller
    `closed_loop.run_closed_loop` drives, adaptive K-BMPC included."""

    chunk: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        check_positive("chunk", self.chunk, integer=True)

    def chunk_episodes(self) -> int:
        return self.chunk

    def check(self, controller: Any) -> None:
        pass

    def memory_bytes(self, controller: Any, episodes: int) -> int:
        return 0

    def chunks(self, controller: Any, track: Track, table: EpisodeTable,
               progress: Callable[[int], None] | None = None,
               skip: Collection[int] = ()) -> Iterator[tuple[int, BatchResult]]:
        for first in range(0, len(table), self.chunk):
            if first not in skip:
                rows = np.arange(first, min(first + self.chunk, len(table)))
                yield first, run_sequential(controller, controller.system, track.y, track.dt, table.take(rows),
                                            track.n_steps, progress)

    def info(self) -> dict:
        return {"backend": "osqp", "devices": ["cpu (sequential)"], "chunk": self.chunk}
