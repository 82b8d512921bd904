"""The OSQP backend: a dense QP with a fixed sparsity pattern, set up once, updated per solve.

OSQP keeps the factorization's symbolic analysis from `setup`, so every later QP must have the
same sparsity pattern: the pattern here holds every entry that can ever be nonzero (the full
upper triangle of `P`, `condense.constraint_pattern` for `A`), explicit zeros included, and
each solve gathers the dense QP's values in that CSC order (on the host: numpy's gather of a
few thousand entries is faster than XLA's), from the QP packed into one array
(`condense.QP.packed`, what a controller's jitted call returns). This object is the one
stateful part of a controller: it owns the OSQP workspace. The warm start is passed in with
every solve, so a solve depends only on its arguments (OSQP's adapted step size `rho` is the
exception; it changes iteration counts within the tolerances, not solutions). Statuses and
results are the shared ones of `kbjax.mpc.qp`.
"""

from typing import TypedDict

import numpy as np
import osqp
import scipy.sparse as sp

from ..errors import InvalidInputError, KbjaxError
from .qp import AbstractQPBackend, QPSolution, QPStatus

__all__ = ["OSQPSettings", "DEFAULT_OSQP_SETTINGS", "OSQPBackend"]


class OSQPSettings(TypedDict, total=False):
    """OSQP 1.x's settings (its `setup` keywords); any subset overrides `DEFAULT_OSQP_SETTINGS`."""

    eps_abs: float
    eps_rel: float
    eps_prim_inf: float
    eps_dual_inf: float
    max_iter: int
    check_termination: int
    scaling: int
    polishing: bool
    warm_starting: bool
    verbose: bool
    rho: float
    sigma: float
    alpha: float
    adaptive_rho: bool
    adaptive_rho_interval: int
    time_limit: float


# OSQP settings for the increments of K-BMPC and LMPC. Warm-started QPs converge in a few ADMM
# iterations, so termination is checked every 5 (OSQP's default 25 would be the minimum). Every
# data update recomputes the Ruiz scaling, so fewer rounds than OSQP's 10 make a solve cheaper
# (`experiments/bench_control.py` measures it).
DEFAULT_OSQP_SETTINGS: OSQPSettings = {"eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": 4000, "check_termination": 5,
                                       "scaling": 2, "polishing": False, "warm_starting": True, "verbose": False}


def _csc_order(pattern):
    """Row and column indices `(nnz,)` of the True entries of `pattern` in CSC order."""
    csc = sp.csc_matrix(pattern.astype(np.float64))
    csc.sort_indices()
    cols = np.repeat(np.arange(pattern.shape[1]), np.diff(csc.indptr))
    return csc.indices.astype(np.int32), cols.astype(np.int32), csc


