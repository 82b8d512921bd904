"""Iterative-QP MPC (Algorithm 1) and the three controllers built on it: K-BMPC, LMPC, NMPC.

One step from the measured state `x` and the reference window `y_ref: (N_p, n_y)`:

1. linearize the prediction model along the estimate `(z_hat, u_hat)` and condense the problem
   into a QP in the input increment `du` (`linearize`, `condense`; one jitted call);
2. solve it (OSQP), update `u_hat += du*`, `z_hat += dz*` (eq. 18), and repeat from 1 until
   `max |du*| < tol` or `iter_max` QPs;
3. apply `u_hat_0`, clipped to the physical input limits, and shift the estimate (eq. 19).

The three controllers differ only in the prediction model and the iteration limits:

- `kbmpc(model)`: the identified KBM, `iter_max = 3` (the paper's K-BMPC);
- `lmpc(system)`: the nominal RK4 model, iteratively linearized the same way, `iter_max = 3`;
- `nmpc(system)`: the nominal model iterated to convergence (Gauss-Newton SQP, full steps,
  `max |du| < 1e-6`, at most 50 QPs, OSQP tolerances 1e-9); its fixed points are
  KKT points of the nonlinear problem (eq. 14).

The controller state `MPCState` (estimate and the QP's dual warm start) is an explicit value:
`init(x0, u0) -> state`, `step(state, x, y_ref) -> (u, state, info)`. The OSQP workspace is
the one stateful part. A QP that OSQP does not solve (infeasible, iteration limit, non-finite
data) ends the step's iterations: the controller keeps the estimate it had (at the first
iteration, the shifted previous plan), applies its first input clipped to the bounds, and
counts the failure in `info`. The pure pieces of a step (`build_qp`, `apply_increment`,
`objective`, `shift_estimate`) work on one sample under `jit`, so a JAX QP solver can run the
same iteration inside `lax.scan` and `vmap`; `IterativeMPC` is the Python driver around OSQP.
"""

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InvalidInputError
from ..models import NM, PredictionModel
from ..validation import check_array
from .condense import Sensitivities, condense, constraint_pattern, state_sensitivities
from .linearize import linearize
from .osqp_backend import FAILED, INACCURATE, OSQPBackend, shift_duals
from .problem import MPCConfig, constraints_from_system


class MPCProblem(eqx.Module):
    """The data of the jitted part of a controller: the model, the weights `Q, R, Q_N`, the
    `Constraints`, the physical input limits `u_min, u_max: (m,)`."""

    model: PredictionModel
    Q: jax.Array
    R: jax.Array
    Q_N: jax.Array
    constraints: object
    u_min: jax.Array
    u_max: jax.Array


class MPCState(eqx.Module):
    """Controller state: estimate `z_hat: (N_p+1, N)`, `u_hat: (N_p, m)`; the QP duals `y_dual:
    (n_c,)` (warm start)."""

    z_hat: jax.Array
    u_hat: jax.Array
    y_dual: np.ndarray


class StepInfo(NamedTuple):
    """What one controller step did: `iterations` (QPs solved), `qp_failures` (0 or 1),
    `qp_inaccurate` (QPs OSQP solved only to its inaccurate tolerance, accepted), `converged`
    (`max |du| < tol` reached), `step_norm` (the last `max |du|`), `cost` (eq. 14 at the final
    estimate), `qp_iterations` (ADMM iterations, summed), `status` (the last OSQP status)."""

    iterations: int
    qp_failures: int
    qp_inaccurate: int
    converged: bool
    step_norm: float
    cost: float
    qp_iterations: int
    status: str


def build_qp(problem, x, y_ref, z_hat, u_hat):
    """The QP of the increment at the estimate: `(QP, J_0, Sensitivities)` (see `condense`)."""
    lin = linearize(problem.model, x, z_hat, u_hat)
    sens = state_sensitivities(lin)
    qp, J0 = condense(lin, sens, u_hat, y_ref, problem.Q, problem.R, problem.Q_N, problem.constraints)
    return qp, J0, sens


