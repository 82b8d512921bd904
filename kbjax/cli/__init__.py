"""The `kbjax` command line: one subcommand module each, registered in `COMMANDS`.

Each subcommand module defines `add_parser(subparsers)` and `run(args)`, and imports jax, numpy
and the parts of kbjax that use them inside `run`, so `kbjax --help`, `kbjax COMMAND --help` and
`kbjax --version` start without them (tests/test_packaging.py checks). Errors from kbjax
(bad input, unreadable files) print one line `kbjax: error: ...` and exit with status 2; an
interrupted command exits with 130. Outputs are written atomically, so neither leaves a
half-written file.
"""

import argparse
import os
import sys

from .. import __version__
from ..errors import KbjaxError
from . import (
    adapt_study,
    compare,
    evaluate,
    fit_params,
    generate,
    identify,
    montecarlo,
    plan,
    predict,
    reproduce,
    robustness,
    track,
)

COMMANDS = [generate, identify, predict, evaluate, plan, compare, fit_params, track, reproduce, montecarlo,
            adapt_study, robustness]


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line (`kbjax COMMAND: error: ...`)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser():
    parser = _Parser(
        prog="kbjax",
        description="Koopman bilinear identification and K-BMPC for control-affine systems.",
    )
    parser.add_argument("--version", action="version", version=f"kbjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def _enable_compilation_cache():
    """Keep XLA's compiled programs across runs (`$KBJAX_CACHE_DIR`, default
    `~/.cache/kbjax/xla`; set it empty to disable): a second `kbjax identify` or `kbjax track`
    then skips most of its compile time."""
    import jax

    path = os.environ.get("KBJAX_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "kbjax", "xla"))
    if path:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for commands that start workers
    _enable_compilation_cache()
    try:
        args.run(args)
    except KeyboardInterrupt:
        print("kbjax: interrupted", file=sys.stderr)
        return 130
    except (KbjaxError, OSError) as err:
        print(f"kbjax: error: {err}", file=sys.stderr)
        return 2
    return 0
