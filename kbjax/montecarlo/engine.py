"""The interface of a Monte Carlo engine: how the episodes of a study are run, chunk by chunk.

An engine (`distributed.Batched`: the batched jitted loop over the devices;
`sequential.Sequential`: the episodes one after another with the controller itself) holds the
options that apply to it and runs the episodes of an `episodes.EpisodeTable` in chunks of
`chunk_episodes()` episodes. A chunk is the unit an interrupted run keeps
(`partial.PartialRun`); an episode's results do not depend on the chunks.
"""

import abc
from collections.abc import Callable, Collection, Iterator
from typing import Any, NamedTuple

import equinox as eqx
import numpy as np

from ..errors import InvalidInputError
from .episodes import EpisodeTable

__all__ = ["AbstractEngine", "Track"]


class Track(NamedTuple):
    """What every episode of a study does: follow `y: (T, n_y)` every `dt` s from around `x0:
    (n_x,)` for `steps` samples (all `T - 1` if `None`; the controller's windows still see the
    reference beyond), and end within `position_tol` (m) and `heading_tol` (rad) of its last
    sample (the tractor-trailer), or with an output error norm of at most `output_tol` (any
    other system), to count as a success (`runner` module docstring)."""

    y: np.ndarray
    x0: np.ndarray
    dt: float
    steps: int | None = None
    position_tol: float = 0.3
    heading_tol: float = 0.1
    output_tol: float = 0.1

    @classmethod
    def of(cls, reference: Any, steps: int | None = None, position_tol: float = 0.3,
           heading_tol: float = 0.1, output_tol: float = 0.1) -> "Track":
        """The track of `reference` (anything with `y`, `x0` and `dt`: a `planning.Reference`)."""
        if reference.x0 is None:
            raise InvalidInputError("the reference has no initial state x0 (the episodes start around it): "
                                    "add x0 (n_x,) to its file")
        return cls(reference.y, reference.x0, reference.dt, steps, position_tol, heading_tol, output_tol)

    @property
    def n_steps(self) -> int:
        """The samples each episode runs."""
        return len(self.y) - 1 if self.steps is None else int(self.steps)


class AbstractEngine(eqx.Module):
    """A way to run the episodes of a study (module docstring)."""

    @abc.abstractmethod
    def chunk_episodes(self) -> int:
        """Episodes per chunk (over every device of the run)."""

    @abc.abstractmethod
    def check(self, controller: Any) -> None:
        """Refuse (`InvalidInputError`) a controller this engine cannot run."""

    @abc.abstractmethod
    def memory_bytes(self, controller: Any, episodes: int) -> int:
        """What the engine holds at a time for `controller`, beyond the study's results (bytes)."""

    @abc.abstractmethod
    def chunks(self, controller: Any, track: Track, table: EpisodeTable,
               progress: Callable[[int], None] | None = None,
               skip: Collection[int] = ()) -> Iterator[tuple[int, Any]]:
        """Yield `(first, distributed.BatchResult)` for each chunk of `table`'s episodes from row `first` on
        (the last chunk shorter), in order, except those whose `first` is in `skip`; `progress`
        is called with the episode-steps done."""

    @abc.abstractmethod
    def info(self) -> dict:
        """The engine's name (`backend`), its devices and options, JSON-ready."""
