"""Iterative-QP MPC (Algorithm 1) and the three controllers built on it: K-BMPC, LMPC, NMPC.

One step from the measured state `x` and the reference window `y_ref: (N_p, n_y)`:

1. linearize the prediction model along the estimate `(z_hat, u_hat)` and condense the problem
   into a QP in the input increment `du` (`linearize`, `condense`; one jitted call);
2. solve it (OSQP), update `u_hat += du*`, `z_hat += dz*` (eq. 18), and repeat from 1 until
   the estimate has converged (`MPCConfig`: `max |du*| < tol`, or the estimate is a trajectory
   of the model to `defect_tol`: every stage follows from the one before by the model,
   `estimate_defect`) or `iter_max` QPs;
3. apply `u_hat_0`, clipped to the physical input limits, and shift the estimate (eq. 19).

A step of K-BMPC that converges at its first QP is two jitted calls and one OSQP solve. With
`precision="float32"` (K-BMPC only; `kbjax.mpc.precision`) the two calls compute in float32
after lifting the measured state in float64; OSQP gets the QP in float64.

The three controllers differ only in the prediction model and the iteration limits:

- `kbmpc(model)`: the identified KBM, `iter_max = 3` (the paper's K-BMPC);
- `lmpc(system)`: the nominal RK4 model, iteratively linearized the same way, `iter_max = 3`;
- `nmpc(system)`: the nominal model iterated to convergence (Gauss-Newton SQP, full steps,
  `max |du| < 1e-6`, no defect test, at most 50 QPs, OSQP tolerances 1e-9); its fixed points are
  KKT points of the nonlinear problem (eq. 14).

Every controller is an `AbstractController`: its state (for `IterativeMPC` the `MPCState`,
estimate and the QP's dual warm start) is an explicit value, `init(x0, u0) -> state`,
`step(state, x, y_ref) -> (u, state, info)`. The QP backend's workspace (`AbstractQPBackend`)
is the one stateful part. The QPs are solved by DAQP (`daqp_backend`, a dense active-set
solver: exact, and at these sizes several times faster than OSQP) unless OSQP is asked for
(`qp_backend=OSQPBackend`, or `osqp_settings`; NMPC solves with OSQP). A QP that the backend
does not solve (infeasible, iteration limit, non-finite data) ends the step's iterations: the
controller keeps the estimate it had (at the first iteration, the shifted previous plan),
applies its first input clipped to the bounds, and counts the failure in `info`;
`restart_if_broken` is what then happens to a broken estimate (the fallback policy the batched
loop of `kbjax.montecarlo` shares).

Safety (`MPCConfig`, `IterativeMPC`): with `soft_output_weight` the output rows are soft
(`condense.soften`), so a plant pushed outside the constraint set leaves the QP feasible; the
increment applied is the QP solution's input part and `info.slack` the largest slack. DAQP
solves the soft QP through hard QPs of the increment alone (`qp.ExactPenaltyBackend`: the hard QP
certified by its duals, or QPs of the violated rows' regions) rather than with the slacks. With
`max_step_time` no QP is started after that many seconds of the step (`info.time_limited`).
The applied input is always finite and within the physical limits (a non-finite plan gives the
input 0, clipped, and the next step starts afresh from `init(x)`). A KBM controller checks each
measured state against its model's training domain (`domain`): leaving it is warned once per
controller (`OutOfDomainWarning`) and counted (`info.out_of_domain`), and the controller goes on.

The pure pieces of a step (`build_qp`, `apply_increment`, `estimate_defect`, `objective`,
`shift_estimate`, `restart_if_broken`) work on one sample under `jit`, so a JAX QP solver can
run the same iteration inside `lax.scan` and `vmap`; `IterativeMPC` is the Python driver around
OSQP. `IterativeMPC.with_timings(callback)` reports the wall time of each stage of a step
(`qp_build`, `solve`, `update`) to a benchmark.
"""

import abc
import copy
import functools
import time
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ..errors import InvalidInputError
from ..models import NM, AbstractLiftedModel
from ..relifted import ReliftedKBM
from ..resources import check_fits, condensed_qp_bytes, step_program_bytes
from ..systems.base import ControlAffineSystem, LinearConstraints
from ..validation import check_array
from .condense import (
    QP,
    Sensitivities,
    Weights,
    condense,
    constraint_pattern,
    dual_shift_order,
    expand_moves,
    hessian_pattern,
    n_slacks,
    n_variables,
    soften,
    state_sensitivities,
)
from .daqp_backend import DAQPBackend
from .domain import outside_test, training_domain, warn_outside
from .linearize import linearize
from .osqp_backend import OSQPBackend, OSQPSettings
from .precision import check_precision, clipped_float64, in_precision, to_float32
from .problem import FULL_RESOLUTION_UP_TO, Constraints, MPCConfig, constraints_from_system
from .qp import AbstractQPBackend, ExactPenaltyBackend, QPStatus, accepted

