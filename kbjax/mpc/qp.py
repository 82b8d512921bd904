"""What every QP backend shares: the status of a solve, its result, and the backend interface.

`QPStatus` holds OSQP 1.x's status codes (`osqp.SolverStatus` values), which the JAX solver
(`jax_qp`) reproduces, and two of a backend's own: data that is not finite and data the solver
refused. A solve is accepted when its status is `SOLVED` or `SOLVED_INACCURATE` (`accepted`), as
OSQP accepts it. `QPSolution` is the result of either backend: in `jax_qp` a tuple of arrays
(batched, under `jit`), from `OSQPBackend` one of numpy arrays and Python numbers.

`AbstractQPBackend` is a backend with a workspace for QPs of a fixed size and sparsity pattern
(`setup` once, then `update` with each QP's data and `solve`), the one stateful part of a
controller (`kbjax.mpc.osqp_backend`, `kbjax.mpc.daqp_backend`).

`ExactPenaltyBackend` solves soft output rows through hard QPs (with DAQP, the default). The
QP of `condense.soften` adds two slacks per soft row and stage, and a dense solver pays for
them in its factorization (at N_p = 50 with six soft rows, 700 variables instead of 100). The
same problem in the increment alone is

    min 1/2 du'P du + q'du + sum_i phi_i(a_i du)   s.t. the hard rows,
    phi_i(v) = rho d_i(v) + sigma d_i(v)^2,   d_i(v) = max(0, v - u_i, l_i - v),

for the soft rows `l_i <= a_i du <= u_i` (the last `n_s` rows of `condense`'s QP; `rho`, `sigma`
`MPCConfig.soft_output_weight`, `soft_output_quadratic`). Each `phi_i` is quadratic on three
regions of `v`: below `l_i` (`g_i = -1`), inside (`g_i = 0`), above `u_i` (`g_i = +1`). With the
regions `g` fixed, the problem is a QP of the hard QP's size: the row keeps `[l_i, u_i]` (inside),
or becomes `v >= u_i` with `rho (v - u_i) + sigma (v - u_i)^2` added to the cost (above; below
alike). `ExactPenaltyBackend.solve`:

1. the regions from the warm start's duals (a row whose multiplier exceeds `rho` was violated at
   the previous step), all inside without one: then the first QP is the hard QP;
2. solve the QP of the regions; its duals give each soft row's multiplier `lambda_i` in the full
   problem (the region QP's dual plus the slope of the added penalty);
3. certificate: `(du, lambda)` is a KKT point of the soft problem when every `lambda_i` lies in the
   subdifferential of `phi_i`: `|lambda_i| <= rho` inside (the exact penalty: the hard solution is
   the soft one, `e = 0`), `lambda_i >= 0` above, `<= 0` below. The problem is strictly convex
   (`P` definite, `sigma > 0`), so that point is its unique solution: return it in `soften`'s
   layout (`[du, s_plus, s_minus]`, the slack rows' duals from the slacks' stationarity).
   Otherwise move each failing row to the region its multiplier points to (inside with
   `lambda_i > rho` -> above, `< -rho` -> below; above with `lambda_i < 0` or below with
   `lambda_i > 0` -> inside) and repeat from 2, at most `max_rounds` QPs;
4. a QP of the regions that is infeasible (an output the inputs cannot bring inside: the plant
   is outside the constraints) is tried once more with the rows that the zero increment violates
   in the region of their violation, from 2;
5. fallback: a QP of the regions that is not solved (infeasible again, or another failure), or
   no certificate after `max_rounds` QPs, and the softened QP itself is solved
   (`condense.soften_rows`, by `soft`).

The result is the soft QP's solution to the solvers' tolerances, not an approximation; `rounds`
and `fell_back` say how the last solve got it.
"""

import abc
import enum
from typing import ClassVar, NamedTuple

import jax
import numpy as np
from jax.typing import ArrayLike

from ..errors import InvalidInputError
from .condense import QP, soften_rows

__all__ = ["QPStatus", "STATUS_NAMES", "accepted", "QPSolution", "AbstractQPBackend", "ExactPenaltyBackend"]


class QPStatus(enum.IntEnum):
    """The status of a QP solve: OSQP 1.x's codes, then the backend's own refusals."""

    SOLVED = 1
    SOLVED_INACCURATE = 2
    PRIMAL_INFEASIBLE = 3
    PRIMAL_INFEASIBLE_INACCURATE = 4
    DUAL_INFEASIBLE = 5
    DUAL_INFEASIBLE_INACCURATE = 6
    MAX_ITER_REACHED = 7
    TIME_LIMIT_REACHED = 8
    NON_CVX = 9
    SIGINT = 10
    UNSOLVED = 11
    NON_FINITE_DATA = 12
    DATA_REJECTED = 13


