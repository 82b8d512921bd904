"""Open-loop evaluation of prediction models: batched, checked predictions and their errors.

Each model predicts the outputs of test trajectories from the first state and the whole input
sequence, never seeing the plant again. Errors, on steps k = 1..S, in units of 1e-4 (m or rad):
`e_x0y0`, `e_x1y1` are the Euclidean distances of the tractor and trailer positions, `e_theta0`,
`e_theta1` the absolute heading errors (`ERRORS`; a system needs the outputs they combine).
`OpenLoopResult.mean` averages them over trajectories and steps (Table II), `per_step` over
trajectories, and `at_lengths` gives their mean and median after given prediction lengths.
"""

import dataclasses
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import InvalidInputError
from .models import AbstractPredictionModel, check_prediction_inputs, check_predictions

if TYPE_CHECKING:
    from .dataset import Dataset
    from .systems.base import ControlAffineSystem

__all__ = ["ERRORS", "POSITION_ERRORS", "SCALE", "OpenLoopResult", "check_lengths", "compare", "error_indices",
           "predict_batch", "prediction_errors"]

# (key, output names combined, description, unit); values are reported in units of 1e-4.
ERRORS = (
    ("e_x0y0", ("x0", "y0"), "tractor position", "m"),
    ("e_x1y1", ("x1", "y1"), "trailer position", "m"),
    ("e_theta0", ("theta0",), "tractor heading", "rad"),
    ("e_theta1", ("theta1",), "trailer heading", "rad"),
)
SCALE = 1e4
POSITION_ERRORS = ("e_x0y0", "e_x1y1")


@eqx.filter_jit
def _predict_batch(model, x0, us):
    return jax.vmap(model.predict)(x0, us)


def predict_batch(model: AbstractPredictionModel, x0: ArrayLike, us: ArrayLike) -> np.ndarray:
    """Predictions `(M, S+1, n_y)` of `model` from `x0: (M, n_x)` under `us: (M, S, m)`, checked
    (`kbjax.models.check_prediction_inputs`, `check_predictions`): `InvalidInputError` for bad
    inputs or non-finite predictions, `OutOfDomainWarning` outside the training domain."""
    x0, us = check_prediction_inputs(model, x0, us)
    y = np.asarray(_predict_batch(model, jnp.asarray(x0), jnp.asarray(us)))
    check_predictions(y)
    return y


def check_lengths(lengths: Sequence[int], steps: int | None = None) -> tuple[int, ...]:
    """The prediction lengths `lengths` sorted, without repeats, after checking each is an integer
    in `[1, steps]` (`steps` the test trajectories' steps; no upper bound if None);
    `InvalidInputError` otherwise."""
    lengths = list(lengths)
    if not lengths:
        raise InvalidInputError("lengths must name at least one prediction length")
    for k in lengths:
        if isinstance(k, bool) or not hasattr(k, "__index__") or k < 1:
            raise InvalidInputError(f"prediction lengths must be positive integers (steps), got {k!r}")
        if steps is not None and k > steps:
            raise InvalidInputError(f"prediction length {k} is longer than the test trajectories ({steps} steps)")
    return tuple(sorted({int(k) for k in lengths}))


def error_indices(system: "ControlAffineSystem") -> dict[str, list[int]]:
    """`{key: [output index, ...]}` of each of `ERRORS` in `system.output_names`;
    `InvalidInputError` if the system lacks one of their outputs."""
    names = list(system.output_names)
    try:
        return {key: [names.index(c) for c in comps] for key, comps, _, _ in ERRORS}
    except ValueError:
        raise InvalidInputError(f"the open-loop errors need outputs {[c for _, cs, _, _ in ERRORS for c in cs]}, "
                                f"system {system.name!r} has {names}") from None


def prediction_errors(system: "ControlAffineSystem", y_true: ArrayLike, y_pred: ArrayLike) -> dict[str, np.ndarray]:
    """Errors `{key: (M, S)}` in units of 1e-4 on steps 1..S of `y: (M, S+1, n_y)`."""
    diff = np.asarray(y_pred)[:, 1:] - np.asarray(y_true)[:, 1:]
    return {key: SCALE * np.linalg.norm(diff[..., idx], axis=-1) for key, idx in error_indices(system).items()}


@dataclasses.dataclass(frozen=True)
class OpenLoopResult:
    """The test set `data` (a `Dataset`), its true outputs `y_true: (M, S+1, n_y)`, predictions
    `y_pred: {model: (M, S+1, n_y)}`, errors `{model: {key: (M, S)}}` (1e-4 units, steps 1..S) and
    `predict_s`, the seconds each model took (compilation included)."""

    data: object
    y_true: np.ndarray
    y_pred: dict
    errors: dict
    predict_s: dict

    @property
    def per_step(self) -> dict[str, dict[str, np.ndarray]]:
        """Mean over trajectories at each step: `{model: {key: (S,)}}` (Fig. 2)."""
        return {m: {k: e.mean(axis=0) for k, e in errs.items()} for m, errs in self.errors.items()}

    @property
    def mean(self) -> dict[str, dict[str, float]]:
        """Mean over trajectories and steps: `{model: {key: float}}` (Table II)."""
        return {m: {k: float(e.mean()) for k, e in errs.items()} for m, errs in self.errors.items()}

    def at_lengths(self, lengths: Sequence[int]) -> dict[str, dict[str, dict[str, dict[int, float]]]]:
        """Errors after each prediction length k of `lengths` (steps, `check_lengths` against the
        test set's S): `{"mean"|"median": {model: {key: {k: float}}}}`, the mean and the median
        over trajectories of the error at step k (1e-4 units)."""
        lengths = check_lengths(lengths, self.y_true.shape[1] - 1)
        return {name: {m: {key: {k: float(stat(e[:, k - 1])) for k in lengths} for key, e in errs.items()}
                       for m, errs in self.errors.items()}
                for name, stat in (("mean", np.mean), ("median", np.median))}


def compare(system: "ControlAffineSystem", models: Mapping[str, AbstractPredictionModel], data: "Dataset"
            ) -> OpenLoopResult:
    """Predict the test trajectories `data` (a `Dataset`) with each of `models` (`{name: model}`)."""
    y_true = np.asarray(system.output(data.x.reshape(-1, system.n_x).T)).T.reshape(*data.x.shape[:2], -1)
    y_pred, errors, seconds = {}, {}, {}
    for name, model in models.items():
        start = time.perf_counter()
        y_pred[name] = predict_batch(model, data.x[:, 0], data.u)
        seconds[name] = time.perf_counter() - start
        errors[name] = prediction_errors(system, y_true, y_pred[name])
    return OpenLoopResult(data, y_true, y_pred, errors, seconds)
