"""Adaptive K-BMPC: K-BMPC whose Koopman model follows an online estimate of the plant's parameters.

At each sample the controller

1. updates its estimate of the parameters (tractor-trailer: `mu`, `kappa`) with the last
   transition `(x_{t-1}, u_{t-1}) -> x_t` of the plant (`kbjax.estimator.ParamEstimator`);
2. takes the KBM of `estimator.model_params` from a parametric family (`kbjax.parametric`):
   the estimate of each parameter the data have pinned down, the prior for the others. Before
   the plant has moved (and whenever the data information falls short again) this is the
   *offline model*, the family at the prior (the training distribution's midpoint);
3. runs one step of Algorithm 1 (`IterativeMPC`) with that model.

Every member of the family shares the lifting, so the estimate `(z_hat, u_hat)` carries over
from one model to the next. The adaptation (the estimator's Gauss-Newton update through one RK4
step, and `P` weighted sums of the KBM's matrices) runs in the jitted call that builds the
step's first QP.

The controller state `AdaptiveState` holds the MPC state, the estimator state (the parameter
estimate) and the last transition's start; the step's model is a function of that state alone
and lives only in the step's local variables. Only the sequential driver runs it: the
batched loop of `kbjax.montecarlo` takes a fixed `MPCProblem`.
"""

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from ..errors import InvalidInputError
from ..estimator import EstimatorState, ParamEstimator
from ..parametric import ParametricKBM, as_family
from .controllers import IterativeMPC, MPCState, StepInfo, step_qp
from .osqp_backend import OSQPSettings
from .problem import Constraints, MPCConfig
from .qp import AbstractQPBackend

__all__ = ["AdaptiveState", "AdaptiveKBMPC", "kbmpc_adaptive"]


class AdaptiveState(NamedTuple):
    """`mpc` (`MPCState`), `estimate` (`EstimatorState`), and `last`: `(x, u)` of the previous
    step (measured state and applied input), `None` before the first."""

    mpc: MPCState
    estimate: EstimatorState
    last: tuple | None


@functools.partial(jax.jit, static_argnums=(0, 2, 3))
def _adapt_qp(adapt_treedef, adapt_leaves, treedef, matrix_index, leaves, estimate, x_prev, u_prev, x, y_ref,
              z_hat, u_hat):
    """The estimate after the transition, the matrices `(A, B, H)` of its KBM, and `step_qp`
    with that KBM, in one call (a jitted call's overhead is a sizeable part of a step)."""
    family, estimator = jax.tree.unflatten(adapt_treedef, adapt_leaves)
    estimate = estimator.update(estimate, x_prev, u_prev, x)
    model = family.at(estimator.model_params(estimate))
    matrices = (model.A, model.B, model.H)
    problem = jax.tree.unflatten(treedef, _with_matrices(leaves, matrix_index, matrices))
    return estimate, matrices, step_qp(problem, x, y_ref, z_hat, u_hat)


def _with_matrices(leaves, matrix_index, matrices):
    """The problem's `leaves` with the KBM's `A, B, H` (at `matrix_index`) replaced by `matrices`."""
    leaves = list(leaves)
    for i, m in zip(matrix_index, matrices, strict=True):
        leaves[i] = m
    return leaves