__all__ = ["AbstractController", "MPCProblem", "MPCState", "StepInfo", "IterativeMPC", "build_qp", "objective",
           "apply_increment", "estimate_defect", "shift_estimate", "restart_if_broken", "step_qp", "kbmpc",
           "lmpc", "nmpc", "nmpc_config", "LONG_HORIZON", "predicts_relifted", "NMPC_OSQP_SETTINGS", "NMPC_ITERATIONS",
           "CONTROLLERS"]


# Beyond this many steps (the paper's horizon) `kbmpc` predicts with the re-lifted KBM by default;
# the same bound as full resolution (`problem.FULL_RESOLUTION_UP_TO`): one long-look-ahead default.
LONG_HORIZON = FULL_RESOLUTION_UP_TO


def predicts_relifted(horizon: int, relift: bool | None = None) -> bool:
    """Whether `kbmpc` with a `KBM`, `horizon` steps and `relift` predicts with the re-lifted
    KBM: `relift` if given, else `horizon > LONG_HORIZON` (the default rule)."""
    return horizon > LONG_HORIZON if relift is None else bool(relift)


class AbstractController(abc.ABC):
    """A controller as a pure function of an explicit state.

    **Subclasses provide:** `init(x0: (n_x,), u0: (m,) | None) -> state` and
    `step(state, x: (n_x,), y_ref: (N_p, n_y)) -> (u: (m,), next state, info)`. A step reads
    its state from the argument and returns the next one; the next input depends on nothing
    else (an `IterativeMPC` remembers only that it has warned, and its OSQP workspace the
    adapted step size, which `reset` forgets).

    **Attributes:** `name`; `horizon` N_p; `dt`, the sampling time (s) of the controller's
    model if it has one (the closed loop checks its own against it); `adapts_model`, whether
    the controller changes its model from step to step (adaptive K-BMPC), which the batched
    Monte Carlo engine, compiled for one fixed model, cannot run.
    """

    name: str = "controller"
    horizon: int
    dt: float | None = None
    adapts_model: ClassVar[bool] = False

    @abc.abstractmethod
    def init(self, x0: np.ndarray, u0: np.ndarray | None = None) -> Any:
        """The state before the first step from the initial state `x0`."""

    def reset(self) -> None:  # noqa: B027 (a hook with a default, not an abstract method)
        """Forget what a previous closed loop left outside the state (a solver's workspace),
        before an independent run; nothing to forget by default."""

    @abc.abstractmethod
    def step(self, state: Any, x: np.ndarray, y_ref: np.ndarray) -> tuple[np.ndarray, Any, Any]:
        """One step from the measured `x` and the reference window `y_ref`."""


class MPCProblem(eqx.Module):
    """The data of the jitted part of a controller: the model, the weights `Q, R, Q_N`, the
    `Constraints`, the physical input limits `u_min, u_max: (m,)`; `soft_weight` and
    `soft_quadratic` (`MPCConfig.soft_output_weight`, `soft_output_quadratic`) if the output
    rows are soft, else `None`; `blocks` (static) the move blocks (`MPCConfig.blocks`, `None` at
    full resolution); `softened` (static): whether `build_qp` softens soft rows (`soften`), or
    leaves them hard for a backend that solves the soft problem through hard QPs
    (`qp.ExactPenaltyBackend`)."""

    model: AbstractLiftedModel
    Q: jax.Array
    R: jax.Array
    Q_N: jax.Array
    constraints: object
    u_min: jax.Array
    u_max: jax.Array
    soft_weight: jax.Array | None = None
    soft_quadratic: jax.Array | None = None
    blocks: tuple[int, ...] | None = eqx.field(static=True, default=None)
    softened: bool = eqx.field(static=True, default=True)


class MPCState(NamedTuple):
    """Controller state: estimate `z_hat: (N_p+1, N)`, `u_hat: (N_p, m)` (in the controller's
    `precision`); the QP duals `y_dual: (n_c,)` (warm start). A `NamedTuple`: cheaper to build
    every step than an equinox module."""

    z_hat: jax.Array
    u_hat: jax.Array
    y_dual: np.ndarray


