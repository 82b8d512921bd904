"""Save and restore identified models with orbax-checkpoint.

A checkpoint is a directory:

- `arrays/`: the model's matrices `A (N, N)`, `B (N, m)`, `H (m, N, N)`, written by orbax;
- `kbjax.json`: everything needed to rebuild the lifting exactly and to check compatibility:
  format version, kbjax version, system name and constants, nominal parameters, `rho`, the kept
  observables `[[base, [word...]], ...]`, `dt`, the data set's seed and size, the fit report,
  and a SHA-256 of the arrays and of the fields that define the model, so that a damaged or
  edited checkpoint is detected.

The directory is assembled beside its destination and renamed into place (an old checkpoint
there is moved aside first and restored if that fails), so a checkpoint is either complete or
absent, and a failed save leaves the previous one.
"""

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from . import __version__
from .errors import CheckpointError, InvalidInputError
from .lifting import Lifting, Observable, raw_observables
from .models import KBM
from .systems import get_system

FORMAT_VERSION = 1


_DIGESTED_FIELDS = ("system", "system_constants", "rho", "n_raw", "N", "observables", "dt")


def _digest(arrays, meta):
    """SHA-256 of the matrices and of the fields that define the model (an edited `dt` or a
    swapped observable must not load silently)."""
    h = hashlib.sha256(json.dumps({k: meta[k] for k in _DIGESTED_FIELDS}, sort_keys=True).encode())
    for name in ("A", "B", "H"):
        a = np.ascontiguousarray(np.asarray(arrays[name], np.float64))
        h.update(name.encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def _system_constants(system):
    return {k: float(v) for k, v in vars(system).items() if isinstance(v, int | float)}


def check_checkpoint_path(path):
    """Raise `CheckpointError` unless a checkpoint can be written to `path`: its parent is a
    writable directory, and `path` is absent, an empty directory, or a kbjax checkpoint (which
    `save_model` replaces; any other directory is kept). Returns the absolute path."""
    path = Path(path).absolute()
    if not path.parent.is_dir():
        raise CheckpointError(f"checkpoint parent directory {str(path.parent)!r} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise CheckpointError(f"checkpoint parent directory {str(path.parent)!r} is not writable")
    if path.exists() and not path.is_dir():
        raise CheckpointError(f"checkpoint path {str(path)!r} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not (path / "kbjax.json").is_file():
        raise CheckpointError(f"checkpoint path {str(path)!r} is a directory that is not a kbjax checkpoint; "
                              "it is not replaced")
    return path


def save_model(path, model, info=None):
    """Write `model` (a `KBM`) to the checkpoint directory `path` (replaced if it is one; see
    `check_checkpoint_path`).

    `info` is a dict stored alongside (e.g. the data set's `seed` and `n_trajectories`, and
    the identification report).
    """
    if not isinstance(model, KBM):
        raise InvalidInputError(f"model must be a KBM, got {type(model).__name__}")
    path = check_checkpoint_path(path)
    arrays = {"A": np.asarray(model.A), "B": np.asarray(model.B), "H": np.asarray(model.H)}
    lifting = model.lifting
    meta = {
        "format_version": FORMAT_VERSION,
        "kbjax_version": __version__,
        "model": "KBM",
        "system": lifting.system.name,
        "system_constants": _system_constants(lifting.system),
        "nominal_params": {k: float(getattr(lifting.system.nominal_params(), k))
                           for k in lifting.system.param_names},
        "rho": lifting.rho,
        "n_raw": lifting.n_raw,
        "N": lifting.N,
        "observables": [[o.base, list(o.word)] for o in lifting.observables],
        "observable_names": lifting.names(),
        "dt": model.dt,
        "info": info or {},
    }
    meta["sha256"] = _digest(arrays, meta)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    try:
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp / "arrays", arrays)
            ckpt.wait_until_finished()
        (tmp / "kbjax.json").write_text(json.dumps(meta, indent=1))
        # The old checkpoint is moved aside, not deleted, until the new one is in place: a
        # failed rename puts it back.
        old = tmp.with_name(tmp.name + ".old") if path.exists() else None
        if old is not None:
            os.replace(path, old)
        try:
            os.replace(tmp, path)
        except BaseException:
            if old is not None:
                os.replace(old, path)
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return path


def load_model(path, system=None):
    """Restore a `KBM` from `path`; returns `(model, meta)`.

    Raises `CheckpointError` if the directory is missing or damaged, was written by an
    incompatible format or for another system (`system`, if given), or its arrays do not
    match their recorded shapes and checksum.
    """
    path = Path(path).absolute()
    meta_file = path / "kbjax.json"
    if not meta_file.is_file():
        raise CheckpointError(f"{str(path)!r} is not a kbjax checkpoint (no kbjax.json)")
    try:
        meta = json.loads(meta_file.read_text())
        fmt, name = meta["format_version"], meta["system"]
        if not isinstance(name, str):
            raise TypeError(f"system {name!r} is not a name")
        rho, n_raw, n_kept, dt = int(meta["rho"]), int(meta["n_raw"]), int(meta["N"]), float(meta["dt"])
        observables = tuple(Observable(int(b), tuple(int(i) for i in w)) for b, w in meta["observables"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {str(path)!r} has a damaged kbjax.json ({err})") from None
    if type(fmt) is not int or fmt != FORMAT_VERSION:  # not `==`: the string "1" or 1.0 is no format
        kind = "" if type(fmt) is int else f" ({type(fmt).__name__}, not int)"
        raise CheckpointError(f"checkpoint {str(path)!r} has format {fmt!r}{kind}; this kbjax reads {FORMAT_VERSION}")
    if system is not None and system.name != name:
        raise CheckpointError(f"checkpoint {str(path)!r} is for system {name!r}, not {system.name!r}")
    if system is None:
        try:
            system = get_system(name)
        except InvalidInputError as err:
            raise CheckpointError(f"checkpoint {str(path)!r}: {err}") from None
    if _system_constants(system) != meta.get("system_constants"):
        raise CheckpointError(f"checkpoint {str(path)!r} was identified for other {name} constants "
                              f"{meta.get('system_constants')}")
    raw = set(raw_observables(system, rho)) if rho >= 0 else set()
    outputs = tuple(Observable(i, ()) for i in range(system.n_y))
    if not (len(raw) == n_raw and len(observables) == n_kept and observables[: system.n_y] == outputs
            and set(observables) <= raw):
        raise CheckpointError(f"checkpoint {str(path)!r}: kbjax.json's rho, n_raw, N and observables are "
                              f"inconsistent for system {name!r} (damaged or edited)")
    try:
        with ocp.StandardCheckpointer() as ckpt:
            arrays = ckpt.restore(path / "arrays")
    except Exception as err:  # orbax/tensorstore raise many types for damaged files
        reason = f"{type(err).__name__}: {err}"
        raise CheckpointError(f"checkpoint {str(path)!r}: cannot read its arrays ({reason})") from None
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    N, m = len(observables), system.n_u
    shapes = {"A": (N, N), "B": (N, m), "H": (m, N, N)}
    for k, shape in shapes.items():
        if k not in arrays or arrays[k].shape != shape:
            raise CheckpointError(f"checkpoint {str(path)!r}: array {k} missing or not of shape {shape}")
    if _digest(arrays, meta) != meta.get("sha256"):
        raise CheckpointError(f"checkpoint {str(path)!r}: arrays or model fields do not match their checksum "
                              "(damaged or edited)")
    lifting = Lifting(system, rho, observables, n_raw)
    model = KBM(jnp.asarray(arrays["A"]), jnp.asarray(arrays["B"]), jnp.asarray(arrays["H"]), lifting, dt)
    return model, meta
