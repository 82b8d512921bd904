"""The Monte Carlo study's report: the summary of a `montecarlo.MonteCarloResult`, its Markdown
table, its files and its figures."""

from pathlib import Path
from typing import Any

import numpy as np

from kbjax.io import save_npz, write_json, write_text
from kbjax.montecarlo import MonteCarloResult
from kbjax.provenance import versions, versions_markdown

from .figures import plot_histograms, plot_metrics, plot_trajectories, save_figure

__all__ = ["FIGURES", "FILES", "SUMMARY_METRICS", "study_files", "summarize",
           "summary_markdown", "write_study"]

FILES = ("summary.json", "summary.md", "episodes.npz")
FIGURES = ("histograms.png", "trajectories.png", "metrics.png")

# The metrics summarized, those of them a run has: the tractor-trailer's pose errors, any other
# system's output error norms (`montecarlo.runner`), then those of every system.
SUMMARY_METRICS = ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "mean_e_output", "e_max", "mean_cost", "mean_stage_cost",
                   "final_e_x0y0", "final_e_x1y1", "final_e_th0", "final_e_th1", "final_e_output", "mean_iterations",
                   "qp_failures", "max_constraint_violation", "max_input_violation")


def summarize(mc: MonteCarloResult) -> dict:
    """The summary of a `MonteCarloResult` as a JSON-ready dict: `episodes`, `success_rate`,
    `qp_failures` (failed QPs, all episodes), `episodes_with_qp_failures`, `wall_s` and
    `compile_s` (the engine's: running the episodes, and the compilation in it),
    `episode_steps_per_second` (stepping only: steps of all episodes over `wall_s` less
    `compile_s`), `metrics` (`{name: {mean, p5, p50, p95}}` of the `SUMMARY_METRICS` the run
    has), and `info`."""
    r, K = mc.result, len(mc.success)
    steps = r.u.shape[1]
    stats = {}
    for key in (k for k in SUMMARY_METRICS if k in mc.metrics):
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


def summary_markdown(summary: dict) -> str:
    """The summary as a Markdown table (one row per metric: mean, p5, p50, p95)."""
    s = summary
    within = (f"final output error within {s['output_tol']}" if "output_tol" in s
              else f"final pose within {s.get('position_tol')} m and {s.get('heading_tol')} rad")
    lines = [f"# Monte Carlo: {s.get('controller', '')} ({s.get('backend', '')} backend), {s['episodes']} episodes",
             "",
             f"success rate {100 * s['success_rate']:.1f} % ({within}), QP failures {s['qp_failures']} "
             f"(in {s['episodes_with_qp_failures']} episodes), {s['episode_steps_per_second']:.0f} episode-steps/s "
             f"stepping (engine wall {s['wall_s']:.1f} s, compile {s['compile_s']:.1f} s)",
             "", "| metric | mean | p5 | p50 | p95 |", "|---|---|---|---|---|"]
    for key, v in s["metrics"].items():
        lines.append(f"| {key} | {v['mean']:.4g} | {v['p5']:.4g} | {v['p50']:.4g} | {v['p95']:.4g} |")
    if "timings" in s:
        lines += ["", "| the command's wall time | s |", "|---|---|"]
        lines += [f"| {key.removesuffix('_s')} | {value:.2f} |" for key, value in s["timings"].items()]
    return "\n".join(lines) + "\n"


def study_files(plot: bool = True) -> tuple[str, ...]:
    """The names of the files `write_study` writes: `FILES`, and with `plot` `FIGURES`."""
    return FILES + (FIGURES if plot else ())


def write_study(mc: MonteCarloResult, out_dir: Any, walls: Any = None, plot: bool = True,
                timings: Any = None) -> dict:
    """Write `episodes.npz` (per episode: its index, each plant parameter under its name (the
    tractor-trailer's `mu`, `kappa`), `x0`, `offset`, `success` and every metric; the common
    `noise_std`, `input_delay`, `dead_zone`; the tractor-trailer's tractor and trailer paths
    `paths: (K, T+1, 4)`, any other system's outputs `y: (K, T+1, n_y)`, as float32), with
    `plot`, for the tractor-trailer, `histograms.png`, `trajectories.png` and `metrics.png`,
    then `summary.md` and `summary.json` into `out_dir`. `timings` (the command's `Timings`, if
    given) is marked `writing` before the summary, whose `timings` it then gives (the wall
    time's parts, `wall_s` included). Returns the summary dict."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(mc)
    summary_json, summary_md, episodes = (out / name for name in FILES)
    t = mc.table
    tractor = "final_e_x0y0" in mc.metrics  # the runner's pose errors: a tractor-trailer's outputs
    outputs = {"paths": mc.y[:, :, [0, 1, 6, 7]]} if tractor else {"y": mc.y}
    save_npz(episodes, index=t.index, **t.params, x0=t.x0, offset=t.offset,
             noise_std=t.noise_std, input_delay=t.input_delay, dead_zone=t.dead_zone, success=mc.success,
             **{k: v.astype(np.float32) for k, v in outputs.items()},
             **{f"metric_{k}": v for k, v in mc.metrics.items()})
    if plot and tractor:
        histograms, trajectories, metrics = (out / name for name in FIGURES)
        save_figure(plot_histograms(mc), histograms)
        save_figure(plot_trajectories(mc, walls), trajectories)
        save_figure(plot_metrics(mc), metrics)
    if timings is not None:
        timings.mark("writing")
        summary["timings"] = timings.as_dict()
    write_text(summary_md, summary_markdown(summary) + "\n" + versions_markdown())
    write_json(summary_json, {**summary, "versions": versions()}, indent=2)
    return summary
