"""Every figure of kbjax: the studies' (Fig. 2-4, the order sweep), a closed-loop run's, a
reference's; PNG files are written atomically (`save_figure`).

Matplotlib (the `plot` extra) is imported only when a figure is drawn, and only its
object-oriented API is used (`Figure` + the Agg canvas, no `pyplot`), so drawing touches no
global backend state. `spread_poses` picks the times at which a vehicle is drawn so that no two
drawings overlap; `draw_pose` draws one, labelled with its time.
"""

import io
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from jax.typing import ArrayLike

from kbjax.closed_loop import ClosedLoopResult, wrap_angle
from kbjax.evaluation import ERRORS
from kbjax.io import atomic_path
from kbjax.planning import geometry

if TYPE_CHECKING:
    from kbjax.montecarlo import MonteCarloResult
    from kbjax.planning import Reference

__all__ = ["LINE_STYLES", "bar_chart", "draw_pose", "draw_vehicle", "line_style", "plot_closed_loop",
           "plot_error_propagation", "plot_histograms", "plot_metrics", "plot_order_sweep", "plot_paths",
           "plot_reference", "plot_tracking", "plot_trajectories", "save_figure", "spread_poses"]


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 7), layout="constrained")
    return fig, fig.subplots(2, 2, sharex=True).ravel()


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 120) -> str | os.PathLike:
    """Write the matplotlib `Figure` `fig` to `path` as PNG, atomically; returns `path`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return path


def plot_error_propagation(per_step: Mapping[str, Mapping[str, np.ndarray]], dt: float, path: str | os.PathLike,
                           title: str = "Open-loop prediction error propagation") -> str | os.PathLike:
    """Fig. 2: mean error at each step of each model, one panel per error, log scale.

    `per_step`: `{model: {key: (S,)}}` in 1e-4 units (`OpenLoopResult.per_step`); `dt` in s.
    """
    fig, axes = _figure()
    for ax, (key, _, label, unit) in zip(axes, ERRORS):
        for model, errs in per_step.items():
            e = np.asarray(errs[key])
            style = "--" if model == "calibrated nominal" else "-"
            ax.semilogy(dt * np.arange(1, len(e) + 1), e, style, marker=".", label=model)
        ax.set_title(f"{label} {key}")
        ax.set_ylabel(f"mean error (1e-4 {unit})")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("prediction time (s)")
    axes[0].legend()
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_order_sweep(sweep: Mapping[str, Any], dt: float, path: str | os.PathLike,
                     floor: Mapping[str, np.ndarray] | None = None) -> str | os.PathLike:
    """KBM error per step for each derivative order (solid) against its Taylor truncation bound
    (dashed), one panel per error, log scale. `sweep` from `kbjax.studies.openloop.order_sweep`;
    `floor`: `{key: (S,)}`, the calibrated nominal model's errors, drawn in black."""
    fig, axes = _figure()
    for ax, (key, _, label, unit) in zip(axes, ERRORS):
        for i, (rho, r) in enumerate(sweep["orders"].items()):
            e = np.asarray(r["per_step"][key])
            t = dt * np.arange(1, len(e) + 1)
            ax.semilogy(t, e, "-", marker=".", color=f"C{i}", label=f"KBM rho = {rho}")
            ax.semilogy(t, r["bound_per_step"]["taylor"][key], "--", color=f"C{i}",
                        label=f"Taylor bound rho = {rho}")
        if floor is not None:
            ax.semilogy(t, floor[key], "k:", label="calibrated nominal")
        ax.set_title(f"{label} {key}")
        ax.set_ylabel(f"mean error (1e-4 {unit})")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("prediction time (s)")
    axes[0].legend(fontsize="small", ncol=2)
    fig.suptitle("KBM error vs derivative order, and the truncation bound of section III-C")
    return save_figure(fig, path)


def draw_vehicle(ax: Any, footprint: ArrayLike, y: ArrayLike, color: str, alpha: float = 1.0, label: str | None = None
                 ) -> None:
    """Draw the tractor (solid) and trailer (dashed) bodies of `footprint` (`(5,)`,
    `Footprint.extents`) at the output `y: (8,)` to scale on `ax`; `label` names the pair."""
    labels = (None, None) if label is None else (f"{label} tractor body", f"{label} trailer body")
    draw_pose(ax, footprint, y, None, color, alpha, labels)


