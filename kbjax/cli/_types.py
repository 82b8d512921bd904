"""argparse types that reject bad numbers with a one-line message."""

import argparse
import math
import re
import sys
from typing import TYPE_CHECKING, Any

from ..errors import InvalidInputError
from ..resources import DT_RANGE, MAX_HORIZON, MAX_ORDER

if TYPE_CHECKING:
    from ..mpc import MPCConfig


class UsageError(InvalidInputError):
    """Options that contradict each other or a value argparse cannot check alone: a usage error
    (exit status 2, as argparse's own), not a data error (1)."""


def _number(kind, minimum, strict, what, maximum=math.inf):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if ((kind is float and not math.isfinite(value)) or value < minimum or (strict and value == minimum)
                or value > maximum):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = what.replace(" ", "_")
    return parse


positive_int = _number(int, 0, True, "a positive integer")
nonnegative_int = _number(int, 0, False, "a non-negative integer")
positive_float = _number(float, 0.0, True, "a positive finite number")
nonnegative_float = _number(float, 0.0, False, "a finite number >= 0")
order = _number(int, 0, False, f"an integer order in [0, {MAX_ORDER}]", MAX_ORDER)
horizon = _number(int, 0, True, f"a horizon in [1, {MAX_HORIZON}] steps", MAX_HORIZON)
prediction_length = _number(int, 0, True, f"a prediction length in [1, {MAX_HORIZON}] steps", MAX_HORIZON)
_positive_moves = _number(int, 0, True, "'auto', 'full' or a positive number of input moves")


def moves(text: str) -> str | int:
    """`--moves`: `auto`, `full` or a positive number of input moves (`MPCConfig.moves`)."""
    return text if text in ("auto", "full") else _positive_moves(text)


def mpc_config(horizon: int, moves: str | int) -> "MPCConfig":
    """`MPCConfig(horizon=horizon, moves=moves)`; moves that do not fit the horizon are a usage error."""
    from ..mpc import MPCConfig

    try:
        return MPCConfig(horizon=horizon, moves=moves)
    except InvalidInputError as e:
        raise UsageError(f"--moves: {e}") from None


MOVES_HELP = ("input moves over the horizon (move blocking, kbjax.mpc.problem): auto (default: full resolution up "
              "to 20 steps, 12 moves beyond), full, or a number <= --horizon")


def add_relift_option(parser: argparse.ArgumentParser) -> None:
    """`--relift / --no-relift` (`kbmpc(relift=...)`); not given: `None`, the rule by horizon."""
    parser.add_argument("--relift", action=argparse.BooleanOptionalAction, default=None,
                        help="kbmpc: predict with the re-lifted KBM (kbjax.relifted: the predicted state lifted "
                        "again at every step) or, with --no-relift, in the lifted space (the paper's K-BMPC); "
                        "default: lifted up to 20 steps, re-lifted beyond")


def check_relift(relift: bool | None, horizon: int, runs_kbmpc: bool, precision: str = "float64") -> None:
    """The usage errors of `--relift / --no-relift` (`relift`): given when K-BMPC does not run
    (`runs_kbmpc`); `precision` float32 with the re-lifted K-BMPC at `horizon` steps."""
    from ..mpc.controllers import LONG_HORIZON, predicts_relifted

    if relift is not None and not runs_kbmpc:
        raise UsageError(f"{'--relift' if relift else '--no-relift'} applies to kbmpc only")
    if runs_kbmpc and precision == "float32" and predicts_relifted(horizon, relift):
        how = "--relift" if relift else f"the default beyond {LONG_HORIZON} steps, here --horizon {horizon}"
        raise UsageError(f"--precision float32: the re-lifted K-BMPC ({how}) runs in float64 only; pass --no-relift "
                         "for the lifted K-BMPC in float32")


sampling_time = _number(float, DT_RANGE[0], False, f"a positive sampling time in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s",
                        DT_RANGE[1])


def check_distinct_files(paths: dict[str, Any]) -> None:
    """Refuse (`UsageError`) two options of `paths` (`{option: path or None}`) that name one file:
    the same path once `..` and symbolic links are resolved, or two hard links of one file."""
    import os

    given = [(option, path) for option, path in paths.items() if path is not None]
    for i, (option, path) in enumerate(given):
        for other, other_path in given[i + 1:]:
            same = os.path.realpath(path) == os.path.realpath(other_path)
            if not same and os.path.exists(path) and os.path.exists(other_path):
                same = os.path.samefile(path, other_path)
            if same:
                raise UsageError(f"{option} {str(path)!r} and {other} {str(other_path)!r} name the same file: "
                                 "give each its own")


def check_plot_path(path):
    """Check that `path` can take a figure: writable, matplotlib installed, a suffix it can save."""
    from pathlib import Path

    from ..errors import InvalidInputError
    from ..io import check_writable

    check_writable(path)
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure
    except ImportError:
        raise InvalidInputError("--plot needs matplotlib, a dependency of kbjax (pip install matplotlib)") from None
    formats = Figure().canvas.get_supported_filetypes()
    if Path(path).suffix.lstrip(".").lower() not in formats:
        raise InvalidInputError(f"--plot {path!r}: the suffix must be one of {sorted(formats)}")


_OLD_RANGE = re.compile(r"([^,\s]+),([^,\s]+)")


def _is_range(option):
    return option.startswith("--") and option.endswith("-range")


def split_comma_ranges(argv):
    """`argv` with the old range form `--NAME-range LOW,HIGH` (or `--NAME-range=LOW,HIGH`)
    rewritten as `--NAME-range LOW HIGH`, each with a deprecation note on stderr."""
    out = []
    for arg in argv:
        option, eq, value = arg.partition("=")
        pair = [option, value] if eq and _is_range(option) else [arg]
        for token in pair:
            match = _OLD_RANGE.fullmatch(token)
            if out and _is_range(out[-1]) and match:
                print(f"kbjax: note: `{out[-1]} {token}` is deprecated; write `{out[-1]} {match[1]} {match[2]}`",
                      file=sys.stderr)
                out += [match[1], match[2]]
            else:
                out.append(token)
    return out
