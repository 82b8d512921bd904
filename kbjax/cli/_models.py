"""What the commands that read a checkpoint share: the controllers that need a KBM, loading
it, and `--allow-import`."""

import argparse

from ._systems import search_working_directory

ALLOW_IMPORT_HELP = ("let the checkpoint's system class be imported from MODULE (and the modules under it), "
                     "from the working directory or PYTHONPATH; without it, loading imports no module the "
                     "checkpoint names (kbjax's own systems need none; importing runs the module's code: allow "
                     "only modules you trust). Repeatable")

# `--controller` values that run on an identified KBM (and so need `--model`).
KBM_CONTROLLERS = ("kbmpc", "kbmpc-adaptive")


def load_tractor_kbm(path, dt):
    """The tractor-trailer KBM of the checkpoint `path`, checked to be sampled every `dt` s (the
    reference's)."""
    from ..checkpoint import load_model
    from ..errors import InvalidInputError
    from ..systems import TractorTrailer

    model, _ = load_model(path, TractorTrailer())
    if abs(model.dt - dt) > 1e-12:
        raise InvalidInputError(f"the model's dt {model.dt} s differs from the reference's {dt} s")
    return model


def add_allow_import_option(p: argparse.ArgumentParser) -> None:
    """`--allow-import MODULE` (repeatable) on a command that rebuilds a checkpoint's system."""
    p.add_argument("--allow-import", action="append", default=[], metavar="MODULE", help=ALLOW_IMPORT_HELP)


def load_checkpoint(args: argparse.Namespace):
    """`(model, meta)` of the checkpoint `args.model`, its system's module imported only if
    `args.allow_import` names it (`kbjax.checkpoint.load_model`)."""
    from ..checkpoint import load_model

    if args.allow_import:
        search_working_directory()
    return load_model(args.model, allow_import=args.allow_import)
