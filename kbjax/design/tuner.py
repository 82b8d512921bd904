"""Tuning the MPC's weights by gradient descent on the closed-loop objective.

`tune` runs an optax optimizer (Adam by default) on `theta` (`LogWeights`: log-scales of the
weights) from `theta = 0` (the controller's own tuning), one `closed_loop.value_and_gradient`
on the training episodes per step, and keeps the iterate with the lowest training objective.
The untuned and the tuned weights are then evaluated on the held-out episodes, drawn from
another seed and never seen by the optimizer.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import optax

from ..errors import InvalidInputError, RunFailedError
from ..montecarlo.episodes import EpisodeTable
from ..mpc.problem import MPCConfig
from ..validation import check_positive
from .closed_loop import ClosedLoopDesign, evaluate, value_and_gradient

__all__ = ["TuneResult", "tune"]


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """`config` the tuned `MPCConfig`; `theta: (P,)` its log-scales (`names` per parameter);
    `trace: (S + 1,)` the training objective at each iterate the optimizer visited (the last
    one after its final step) and `gradients: (S, P)`; `before` and `after`: `{"train":
    Evaluation, "held_out": Evaluation}` at `theta = 0` and at the kept `theta`."""

    config: MPCConfig
    theta: np.ndarray
    names: tuple[str, ...]
    trace: np.ndarray
    gradients: np.ndarray
    before: dict
    after: dict


def tune(design: ClosedLoopDesign, train: EpisodeTable, held_out: EpisodeTable, steps: int = 5, *,
         learning_rate: float = 0.1, optimizer: optax.GradientTransformation | None = None) -> TuneResult:
    """Tune `design`'s weights on the episodes of `train` for `steps` optimizer steps (module
    docstring) and evaluate on `held_out` (`EpisodeTable`s of different seeds);
    `optimizer`: an optax transformation (`optax.adam(learning_rate)` if omitted)."""
    steps = check_positive("steps", steps, integer=True)
    if not (isinstance(train, EpisodeTable) and isinstance(held_out, EpisodeTable)):
        raise InvalidInputError("train and held_out must be EpisodeTables (montecarlo.draw_episodes)")
    if train.seed == held_out.seed and set(train.index.tolist()) & set(held_out.index.tolist()):
        raise InvalidInputError(f"held_out shares episodes of seed {train.seed} with train: draw it from another seed")
    if optimizer is None:
        optimizer = optax.adam(check_positive("learning_rate", learning_rate))
    theta = jnp.zeros(design.parameters.size)
    state = optimizer.init(theta)
    trace, gradients, iterates = [], [], []
    for _ in range(steps):
        value, gradient = value_and_gradient(design, theta, train)
        trace.append(value.objective)
        iterates.append(np.asarray(theta))
        gradients.append(gradient)
        updates, state = optimizer.update(jnp.asarray(gradient), state, theta)
        theta = optax.apply_updates(theta, updates)
    trace.append(evaluate(design, theta, train).objective)
    iterates.append(np.asarray(theta))
    if not np.any(np.isfinite(trace)):
        raise RunFailedError("the closed-loop objective is not finite at any iterate: no tuning to keep")
    best = int(np.nanargmin(trace))
    theta = iterates[best]
    zero = np.zeros(design.parameters.size)
    before = {"train": evaluate(design, zero, train), "held_out": evaluate(design, zero, held_out)}
    after = {"train": evaluate(design, theta, train), "held_out": evaluate(design, theta, held_out)}
    return TuneResult(design.tuned(theta), theta, design.parameters.names, np.asarray(trace), np.asarray(gradients),
                      before, after)
