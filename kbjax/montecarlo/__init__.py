"""Batched Monte Carlo evaluation of the MPC controllers.

The data flow: `episodes` (the randomized plant parameters, initial poses and measurement
noise, seeded per episode) -> an engine (`engine.AbstractEngine`): `Batched` (`distributed`:
the closed loop of a batch of episodes as one jitted `lax.scan` of `batched`, the QPs solved by
`kbjax.mpc.jax_qp`, the episode axis sharded over the devices of one or several hosts) or
`Sequential` (`sequential`: the controller itself, one episode after another through
`closed_loop.run_closed_loop`) -> `runner` (`run`: per-episode metrics and success). The study's report
(summary, files, figures) is `kbjax.studies.montecarlo_study`.

    mc = montecarlo.run(controller, Track.of(reference), episodes=100, engine=Batched(chunk=32))
"""

from .batched import DEFAULT_QP_SETTINGS as DEFAULT_QP_SETTINGS
from .batched import BatchedMPC as BatchedMPC
from .batched import controller_step as controller_step
from .batched import measurement_noise as measurement_noise
from .distributed import Batched as Batched
from .distributed import BatchResult as BatchResult
from .distributed import episode_mesh as episode_mesh
from .distributed import init_distributed as init_distributed
from .distributed import run_batched as run_batched
from .engine import AbstractEngine as AbstractEngine
from .engine import Track as Track
from .episodes import EpisodeTable as EpisodeTable
from .episodes import Randomization as Randomization
from .episodes import draw_episodes as draw_episodes
from .runner import MonteCarloResult as MonteCarloResult
from .runner import episode_metrics as episode_metrics
from .runner import run as run
from .sequential import Sequential as Sequential
from .sequential import run_sequential as run_sequential

__all__ = ["DEFAULT_QP_SETTINGS", "AbstractEngine", "Batched", "BatchedMPC", "BatchResult", "controller_step",
           "draw_episodes", "episode_mesh", "episode_metrics", "EpisodeTable", "init_distributed",
           "measurement_noise", "MonteCarloResult", "Randomization", "run", "run_batched", "run_sequential",
           "Sequential", "Track"]
