"""The `kbjax` command line: one subcommand module each, registered in `COMMANDS`.

Each subcommand module defines `add_parser(subparsers)` and `run(args)`. Errors from kbjax
(bad input, unreadable files) print one line `kbjax: error: ...` and exit with status 2; an
interrupted command exits with 130. Outputs are written atomically, so neither leaves a
half-written file.
"""

import argparse
import sys

from ..errors import KbjaxError
from . import evaluate, fit_params, generate, identify, plan, predict, track

COMMANDS = [generate, identify, plan, predict, evaluate, fit_params, track]


def build_parser():
    parser = argparse.ArgumentParser(
        prog="kbjax",
        description="Koopman bilinear identification and K-BMPC for control-affine systems.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.run(args)
    except KeyboardInterrupt:
        print("kbjax: interrupted", file=sys.stderr)
        return 130
    except (KbjaxError, OSError) as err:
        print(f"kbjax: error: {err}", file=sys.stderr)
        return 2
    return 0