class StepInfo(NamedTuple):
    """What one controller step did: `iterations` (QPs solved), `qp_failures` (0 or 1),
    `qp_inaccurate` (QPs OSQP solved only to its inaccurate tolerance, accepted), `converged`
    (`MPCConfig`'s `tol` or `defect_tol` test passed), `step_norm` (the last `max |du|`),
    `defect` (`estimate_defect` of the final estimate), `cost` (eq. 14 at the final estimate),
    `qp_iterations` (ADMM iterations, summed), `status` (the last QP's status in words,
    `QPSolution.status_name`);
    `time_limited` (`MPCConfig.max_step_time` stopped the iterations), `out_of_domain` (the
    measured state is outside the model's training domain), `slack` (the largest output slack
    of the last solved QP: its predicted constraint violation; 0 with hard constraints);
    `moves` the input moves over the horizon (`MPCConfig.n_moves`: the horizon at full
    resolution, fewer with move blocking; 0 where not given)."""

    iterations: int
    qp_failures: int
    qp_inaccurate: int
    converged: bool
    step_norm: float
    defect: float
    cost: float
    qp_iterations: int
    status: str
    time_limited: bool = False
    out_of_domain: bool = False
    slack: float = 0.0
    moves: int = 0


def build_qp(problem: MPCProblem, x: jax.Array, y_ref: jax.Array, z_hat: jax.Array, u_hat: jax.Array,
             z0: jax.Array | None = None) -> tuple[QP, jax.Array, Sensitivities]:
    """The QP of the increment at the estimate: `(QP, J_0, Sensitivities)` (see `condense`;
    with soft output rows and `problem.softened`, `soften`'s QP, whose variables are `[du,
    s_plus, s_minus]`); `z0` is the lifted `x` if already computed."""
    lin = linearize(problem.model, x, z_hat, u_hat, z0)
    sens = state_sensitivities(lin, blocks=problem.blocks)
    qp, J0 = condense(lin, sens, u_hat, y_ref, Weights(problem.Q, problem.R, problem.Q_N), problem.constraints,
                      problem.blocks)
    if problem.soft_weight is not None and problem.softened:
        qp = soften(qp, problem.constraints, u_hat.shape[0], problem.soft_weight, problem.soft_quadratic)
    return qp, J0, sens


def objective(problem: MPCProblem, z_hat: jax.Array, u_hat: jax.Array, y_ref: jax.Array) -> jax.Array:
    """The cost of eq. (14) (module docstring of `problem`) of the estimate `(z_hat, u_hat)`."""
    e = jax.vmap(problem.model.output)(z_hat[1:]) - y_ref
    track = jnp.einsum("ka,ab,kb->", e[:-1], problem.Q, e[:-1]) + e[-1] @ problem.Q_N @ e[-1]
    return track + jnp.einsum("ka,ab,kb->", u_hat, problem.R, u_hat)


def apply_increment(sens: Sensitivities, z_hat: jax.Array, u_hat: jax.Array, du: jax.Array,
                    blocks: tuple[int, ...] | None = None) -> tuple[jax.Array, jax.Array]:
    """Eq. (18): `(z_hat + dz, u_hat + du)` with `dz` from the condensed linear model; `du` the
    QP's solution, of which the first `n` entries are the increment (`N_p m`; with move blocking
    `blocks`, the `n_b m` moves, each held over its block; the rest, slacks)."""
    horizon, m = u_hat.shape
    du = du[: n_variables(horizon, m, blocks)]
    return z_hat + sens.dz(du), u_hat + expand_moves(blocks, du, horizon, m)


def estimate_defect(problem: MPCProblem, z0: jax.Array, z_hat: jax.Array, u_hat: jax.Array) -> jax.Array:
    """How far the estimate is from a trajectory of the model: the largest absolute difference,
    over the stages, between the outputs of `z_hat[k+1]` and of the model's step from
    `z_hat[k]` under `u_hat[k]` (`z_hat: (N_p+1, N)`, `u_hat: (N_p, m)`; from the lifted
    measured state `z0: (N,)` at `k = 0`), and between those of `z_hat[0]` and `z0`
    (`MPCConfig.defect_tol`). These are the dynamics residuals of the multiple-shooting problem
    the iteration linearizes (the defects of `linearize`): zero exactly when the estimate is
    the model's rollout of `u_hat` from `z0`. The stages are independent, so it is one batched
    step, not a rollout (`AbstractLiftedModel.rollout`) of `N_p` steps in sequence, each of
    which re-lifts its state for a `ReliftedKBM`."""
    model = problem.model
    predicted = jax.vmap(model.step)(jnp.concatenate([z0[None], z_hat[1:-1]]), u_hat)
    output = jax.vmap(model.output)
    return jnp.max(jnp.abs(output(z_hat) - output(jnp.concatenate([z0[None], predicted]))))


