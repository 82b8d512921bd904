"""`plan`: solve a scenario's multiple-shooting problem and resample it to the controllers' step."""

import dataclasses
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..errors import InvalidInputError
from ..systems import TractorTrailer
from ..validation import check_positive
from . import augmented_lagrangian, geometry
from .reference import Reference, dynamic_defect, resample, steps_per_node
from .scenarios import SCENARIOS, Scenario
from .shooting import ShootingProblem

__all__ = ["PlannerBudget", "get_scenario", "plan"]


@eqx.filter_jit
def _clearance(system, footprint, y, walls):
    """The smallest distance from a footprint disc to a wall over outputs `y: (T, 8)`."""
    _, radii, _ = geometry.discs(system, footprint)
    centers = geometry.disc_centers(system, footprint, y.T)  # (n_d, 2, T)
    distance = geometry.box_signed_distance(jnp.moveaxis(centers, 0, 1), walls)  # (n_w, n_d, T)
    return jnp.min(distance - radii[None, :, None], initial=jnp.inf)


def get_scenario(scenario: str | Scenario) -> Scenario:
    """A `Scenario`, or the one of `SCENARIOS` called `scenario`."""
    if isinstance(scenario, Scenario):
        return scenario
    try:
        return SCENARIOS[scenario]
    except (KeyError, TypeError):
        raise InvalidInputError(
            f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}") from None


_TRACTOR_TRAILER, _FOOTPRINT = TractorTrailer(), geometry.Footprint()


@dataclasses.dataclass(frozen=True)
class PlannerBudget:
    """The optimizer's acceptance and budgets: `tol`, the largest constraint violation
    (dynamics, goal, limits, walls) to accept; `max_outer`, `max_inner`: the iteration budgets
    of `augmented_lagrangian.minimize`."""

    tol: float = 1e-7
    max_outer: int = 30
    max_inner: int = 400


def plan(scenario: str | Scenario, system: TractorTrailer = _TRACTOR_TRAILER, *, dt: float = 0.05,
         dt_plan: float = 0.5, margin: float = 0.9, buffer: float = 0.1,
         footprint: geometry.Footprint = _FOOTPRINT, budget: PlannerBudget = PlannerBudget()) -> Reference:
    """Plan the reference of `scenario` (a name of `SCENARIOS` or a `Scenario`).

    **Arguments:**
    - `system`: a `TractorTrailer`; its nominal model (mu = kappa = 1) is the planning model.
    - `dt`: the reference's step (s); `dt_plan`: the planner's node spacing (s), a multiple of
      `dt` dividing the scenario's duration.
    - `margin`: the fraction of every limit (speed, steering, jack-knife angle, inputs) the
      plan may use, so that a slipping plant can still follow it: 0.9 leaves mu >= 0.97 the
      speed 0.9 / mu <= 0.93 m/s and kappa = 0.94 the steering angle
      atan(0.9 tan 0.6) / kappa = 0.587 < 0.6 rad that the plan's curvature needs.
    - `buffer`: extra clearance (m) of the footprint discs from the walls at the nodes, which
      covers the motion between nodes.
    - `budget`: a `PlannerBudget` (tolerance and iteration budgets of the optimizer).

    **Returns:** a `Reference`; `report["converged"]` is 0.0 if the budget ran out first.
    """
    scenario = get_scenario(scenario)
    if not isinstance(system, TractorTrailer):
        raise InvalidInputError(f"system must be a TractorTrailer, got {type(system).__name__}")
    dt, dt_plan = check_positive("dt", dt), check_positive("dt_plan", dt_plan)
    steps_per_node(dt_plan, dt)
    if not 0 < margin <= 1:
        raise InvalidInputError(f"margin must lie in (0, 1], got {margin!r}")
    if buffer < 0:
        raise InvalidInputError(f"buffer must be >= 0, got {buffer!r}")
    n = int(round(scenario.duration / dt_plan))
    if n < 1 or abs(n * dt_plan - scenario.duration) > 1e-9 * scenario.duration:
        raise InvalidInputError(
            f"dt_plan = {dt_plan} s must divide the duration {scenario.duration} s")

    started = time.perf_counter()
    problem = ShootingProblem(system, footprint, np.array(scenario.start, float),
                              np.array(scenario.goal, float),
                              np.array(scenario.walls, float).reshape(-1, 2, 2),
                              n, dt_plan, margin, buffer)
    z0 = problem.pack(*scenario.initial_guess(n, dt_plan))
    solution = augmented_lagrangian.minimize(problem, z0, tol=budget.tol, max_outer=budget.max_outer,
                                             max_inner=budget.max_inner)
    x_plan, u_plan = (np.asarray(a) for a in problem.unpack(solution.z))
    h, g = solution.h, solution.g
    t, x, u, y = resample(system, x_plan, u_plan, dt_plan, dt)
    defect = dynamic_defect(system, x, u, y, dt)
    report = {
        "defect_max": float(defect.max()),
        "defect_mean": float(defect.mean()),
        "node_defect": float(np.abs(h[: 6 * n]).max()),
        "violation": float(max(g.max(initial=0.0), 0.0)),
        "goal_error": float(np.abs(h[6 * n:]).max()),
        "clearance": float(_clearance(system, footprint, y, problem.walls)),
        "plan_time": time.perf_counter() - started,
        "converged": float(solution.converged),
    }
    return Reference(t, y, dt, x0=x[0], x=x, u=u, scenario=scenario.name, walls=geometry.box_polygons(scenario.walls),
                     footprint=footprint.extents(system), x_plan=x_plan, u_plan=u_plan, dt_plan=dt_plan, report=report)
