"""A Monte Carlo study: the episodes' metrics, success, the summary and its files.

Per episode: `closed_loop.tracking_metrics` of its trajectory (the metrics of `kbjax track`;
`solve_ms` is the measured step time with the `osqp` backend and, with the batched `jax`
backend, where steps of many episodes run together, the run's wall time per episode-step),
the final errors `final_e_x0y0`, `final_e_x1y1` (m), `final_e_th0`, `final_e_th1` (rad) at the
last sample against the reference's last sample, and `success`:

    success = final_e_x0y0 <= position_tol and final_e_x1y1 <= position_tol
              and final_e_th0 <= heading_tol and final_e_th1 <= heading_tol

(defaults 0.3 m and 0.1 rad: the tractor and the trailer end where the reference parks them,
to a third of a metre and about 6 degrees; the shipped K-BMPC ends parking within 0.1 m /
0.04 rad on the tractor and 0.25 m / 0.02 rad on the trailer).
"""

import dataclasses

import jax
import numpy as np

from ..closed_loop import tracking_metrics, wrap_angle
from ..errors import InvalidInputError
from ..io import save_npz, write_json, write_text
from ..provenance import versions, versions_markdown
from ..resources import check_fits, condensed_qp_bytes, montecarlo_bytes, step_program_bytes
from ..validation import check_positive
from .batched import DEFAULT_QP_SETTINGS, BatchedMPC
from .episodes import Randomization, draw_episodes

BACKENDS = ("jax", "osqp")

POSITION_TOL, HEADING_TOL = 0.3, 0.1
# Episodes per chunk: per device of the batched loop (one compiled call), and of the sequential
# one (a chunk is the unit an interrupted run keeps: short enough to lose little).
BATCHED_CHUNK, SEQUENTIAL_CHUNK = 64, 8
_outputs = jax.jit(lambda system, x: jax.vmap(system.output)(x), static_argnums=0)
SUMMARY_METRICS = ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "e_max", "mean_cost", "mean_stage_cost",
                   "final_e_x0y0", "final_e_x1y1", "final_e_th0", "final_e_th1", "mean_iterations",
                   "qp_failures", "max_constraint_violation", "max_input_violation")


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """`table` (`EpisodeTable`), `result` (`BatchResult`), the outputs `y: (K, T+1, n_y)`
    and reference `y_ref: (T+1, n_y)`, per-episode `metrics` (`{name: (K,)}`), `success: (K,)`,
    and the run's `info` (backend, controller, devices, ...)."""

    table: object
    result: object
    y: np.ndarray
    y_ref: np.ndarray
    metrics: dict
    success: np.ndarray
    info: dict


def episode_metrics(system, result, y_ref, Q, R, position_tol=POSITION_TOL, heading_tol=HEADING_TOL):
    """`(y: (K, T+1, n_y), metrics {name: (K,)}, success: (K,))` of a `BatchResult` (module
    docstring); `y_ref: (T+1, n_y)`."""
    K, T1 = result.x.shape[:2]
    y = np.asarray(_outputs(system, result.x.reshape(K * T1, -1))).reshape(K, T1, -1)
    steps = T1 - 1
    solve_ms = np.full(steps, 1e3 * (result.wall_s - result.compile_s) / max(K * steps, 1))
    rows = []
    for k in range(K):
        m = tracking_metrics(system, y[k], y_ref, result.u[k], result.cost[k], solve_ms, result.failures[k],
                             result.inaccurate[k], result.iterations[k], Q, R)
        e = y[k, -1] - y_ref[-1]
        m.update(final_e_x0y0=float(np.hypot(e[0], e[1])), final_e_x1y1=float(np.hypot(e[6], e[7])),
                 final_e_th0=float(abs(wrap_angle(e[2]))), final_e_th1=float(abs(wrap_angle(e[3]))),
                 qp_iterations=float(np.mean(result.qp_iterations[k])))
        rows.append(m)
    metrics = {key: np.array([r[key] for r in rows]) for key in rows[0]} if rows else {}
    success = ((metrics["final_e_x0y0"] <= position_tol) & (metrics["final_e_x1y1"] <= position_tol)
               & (metrics["final_e_th0"] <= heading_tol) & (metrics["final_e_th1"] <= heading_tol))
    return y, metrics, success


