"""Argument checks used at the public API boundary (outside `jit`).

Each check raises `InvalidInputError` naming the argument and the offending value, so that
nothing downstream ever sees a silently wrong array.
"""

import math

import numpy as np

from .errors import InvalidInputError


def check_array(name, value, shape, *, finite=True):
    """Return `value` as a float64 numpy array after checking its shape and finiteness.

    `shape` is a tuple whose entries are ints (must match) or None (any size).
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InvalidInputError(f"{name} must be a numeric array, got {type(value).__name__}") from err
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InvalidInputError(f"{name} must have shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise InvalidInputError(f"{name} contains {bad} NaN/inf value(s)")
    return arr


def check_positive(name, value, *, integer=False):
    """Return `value` after checking that it is a finite number > 0 (an int if `integer`)."""
    if integer:
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
            raise InvalidInputError(f"{name} must be a positive integer, got {value!r}")
        return int(value)
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise InvalidInputError(f"{name} must be a positive number, got {value!r}") from err
    if not math.isfinite(v) or v <= 0:
        raise InvalidInputError(f"{name} must be a positive finite number, got {value!r}")
    return v


def check_in_range(name, value, low, high, *, low_open=False):
    """Check low <= value <= high elementwise (low < value if `low_open`); return float64 array."""
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN/inf")
    below = arr <= low if low_open else arr < low
    if np.any(below) or np.any(arr > high):
        bad = float(arr[below | (arr > high)].ravel()[0])
        interval = f"{'(' if low_open else '['}{low}, {high}]"
        raise InvalidInputError(f"{name} must lie in {interval}, got {bad!r}")
    return arr
