"""The models kbjax ships: checkpoints installed with the package, found from any directory.

The repository's top-level `checkpoints/` is the package data itself: setuptools installs it as
`kbjax/checkpoints/` in a wheel (`setup.py` maps the package `kbjax.checkpoints` to that folder),
while a source checkout or an editable install reads it where it is, next to `kbjax/`.
"""

from pathlib import Path

__all__ = ["SHIPPED_MODEL", "shipped_model_path"]

SHIPPED_MODEL = "tractor_trailer_rho2"


def shipped_model_path(name: str = SHIPPED_MODEL) -> Path:
    """The directory of the shipped checkpoint `name` (default `SHIPPED_MODEL`, the paper's
    tractor-trailer KBM at rho = 2), for `kbjax.checkpoint.load_model`.

    Does not check that the checkpoint is there: `load_model` says so if it is not."""
    package = Path(__file__).resolve().parent
    for root in (package / "checkpoints", package.parent / "checkpoints"):
        if (root / name).is_dir():
            return root / name
    return package / "checkpoints" / name
