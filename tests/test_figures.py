"""Figures: the vehicle drawn to scale, labelled axes with units and legends, no pyplot state."""

import dataclasses
import math

import numpy as np
import pytest
from helpers import X0, planner_like_reference

pytest.importorskip("matplotlib")

from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from kbjax.closed_loop import ClosedLoopResult  # noqa: E402
from kbjax.planning import Footprint  # noqa: E402
from kbjax.studies.figures import (  # noqa: E402
    bar_chart,
    draw_vehicle,
    plot_paths,
    plot_reference,
    plot_tracking,
    spread_poses,
)

CONTROLLERS = ("K-BMPC", "NMPC", "LMPC", "oracle NMPC")


def test_draw_vehicle_to_scale(tractor):
    # Table I lengths with the footprint's overhangs: tractor 5.6 m x 2.5 m from 1 m behind its
    # rear axle, trailer 6.5 m x 2.5 m from 1.5 m behind its axle.
    y = np.array([3.0, -2.0, 0.7, 0.2, 0.0, 0.5, 0.0, 0.0])
    y[6:] = y[:2] - tractor.lH * np.array([math.cos(y[2]), math.sin(y[2])]) \
        - tractor.l1 * np.array([math.cos(y[3]), math.sin(y[3])])
    fig = Figure()
    ax = fig.subplots()
    draw_vehicle(ax, Footprint().extents(tractor), y, "C0", label="car")
    tractor_body, trailer_body = (np.asarray(p.get_xy())[:4] for p in ax.patches)
    for body, (length, width), heading, axle, rear in ((tractor_body, (5.6, 2.5), y[2], y[:2], 1.0),
                                                       (trailer_body, (6.5, 2.5), y[3], y[6:], 1.5)):
        sides = np.linalg.norm(np.diff(body, axis=0, append=body[:1]), axis=1)
        np.testing.assert_allclose(sides, [length, width, length, width], atol=1e-12)
        along = np.array([math.cos(heading), math.sin(heading)])
        np.testing.assert_allclose((body - axle) @ along, [-rear, length - rear, length - rear, -rear], atol=1e-12)
    assert [p.get_label() for p in ax.patches] == ["car tractor body", "car trailer body"]


def test_reference_figure(tractor):
    import matplotlib.pyplot as plt

    ref = planner_like_reference(tractor, X0, 4)
    ref = dataclasses.replace(ref, walls=np.array([[[-5.0, -5], [5, -5], [5, -4], [-5, -4]]]))
    before = plt.get_fignums()
    fig = plot_reference(ref, poses=3)
    assert isinstance(fig, Figure) and plt.get_fignums() == before  # no pyplot figure left open
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)") and ax.get_aspect() == 1.0
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert set(labels) == {"walls", "tractor rear axle", "trailer axle", "tractor body", "trailer body"}
    bodies = [np.asarray(p.get_xy()) for p in ax.patches if isinstance(p, Polygon)][1:]
    assert 2 <= len(bodies) <= 2 * 3 and len(bodies) == 2 * len(ax.texts)
    assert_apart(bodies[0::2], bodies[1::2])


def assert_apart(tractors, trailers):
    """No two poses' bodies (`(k, 2)` polygons, one tractor and one trailer each) overlap."""
    from matplotlib.path import Path

    poses = list(zip(tractors, trailers, strict=True))
    for i, a in enumerate(poses):
        for b in poses[:i]:
            assert not any(Path(p).intersects_path(Path(q), filled=True) for p in a for q in b)


def straight_results(tractor, speed=1.0, seconds=40.0, dt=0.05):
    """`{controller: ClosedLoopResult}` driving straight along x at `speed` m/s, the reference
    exactly and NMPC, LMPC coinciding (as they do when they agree to the printed digits)."""
    t = np.arange(round(seconds / dt) + 1) * dt
    y = np.zeros((len(t), 8))
    y[:, 0], y[:, 5] = speed * t, speed
    y[:, 6] = y[:, 0] - tractor.lH - tractor.l1
    n = len(t) - 1
    offsets = {"K-BMPC": 0.02, "NMPC": 0.05, "LMPC": 0.05, "oracle NMPC": 0.0}
    rng = np.random.default_rng(0)
    return {name: ClosedLoopResult(t, np.zeros((len(t), 6)), y + [0, offsets[name], 0, 0, 0, 0, 0, offsets[name]],
                                   np.zeros((n, 2)), y, 1 + rng.random(n), 2 + rng.random(n), np.ones(n, int),
                                   np.zeros(n, int), {}, name, {"mean_cost": 1.0, "e_x0y0": offsets[name]})
            for name in CONTROLLERS}


