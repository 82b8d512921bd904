"""The closed loop of a batch of episodes as one jitted `lax.scan`, with the JAX QP backend.

One scan step is one sample of every episode of the batch: each episode's controller runs
Algorithm 1 (`kbjax.mpc.controllers`) from its (noisy) measured state and the common reference
window, and its plant (RK4 with the episode's own `mu`, `kappa`, under the input delay and
dead zone of `disturbances`) moves on. The controller's
iterations are those of `IterativeMPC._run`, vectorized:

1. build the QP of the increment at the estimate (`linearize`, the sensitivities, `condense`),
   for every episode (`jax.vmap`), from the measured state lifted once per step;
2. solve the batch's QPs with `jax_qp.solve_qp_batch`, warm-started from the zero increment and
   the episode's duals and step size `rho` (what the OSQP backend's workspace keeps);
3. an episode whose QP is solved applies the increment (eq. 18) and goes on unless it has
   converged (`MPCConfig`: `max |du| < tol`, or `estimate_defect < defect_tol`) or has solved
   `iter_max` QPs; one whose QP fails keeps its estimate and stops (the failure is counted);
4. repeat from 1 while any episode goes on (`lax.while_loop`: the batch takes as many
   iterations as its slowest episode; the others are frozen);
5. apply `u_hat_0` clipped to the input limits (0 where it is not finite), shift the estimate
   (eq. 19) and the duals; after a failed QP, `controllers.restart_if_broken` (the fallback
   policy `IterativeMPC` applies): a non-finite estimate restarts from the measured state and
   non-finite duals from zero.

Move blocking (`MPCConfig.moves`, `kbjax.mpc.problem`): the controller's `MPCProblem.blocks`
parametrize the batch's QPs as they do `IterativeMPC`'s (`n_b m` variables), so a long look-ahead
costs about `N_p n_b` instead of `N_p^2` per QP build. The input rows a block repeats are merged
into one row each before the ADMM (`kbjax.mpc.row_merge`, `BatchedMPC.row_groups`: the same
solution with fewer rows, 264 instead of 400 at 80 steps and 12 moves); the duals kept for the
warm start stay in `condense`'s layout.

Not batched: soft output constraints (`MPCConfig.soft_output_weight`; `BatchedMPC` refuses
them) and the wall-time bound `max_step_time`.

Precision (`BatchedMPC.precision`, `kbjax.mpc.precision`): `"float64"` (default) or, for a
KBM, `"float32"`: the QPs' building and ADMM, the estimate and its defect in float32, the
measured state lifted and the plant's input in float64. Its agreement with the float64 loop
and with the OSQP controller (time and the constraints met on the plant) is measured by
`experiments/bench_montecarlo.py --precision float64 float32 --agreement K`; the predicted
outputs meet their constraints to the ADMM's tolerance in that precision.

The sensitivities are `condense.state_sensitivities` with the model's own product per stage
(`AbstractLiftedModel.stage_product`: for the KBM `A_k M = A M + sum_j u_hat_kj H_j M` with
`[A; H_1; ..; H_m]` the same for every episode, so under `vmap` one matrix product over the
whole batch per stage), keeping only the output rows (all that `condense` reads for a model
with `C = [I, 0]`); the new estimate comes from a rollout of the linear model
(`condense.linear_rollout`, eq. 17) instead of the full `(N_p+1, N, N_p m)` sensitivities. The
QP and the estimate are those of `build_qp` and `apply_increment` (to rounding;
`tests/test_montecarlo.py`).

Arrays are batch-first here: `x: (B, n_x)`, `z_hat: (B, N_p+1, N)`, ...
"""

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from ..errors import InvalidInputError
from ..mpc.condense import (
    Weights,
    condense,
    dual_shift_order,
    expand_moves,
    linear_rollout,
    state_sensitivities,
)
from ..mpc.controllers import IterativeMPC, estimate_defect, objective, restart_if_broken, shift_estimate
from ..mpc.jax_qp import JaxQPSettings, WarmStart, solve_qp_batch
from ..mpc.linearize import linearize
from ..mpc.precision import check_precision, clipped_float64, in_precision, to_float32, to_float64
from ..mpc.qp import QPStatus, accepted
from ..mpc.row_merge import merge, repeated_row_groups, spread_duals
from ..simulate import rk4_step
from ..systems.base import ControlAffineSystem
from .disturbances import plant_input

__all__ = ["DEFAULT_QP_SETTINGS", "BatchedMPC", "ControllerState", "Plant", "StepRecord", "controller_step",
           "init_controller", "Episodes", "measurement_noise", "segment"]

