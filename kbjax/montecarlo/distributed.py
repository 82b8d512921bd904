"""The batched closed loop over every device of one machine or of several (`jax.sharding`).

The episodes run in chunks of `chunk` episodes per device. A chunk's episode axis is sharded
over the 1-D mesh `Mesh(jax.devices(), ("episodes",))` (`NamedSharding(mesh,
P("episodes"))`), and `jax.shard_map` runs each device's part on its own: the controller's
and the QP solver's `while` loops stop when that device's episodes are done, and nothing is
communicated during a chunk. The loop over time runs as segments of `segment` samples (one
compiled `lax.scan` each), so a progress bar can follow it. Episodes past the end pad the
last chunk (copies of the last episode) and are dropped.

Several hosts: each process calls `jax.distributed.initialize(coordinator_address,
num_processes, process_id)` first (`init_distributed`), then the same `run_batched` with the
same episode table. `jax.devices()` is then every process's devices, each process feeds the
rows of the devices it owns (`jax.make_array_from_process_local_data`) and the results are
gathered to every process (`multihost_utils.process_allgather`). The results do not depend on
the number of devices or processes: each episode's arithmetic is its own.

Launching on a cluster: start one process per host (or per GPU), all with the same arguments
except the process index, e.g. with two hosts

    host0$ kbjax montecarlo ... --coordinator host0:12345 --num-processes 2 --process-id 0
    host1$ kbjax montecarlo ... --coordinator host0:12345 --num-processes 2 --process-id 1

(under SLURM, `--process-id $SLURM_PROCID --num-processes $SLURM_NTASKS`, the coordinator the
first node of the allocation). Every process needs the reference and the checkpoint; process 0
writes the outputs. On one machine, every local GPU is used by a single process without any of
these options. CPU cores: one process keeps about one core busy with this loop, and several
CPU devices in one process (`jax_num_cpu_devices`) can deadlock in XLA's CPU runtime (jax 0.10:
both devices' launcher threads wait on work queued behind them), so `run_batched` refuses them;
run one process per core on localhost instead (`kbjax montecarlo --local-processes 2`).
"""

import contextlib
import functools
import time
from collections.abc import Callable, Collection, Iterator
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .. import runtime
from ..errors import InvalidInputError
from ..mpc.jax_qp import JaxQPSettings
from ..resources import condensed_qp_bytes, step_program_bytes
from ..systems.base import ControlAffineSystem
from ..validation import check_positive
from .batched import DEFAULT_QP_SETTINGS, BatchedMPC, Episodes, Plant, init_controller
from .batched import segment as batched_segment
from .disturbances import delay_buffer
from .engine import AbstractEngine, Track
from .episodes import EpisodeTable

__all__ = ["AXIS", "BatchResult", "Batched", "episode_mesh", "init_distributed", "run_batched"]

AXIS = "episodes"


def init_distributed(coordinator_address: str, num_processes: int, process_id: int) -> None:
    """Join a multi-process run (`jax.distributed.initialize`), with gloo collectives for the
    CPU devices' final gather (the setting only concerns the CPU backend) and without jax's
    preemption service, whose own SIGTERM handler would replace the program's and ignore the
    signal. Call it before any other JAX call of the process: the backends are set up from it.
    The persistent compilation cache is off for the process: a multi-process program loaded
    from it stepped 7 times slower than the one compiled (`kbjax montecarlo --local-processes
    2`, 64 episodes x 200 steps: 410-434 against 3013 episode-steps/s)."""
    jax.config.update("jax_enable_compilation_cache", False)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.config.update("jax_enable_preemption_service", False)
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id)


def episode_mesh(devices: Any = None) -> Mesh:
    """The 1-D mesh `("episodes",)` over `devices` (all of `jax.devices()` if omitted)."""
    return Mesh(np.asarray(jax.devices() if devices is None else devices), (AXIS,))


class BatchResult(NamedTuple):
    """Per episode `(K, ...)`: plant states `x: (K, T+1, n_x)`, the controller's inputs
    `u: (K, T, m)`, the inputs the plant applied `u_plant: (K, T, m)` (`u` delayed and
    dead-zoned, `disturbances`; `u` itself without them), and per step `(K, T)`: `cost`,
    `iterations`, `failures`, `inaccurate`, `qp_iterations`; `wall_s` (the whole run),
    `compile_s` (compiling the initialization and the scan, included in `wall_s`)."""

    x: np.ndarray
    u: np.ndarray
    u_plant: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    failures: np.ndarray
    inaccurate: np.ndarray
    qp_iterations: np.ndarray
    wall_s: float
    compile_s: float

    @staticmethod
    def concatenate(parts: Collection["BatchResult"]) -> "BatchResult":
        """The `BatchResult` of the episodes of `parts` (`BatchResult`s) one after another;
        their `wall_s` and `compile_s` added."""
        arrays = [np.concatenate([getattr(p, f) for p in parts]) for f in BatchResult._fields[:-2]]
        return BatchResult(*arrays, float(sum(p.wall_s for p in parts)), float(sum(p.compile_s for p in parts)))


