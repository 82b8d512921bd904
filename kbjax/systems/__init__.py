"""Control-affine systems: the abstraction and the systems kbjax ships."""

from .base import ControlAffineSystem as ControlAffineSystem
from .base import LinearConstraints as LinearConstraints
from .linear import LinearParams as LinearParams
from .linear import LinearSystem as LinearSystem
from .pendulum import Pendulum as Pendulum
from .pendulum import PendulumParams as PendulumParams
from .tractor_trailer import TractorTrailer as TractorTrailer
from .tractor_trailer import TractorTrailerParams as TractorTrailerParams

SYSTEMS = {"tractor_trailer": TractorTrailer, "pendulum": Pendulum}


def get_system(name):
    """The default-constructed system called `name` (one of `SYSTEMS`)."""
    try:
        return SYSTEMS[name]()
    except KeyError:
        from ..errors import InvalidInputError

        raise InvalidInputError(f"unknown system {name!r}; choose one of {sorted(SYSTEMS)}") from None