# ADMM settings of the batched controller: the OSQP backend's tolerances (1e-5), check
# interval (5) and Ruiz rounds (2, as `osqp_backend.DEFAULT_OSQP_SETTINGS`); a budget of 500
# iterations: warm-started QPs of the closed loop take far fewer, so the budget only stops a
# QP that would not converge, and a batch is never held up longer.
DEFAULT_QP_SETTINGS = JaxQPSettings(eps_abs=1e-5, eps_rel=1e-5, max_iter=500, check_every=5,
                                    adaptive_rho_interval=25, scaling=2)


class BatchedMPC(eqx.Module):
    """An `IterativeMPC` as the data of the batched loop: its `MPCProblem`, the ADMM
    `qp_settings` (`JaxQPSettings`), and, static, `horizon`, `iter_max`, `tol`, `defect_tol`
    (`MPCConfig`'s), `name`, `precision` (module docstring);
    `dual_order: (n_c,)` the gather that shifts the duals one stage (`dual_shift_order`);
    `row_groups` (static) the merged row of each QP row (`row_merge.repeated_row_groups`; `None`
    when no row repeats)."""

    problem: object
    qp_settings: JaxQPSettings
    dual_order: jax.Array
    horizon: int = eqx.field(static=True)
    iter_max: int = eqx.field(static=True)
    tol: float = eqx.field(static=True)
    defect_tol: float | None = eqx.field(static=True)
    name: str = eqx.field(static=True)
    precision: str = eqx.field(static=True, default="float64")
    row_groups: tuple[int, ...] | None = eqx.field(static=True, default=None)

    @classmethod
    def from_controller(cls, controller: IterativeMPC, qp_settings: JaxQPSettings = DEFAULT_QP_SETTINGS,
                        precision: str = "float64") -> "BatchedMPC":
        """The batched form of `controller` (an `IterativeMPC`: `kbmpc(model)`, `lmpc(...)`)
        with hard output constraints (soft ones, `MPCConfig.soft_output_weight`, are not
        batched), in `precision` (`"float64"`, or `"float32"` for a KBM: module docstring)."""
        if getattr(controller.problem, "soft_weight", None) is not None:
            raise InvalidInputError("the batched controller has hard output constraints only; "
                                    "soft_output_weight must be None")
        check_precision(precision, controller.problem.model, controller.name)
        order = dual_shift_order(controller.problem.constraints, controller.horizon)
        cfg = controller.config
        groups = repeated_row_groups(controller.problem.constraints, controller.horizon, controller.problem.blocks)
        return cls(controller.problem, qp_settings, jnp.asarray(order), controller.horizon,
                   cfg.iter_max, float(cfg.tol), cfg.defect_tol, controller.name, precision, groups)


class ControllerState(NamedTuple):
    """Per episode: the estimate `z_hat: (B, N_p+1, N)`, `u_hat: (B, N_p, m)`, the duals
    `y_dual: (B, n_c)` and the ADMM step size `rho: (B,)` (the warm start)."""

    z_hat: jax.Array
    u_hat: jax.Array
    y_dual: jax.Array
    rho: jax.Array


class StepRecord(NamedTuple):
    """One step of every episode, as `IterativeMPC.step`'s `StepInfo`: the applied input
    `u: (B, m)`, `cost` (eq. 14 at the final estimate), `iterations` (QPs solved),
    `failures` (0 or 1), `inaccurate` (QPs solved to the relaxed tolerance), `qp_iterations`
    (ADMM iterations, summed over the step's QPs)."""

    u: jax.Array
    cost: jax.Array
    iterations: jax.Array
    failures: jax.Array
    inaccurate: jax.Array
    qp_iterations: jax.Array


def _qp_at(problem, x, z0, y_ref, z_hat, u_hat):
    """`build_qp`'s QP at the estimate (one episode; `z0` the lifted `x`) and the linearization
    it came from."""
    lin = linearize(problem.model, x, z_hat, u_hat, z0)
    sens = state_sensitivities(lin, problem.model.stage_product(lin, u_hat), output_rows=True, blocks=problem.blocks)
    qp, _ = condense(lin, sens, u_hat, y_ref, Weights(problem.Q, problem.R, problem.Q_N), problem.constraints,
                     problem.blocks)
    return qp, lin


