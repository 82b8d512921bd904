"""`--config FILE.json`: the MPC's tuning for any system, as one JSON object.

    {"horizon": 25, "moves": "auto", "Q": [10, 10, 1, 1], "R": [0.01],
     "Q_N": [[100, 0, 0, 0], [0, 100, 0, 0], [0, 0, 10, 0], [0, 0, 0, 10]],
     "soft_output_weight": 1000.0, "soft_output_quadratic": 100000.0}

Every key is optional (`CONFIG_KEYS`): `horizon` N_p (steps); `moves` `"auto"`, `"full"`, a
number of moves or a list of block lengths (`kbjax.mpc.problem.move_blocks`); `Q` and `Q_N` weigh
the system's `n_y` outputs, `R` its `m` inputs, each a diagonal (a list of `n` numbers) or a
matrix (`n` lists of `n`); `soft_output_weight` and `soft_output_quadratic` the soft output
constraints' rho and sigma (`MPCConfig`). A weight left out is the system's own
(`system.mpc_weights()`), `Q_N` then `10 Q` (`100 Q` beyond 20 steps); `--horizon` and
`--moves` given on the command line win over the file's. A file that is not such an object, an
unknown key, a value of the wrong kind or a weight of the wrong size for the system is refused
with one line naming the file (exit status 1).
"""

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import DataFileError, InvalidInputError

if TYPE_CHECKING:
    from ..mpc import MPCConfig
    from ..systems.base import ControlAffineSystem

__all__ = ["CONFIG_HELP", "CONFIG_KEYS", "DEFAULT_HORIZON", "command_config", "command_horizon", "command_mpc_config",
           "read_config"]

CONFIG_KEYS = ("horizon", "moves", "Q", "R", "Q_N", "soft_output_weight", "soft_output_quadratic")
CONFIG_HELP = ("JSON file of the MPC's tuning, any of the keys " + ", ".join(CONFIG_KEYS) + " (e.g. "
               '{"Q": [10, 10, 1, 1], "R": [0.01], "horizon": 25}; weights as diagonals or matrices sized for the '
               "system's outputs and inputs; kbjax.cli._config); weights left out are the system's own "
               "(system.mpc_weights()); --horizon and --moves on the command line win over the file's")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _is_weight(value: Any) -> bool:
    """A list of numbers or a list of lists of numbers."""
    return isinstance(value, list) and bool(value) and (
        all(_is_number(v) for v in value)
        or all(isinstance(row, list) and all(_is_number(v) for v in row) for row in value))


_KINDS = {
    "horizon": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "moves": ('"auto", "full", an integer or a list of integers',
              lambda v: v in ("auto", "full") or (isinstance(v, int) and not isinstance(v, bool))
              or (isinstance(v, list) and all(isinstance(b, int) and not isinstance(b, bool) for b in v))),
    "Q": ("a list of numbers (the diagonal) or a list of lists (the matrix)", _is_weight),
    "R": ("a list of numbers (the diagonal) or a list of lists (the matrix)", _is_weight),
    "Q_N": ("a list of numbers (the diagonal) or a list of lists (the matrix)", _is_weight),
    "soft_output_weight": ("a number", _is_number),
    "soft_output_quadratic": ("a number", _is_number),
}


def read_config(path: str) -> dict[str, Any]:
    """The tuning of `--config` `path` (module docstring), its keys and the kinds of its values
    checked; `DataFileError` naming the file otherwise. Reads no system: sizes are checked by
    `command_config`."""
    try:
        tuning = json.loads(Path(path).read_text())
    except OSError as err:
        raise DataFileError(f"--config {path}: cannot read it ({err.strerror or err})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataFileError(f"--config {path}: not JSON ({err})") from None
    if not isinstance(tuning, dict):
        raise DataFileError(f"--config {path}: expected a JSON object with some of the keys {', '.join(CONFIG_KEYS)}, "
                            f"got {type(tuning).__name__}")
    unknown = [k for k in tuning if k not in CONFIG_KEYS]
    if unknown:
        raise DataFileError(f"--config {path}: unknown key {unknown[0]!r}; the keys are {', '.join(CONFIG_KEYS)}")
    for key, value in tuning.items():
        kind, fits = _KINDS[key]
        if not fits(value):
            raise DataFileError(f"--config {path}: {key} must be {kind}, got {value!r}")
    return tuning


def command_config(path: str, tuning: dict[str, Any], system: "ControlAffineSystem", horizon: int | None,
                   moves: str | int | None) -> "MPCConfig":
    """The `MPCConfig` of `tuning` (from `read_config(path)`) with the command line's `horizon`
    and `moves` (`None`: not given) in place of the file's, its weights checked against
    `system`'s outputs and inputs and filled in from `system.mpc_weights()` where left out;
    `DataFileError` naming `path` otherwise."""
    from ..mpc import MPCConfig

    given = {k: v for k, v in (("horizon", horizon), ("moves", moves)) if v is not None}
    try:
        config = MPCConfig(**{**tuning, **given})
        config.check_sizes(system.n_y, system.n_u)
        return config.for_system(system)
    except InvalidInputError as err:
        raise DataFileError(f"--config {path} for system {system.name!r}: {err}") from None


# `MPCConfig`'s default horizon (the paper's), read here without importing jax.
DEFAULT_HORIZON = 20


def command_horizon(args: Any) -> int:
    """The horizon a command runs with: `--horizon`, else `--config`'s (`args.tuning`, from
    `read_config`), else `DEFAULT_HORIZON`."""
    return args.horizon if args.horizon is not None else args.tuning.get("horizon", DEFAULT_HORIZON)


def command_mpc_config(args: Any, system: "ControlAffineSystem") -> "MPCConfig":
    """The `MPCConfig` of a command's `--horizon`, `--moves` and `--config` (`args.tuning`) for
    `system`; without `--config`, the defaults with the system's weights."""
    from ._types import mpc_config

    if args.config is None:
        return mpc_config(command_horizon(args), "auto" if args.moves is None else args.moves)
    return command_config(args.config, args.tuning, system, args.horizon, args.moves)
