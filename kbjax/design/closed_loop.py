"""The closed-loop objective as a function of the tuned weights, and its derivative.

Data flow: a controller (`kbmpc(model, config)`) and a `montecarlo.Track` -> `ClosedLoopDesign`
(the batched controller `montecarlo.BatchedMPC`, the RK4 plant, the padded reference, the
`LogWeights` and the `AbstractObjective`) -> for an `EpisodeTable` (`montecarlo.draw_episodes`,
training or held-out seeds) and `theta: (P,)`: the weights scaled by `theta`, the episodes'
closed loops as one `lax.scan` of `montecarlo.batched.segment` (Algorithm 1 with the JAX QP,
the plant's RK4, the input delay and dead zone), and the objective of their outputs
(`evaluate`; `value_and_gradient` adds `dJ/dtheta: (P,)`).

**How the derivative is taken: forward mode.** The closed loop holds two `lax.while_loop`s per
step (the controller's QP iterations and the ADMM's), which JAX cannot differentiate in reverse
mode. Forward mode (`jax.jacfwd`: one tangent per parameter, vmapped) differentiates them as
they run: the tangents follow every ADMM iteration, the linearization, the condensing and the
plant's RK4, at the cost of carrying `P` tangents along one primal run, which for the handful
of weights a design tunes is a few primal runs' worth. Implicit differentiation of each QP's
solution (the KKT system at its active set) would make reverse mode possible through the QP,
but not through the controller's own `while_loop` nor without a second solver path, and pays
off only for many parameters. The derivative is that of the computed closed loop: the ADMM's
tangent converges with its iterate, so the QPs are solved to `DESIGN_QP_SETTINGS` (1e-9, far
tighter than the Monte Carlo's 1e-5: warm-started QPs of the closed loop take few iterations
more), and a discrete decision that a small change of the weights flips (a QP iteration the
controller's `tol` or `defect_tol` stops, an active constraint leaving the active set) is a
jump the derivative does not see. `tests/test_design.py` compares it with central finite
differences of the same objective.

The weights are traced leaves of `BatchedMPC.problem` (not static fields), so every `theta`
runs the same compiled program; so do other episode tables of the same size.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InvalidInputError
from ..montecarlo.batched import BatchedMPC, Episodes, Plant, init_controller, segment
from ..montecarlo.disturbances import delay_buffer
from ..montecarlo.engine import Track
from ..montecarlo.episodes import EpisodeTable
from ..mpc.controllers import IterativeMPC
from ..mpc.jax_qp import JaxQPSettings
from ..mpc.problem import MPCConfig
from ..systems.base import ControlAffineSystem
from .objective import AbstractObjective, ParkingObjective
from .parameters import TUNABLE, LogWeights

__all__ = ["DESIGN_QP_SETTINGS", "ClosedLoopDesign", "Evaluation", "evaluate", "value_and_gradient"]

# The ADMM settings of a design's closed loops (module docstring): tight tolerances, so that the
# forward-mode tangents and finite differences see the QPs' solutions and not the ADMM's stop.
DESIGN_QP_SETTINGS = JaxQPSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=4000, check_every=5,
                                   adaptive_rho_interval=25, scaling=2)


class ClosedLoopDesign(eqx.Module):
    """What the objective depends on besides `theta` and the episodes: `mpc` (`BatchedMPC`, the
    untuned controller), `system` (the plant, static; RK4 every `dt` s), `y_pad:
    (T + 1 + N_p, n_y)` the reference padded with its last sample, `steps` (static: samples per
    episode), `parameters` (`LogWeights`), `objective` (`AbstractObjective`), `config` (the
    controller's `MPCConfig`)."""

    mpc: BatchedMPC
    system: ControlAffineSystem = eqx.field(static=True)
    dt: jax.Array
    y_pad: jax.Array
    steps: int = eqx.field(static=True)
    parameters: LogWeights
    objective: AbstractObjective
    config: MPCConfig

    @classmethod
    def of(cls, controller: IterativeMPC, track: Track, parameters: LogWeights | None = None,
           objective: AbstractObjective | None = None, *,
           qp_settings: JaxQPSettings = DESIGN_QP_SETTINGS) -> "ClosedLoopDesign":
        """The design of `controller` (an `IterativeMPC` with a fixed model and hard output
        constraints: `kbmpc(model, config)`) on `track`; `parameters` default to every nonzero
        diagonal entry of `Q`, `R`, `Q_N` (`LogWeights.of(config)`), `objective` to
        `ParkingObjective.for_system` with the track's tolerances."""
        if not isinstance(track, Track):
            raise InvalidInputError(f"track must be a montecarlo.Track, got {type(track).__name__}")
        if not isinstance(controller, IterativeMPC):
            raise InvalidInputError(f"controller must be an IterativeMPC (kbmpc(model)), "
                                    f"got {type(controller).__name__}")
        if controller.adapts_model:
            raise InvalidInputError(f"controller {controller.name!r} adapts its model: a design needs a fixed one")
        config, system = controller.config, controller.system
        parameters = LogWeights.of(config, TUNABLE) if parameters is None else parameters
        if not isinstance(parameters, LogWeights):
            raise InvalidInputError(f"parameters must be LogWeights, got {type(parameters).__name__}")
        for matrix, idx in parameters.groups:
            if max(idx) >= getattr(config, matrix).shape[0]:
                raise InvalidInputError(f"parameters tune {matrix} entries {idx}, beyond the controller's {matrix}")
        if objective is None:
            objective = ParkingObjective.for_system(system, track.position_tol, track.heading_tol)
        if not isinstance(objective, AbstractObjective):
            raise InvalidInputError(f"objective must be an AbstractObjective, got {type(objective).__name__}")
        mpc = BatchedMPC.from_controller(controller, qp_settings)
        y = np.asarray(track.y, np.float64)
        steps = track.n_steps
        if not 1 <= steps <= len(y) - 1:
            raise InvalidInputError(f"track.steps must be in [1, {len(y) - 1}], got {steps}")
        y_pad = jnp.asarray(np.concatenate([y, np.repeat(y[-1:], mpc.horizon, 0)]))
        return cls(mpc, system, jnp.float64(track.dt), y_pad, steps, parameters, objective, config)

    def tuned(self, theta: jax.typing.ArrayLike) -> MPCConfig:
        """The controller's `MPCConfig` with its weights scaled by `theta: (P,)`."""
        return self.parameters.config(self.config, theta)


class Evaluation(NamedTuple):
    """The objective of one episode table: `objective`, `success_rate` (the objective's
    `success`, over the episodes), `failures` (QPs that failed, summed over episodes and steps)."""

    objective: float
    success_rate: float
    failures: int


def _closed_loop(design, theta, episodes, buffer):
    """`(J, (J, success: (B,), failures))` of the episodes' closed loops with the weights at `theta`."""
    p = design.mpc.problem
    weights = design.parameters.weights(p.Q, p.R, p.Q_N, theta)
    mpc = eqx.tree_at(lambda m: (m.problem.Q, m.problem.R, m.problem.Q_N), design.mpc, weights)
    carry = (episodes.x0, init_controller(mpc, episodes.x0), buffer)
    steps = design.steps
    _, (x, record, _) = segment(mpc, Plant(design.system, design.dt), design.y_pad, episodes, carry, 0, steps, steps)
    output = jax.vmap(jax.vmap(design.system.output))
    y = output(jnp.swapaxes(x, 0, 1))
    y_ref = design.y_pad[1: steps + 1]
    value = design.objective.value(y, y_ref, jnp.swapaxes(record.u, 0, 1))
    return value, (value, design.objective.success(y, y_ref), jnp.sum(record.failures))


_value = jax.jit(_closed_loop)
_value_and_jacobian = jax.jit(jax.jacfwd(_closed_loop, argnums=1, has_aux=True))


def _inputs(design, theta, table):
    if not isinstance(design, ClosedLoopDesign):
        raise InvalidInputError(f"design must be a ClosedLoopDesign, got {type(design).__name__}")
    if not isinstance(table, EpisodeTable) or len(table) == 0:
        raise InvalidInputError("table must be a non-empty EpisodeTable (montecarlo.draw_episodes)")
    system = design.system
    if set(table.params) != set(system.param_names) or table.x0.shape[1:] != (system.n_x,):
        raise InvalidInputError(f"table's episodes are not of {system.name!r}")
    theta = jnp.asarray(design.parameters.check(theta))
    episodes = Episodes(system.make_params(**{k: jnp.asarray(v) for k, v in table.params.items()}),
                        jnp.asarray(table.x0), table.noise_keys(), jnp.asarray(table.noise_std),
                        jnp.asarray(table.dead_zone))
    return theta, episodes, delay_buffer((len(table),), int(table.input_delay), system.n_u)


def _evaluation(aux) -> Evaluation:
    value, success, failures = aux
    return Evaluation(float(value), float(np.mean(np.asarray(success))), int(failures))


def evaluate(design: ClosedLoopDesign, theta: jax.typing.ArrayLike, table: EpisodeTable) -> Evaluation:
    """The objective of the episodes of `table` (`EpisodeTable`: `B` episodes) with the weights
    at `theta: (P,)` (`0`: the controller's own)."""
    return _evaluation(_value(design, *_inputs(design, theta, table))[1])


def value_and_gradient(design: ClosedLoopDesign, theta: jax.typing.ArrayLike,
                       table: EpisodeTable) -> tuple[Evaluation, np.ndarray]:
    """`evaluate` and the derivative `dJ/dtheta: (P,)` (forward mode, module docstring)."""
    gradient, aux = _value_and_jacobian(design, *_inputs(design, theta, table))
    return _evaluation(aux), np.asarray(gradient)
