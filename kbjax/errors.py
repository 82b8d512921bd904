"""Exceptions raised by kbjax.

Every error kbjax raises on bad input derives from `KbjaxError`, so callers can catch one type;
the subclasses also derive from the matching built-in (`ValueError`, `OSError`) so ordinary
`except ValueError` code keeps working.
"""

__all__ = [
    "KbjaxError", "InvalidInputError", "DataFileError", "CheckpointError", "OutputError", "ResourceError",
    "RunFailedError",
]


class KbjaxError(Exception):
    """Base class of every kbjax error."""


class InvalidInputError(KbjaxError, ValueError):
    """An argument has the wrong shape, dtype, range, or contains NaN/inf."""


class DataFileError(KbjaxError, ValueError):
    """A data, reference or result file is missing arrays, has wrong shapes, or is corrupt."""


class CheckpointError(KbjaxError, ValueError):
    """A checkpoint is missing, damaged, or incompatible with this library or system."""


class OutputError(KbjaxError, OSError):
    """An output file or checkpoint could not be written (full disk, quota, I/O error); the
    message names the output, `errno` and `filename` are those of the failed write."""

    def __str__(self):
        return str(self.strerror)


class ResourceError(KbjaxError, MemoryError):
    """A job would need more memory than this machine has available (`kbjax.resources`)."""


class RunFailedError(KbjaxError, RuntimeError):
    """A run finished without a usable result (e.g. every QP failed); its output file was
    written with the failure recorded."""
