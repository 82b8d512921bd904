"""Planning scenarios: start, goal, walls, duration, and a rough guide path for the first guess.

Coordinates in m, headings in rad; the vehicle sizes are those of `geometry.Footprint` on the
Table I tractor-trailer (tractor 5.6 m x 2.5 m, trailer 6.5 m x 2.5 m, 13.1 m in all).

- `parking`: perpendicular parking (the paper's V-B). A 12 m wide lane `0 <= y <= 12` with a
  4 m wide, 15 m deep slot `|x| <= 2, -15 <= y <= 0` below it. The vehicle starts at rest in the
  lane heading +x, drives forward past the slot and reverses the trailer into it, ending at rest
  and straight with both bodies inside the slot.
- `reverse_parking`: the same lane and slot; the vehicle starts at rest in the middle of the
  lane heading +x, the tractor 22 m past the slot, and reverses into it in 40 s (800 steps of
  0.05 s, no forward leg), ending as `parking` does. Tracking it needs a look-ahead of several
  seconds (issue 21; `experiments/reverse_parking_horizon.py`).
- `lane_change`: forward, from rest in the lower lane of a two-lane road (`-2 <= y <= 6`) to
  rest in the upper lane 40 m on.
- `s_curve`: reversing along an S-curve: 30 m back and 10 m sideways, in a 22 m wide corridor,
  from rest to rest with the same heading (the plan starts with a pull forward of under a
  metre, which sets the jack-knife angle for the reversing turn).
"""

import dataclasses
import math

import numpy as np

from ..errors import InvalidInputError
from ..validation import check_array, check_positive

__all__ = ["LANE_CHANGE", "PARKING", "REVERSE_PARKING", "S_CURVE", "SCENARIOS", "Scenario"]


@dataclasses.dataclass(frozen=True)
class Scenario:
    """`start`, `goal`: states `(6,)`; `walls`: boxes `(n, 2, 2)`; `duration` in s; `guide`:
    poses `(x, y, theta)` the first guess passes through, one segment between each two,
    driven in the direction of `directions` (+1 forward, -1 reverse) for the fraction
    `fractions` of the duration; `target`: the box `(2, 2)` both bodies must end inside, if any."""

    name: str
    start: tuple
    goal: tuple
    walls: tuple
    duration: float
    guide: tuple
    directions: tuple
    fractions: tuple
    target: tuple | None = None

    def __post_init__(self):
        check_array(f"{self.name}: start", self.start, (6,))
        check_array(f"{self.name}: goal", self.goal, (6,))
        check_array(f"{self.name}: walls", self.walls, (None, 2, 2))
        check_array(f"{self.name}: guide", self.guide, (len(self.directions) + 1, 3))
        check_array(f"{self.name}: fractions", self.fractions, (len(self.directions),))
        check_positive(f"{self.name}: duration", self.duration)
        if not np.isclose(sum(self.fractions), 1.0) or min(self.fractions) <= 0:
            raise InvalidInputError(f"{self.name}: fractions must be positive and sum to 1, "
                                    f"got {self.fractions}")

    def initial_guess(self, n_intervals: int, dt_plan: float) -> tuple[np.ndarray, np.ndarray]:

        """Node states `(N+1, 6)` and inputs `(N, 2)` along the guide: cubic Hermite curves
        between the guide poses, both headings along the curve, at rest at each pose. The guess
        does not satisfy the dynamics; it only puts the optimizer in the right homotopy class
        (which side of the walls, where to reverse)."""
        counts = np.round(np.cumsum((0.0,) + self.fractions) * n_intervals).astype(int)
        counts[-1] = n_intervals
        points, headings, speeds = [], [], []
        for i, direction in enumerate(self.directions):
            p0, p1 = np.array(self.guide[i], float), np.array(self.guide[i + 1], float)
            n = counts[i + 1] - counts[i]
            tau = np.linspace(0.0, 1.0, n + 1)
            s, ds = 3 * tau**2 - 2 * tau**3, (6 * tau - 6 * tau**2) / (n * dt_plan)  # rest to rest
            p, dp = _hermite(p0, p1, direction, s)
            # The body points along the travel direction times `direction`; the curve leaves
            # along p0's heading, so shifting by p0's heading only removes multiples of 2 pi.
            heading = np.unwrap(np.arctan2(direction * dp[:, 1], direction * dp[:, 0]))
            heading += p0[2] - heading[0]
            points.append(p[int(i > 0):])
            headings.append(heading[int(i > 0):])
            speeds.append((direction * np.linalg.norm(dp, axis=1) * ds)[int(i > 0):])
        x = np.zeros((n_intervals + 1, 6))
        x[:, :2] = np.concatenate(points)
        x[:, 2] = x[:, 3] = np.concatenate(headings)
        x[:, 5] = np.concatenate(speeds)
        u = np.zeros((n_intervals, 2))
        u[:, 1] = np.diff(x[:, 5]) / dt_plan
        return x, u


