"""Atomic file output: a file is either completely written or not there at all."""

import contextlib
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .errors import InvalidInputError


def check_writable(path):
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


def check_output_dir(path):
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


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds."""
    path = check_writable(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def save_npz(path, **arrays):
    """Write `arrays` to the `.npz` file `path` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def write_text(path, text):
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def load_npz(path, what):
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