def _apply(problem, lin, z_hat, u_hat, du):
    """Eq. (18) for one episode: `(z_hat + dz, u_hat + du)`; `du` the QP's solution (the moves,
    with move blocking: each held over its block)."""
    du = expand_moves(problem.blocks, du, *u_hat.shape)
    dz = linear_rollout(lin, du.reshape(-1), problem.model.stage_product(lin, u_hat))
    return z_hat + dz, u_hat + du


def _bcast(mask, a):
    return mask.reshape(mask.shape + (1,) * (a.ndim - 1))


class _Iteration(NamedTuple):
    z_hat: jax.Array
    u_hat: jax.Array
    y_dual: jax.Array
    rho: jax.Array
    active: jax.Array
    iterations: jax.Array
    failures: jax.Array
    inaccurate: jax.Array
    qp_iterations: jax.Array


def controller_step(mpc: BatchedMPC, state: ControllerState, x: jax.Array,
                    y_ref: jax.Array) -> tuple[jax.Array, ControllerState, StepRecord]:
    """One step of every episode's controller (module docstring) from the measured states
    `x: (B, n_x)` and the reference window `y_ref: (N_p, n_y)`. Returns `(u: (B, m), next
    ControllerState, StepRecord)`: `u` and the record in float64, the state in
    `mpc.precision`."""
    z0 = jax.vmap(mpc.problem.model.lift)(x)
    u, state, record = in_precision(mpc.precision, _iterate, mpc, state, x, z0, y_ref)
    u = clipped_float64(u, mpc.problem.u_min, mpc.problem.u_max)
    return u, state, to_float64(record._replace(u=u))


def _iterate(mpc, state, x, z0, y_ref):
    """`controller_step` from the lifted `z0: (B, N)` of `x`, in the arrays' precision."""
    problem, s, groups = mpc.problem, mpc.qp_settings, mpc.row_groups
    batch = x.shape[0]
    qp_at = jax.vmap(_qp_at, (None, 0, 0, None, 0, 0))
    apply = jax.vmap(_apply, (None, 0, 0, 0, 0))
    defect_of = jax.vmap(estimate_defect, (None, 0, 0, 0))

    def solve(qp, y_dual, rho):  # the solution and its duals in `condense`'s rows
        merged, y0 = (qp, y_dual) if groups is None else jax.vmap(lambda qp, y: merge(qp, y, groups))(qp, y_dual)
        sol = solve_qp_batch(merged.P, merged.q, merged.A, merged.l, merged.u,
                             WarmStart(jnp.zeros_like(qp.q), y0, rho), s)
        if groups is None:
            return sol, sol.y
        return sol, jax.vmap(lambda qp, merged, y: spread_duals(qp, merged, y, groups))(qp, merged, sol.y)

    def body(c):
        qp, lin = qp_at(problem, x, z0, y_ref, c.z_hat, c.u_hat)
        sol, y = solve(qp, c.y_dual, c.rho)
        finite = jnp.all(jnp.isfinite(sol.x), axis=1) & jnp.all(jnp.isfinite(y), axis=1)
        ok = c.active & accepted(sol.status) & finite
        du = jnp.where(ok[:, None], sol.x, 0.0)
        z_new, u_new = apply(problem, lin, c.z_hat, c.u_hat, du)
        iterations = c.iterations + ok
        converged = jnp.max(jnp.abs(du), axis=1) < mpc.tol
        if mpc.defect_tol is not None:
            converged |= defect_of(problem, z0, z_new, u_new) < mpc.defect_tol
        return _Iteration(
            jnp.where(_bcast(ok, z_new), z_new, c.z_hat), jnp.where(_bcast(ok, u_new), u_new, c.u_hat),
            jnp.where(ok[:, None], y, c.y_dual), jnp.where(c.active, sol.rho, c.rho),
            ok & ~converged & (iterations < mpc.iter_max), iterations, c.failures + (c.active & ~ok),
            c.inaccurate + (ok & (sol.status == QPStatus.SOLVED_INACCURATE)),
            c.qp_iterations + jnp.where(c.active, sol.iterations, 0))

    zeros = jnp.zeros(batch, int)
    start = _Iteration(state.z_hat, state.u_hat, state.y_dual, state.rho, jnp.ones(batch, bool),
                       zeros, zeros, zeros, zeros)
    # Every episode is active at the first iteration: it runs before the loop, which then
    # holds only the iterations some episode needs again (on CPU the same iteration costs
    # more inside a `while_loop` than outside it).
    c = jax.lax.while_loop(lambda c: jnp.any(c.active), body, body(start))
    cost = jax.vmap(objective, (None, 0, 0, None))(problem, c.z_hat, c.u_hat, y_ref)
    u0 = c.u_hat[:, 0]
    u = jnp.clip(jnp.where(jnp.isfinite(u0), u0, 0.0), problem.u_min, problem.u_max)
    z_hat, u_hat = jax.vmap(shift_estimate)(c.z_hat, c.u_hat)
    z_hat, u_hat, y_dual = jax.vmap(restart_if_broken)(c.failures > 0, x, z0, z_hat, u_hat, c.y_dual)
    state = ControllerState(z_hat, u_hat, y_dual[:, mpc.dual_order], c.rho)
    return u, state, StepRecord(u, cost, c.iterations, c.failures, c.inaccurate, c.qp_iterations)


