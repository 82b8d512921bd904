"""kbjax: differentiable batch simulation, Koopman bilinear identification and K-BMPC in JAX.

Notation, used throughout the package (paper: Wang, Zhang, Wang, "K-BMPC"):

- `x: (n_x,)` state, `u: (m,)` input, `y: (n_y,)` output `y = h(x)`, `p` physical parameters;
- `z: (N,)` lifted state `z = psi_x(x)`, `rho` the derivative order of the lifting, `N` its
  dimension; the Koopman bilinear model is `z+ = A z + B u + sum_j u_j H_j z`, `y = C z`;
- `Ts` (`dt` in code) the sampling step in seconds, `S` the number of steps of a trajectory,
  `K` the number of trajectories in a batch, `N_p` the MPC horizon.

Importing kbjax turns on float64 in JAX (`jax_enable_x64`): identification and control need it.
"""

import jax

jax.config.update("jax_enable_x64", True)

from . import systems as systems  # noqa: E402
from .errors import CheckpointError as CheckpointError  # noqa: E402
from .errors import DataFileError as DataFileError  # noqa: E402
from .errors import InvalidInputError as InvalidInputError  # noqa: E402
from .errors import KbjaxError as KbjaxError  # noqa: E402
from .simulate import rk4_step as rk4_step  # noqa: E402
from .simulate import rollout as rollout  # noqa: E402
from .simulate import simulate as simulate  # noqa: E402

__version__ = "0.1.0"
