"""A Monte Carlo run: the episodes of a study through an engine, their metrics and success.

Per episode: `closed_loop.tracking_metrics` of its trajectory (the metrics of `kbjax track`;
`solve_ms` is the measured step time with the `Sequential` engine and, with the `Batched`
engine, where steps of many episodes run together, the run's wall time per episode-step),
`qp_iterations` (mean ADMM/OSQP iterations per step), the final errors at the last sample
against the reference's last sample, and `success`. For the tractor-trailer (a system with the
outputs `x0, y0, theta0, theta1, x1, y1`) the final errors are `final_e_x0y0`, `final_e_x1y1`
(m), `final_e_th0`, `final_e_th1` (rad), and

    success = final_e_x0y0 <= position_tol and final_e_x1y1 <= position_tol
              and final_e_th0 <= heading_tol and final_e_th1 <= heading_tol

(`Track.position_tol`, `Track.heading_tol`, defaults 0.3 m and 0.1 rad: the tractor and the
trailer end where the reference parks them, to a third of a metre and about 6 degrees; the
shipped K-BMPC ends parking within 0.1 m / 0.04 rad on the tractor and 0.25 m / 0.02 rad on
the trailer). For any other system they are the Euclidean norms of the output error over all
outputs (in the outputs' own units, angles not wrapped), `mean_e_output` (mean over the
samples) and `final_e_output` (at the last sample), and

    success = final_e_output <= output_tol

(`Track.output_tol`, default 0.1).
"""

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from ..closed_loop import StepStats, tracking_metrics, wrap_angle
from ..errors import InvalidInputError
from ..resources import check_fits, montecarlo_bytes
from ..systems.base import ControlAffineSystem
from ..validation import check_positive
from .distributed import Batched, BatchResult
from .engine import AbstractEngine, Track
from .episodes import EpisodeTable, Randomization, draw_episodes
from .partial import PartialRun

__all__ = ["MonteCarloResult", "episode_metrics", "run"]

_TRACTOR_OUTPUTS = ("x0", "y0", "theta0", "theta1", "x1", "y1")
_outputs = jax.jit(lambda system, x: jax.vmap(system.output)(x), static_argnums=0)


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """`table` (`EpisodeTable`), `result` (`BatchResult`), the outputs `y: (K, T+1, n_y)`
    and reference `y_ref: (T+1, n_y)`, per-episode `metrics` (`{name: (K,)}`), `success: (K,)`,
    and the run's `info` (backend, controller, devices, ...)."""

    table: EpisodeTable
    result: BatchResult
    y: np.ndarray
    y_ref: np.ndarray
    metrics: dict
    success: np.ndarray
    info: dict


def _tractor_pose(system: ControlAffineSystem) -> list[int] | None:
    """The output indices of `x0, y0, theta0, theta1, x1, y1` (a tractor-trailer), else `None`."""
    names = list(system.output_names)
    return [names.index(n) for n in _TRACTOR_OUTPUTS] if set(_TRACTOR_OUTPUTS) <= set(names) else None


def episode_metrics(system: ControlAffineSystem, result: BatchResult, y_ref: np.ndarray, Q: np.ndarray,
                    R: np.ndarray, position_tol: float = 0.3, heading_tol: float = 0.1,
                    output_tol: float = 0.1) -> tuple[np.ndarray, dict, np.ndarray]:
    """`(y: (K, T+1, n_y), metrics {name: (K,)}, success: (K,))` of a `BatchResult` (module
    docstring); `y_ref: (T+1, n_y)`, `Q`, `R` the stage cost's weights; `position_tol`,
    `heading_tol` the tractor-trailer's success tolerances, `output_tol` any other system's."""
    K, T1 = result.x.shape[:2]
    y = np.asarray(_outputs(system, result.x.reshape(K * T1, -1))).reshape(K, T1, -1)
    steps = T1 - 1
    solve_ms = np.full(steps, 1e3 * (result.wall_s - result.compile_s) / max(K * steps, 1))
    pose = _tractor_pose(system)
    rows = []
    for k in range(K):
        stats = StepStats(result.cost[k], solve_ms, result.iterations[k], result.failures[k], result.inaccurate[k])
        m = tracking_metrics(system, y[k], y_ref, result.u[k], stats, Q, R)
        e = y[k, -1] - y_ref[-1]
        if pose is not None:
            x0, y0, th0, th1, x1, y1 = (e[i] for i in pose)
            m.update(final_e_x0y0=float(np.hypot(x0, y0)), final_e_x1y1=float(np.hypot(x1, y1)),
                     final_e_th0=float(abs(wrap_angle(th0))), final_e_th1=float(abs(wrap_angle(th1))))
        else:
            m.update(mean_e_output=float(np.mean(np.linalg.norm(y[k] - y_ref, axis=1))),
                     final_e_output=float(np.linalg.norm(e)))
        m.update(qp_iterations=float(np.mean(result.qp_iterations[k])))
        rows.append(m)
    if not rows:
        return y, {}, np.zeros(0, bool)
    metrics = {key: np.array([r[key] for r in rows]) for key in rows[0]}
    if pose is None:
        return y, metrics, metrics["final_e_output"] <= output_tol
    success = ((metrics["final_e_x0y0"] <= position_tol) & (metrics["final_e_x1y1"] <= position_tol)
               & (metrics["final_e_th0"] <= heading_tol) & (metrics["final_e_th1"] <= heading_tol))
    return y, metrics, success


