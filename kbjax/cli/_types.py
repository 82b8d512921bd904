"""argparse types that reject bad numbers with a one-line message."""

import argparse
import math


def _number(kind, minimum, strict, what):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if (kind is float and not math.isfinite(value)) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = what.replace(" ", "_")
    return parse


positive_int = _number(int, 0, True, "a positive integer")
nonnegative_int = _number(int, 0, False, "a non-negative integer")
positive_float = _number(float, 0.0, True, "a positive finite number")
nonnegative_float = _number(float, 0.0, False, "a finite number >= 0")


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
