"""Save and restore identified models with orbax-checkpoint.

A checkpoint is a directory:

- `arrays/`: the model's matrices `A (N, N)`, `B (N, m)`, `H (m, N, N)`, written by orbax;
- `kbjax.json`: everything needed to rebuild the lifting exactly and to check compatibility:
  format version, kbjax version, system name and constants, the nominal system's class import
  path, constructor fields and a fingerprint of its dynamics (`kbjax.systems.identity`: a
  checkpoint of a user's own system rebuilds that system, and one whose class is missing or whose
  `f`/`g` changed is refused), nominal parameters, `rho`, the kept
  observables `[[base, [word...]], ...]`, `dt`, what the data spanned (`KBM.data_domain`, when
  known), the data set's seed and size, the fit report,
  and a SHA-256 of the arrays and of the fields that define the model, so that a damaged or
  edited checkpoint is detected.

A checkpoint runs no code when it is loaded: `load_model` checks its files (format, shapes,
checksum) before it builds anything, and imports no module that `kbjax.json` names unless the
module is imported already or the caller allows it (`allow_import`; `--allow-import` on the
command line): the checksum shows damage, not who wrote the file.

The directory is assembled beside its destination (`.NAME.PID-HOST.XXXXXXXX.tmp`, see
`kbjax.io`), given the mode `os.mkdir` would give it (umask respected), and renamed into place;
an old checkpoint there is first moved aside (the same name plus `.old`) and put back if that
fails, so a failed save leaves the previous checkpoint. A writer killed between the two renames
leaves `NAME` absent and the previous checkpoint aside: the next `load_model` or `save_model` of
`NAME` moves it back, and the next `save_model` removes what killed writers left.
"""

import contextlib
import errno
import hashlib
import json
import logging
import os
import shutil
import sys
import tempfile
import threading
from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from . import __version__
from .errors import CheckpointError, InvalidInputError, OutputError
from .io import failed_writes_named, output_mode, remove_stale_temporaries, stale_temporaries, temporary_prefix
from .lifting import Lifting, Observable, raw_observables
from .models import KBM, DataDomain
from .systems import get_system
from .systems.identity import SystemIdentityError, check_fingerprint, describe, rebuild

if TYPE_CHECKING:
    from .systems.base import ControlAffineSystem

__all__ = ["FORMAT_VERSION", "check_checkpoint_path", "load_model", "save_model"]

FORMAT_VERSION = 1


_DIGESTED_FIELDS = ("system", "system_constants", "rho", "n_raw", "N", "observables", "dt", "nominal_system",
                    "data_domain")


