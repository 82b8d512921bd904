"""Figures: the vehicle drawn to scale, labelled axes with units and legends, no pyplot state."""

import dataclasses
import math

import numpy as np
import pytest
from test_closed_loop import X0, planner_like_reference

pytest.importorskip("matplotlib")

from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from kbjax.closed_loop import ClosedLoopResult  # noqa: E402
from kbjax.planning import Footprint  # noqa: E402
from kbjax.planning.plot import plot_reference  # noqa: E402
from kbjax.plots import draw_vehicle, plot_tracking  # noqa: E402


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
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert set(labels) == {"walls", "tractor rear axle", "trailer axle", "tractor body", "trailer body"}
    assert sum(isinstance(p, Polygon) for p in ax.patches) == 1 + 2 * 3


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