def _check_memory(controller, backend, episodes, steps, chunk):
    """`resources.check_fits` of the study's results and, with the batched engine, of the
    `chunk` condensed QPs each local device holds at a time and its compiled program."""
    episodes = check_positive("episodes", episodes, integer=True)
    steps = check_positive("steps", steps, integer=True)
    system = controller.system
    need = montecarlo_bytes(episodes, steps, system.n_x, system.n_y, system.n_u)
    if backend == "jax":
        c = controller.problem.constraints
        N = jax.eval_shape(controller.problem.model.lift, jax.numpy.zeros(system.n_x)).shape[0]
        qp = condensed_qp_bytes(controller.horizon, N, system.n_u, c.n_input_rows, c.n_output_rows)
        batch = min(check_positive("chunk", chunk, integer=True), episodes) * jax.local_device_count()
        need += batch * qp + step_program_bytes(controller.horizon, N, system.n_u)
    check_fits(f"a Monte Carlo study of {episodes} episodes x {steps} steps", need)


def run_montecarlo(controller, y_ref, x0_reference, dt, episodes, seed=0, randomization=None,
                   backend="jax", steps=None, chunk=None, segment=100, qp_settings=DEFAULT_QP_SETTINGS,
                   precision="float64", position_tol=POSITION_TOL, heading_tol=HEADING_TOL, mesh=None,
                   progress=None, partial=None):
    """Run `episodes` randomized episodes (`episodes.draw_episodes(seed, randomization)`;
    `Randomization()` if omitted) of `controller` (an `IterativeMPC`: `kbmpc(model)`,
    `lmpc(system)`, `mpc.adaptive.kbmpc_adaptive(family)`) along `y_ref: (T, n_y)` from around
    `x0_reference: (n_x,)`, every `dt` s, for `steps` samples (all if omitted).

    `backend`: `"jax"` (the batched loop, `distributed.batched_chunks` with `chunk` episodes per
    device (default 64), `segment` samples per scan, `qp_settings`, the controller's arithmetic
    in `precision` (`BatchedMPC.precision`), over `mesh`) or `"osqp"` (the episodes one after
    another with the controller itself, `sequential.sequential_chunks` in chunks of `chunk`
    episodes (default `SEQUENTIAL_CHUNK`); the only one for adaptive K-BMPC,
    `mpc.adaptive.AdaptiveKBMPC`, whose model changes from step to step). An episode's
    results do not depend on the chunks. `progress` is called with the number of
    episode-steps done (first with those of the chunks kept from an interrupted run).
    `partial` (`partial.PartialRun`): the chunks of an interrupted run it holds are taken
    instead of run again, and every chunk run is written to it when done. Returns a
    `MonteCarloResult`; a study whose results would not fit in memory is refused first
    (`ResourceError`).
    """
    from ..mpc.adaptive import AdaptiveKBMPC
    from .distributed import BatchResult, batched_chunks, episode_mesh
    from .sequential import sequential_chunks

    if backend not in BACKENDS:
        raise InvalidInputError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "jax" and isinstance(controller, AdaptiveKBMPC):
        # `BatchedMPC.from_controller` would take its offline model and never adapt it.
        raise InvalidInputError(f"controller {controller.name!r} (adaptive K-BMPC) runs with backend 'osqp' only: "
                                "the batched jax loop takes a fixed model")
    system = controller.system
    randomization = Randomization() if randomization is None else randomization
    _check_memory(controller, backend, episodes, len(y_ref) - 1 if steps is None else steps, chunk)
    table = draw_episodes(system, x0_reference, episodes, seed, randomization)
    y_ref = np.asarray(y_ref, np.float64)
    steps = len(y_ref) - 1 if steps is None else int(steps)
    if backend == "jax":
        chunk = BATCHED_CHUNK if chunk is None else int(chunk)
        mesh = episode_mesh() if mesh is None else mesh
        per_chunk = chunk * mesh.size
        devices = [str(d) for d in mesh.devices.flat]
    else:
        chunk = per_chunk = SEQUENTIAL_CHUNK if chunk is None else int(chunk)
        devices = ["cpu (OSQP)"]
    parts = {}
    if partial is not None:
        for first in range(0, len(table), per_chunk):
            rows = table.take(np.arange(first, min(first + per_chunk, len(table))))
            part = partial.load(first, rows, steps, system.n_x, system.n_u)
            if part is not None:
                parts[first] = part
        if parts and progress is not None:
            progress(sum(len(p.x) for p in parts.values()) * steps)
    if backend == "jax":
        mpc = BatchedMPC.from_controller(controller, qp_settings, precision)
        run = batched_chunks(mpc, system, y_ref, dt, table, steps, chunk, segment, mesh, progress, skip=parts)
    else:
        run = sequential_chunks(controller, system, y_ref, dt, table, steps, chunk, progress, skip=parts)
    for first, part in run:
        parts[first] = part
        if partial is not None:
            partial.save(first, table.take(np.arange(first, first + len(part.x))), part)
    result = BatchResult.concatenate([parts[first] for first in sorted(parts)])
    T1 = result.x.shape[1]
    y, metrics, success = episode_metrics(system, result, y_ref[:T1], controller.config.Q, controller.config.R,
                                          position_tol, heading_tol)
    info = {"controller": controller.name, "backend": backend, "seed": int(seed),
            "randomization": randomization.as_dict(), "position_tol": position_tol, "heading_tol": heading_tol,
            "devices": devices, "processes": jax.process_count(), "dt": float(dt)}
    if backend == "jax":
        info.update(chunk=chunk, segment=segment, precision=precision, qp_settings={
            k: getattr(qp_settings, k) for k in ("eps_abs", "eps_rel", "max_iter", "check_every", "scaling")})
    return MonteCarloResult(table, result, y, y_ref[:T1], metrics, success, info)