def shift_estimate(z_hat: jax.Array, u_hat: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eq. (19): the estimate one step later, its last stage repeated."""
    return (jnp.concatenate([z_hat[1:], z_hat[-1:]]), jnp.concatenate([u_hat[1:], u_hat[-1:]]))


def restart_if_broken(failed: ArrayLike, x: jax.Array, z0: jax.Array, z_hat: jax.Array, u_hat: jax.Array,
                      y_dual: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The fallback policy after a step whose QP failed (`failed`, a boolean): a non-finite
    estimate `(z_hat: (N_p+1, N), u_hat: (N_p, m))` (e.g. a state given from outside) would fail
    every later QP, so it restarts as `init(x)` does, from the lifted measured state `z0: (N,)`
    and zero inputs, while `x: (n_x,)` is finite; non-finite duals `y_dual: (n_c,)` restart
    from zero. Returns `(z_hat, u_hat, y_dual)` in their dtypes; traceable, one sample."""
    finite = lambda a: jnp.all(jnp.isfinite(a))  # noqa: E731
    restart = failed & ~(finite(z_hat) & finite(u_hat)) & finite(x)
    z_hat = jnp.where(restart, jnp.broadcast_to(z0.astype(z_hat.dtype), z_hat.shape), z_hat)
    u_hat = jnp.where(restart, jnp.zeros_like(u_hat), u_hat)
    return z_hat, u_hat, jnp.where(finite(y_dual), y_dual, jnp.zeros_like(y_dual))


_restart_if_broken = jax.jit(restart_if_broken)


# The jitted parts of a step take the `MPCProblem` as its flat leaves and a static treedef:
# flattening the equinox modules of the model on every call would cost more than the linear
# algebra of a QP. For the same reason they hand the `Sensitivities` on as the tuple `(Z, w)`
# (an equinox module costs about 10 us more to return or to pass than a tuple of its arrays).


def step_qp(problem: MPCProblem, x: jax.Array, y_ref: jax.Array, z_hat: jax.Array, u_hat: jax.Array,
            precision: str = "float64") -> tuple[jax.Array, tuple[jax.Array, jax.Array], jax.Array]:
    """What a step's QP call returns: `(QP.packed data, (Z, w) of the Sensitivities, lifted x)`
    (`build_qp`), `x` lifted in float64 and the rest in `precision` (`kbjax.mpc.precision`)."""
    z0 = problem.model.lift(x)
    qp, _, sens = in_precision(precision, build_qp, problem, x, y_ref, z_hat, u_hat, z0)
    return qp.packed(), (sens.Z, sens.w), z0


@functools.partial(jax.jit, static_argnums=(0, 1))
def _qp(treedef, precision, leaves, x, y_ref, z_hat, u_hat):
    """`step_qp` of the problem with these leaves (the QP dense: OSQP's CSC gather is done in
    numpy, `OSQPBackend`)."""
    return step_qp(jax.tree.unflatten(treedef, leaves), x, y_ref, z_hat, u_hat, precision)


def _increment_step(problem, z0, y_ref, z_hat, u_hat, sens, du):
    """`_update`'s arithmetic: the new estimate, it shifted, its first input (0 where not finite)
    and `[cost, defect]`."""
    z_hat, u_hat = apply_increment(sens, z_hat, u_hat, du, problem.blocks)
    scalars = jnp.stack([objective(problem, z_hat, u_hat, y_ref), estimate_defect(problem, z0, z_hat, u_hat)])
    u = jnp.where(jnp.isfinite(u_hat[0]), u_hat[0], 0.0)
    return (z_hat, u_hat), shift_estimate(z_hat, u_hat), u, scalars


@functools.partial(jax.jit, static_argnums=(0, 1))
def _update(treedef, precision, leaves, z0, y_ref, z_hat, u_hat, sens, du):
    """Apply the increment (eq. 18) with `sens = (Z, w)` (`Sensitivities`): the new estimate,
    the estimate shifted for the next step (eq. 19), and `[u, cost, defect]: (m + 2,)` float64,
    its first input (clipped to the physical limits; 0, clipped, where it is not finite), cost
    (eq. 14) and defect in one array (each array read on the host costs a transfer); the
    estimates in `precision`."""
    problem = jax.tree.unflatten(treedef, leaves)
    estimate, shifted, u, scalars = in_precision(precision, _increment_step, problem, z0, y_ref, z_hat, u_hat,
                                                 Sensitivities(*sens), du)
    u = clipped_float64(u, problem.u_min, problem.u_max)
    return estimate, shifted, jnp.concatenate([u, scalars.astype(jnp.float64)])


@functools.partial(jax.jit, static_argnums=(0, 1, 5))
def _init(treedef, precision, leaves, x0, u0, horizon):
    z0 = jax.tree.unflatten(treedef, leaves).model.lift(x0)
    estimate = jnp.broadcast_to(z0, (horizon + 1, *z0.shape)), jnp.broadcast_to(u0, (horizon, *u0.shape))
    return estimate if precision == "float64" else to_float32(estimate)


class IterativeMPC(AbstractController):
    """Iterative-QP MPC with an `AbstractLiftedModel` (module docstring); `dt` is the model's
    sampling time (s), if it has one.

    **Arguments:**
    - `model`: the prediction model (`KBM`, `NM`, ...) working on one sample.
    - `system`: the plant's `ControlAffineSystem` (sizes, input limits, default constraints).
    - `config`: `MPCConfig` (the paper's tuning if omitted).
    - `constraints`: `Constraints` (from `system` if omitted).
    - `osqp_settings`: `OSQPSettings` overriding `osqp_backend.DEFAULT_OSQP_SETTINGS`; given,
      the QPs are solved with OSQP (`qp_backend` `None` or `OSQPBackend`).
    - `name`: a label.
    - `domain`: the states the model is trusted on, `LinearConstraints` on the state; `"model"`
      (default) the model's training domain (`domain.training_domain`: a KBM's; none for the
      nominal model), `None` no check.
    - `precision`: `"float64"` (default) or, for a KBM, `"float32"`: the jitted linearization,
      condensing and update in float32 (`kbjax.mpc.precision`); the QP is solved in float64.
    - `qp_backend`: the class (or factory `(n, A_pattern, P_pattern, **settings) ->
      AbstractQPBackend`) of the QP solver; `None` (default): `DAQPBackend`, or `OSQPBackend`
      when `osqp_settings` is given. The controller's `backend` is its instance; with soft
      output rows and a backend whose class sets `exact_penalty` (DAQP), an
      `qp.ExactPenaltyBackend` of two instances (the hard QP's and the softened
      QP's, its fallback), so that soft rows cost about what hard ones do. The repr names it.

    **Attributes** (besides `AbstractController`'s): `n_moves` (input moves over the horizon),
    `prediction` (how the model predicts: its class name; `kbmpc` says `"lifted"` or
    `"re-lifted"`).
    """

    def __init__(self, model: AbstractLiftedModel, system: ControlAffineSystem, config: MPCConfig | None = None,
                 constraints: Constraints | None = None, osqp_settings: OSQPSettings | None = None,
                 name: str = "mpc", domain: str | LinearConstraints | None = "model",
                 precision: str = "float64", qp_backend: Callable[..., AbstractQPBackend] | None = None) -> None:
        config = MPCConfig() if config is None else config
        constraints = constraints_from_system(system) if constraints is None else constraints
        if not isinstance(config, MPCConfig):
            raise InvalidInputError(f"config must be an MPCConfig, got {type(config).__name__}")
        if not isinstance(constraints, Constraints):
            raise InvalidInputError(f"constraints must be a Constraints, got {type(constraints).__name__}")
        config.check_sizes(system.n_y, system.n_u)
        constraints.check_sizes(system.n_y, system.n_u)
        self.system, self.config, self.name = system, config, name
        self.precision = check_precision(precision, model, name)
        self.horizon, self.m, self.dt = config.horizon, system.n_u, getattr(model, "dt", None)
        u_min, u_max = (np.asarray(b, np.float64) for b in system.input_bounds)
        soft = config.soft_output_weight is not None
        blocks = config.blocks
        if qp_backend is None:
            qp_backend = DAQPBackend if osqp_settings is None else OSQPBackend
        elif osqp_settings is not None and qp_backend is not OSQPBackend:
            raise InvalidInputError(f"osqp_settings apply to OSQPBackend, but qp_backend is {qp_backend!r}")
        n_s = n_slacks(constraints, self.horizon) if soft else 0
        exact_penalty = n_s > 0 and getattr(qp_backend, "exact_penalty", False)
        self.problem = jax.tree.map(jnp.asarray, MPCProblem(
            model, config.Q, config.R, config.Q_N, constraints, u_min, u_max,
            *((config.soft_output_weight, config.soft_output_quadratic) if soft else (None, None)), blocks=blocks,
            softened=not exact_penalty))
        N = jax.eval_shape(model.lift, jnp.zeros(system.n_x)).shape[0]
        moves = config.n_moves
        in_moves = "" if blocks is None else f", {moves} moves"
        check_fits(f"{name}'s condensed QP (horizon {self.horizon}{in_moves}, lifted dimension {N}, {self.m} inputs)",
                   condensed_qp_bytes(self.horizon, N, self.m, constraints.n_input_rows, constraints.n_output_rows,
                                      soft, moves) + step_program_bytes(self.horizon, N, self.m, moves))

        def backend(softened):
            pattern = constraint_pattern(constraints, self.horizon, soft=softened, blocks=blocks)
            made = qp_backend(pattern.shape[1], pattern,
                              hessian_pattern(constraints, self.horizon, self.m, soft=softened, blocks=blocks),
                              **(osqp_settings or {}))
            if not isinstance(made, AbstractQPBackend):
                raise InvalidInputError(f"qp_backend must make an AbstractQPBackend, got {type(made).__name__}")
            return made

        if exact_penalty:
            self.backend = ExactPenaltyBackend(backend(False), backend(True), n_s, config.soft_output_weight,
                                               config.soft_output_quadratic)
        else:
            self.backend = backend(soft)
        self._leaves, self._treedef = jax.tree.flatten(self.problem)
        self._n_s = n_s
        self._dual_order = dual_shift_order(constraints, self.horizon, soft)
        self.domain = training_domain(model) if isinstance(domain, str) and domain == "model" else domain
        if self.domain is not None and (not isinstance(self.domain, LinearConstraints)
                                        or np.shape(self.domain.G)[1:] != (system.n_x,)):
            raise InvalidInputError(f"domain must be 'model', None or LinearConstraints with G (n_d, {system.n_x})")
        self._outside, self._warned = outside_test(self.domain), False
        self._timings = None
        # Read once: an equinox module's attribute costs microseconds, and a step reads these.
        self._sizes = (system.n_x, system.n_y)
        self._stop = (config.tol, config.defect_tol, config.iter_max, config.max_step_time)
        self.n_moves = moves
        self.prediction = type(model).__name__
        n = n_variables(self.horizon, self.m, blocks)
        self._no_increment = ((jnp.zeros((self.horizon + 1, N, n)), jnp.zeros((self.horizon + 1, N))), jnp.zeros(n))

    def __repr__(self) -> str:
        blocks = self.config.blocks
        resolution = "full resolution" if blocks is None else f"move blocks {list(blocks)}"
        return (f"{type(self).__name__}(name={self.name!r}, horizon={self.horizon}, moves={self.n_moves} "
                f"({resolution}), prediction={self.prediction!r}, precision={self.precision!r}, "
                f"qp_backend={self.backend!r})")

    def with_timings(self, timings: Callable[[str, float], None]) -> "IterativeMPC":
        """This controller (sharing its OSQP workspace) reporting each stage of a step to
        `timings(stage, seconds)`: `"qp_build"` (a jitted linearization and condensing, the
        first of a step with the lifting), `"solve"` (a QP solve), `"update"` (a jitted update
        of the estimate); each waits for its results (`jax.block_until_ready`), so the stages add
        up to the step's time less its Python."""
        timed = copy.copy(self)
        timed._timings = timings
        return timed

    def _timed(self, stage, fn, *args):
        if self._timings is None:
            return fn(*args)
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        self._timings(stage, time.perf_counter() - start)
        return out

    def reset(self) -> None:
        """Reset the QP backend's workspace (`OSQPBackend.reset` forgets OSQP's adapted step size)."""
        self.backend.reset()

    def init(self, x0: np.ndarray, u0: np.ndarray | None = None) -> MPCState:
        """Algorithm 1's initial estimate: `z_hat = lift(x0)` and `u_hat = u0` (zeros if
        omitted) at every stage; zero duals."""
        x0 = check_array("x0", x0, (self.system.n_x,))
        u0 = np.zeros(self.m) if u0 is None else check_array("u0", u0, (self.m,))
        z_hat, u_hat = _init(self._treedef, self.precision, self._leaves, jnp.asarray(x0), jnp.asarray(u0),
                             self.horizon)
        return MPCState(z_hat, u_hat, np.zeros(self.backend.n_c))

    def step(self, state: MPCState, x: np.ndarray, y_ref: np.ndarray) -> tuple[np.ndarray, MPCState, StepInfo]:
        """One MPC step from the measured state `x: (n_x,)` with `y_ref: (N_p, n_y)` (the
        reference at the next `N_p` samples). Returns `(u: (m,) numpy, next state, StepInfo)`:
        the first input of the plan, clipped to the input limits, and the shifted estimate."""
        u, state, info, _ = self._run(state, x, y_ref, shift=True)
        return u, state, info

    def solve(self, state: MPCState, x: np.ndarray, y_ref: np.ndarray) -> tuple[MPCState, StepInfo]:
        """The iterations of one step without applying or shifting: `(plan, StepInfo)` with
        `plan` the final estimate (`MPCState`, `u_hat` its inputs) and duals."""
        _, plan, info, _ = self._run(state, x, y_ref, shift=False)
        return plan, info

    def _run(self, state, x, y_ref, shift, model_state=None):
        """The step (`shift`) or its iterations: `(u, MPCState, StepInfo, model state after)`;
        `model_state` is what `_first_qp` builds the step's model from (None here)."""
        start = time.perf_counter()
        # numpy arrays go to the jitted calls as they are: `jnp.asarray` would cost a
        # `device_put` each. A non-finite measured state is a failed QP
        # (the fallback input), not an error: it comes from the plant, not from the caller.
        n_x, n_y = self._sizes
        x = check_array("x", x, (n_x,), finite=False)
        y_ref = check_array("y_ref", y_ref, (self.horizon, n_y))
        self._check_state(state)
        (tol, defect_tol, iter_max, max_step_time), n = self._stop, self.n_moves * self.m
        out_of_domain = self._outside(x)
        if out_of_domain and not self._warned:
            warn_outside(self.name, self.domain, x)
            self._warned = True
        z_hat, u_hat, y = state.z_hat, state.u_hat, state.y_dual
        (qp, sens, z0), leaves, model_state = self._first_qp(model_state, x, y_ref, z_hat, u_hat)
        tree, precision = self._treedef, self.precision
        iterations = failures = inaccurate = qp_iters = 0
        step_norm = defect = np.inf
        converged = time_limited = False
        updated, slack = None, 0.0
        while True:
            sol = self._timed("solve", self.backend.solve_packed, np.asarray(qp), y)
            qp_iters += sol.iterations
            if not accepted(sol.status):  # keep the estimate as it is (see the module docstring)
                failures = 1
                break
            iterations += 1
            inaccurate += sol.status == QPStatus.SOLVED_INACCURATE
            y = sol.y
            step_norm = float(np.max(np.abs(sol.x[:n])))
            if self._n_s:
                slack = float(np.max(sol.x[n : n + self._n_s] + sol.x[n + self._n_s :], initial=0.0))
            updated = self._timed("update", _update, tree, precision, leaves, z0, y_ref, z_hat, u_hat, sens,
                                  sol.x)
            (z_hat, u_hat), scalars = updated[0], np.asarray(updated[2])
            defect = float(scalars[-1])
            converged = step_norm < tol or (defect_tol is not None and defect < defect_tol)
            if converged or iterations == iter_max:
                break
            if max_step_time is not None and time.perf_counter() - start > max_step_time:
                time_limited = True
                break
            qp, sens, _ = self._timed("qp_build", _qp, tree, precision, leaves, x, y_ref, z_hat, u_hat)
        if updated is None:  # the first QP failed: the shifted previous plan, unchanged
            updated = self._timed("update", _update, tree, precision, leaves, z0, y_ref, z_hat, u_hat,
                                  *self._no_increment)
            scalars = np.asarray(updated[2])
            defect = float(scalars[-1])
        estimate, shifted, _ = updated
        u, cost = scalars[: self.m], scalars[self.m]
        z_hat, u_hat = shifted if shift else estimate
        if failures:
            z_hat, u_hat, y = _restart_if_broken(True, x, z0, z_hat, u_hat, y)
            y = np.asarray(y)
        if shift:
            y = self._shift_duals(y)
        info = StepInfo(iterations, failures, int(inaccurate), converged, step_norm, defect, float(cost),
                        qp_iters, sol.status_name, time_limited, out_of_domain, slack, self.n_moves)
        return u, MPCState(z_hat, u_hat, y), info, model_state

    def _first_qp(self, model_state, x, y_ref, z_hat, u_hat):
        """The step's first `_qp` call, `(packed QP, (Z, w) of the Sensitivities, lifted x)`, with
        the problem leaves the step's later calls use and the model state after it (the model
        is fixed here: `self._leaves`, `None`)."""
        return self._timed("qp_build", _qp, self._treedef, self.precision, self._leaves, x, y_ref, z_hat,
                           u_hat), self._leaves, None

    def _check_state(self, state):
        shapes = self._no_increment[0][1].shape, (self.horizon, self.m), (self.backend.n_c,)
        if not (isinstance(state, MPCState)
                and (np.shape(state.z_hat), np.shape(state.u_hat), np.shape(state.y_dual)) == shapes):
            got = (tuple(np.shape(getattr(state, k, None)) for k in ("z_hat", "u_hat", "y_dual"))
                   if isinstance(state, MPCState) else type(state).__name__)
            raise InvalidInputError(f"state must be an MPCState of this controller (from its init or step) with "
                                    f"z_hat, u_hat, y_dual of shapes {shapes}, got {got}")

    def _shift_duals(self, y):
        """The duals one stage earlier, matching the shifted estimate (`dual_shift_order`)."""
        return y[self._dual_order]


def kbmpc(model: AbstractLiftedModel, config: MPCConfig | None = None, constraints: Constraints | None = None,
          osqp_settings: OSQPSettings | None = None, domain: str | LinearConstraints | None = "model",
          precision: str = "float64", relift: bool | None = None,
          qp_backend: Callable[..., AbstractQPBackend] | None = None) -> IterativeMPC:
    """K-BMPC (Algorithm 1) with the identified `KBM` `model` (or a `ReliftedKBM` of one); the
    paper's tuning by default; `domain` (the model's training domain), `precision` and
    `qp_backend` (DAQP by default, OSQP with `osqp_settings`) as in `IterativeMPC`.

    `relift`: predict with `kbjax.relifted.ReliftedKBM(model)`, the KBM whose predicted state is
    lifted again at every step (a model of the `n_x` states, linearized like LMPC's); `False`
    the paper's prediction in the lifted space; `None` (default) re-lifted when the horizon is
    longer than `LONG_HORIZON` steps (the paper's 20: beyond about 3 s the lifted prediction of
    the tractor-trailer's KBM is worse than the nominal model's, the re-lifted one stays close
    to a calibrated model's). The controller's `prediction` says which (`"lifted"` or
    `"re-lifted"`). A re-lifted K-BMPC runs in float64 only.
    """
    if isinstance(model, ReliftedKBM):
        if relift is False:
            raise InvalidInputError("relift=False asks for the lifted prediction, but model is a ReliftedKBM: "
                                    "pass its KBM (model.kbm) instead")
        relifted = model
    elif isinstance(model, AbstractLiftedModel) and model.identified_model() is model:
        config = MPCConfig() if config is None else config
        relifted = ReliftedKBM(model) if predicts_relifted(config.horizon, relift) else None
    else:
        raise InvalidInputError(f"model must be a KBM or a ReliftedKBM, got {type(model).__name__}")
    if relifted is not None and precision != "float64":
        raise InvalidInputError(f"precision {precision!r}: the re-lifted K-BMPC (relift=True, the default beyond "
                                f"{LONG_HORIZON} steps) runs in float64; pass relift=False for the lifted one")
    controller = IterativeMPC(model if relifted is None else relifted, model.system, config, constraints,
                              osqp_settings, name="kbmpc", domain=domain, precision=precision, qp_backend=qp_backend)
    controller.prediction = "lifted" if relifted is None else "re-lifted"
    return controller


def lmpc(system: ControlAffineSystem, dt: float = 0.05, config: MPCConfig | None = None,
         constraints: Constraints | None = None, params: Any = None,
         osqp_settings: OSQPSettings | None = None,
         qp_backend: Callable[..., AbstractQPBackend] | None = None) -> IterativeMPC:
    """LMPC: the nominal RK4 model (or `params`) iteratively linearized like K-BMPC (its QP
    backend chosen the same way, `IterativeMPC`)."""
    return IterativeMPC(_nominal_model(system, dt, params), system, config, constraints, osqp_settings,
                        name="lmpc", qp_backend=qp_backend)


def _nominal_model(system, dt, params):
    """`NM(system, dt, params)` with `params` checked against the system's bounds."""
    if params is not None:
        system.check_params(params)
    return NM(system, dt, params)


# NMPC iterates to convergence; the QPs must then be solved to high accuracy, or the ADMM
# error (about eps) would keep the increments from falling below the SQP tolerance.
NMPC_OSQP_SETTINGS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000}