def objective(problem, z_hat, u_hat, y_ref):
    """The cost of eq. (14) (module docstring of `problem`) of the estimate `(z_hat, u_hat)`."""
    e = jax.vmap(problem.model.output)(z_hat[1:]) - y_ref
    track = jnp.einsum("ka,ab,kb->", e[:-1], problem.Q, e[:-1]) + e[-1] @ problem.Q_N @ e[-1]
    return track + jnp.einsum("ka,ab,kb->", u_hat, problem.R, u_hat)


def apply_increment(sens, z_hat, u_hat, du):
    """Eq. (18): `(z_hat + dz, u_hat + du)` with `dz` from the condensed linear model."""
    return z_hat + sens.dz(du), u_hat + du.reshape(u_hat.shape)


def shift_estimate(z_hat, u_hat):
    """Eq. (19): the estimate one step later, its last stage repeated."""
    return (jnp.concatenate([z_hat[1:], z_hat[-1:]]), jnp.concatenate([u_hat[1:], u_hat[-1:]]))


@jax.jit
def _iterate(problem, x, y_ref, z_hat, u_hat, sens, du):
    """Apply the last increment (zero before the first QP), then build the next QP: one
    compiled function for every iteration."""
    z_hat, u_hat = apply_increment(sens, z_hat, u_hat, du)
    qp, _, sens = build_qp(problem, x, y_ref, z_hat, u_hat)
    return qp, sens, z_hat, u_hat


@functools.partial(jax.jit, static_argnames="shift")
def _finish(problem, y_ref, z_hat, u_hat, sens, du, shift):
    z_hat, u_hat = apply_increment(sens, z_hat, u_hat, du)
    cost = objective(problem, z_hat, u_hat, y_ref)
    u = jnp.clip(u_hat[0], problem.u_min, problem.u_max)
    if shift:
        z_hat, u_hat = shift_estimate(z_hat, u_hat)
    return u, cost, z_hat, u_hat


@functools.partial(jax.jit, static_argnums=3)
def _init(problem, x0, u0, horizon):
    z0 = problem.model.lift(x0)
    return jnp.broadcast_to(z0, (horizon + 1, *z0.shape)), jnp.broadcast_to(u0, (horizon, *u0.shape))