class AdaptiveKBMPC(IterativeMPC):
    """K-BMPC with the KBM of `family` (a `ParametricKBM`) at the online estimate of `estimator`
    (a `ParamEstimator` of the family's parameters); `config`, `constraints`, `osqp_settings`,
    `qp_backend` as for `IterativeMPC`. `offline` is the family at the estimator's prior."""

    adapts_model = True

    def __init__(self, family: ParametricKBM, estimator: ParamEstimator, config: MPCConfig | None = None,
                 constraints: Constraints | None = None, osqp_settings: OSQPSettings | None = None,
                 name: str = "kbmpc-adaptive", qp_backend: Callable[..., AbstractQPBackend] | None = None) -> None:
        as_family(family)
        if not isinstance(estimator, ParamEstimator):
            raise InvalidInputError(f"estimator must be a kbjax.estimator.ParamEstimator, "
                                    f"got {type(estimator).__name__}")
        if estimator.names != family.names or estimator.system != family.system or estimator.dt != family.dt:
            raise InvalidInputError(f"estimator ({estimator.system.name}, {estimator.names}, dt {estimator.dt}) "
                                    f"does not estimate the family's parameters ({family.system.name}, "
                                    f"{family.names}, dt {family.dt})")
        self.family, self.estimator = family, estimator
        self.offline = family.at(estimator.prior)
        super().__init__(self.offline, family.system, config, constraints, osqp_settings, name, qp_backend=qp_backend)
        # `IterativeMPC`'s jitted calls take the problem as its flat leaves: a step's leaves are
        # the offline ones with the member's A, B, H (same shapes and treedef, so nothing
        # recompiles); `problem` keeps the offline model.
        model = self.problem.model
        self._matrix_index = tuple(next(i for i, leaf in enumerate(self._leaves) if leaf is m)
                                   for m in (model.A, model.B, model.H))
        self._adapt_leaves, self._adapt_tree = jax.tree.flatten((family, estimator))

    def init(self, x0: np.ndarray, u0: np.ndarray | None = None) -> AdaptiveState:
        """`IterativeMPC.init`'s estimate and the estimator's prior."""
        return AdaptiveState(super().init(x0, u0), self.estimator.init(), None)

    def _first_qp(self, model_state, x, y_ref, z_hat, u_hat):
        """`IterativeMPC._first_qp` with the model of the parameter estimate updated by the
        transition of `model_state = (estimate, last)` (`_adapt_qp`): the step's problem leaves
        carry that model's matrices, and the updated estimate is the model state after; the
        offline model and the estimate as it is before the first transition."""
        estimate, last = model_state
        if last is None:
            out, leaves, _ = super()._first_qp(None, x, y_ref, z_hat, u_hat)
            return out, leaves, estimate
        estimate, matrices, out = self._timed(
            "qp_build", _adapt_qp, self._adapt_tree, self._adapt_leaves, self._treedef, self._matrix_index,
            self._leaves, estimate, *last, x, y_ref, z_hat, u_hat)
        return out, _with_matrices(self._leaves, self._matrix_index, matrices), estimate

    def step(self, state: AdaptiveState, x: np.ndarray, y_ref: np.ndarray) -> tuple[np.ndarray, AdaptiveState,
                                                                                  StepInfo]:
        """One step from the measured `x: (n_x,)` (see `IterativeMPC.step`); the state carries
        the updated estimate and `(x, u)` for the next step's update."""
        u, mpc, info, estimate = self._run(state.mpc, x, y_ref, True, (state.estimate, state.last))
        return u, AdaptiveState(mpc, estimate, (np.asarray(x, np.float64), u)), info

    def solve(self, state: AdaptiveState, x: np.ndarray, y_ref: np.ndarray) -> tuple[MPCState, StepInfo]:
        """`IterativeMPC.solve` with the model of the estimate updated by `x`: `(MPCState, StepInfo)`."""
        _, plan, info, _ = self._run(state.mpc, x, y_ref, False, (state.estimate, state.last))
        return plan, info

    def model_params(self, state: AdaptiveState) -> dict[str, float]:
        """`{name: value}` of the parameters of the model the next step starts from."""
        theta = np.asarray(self.estimator.model_params(state.estimate))
        return dict(zip(self.estimator.names, theta.tolist(), strict=True))


def kbmpc_adaptive(family: ParametricKBM, config: MPCConfig | None = None, constraints: Constraints | None = None,
                   osqp_settings: OSQPSettings | None = None,
                   qp_backend: Callable[..., AbstractQPBackend] | None = None,
                   **estimator_options: Any) -> AdaptiveKBMPC:
    """Adaptive K-BMPC with `family` (a `ParametricKBM`) and a `ParamEstimator` of its
    parameters, bounded by its identification box, with `estimator_options` (`prior`,
    `prior_std`, `noise_std`, `forgetting`, `max_step`, `min_information`); `osqp_settings` and
    `qp_backend` as for `IterativeMPC`."""
    as_family(family)
    low, high = np.array(family.box).T
    estimator = ParamEstimator(family.system, family.dt, family.names, fixed=dict(family.fixed), low=low, high=high,
                               **estimator_options)
    return AdaptiveKBMPC(family, estimator, config, constraints, osqp_settings, qp_backend=qp_backend)