# NMPC's iteration settings: SQP until the step is below 1e-6 (no defect test).
NMPC_ITERATIONS = {"iter_max": 50, "tol": 1e-6, "defect_tol": None}


def nmpc_config(config: MPCConfig | None = None) -> MPCConfig:
    """`config`'s horizon, weights and safety settings (the paper's if omitted) with
    `NMPC_ITERATIONS`."""
    config = MPCConfig() if config is None else config
    return MPCConfig(config.horizon, config.Q, config.R, config.Q_N, **NMPC_ITERATIONS,
                     soft_output_weight=config.soft_output_weight,
                     soft_output_quadratic=config.soft_output_quadratic, max_step_time=config.max_step_time,
                     moves=config.moves)


def nmpc(system: ControlAffineSystem, dt: float = 0.05, config: MPCConfig | None = None,
         constraints: Constraints | None = None, params: Any = None,
         osqp_settings: OSQPSettings | None = None) -> IterativeMPC:
    """NMPC: the nominal model (or `params`, e.g. the plant's true ones for an oracle) solved to
    convergence by SQP; `config` defaults to `nmpc_config()` (the paper's weights, iterated to
    convergence); a given `config` is used as it is. Its QPs are solved by OSQP to
    `NMPC_OSQP_SETTINGS` (the solver its agreement with CasADi + IPOPT was measured with)."""
    config = nmpc_config() if config is None else config
    settings = {**NMPC_OSQP_SETTINGS, **(osqp_settings or {})}
    return IterativeMPC(_nominal_model(system, dt, params), system, config, constraints, settings, name="nmpc")


CONTROLLERS = {"kbmpc": kbmpc, "lmpc": lmpc, "nmpc": nmpc}