class IterativeMPC:
    """Iterative-QP MPC with a `PredictionModel` (module docstring).

    **Arguments:**
    - `model`: the prediction model (`KBM`, `NM`, ...) working on one sample.
    - `system`: the plant's `ControlAffineSystem` (sizes, input limits, default constraints).
    - `config`: `MPCConfig` (the paper's tuning if omitted).
    - `constraints`: `Constraints` (from `system` if omitted).
    - `osqp_settings`: OSQP settings overriding `osqp_backend.DEFAULT_SETTINGS`.
    - `name`: a label.
    """

    def __init__(self, model, system, config=None, constraints=None, osqp_settings=None, name="mpc"):
        config = MPCConfig() if config is None else config
        constraints = constraints_from_system(system) if constraints is None else constraints
        config.check_sizes(system.n_y, system.n_u)
        constraints.check_sizes(system.n_y, system.n_u)
        self.system, self.config, self.name = system, config, name
        self.horizon, self.m = config.horizon, system.n_u
        u_min, u_max = (np.asarray(b, np.float64) for b in system.input_bounds)
        self.problem = jax.tree.map(jnp.asarray, MPCProblem(
            model, config.Q, config.R, config.Q_N, constraints, u_min, u_max))
        self.backend = OSQPBackend(self.horizon * self.m, constraint_pattern(constraints, self.horizon),
                                   **(osqp_settings or {}))
        self._rows = (constraints.n_input_rows, constraints.n_output_rows)
        N, n = jax.eval_shape(model.lift, jnp.zeros(system.n_x)).shape[0], self.horizon * self.m
        self._no_increment = (Sensitivities(jnp.zeros((self.horizon + 1, N, n)),
                                            jnp.zeros((self.horizon + 1, N))), jnp.zeros(n))

    def init(self, x0, u0=None):
        """Algorithm 1's initial estimate: `z_hat = lift(x0)` and `u_hat = u0` (zeros if
        omitted) at every stage; zero duals."""
        x0 = check_array("x0", x0, (self.system.n_x,))
        u0 = np.zeros(self.m) if u0 is None else check_array("u0", u0, (self.m,))
        z_hat, u_hat = _init(self.problem, jnp.asarray(x0), jnp.asarray(u0), self.horizon)
        return MPCState(z_hat, u_hat, np.zeros(self.backend.n_c))

    def step(self, state, x, y_ref):
        """One MPC step from the measured state `x: (n_x,)` with `y_ref: (N_p, n_y)` (the
        reference at the next `N_p` samples). Returns `(u: (m,) numpy, next state, StepInfo)`:
        the first input of the plan, clipped to the input limits, and the shifted estimate."""
        return self._run(state, x, y_ref, shift=True)

    def solve(self, state, x, y_ref):
        """The iterations of one step without applying or shifting: `(plan, StepInfo)` with
        `plan` the final estimate (`MPCState`, `u_hat` its inputs) and duals."""
        _, plan, info = self._run(state, x, y_ref, shift=False)
        return plan, info

    def _run(self, state, x, y_ref, shift):
        x, y_ref = jnp.asarray(x, jnp.float64), jnp.asarray(y_ref, jnp.float64)
        if y_ref.shape != (self.horizon, self.system.n_y):
            raise InvalidInputError(f"y_ref must be ({self.horizon}, {self.system.n_y}), got {y_ref.shape}")
        problem, cfg = self.problem, self.config
        z_hat, u_hat, y = state.z_hat, state.u_hat, state.y_dual
        qp, sens, z_hat, u_hat = _iterate(problem, x, y_ref, z_hat, u_hat, *self._no_increment)
        failures = inaccurate = qp_iters = 0
        step_norm = np.inf
        for it in range(1, cfg.iter_max + 1):
            sol = self.backend.solve(qp, y)
            qp_iters += sol.iterations
            if sol.status == FAILED:
                # Keep the estimate as it is (the shifted previous plan at the first iteration).
                failures, it = 1, it - 1
                sens, du = self._no_increment
                break
            inaccurate += sol.status == INACCURATE
            du, y = sol.x, sol.y
            step_norm = float(np.max(np.abs(du)))
            if step_norm < cfg.tol or it == cfg.iter_max:
                break
            qp, sens, z_hat, u_hat = _iterate(problem, x, y_ref, z_hat, u_hat, sens, du)
        u, cost, z_hat, u_hat = _finish(problem, y_ref, z_hat, u_hat, sens, du, shift)
        if shift:
            y = shift_duals(y, *self._rows, self.horizon)
        info = StepInfo(it, failures, int(inaccurate), step_norm < cfg.tol, step_norm, float(cost),
                        qp_iters, sol.detail)
        return np.asarray(u), MPCState(z_hat, u_hat, y), info


def kbmpc(model, config=None, constraints=None, osqp_settings=None):
    """K-BMPC (Algorithm 1) with the identified `KBM` `model`; the paper's tuning by default."""
    return IterativeMPC(model, model.lifting.system, config, constraints, osqp_settings, name="kbmpc")


def lmpc(system, dt=0.05, config=None, constraints=None, params=None, osqp_settings=None):
    """LMPC: the nominal RK4 model (or `params`) iteratively linearized like K-BMPC."""
    return IterativeMPC(NM(system, dt, params), system, config, constraints, osqp_settings, name="lmpc")


# NMPC iterates to convergence; the QPs must then be solved to high accuracy, or the ADMM
# error (about eps) would keep the increments from falling below the SQP tolerance.
NMPC_OSQP_SETTINGS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000}


def nmpc(system, dt=0.05, config=None, constraints=None, params=None, osqp_settings=None):
    """NMPC: the nominal model (or `params`, e.g. the plant's true ones for an oracle) solved to
    convergence by SQP; `config` defaults to the paper's weights with `iter_max = 50`,
    `tol = 1e-6`."""
    config = MPCConfig(iter_max=50, tol=1e-6) if config is None else config
    settings = {**NMPC_OSQP_SETTINGS, **(osqp_settings or {})}
    return IterativeMPC(NM(system, dt, params), system, config, constraints, settings, name="nmpc")


CONTROLLERS = {"kbmpc": kbmpc, "lmpc": lmpc, "nmpc": nmpc}
