"""What the commands that read a checkpoint share: the controllers that need a KBM, the
system, KBM and reference of a closed-loop run (`--system`, else the system `--model`'s
checkpoint records, else the tractor-trailer), and `--allow-import`."""

import argparse
from typing import TYPE_CHECKING

from ._systems import search_working_directory

if TYPE_CHECKING:
    from ..models import KBM
    from ..planning import Reference
    from ..systems.base import ControlAffineSystem

ALLOW_IMPORT_HELP = ("let the checkpoint's system class be imported from MODULE (and the modules under it), "
                     "from the working directory or PYTHONPATH; without it, loading imports no module the "
                     "checkpoint names (kbjax's own systems need none; importing runs the module's code: allow "
                     "only modules you trust). Repeatable")

# `--controller` values that run on an identified KBM (and so need `--model`).
KBM_CONTROLLERS = ("kbmpc", "kbmpc-adaptive")


def load_run(spec: str | None, model_path: str | None,
             reference_path: str) -> tuple["ControlAffineSystem", "KBM | None", "Reference"]:
    """`(system, kbm, reference)` of a closed-loop command. The system is `--system` `spec`
    (`_systems.resolve_system`) if given, else the one the checkpoint `model_path` records, else
    the tractor-trailer; `kbm` is the checkpoint's KBM (`None` without `model_path`; with both,
    the checkpoint must be of `spec`'s system), its system the one returned; the reference is
    checked against the system's outputs and the KBM's sampling time."""
    from ..checkpoint import load_model
    from ..errors import InvalidInputError
    from ..planning import load_reference
    from ..systems import TractorTrailer
    from ._systems import resolve_system

    nominal = None if spec is None else resolve_system(spec)
    kbm = None if model_path is None else load_model(model_path, nominal)[0]
    system = kbm.lifting.system if kbm is not None else TractorTrailer() if nominal is None else nominal
    reference = load_reference(reference_path, system=system)
    if kbm is not None and abs(kbm.dt - reference.dt) > 1e-12:
        raise InvalidInputError(f"the model's dt {kbm.dt} s differs from the reference's {reference.dt} s")
    return system, kbm, reference


def add_allow_import_option(p: argparse.ArgumentParser) -> None:
    """`--allow-import MODULE` (repeatable) on a command that rebuilds a checkpoint's system."""
    p.add_argument("--allow-import", action="append", default=[], metavar="MODULE", help=ALLOW_IMPORT_HELP)


def load_checkpoint(args: argparse.Namespace) -> tuple["KBM", dict]:
    """`(model, meta)` of the checkpoint `args.model`, its system's module imported only if
    `args.allow_import` names it (`kbjax.checkpoint.load_model`)."""
    from ..checkpoint import load_model

    if args.allow_import:
        search_working_directory()
    return load_model(args.model, allow_import=args.allow_import)
