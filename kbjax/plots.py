"""Figures of the studies, written atomically as PNG.

Matplotlib (the `plot` extra) is imported only when a figure is drawn, and only its
object-oriented API is used (`Figure` + the Agg canvas, no `pyplot`), so drawing touches no
global backend state.
"""

import io

import numpy as np

from .closed_loop import wrap_angle
from .io import atomic_path
from .openloop import ERRORS


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 7), layout="constrained")
    return fig, fig.subplots(2, 2, sharex=True).ravel()


def save_figure(fig, path, dpi=120):
    """Write the matplotlib `Figure` `fig` to `path` as PNG, atomically; returns `path`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return path


def plot_error_propagation(per_step, dt, path, title="Open-loop prediction error propagation"):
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


def plot_order_sweep(sweep, dt, path, floor=None):
    """KBM error per step for each derivative order (solid) against its Taylor truncation bound
    (dashed), one panel per error, log scale. `sweep` from `kbjax.openloop.order_sweep`;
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


def draw_vehicle(ax, footprint, y, color, alpha=1.0, label=None):
    """Draw the tractor (solid) and trailer (dashed) bodies of `footprint` (`(5,)`,
    `Footprint.extents`) at the output `y: (8,)` to scale on `ax`; `label` names the pair."""
    from matplotlib.patches import Polygon

    from .planning import geometry

    tractor, trailer = geometry.rectangles(footprint, y)
    ax.add_patch(Polygon(tractor, closed=True, fill=False, edgecolor=color, lw=0.9, alpha=alpha,
                         label=None if label is None else f"{label} tractor body"))
    ax.add_patch(Polygon(trailer, closed=True, fill=False, edgecolor=color, lw=0.9, ls="--", alpha=alpha,
                         label=None if label is None else f"{label} trailer body"))


def plot_tracking(results, out_dir, walls=None, footprint=None, poses=7):
    """The tracking study's figures (paper Fig. 3-4), PNG files in `out_dir`.

    `results`: `{controller: ClosedLoopResult}` on one reference (`t: (T,)`, `y, y_ref: (T, 8)`,
    `u: (T-1, 2)`); `walls: (n, 4, 2)` polygons (m); `footprint: (5,)` (`Footprint.extents`).
    Writes `path.png` (walls, the reference and each controller's tractor and trailer axle
    paths, the first controller's vehicle drawn to scale at `poses` times, axes in m at equal
    scale), `errors.png` (position and heading errors over time), `inputs.png` (omega, a) and
    `cost_time.png` (mean MPC cost of the plans, realized cost, median solve time).
    """
    from pathlib import Path

    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    out = Path(out_dir)
    names = list(results)
    first = results[names[0]]

    points = np.concatenate([np.concatenate([r.y, r.y_ref])[:, cols] for r in results.values()
                             for cols in ([0, 1], [6, 7])])
    low, high = points.min(0) - 6.0, points.max(0) + 6.0  # room for the bodies around the axles
    width, height = high - low
    fig = Figure(figsize=(9, float(np.clip(8 * height / width + 1.6, 4, 10))), layout="constrained")
    ax = fig.subplots()
    for i, wall in enumerate([] if walls is None else walls):
        ax.add_patch(Polygon(wall, closed=True, facecolor="0.85", edgecolor="0.5",
                             label="walls" if i == 0 else None))
    ax.plot(first.y_ref[:, 0], first.y_ref[:, 1], "k--", lw=1.2, label="reference tractor axle")
    ax.plot(first.y_ref[:, 6], first.y_ref[:, 7], "k:", lw=1.2, label="reference trailer axle")
    for i, name in enumerate(names):
        y = results[name].y
        ax.plot(y[:, 0], y[:, 1], color=f"C{i}", lw=1, label=f"{name} tractor axle")
        ax.plot(y[:, 6], y[:, 7], color=f"C{i}", lw=1, ls="-.", label=f"{name} trailer axle")
    if footprint is not None:
        ks = np.linspace(0, len(first.y) - 1, poses).round().astype(int)
        for j, k in enumerate(ks):
            draw_vehicle(ax, footprint, first.y[k], "C0", alpha=0.35 + 0.65 * j / max(poses - 1, 1),
                         label=names[0] if j == len(ks) - 1 else None)
            ax.annotate(f"{first.t[k]:.0f} s", first.y[k, :2], fontsize=7, color="C0",
                        xytext=(3, 3), textcoords="offset points")
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)")
    fig.suptitle(f"Closed-loop paths ({names[0]}'s vehicle drawn to scale, at {poses} times)")
    fig.legend(loc="outside lower center", ncol=4, fontsize=7)
    save_figure(fig, out / "path.png")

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
            ax.plot(r.t, s, lw=0.9, label=name)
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
        axes[0].step(r.t[:-1], r.u[:, 0], where="post", lw=0.8, label=name)
        axes[1].step(r.t[:-1], r.u[:, 1], where="post", lw=0.8, label=name)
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
    fig = Figure(figsize=(3.7 * len(panels), 3.5), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    x = np.arange(len(names))
    for ax, (key, label) in zip(axes, panels):
        ax.bar(x, [results[n].metrics[key] for n in names], color=[f"C{i}" for i in range(len(names))])
        ax.set_xticks(x, names, rotation=20, fontsize=8)
        ax.set_ylabel(label)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("Cost (eq. 14, dimensionless) and solve time per controller")
    save_figure(fig, out / "cost_time.png")