def _digest(arrays, meta):
    """SHA-256 of the matrices and of the fields that define the model (an edited `dt` or a
    swapped observable must not load silently); a field an older checkpoint lacks
    (`nominal_system`, `data_domain`) is left out, so its digest is what it was."""
    h = hashlib.sha256(json.dumps({k: meta[k] for k in _DIGESTED_FIELDS if k in meta}, sort_keys=True).encode())
    for name in ("A", "B", "H"):
        a = np.ascontiguousarray(np.asarray(arrays[name], np.float64))
        h.update(name.encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def _system_constants(system):
    return {k: float(v) for k, v in vars(system).items() if isinstance(v, int | float)}


_REQUIRED_FIELDS = ("format_version", "system", "rho", "n_raw", "N", "observables", "dt", "sha256")


def _not_a_checkpoint(path):
    """Why the directory `path` is not a complete kbjax checkpoint (one that holds exactly
    `kbjax.json`, with kbjax's fields, and `arrays/`), or `None` if it is one. Cheap: lists the
    directory and parses `kbjax.json`, without reading the arrays."""
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
    unexpected = [e for e in entries if e not in ("kbjax.json", "arrays/")]
    if unexpected:
        more = f" and {len(unexpected) - 5} more" if len(unexpected) > 5 else ""
        return f"it holds {', '.join(map(repr, unexpected[:5]))}{more} besides kbjax.json and arrays/"
    missing = sorted({"kbjax.json", "arrays/"} - set(entries))
    if missing:
        return f"it lacks {' and '.join(repr(m) for m in missing)}"
    try:
        meta = json.loads((path / "kbjax.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return f"its kbjax.json is not readable JSON ({err})"
    absent = [k for k in _REQUIRED_FIELDS if k not in meta] if isinstance(meta, dict) else list(_REQUIRED_FIELDS)
    if absent:
        return f"its kbjax.json lacks kbjax's fields {absent}"
    return None


def check_checkpoint_path(path: str | os.PathLike) -> Path:
    """Raise `CheckpointError` unless a checkpoint can be written to `path`: its parent is a
    writable directory, and `path` is absent, an empty directory, or a complete kbjax checkpoint
    with nothing else inside it (which `save_model` replaces). Any other directory is refused,
    naming what is in it, and kept. Returns the absolute path."""
    path = Path(path).absolute()
    if not path.parent.is_dir():
        raise CheckpointError(f"checkpoint parent directory {str(path.parent)!r} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise CheckpointError(f"checkpoint parent directory {str(path.parent)!r} is not writable")
    if path.is_symlink():
        raise CheckpointError(f"checkpoint path {str(path)!r} is a symbolic link; it is not replaced")
    if path.exists() and not path.is_dir():
        raise CheckpointError(f"checkpoint path {str(path)!r} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()):
        reason = _not_a_checkpoint(path)
        if reason is not None:
            raise CheckpointError(f"checkpoint path {str(path)!r} is a directory that is not a kbjax checkpoint; "
                                  f"it is not replaced ({reason})")
    return path


def save_model(path: str | os.PathLike, model: KBM, info: dict[str, Any] | None = None) -> Path:
    """Write `model` (a `KBM`) to the checkpoint directory `path` (replaced if it is one; see
    `check_checkpoint_path`). Returns the absolute path.

    An interrupt (KeyboardInterrupt, or any exception) during the save removes what it wrote,
    keeps the previous checkpoint and re-raises; a full disk or another failed write raises
    `OutputError` naming `path`.

    `info` is a dict stored alongside (e.g. the data set's `seed` and `n_trajectories`, and
    the identification report).
    """
    if not isinstance(model, KBM):
        raise InvalidInputError(f"model must be a KBM, got {type(model).__name__}")
    path = Path(path).absolute()
    _restore_interrupted_swap(path)
    path = check_checkpoint_path(path)
    remove_stale_temporaries(path)
    arrays = {"A": np.asarray(model.A), "B": np.asarray(model.B), "H": np.asarray(model.H)}
    lifting = model.lifting
    meta = {
        "format_version": FORMAT_VERSION,
        "kbjax_version": __version__,
        "model": "KBM",
        "system": lifting.system.name,
        "system_constants": _system_constants(lifting.system),
        "nominal_system": describe(lifting.system),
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
    if model.data_domain is not None:
        meta["data_domain"] = model.data_domain.to_json()
    meta["sha256"] = _digest(arrays, meta)
    _write_checkpoint(path, arrays, meta)
    return path


def _write_checkpoint(path, arrays, meta):
    with failed_writes_named(path):
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=temporary_prefix(path), suffix=".tmp"))
    old = None
    try:
        _run_orbax(lambda: _save_arrays(tmp / "arrays", arrays, path))
        with failed_writes_named(path):
            (tmp / "kbjax.json").write_text(json.dumps(meta, indent=1))
        os.chmod(tmp, output_mode(directory=True))
        if path.exists():
            old = tmp.with_name(tmp.name + ".old")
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


def _orbax_write_error(err, path):
    """The `OutputError` naming the checkpoint `path` for orbax's failure `err` (tensorstore
    reports a full disk as RESOURCE_EXHAUSTED, in a message of several hundred lines)."""
    text = str(err)
    if any(s in text for s in ("RESOURCE_EXHAUSTED", "No space left on device", "os_error_code='28'")):
        return OutputError(errno.ENOSPC, f"no space left on device writing {str(path)!r}", str(path))
    first_line = (text.splitlines() or [""])[0][:300]
    return OutputError(getattr(err, "errno", None), f"cannot write checkpoint {str(path)!r} "
                       f"({type(err).__name__}: {first_line})", str(path))


def _save_arrays(directory, arrays, path):
    """orbax's save of `arrays` to `directory`; its failures as an `OutputError` naming `path`."""
    try:
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(directory, arrays)
            ckpt.wait_until_finished()
    except Exception as err:
        raise _orbax_write_error(err, path) from err


def _run_orbax(work):
    """`work()` run to completion in a worker thread, its result returned or its exception raised.

    orbax writes from background threads of its own: were the caller interrupted inside orbax
    (Ctrl-C, or the exception a SIGTERM handler raises), those threads would go on writing into a
    directory the caller is removing and log pages of tracebacks. Here the caller waits outside
    orbax; on an interrupt it still waits for the worker (ignoring further interrupts: a save
    takes as long as its writes) and then re-raises, so the caller's cleanup runs on a quiet
    directory. orbax's log messages are silenced meanwhile: its errors reach the caller as the
    exception.
    """
    _ignore_closed_event_loop_callbacks()
    done, outcome = threading.Event(), {}

    def target():
        try:
            outcome["result"] = work()
        except BaseException as err:  # handed to the caller below
            outcome["error"] = err
        finally:
            done.set()

    absl = logging.getLogger("absl")
    was_disabled, absl.disabled = absl.disabled, True
    try:
        threading.Thread(target=target, name="kbjax-orbax", daemon=True).start()
        try:
            done.wait()
        except BaseException:
            while not done.is_set():
                with contextlib.suppress(BaseException):
                    done.wait()
            raise
    finally:
        absl.disabled = was_disabled
    if "error" in outcome:
        raise outcome.pop("error")
    return outcome["result"]


def _ignore_closed_event_loop_callbacks():
    """Drop the `RuntimeError('Event loop is closed')` that tensorstore reports as an unraisable
    exception when a write finishes after orbax closed the event loop of a failed save. Installed
    once per process, in front of the hook that was there; every other report goes to that hook."""
    hook = sys.unraisablehook
    if getattr(hook, "kbjax_filter", False):
        return

    def filtered(report):
        if isinstance(report.exc_value, RuntimeError) and str(report.exc_value) == "Event loop is closed":
            return
        hook(report)

    filtered.kbjax_filter = True
    sys.unraisablehook = filtered


def _restore_interrupted_swap(path):
    """Move back the previous checkpoint of `path` if a save died between its two renames: `path`
    is absent or an empty directory and a dead writer's aside copy (`.NAME.PID-HOST.X.tmp.old`,
    a complete checkpoint) lies beside it; the newest one if there are several."""
    try:
        if path.is_symlink() or (path.exists() and (not path.is_dir() or any(path.iterdir()))):
            return
    except OSError:
        return
    asides = [p for p in stale_temporaries(path) if p.name.endswith(".old") and p.is_dir()
              and _not_a_checkpoint(p) is None]
    if asides:
        with contextlib.suppress(OSError):  # a concurrent reader restored it first
            os.replace(max(asides, key=lambda p: p.stat().st_ctime), path)


def _nominal_system(path, meta, system, allow_import):
    """The checkpoint's nominal system: `system` if given, else rebuilt from its record (its
    module imported only as `kbjax.systems.identity.may_import` permits) or, in an older
    checkpoint without one, the registered system of its name; its constants and then its
    dynamics (against the recorded fingerprint, when there is one) checked."""
    description = meta.get("nominal_system")
    try:
        if description is None:
            system = get_system(meta["system"]) if system is None else system
        elif not isinstance(description, dict) or not {"class", "fields", "fingerprint"} <= set(description):
            raise CheckpointError(f"checkpoint {str(path)!r} has a damaged kbjax.json (nominal_system)")
        elif system is None:
            system = rebuild(description, allow_import)
            if system.name != meta["system"]:
                raise CheckpointError(f"checkpoint {str(path)!r} has a damaged kbjax.json: system {meta['system']!r} "
                                      f"but its class {description['class']} is {system.name!r}")
        if _system_constants(system) != meta.get("system_constants"):
            raise CheckpointError(f"checkpoint {str(path)!r} was identified for other {meta['system']} constants "
                                  f"{meta.get('system_constants')}")
        return system if description is None else check_fingerprint(system, description)
    except (SystemIdentityError, InvalidInputError) as err:
        raise CheckpointError(f"checkpoint {str(path)!r}: {err}") from None


def _read_meta(path):
    """`(meta, (rho, n_raw, N, dt, observables))` of the checkpoint `path`'s `kbjax.json`, its
    fields' types and its format checked."""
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
    return meta, (rho, n_raw, n_kept, dt, observables)


def _read_arrays(path, meta, N):
    """The checkpoint `path`'s matrices `A (N, N)`, `B (N, m)`, `H (m, N, N)`, their shapes and
    their checksum (with `meta`'s model fields) checked; `m` is `B`'s."""
    try:
        with ocp.StandardCheckpointer() as ckpt:
            arrays = ckpt.restore(path / "arrays")
    except Exception as err:  # orbax/tensorstore raise many types for damaged files
        reason = f"{type(err).__name__}: {err}"
        raise CheckpointError(f"checkpoint {str(path)!r}: cannot read its arrays ({reason})") from None
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    m = arrays["B"].shape[-1] if "B" in arrays and arrays["B"].ndim == 2 else None
    for k, shape in {"A": (N, N), "B": (N, m), "H": (m, N, N)}.items():
        if m is None or k not in arrays or arrays[k].shape != shape:
            raise CheckpointError(f"checkpoint {str(path)!r}: array {k} missing or not of shape "
                                  f"{shape if m is not None else '(N, m)'}")
    if _digest(arrays, meta) != meta.get("sha256"):
        raise CheckpointError(f"checkpoint {str(path)!r}: arrays or model fields do not match their checksum "
                              "(damaged or edited)")
    return arrays


def load_model(path: str | os.PathLike, system: "ControlAffineSystem | None" = None, *,
               allow_import: Collection[str] = ()) -> tuple[KBM, dict[str, Any]]:
    """Restore a `KBM` from `path`; returns `(model, meta)`. If a save of `path` was killed
    while the previous checkpoint was moved aside, that checkpoint is moved back first.

    **Arguments:**

    - `path`: the checkpoint directory.
    - `system`: the nominal system to rebuild the lifting on, checked against the record;
      `None` rebuilds the recorded one.
    - `allow_import`: module names (a package allows its submodules) whose import the checkpoint
      may cause.

    A checkpoint runs no code on load: its files are checked (format, shapes, checksum) before
    anything else, and the recorded system class (`"module:Class"`) is rebuilt only from a
    module that is imported already (kbjax's registered systems are) or named in
    `allow_import`; a checkpoint of a user's own system loads after `import module`, with
    `allow_import=["module"]`, or with `system=` its system. The rebuilt system's dynamics are
    checked against the recorded fingerprint; checkpoints written before kbjax recorded these
    look the system up by name (`kbjax.systems.get_system`).

    Raises `CheckpointError` if the directory is missing or damaged, was written by an
    incompatible format or for another system (`system`, if given), its system class is in a
    module neither imported nor allowed, cannot be imported or has other dynamics than
    recorded, or its arrays do not match their recorded shapes and checksum.
    """
    path = Path(path).absolute()
    _restore_interrupted_swap(path)
    meta, (rho, n_raw, n_kept, dt, observables) = _read_meta(path)
    arrays = _read_arrays(path, meta, len(observables))
    name = meta["system"]
    if system is not None and system.name != name:
        raise CheckpointError(f"checkpoint {str(path)!r} is for system {name!r}, not {system.name!r}")
    system = _nominal_system(path, meta, system, allow_import)
    raw = set(raw_observables(system, rho)) if rho >= 0 else set()
    outputs = tuple(Observable(i, ()) for i in range(system.n_y))
    if not (len(raw) == n_raw and len(observables) == n_kept and observables[: system.n_y] == outputs
            and set(observables) <= raw and arrays["B"].shape[1] == system.n_u):
        raise CheckpointError(f"checkpoint {str(path)!r}: kbjax.json's rho, n_raw, N and observables or its "
                              f"arrays' shapes are inconsistent for system {name!r} (damaged or edited)")
    try:
        recorded = meta.get("data_domain")
        data_domain = None if recorded is None else DataDomain.from_json(recorded, system.n_x, system.n_u)
    except InvalidInputError as err:
        raise CheckpointError(f"checkpoint {str(path)!r} has a damaged kbjax.json: {err}") from None
    lifting = Lifting(system, rho, observables, n_raw)
    model = KBM(jnp.asarray(arrays["A"]), jnp.asarray(arrays["B"]), jnp.asarray(arrays["H"]), lifting, dt, data_domain)
    return model, meta