def run(controller: Any, track: Track, episodes: int, seed: int = 0, randomization: Randomization | None = None,
        engine: AbstractEngine | None = None, progress: Callable[[int], None] | None = None,
        partial: PartialRun | None = None) -> MonteCarloResult:
    """Run `episodes` randomized episodes (`episodes.draw_episodes(seed, randomization)`;
    `Randomization()` if omitted) of `controller` (an `IterativeMPC`: `kbmpc(model)`,
    `lmpc(system)`, `mpc.adaptive.kbmpc_adaptive(family)`) along `track` (`Track`: the
    reference, its initial state, `dt`, the steps and the success tolerances) with `engine`
    (`Batched()` if omitted, or `Sequential()`; an engine refuses a controller it cannot run).

    An episode's results do not depend on the chunks. `progress` is called with the number of
    episode-steps done (first with those of the chunks kept from an interrupted run).
    `partial` (`partial.PartialRun`): the chunks of an interrupted run it holds are taken
    instead of run again, and every chunk run is written to it when done. Returns a
    `MonteCarloResult`; a study whose results would not fit in memory is refused first
    (`ResourceError`).
    """
    engine = Batched() if engine is None else engine
    if not isinstance(engine, AbstractEngine):
        raise InvalidInputError(f"engine must be a Monte Carlo engine (Batched(...) or Sequential(...)), "
                                f"got {type(engine).__name__}")
    if not isinstance(track, Track):
        raise InvalidInputError(f"track must be a montecarlo.Track (Track.of(reference)), got {type(track).__name__}")
    engine.check(controller)
    system = controller.system
    randomization = Randomization() if randomization is None else randomization
    episodes = check_positive("episodes", episodes, integer=True)
    steps = check_positive("steps", track.n_steps, integer=True)
    need = montecarlo_bytes(episodes, steps, system.n_x, system.n_y, system.n_u)
    check_fits(f"a Monte Carlo study of {episodes} episodes x {steps} steps",
               need + engine.memory_bytes(controller, episodes))
    table = draw_episodes(system, track.x0, episodes, seed, randomization)
    y_ref = np.asarray(track.y, np.float64)
    track = track._replace(y=y_ref)
    per_chunk = engine.chunk_episodes()
    parts = {}
    if partial is not None:
        for first in range(0, len(table), per_chunk):
            rows = table.take(np.arange(first, min(first + per_chunk, len(table))))
            part = partial.load(first, rows, steps, system.n_x, system.n_u)
            if part is not None:
                parts[first] = part
        if parts and progress is not None:
            progress(sum(len(p.x) for p in parts.values()) * steps)
    for first, part in engine.chunks(controller, track, table, progress, skip=parts):
        parts[first] = part
        if partial is not None:
            partial.save(first, table.take(np.arange(first, first + len(part.x))), part)
    result = BatchResult.concatenate([parts[first] for first in sorted(parts)])
    T1 = result.x.shape[1]
    y, metrics, success = episode_metrics(system, result, y_ref[:T1], controller.config.Q, controller.config.R,
                                          track.position_tol, track.heading_tol, track.output_tol)
    tolerances = ({"position_tol": track.position_tol, "heading_tol": track.heading_tol}
                  if _tractor_pose(system) is not None else {"output_tol": track.output_tol})
    info = {"controller": controller.name, "seed": int(seed), "randomization": randomization.as_dict(),
            **tolerances, "processes": jax.process_count(), "dt": float(track.dt), **engine.info()}
    return MonteCarloResult(table, result, y, y_ref[:T1], metrics, success, info)
