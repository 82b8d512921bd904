"""What identifies a system outside the process that built it: its class's import path, its
constructor fields, and a fingerprint of its dynamics.

A checkpoint records the three (`describe`) so that loading it rebuilds the very system its
lifting was built on (`rebuild`), and refuses, naming the class, a class that cannot be
imported or whose dynamics differ from the recorded ones (`check_fingerprint`): a changed `f`
or `g` would otherwise give a silently different lifting.

The fingerprint is `f(x; p)` and `g(x; p)` at the nominal parameters, at `N_PROBES` probe
states drawn with a fixed seed uniformly in the system's `state_box` (shrunk by
`PROBE_SHRINK` towards its centre, away from singular edges); two systems agree when every
value agrees to `RTOL` relative (plus `ATOL`), which absorbs the last-bit differences between
machines and jax versions but not a changed constant or equation.
"""

import dataclasses
import importlib
import sys
from collections.abc import Collection
from typing import Any

import numpy as np

from ..errors import InvalidInputError
from .base import ControlAffineSystem

__all__ = ["SystemIdentityError", "check_fingerprint", "describe", "fingerprint", "import_path", "load_class_path",
           "may_import", "probe_states", "rebuild"]

N_PROBES, PROBE_SEED, PROBE_SHRINK = 8, 20261217, 0.5
RTOL, ATOL = 1e-9, 1e-12


class SystemIdentityError(InvalidInputError):
    """A recorded system cannot be rebuilt, or its dynamics differ from the recorded ones."""


def import_path(system: ControlAffineSystem) -> str:
    """`"package.module:QualName"` of the system's class."""
    cls = type(system)
    return f"{cls.__module__}:{cls.__qualname__}"


def _fields(system: ControlAffineSystem) -> dict[str, Any]:
    """The constructor fields of `system` as JSON values; `SystemIdentityError` for a field of
    another type (an array, a function), which a checkpoint cannot record."""
    out = {}
    for field in dataclasses.fields(system):
        if not field.init:
            continue
        value = getattr(system, field.name)
        if isinstance(value, bool | int | float | str) or value is None:
            out[field.name] = value
        elif isinstance(value, tuple) and all(isinstance(v, bool | int | float | str) for v in value):
            out[field.name] = list(value)
        elif field.name == "nominal_values":  # ((name, value), ...) of `with_nominal`
            out[field.name] = [[name, float(v)] for name, v in value]
        else:
            raise SystemIdentityError(f"system {import_path(system)}: field {field.name!r} is a "
                                      f"{type(value).__name__}; only numbers, strings and tuples of them can be "
                                      "recorded")
    return out


def probe_states(system: ControlAffineSystem) -> np.ndarray:
    """The probe states `(N_PROBES, n_x)` of the fingerprint."""
    low, high = (np.asarray(b, np.float64) for b in system.state_box())
    centre, half = 0.5 * (low + high), 0.5 * (high - low) * PROBE_SHRINK
    r = np.random.default_rng(PROBE_SEED).uniform(-1.0, 1.0, (N_PROBES, system.n_x))
    return centre + half * r


def fingerprint(system: ControlAffineSystem) -> dict[str, list]:
    """`{"f": (N_PROBES, n_x), "g": (N_PROBES, n_x, m)}` as nested lists: the drift and the
    input matrix at the probe states and the nominal parameters."""
    x = probe_states(system).T
    params = system.nominal_params()
    f = np.asarray(system.drift(x, params), np.float64).T
    g = np.asarray(system.input_matrix(x, params), np.float64)
    g = np.broadcast_to(g[..., None], g.shape + (N_PROBES,)) if g.ndim == 2 else g
    return {"f": f.tolist(), "g": np.moveaxis(g, -1, 0).tolist()}


def describe(system: ControlAffineSystem) -> dict[str, Any]:
    """`{"class": import path, "fields": constructor fields, "fingerprint": ...}`."""
    return {"class": import_path(system), "fields": _fields(system), "fingerprint": fingerprint(system)}


