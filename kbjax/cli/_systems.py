"""`--system`: a registered name (`kbjax.systems.SYSTEMS`) or a user's class as
`package.module:Class`, imported from the current directory or `sys.path` and built with its
defaults. The parser checks only the form (no jax at `--help`); `resolve_system` imports."""

import os
import re
import sys
from typing import TYPE_CHECKING

from ._names import SYSTEM_NAMES
from ._types import UsageError

if TYPE_CHECKING:
    from ..systems.base import ControlAffineSystem

__all__ = ["SYSTEM_HELP", "resolve_system", "search_working_directory", "system_spec"]

_CLASS_PATH = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")
SYSTEM_HELP = f"one of {', '.join(SYSTEM_NAMES)}, or a class of your own as package.module:Class"


def system_spec(text: str) -> str:
    """argparse type: `text` if it is a registered name or has the form `module:Class`."""
    import argparse

    if text in SYSTEM_NAMES or _CLASS_PATH.match(text):
        return text
    raise argparse.ArgumentTypeError(f"expected {SYSTEM_HELP}, got {text!r}")


def search_working_directory() -> None:
    """Put the working directory on `sys.path` (first) unless it is there: a user's module next
    to their data imports as it does in `python` started there."""
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())


def resolve_system(spec: str) -> "ControlAffineSystem":
    """The system `spec` names, default-constructed; `UsageError` (exit 2) naming the class if
    it cannot be imported, is not a kbjax system, or cannot be built without arguments."""
    from ..systems import ControlAffineSystem, get_system
    from ..systems.identity import load_class_path

    if spec in SYSTEM_NAMES:
        return get_system(spec)
    search_working_directory()
    try:
        obj = load_class_path(spec)
    except Exception as err:  # a user's module may fail to import in any way
        raise UsageError(f"--system {spec}: cannot import it ({type(err).__name__}: {err})") from None
    if not (isinstance(obj, type) and issubclass(obj, ControlAffineSystem)):
        raise UsageError(f"--system {spec} is not a kbjax ControlAffineSystem class")
    try:
        return obj()
    except Exception as err:
        raise UsageError(f"--system {spec}: cannot build it with its defaults ({type(err).__name__}: {err})") from None