def _hermite(p0, p1, direction, s):
    """Points `(n, 2)` and derivatives `d/ds` of the cubic Hermite curve from pose `p0` to
    pose `p1`, leaving and arriving along the headings (reversed when `direction` is -1)."""
    scale = direction * np.hypot(*(p1[:2] - p0[:2]))
    t0 = scale * np.array([math.cos(p0[2]), math.sin(p0[2])])
    t1 = scale * np.array([math.cos(p1[2]), math.sin(p1[2])])
    s = s[:, None]
    h = (2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2)
    dh = (6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s)
    point = h[0] * p0[:2] + h[1] * t0 + h[2] * p1[:2] + h[3] * t1
    derivative = dh[0] * p0[:2] + dh[1] * t0 + dh[2] * p1[:2] + dh[3] * t1
    return point, derivative


_LANE, _SLOT_HALF, _SLOT_DEPTH, _FAR = 12.0, 2.0, 15.0, 40.0

PARKING = Scenario(
    name="parking",
    start=(-8.0, 7.0, 0.0, 0.0, 0.0, 0.0),
    goal=(0.0, -5.2, math.pi / 2, math.pi / 2, 0.0, 0.0),
    walls=(
        ((-_FAR, -_SLOT_DEPTH - 2), (-_SLOT_HALF, 0.0)),  # left of the slot
        ((_SLOT_HALF, -_SLOT_DEPTH - 2), (_FAR, 0.0)),  # right of the slot
        ((-_SLOT_HALF, -_SLOT_DEPTH - 2), (_SLOT_HALF, -_SLOT_DEPTH)),  # the slot's end
        ((-_FAR, _LANE), (_FAR, _LANE + 2)),  # the far side of the lane
    ),
    duration=80.0,
    guide=((-8.0, 7.0, 0.0), (14.0, 7.0, 0.0), (0.0, -5.2, math.pi / 2)),
    directions=(1, -1),
    fractions=(0.4, 0.6),
    target=((-_SLOT_HALF, -_SLOT_DEPTH), (_SLOT_HALF, 0.0)),
)

REVERSE_PARKING = Scenario(
    name="reverse_parking",
    start=(22.0, 6.0, 0.0, 0.0, 0.0, 0.0),
    goal=PARKING.goal,
    walls=PARKING.walls,
    duration=40.0,
    guide=((22.0, 6.0, 0.0), (0.0, -5.2, math.pi / 2)),
    directions=(-1,),
    fractions=(1.0,),
    target=PARKING.target,
)

LANE_CHANGE = Scenario(
    name="lane_change",
    start=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    goal=(40.0, 4.0, 0.0, 0.0, 0.0, 0.0),
    walls=(((-20.0, -4.0), (60.0, -2.0)), ((-20.0, 6.0), (60.0, 8.0))),
    duration=60.0,
    guide=((0.0, 0.0, 0.0), (40.0, 4.0, 0.0)),
    directions=(1,),
    fractions=(1.0,),
)

S_CURVE = Scenario(
    name="s_curve",
    start=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    goal=(-30.0, 10.0, 0.0, 0.0, 0.0, 0.0),
    walls=(((-50.0, -8.0), (20.0, -6.0)), ((-50.0, 16.0), (20.0, 18.0))),
    duration=60.0,
    guide=((0.0, 0.0, 0.0), (-30.0, 10.0, 0.0)),
    directions=(-1,),
    fractions=(1.0,),
)

SCENARIOS = {s.name: s for s in (PARKING, REVERSE_PARKING, LANE_CHANGE, S_CURVE)}