def summarize(mc):
    """The summary of a `MonteCarloResult` as a JSON-ready dict: `episodes`, `success_rate`,
    `qp_failures` (failed QPs, all episodes), `episodes_with_qp_failures`, `wall_s`,
    `compile_s`, `episode_steps_per_second` (steps of all episodes over the wall time less
    the compilation), `metrics` (`{name: {mean, p5, p50, p95}}`), and `info`."""
    r, K = mc.result, len(mc.success)
    steps = r.u.shape[1]
    stats = {}
    for key in SUMMARY_METRICS:
        v = mc.metrics[key]
        stats[key] = {"mean": float(np.mean(v)), "p5": float(np.percentile(v, 5)),
                      "p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))}
    return {
        "episodes": int(K), "steps": int(steps), "success_rate": float(np.mean(mc.success)),
        "qp_failures": int(np.sum(r.failures)),
        "episodes_with_qp_failures": int(np.sum(np.sum(r.failures, axis=1) > 0)),
        "wall_s": float(r.wall_s), "compile_s": float(r.compile_s),
        "episode_steps_per_second": float(K * steps / max(r.wall_s - r.compile_s, 1e-9)),
        "metrics": stats, **mc.info,
    }


def summary_markdown(summary):
    """The summary as a Markdown table (one row per metric: mean, p5, p50, p95)."""
    s = summary
    lines = [f"# Monte Carlo: {s.get('controller', '')} ({s.get('backend', '')} backend), {s['episodes']} episodes",
             "",
             f"success rate {100 * s['success_rate']:.1f} % (final pose within {s.get('position_tol')} m and "
             f"{s.get('heading_tol')} rad), QP failures {s['qp_failures']} "
             f"(in {s['episodes_with_qp_failures']} episodes), wall {s['wall_s']:.1f} s "
             f"(compile {s['compile_s']:.1f} s), {s['episode_steps_per_second']:.0f} episode-steps/s",
             "", "| metric | mean | p5 | p50 | p95 |", "|---|---|---|---|---|"]
    for key, v in s["metrics"].items():
        lines.append(f"| {key} | {v['mean']:.4g} | {v['p5']:.4g} | {v['p50']:.4g} | {v['p95']:.4g} |")
    return "\n".join(lines) + "\n"


def write_study(mc, out_dir, walls=None, plot=True):
    """Write `summary.json`, `summary.md`, `episodes.npz` (per episode: its index, `mu`,
    `kappa`, `x0`, `offset`, `success` and every metric; the common `noise_std`, `input_delay`,
    `dead_zone`; the tractor and trailer paths
    `paths: (K, T+1, 4)` as float32) and, with `plot`, `histograms.png`, `trajectories.png` and
    `metrics.png` into `out_dir`. Returns the summary dict."""
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(mc)
    write_json(out / "summary.json", {**summary, "versions": versions()}, indent=2)
    write_text(out / "summary.md", summary_markdown(summary) + "\n" + versions_markdown())
    t = mc.table
    save_npz(out / "episodes.npz", index=t.index, mu=t.mu, kappa=t.kappa, x0=t.x0, offset=t.offset,
             noise_std=t.noise_std, input_delay=t.input_delay, dead_zone=t.dead_zone, success=mc.success,
             paths=mc.y[:, :, [0, 1, 6, 7]].astype(np.float32),
             **{f"metric_{k}": v for k, v in mc.metrics.items()})
    if plot:
        from ..plots import save_figure

        save_figure(plot_histograms(mc), out / "histograms.png")
        save_figure(plot_trajectories(mc, walls), out / "trajectories.png")
        save_figure(plot_metrics(mc), out / "metrics.png")
    return summary


def plot_histograms(mc):
    """A `Figure`: histograms of the mean and final tracking errors over the episodes."""
    from matplotlib.figure import Figure

    keys = ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "final_e_x0y0", "final_e_x1y1", "final_e_th0", "final_e_th1")
    fig = Figure(figsize=(14, 6), layout="constrained")
    for ax, key in zip(fig.subplots(2, 4).ravel(), keys):
        ax.hist(mc.metrics[key], bins=30, color="C0")
        ax.set(xlabel=key + (" (m)" if "x" in key.split("_")[-1] else " (rad)"), ylabel="episodes")
    fig.suptitle(f"{mc.info.get('controller', '')}, {len(mc.success)} episodes: success "
                 f"{100 * np.mean(mc.success):.1f} %", fontsize=10)
    return fig