# Controller `i`'s line style and width in figures where all share one axes: later ones drawn
# thinner and dashed on top, so a controller that coincides with another stays visible.
LINE_STYLES = (("-", 2.4), ("--", 1.7), ("-.", 1.3), (":", 1.3), ("-", 0.8), ("--", 0.8))


def line_style(i: int) -> dict[str, Any]:
    """`{color, ls, lw}` of the `i`-th controller (`LINE_STYLES`, colors C0, C1, ...)."""
    ls, lw = LINE_STYLES[i % len(LINE_STYLES)]
    return {"color": f"C{i}", "ls": ls, "lw": lw}


def plot_paths(results: Mapping[str, ClosedLoopResult], walls: ArrayLike | None = None,
               footprint: ArrayLike | None = None, poses: int = 5) -> Any:
    """`path.png`'s `Figure`: one panel per controller of `results` (`{name: ClosedLoopResult}`,
    `y, y_ref: (T, 8)`), sharing the axes (m, equal scale): the walls (`(n, 4, 2)`), the
    reference's and the controller's tractor and trailer axle paths, and, with `footprint`
    (`(5,)`), the controller's vehicle to scale at up to `poses` labelled times at which the
    reference's bodies do not overlap (`spread_poses`; the same times in every panel). One
    legend, below the panels."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    names = list(results)
    first = results[names[0]]
    ref = first.y_ref
    points = np.concatenate([np.concatenate([r.y, r.y_ref])[:, cols] for r in results.values()
                             for cols in ([0, 1], [6, 7])])
    low, high = points.min(0) - 6.0, points.max(0) + 6.0  # room for the bodies around the axles
    width, height = high - low
    ncols = 1 if len(names) == 1 else 2
    nrows = -(-len(names) // ncols)
    axes_w = 11.0 / ncols - 0.8  # inches of a panel's axes, less its tick labels
    fig = Figure(figsize=(11, float(np.clip(nrows * (axes_w * height / width + 0.55) + 1.3, 4, 12))),
                 layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False).ravel()
    ks = spread_poses(footprint, ref, poses) if footprint is not None else []
    for i, (ax, name) in enumerate(zip(axes, names)):
        r, color = results[name], f"C{i}"
        for wall in [] if walls is None else walls:
            ax.add_patch(Polygon(wall, closed=True, facecolor="0.85", edgecolor="0.5"))
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0)
        ax.plot(ref[:, 6], ref[:, 7], "k:", lw=1.0)
        ax.plot(r.y[:, 0], r.y[:, 1], color=color, lw=1.4, label=f"{name} tractor axle")
        ax.plot(r.y[:, 6], r.y[:, 7], color=color, lw=1.4, ls="-.", label=f"{name} trailer axle")
        for j, k in enumerate(ks):
            draw_pose(ax, footprint, r.y[k], r.t[k], color, alpha=0.4 + 0.6 * j / max(len(ks) - 1, 1))
        m = r.metrics
        errors = ", ".join(f"{key} {m[key]:.4f} m" for key in ("e_x0y0", "e_x1y1") if key in m)
        ax.set_title(f"{name}" + (f": mean {errors}" if errors else ""), fontsize=9, color=color)
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.2)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    for ax in axes[-ncols:]:
        ax.set_xlabel("x (m)")
    for ax in axes[::ncols]:
        ax.set_ylabel("y (m)")
    handles = [Line2D([], [], color="k", ls="--", lw=1.0, label="reference tractor axle"),
               Line2D([], [], color="k", ls=":", lw=1.0, label="reference trailer axle"),
               Line2D([], [], color="0.3", lw=1.4, label="tractor axle (panel color)"),
               Line2D([], [], color="0.3", lw=1.4, ls="-.", label="trailer axle")]
    if walls is not None and len(walls):
        handles.insert(0, Patch(facecolor="0.85", edgecolor="0.5", label="walls"))
    if len(ks):
        handles += [Patch(fill=False, edgecolor="0.3", label="tractor body"),
                    Patch(fill=False, edgecolor="0.3", ls="--", label="trailer body")]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8)
    fig.suptitle("Closed-loop paths" + (", vehicle drawn to scale at the labelled times (s)" if len(ks) else ""))
    return fig


def plot_tracking(results: Mapping[str, ClosedLoopResult], out_dir: str | os.PathLike, walls: ArrayLike | None = None,
                  footprint: ArrayLike | None = None, poses: int = 5) -> None:
    """The tracking study's figures (paper Fig. 3-4), PNG files in `out_dir`.

    `results`: `{controller: ClosedLoopResult}` on one reference (`t: (T,)`, `y, y_ref: (T, 8)`,
    `u: (T-1, 2)`); `walls: (n, 4, 2)` polygons (m); `footprint: (5,)` (`Footprint.extents`).
    Writes `path.png` (`plot_paths`), `errors.png` (position and heading errors over time),
    `inputs.png` (omega, a), each controller in its own `line_style`, and `cost_time.png` (mean
    MPC cost of the plans, realized cost, median solve time with error bars from p5 to p95 of the steps).
    """
    from pathlib import Path

    from matplotlib.figure import Figure

    out = Path(out_dir)
    names = list(results)
    save_figure(plot_paths(results, walls, footprint, poses), out / "path.png")

    fig = Figure(figsize=(8, 9), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    labels = ["tractor position\nerror (m)", "trailer position\nerror (m)", "|theta0 error|\n(rad)",
              "|theta1 error|\n(rad)"]
    for name in names:
        r = results[name]
        e = r.y - r.y_ref
        series = [np.hypot(e[:, 0], e[:, 1]), np.hypot(e[:, 6], e[:, 7]), np.abs(wrap_angle(e[:, 2])),
                  np.abs(wrap_angle(e[:, 3]))]
        for ax, s in zip(axes, series):
            ax.plot(r.t, s, label=name, **line_style(names.index(name)))
    for ax, label in zip(axes, labels):
        ax.set_ylabel(label, fontsize=9)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, ncol=len(names))
    axes[0].set_title("Tracking errors against the reference")
    axes[-1].set_xlabel("t (s)")
    save_figure(fig, out / "errors.png")

    fig = Figure(figsize=(8, 5), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    for name in names:
        r = results[name]
        for ax, u in zip(axes, r.u.T):
            ax.step(r.t[:-1], u, where="post", label=name, **line_style(names.index(name)))
    axes[0].set_ylabel("steering rate omega (rad/s)", fontsize=9)
    axes[1].set_ylabel("acceleration a (m/s^2)", fontsize=9)
    axes[1].set_xlabel("t (s)")
    axes[0].set_title("Applied inputs")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, ncol=len(names))
    save_figure(fig, out / "inputs.png")

    panels = [("mean_cost", "mean MPC cost of the plans"), ("plan_true_cost", "plans' cost on the plant"),
              ("realized_cost", "realized cost on the plant"), ("solve_ms_median", "median solve time (ms)")]
    panels = [(k, label) for k, label in panels if all(k in results[n].metrics for n in names)]
    fig = Figure(figsize=(3.7 * len(panels), 3.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    for ax, (key, label) in zip(axes, panels):
        spread = None
        if key == "solve_ms_median":
            spread = np.array([np.percentile(results[n].solve_ms, [5, 95]) for n in names]).T
            label += ",\nbars p5-p95 of the steps"
        bar_chart(ax, names, [results[n].metrics[key] for n in names], spread)
        ax.set_ylabel(label, fontsize=9)
    fig.suptitle("Cost (eq. 14, dimensionless) and solve time per controller")
    save_figure(fig, out / "cost_time.png")


def bar_chart(ax: Any, names: Sequence[str], values: ArrayLike, spread: ArrayLike | None = None) -> None:
    """Bars of `values` (one per name, colors C0, C1, ...) on `ax`, with error bars from
    `spread[0]` to `spread[1]` (`(2, len(names))`, e.g. p5 and p95) if given."""
    x = np.arange(len(names))
    yerr = None
    if spread is not None:
        low, high = np.asarray(spread, np.float64)
        yerr = np.clip(np.stack([np.asarray(values) - low, high - np.asarray(values)]), 0.0, None)
    ax.bar(x, values, color=[f"C{i}" for i in range(len(names))], yerr=yerr, capsize=4,
           error_kw={"elinewidth": 1.0, "ecolor": "0.2"})
    ax.set_xticks(x, names, rotation=20, fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)


# --- references and single closed-loop runs ---------------------------------------------------


def _overlap(a, b):
    """Whether the polygons `a`, `b` (`(k, 2)`) intersect or one holds the other."""
    from matplotlib.path import Path

    return Path(a, closed=False).intersects_path(Path(b, closed=False), filled=True)


def spread_poses(extents: ArrayLike, y: ArrayLike, count: int, candidates: ArrayLike | None = None) -> list[int]:
    """Sorted indices of at most `count` samples of `y: (T, 8)` whose tractor and trailer bodies
    (`extents`, `Footprint.extents`) overlap nowhere. The last sample comes first, then, of the
    `candidates` (default `3 * count` evenly spaced samples), the one farthest in time from those
    taken whose bodies touch none of theirs, and so on."""
    T = len(y)
    if candidates is None:
        candidates = np.linspace(0, T - 1, 3 * count)
    remaining = sorted(set(np.asarray(candidates).round().astype(int).tolist()) | {T - 1})
    bodies = {k: geometry.rectangles(extents, y[k]) for k in remaining}
    kept = [T - 1]
    while len(kept) < count:
        free = [k for k in remaining if k not in kept
                and not any(_overlap(a, b) for j in kept for a in bodies[k] for b in bodies[j])]
        if not free:
            break
        kept.append(max(free, key=lambda k: min(abs(k - j) for j in kept)))
    return sorted(kept)


def draw_pose(ax: Any, extents: ArrayLike, y: ArrayLike, t: float | None, color: str, alpha: float = 1.0,
              labels: tuple[str | None, str | None] = (None, None)) -> Any:
    """Draw the tractor (solid) and trailer (dashed) bodies of `extents` at the output `y: (8,)`
    on `ax`, to scale, and, unless `t` is None, write the time `t` (s) at the tractor body's
    centre; `labels` are the legend labels of the two bodies. Returns the time's `Text` (or None)."""
    from matplotlib.patches import Polygon

    tractor, trailer = geometry.rectangles(extents, y)
    ax.add_patch(Polygon(tractor, closed=True, fill=False, edgecolor=color, lw=0.9, alpha=alpha, label=labels[0]))
    ax.add_patch(Polygon(trailer, closed=True, fill=False, edgecolor=color, lw=0.9, ls="--", alpha=alpha,
                         label=labels[1]))
    if t is None:
        return None
    text = ax.text(*tractor.mean(0), f"{t:.0f} s", fontsize=7, color=color, ha="center", va="center",
                   bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.0})
    text.set_in_layout(False)
    return text


