"""The `kbjax` command line: one subcommand module each, registered in `COMMANDS`.

Each subcommand module defines `add_parser(subparsers)` and `run(args)`, and imports the heavy
parts of kbjax (orbax, matplotlib, optax) inside `run`, so `kbjax --help` starts fast. Every
command prints one human-readable line on stdout, or with `--json` one JSON object
(`_output.emit`); ranges are `--NAME-range LOW HIGH`. Errors from kbjax
(bad input, unreadable files) print one line `kbjax: error: ...` and exit with status 2; an
interrupted command exits with 130. Outputs are written atomically, so neither leaves a
half-written file.
"""

import argparse
import os
import sys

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
from ._output import add_json_option
from ._types import split_comma_ranges

COMMANDS = [generate, identify, predict, evaluate, plan, compare, fit_params, track, reproduce, montecarlo,
            adapt_study, robustness]


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line (`kbjax COMMAND: error: ...`)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser():
    parser = _Parser(
        prog="kbjax",
        description="Koopman bilinear identification and K-BMPC for control-affine systems. Every command "
        "prints one human-readable line on stdout, or with --json one JSON object; ranges are given as "
        "--NAME-range LOW HIGH.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.add_parser(sub)
    for command in {id(p): p for p in sub.choices.values()}.values():  # an alias shares its parser
        add_json_option(command)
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
    argv = split_comma_ranges(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = list(argv)  # for commands that start workers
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
