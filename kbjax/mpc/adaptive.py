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
from one model to the next. The adaptation is one extra jitted call per step (the estimator's
Gauss-Newton update through one RK4 step, and `P` weighted sums of the KBM's matrices).

The controller state `AdaptiveState` holds the MPC state, the estimator state and the last
transition's start; the step's model is a function of that state alone. Only the sequential
OSQP driver runs it: the batched loop of `kbjax.montecarlo` takes a fixed `MPCProblem`.
"""

import functools
from typing import NamedTuple

import jax
import numpy as np

from ..errors import InvalidInputError
from ..estimator import EstimatorState, ParamEstimator
from ..parametric import ParametricKBM
from .controllers import IterativeMPC, MPCState


class AdaptiveState(NamedTuple):
    """`mpc` (`MPCState`), `estimate` (`EstimatorState`), and `last`: `(x, u)` of the previous
    step (measured state and applied input), `None` before the first."""

    mpc: MPCState
    estimate: EstimatorState
    last: tuple | None


def _check_family(family):
    if not isinstance(family, ParametricKBM):
        raise InvalidInputError(f"family must be a kbjax.parametric.ParametricKBM, got {type(family).__name__}")


@functools.partial(jax.jit, static_argnums=0)
def _adapt(treedef, leaves, estimate, x_prev, u_prev, x):
    """The estimate after the transition and the matrices of its KBM."""
    family, estimator = jax.tree.unflatten(treedef, leaves)
    estimate = estimator.update(estimate, x_prev, u_prev, x)
    model = family.at(estimator.model_params(estimate))
    return estimate, model.A, model.B, model.H


class AdaptiveKBMPC(IterativeMPC):
    """K-BMPC with the KBM of `family` (a `ParametricKBM`) at the online estimate of `estimator`
    (a `ParamEstimator` of the family's parameters); `config`, `constraints`, `osqp_settings`
    as for `IterativeMPC`. `offline` is the family at the estimator's prior."""

    def __init__(self, family, estimator, config=None, constraints=None, osqp_settings=None,
                 name="kbmpc-adaptive"):
        _check_family(family)
        if not isinstance(estimator, ParamEstimator):
            raise InvalidInputError(f"estimator must be a kbjax.estimator.ParamEstimator, "
                                    f"got {type(estimator).__name__}")
        if estimator.names != family.names or estimator.system != family.system or estimator.dt != family.dt:
            raise InvalidInputError(f"estimator ({estimator.system.name}, {estimator.names}, dt {estimator.dt}) "
                                    f"does not estimate the family's parameters ({family.system.name}, "
                                    f"{family.names}, dt {family.dt})")
        self.family, self.estimator = family, estimator
        self.offline = family.at(estimator.prior)
        super().__init__(self.offline, family.system, config, constraints, osqp_settings, name)
        # `IterativeMPC`'s jitted calls take the problem as its flat leaves: a step swaps in the
        # member's A, B, H there (same shapes and treedef, so nothing recompiles); `problem`
        # keeps the offline model.
        model = self.problem.model
        self._offline_leaves = list(self._leaves)
        self._matrix_index = [next(i for i, leaf in enumerate(self._leaves) if leaf is m)
                              for m in (model.A, model.B, model.H)]
        self._adapt_leaves, self._adapt_tree = jax.tree.flatten((family, estimator))

    def init(self, x0, u0=None):
        """`IterativeMPC.init`'s estimate and the estimator's prior."""
        return AdaptiveState(super().init(x0, u0), self.estimator.init(), None)

    def _use_model(self, state, x):
        """Point the jitted calls at the model of `state` after measuring `x`; the new estimate."""
        if state.last is None:
            self._leaves = self._offline_leaves
            return state.estimate
        estimate, *matrices = _adapt(self._adapt_tree, self._adapt_leaves, state.estimate, *state.last, x)
        leaves = list(self._offline_leaves)
        for i, m in zip(self._matrix_index, matrices, strict=True):
            leaves[i] = m
        self._leaves = leaves
        return estimate

    def step(self, state, x, y_ref):
        """One step from the measured `x: (n_x,)` (see `IterativeMPC.step`); the state carries
        the updated estimate and `(x, u)` for the next step's update."""
        x = np.asarray(x, np.float64)
        estimate = self._use_model(state, x)
        u, mpc, info = self._run(state.mpc, x, y_ref, shift=True)
        return u, AdaptiveState(mpc, estimate, (x, u)), info

    def solve(self, state, x, y_ref):
        """`IterativeMPC.solve` with the model of the estimate updated by `x`: `(MPCState, StepInfo)`."""
        x = np.asarray(x, np.float64)
        self._use_model(state, x)
        _, plan, info = self._run(state.mpc, x, y_ref, shift=False)
        return plan, info

    def model_params(self, state):
        """`{name: value}` of the parameters of the model the next step starts from."""
        theta = np.asarray(self.estimator.model_params(state.estimate))
        return dict(zip(self.estimator.names, theta.tolist(), strict=True))


def kbmpc_adaptive(family, config=None, constraints=None, osqp_settings=None, **estimator_options):
    """Adaptive K-BMPC with `family` (a `ParametricKBM`) and a `ParamEstimator` of its
    parameters, bounded by its identification box, with `estimator_options` (`prior`,
    `prior_std`, `noise_std`, `forgetting`, `max_step`, `min_information`)."""
    _check_family(family)
    low, high = np.array(family.box).T
    estimator = ParamEstimator(family.system, family.dt, family.names, fixed=dict(family.fixed), low=low, high=high,
                               **estimator_options)
    return AdaptiveKBMPC(family, estimator, config, constraints, osqp_settings)
