"""Figures of the studies, written atomically as PNG.

Matplotlib (the `plot` extra) is imported only when a figure is drawn, and only its
object-oriented API is used (`Figure` + the Agg canvas, no `pyplot`), so drawing touches no
global backend state.
"""

import io

import numpy as np

from .io import atomic_path
from .openloop import ERRORS


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 7), layout="constrained")
    return fig, fig.subplots(2, 2, sharex=True).ravel()


def _save(fig, path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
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
    return _save(fig, path)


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
    return _save(fig, path)


def plot_tracking(results, out_dir, walls=None, footprint=None, poses=6):
    """The tracking study's figures (paper Fig. 3-4) in `out_dir`: `path.png` (walls, reference,
    each controller's tractor and trailer paths, and the K-BMPC vehicle drawn to scale at `poses`
    times when `footprint` is given), `errors.png` (position and heading errors over time),
    `inputs.png`, `cost_time.png` (mean planned and realized cost, median solve time)."""
    from pathlib import Path

    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    out = Path(out_dir)
    names = list(results)
    first = results[names[0]]

    fig = Figure(figsize=(9, 7), layout="constrained")
    ax = fig.subplots()
    for wall in [] if walls is None else walls:
        ax.add_patch(Polygon(wall, closed=True, facecolor="0.8", edgecolor="0.5"))
    ax.plot(first.y_ref[:, 0], first.y_ref[:, 1], "k--", lw=1, label="reference tractor")
    ax.plot(first.y_ref[:, 6], first.y_ref[:, 7], "k:", lw=1, label="reference trailer")
    for i, name in enumerate(names):
        y = results[name].y
        ax.plot(y[:, 0], y[:, 1], color=f"C{i}", lw=1, label=f"{name} tractor")
        ax.plot(y[:, 6], y[:, 7], color=f"C{i}", lw=1, ls="-.", label=f"{name} trailer")
    if footprint is not None:
        from .planning import geometry

        y = first.y
        for k in np.linspace(0, len(y) - 1, poses).round().astype(int):
            for body in geometry.rectangles(footprint, y[k]):
                ax.add_patch(Polygon(body, closed=True, fill=False, edgecolor="C0", lw=0.7))
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)", title="Closed-loop paths (vehicle drawn to scale: " + names[0] + ")")
    ax.legend(fontsize=7)
    _save(fig, out / "path.png")

    fig = Figure(figsize=(8, 9), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    labels = ["tractor position error (m)", "trailer position error (m)", "|theta0 error| (rad)",
              "|theta1 error| (rad)"]
    for name in names:
        r = results[name]
        e = r.y - r.y_ref
        wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
        series = [np.hypot(e[:, 0], e[:, 1]), np.hypot(e[:, 6], e[:, 7]), np.abs(wrap(e[:, 2])),
                  np.abs(wrap(e[:, 3]))]
        for ax, s in zip(axes, series):
            ax.plot(r.t, s, lw=0.9, label=name)
    for ax, label in zip(axes, labels):
        ax.set_ylabel(label, fontsize=8)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t (s)")
    _save(fig, out / "errors.png")

    fig = Figure(figsize=(8, 5), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    for name in names:
        r = results[name]
        axes[0].step(r.t[:-1], r.u[:, 0], where="post", lw=0.8, label=name)
        axes[1].step(r.t[:-1], r.u[:, 1], where="post", lw=0.8, label=name)
    axes[0].set_ylabel("omega (rad/s)")
    axes[1].set_ylabel("a (m/s^2)")
    axes[1].set_xlabel("t (s)")
    axes[0].legend(fontsize=7)
    _save(fig, out / "inputs.png")

    fig = Figure(figsize=(11, 3.5), layout="constrained")
    axes = fig.subplots(1, 3)
    x = np.arange(len(names))
    for ax, key, label in zip(axes, ("mean_cost", "realized_cost", "solve_ms_median"),
                              ("mean MPC cost (plans)", "realized cost", "median solve time (ms)")):
        ax.bar(x, [results[n].metrics[key] for n in names], color=[f"C{i}" for i in range(len(names))])
        ax.set_xticks(x, names, rotation=20, fontsize=8)
        ax.set_ylabel(label)
    _save(fig, out / "cost_time.png")
