"""A dense QP solver in JAX: the OSQP algorithm, jit- and vmap-able, with a fixed iteration budget.

It solves

    min 1/2 x'Px + q'x   s.t.   l <= A x <= u,        P: (n, n) PSD,  A: (m, n),

the same problem as OSQP and with the same algorithm as OSQP 1.x (Stellato, Banjac, Goulart,
Bemporad, Boyd, "OSQP: an operator splitting solver for quadratic programs", Math. Prog.
Comp. 2020; notation as there: the splitting `z = Ax`, duals `y`, step sizes `sigma`, `rho`,
relaxation `alpha`). Because `P` and `A` are dense and small (the condensed MPC QP: `n = N_p m`
about 40, `m` about 100), the reduced KKT matrix is formed, Cholesky-factored and inverted densely.

1. **Data.** Infinite bounds are clipped to `+-OSQP_INFTY = 1e30`; `P` is read from its upper
   triangle (as OSQP does).
2. **Scaling** (modified Ruiz equilibration, the paper's Algorithm 2): `settings.scaling`
   rounds of `D <- D / sqrt(colnorm_inf [P; A])`, `E <- E / sqrt(rownorm_inf A)` and the cost
   scaling `c <- c / max(mean colnorm_inf P, ||q||_inf)` (norms below 1e-4 count as 1, above
   1e4 as 1e4), giving `P~ = c D P D`, `q~ = c D q`, `A~ = E A D`, `l~ = E l`, `u~ = E u`. The
   iterates below are those of the scaled problem; `x = D x~`, `y = E y~ / c`.
3. **Step sizes per row.** `rho_i = rho` for inequality rows, `1e3 rho` for equality rows
   (`u~_i - l~_i < 1e-4`), `1e-6` for rows with both bounds infinite.
4. **ADMM** (the paper's Algorithm 1), from `x^0` (`0` or the warm start), `z^0 = A~ x^0`, `y^0`:

        (P~ + sigma I + A~' diag(rho) A~) x_tilde = sigma x^k - q~ + A~'(rho z^k - y^k)
        z_tilde = A~ x_tilde
        x^{k+1} = alpha x_tilde + (1 - alpha) x^k
        z^{k+1} = Pi_[l~, u~](alpha z_tilde + (1 - alpha) z^k + y^k / rho)
        y^{k+1} = y^k + rho (alpha z_tilde + (1 - alpha) z^k - z^{k+1})

   the first line is the reduced form of the paper's KKT system, solved by a product with the
   inverse of its (positive definite) matrix, formed from its Cholesky factor whenever `rho`
   changes (one matrix-vector product per iteration instead of two triangular solves: for
   these sizes, half the time of an iteration); a factorization that fails means the problem
   is not convex (`NON_CVX`, as OSQP's factorization reports it).
5. **Termination**, every `check_every` iterations, on the unscaled residuals (OSQP 1.x's
   default `scaled_termination = False`, `check_dualgap = True`):
   `||Ax - z||_inf <= eps_abs + eps_rel max(||Ax||, ||z||)`,
   `||Px + q + A'y||_inf <= eps_abs + eps_rel max(||Px||, ||A'y||, ||q||)` and the duality gap
   `|x'Px + q'x + S(y)| <= eps_abs + eps_rel max(|x'Px|, |q'x|, |S(y)|)` with the support
   function `S(y) = u' max(y, 0) + l' min(y, 0)` of `[l, u]` -> `SOLVED`.
   Otherwise the infeasibility certificates of the last steps `dy = y^{k+1} - y^k`,
   `dx = x^{k+1} - x^k`: `||A'dy|| < eps_prim_inf ||dy||` with `S(dy) < 0` ->
   `PRIMAL_INFEASIBLE`; `||P dx|| < eps_dual_inf ||dx||`, `q'dx < 0` and `A dx` in the
   recession cone of `[l, u]` (to `eps_dual_inf ||dx||`) -> `DUAL_INFEASIBLE`. Residuals
   above `OSQP_INFTY` or non-finite (divergence, NaN data) -> `NON_CVX`.
6. **Step-size adaptation**, from `rho0` (`settings.rho`, or the previous solve's final `rho`
   as an OSQP workspace keeps it), every `adaptive_rho_interval` iterations (OSQP 1.x's
   default iteration-based rule):
   `rho <- rho sqrt((||r_prim|| / max(||Ax||, ||z||)) / (||r_dual|| / max(||Px||, ||A'y||, ||q||)))`
   on the scaled residuals, clipped to `[1e-6, 1e6]`, adopted (and the KKT matrix refactored)
   only if it changes `rho` by more than a factor 5.
7. **Budget.** After `max_iter` iterations the tolerances are relaxed tenfold once, as OSQP
   does: `SOLVED_INACCURATE`, `PRIMAL_INFEASIBLE_INACCURATE`, `DUAL_INFEASIBLE_INACCURATE`, or
   else `MAX_ITER_REACHED`.

The ADMM runs in a `lax.while_loop` over blocks of `check_every` iterations that stops at
termination or at `max_iter`. `solve_qp_batch` solves a batch in one loop that runs while any
of its problems is unsolved (the others frozen) and refactors only when some problem adapts
`rho`, so a batch costs what its slowest member does, never more than `max_iter`; `solve_qp`
is its batch of one (under `jax.vmap` it behaves the same, but refactors at every check).
Solution polishing is not implemented. Unlike OSQP, which returns NaN when the problem is
infeasible, `x` and `y` are then the last iterates.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve
from jax.typing import ArrayLike

from ..errors import InvalidInputError
from ..validation import check_positive
from .qp import STATUS_NAMES, QPSolution, QPStatus

__all__ = ["COLD", "JaxQPSettings", "DEFAULT_JAX_QP_SETTINGS", "WarmStart", "solve_qp", "solve_qp_batch", "QPSolution",
           "QPStatus", "STATUS_NAMES"]

# The shared status codes (`kbjax.mpc.qp.QPStatus`) as plain ints, the form the loop's arrays hold.
SOLVED = int(QPStatus.SOLVED)
SOLVED_INACCURATE = int(QPStatus.SOLVED_INACCURATE)
PRIMAL_INFEASIBLE = int(QPStatus.PRIMAL_INFEASIBLE)
PRIMAL_INFEASIBLE_INACCURATE = int(QPStatus.PRIMAL_INFEASIBLE_INACCURATE)
DUAL_INFEASIBLE = int(QPStatus.DUAL_INFEASIBLE)
DUAL_INFEASIBLE_INACCURATE = int(QPStatus.DUAL_INFEASIBLE_INACCURATE)
MAX_ITER_REACHED = int(QPStatus.MAX_ITER_REACHED)
NON_CVX = int(QPStatus.NON_CVX)
UNSOLVED = int(QPStatus.UNSOLVED)

# OSQP's constants (osqp_api_constants.h).
OSQP_INFTY = 1e30
_RHO_MIN, _RHO_MAX = 1e-6, 1e6
_RHO_EQ_OVER_RHO_INEQ = 1e3
_RHO_TOL = 1e-4
_MIN_SCALING, _MAX_SCALING = 1e-4, 1e4
_DIVISION_TOL = 1.0 / OSQP_INFTY
_ZERO_DEADZONE = 1e-15
_ADAPTIVE_RHO_TOLERANCE = 5.0
_INFINITE_BOUND = OSQP_INFTY * _MIN_SCALING  # a scaled bound beyond this counts as infinite


class JaxQPSettings(eqx.Module):
    """Solver settings; defaults are OSQP 1.x's.

    **Fields:** `eps_abs`, `eps_rel` (termination tolerances), `eps_prim_inf`, `eps_dual_inf`
    (infeasibility tolerances), `max_iter` (iteration budget), `rho`, `sigma`, `alpha` (ADMM
    parameters); and, static (each value compiles its own solver): `check_every` (iterations
    between termination checks, OSQP's `check_termination`), `adaptive_rho` (adapt `rho`),
    `adaptive_rho_interval` (iterations between adaptations), `scaling` (Ruiz rounds, 0 for
    none). `max_iter` and (with `adaptive_rho`) `adaptive_rho_interval` must be multiples of
    `check_every`. The numbers that are not static are traced, so solves with different
    tolerances or budgets share one compilation.
    """

    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    eps_prim_inf: float = 1e-4
    eps_dual_inf: float = 1e-4
    max_iter: int = 4000
    rho: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    check_every: int = eqx.field(default=25, static=True)
    adaptive_rho: bool = eqx.field(default=True, static=True)
    adaptive_rho_interval: int = eqx.field(default=50, static=True)
    scaling: int = eqx.field(default=10, static=True)

    def __check_init__(self):
        for name in ("eps_prim_inf", "eps_dual_inf", "rho", "sigma"):
            check_positive(name, getattr(self, name))
        for name in ("check_every", "max_iter", "adaptive_rho_interval"):
            check_positive(name, getattr(self, name), integer=True)
        if not (self.eps_abs >= 0 and self.eps_rel >= 0 and self.eps_abs + self.eps_rel > 0):
            raise InvalidInputError(f"eps_abs and eps_rel must be >= 0 and not both 0, got "
                                    f"{self.eps_abs!r} and {self.eps_rel!r}")
        if not 0 < self.alpha < 2:
            raise InvalidInputError(f"alpha must lie in (0, 2), got {self.alpha!r}")
        if isinstance(self.scaling, bool) or not isinstance(self.scaling, int) or self.scaling < 0:
            raise InvalidInputError(f"scaling must be a nonnegative integer, got {self.scaling!r}")
        multiples = ["max_iter"] + (["adaptive_rho_interval"] if self.adaptive_rho else [])
        for name in multiples:
            if getattr(self, name) % self.check_every:
                raise InvalidInputError(f"{name} must be a multiple of check_every = "
                                        f"{self.check_every}, got {getattr(self, name)}")


DEFAULT_JAX_QP_SETTINGS = JaxQPSettings()


class _Scaled(NamedTuple):
    """The scaled problem (`P~, q~, A~, l~, u~`), its scaling `D: (n,)`, `E: (m,)`, `c`, and the
    step-size layout: `rho_vec = where(loose, 1e-6, rho * weight)`."""

    P: jax.Array
    q: jax.Array
    A: jax.Array
    l: jax.Array
    u: jax.Array
    D: jax.Array
    E: jax.Array
    c: jax.Array
    loose: jax.Array
    weight: jax.Array

    def rho_vec(self, rho):
        return jnp.where(self.loose, _RHO_MIN, rho * self.weight)


class _Iterate(NamedTuple):
    """Scaled ADMM iterate and its last steps `dx = x^{k+1} - x^k`, `dy = y^{k+1} - y^k`."""

    x: jax.Array
    z: jax.Array
    y: jax.Array
    dx: jax.Array
    dy: jax.Array


class _Loop(NamedTuple):
    it: _Iterate
    k: jax.Array  # iterations done
    rho: jax.Array
    kkt_inv: jax.Array  # inverse of the reduced KKT matrix at `rho`
    status: jax.Array
    prim_res: jax.Array  # unscaled residuals at the last termination check
    dual_res: jax.Array


def _norm(v):
    return jnp.max(jnp.abs(v), initial=0.0)


def _limit_scaling(v):
    return jnp.where(v < _MIN_SCALING, 1.0, jnp.minimum(v, _MAX_SCALING))


def _ruiz(P, q, A, rounds):
    """Modified Ruiz equilibration: `(P~, q~, A~, D, E, c)` (module docstring, step 2)."""

    def round_(_, carry):
        P, q, A, D, E, c = carry
        col = jnp.maximum(jnp.max(jnp.abs(P), axis=0), jnp.max(jnp.abs(A), axis=0, initial=0.0))
        d = 1.0 / jnp.sqrt(_limit_scaling(col))
        e = 1.0 / jnp.sqrt(_limit_scaling(jnp.max(jnp.abs(A), axis=1, initial=0.0)))
        P, A, q = d[:, None] * P * d, e[:, None] * A * d, d * q
        cost = jnp.maximum(jnp.mean(jnp.max(jnp.abs(P), axis=0)), _limit_scaling(_norm(q)))
        gamma = 1.0 / _limit_scaling(cost)
        return gamma * P, gamma * q, A, D * d, E * e, c * gamma

    n, m = q.shape[0], A.shape[0]
    init = (P, q, A, jnp.ones(n), jnp.ones(m), jnp.asarray(1.0))
    return jax.lax.fori_loop(0, rounds, round_, init)


def _polar_recession(v, l, u):
    """`v` projected onto the polar of the recession cone of `[l, u]` (zero where a bound is
    infinite, in the direction of that bound)."""
    v = jnp.where(u > _INFINITE_BOUND, jnp.minimum(v, 0.0), v)
    return jnp.where(l < -_INFINITE_BOUND, jnp.maximum(v, 0.0), v)


def _support(v, l, u):
    """`u' max(v, 0) + l' min(v, 0)` for `v` in the polar recession cone of `[l, u]`."""
    return jnp.sum(u * jnp.maximum(v, 0.0)) + jnp.sum(l * jnp.minimum(v, 0.0))


def _status(d, it, s, approximate):
    """Termination test (module docstring, step 5) at the scaled iterate `it`:
    `(status, primal residual, dual residual, rho estimate factor)`; `approximate` relaxes
    the tolerances tenfold and reports the `*_INACCURATE` codes. The last output is the
    `sqrt(...)` of step 6 on the scaled residuals."""
    f = 10.0 if approximate else 1.0
    eps_abs, eps_rel = f * s.eps_abs, f * s.eps_rel
    eps_pinf, eps_dinf = f * s.eps_prim_inf, f * s.eps_dual_inf
    Ei, Di, ci = 1.0 / d.E, 1.0 / d.D, 1.0 / d.c
    Ax, Px, Aty = d.A @ it.x, d.P @ it.x, d.A.T @ it.y
    r_prim, r_dual = Ax - it.z, Px + d.q + Aty

    prim_res = _norm(Ei * r_prim)
    dual_res = ci * _norm(Di * r_dual)
    prim_ok = prim_res < eps_abs + eps_rel * jnp.maximum(_norm(Ei * it.z), _norm(Ei * Ax))
    dual_ok = dual_res < eps_abs + eps_rel * ci * jnp.maximum(
        _norm(Di * d.q), jnp.maximum(_norm(Di * Aty), _norm(Di * Px)))
    y_polar = _polar_recession(it.y, d.l, d.u)
    y_polar = jnp.where(jnp.abs(y_polar) < _ZERO_DEADZONE, 0.0, y_polar)
    xPx, qx, sy = it.x @ Px, d.q @ it.x, _support(y_polar, d.l, d.u)
    gap_ok = ci * jnp.abs(xPx + qx + sy) < eps_abs + eps_rel * ci * jnp.maximum(
        jnp.abs(xPx), jnp.maximum(jnp.abs(qx), jnp.abs(sy)))

    dy = _polar_recession(it.dy, d.l, d.u)
    norm_dy = _norm(d.E * dy)
    primal_infeasible = (~prim_ok & (norm_dy > _DIVISION_TOL) & (_support(dy, d.l, d.u) < 0.0)
                         & (_norm(Di * (d.A.T @ dy)) < eps_pinf * norm_dy))
    norm_dx = _norm(d.D * it.dx)
    Adx = Ei * (d.A @ it.dx)
    in_recession = jnp.all(~(((d.u < _INFINITE_BOUND) & (Adx > eps_dinf * norm_dx))
                             | ((d.l > -_INFINITE_BOUND) & (Adx < -eps_dinf * norm_dx))))
    dual_infeasible = (~dual_ok & (norm_dx > _DIVISION_TOL) & (d.q @ it.dx < 0.0)
                       & (_norm(Di * (d.P @ it.dx)) < d.c * eps_dinf * norm_dx) & in_recession)

    inexact = int(approximate)
    status = jnp.where(prim_ok & dual_ok & gap_ok, SOLVED + inexact,
                       jnp.where(primal_infeasible, PRIMAL_INFEASIBLE + inexact,
                                 jnp.where(dual_infeasible, DUAL_INFEASIBLE + inexact, UNSOLVED)))
    diverged = ~(prim_res <= OSQP_INFTY) | ~(dual_res <= OSQP_INFTY)  # NaN counts as diverged
    status = jnp.where(diverged, NON_CVX, status)

    prim_rel = _norm(r_prim) / (jnp.maximum(_norm(it.z), _norm(Ax)) + _DIVISION_TOL)
    dual_rel = _norm(r_dual) / (jnp.maximum(_norm(d.q), jnp.maximum(_norm(Aty), _norm(Px)))
                                + _DIVISION_TOL)
    return status, prim_res, dual_res, jnp.sqrt(prim_rel / dual_rel)


def _setup(P, q, A, l, u, settings):
    """The scaled problem and the two parts `K0, K1` of its reduced KKT matrix `K0 + rho K1`
    (one problem)."""
    s = settings
    n = q.shape[0]
    P = jnp.triu(P) + jnp.triu(P, 1).T
    l, u = jnp.maximum(l, -OSQP_INFTY), jnp.minimum(u, OSQP_INFTY)
    Ps, qs, As, D, E, c = _ruiz(P, q, A, s.scaling)
    ls, us = E * l, E * u
    loose = (ls < -_INFINITE_BOUND) & (us > _INFINITE_BOUND)
    weight = jnp.where(loose, 0.0, jnp.where(us - ls < _RHO_TOL, _RHO_EQ_OVER_RHO_INEQ, 1.0))
    d = _Scaled(Ps, qs, As, ls, us, D, E, c, loose, weight)
    # A new rho costs one addition, a Cholesky factorization and its inverse, no product with
    # `A~` (QPs that adapt rho often refactor at most checks; the loose rows' fixed 1e-6 is in K0).
    K0 = Ps + s.sigma * jnp.eye(n) + _RHO_MIN * (As.T * loose) @ As
    K1 = (As.T * weight) @ As
    return d, K0, K1


def _kkt_inverse(K0, K1, rho):
    """`(K0 + rho K1)^-1`, the inverse of one problem's reduced KKT matrix, from its Cholesky
    factor (NaN where the factorization fails)."""
    chol = jnp.linalg.cholesky(K0 + rho * K1)
    return cho_solve((chol, True), jnp.eye(K0.shape[0], dtype=K0.dtype))


def _admm_block(d, kkt_inv, rho, it, settings):
    """`settings.check_every` ADMM iterations (module docstring, step 4) of one problem."""
    s = settings
    rho_vec = d.rho_vec(rho)

    def admm_step(_, it):
        rhs = s.sigma * it.x - d.q + d.A.T @ (rho_vec * it.z - it.y)
        x_tilde = kkt_inv @ rhs
        z_relaxed = s.alpha * (d.A @ x_tilde) + (1.0 - s.alpha) * it.z
        x = s.alpha * x_tilde + (1.0 - s.alpha) * it.x
        z = jnp.clip(z_relaxed + it.y / rho_vec, d.l, d.u)
        y = it.y + rho_vec * (z_relaxed - z)
        return _Iterate(x, z, y, x - it.x, y - it.y)

    return jax.lax.fori_loop(0, s.check_every, admm_step, it)


def _where(mask, new, old):
    """`new` where the per-problem `mask: (B,)` holds, else `old` (pytrees of `(B, ...)`)."""
    return jax.tree.map(lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b),
                        new, old)


@jax.jit
def _solve(P, q, A, l, u, x0, y0, rho0, settings):
    """A batch of problems: every array has a leading axis `(B,)`. The ADMM blocks run while any
    problem of the batch is unsolved (the others frozen), and the KKT matrices are refactored
    only when some problem adapts its `rho`, so a batch costs what its slowest member does."""
    s = settings
    in_axes = (0, 0, 0, 0, 0, None)
    d, K0, K1 = jax.vmap(_setup, in_axes)(P, q, A, l, u, s)
    factor = jax.vmap(_kkt_inverse)
    block = jax.vmap(_admm_block, (0, 0, 0, 0, None))
    status_of = jax.vmap(_status, (0, 0, None, None))

    def body(loop):
        active = loop.status == UNSOLVED
        it = _where(active, block(d, loop.kkt_inv, loop.rho, loop.it, s), loop.it)
        k = loop.k + s.check_every
        status, prim_res, dual_res, ratio = status_of(d, it, s, False)
        status = jnp.where(active, status, loop.status)
        rho_new = jnp.clip(loop.rho * ratio, _RHO_MIN, _RHO_MAX)
        adapt = (active & s.adaptive_rho & (k % s.adaptive_rho_interval == 0) & (status == UNSOLVED)
                 & ((rho_new > loop.rho * _ADAPTIVE_RHO_TOLERANCE)
                    | (rho_new < loop.rho / _ADAPTIVE_RHO_TOLERANCE)))
        rho = jnp.where(adapt, rho_new, loop.rho)
        kkt_inv = jax.lax.cond(jnp.any(adapt), lambda: _where(adapt, factor(K0, K1, rho), loop.kkt_inv),
                               lambda: loop.kkt_inv)
        status = jnp.where(jnp.all(jnp.isfinite(kkt_inv), axis=(1, 2)), status, NON_CVX)
        return _Loop(it, jnp.where(active, k, loop.k), rho, kkt_inv, status,
                     jnp.where(active, prim_res, loop.prim_res), jnp.where(active, dual_res, loop.dual_res))

    x, y = x0 / d.D, d.c[:, None] * y0 / d.E
    rho = jnp.clip(rho0, _RHO_MIN, _RHO_MAX)
    kkt_inv = factor(K0, K1, rho)
    status = jnp.where(jnp.all(jnp.isfinite(kkt_inv), axis=(1, 2)), UNSOLVED, NON_CVX)
    Ax = jnp.einsum("bmn,bn->bm", d.A, x)
    never = jnp.full(q.shape[0], jnp.nan)  # residuals of a problem never checked (NON_CVX at once)
    start = _Loop(_Iterate(x, Ax, y, jnp.zeros_like(x), jnp.zeros_like(y)), jnp.zeros(q.shape[0], int),
                  rho, kkt_inv, status, never, never)
    loop = jax.lax.while_loop(lambda lp: jnp.any(lp.status == UNSOLVED) & (jnp.max(lp.k) < s.max_iter),
                              body, start)

    def budget(loop):  # the relaxed tolerances, for the problems the budget stopped
        relaxed, prim_res, dual_res, _ = status_of(d, loop.it, s, True)
        out = loop.status == UNSOLVED
        status = jnp.where(relaxed == UNSOLVED, MAX_ITER_REACHED, relaxed)
        return (jnp.where(out, status, loop.status), jnp.where(out, prim_res, loop.prim_res),
                jnp.where(out, dual_res, loop.dual_res))

    status, prim_res, dual_res = jax.lax.cond(jnp.any(loop.status == UNSOLVED), budget,
                                              lambda lp: (lp.status, lp.prim_res, lp.dual_res), loop)
    it = loop.it
    return QPSolution(d.D * it.x, d.E * it.y / d.c[:, None], status, loop.k, prim_res, dual_res, loop.rho)


class WarmStart(NamedTuple):
    """Where the ADMM starts: primal `x: (n,)` and dual `y: (m,)` iterates (zeros if None; `z`
    starts at `A x`) and the step size `rho` (`settings.rho` if None; the previous solve's
    `QPSolution.rho` carries the adaptation over, as an OSQP workspace does). In a batch, each
    given leaf has the leading batch axis."""

    x: jax.Array | None = None
    y: jax.Array | None = None
    rho: jax.Array | None = None


COLD = WarmStart()


def solve_qp(P: ArrayLike, q: ArrayLike, A: ArrayLike, l: ArrayLike, u: ArrayLike, warm: WarmStart = COLD,
             settings: JaxQPSettings = DEFAULT_JAX_QP_SETTINGS) -> QPSolution:
    """Solve `min 1/2 x'Px + q'x  s.t.  l <= Ax <= u` with OSQP's ADMM (module docstring).

    **Arguments:** `P: (n, n)` symmetric PSD (its upper triangle is read), `q: (n,)`,
    `A: (m, n)`, `l, u: (m,)` with `l <= u` (infinite entries allowed); `warm`, a `WarmStart`
    (cold: zeros and `settings.rho`); `settings`
    (`JaxQPSettings`, OSQP's defaults if omitted). One problem per call: `jax.vmap` it for a
    batch; it runs under `jit`, `vmap` and `lax.scan`.

    **Returns:** `QPSolution`. Non-convexity, infeasibility and the budget are reported in
    `status`, never raised; a QP is solved when `status` is `SOLVED` (or `SOLVED_INACCURATE`,
    which OSQP also accepts).
    """
    args = _checked(P, q, A, l, u, *_warm(warm), settings, batch=())
    return jax.tree.map(lambda a: a[0], _solve(*(a[None] for a in args), settings))


def solve_qp_batch(P: ArrayLike, q: ArrayLike, A: ArrayLike, l: ArrayLike, u: ArrayLike, warm: WarmStart = COLD,
                   settings: JaxQPSettings = DEFAULT_JAX_QP_SETTINGS) -> QPSolution:
    """`solve_qp` for a batch of `B` problems in one call: `P: (B, n, n)`, `q: (B, n)`,
    `A: (B, m, n)`, `l, u: (B, m)`, `warm` of `x: (B, n)`, `y: (B, m)`, `rho: (B,)`; returns a
    `QPSolution` of `(B, ...)` arrays, each problem's as `solve_qp` would give it.

    Unlike `jax.vmap(solve_qp)`, the KKT matrices are refactored only when some problem of the
    batch adapts its step size (under `vmap` a refactorization is computed at every check), and
    the iterations stop as soon as every problem has stopped. It runs under `jit` and `scan`.
    """
    batch = jnp.shape(q)[:1]
    if len(batch) != 1:
        raise InvalidInputError(f"q must be (B, n), got shape {jnp.shape(q)}")
    return _solve(*_checked(P, q, A, l, u, *_warm(warm), settings, batch), settings)


def _warm(warm):
    if not isinstance(warm, WarmStart):
        raise InvalidInputError(f"warm must be a WarmStart, got {type(warm).__name__}")
    return warm.x, warm.y, warm.rho


def _checked(P, q, A, l, u, x0, y0, rho0, settings, batch):
    """The arguments as arrays of the default float type (float64, or float32 where 64-bit
    types are off: `jax.enable_x64(False)`) of the shapes `batch + (...)`; `InvalidInputError`
    naming the first that is not."""
    if not isinstance(settings, JaxQPSettings):
        raise InvalidInputError(f"settings must be a JaxQPSettings, got {type(settings).__name__}")
    P, q, A, l, u = (jnp.asarray(a, float) for a in (P, q, A, l, u))
    b = len(batch)
    if q.ndim != b + 1 or A.ndim != b + 2:
        raise InvalidInputError(f"q must be {batch + ('n',)} and A {batch + ('m', 'n')}, got q {q.shape} "
                                f"and A {A.shape}")
    n, m = q.shape[-1], A.shape[-2]
    # Zeros for a missing warm start, so that cold and warm solves share one compilation.
    x0 = jnp.zeros(batch + (n,)) if x0 is None else jnp.asarray(x0, float)
    y0 = jnp.zeros(batch + (m,)) if y0 is None else jnp.asarray(y0, float)
    rho0 = jnp.full(batch, settings.rho) if rho0 is None else jnp.asarray(rho0, float)
    expected = {"P": (P, (n, n)), "A": (A, (m, n)), "l": (l, (m,)), "u": (u, (m,)),
                "x0": (x0, (n,)), "y0": (y0, (m,)), "rho0": (rho0, ())}
    for name, (value, shape) in expected.items():
        if value.shape != batch + shape:
            raise InvalidInputError(f"{name} must have shape {batch + shape} (n = {n} variables, m = {m} "
                                    f"rows), got {value.shape}")
    return P, q, A, l, u, x0, y0, rho0