def plot_reference(ref: "Reference", poses: int = 8) -> Any:
    """A matplotlib `Figure` of `ref` (a `Reference`: `t (T,)`, `y (T, 8)`, `walls (n, 4, 2)`,
    `footprint (5,)`): the walls, the tractor's and the trailer's axle paths, and both bodies
    drawn to scale at up to `poses` times that do not overlap (`spread_poses`); axes in m, equal
    aspect. Built without pyplot, so it touches no global figure state; save it with
    `fig.savefig` or `save_figure`."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    fig = Figure(figsize=(8, 6), layout="constrained")
    ax = fig.subplots()
    for i, wall in enumerate(ref.walls):
        ax.add_patch(Polygon(wall, closed=True, facecolor="0.75", edgecolor="0.4", label="walls" if i == 0 else None))
    ax.plot(ref.y[:, 0], ref.y[:, 1], color="C0", lw=1.2, label="tractor rear axle")
    ax.plot(ref.y[:, 6], ref.y[:, 7], color="C3", lw=1.2, label="trailer axle")
    ks = spread_poses(ref.footprint, ref.y, poses)
    for i, k in enumerate(ks):
        draw_pose(ax, ref.footprint, ref.y[k], ref.t[k], "C0", alpha=0.35 + 0.65 * i / max(len(ks) - 1, 1),
                  labels=("tractor body", "trailer body") if k == ks[-1] else (None, None))
    points = np.concatenate([ref.y[:, [0, 1]], ref.y[:, [6, 7]]])
    low, high = points.min(0) - 6.0, points.max(0) + 6.0
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    r = ref.report
    ax.set_title(f"{ref.scenario}: {ref.t[-1]:.0f} s, defect at {ref.dt} s: "
                 f"max {r['defect_max']:.2g}, mean {r['defect_mean']:.2g}", fontsize=9)
    fig.legend(loc="outside lower center", ncol=5, fontsize=8)
    return fig


def plot_closed_loop(result: ClosedLoopResult, walls: ArrayLike | None = None) -> Any:
    """A matplotlib `Figure` of a tractor-trailer `ClosedLoopResult`: the tractor and trailer
    paths against the reference (and `walls: (n, k, 2)` polygons, if given), the position and
    heading errors, the inputs, and the per-step cost and solve time. Built without pyplot, so it
    touches no global figure state."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    r, y, ref = result, result.y, result.y_ref
    fig = Figure(figsize=(11, 8), layout="constrained")
    axes = fig.subplots(2, 2)
    ax = axes[0, 0]
    for wall in [] if walls is None else walls:
        ax.add_patch(Polygon(wall, closed=True, facecolor="0.8", edgecolor="0.5"))
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax.plot(ref[:, 6], ref[:, 7], "k:", lw=1)
    ax.plot(y[:, 0], y[:, 1], color="C0", label="tractor")
    ax.plot(y[:, 6], y[:, 7], color="C3", label="trailer")
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{r.controller}: path")
    ax.legend(fontsize=8)
    err = y - ref
    ax = axes[0, 1]
    ax.plot(r.t, np.hypot(err[:, 0], err[:, 1]), label="tractor position (m)")
    ax.plot(r.t, np.hypot(err[:, 6], err[:, 7]), label="trailer position (m)")
    ax.plot(r.t, np.abs(wrap_angle(err[:, 2])), label="theta0 (rad)")
    ax.plot(r.t, np.abs(wrap_angle(err[:, 3])), label="theta1 (rad)")
    ax.set(xlabel="t (s)", title="tracking errors")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    ax.step(r.t[:-1], r.u[:, 0], where="post", label="omega (rad/s)")
    ax.step(r.t[:-1], r.u[:, 1], where="post", label="a (m/s^2)")
    ax.set(xlabel="t (s)", title="inputs")
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    ax.plot(r.t[:-1], r.cost, color="C0")
    ax.set(xlabel="t (s)", ylabel="MPC cost", title="cost and solve time",
           yscale="log" if np.all(r.cost > 0) else "linear")
    twin = ax.twinx()
    twin.plot(r.t[:-1], r.solve_ms, color="C1", lw=0.6)
    twin.set_ylabel("solve time (ms)", color="C1")
    m = r.metrics
    fig.suptitle(f"{r.controller}, plant {r.params}: e_x0y0 {m.get('e_x0y0', np.nan):.3f} m, "
                 f"e_x1y1 {m.get('e_x1y1', np.nan):.3f} m, solve {m['solve_ms_median']:.2f} ms median",
                 fontsize=9)
    return fig


# --- a Monte Carlo run ---------------------------------------------------------------------------


def plot_histograms(mc: "MonteCarloResult") -> Any:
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


def plot_metrics(mc: "MonteCarloResult") -> Any:
    """A `Figure`: bar charts of the mean and final position (m) and heading (rad) errors over
    the episodes, each bar the mean with an error bar from p5 to p95 of the episodes."""
    from matplotlib.figure import Figure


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


def plot_trajectories(mc: "MonteCarloResult", walls: Any = None, max_paths: int = 200) -> Any:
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
