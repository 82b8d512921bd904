"""A to-scale top view of a reference: walls, paths, and the footprints at a few times.

`spread_poses` picks the times at which a vehicle is drawn so that no two drawings overlap;
`draw_pose` draws one, labelled with its time. `kbjax.plots` uses both for the closed-loop paths.
"""

import numpy as np

from . import geometry


def _overlap(a, b):
    """Whether the polygons `a`, `b` (`(k, 2)`) intersect or one holds the other."""
    from matplotlib.path import Path

    return Path(a, closed=False).intersects_path(Path(b, closed=False), filled=True)


def spread_poses(extents, y, count, candidates=None):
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


def draw_pose(ax, extents, y, t, color, alpha=1.0, labels=(None, None)):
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


def plot_reference(ref, poses=8):
    """A matplotlib `Figure` of `ref` (a `Reference`: `t (T,)`, `y (T, 8)`, `walls (n, 4, 2)`,
    `footprint (5,)`): the walls, the tractor's and the trailer's axle paths, and both bodies
    drawn to scale at up to `poses` times that do not overlap (`spread_poses`); axes in m, equal
    aspect. Built without pyplot, so it touches no global figure state; save it with
    `fig.savefig` or `kbjax.plots.save_figure`."""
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