def plot_metrics(mc):
    """A `Figure`: bar charts of the mean and final position (m) and heading (rad) errors over
    the episodes, each bar the mean with an error bar from p5 to p95 of the episodes."""
    from matplotlib.figure import Figure

    from ..plots import bar_chart

    groups = (("position error (m)", ("e_x0y0", "e_x1y1", "final_e_x0y0", "final_e_x1y1")),
              ("heading error (rad)", ("e_th0", "e_th1", "final_e_th0", "final_e_th1")))
    fig = Figure(figsize=(10, 4), layout="constrained")
    for ax, (label, keys) in zip(fig.subplots(1, 2), groups):
        values = [mc.metrics[k] for k in keys]
        bar_chart(ax, keys, [float(np.mean(v)) for v in values],
                  np.array([np.percentile(v, [5, 95]) for v in values]).T)
        ax.set_ylabel(f"{label}: mean, p5-p95")
    fig.suptitle(f"{mc.info.get('controller', '')}, {len(mc.success)} episodes: mean tracking and final errors, "
                 "error bars from p5 to p95 of the episodes", fontsize=10)
    return fig


def plot_trajectories(mc, walls=None, max_paths=200):
    """A `Figure`: the tractor and trailer paths of (up to `max_paths`) episodes over the
    reference (and the scenario's `walls`); failed episodes in red."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    fig = Figure(figsize=(9, 7), layout="constrained")
    ax = fig.subplots()
    for wall in [] if walls is None else walls:
        ax.add_patch(Polygon(wall, closed=True, facecolor="0.85", edgecolor="0.5"))
    for k in range(min(len(mc.success), max_paths)):
        color = "C0" if mc.success[k] else "C3"
        ax.plot(mc.y[k, :, 0], mc.y[k, :, 1], color=color, lw=0.5, alpha=0.4)
        ax.plot(mc.y[k, :, 6], mc.y[k, :, 7], color=color, lw=0.5, alpha=0.4, ls=":")
    ax.plot(mc.y_ref[:, 0], mc.y_ref[:, 1], "k--", lw=1, label="reference (tractor)")
    ax.plot(mc.y_ref[:, 6], mc.y_ref[:, 7], "k:", lw=1, label="reference (trailer)")
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)", title="episodes: tractor (solid), trailer (dotted); failures in red")
    ax.legend(fontsize=8)
    return fig
