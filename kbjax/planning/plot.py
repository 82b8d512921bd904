"""A to-scale top view of a reference: walls, paths, and the footprints at a few times."""

import numpy as np

from . import geometry


def plot_reference(ref, poses=8):
    """A matplotlib figure of `ref` (a `Reference`): the walls, the tractor's and the trailer's
    axle paths, and both footprints at `poses` evenly spaced times; axes in m, equal aspect."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(8, 6), layout="constrained")
    for wall in ref.walls:
        ax.add_patch(Polygon(wall, closed=True, facecolor="0.75", edgecolor="0.4"))
    ax.plot(ref.y[:, 0], ref.y[:, 1], color="C0", lw=1.2, label="tractor rear axle")
    ax.plot(ref.y[:, 6], ref.y[:, 7], color="C3", lw=1.2, label="trailer axle")
    for i, k in enumerate(np.linspace(0, len(ref.t) - 1, poses).round().astype(int)):
        for body, color in zip(geometry.rectangles(ref.footprint, ref.y[k]), ("C0", "C3"),
                               strict=True):
            ax.add_patch(Polygon(body, closed=True, fill=False, edgecolor=color, lw=0.8,
                                 alpha=0.35 + 0.65 * i / max(poses - 1, 1)))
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
