"""Package layout that pyproject.toml cannot state: the top-level `checkpoints/` folder is
installed as the package data `kbjax/checkpoints/` (see `kbjax/shipped.py`); `kbjax/py.typed`
(PEP 561: kbjax's annotations are for type checkers) ships with the package."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["kbjax", "kbjax.*"]), "kbjax.checkpoints"],
    package_dir={"kbjax.checkpoints": "checkpoints"},
    package_data={"kbjax": ["py.typed"], "kbjax.checkpoints": ["**/*"]},
)