@functools.lru_cache(maxsize=8)
def _programs(system, length, mesh, delay):
    """The jitted, sharded `init(mpc, x0)` and `segment(mpc, dt, y_pad, episodes, carry, t0,
    steps)` for one system, segment length, mesh and input delay (built once)."""
    row, rep = P(AXIS), P()
    ep_specs = Episodes(row, row, row, rep, rep)

    def init(mpc, x0):
        return x0, init_controller(mpc, x0), delay_buffer(x0.shape[:1], delay, system.n_u)

    def segment(mpc, dt, y_pad, episodes, carry, t0, steps):
        episodes = episodes._replace(keys=jax.random.wrap_key_data(episodes.keys))
        return batched_segment(mpc, Plant(system, dt), y_pad, episodes, carry, t0, steps, length)

    init = jax.jit(jax.shard_map(init, mesh=mesh, in_specs=(rep, row), out_specs=row, check_vma=False))
    segment = jax.jit(jax.shard_map(segment, mesh=mesh, in_specs=(rep, rep, rep, ep_specs, row, rep, rep),
                                    out_specs=(row, P(None, AXIS)), check_vma=False))
    return init, segment


def _global(mesh, tree, rows):
    """Process-local `(rows, ...)` numpy leaves as global arrays sharded along the episodes."""
    sharding = NamedSharding(mesh, P(AXIS))
    n_global = rows * mesh.size // len(_local_positions(mesh))
    return jax.tree.map(lambda a: jax.make_array_from_process_local_data(
        sharding, np.asarray(a), (n_global,) + np.shape(a)[1:]), tree)


def _local_positions(mesh):
    me = jax.process_index()
    return [i for i, d in enumerate(mesh.devices.flat) if d.process_index == me]


def _gather(tree):
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda a: np.asarray(multihost_utils.process_allgather(a, tiled=True)), tree)