def test_path_figure_is_readable(tractor):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    results = straight_results(tractor)
    walls = np.array([[[-20.0, -4], [40, -4], [40, -3], [-20, -3]]])
    fig = plot_paths(results, walls=walls, footprint=Footprint().extents(tractor), poses=6)
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == len(CONTROLLERS) and len(fig.legends) == 1
    legend = fig.legends[0].get_window_extent(renderer)
    colors = []
    for ax, name in zip(axes, CONTROLLERS, strict=True):
        # One legend, outside every panel, its tick labels and its axis labels.
        assert not legend.overlaps(ax.get_tightbbox(renderer)), name
        assert ax.get_title().startswith(name)
        (line,) = [line for line in ax.get_lines() if line.get_label() == f"{name} tractor axle"]
        np.testing.assert_allclose(line.get_xydata(), results[name].y[:, :2])
        colors.append(line.get_color())
        # The vehicle at a few labelled times: bodies apart, labels apart.
        bodies = [np.asarray(p.get_xy()) for p in ax.patches if isinstance(p, Polygon)][len(walls):]
        assert len(bodies) == 2 * len(ax.texts) and 3 <= len(ax.texts) <= 6
        assert_apart(bodies[0::2], bodies[1::2])
        boxes = [text.get_window_extent(renderer) for text in ax.texts]
        assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[:i])
        assert ax.texts[-1].get_text() == "40 s"
    assert len(set(colors)) == len(CONTROLLERS)


def test_spread_poses(tractor):
    extents = Footprint().extents(tractor)
    y = straight_results(tractor)["oracle NMPC"].y  # 40 m in 40 s; the vehicle is 13.6 m long
    ks = spread_poses(extents, y, 10)
    assert ks[-1] == len(y) - 1 and ks == sorted(set(ks)) and len(ks) == 3
    assert np.all(np.diff(y[ks, 0]) > extents[1] - extents[2] + tractor.lH + tractor.l1)
    assert spread_poses(extents, y[:5], 4) == [4]  # a vehicle that hardly moves: once


def test_bar_chart_error_bars():
    fig = Figure()
    ax = fig.subplots()
    bar_chart(ax, ["a", "b"], [1.0, 2.0], spread=[[0.5, 1.0], [1.5, 4.0]])
    from matplotlib.container import ErrorbarContainer

    (errorbar,) = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    segments = errorbar.lines[2][0].get_segments()
    np.testing.assert_allclose([s[:, 1] for s in segments], [[0.5, 1.5], [1.0, 4.0]])


def test_tracking_figures(tractor, tmp_path):
    ref = planner_like_reference(tractor, X0, 2)
    n = len(ref.t) - 1
    results = {name: ClosedLoopResult(ref.t, ref.x, ref.y + 0.01 * i, ref.u, ref.y, np.ones(n), np.ones(n),
                                      np.ones(n, int), np.zeros(n, int), {}, name,
                                      {"mean_cost": 1.0, "realized_cost": 0.5, "solve_ms_median": 2.0})
               for i, name in enumerate(("K-BMPC", "NMPC"))}
    plot_tracking(results, tmp_path, walls=ref.walls, footprint=ref.footprint)
    for name in ("path", "errors", "inputs", "cost_time"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_montecarlo_metrics_show_the_spread():
    from types import SimpleNamespace

    from matplotlib.container import ErrorbarContainer

    from kbjax.studies.figures import plot_metrics

    rng = np.random.default_rng(1)
    keys = ("e_x0y0", "e_x1y1", "final_e_x0y0", "final_e_x1y1", "e_th0", "e_th1", "final_e_th0", "final_e_th1")
    metrics = {k: rng.gamma(2.0, 0.01 * (i + 1), size=50) for i, k in enumerate(keys)}
    fig = plot_metrics(SimpleNamespace(metrics=metrics, success=np.ones(50, bool), info={"controller": "kbmpc"}))
    for ax, group in zip(fig.axes, (keys[:4], keys[4:]), strict=True):
        assert [t.get_text() for t in ax.get_xticklabels()] == list(group)
        np.testing.assert_allclose([b.get_height() for b in ax.patches], [np.mean(metrics[k]) for k in group])
        (bars,) = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
        ends = [s[:, 1] for s in bars.lines[2][0].get_segments()]
        np.testing.assert_allclose(ends, [np.percentile(metrics[k], [5, 95]) for k in group])
