"""A to-scale top view of a reference: walls, paths, and the footprints at a few times."""

import numpy as np

from . import geometry


def plot_reference(ref, poses=8):
    """A matplotlib `Figure` of `ref` (a `Reference`: `t (T,)`, `y (T, 8)`, `walls (n, 4, 2)`,
    `footprint (5,)`): the walls, the tractor's and the trailer's axle paths, and both bodies
    drawn to scale at `poses` evenly spaced times; axes in m, equal aspect. Built without
    pyplot, so it touches no global figure state; save it with `fig.savefig` or
    `kbjax.plots.save_figure`."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    fig = Figure(figsize=(8, 6), layout="constrained")
    ax = fig.subplots()
    for i, wall in enumerate(ref.walls):
        ax.add_patch(Polygon(wall, closed=True, facecolor="0.75", edgecolor="0.4", label="walls" if i == 0 else None))
    ax.plot(ref.y[:, 0], ref.y[:, 1], color="C0", lw=1.2, label="tractor rear axle")
    ax.plot(ref.y[:, 6], ref.y[:, 7], color="C3", lw=1.2, label="trailer axle")
    for i, k in enumerate(np.linspace(0, len(ref.t) - 1, poses).round().astype(int)):
        last = i == poses - 1
        for body, color, name in zip(geometry.rectangles(ref.footprint, ref.y[k]), ("C0", "C3"),
                                     ("tractor body", "trailer body"), strict=True):
            ax.add_patch(Polygon(body, closed=True, fill=False, edgecolor=color, lw=0.8,
                                 alpha=0.35 + 0.65 * i / max(poses - 1, 1), label=name if last else None))
        y = ref.y[k]
        ax.annotate(f"{ref.t[k]:.0f} s", (y[0], y[1]), fontsize=7, color="C0")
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
    ax.legend(loc="best", fontsize=8)
    return fig
