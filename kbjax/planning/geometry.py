"""Vehicle footprints and walls: the geometry of the planner's collision constraints.

Walls are axis-aligned boxes `(n, 2, 2)`, each `[[x_min, y_min], [x_max, y_max]]` in m. The
tractor and the trailer are rectangles in their body frames; the planner keeps them clear of
the walls by covering each rectangle with a row of equal discs, which makes the constraint a
smooth distance `signed_distance(center, box) >= radius`.
"""

import dataclasses
import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .. import fastmath

if TYPE_CHECKING:
    from ..systems import TractorTrailer

__all__ = ["Footprint", "discs", "disc_centers", "box_signed_distance", "rectangles", "box_polygons"]


@dataclasses.dataclass(frozen=True)
class Footprint:
    """Tractor and trailer bodies of a tractor-trailer with lengths `l0`, `lH`, `l1` (m).

    Along its heading the tractor spans `[-lH, l0 + front_overhang]` from its rear axle
    `(x0, y0)` (it reaches back to the hitch); the trailer spans
    `[-rear_overhang, l1 - hitch_gap]` from its axle `(x1, y1)`. Both are `width` wide and
    covered by `tractor_discs` and `trailer_discs` discs.
    """

    front_overhang: float = 1.0
    rear_overhang: float = 1.5
    hitch_gap: float = 1.0
    width: float = 2.5
    tractor_discs: int = 4
    trailer_discs: int = 5

    def extents(self, system: "TractorTrailer") -> np.ndarray:
        """`[tractor_rear, tractor_front, trailer_rear, trailer_front, width]` (m), `(5,)`."""
        return np.array([-system.lH, system.l0 + self.front_overhang, -self.rear_overhang,
                         system.l1 - self.hitch_gap, self.width])


def _disc_row(rear, front, width, n):
    """Offsets `(n,)` along the body axis and the radius of `n` discs covering a rectangle."""
    length = front - rear
    return rear + length * (np.arange(n) + 0.5) / n, math.hypot(length / (2 * n), width / 2)


def discs(system: "TractorTrailer", footprint: Footprint) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(offsets, radii, on_trailer)`, each `(n_d,)`: the covering discs in the body frames."""
    tr_rear, tr_front, tl_rear, tl_front, width = footprint.extents(system)
    off0, r0 = _disc_row(tr_rear, tr_front, width, footprint.tractor_discs)
    off1, r1 = _disc_row(tl_rear, tl_front, width, footprint.trailer_discs)
    on_trailer = np.r_[np.zeros(len(off0), bool), np.ones(len(off1), bool)]
    return np.r_[off0, off1], np.r_[np.full(len(off0), r0), np.full(len(off1), r1)], on_trailer


def disc_centers(system: "TractorTrailer", footprint: Footprint, y: ArrayLike) -> jax.Array:
    """Disc centers `(n_d, 2, *batch)` of outputs `y: (8, *batch)` (components first)."""
    offsets, _, on_trailer = discs(system, footprint)
    s0, c0 = fastmath.sincos(y[2])
    s1, c1 = fastmath.sincos(y[3])
    pad = (slice(None),) + (None,) * (y.ndim - 1)
    off = jnp.asarray(offsets)[pad]
    trailer = jnp.asarray(on_trailer)[pad]
    cx = jnp.where(trailer, y[6] + off * c1, y[0] + off * c0)
    cy = jnp.where(trailer, y[7] + off * s1, y[1] + off * s0)
    return jnp.stack([cx, cy], axis=1)


def box_signed_distance(p: ArrayLike, boxes: ArrayLike) -> jax.Array:
    """Signed distance `(n_b, *batch)` from points `p: (2, *batch)` to `boxes: (n_b, 2, 2)`.

    Positive outside a box (Euclidean distance), negative inside (depth to the nearest side).
    """
    boxes = jnp.asarray(boxes)
    pad = (slice(None), slice(None)) + (None,) * (p.ndim - 1)
    center = (0.5 * (boxes[:, 0] + boxes[:, 1]))[pad]
    half = (0.5 * (boxes[:, 1] - boxes[:, 0]))[pad]
    q = jnp.abs(p[None] - center) - half  # (n_b, 2, *batch)
    out2 = jnp.sum(jnp.maximum(q, 0.0) ** 2, axis=1)
    # sqrt has an infinite derivative at 0, reached when a point lies on a side: guard it.
    outside = jnp.where(out2 > 0, jnp.sqrt(jnp.where(out2 > 0, out2, 1.0)), 0.0)
    return outside + jnp.minimum(jnp.max(q, axis=1), 0.0)


def rectangles(extents: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Corners `(2, 4, 2)` (tractor, trailer; counter-clockwise; x, y) of the bodies with
    `extents` (`Footprint.extents`, `(5,)`) at one output `y: (8,)`."""
    tr_rear, tr_front, tl_rear, tl_front, width = extents
    y = np.asarray(y, dtype=np.float64)

    def corners(px, py, heading, rear, front):
        c, s = math.cos(heading), math.sin(heading)
        local = np.array([[rear, -width / 2], [front, -width / 2], [front, width / 2],
                          [rear, width / 2]])
        return local @ np.array([[c, s], [-s, c]]) + np.array([px, py])

    return np.stack([corners(y[0], y[1], y[2], tr_rear, tr_front),
                     corners(y[6], y[7], y[3], tl_rear, tl_front)])


def box_polygons(boxes: np.ndarray) -> np.ndarray:
    """Counter-clockwise corners `(n, 4, 2)` of boxes `(n, 2, 2)`."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 2)
    lo, hi = boxes[:, 0], boxes[:, 1]
    return np.stack([lo, np.c_[hi[:, 0], lo[:, 1]], hi, np.c_[lo[:, 0], hi[:, 1]]], axis=1)
