"""Argument checks used at the public API boundary (outside `jit`).

Each check raises `InvalidInputError` naming the argument and the offending value, so that
nothing downstream ever sees a silently wrong array.

Dtypes: an array must hold real numbers. Floats and integers are accepted and returned as
float64 (an integer state or input is an exact float); booleans, complex numbers (their
imaginary part would be dropped), strings and objects are refused.
"""

import math

import numpy as np

from .errors import InvalidInputError

__all__ = [
    "as_real_array", "as_real_scalar", "first_nonfinite", "check_finite", "check_array", "check_positive",
    "check_seed", "check_in_range",
]

_REAL_KINDS = "fiu"  # float, signed and unsigned integer


def as_real_array(name: str, value: object) -> np.ndarray:
    """`value` as a float64 numpy array (any shape); `InvalidInputError` unless it holds real
    numbers (floats or integers; module docstring)."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as err:  # ragged nested lists, objects numpy cannot convert
        raise InvalidInputError(f"{name} must be a numeric array, got {type(value).__name__} ({err})") from None
    if arr.dtype.kind not in _REAL_KINDS:
        what = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes", "O": "objects"}
        got = what.get(arr.dtype.kind, f"dtype {arr.dtype}")
        raise InvalidInputError(f"{name} must be a numeric array of real numbers (float or int), "
                                f"got {got} ({arr.dtype})")
    return arr.astype(np.float64, copy=False)


def as_real_scalar(name: str, value: object) -> float:
    """`value` as a Python float; `InvalidInputError` unless it is one real number (a 0-d array
    or a scalar; not checked for finiteness)."""
    arr = as_real_array(name, value)
    if arr.shape != ():
        raise InvalidInputError(f"{name} must be a single number, got an array of shape {arr.shape}")
    return float(arr)


def first_nonfinite(arr: np.ndarray) -> tuple[int, ...] | None:
    """The index tuple of the first NaN/inf of `arr` in C order, or None if all are finite."""
    finite = np.isfinite(arr)
    if finite.all():
        return None
    return tuple(int(i) for i in np.unravel_index(int(np.argmin(finite.ravel())), arr.shape))


def check_finite(name: str, arr: np.ndarray, axes: tuple[str, ...] | None = None) -> np.ndarray:
    """Raise `InvalidInputError` if `arr` holds NaN/inf, naming `name`, the count and the first
    one's index, by `axes` (names of the leading axes, e.g. `("trajectory", "step")`) if given."""
    where = first_nonfinite(arr)
    if where is None:
        return arr
    bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
    if axes:
        at = ", ".join(f"{axis} {i}" for axis, i in zip(axes, where))
    else:
        at = f"index {where}" if where else "the value"
    raise InvalidInputError(f"{name} contains {bad} NaN/inf value(s), the first at {at} ({arr[where]})")


def check_array(name: str, value: object, shape: tuple[int | None, ...], *, finite: bool = True,
                axes: tuple[str, ...] | None = None) -> np.ndarray:
    """Return `value` as a float64 numpy array after checking its dtype (module docstring),
    shape and finiteness (`axes` names the axes in the NaN/inf message, see `check_finite`).

    `shape` is a tuple whose entries are ints (must match) or None (any size).
    """
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == shape:
        # the common case of a controller step, checked with the fewest numpy calls
        if finite and not np.isfinite(value).all():
            check_finite(name, value, axes)
        return value
    arr = as_real_array(name, value)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InvalidInputError(f"{name} must have shape {want}, got {arr.shape}")
    if finite:
        check_finite(name, arr, axes)
    return arr


def check_positive(name: str, value: object, *, integer: bool = False) -> float | int:
    """Return `value` after checking that it is a finite number > 0 (an int if `integer`)."""
    if integer:
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
            raise InvalidInputError(f"{name} must be a positive integer, got {value!r}")
        return int(value)
    if isinstance(value, bool | np.bool_ | str | bytes) or np.iscomplexobj(value):
        raise InvalidInputError(f"{name} must be a positive number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise InvalidInputError(f"{name} must be a positive number, got {value!r}") from err
    if not math.isfinite(v) or v <= 0:
        raise InvalidInputError(f"{name} must be a positive finite number, got {value!r}")
    return v


def check_seed(name: str, value: object) -> int:
    """Return `value` as an int after checking that it is an integer in [0, 2^63) (a PRNG seed)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value < 2**63:
        raise InvalidInputError(f"{name} must be a non-negative integer, got {value!r} (at most 2**63 - 1)")
    return int(value)


def check_in_range(name: str, value: object, low: float, high: float, *, low_open: bool = False) -> np.ndarray:
    """Check low <= value <= high elementwise (low < value if `low_open`); return float64 array."""
    arr = as_real_array(name, value)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN/inf")
    below = arr <= low if low_open else arr < low
    if np.any(below) or np.any(arr > high):
        bad = float(arr[below | (arr > high)].ravel()[0])
        interval = f"{'(' if low_open else '['}{low}, {high}]"
        raise InvalidInputError(f"{name} must lie in {interval}, got {bad!r}")
    return arr
