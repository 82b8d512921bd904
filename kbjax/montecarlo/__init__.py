"""Batched Monte Carlo evaluation of the MPC controllers.

The data flow: `episodes` (the randomized plant parameters, initial poses and measurement
noise, seeded per episode) -> `batched` (the closed loop of a batch of episodes as one jitted
`lax.scan`, the QPs solved by `kbjax.mpc.jax_qp`) -> `distributed` (the episode axis sharded
over the devices of one or several hosts) -> `study` (per-episode metrics, success, the
summary and its files); `sequential` is the reference backend (the OSQP controller, one
episode after another).
"""

from .batched import DEFAULT_QP_SETTINGS as DEFAULT_QP_SETTINGS
from .batched import BatchedMPC as BatchedMPC
from .batched import controller_step as controller_step
from .batched import measurement_noise as measurement_noise
from .distributed import BatchResult as BatchResult
from .distributed import episode_mesh as episode_mesh
from .distributed import init_distributed as init_distributed
from .distributed import run_batched as run_batched
from .episodes import EpisodeTable as EpisodeTable
from .episodes import Randomization as Randomization
from .episodes import draw_episodes as draw_episodes
from .sequential import run_sequential as run_sequential
from .study import MonteCarloResult as MonteCarloResult
from .study import run_montecarlo as run_montecarlo
from .study import summarize as summarize
from .study import write_study as write_study
