"""What a command prints on stdout: one human-readable line, or with `--json` one JSON object."""

import json
import math
from pathlib import Path


def add_json_option(parser):
    """Give `parser` (a subcommand's) the `--json` flag that `emit` reads."""
    parser.add_argument("--json", action="store_true",
                        help="print the result as one JSON object on stdout instead of a line of text")


def strict_json(value):
    """`value` with numpy scalars and arrays as Python numbers and lists, paths and other objects
    as strings, and non-finite floats as None, so `json.dumps` writes strict JSON."""
    import numpy as np

    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return str(value) if isinstance(value, Path) else repr(value)


def emit(args, line, result):
    """Print `result` (a dict) as one line of strict JSON if `args.json`, else the text `line`."""
    print(json.dumps(strict_json(result)) if getattr(args, "json", False) else line, flush=True)