STATUS_NAMES = {
    QPStatus.SOLVED: "solved",
    QPStatus.SOLVED_INACCURATE: "solved inaccurate",
    QPStatus.PRIMAL_INFEASIBLE: "primal infeasible",
    QPStatus.PRIMAL_INFEASIBLE_INACCURATE: "primal infeasible inaccurate",
    QPStatus.DUAL_INFEASIBLE: "dual infeasible",
    QPStatus.DUAL_INFEASIBLE_INACCURATE: "dual infeasible inaccurate",
    QPStatus.MAX_ITER_REACHED: "maximum iterations reached",
    QPStatus.TIME_LIMIT_REACHED: "run time limit reached",
    QPStatus.NON_CVX: "problem non convex",
    QPStatus.SIGINT: "interrupted",
    QPStatus.UNSOLVED: "unsolved",
    QPStatus.NON_FINITE_DATA: "non-finite QP data",
    QPStatus.DATA_REJECTED: "QP data rejected by OSQP",
}


def accepted(status: ArrayLike) -> bool | np.ndarray | jax.Array:
    """Whether `status` (an int, a `QPStatus` or an integer array) is `SOLVED` or
    `SOLVED_INACCURATE`: a solution a controller applies."""
    return (status == QPStatus.SOLVED) | (status == QPStatus.SOLVED_INACCURATE)


class QPSolution(NamedTuple):
    """`x: (n,)` primal, `y: (n_c,)` dual (OSQP's sign convention: `Px + q + A'y = 0`), `status`
    (a `QPStatus` code), `iterations` (ADMM iterations), `primal_residual` `||Ax - z||_inf`,
    `dual_residual` `||Px + q + A'y||_inf` (unscaled; NaN where the solve did not start),
    `rho` (the step size at the end). Leaves gain a leading batch axis in a batched solve."""

    x: jax.Array | np.ndarray
    y: jax.Array | np.ndarray
    status: jax.Array | int
    iterations: jax.Array | int
    primal_residual: jax.Array | float
    dual_residual: jax.Array | float
    rho: jax.Array | float

    @property
    def status_name(self) -> str:
        """The status in words (`STATUS_NAMES`; of one solve, not traced)."""
        return STATUS_NAMES[QPStatus(int(self.status))]


class AbstractQPBackend(abc.ABC):
    """A QP solver with a workspace for QPs of `n` variables and `n_c` constraint rows.

    **Subclasses provide:** `setup()` (a fresh workspace: later solves do not depend on
    earlier ones), `update(data)` (load the QP packed as `condense.QP.packed` lays it out;
    returns `QPStatus.UNSOLVED` when loaded, or the status that refuses it) and
    `solve(y_warm)` (solve the loaded QP from the primal 0 and the dual `y_warm: (n_c,)`;
    never raises on a failed or infeasible QP).
    """

    n: int
    n_c: int
    # Whether a QP with soft output rows (`condense.soften`) is solved through hard QPs of this
    # backend, `ExactPenaltyBackend`, rather than by this backend on the softened
    # QP; a controller reads it from the backend's class (`IterativeMPC`).
    exact_penalty: ClassVar[bool] = False

    @abc.abstractmethod
    def setup(self) -> None:
        """A fresh workspace."""

    @abc.abstractmethod
    def update(self, data: np.ndarray) -> QPStatus:
        """Load the packed QP `data: (n^2 + n_c n + n + 2 n_c + 1,)`."""

    @abc.abstractmethod
    def solve(self, y_warm: np.ndarray) -> QPSolution:
        """Solve the loaded QP, warm-started from the dual `y_warm: (n_c,)`."""

    def loaded_shape(self) -> tuple[int, int]:
        """`(n, n_c)` of the QPs `update` loads: those of the solutions, unless a subclass
        solves a larger QP built from the loaded one (`ExactPenaltyBackend`)."""
        return self.n, self.n_c

    def packed_size(self) -> int:
        n, n_c = self.loaded_shape()
        return n * n + n_c * n + n + 2 * n_c + 1

    def __repr__(self) -> str:
        n, n_c = self.loaded_shape()
        return f"{type(self).__name__}(n={n}, n_c={n_c})"

    def solve_packed(self, data: np.ndarray, y_warm: np.ndarray) -> QPSolution:
        """`update(data)` then `solve(y_warm)`; a refused update is the solution of that status,
        the primal 0 and the dual `y_warm`."""
        loaded = self.update(data)
        if loaded != QPStatus.UNSOLVED:
            return QPSolution(np.zeros(self.n), y_warm, loaded, 0, np.nan, np.nan, np.nan)
        return self.solve(y_warm)

    def solve_qp(self, qp: QP, y_warm: np.ndarray) -> QPSolution:
        """Solve the dense `QP` (leaves numpy arrays or arrays numpy can read) from the dual
        `y_warm: (n_c,)`; non-finite data is `QPStatus.NON_FINITE_DATA`, not a solve."""
        P, A, q, l, u = (np.asarray(a, np.float64) for a in (qp.P, qp.A, qp.q, qp.l, qp.u))
        n, n_c = self.loaded_shape()
        if P.shape != (n, n) or A.shape != (n_c, n):
            raise InvalidInputError(f"the QP must have P ({n}, {n}) and A ({n_c}, {n}), got {P.shape} and {A.shape}")
        return self.solve_packed(np.asarray(QP(P, q, A, l, u).packed()), y_warm)


