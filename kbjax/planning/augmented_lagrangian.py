"""An augmented-Lagrangian solver for smooth problems `min f(z) s.t. h(z) = 0, g(z) <= 0`.

Outer loop (Python): the Powell-Hestenes-Rockafellar augmented Lagrangian

    L(z; lam, nu, rho) = f + lam.h + rho/2 |h|^2 + 1/(2 rho) sum(max(0, nu + rho g)^2 - nu^2),

then `lam += rho h`, `nu = max(0, nu + rho g)`, and `rho *= 10` whenever the constraint
violation did not shrink by 4x (Nocedal & Wright, Algorithm 17.4 and eq. 17.65).

Inner loop (one `lax.while_loop`, jit-compiled once per problem shape): L-BFGS directions from
`optax.scale_by_lbfgs` with an Armijo backtracking line search. The loop body evaluates the
value and gradient exactly once, at the trial point, so the expensive gradient is compiled
once; optax's own line searches trace it two or three times, which costs tens of seconds of
compilation for the tractor-trailer's RK4. The memory restarts whenever a step has no positive
curvature or the direction is not a descent direction.
"""

import typing
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

__all__ = ["ARMIJO", "MEMORY", "Solution", "minimize"]

ARMIJO = 1e-4
MEMORY = 20


class Solution(typing.NamedTuple):
    """`z` the solution, `h` and `g` there; `violation` max(|h|, max(g, 0)); `grad_norm` of the
    last subproblem (inf-norm); `outer`/`inner` iteration counts; `converged` if violation < tol."""

    z: np.ndarray
    h: np.ndarray
    g: np.ndarray
    violation: float
    grad_norm: float
    outer: int
    inner: int
    converged: bool


class _State(typing.NamedTuple):
    z: jax.Array  # accepted point
    value: jax.Array
    grad: jax.Array
    aux: tuple  # (h, g) at z
    direction: jax.Array
    step: jax.Array
    memory: optax.OptState
    iteration: jax.Array
    done: jax.Array


def _lagrangian(problem, z, lam, nu, rho):
    f, h, g = problem(z)
    shifted = jnp.maximum(0.0, nu + rho * g)
    value = f + lam @ h + 0.5 * rho * (h @ h) + (shifted @ shifted - nu @ nu) / (2.0 * rho)
    return value, (h, g)


@eqx.filter_jit
def _minimize_subproblem(problem, z0, lam, nu, rho, max_iter, gtol):
    """Minimise `L(.; lam, nu, rho)` from `z0`; returns the final state."""
    lbfgs = optax.scale_by_lbfgs(MEMORY)
    value_and_grad = jax.value_and_grad(lambda z: _lagrangian(problem, z, lam, nu, rho),
                                        has_aux=True)

    def body(s):
        trial = s.z + s.step * s.direction
        (value, aux), grad = value_and_grad(trial)
        slope = s.grad @ s.direction
        accept = jnp.isfinite(value) & (value <= s.value + ARMIJO * s.step * slope)

        # On acceptance: the next direction, restarting the memory if the pair (dz, dgrad) has
        # no positive curvature (it would make the L-BFGS matrix indefinite) or if the
        # direction does not descend.
        curvature = (trial - s.z) @ (grad - s.grad)
        memory = jax.tree.map(lambda a, b: jnp.where(curvature > 0, a, b), s.memory,
                              lbfgs.init(trial))
        update, memory = lbfgs.update(grad, memory, trial)
        restart = ~(grad @ update > 0)
        fresh_update, fresh_memory = lbfgs.update(grad, lbfgs.init(trial), trial)
        update, memory = jax.tree.map(lambda a, b: jnp.where(restart, a, b),
                                      (fresh_update, fresh_memory), (update, memory))
        accepted = _State(trial, value, grad, aux, -update, jnp.ones_like(s.step), memory,
                          s.iteration + 1, jnp.max(jnp.abs(grad)) < gtol)
        # On rejection: backtrack by a safeguarded quadratic interpolation of the value.
        curv = value - s.value - s.step * slope
        shrink = jnp.where(jnp.isfinite(value) & (curv > 0), -slope * s.step / (2.0 * curv), 0.5)
        rejected = s._replace(step=s.step * jnp.clip(shrink, 0.1, 0.5), iteration=s.iteration + 1,
                              done=s.step < 1e-12)
        return jax.tree.map(lambda a, b: jnp.where(accept, a, b), accepted, rejected)

    def cond(s):
        return (s.iteration < max_iter) & ~s.done

    # The first pass evaluates z0 itself (step 0) and always accepts it (value starts at inf).
    _, h0, g0 = jax.eval_shape(problem, z0)
    init = _State(z0, jnp.asarray(jnp.inf), jnp.zeros_like(z0),
                  (jnp.zeros(h0.shape), jnp.zeros(g0.shape)), jnp.zeros_like(z0),
                  jnp.asarray(0.0), lbfgs.init(z0), jnp.asarray(0), jnp.asarray(False))
    return jax.lax.while_loop(cond, body, init)


def minimize(problem: Callable[[jax.Array], tuple[jax.Array, jax.Array, jax.Array]], z0: ArrayLike, *,
             tol: float = 1e-7, gtol: float = 1e-6, rho0: float = 10.0, rho_max: float = 1e8,
             max_outer: int = 30, max_inner: int = 400) -> Solution:
    """Solve `min f s.t. h = 0, g <= 0` where `problem(z) -> (f, h (n_h,), g (n_g,))`.

    `problem` is a pytree (an `eqx.Module`) so that solving another instance of the same shape
    does not recompile. Each subproblem runs until its gradient (inf-norm) is below `gtol` or
    for `max_inner` iterations; the solver stops once the violation is below `tol`, or after
    `max_outer` subproblems. Feasibility decides, not the gradient: at the large `rho` that
    tight feasibility needs, L-BFGS rarely reaches a small gradient. Returns a `Solution`.
    """
    z = jnp.asarray(z0, jnp.float64)
    _, h, g = jax.eval_shape(problem, z)
    lam, nu = jnp.zeros(h.shape), jnp.zeros(g.shape)
    rho, previous, inner = rho0, np.inf, 0
    for outer in range(1, max_outer + 1):  # noqa: B007 (`outer` is reported)
        # Numbers go in as arrays: filter_jit would treat Python scalars as static, recompiling.
        s = _minimize_subproblem(problem, z, lam, nu, jnp.float64(rho), jnp.int32(max_inner),
                                 jnp.float64(gtol))
        z, (h, g) = s.z, s.aux
        inner += int(s.iteration)
        violation = max(float(jnp.max(jnp.abs(h), initial=0.0)), float(jnp.max(g, initial=0.0)))
        grad_norm = float(jnp.max(jnp.abs(s.grad)))
        if violation < tol:
            break
        lam, nu = lam + rho * h, jnp.maximum(0.0, nu + rho * g)
        if violation > 0.25 * previous:
            rho = min(10.0 * rho, rho_max)
        previous = violation
    return Solution(np.asarray(z), np.asarray(h), np.asarray(g), violation, grad_norm, outer, inner,
                    violation < tol)