class Batched(AbstractEngine):
    """The batched engine (module docstring): `chunk` episodes per device per compiled call,
    `segment` samples per compiled scan, over `mesh` (`episode_mesh()` if `None`), the QPs
    solved by `mpc.jax_qp` with `qp_settings`, the controller's arithmetic in `precision`
    (`batched.BatchedMPC.precision`: `"float64"`, or `"float32"` for a KBM). For a controller
    with a fixed model (`kbmpc`, `lmpc`). On the CPU, `one_core` runs the compiled programs with
    the process's threads on one core, the idlest when each chunk starts (`runtime.on_one_core`:
    XLA's threads stall each other when another process takes a core); `False` leaves them on
    every core the process may use."""

    chunk: int = eqx.field(static=True, default=64)
    segment: int = eqx.field(static=True, default=100)
    mesh: Mesh | None = eqx.field(static=True, default=None)
    qp_settings: JaxQPSettings = eqx.field(static=True, default=DEFAULT_QP_SETTINGS)
    precision: str = eqx.field(static=True, default="float64")
    one_core: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        check_positive("chunk", self.chunk, integer=True)
        check_positive("segment", self.segment, integer=True)

    def _mesh(self) -> Mesh:
        return episode_mesh() if self.mesh is None else self.mesh

    def chunk_episodes(self) -> int:
        return self.chunk * self._mesh().size

    def check(self, controller: Any) -> None:
        # `BatchedMPC.from_controller` would take an adapting controller's offline model and
        # never adapt it.
        if controller.adapts_model:
            raise InvalidInputError(f"controller {controller.name!r} (adaptive K-BMPC) runs with the Sequential "
                                    "engine (backend 'osqp') only: the batched jax loop takes a fixed model")

    def memory_bytes(self, controller: Any, episodes: int) -> int:
        """The `chunk` condensed QPs each local device holds at a time and the compiled program."""
        system, c = controller.system, controller.problem.constraints
        N = jax.eval_shape(controller.problem.model.lift, jnp.zeros(system.n_x)).shape[0]
        qp = condensed_qp_bytes(controller.horizon, N, system.n_u, c.n_input_rows, c.n_output_rows)
        batch = min(self.chunk, episodes) * jax.local_device_count()
        return batch * qp + step_program_bytes(controller.horizon, N, system.n_u)

    def chunks(self, controller: Any, track: Track, table: EpisodeTable,
               progress: Callable[[int], None] | None = None,
               skip: Collection[int] = ()) -> Iterator[tuple[int, BatchResult]]:
        mpc = BatchedMPC.from_controller(controller, self.qp_settings, self.precision)
        return self.batched_chunks(mpc, controller.system, track, table, progress, skip)

    def info(self) -> dict:
        return {"backend": "jax", "devices": [str(d) for d in self._mesh().devices.flat], "chunk": self.chunk,
                "segment": self.segment, "precision": self.precision, "one_core": self.one_core,
                "qp_settings": {k: getattr(self.qp_settings, k)
                                for k in ("eps_abs", "eps_rel", "max_iter", "check_every", "scaling")}}

    def batched_chunks(self, mpc: BatchedMPC, system: ControlAffineSystem, track: Track, table: EpisodeTable,
                       progress: Callable[[int], None] | None = None,
                       skip: Collection[int] = ()) -> Iterator[tuple[int, BatchResult]]:
        """`chunks` with the batched controller `mpc` (`BatchedMPC`) against `system`'s RK4
        plant (`track.x0` unused: the table holds the initial states). A chunk's `wall_s` and
        `compile_s` are its own (the compilation is in the first chunk run). Every process
        must pass the same `skip`: a chunk is one collective call. With `one_core` on the CPU the
        whole run, its compilation included, is on one core (`runtime.on_one_core`: confined only
        after the first execution, XLA's threads spun against each other on it)."""
        own = [d for d in self._mesh().devices.flat if d.process_index == jax.process_index()]
        one_core = self.one_core and own[0].platform == "cpu"
        with runtime.on_one_core() if one_core else contextlib.nullcontext():
            yield from self._chunks(mpc, system, track, table, progress, skip)

    def _chunks(self, mpc: BatchedMPC, system: ControlAffineSystem, track: Track, table: EpisodeTable,
                progress: Callable[[int], None] | None, skip: Collection[int]) -> Iterator[tuple[int, BatchResult]]:
        start = time.perf_counter()
        mesh, chunk = self._mesh(), self.chunk
        own = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
        if len(own) > 1 and own[0].platform == "cpu":
            raise InvalidInputError(
                f"{len(own)} CPU devices in one process: XLA's CPU runtime can deadlock running this loop on "
                "several of them at once (jax 0.10); use one process per core instead (`kbjax montecarlo "
                "--local-processes N`, or jax.distributed)")
        y_ref = np.asarray(track.y, np.float64)
        steps = track.n_steps
        length = min(int(self.segment), steps)
        init, run_segment = _programs(system, length, mesh, int(table.input_delay))
        y_pad = jnp.asarray(np.concatenate([y_ref, np.repeat(y_ref[-1:], mpc.horizon, 0)]))
        keys = np.asarray(jax.random.key_data(table.noise_keys()))
        per_call, positions = chunk * mesh.size, _local_positions(mesh)
        local_rows = np.concatenate([np.arange(p * chunk, (p + 1) * chunk) for p in positions])
        dt = jnp.float64(track.dt)
        programs = None
        for first in range(0, len(table), per_call):
            if first in skip:
                continue
            compile_s = 0.0
            rows = np.minimum(first + local_rows, len(table) - 1)  # padding repeats the last episode
            values, x0, ep_keys = _global(mesh, ({k: v[rows] for k, v in table.params.items()}, table.x0[rows],
                                                 keys[rows]), len(rows))
            episodes = Episodes(system.make_params(**values), x0, ep_keys, jnp.asarray(table.noise_std),
                                jnp.asarray(table.dead_zone))
            if programs is None:  # compiled ahead of the first call, to time the compilation
                tic = time.perf_counter()
                init_c = init.lower(mpc, x0).compile()
                carry = init_c(mpc, x0)
                programs = (init_c, run_segment.lower(mpc, dt, y_pad, episodes, carry, 0, steps).compile())
                compile_s = time.perf_counter() - tic
            else:
                carry = programs[0](mpc, x0)
            xs, records = [table.x0[np.minimum(first + np.arange(per_call), len(table) - 1)]], []
            for t0 in range(0, steps, length):
                carry, out = programs[1](mpc, dt, y_pad, episodes, carry, t0, steps)
                x_next, record, u_plant = _gather(out)
                xs.append(np.swapaxes(x_next, 0, 1))
                records.append(jax.tree.map(lambda a: np.swapaxes(a, 0, 1), (record, u_plant)))
                if progress is not None:
                    progress(min(len(table) - first, per_call) * min(length, steps - t0))
            n = min(len(table) - first, per_call)
            x = np.concatenate([xs[0][:, None]] + xs[1:], axis=1)[:n, : steps + 1]
            rec, u_plant = jax.tree.map(lambda *a, n=n: np.concatenate(a, axis=1)[:n, :steps], *records)
            now = time.perf_counter()
            yield first, BatchResult(x, rec.u, u_plant, rec.cost, rec.iterations, rec.failures, rec.inaccurate,
                                     rec.qp_iterations, now - start, compile_s)
            start = time.perf_counter()


def run_batched(mpc: BatchedMPC, system: ControlAffineSystem, y_ref: np.ndarray, dt: float, table: EpisodeTable,
                steps: int | None = None, engine: Batched | None = None,
                progress: Callable[[int], None] | None = None) -> BatchResult:
    """Run the episodes of `table` (`EpisodeTable`) with the batched controller `mpc`
    (`BatchedMPC`) against `system`'s RK4 plant along `y_ref: (T, n_y)` every `dt` s, for
    `steps` samples (all `T - 1` if omitted), with the chunks, segments and mesh of `engine`
    (`Batched()` if omitted); `progress`: called with the number of episode-steps after each
    segment. Returns a `BatchResult` (every process gets all of it)."""
    engine = Batched() if engine is None else engine
    track = Track(y_ref, table.x0[0] if len(table) else None, dt, steps)
    parts = engine.batched_chunks(mpc, system, track, table, progress)
    return BatchResult.concatenate([part for _, part in parts])