class ExactPenaltyBackend(AbstractQPBackend):
    """The QP of `condense.soften` solved through hard QPs (module docstring).

    **Arguments:** `hard`, a backend for `condense`'s QP (`n` variables, `n_c` rows, of which
    the last `n_s` are soft); `soft`, one for `soften_rows`'s QP of it (`n + 2 n_s`, `n_c + 2 n_s`:
    the fallback); `n_s`; `weight` rho > 0 and `quadratic` sigma > 0 (`soften_rows`'s);
    `max_rounds` the most QPs before the fallback; `tol` the relative tolerance of the
    certificate's tests (on `lambda_i` against `rho`).

    It loads `condense`'s packed QP (`loaded_shape()`: `(n, n_c)`) and returns the solutions of
    the softened one (`n`, `n_c` are `soft`'s), as `soft` would (the duals in OSQP's convention).
    """

    def __init__(self, hard: AbstractQPBackend, soft: AbstractQPBackend, n_s: int, weight: float, quadratic: float,
                 *, max_rounds: int = 8, tol: float = 1e-7):
        if not 0 < n_s <= hard.n_c or (soft.n, soft.n_c) != (hard.n + 2 * n_s, hard.n_c + 2 * n_s):
            raise InvalidInputError(f"soft must be ({hard.n + 2 * n_s}, {hard.n_c + 2 * n_s}) for the hard "
                                    f"({hard.n}, {hard.n_c}) with n_s = {n_s} in [1, {hard.n_c}], got "
                                    f"({soft.n}, {soft.n_c})")
        if not (weight > 0 and quadratic > 0 and max_rounds >= 1 and tol >= 0):
            raise InvalidInputError(f"weight and quadratic must be > 0, max_rounds >= 1 and tol >= 0, got "
                                    f"{weight}, {quadratic}, {max_rounds}, {tol}")
        self.hard, self.soft, self.n_s = hard, soft, n_s
        self.weight, self.quadratic, self.max_rounds, self.tol = float(weight), float(quadratic), max_rounds, tol
        self.n, self.n_c = soft.n, soft.n_c
        self._first = hard.n_c - n_s  # the first soft row
        self._size = self.packed_size()
        self.rounds, self.fell_back = 0, False
        self._data = self._qp = None

    def loaded_shape(self) -> tuple[int, int]:
        """`(n, n_c)` of the hard QP it loads."""
        return self.hard.n, self.hard.n_c

    def __repr__(self) -> str:
        return f"{type(self).__name__}(hard={self.hard!r}, soft rows={self.n_s}, fallback={self.soft!r})"

    def setup(self) -> None:
        """Fresh workspaces of both backends; forget the loaded QP."""
        self.hard.setup()
        self.soft.setup()
        self._data = self._qp = None

    def reset(self) -> None:
        """`setup`."""
        self.setup()

    def update(self, data: np.ndarray) -> QPStatus:
        """Load `condense`'s QP packed by `QP.packed` (`data: (n^2 + n_c n + n + 2 n_c + 1,)`,
        the hard QP's sizes): `UNSOLVED` when loaded, `NON_FINITE_DATA` otherwise."""
        if np.shape(data) != (self._size,):
            raise InvalidInputError(f"packed QP data must have shape ({self._size},), got {np.shape(data)}")
        if not data[-1]:
            return QPStatus.NON_FINITE_DATA
        self._data, self._qp = data, QP.unpacked(data, *self.loaded_shape())
        return QPStatus.UNSOLVED

    def solve(self, y_warm: np.ndarray) -> QPSolution:
        """The softened QP's solution (module docstring) from the regions of the duals `y_warm:
        (n_c + 2 n_s,)` in `soften`'s layout."""
        if self._qp is None:
            return QPSolution(np.zeros(self.n), y_warm, QPStatus.UNSOLVED, 0, np.nan, np.nan, np.nan)
        qp, rho = self._qp, self.weight
        lam_warm = np.asarray(y_warm, np.float64)[self._first : self.hard.n_c]
        regions = np.where(lam_warm > rho * (1 + self.tol), 1, np.where(lam_warm < -rho * (1 + self.tol), -1, 0))
        iterations, self.rounds, self.fell_back = 0, 0, False
        retried = False
        while self.rounds < self.max_rounds:
            self.rounds += 1
            sol = self.hard.solve_packed(self._region_qp(regions), np.zeros(self.hard.n_c))
            iterations += sol.iterations
            if sol.status == QPStatus.PRIMAL_INFEASIBLE and not retried:
                regions, retried = self._regions_at_zero(regions), True
                continue
            if not accepted(sol.status):
                break
            lam, slopes = self._multipliers(regions, sol)
            moved = self._moved(regions, lam)
            if np.array_equal(moved, regions):
                return self._soft_solution(sol, lam, slopes, iterations)
            regions = moved
        self.fell_back = True
        sol = self.soft.solve_qp(soften_rows(qp, self.n_s, self.weight, self.quadratic), y_warm)
        return sol._replace(iterations=iterations + sol.iterations)

    def _regions_at_zero(self, regions):
        """`regions` with the soft rows that the zero increment violates put in the region of
        their violation (module docstring, step 4)."""
        first = self._first
        return np.where(self._qp.u[first:] < 0, 1, np.where(self._qp.l[first:] > 0, -1, regions))

    def _region_qp(self, regions):
        """The packed QP of `regions: (n_s,)` in {-1, 0, 1} (module docstring): the loaded one
        when every row is inside."""
        if not regions.any():
            return self._data
        qp, first, sigma = self._qp, self._first, self.quadratic
        above, below = regions > 0, regions < 0
        # rho d + sigma d^2 with d = v - u (above) or l - v (below) is sigma v^2 + b v + const.
        b = np.where(above, self.weight - 2 * sigma * qp.u[first:], -self.weight - 2 * sigma * qp.l[first:])
        violated = above | below
        A_v = qp.A[first:][violated]
        P = qp.P + 2 * sigma * A_v.T @ A_v
        q = qp.q + A_v.T @ b[violated]
        l_s = np.where(above, qp.u[first:], np.where(below, -np.inf, qp.l[first:]))
        u_s = np.where(above, np.inf, np.where(below, qp.l[first:], qp.u[first:]))
        l, u = np.concatenate([qp.l[:first], l_s]), np.concatenate([qp.u[:first], u_s])
        return np.concatenate([P.ravel(), qp.A.ravel(), q, l, u, [1.0]])

    def _multipliers(self, regions, sol):
        """The soft rows' multipliers `lambda: (n_s,)` in the full problem and the slopes of
        their added penalties (0 inside): `lambda = region QP's dual + slope`."""
        qp, first, sigma = self._qp, self._first, self.quadratic
        v = qp.A[first:] @ sol.x
        slopes = np.where(regions > 0, self.weight + 2 * sigma * np.maximum(v - qp.u[first:], 0.0),
                          np.where(regions < 0, -self.weight - 2 * sigma * np.maximum(qp.l[first:] - v, 0.0), 0.0))
        return sol.y[first:] + slopes, slopes

    def _moved(self, regions, lam):
        """The regions after the certificate's test (module docstring, step 3)."""
        rho, slack = self.weight, self.tol * self.weight
        inside = regions == 0
        moved = regions.copy()
        moved[inside & (lam > rho + slack)] = 1
        moved[inside & (lam < -rho - slack)] = -1
        moved[(regions > 0) & (lam < -slack)] = 0
        moved[(regions < 0) & (lam > slack)] = 0
        return moved

    def _soft_solution(self, sol, lam, slopes, iterations):
        """The certified solution in `soften`'s layout: `x = [du, s_plus, s_minus]`, the duals
        of the hard rows (the soft rows' `lambda`) and of `s_plus, s_minus >= 0`."""
        qp, first, sigma, rho = self._qp, self._first, self.quadratic, self.weight
        v = qp.A[first:] @ sol.x
        s_plus = np.where(slopes < 0, np.maximum(qp.l[first:] - v, 0.0), 0.0)
        s_minus = np.where(slopes > 0, np.maximum(v - qp.u[first:], 0.0), 0.0)
        # Stationarity in s_plus and s_minus (their columns are +1 and -1 in the soft row):
        # rho + 2 sigma s_plus + lambda + y_plus = 0, rho + 2 sigma s_minus - lambda + y_minus = 0.
        y = np.concatenate([sol.y[:first], lam, -(rho + 2 * sigma * s_plus + lam), -(rho + 2 * sigma * s_minus - lam)])
        return QPSolution(np.concatenate([sol.x, s_plus, s_minus]), y, sol.status, iterations,
                          sol.primal_residual, sol.dual_residual, sol.rho)
