"""The float precision of a controller's jitted arithmetic: `"float64"` (default) or `"float32"`.

In float32 (a KBM controller only: K-BMPC) the measured state is still lifted in float64 (the
derivative observables span orders of magnitude), and the rest of a step (linearization,
condensing, the estimate's update and its defect; in the batched loop the ADMM as well) is
traced with 64-bit types off (`jax.enable_x64(False)`) on float32 copies of the problem and of
the estimate, which stays float32 from step to step. What leaves the step is float64 again:
the QP for OSQP, the input for the plant (clipped to the float64 limits), the records. On a CPU
core the small products of a step are partly bound by flops, which float32 halves; its
agreement with float64 is measured by `experiments/bench_control.py` (sequential) and
`experiments/bench_montecarlo.py --precision float64 float32` (batched). Which models allow it
is the model's `supports_float32`.
"""

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

from ..errors import InvalidInputError
from ..models import AbstractPredictionModel

__all__ = ["PRECISIONS", "check_precision", "cast", "to_float32", "to_float64", "in_precision", "clipped_float64"]

PRECISIONS = ("float64", "float32")


def check_precision(precision: str, model: AbstractPredictionModel, name: str) -> str:
    """Raise `InvalidInputError` unless `precision` is one of `PRECISIONS`, and float32 only for
    a `model` that `supports_float32` (a `KBM`; controller `name`); return `precision`."""
    if precision not in PRECISIONS:
        raise InvalidInputError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "float32" and not model.supports_float32:
        raise InvalidInputError(f"precision 'float32' is for a KBM controller (K-BMPC); {name!r} "
                                "predicts with a nonlinear model and runs in float64")
    return precision


def cast(tree: Any, floating: DTypeLike, integer: DTypeLike) -> Any:
    """`tree` with its floating leaves as `floating` and its integer leaves as `integer` (other
    leaves, booleans included, as they are)."""

    def cast_leaf(a):
        dtype = getattr(a, "dtype", None)
        if dtype is None or dtype == jnp.bool_:
            return a
        return a.astype(floating if jnp.issubdtype(dtype, jnp.floating) else integer)

    return jax.tree.map(cast_leaf, tree)


def to_float32(tree: Any) -> Any:
    """`cast(tree, float32, int32)`: the arguments of a step traced with 64-bit types off."""
    return cast(tree, jnp.float32, jnp.int32)


def to_float64(tree: Any) -> Any:
    """`cast(tree, float64, int64)`."""
    return cast(tree, jnp.float64, jnp.int64)


def in_precision(precision: str, fn: Callable[..., Any], *args: Any) -> Any:
    """`fn(*args)` as it is for `"float64"`; for `"float32"` traced with 64-bit types off
    (`jax.enable_x64(False)`) on `to_float32(args)`, its results float32."""
    if precision == "float64":
        return fn(*args)
    with jax.enable_x64(False):
        return fn(*to_float32(args))


def clipped_float64(u: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """`u` as float64, clipped to the float64 limits `lower, upper`: a limit rounded to float32
    can lie beyond its own (float32(1e-3) > 1e-3)."""
    return jnp.clip(u.astype(jnp.float64), lower, upper)