def load_class_path(path: str) -> Any:
    """The object `path = "package.module:QualName"` names: the module imported and the dotted
    name looked up in it. Whatever the import raises propagates (the callers word it)."""
    module_name, _, qualname = path.partition(":")
    obj = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def may_import(module: str, allow_import: Collection[str]) -> bool:
    """Whether `rebuild` may look up a class in `module`: it is imported already (as the modules of
    kbjax's registered systems are, with `kbjax.systems`), or it or a package above it is named
    in `allow_import` (`"mypkg"` allows `mypkg.dynamics`)."""
    return module in sys.modules or any(module == name or module.startswith(name + ".") for name in allow_import)


def rebuild(description: dict[str, Any], allow_import: Collection[str] = ()) -> ControlAffineSystem:
    """The system `describe` recorded: its class looked up and constructed with its fields.

    A recorded class names a module, and importing a module runs its code: the module is
    imported only if `may_import(module, allow_import)`, otherwise `SystemIdentityError` says
    how to allow it. `SystemIdentityError` naming the class, too, if it cannot be imported or
    constructed; the fingerprint is checked by `check_fingerprint`, not here."""
    path = description["class"]
    module = path.partition(":")[0]
    if not may_import(module, allow_import):
        raise SystemIdentityError(
            f"its system class {path} is in the module {module!r}, which is not imported, and loading a checkpoint "
            f"imports no module it names unless allowed (importing runs the module's code): if you trust it, "
            f"allow it (load_model(path, allow_import=[{module!r}]); on the command line --allow-import {module}), "
            "or pass the system itself (load_model(path, system=...))")
    try:
        obj = load_class_path(path)
    except Exception as err:  # an allowed module may fail to import in any way
        raise SystemIdentityError(f"cannot import the system class {path} ({type(err).__name__}: {err}); "
                                  "make it importable (from the working directory or PYTHONPATH), or pass the "
                                  "system itself (load_model(path, system=...))") from None
    if not (isinstance(obj, type) and issubclass(obj, ControlAffineSystem)):
        raise SystemIdentityError(f"{path} is not a kbjax ControlAffineSystem class")
    fields = {k: _tuples(v) for k, v in description["fields"].items()}
    try:
        return obj(**fields)
    except TypeError as err:
        raise SystemIdentityError(f"cannot construct the system {path} with the recorded fields {fields} ({err})"
                                  ) from None


def _tuples(value):
    """`value` with its (nested) JSON lists as tuples."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def check_fingerprint(system: ControlAffineSystem, description: dict[str, Any]) -> ControlAffineSystem:
    """`system` if its dynamics agree with the recorded fingerprint; otherwise a
    `SystemIdentityError` naming the recorded class and `system`'s, and the largest difference."""
    recorded = description["fingerprint"]
    try:
        current = fingerprint(system)
    except Exception as err:  # a user's f or g may fail in any way on the probe points
        raise SystemIdentityError(f"system {import_path(system)}: its dynamics fail on the fingerprint's probe "
                                  f"states ({type(err).__name__}: {err})") from None
    worst = 0.0
    for key in ("f", "g"):
        a, b = np.asarray(recorded[key], np.float64), np.asarray(current[key], np.float64)
        if a.shape != b.shape:
            raise SystemIdentityError(f"system {import_path(system)} has {key} of shape {b.shape[1:]} at a state, "
                                      f"the recorded {description['class']} {a.shape[1:]}")
        if not np.allclose(b, a, rtol=RTOL, atol=ATOL):
            worst = max(worst, float(np.max(np.abs(b - a))))
    if worst > 0.0:
        raise SystemIdentityError(f"system {import_path(system)} has dynamics other than the recorded "
                                  f"{description['class']} (f or g differ by up to {worst:.3g} at the probe states); "
                                  "the lifting would silently differ")
    return system
