"""Atomic file output: a file is either completely written or not there at all.

An output is written to a temporary beside it, `.NAME.PID-HOST.XXXXXXXX.tmp` (`PID` the
writer's process id, `HOST` a tag of its host name), and renamed onto `NAME` when complete. A
writer killed before the rename leaves its temporary behind; the next write to the same `NAME`
removes it (`stale_temporaries`): only names of exactly that pattern for that target, written on
this host by a process that is no longer running. A live writer's temporary, another host's, and
every other file are left alone. The output gets the mode an ordinary `open()` would give it
(`output_mode`), not the temporary's 0600.
"""

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .errors import InvalidInputError, KbjaxError, OutputError

__all__ = [
    "check_writable", "check_output_dir", "failed_writes_named", "output_mode", "temporary_prefix",
    "stale_temporaries", "remove_stale_temporaries", "atomic_path", "save_npz", "write_text", "load_npz",
    "NON_FINITE_KEY", "strict_json", "write_json", "file_digest",
]


def check_writable(path: str | os.PathLike) -> Path:
    """Raise `InvalidInputError` unless `path`'s directory exists and is writable."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise InvalidInputError(f"output path {str(path)!r} is a directory")
    if not parent.is_dir():
        raise InvalidInputError(f"output directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise InvalidInputError(f"output directory {str(parent)!r} is not writable")
    return path


def check_output_dir(path: str | os.PathLike) -> Path:
    """Raise `InvalidInputError` unless `path` is a writable directory or can be created as one
    (not a file; its nearest existing ancestor a writable directory). Returns `path`."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InvalidInputError(f"output directory {str(path)!r} exists and is not a directory")
    existing = path.absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InvalidInputError(f"output directory {str(path)!r} cannot be created: {str(existing)!r} is a file")
    if not os.access(existing, os.W_OK):
        raise InvalidInputError(f"output directory {str(existing)!r} is not writable")
    return path


_FAILED_WRITES = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO}


@contextlib.contextmanager
def failed_writes_named(path: str | os.PathLike) -> Iterator[None]:
    """Re-raise an `OSError` of a failed write inside the block (no space left on the device,
    disk quota exceeded, file too large, I/O error), which names no file or a temporary one,
    as an `OutputError` naming `path`: e.g. "no space left on device writing 'out.npz'"."""
    try:
        yield
    except OSError as err:
        if isinstance(err, KbjaxError) or err.errno not in _FAILED_WRITES:
            raise
        reason = os.strerror(err.errno)
        raise OutputError(err.errno, f"{reason[0].lower()}{reason[1:]} writing {str(path)!r}", str(path)) from err


def _umask():
    """The process's umask. Linux reports it in /proc/self/status; elsewhere it is read by setting
    and restoring it (`os.umask` has no read-only form), which is process-global: a thread that
    creates a file in between would create it under the placeholder 0o022."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def output_mode(directory: bool = False) -> int:
    """The permission bits a new file (`open()`: 0o666) or directory (`os.mkdir`: 0o777) gets
    under the current umask; given to outputs written atomically, whose temporaries are created
    0o600 (`mkstemp`) or 0o700 (`mkdtemp`)."""
    return (0o777 if directory else 0o666) & ~_umask()


_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


def temporary_prefix(path: str | os.PathLike) -> str:
    """The prefix of this process's temporaries for the target `path`
    (`.NAME.PID-HOST.`, for `tempfile.mkstemp`/`mkdtemp` with the suffix `.tmp`)."""
    return f".{Path(path).name}.{os.getpid()}-{_HOST}."


def _process_is_running(pid):
    if pid <= 0 or os.name != "posix":  # os.kill(pid, 0) would signal a group, or kill on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """The temporaries (`.NAME.PID-HOST.XXXXXXXX.tmp`, and `....tmp.old` aside checkpoints) that
    writers of `path` left beside it and that no running process owns: written on this host by a
    process id that is not running now (a reused process id keeps its temporary until that
    process ends). Symbolic links are never listed. Sorted by name."""
    path = Path(path).absolute()
    pattern = re.compile(rf"\.{re.escape(path.name)}\.(\d+)-{_HOST}\.[a-z0-9_]+\.tmp(\.old)?")
    try:
        names = os.listdir(path.parent)
    except OSError:
        return []
    stale = []
    for name in sorted(names):
        match = pattern.fullmatch(name)
        if match and not _process_is_running(int(match[1])) and not (path.parent / name).is_symlink():
            stale.append(path.parent / name)
    return stale


def remove_stale_temporaries(path: str | os.PathLike) -> None:
    """Remove `stale_temporaries(path)`: files, and directories with what is in them."""
    for tmp in stale_temporaries(path):
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):  # a concurrent writer removed it first
                tmp.unlink()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.
    Stale temporaries of `path` left by killed writers are removed first; a full disk (or
    another failed write) raises `OutputError` naming `path`, and leaves no temporary."""
    path = check_writable(path)
    remove_stale_temporaries(path)
    with failed_writes_named(path):
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temporary_prefix(path), suffix=".tmp")
    os.close(fd)
    try:
        with failed_writes_named(path):
            yield Path(tmp)
            os.chmod(tmp, output_mode())
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Write `arrays` to the `.npz` file `path` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def load_npz(path: str | os.PathLike, what: str) -> dict[str, np.ndarray]:
    """All arrays of the `.npz` file `path` as a dict; `DataFileError` naming `what` (e.g.
    "data file") if it is missing or not a readable `.npz` file."""
    from .errors import DataFileError

    name = f"{what} {str(path)!r}"
    if Path(path).is_file() and not zipfile.is_zipfile(path):  # np.load would say "pickled data"
        raise DataFileError(f"{name} is not a readable .npz file: it is not a zip archive of arrays")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise DataFileError(f"{name} does not exist") from None
    except Exception as err:  # zipfile/pickle/OS errors: a corrupt or foreign file
        raise DataFileError(f"{name} is not a readable .npz file ({err})") from None


NON_FINITE_KEY = "non_finite_written_as_null"


def strict_json(obj: object, indent: int | None = None) -> str:
    """`obj` as standard JSON text (RFC 8259: no `NaN`, `Infinity`), for every output file.

    numpy and jax scalars and arrays become numbers and lists, paths strings. A non-finite float is written
    as `null`; if `obj` is a dict, its key `non_finite_written_as_null` then lists where
    (`"metrics.e_x0y0"`, `"errors[3]"`), so a reader can tell a missing value from a failed one.
    """
    where = []

    def clean(value, path):
        if isinstance(value, dict):
            return {k: clean(v, f"{path}.{k}" if path else str(k)) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [clean(v, f"{path}[{i}]") for i, v in enumerate(value)]
        if hasattr(value, "__array__") and not isinstance(value, str | bytes | bool | int | float):
            array = np.asarray(value)
            return clean(array.tolist() if array.ndim else array.item(), path)
        if isinstance(value, os.PathLike):
            return os.fspath(value)
        if isinstance(value, float) and not np.isfinite(value):
            where.append(path)
            return None
        return value

    data = clean(obj, "")
    if where and isinstance(data, dict):
        data[NON_FINITE_KEY] = where
    return json.dumps(data, indent=indent, allow_nan=False)


def write_json(path: str | os.PathLike, obj: object, indent: int = 1) -> None:
    """Write `strict_json(obj, indent)` and a final newline to `path` atomically."""
    write_text(path, strict_json(obj, indent) + "\n")


def file_digest(path: str | os.PathLike) -> str:
    """The sha256 of the file `path` (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
