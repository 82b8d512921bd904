"""The DAQP backend: a dense dual active-set solver for the condensed QP, K-BMPC's and LMPC's default.

DAQP (Arnström, Bemporad, Axehill, IEEE TAC 2022) solves `min 1/2 x'Px + q'x` s.t. `l <= Ax <= u`
with a dual active-set method and recursive LDL' updates. The condensed QP of `condense` is
dense, has tens of variables and is usually solved with few constraints active, the case that
method is built for: each solve factorizes `P` once and adds or drops one constraint per
iteration, so a step's QP costs tens of microseconds (OSQP: a sparse refactorization and tens
of ADMM iterations), and its solution is exact up to DAQP's feasibility tolerance instead of
the ADMM's `eps_abs`. Measured in `experiments/bench_control.py` (`docs/benchmarks.md`, "Controller
step time by horizon").

A solve starts cold: a dual active-set method finds the active set from the unconstrained
minimizer, which is cheaper here than DAQP's warm start from the previous duals, so `y_warm` is
not used. The duals follow OSQP's sign convention (`Px + q + A'y = 0`, `y > 0` on an upper
bound), so the controllers' shifted warm starts and the statuses of `kbjax.mpc.qp` are those of
every backend. DAQP needs `P` positive definite, which `condense` guarantees for a positive
definite `R` (and `soften` for a positive `soft_output_quadratic`). Soft output rows are solved
through hard QPs of the increment (`qp.ExactPenaltyBackend`; `exact_penalty` below), the
softened QP with its slacks only as the fallback.
"""

from typing import ClassVar

import daqp
import numpy as np

from ..errors import InvalidInputError
from .condense import QP
from .qp import AbstractQPBackend, QPSolution, QPStatus

__all__ = ["DAQPBackend", "DAQP_SETTINGS"]

# The DAQP settings a backend accepts (`daqp.solve`'s keywords).
DAQP_SETTINGS = ("primal_tol", "dual_tol", "zero_tol", "pivot_tol", "progress_tol", "cycle_tol", "iter_limit",
                 "fval_bound", "eps_prox", "eta_prox", "rho_soft", "w_soft", "rel_subopt", "abs_subopt", "sing_tol",
                 "refactor_tol", "time_limit", "eq_reduction", "presolve")

# DAQP's exit flags (its documentation, "Exit flags") as the shared statuses: 1 optimal, 2
# optimal with soft constraints violated (none here), -1 infeasible, -2 cycling, -3 unbounded,
# -4 iteration limit, -5 not positive definite, -6 an infeasible initial working set.
_STATUS = {1: QPStatus.SOLVED, 2: QPStatus.SOLVED, -1: QPStatus.PRIMAL_INFEASIBLE, -2: QPStatus.MAX_ITER_REACHED,
           -3: QPStatus.DUAL_INFEASIBLE, -4: QPStatus.MAX_ITER_REACHED, -5: QPStatus.NON_CVX,
           -6: QPStatus.PRIMAL_INFEASIBLE}


class DAQPBackend(AbstractQPBackend):
    """DAQP for dense QPs of `n` variables and `A_pattern.shape[0]` constraint rows.

    **Arguments:** `n`; `A_pattern: (n_c, n)` and `P_pattern` as for `OSQPBackend` (only their
    shapes matter: the QP is solved dense); `settings`: DAQP settings (`DAQP_SETTINGS`), DAQP's
    defaults otherwise.

    The interface is `AbstractQPBackend`'s; no solve raises on a failed or infeasible QP. A
    solution's `iterations` are DAQP's active-set iterations; an active-set solve has no
    residuals or step size to report (`primal_residual`, `dual_residual`, `rho` are NaN).
    """

    # A dense active-set solve costs about the cube of the variables, and two slacks per soft row
    # and stage multiply them (`experiments/bench_soft.py` measures it): soft output rows are
    # solved through hard QPs instead (`qp.ExactPenaltyBackend`).
    exact_penalty: ClassVar[bool] = True

    def __init__(self, n: int, A_pattern: np.ndarray, P_pattern: np.ndarray | None = None, **settings):
        A_shape = np.shape(A_pattern)
        if len(A_shape) != 2 or A_shape[1] != n:
            raise InvalidInputError(f"A_pattern must be (n_c, {n}), got {A_shape}")
        if P_pattern is not None and np.shape(P_pattern) != (n, n):
            raise InvalidInputError(f"P_pattern must be ({n}, {n}), got {np.shape(P_pattern)}")
        unknown = sorted(set(settings) - set(DAQP_SETTINGS))
        if unknown:
            raise InvalidInputError(f"unknown DAQP settings {unknown}; DAQPBackend takes {list(DAQP_SETTINGS)}")
        self.n, self.n_c = n, A_shape[0]
        self.settings = dict(settings)
        self._size = self.packed_size()
        self.setup()

    def setup(self) -> None:
        """Forget the loaded QP (a DAQP solve keeps no state between QPs)."""
        self._qp = None

    def reset(self) -> None:
        """`setup`."""
        self.setup()

    def update(self, data: np.ndarray) -> QPStatus:
        """Load the QP packed as `condense.QP.packed` lays it out (`data: (n^2 + n_c n + n +
        2 n_c + 1,)` float64): `UNSOLVED` when loaded, `NON_FINITE_DATA` (the flag of
        `QP.packed`) otherwise."""
        n, n_c = self.n, self.n_c
        if np.shape(data) != (self._size,):
            raise InvalidInputError(f"packed QP data must have shape ({self._size},), got {np.shape(data)}")
        if not data[-1]:
            return QPStatus.NON_FINITE_DATA
        self._qp = QP.unpacked(np.array(data, np.float64), n, n_c)  # DAQP takes writable arrays
        return QPStatus.UNSOLVED

    def solve(self, y_warm: np.ndarray) -> QPSolution:
        """Solve the loaded QP (cold: module docstring); a solution that is not finite is
        `NON_CVX`, as in `OSQPBackend`."""
        if self._qp is None:
            return QPSolution(np.zeros(self.n), y_warm, QPStatus.UNSOLVED, 0, np.nan, np.nan, np.nan)
        qp = self._qp
        x, _, flag, info = daqp.solve(qp.P, qp.q, qp.A, qp.u, qp.l, **self.settings)
        y = info["lam"]
        status = _STATUS.get(int(flag), QPStatus.NON_CVX)
        if status == QPStatus.SOLVED and not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            status = QPStatus.NON_CVX
        return QPSolution(x, y, status, int(info["iterations"]), np.nan, np.nan, np.nan)
