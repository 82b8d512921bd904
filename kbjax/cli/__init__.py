"""The `kbjax` command line: one subcommand module each, registered in `COMMANDS`.

Each subcommand module defines `add_parser(subparsers)` and `run(args)`, and imports jax, numpy
and the parts of kbjax that use them inside `run`, so `kbjax --help`, `kbjax COMMAND --help` and
`kbjax --version` start without them (tests/test_packaging.py checks). Every
command prints one human-readable line on stdout, or with `--json` one JSON object
(`_output.emit`); ranges are `--NAME-range LOW HIGH`. A usage
error (argparse, or `_types.UsageError`) exits with status 2; errors from kbjax (bad input, unreadable files)
print one line `kbjax: error: ...` and exit with status 1; SIGINT exits with 130 and SIGTERM with 143
after one line (`_interrupts`). Outputs are written atomically, so none of these leaves a
half-written file. A deprecated command name (`_names.DEPRECATED_COMMANDS`) prints one line
`kbjax: 'OLD' is deprecated, use 'NEW'` to stderr and runs NEW.
"""

import argparse
import contextlib
import sys
import threading
import traceback

from .. import __version__, runtime
from ..errors import KbjaxError
from . import (
    adaptation_study,
    fit_params,
    generate,
    identify,
    montecarlo,
    openloop_study,
    plan,
    predict,
    reproduce,
    robustness,
    track,
    tracking_study,
    tune,
)
from ._interrupts import begin_exit, exit_now, handle_interrupts, message_of, status_of
from ._names import DEPRECATED_COMMANDS
from ._output import add_json_option
from ._timing import Timings
from ._types import UsageError, split_comma_ranges
from ._workers import exit_with_parent

COMMANDS = [generate, identify, predict, openloop_study, plan, tracking_study, fit_params, track, reproduce,
            montecarlo, adaptation_study, robustness, tune]


EXIT_STATUSES = """exit status:
  0    success
  1    error in the data or at run time (one line `kbjax: error: ...`)
  2    usage error (unknown option, missing or malformed argument, options that contradict each other)
  130  interrupted (SIGINT, Ctrl-C)
  143  terminated (SIGTERM)
"""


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
        epilog=EXIT_STATUSES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"kbjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.add_parser(sub)
    for command in {id(p): p for p in sub.choices.values()}.values():  # an alias shares its parser
        add_json_option(command)
    return parser


def _replace_deprecated_command(argv):
    """`argv` with a deprecated command name (its first argument that is not an option) replaced by
    the new one, after one line on stderr saying so."""
    for i, arg in enumerate(argv):
        if not arg.startswith("-"):
            if arg in DEPRECATED_COMMANDS:
                new = DEPRECATED_COMMANDS[arg]
                print(f"kbjax: {arg!r} is deprecated, use {new!r}", file=sys.stderr)
                return [*argv[:i], new, *argv[i + 1:]]
            break
    return argv


def main(argv=None):
    """Run `kbjax ARGV...`; returns the exit status (`EXIT_STATUSES`).

    Without `argv` this is the `kbjax` program (`sys.argv`, the console script and `python -m
    kbjax`): SIGINT and SIGTERM are handled (`_interrupts.handle_interrupts`), and a run that
    fails or is interrupted ends the process with `os._exit` once its own cleanup has run,
    skipping the interpreter's teardown, which can segfault under a live XLA compilation or
    wait minutes for the other processes of a `jax.distributed` run (see `_interrupts`); an
    unexpected exception prints its traceback first. With
    `argv` (a call from Python) the process's signal handlers are left alone and a
    `KeyboardInterrupt` returns 130."""
    timings = Timings()
    program = argv is None and threading.current_thread() is threading.main_thread()
    parser = build_parser()
    argv = _replace_deprecated_command(split_comma_ranges(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    args.argv = list(argv)  # for commands that start workers
    args.timings = timings
    with handle_interrupts() if program else contextlib.nullcontext():
        if program:
            exit_with_parent()
        try:
            runtime.configure()
            args.run(args)
            return 0
        except KeyboardInterrupt as err:
            if program:
                begin_exit()
            status, line = status_of(err), message_of(err)
        except UsageError as err:
            status, line = 2, f"kbjax {args.command}: error: {err} (see kbjax {args.command} --help)"
        except (KbjaxError, OSError) as err:
            status, line = 1, f"kbjax: error: {err}"
        except Exception:
            if not program:
                raise
            traceback.print_exc()
            status, line = 1, None
        if program:
            exit_now(status, line)
        print(line, file=sys.stderr)
        return status