class OSQPBackend(AbstractQPBackend):
    """OSQP 1.x for QPs of `n` variables whose constraint matrix has the pattern `A_pattern`.

    **Arguments:** `n`; `A_pattern: (n_c, n)` bool, the entries of `A` that may be nonzero;
    `P_pattern: (n, n)` bool, those of `P` (its upper triangle is used; dense if omitted);
    `settings`: `OSQPSettings` overriding `DEFAULT_OSQP_SETTINGS`.

    The interface is `AbstractQPBackend`'s (`setup`, `update`, `solve`; `solve_packed`,
    `solve_qp`); no solve raises on a failed or infeasible QP.
    """

    def __init__(self, n: int, A_pattern: np.ndarray, P_pattern: np.ndarray | None = None, **settings):
        A_pattern = np.asarray(A_pattern, bool)
        if A_pattern.ndim != 2 or A_pattern.shape[1] != n:
            raise InvalidInputError(f"A_pattern must be (n_c, {n}), got {A_pattern.shape}")
        P_pattern = np.ones((n, n), bool) if P_pattern is None else np.asarray(P_pattern, bool)
        if P_pattern.shape != (n, n) or not np.all(np.diag(P_pattern)):
            raise InvalidInputError(f"P_pattern must be ({n}, {n}) with its diagonal set, got {P_pattern.shape}")
        self.n, self.n_c = n, A_pattern.shape[0]
        self.settings = {**DEFAULT_OSQP_SETTINGS, **settings}
        P_rows, P_cols, P = _csc_order(np.triu(P_pattern))
        A_rows, A_cols, A = _csc_order(A_pattern)
        # Indices into the packed data (`solve_packed`), flat: a 1-d gather is a few times faster
        # than a 2-d one.
        self._P_index = np.ravel_multi_index((P_rows, P_cols), (n, n))
        self._A_index = n * n + np.ravel_multi_index((A_rows, A_cols), A_pattern.shape)
        self._size = self.packed_size()
        # Set up with P = I and A = 0 (explicit zeros kept in the CSC data): the values are
        # replaced by every solve; only the pattern matters here.
        P.data = (P_rows == P_cols).astype(np.float64)
        A.data = np.zeros(A.nnz)
        self._pattern = (P, A)
        self._x0 = np.zeros(n)
        self.setup()

    def reset(self) -> None:
        """`setup`."""
        self.setup()

    def setup(self) -> None:
        """A fresh OSQP workspace: later solves no longer depend on the earlier ones' adapted `rho`."""
        P, A = self._pattern
        self._solver = osqp.OSQP()
        self._solver.setup(P, np.zeros(self.n), A, -np.ones(self.n_c), np.ones(self.n_c), **self.settings)
        self._infinity = self._solver.constant("OSQP_INFTY")
        # Talk to the C extension object of OSQP 1.x's Python wrapper directly: the wrapper
        # ignores the return code of a rejected data update (it then solves the previous QP
        # and reports it solved), and spends as much time per solve around the C solver (a
        # derivative cache, the info copied into a namespace) as the solve itself.
        self._ext = getattr(self._solver, "_solver", None)
        methods = ("update_data_mat", "update_data_vec", "warm_start", "solve", "solution", "info")
        if not all(hasattr(self._ext, a) for a in methods):
            raise KbjaxError(f"the OSQP backend needs the osqp 1.x interface, found osqp {osqp.__version__}")

    def update(self, data: np.ndarray) -> QPStatus:
        """Load the QP packed as `condense.QP.packed` lays it out (`data: (n^2 + n_c n + n +
        2 n_c + 1,)` float64): `UNSOLVED` when loaded, `NON_FINITE_DATA` (the flag of
        `QP.packed`) or `DATA_REJECTED` (OSQP refused it, e.g. P no longer convex: the
        workspace then still holds the previous QP) otherwise."""
        n, n_c = self.n, self.n_c
        if np.shape(data) != (self._size,):
            raise InvalidInputError(f"packed QP data must have shape ({self._size},), got {np.shape(data)}")
        if not data[-1]:
            return QPStatus.NON_FINITE_DATA
        ext, inf, q_at = self._ext, self._infinity, n * n + n_c * n
        l, u = data[q_at + n : q_at + n + n_c], data[q_at + n + n_c : -1]
        if (ext.update_data_mat(P_x=data[self._P_index], P_i=None, A_x=data[self._A_index], A_i=None)
                or ext.update_data_vec(q=data[q_at : q_at + n], l=np.maximum(l, -inf), u=np.minimum(u, inf))):
            return QPStatus.DATA_REJECTED
        return QPStatus.UNSOLVED

    def solve(self, y_warm: np.ndarray) -> QPSolution:
        """Solve the loaded QP from the primal `0` and the dual `y_warm: (n_c,)`; a solution that
        is not finite is `NON_CVX` (OSQP returns NaN for an infeasible problem)."""
        ext = self._ext
        if ext.warm_start(self._x0, y_warm):
            return QPSolution(self._x0, y_warm, QPStatus.DATA_REJECTED, 0, np.nan, np.nan, np.nan)
        ext.solve()
        x, y, info = ext.solution.x, ext.solution.y, ext.info
        status = QPStatus(info.status_val)
        if status in (QPStatus.SOLVED, QPStatus.SOLVED_INACCURATE) and not (np.all(np.isfinite(x))
                                                                            and np.all(np.isfinite(y))):
            status = QPStatus.NON_CVX
        return QPSolution(x, y, status, int(info.iter), float(info.prim_res), float(info.dual_res),
                          float(info.rho_estimate))