def init_controller(mpc: BatchedMPC, x0: jax.Array) -> ControllerState:
    """Algorithm 1's initial estimate for every episode (as `IterativeMPC.init` with `u0 = 0`):
    `z_hat = lift(x0)` at every stage, zero inputs and duals, `rho` OSQP's initial one."""
    batch, model, settings = x0.shape[0], mpc.problem.model, mpc.qp_settings
    z0 = jax.vmap(model.lift)(x0)
    m = mpc.problem.u_min.shape[0]
    n_c = mpc.dual_order.shape[0]
    state = ControllerState(jnp.broadcast_to(z0[:, None], (batch, mpc.horizon + 1, z0.shape[1])),
                            jnp.zeros((batch, mpc.horizon, m)), jnp.zeros((batch, n_c)),
                            jnp.full(batch, settings.rho))
    return state if mpc.precision == "float64" else to_float32(state)


class Episodes(NamedTuple):
    """What differs between the episodes of a batch: the plant's `params` (leaves `(B,)`), the
    initial plant states `x0: (B, n_x)`, the measurement-noise `keys: (B,)` (`jax.random`
    keys), and, common, the noise's standard deviations `noise_std: (n_x,)` and the
    actuators' `dead_zone: (m,)` widths (`disturbances`)."""

    params: object
    x0: jax.Array
    keys: jax.Array
    noise_std: jax.Array
    dead_zone: jax.Array


def measurement_noise(key: jax.Array, t: ArrayLike, noise_std: jax.Array) -> jax.Array:
    """The noise added to the plant state at sample `t` (`(n_x,)`): a function of the
    episode's key and `t` only, so every backend, batch size and device sees the same."""
    return noise_std * jax.random.normal(jax.random.fold_in(key, t), noise_std.shape)


class Plant(NamedTuple):
    """The simulated plant of a batched closed loop: the `system` (its parameters are each
    episode's, `Episodes.params`) stepped by RK4 every `dt` s."""

    system: ControlAffineSystem
    dt: float


def segment(mpc: BatchedMPC, plant: Plant, y_pad: jax.Array, episodes: Episodes,
            carry: tuple[jax.Array, ControllerState, jax.Array], t0: ArrayLike, steps: ArrayLike,
            length: int) -> tuple[tuple[jax.Array, ControllerState, jax.Array], Any]:
    """`length` samples `t0, t0+1, ..` of the closed loop of the batch (one `lax.scan`);
    samples from `steps` on leave the state as it is. `y_pad: (T + N_p, n_y)` is the reference
    padded with its last sample. The carry is `(x, ControllerState, delay buffer: (B, d, m))`
    (`disturbances`: the plant applies the delayed, dead-zoned input). Returns the new carry
    and per sample `(x_next: (length, B, n_x), StepRecord of (length, B, ...), plant inputs
    (length, B, m))`."""
    horizon, n_y = mpc.horizon, y_pad.shape[1]
    noise = jax.vmap(measurement_noise, (0, None, None))

    def live(carry, t):
        x, ctrl, buffer = carry
        y_ref = jax.lax.dynamic_slice(y_pad, (t + 1, 0), (horizon, n_y))
        u, ctrl, record = controller_step(mpc, ctrl, x + noise(episodes.keys, t, episodes.noise_std), y_ref)
        u_plant, buffer = plant_input(buffer, u, episodes.dead_zone)
        x_next = rk4_step(plant.system, x.T, u_plant.T, episodes.params, plant.dt).T
        return (x_next, ctrl, buffer), (x_next, record, u_plant)

    def idle(carry, t):
        out = jax.eval_shape(live, carry, t)[1]
        return carry, jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), out)

    def step(carry, i):
        t = t0 + i
        return jax.lax.cond(t < steps, live, idle, carry, t)

    return jax.lax.scan(step, carry, jnp.arange(length))
