"""What every QP backend shares: the status of a solve, its result, and the backend interface.

`QPStatus` holds OSQP 1.x's status codes (`osqp.SolverStatus` values), which the JAX solver
(`jax_qp`) reproduces, and two of a backend's own: data that is not finite and data the solver
refused. A solve is accepted when its status is `SOLVED` or `SOLVED_INACCURATE` (`accepted`), as
OSQP accepts it. `QPSolution` is the result of either backend: in `jax_qp` a tuple of arrays
(batched, under `jit`), from `OSQPBackend` one of numpy arrays and Python numbers.

`AbstractQPBackend` is a backend with a workspace for QPs of a fixed size and sparsity pattern
(`setup` once, then `update` with each QP's data and `solve`), the one stateful part of a
controller (`kbjax.mpc.osqp_backend`).
"""

import abc
import enum
from typing import NamedTuple

import jax
import numpy as np
from jax.typing import ArrayLike

from ..errors import InvalidInputError
from .condense import QP

__all__ = ["QPStatus", "STATUS_NAMES", "accepted", "QPSolution", "AbstractQPBackend"]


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

    @abc.abstractmethod
    def setup(self) -> None:
        """A fresh workspace."""

    @abc.abstractmethod
    def update(self, data: np.ndarray) -> QPStatus:
        """Load the packed QP `data: (n^2 + n_c n + n + 2 n_c + 1,)`."""

    @abc.abstractmethod
    def solve(self, y_warm: np.ndarray) -> QPSolution:
        """Solve the loaded QP, warm-started from the dual `y_warm: (n_c,)`."""

    def packed_size(self) -> int:
        return self.n * self.n + self.n_c * self.n + self.n + 2 * self.n_c + 1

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
        if P.shape != (self.n, self.n) or A.shape != (self.n_c, self.n):
            raise InvalidInputError(f"the QP must have P ({self.n}, {self.n}) and A ({self.n_c}, {self.n}), "
                                    f"got {P.shape} and {A.shape}")
        return self.solve_packed(np.asarray(QP(P, q, A, l, u).packed()), y_warm)
