"""Model predictive control by iterated QPs: K-BMPC (paper section IV) and its baselines.

Notation as in `kbjax`: `N_p` horizon, `z_hat: (N_p+1, N)`, `u_hat: (N_p, m)` the estimate the
problem is linearized along, `du: (N_p m,)` the stacked input increment of the QP. The data
flow: `problem` (weights, constraints) -> `linearize` (eq. 15-17) -> `condense` (dense QP) ->
`daqp_backend` or `osqp_backend` (solve; `qp` the backend interface, result and status that
`jax_qp` shares, and soft output rows through hard QPs) -> `controllers`
(Algorithm 1, LMPC, NMPC; `adaptive` the adaptive K-BMPC); `domain` the training domain a KBM
controller checks its states against; `precision` the float precision of a controller's jitted
arithmetic (float64, or float32 for K-BMPC).
"""

from .. import runtime as _runtime
from .condense import QP as QP
from .condense import Sensitivities as Sensitivities
from .condense import condense as condense
from .condense import constraint_pattern as constraint_pattern
from .condense import dual_shift_order as dual_shift_order
from .condense import linear_rollout as linear_rollout
from .condense import soften as soften
from .condense import state_sensitivities as state_sensitivities
from .controllers import CONTROLLERS as CONTROLLERS
from .controllers import AbstractController as AbstractController
from .controllers import IterativeMPC as IterativeMPC
from .controllers import MPCState as MPCState
from .controllers import StepInfo as StepInfo
from .controllers import kbmpc as kbmpc
from .controllers import lmpc as lmpc
from .controllers import nmpc as nmpc
from .controllers import nmpc_config as nmpc_config
from .daqp_backend import DAQPBackend as DAQPBackend
from .domain import OutOfDomainWarning as OutOfDomainWarning
from .domain import training_domain as training_domain
from .linearize import Linearization as Linearization
from .linearize import linearize as linearize
from .linearize import step_jacobians as step_jacobians
from .osqp_backend import OSQPBackend as OSQPBackend
from .osqp_backend import OSQPSettings as OSQPSettings
from .problem import Constraints as Constraints
from .problem import MPCConfig as MPCConfig
from .problem import constraints_from_system as constraints_from_system
from .qp import AbstractQPBackend as AbstractQPBackend
from .qp import ExactPenaltyBackend as ExactPenaltyBackend
from .qp import QPSolution as QPSolution
from .qp import QPStatus as QPStatus

_runtime.configure()

__all__ = ["QP", "Sensitivities", "condense", "constraint_pattern", "dual_shift_order", "soften",
           "state_sensitivities", "linear_rollout", "CONTROLLERS", "AbstractController", "IterativeMPC", "MPCState",
           "StepInfo", "kbmpc", "lmpc", "nmpc", "nmpc_config", "DAQPBackend", "ExactPenaltyBackend",
           "OutOfDomainWarning", "training_domain",
           "Linearization", "linearize", "step_jacobians", "OSQPBackend", "OSQPSettings", "Constraints", "MPCConfig",
           "constraints_from_system", "AbstractQPBackend", "QPSolution", "QPStatus"]
