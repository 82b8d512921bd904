"""The OSQP backend: a dense QP with a fixed sparsity pattern, set up once, updated per solve.

OSQP keeps the factorization's symbolic analysis from `setup`, so every later QP must have the
same sparsity pattern: the pattern here holds every entry that can ever be nonzero (the full
upper triangle of `P`, `condense.constraint_pattern` for `A`), explicit zeros included, and
each solve gathers the dense QP's values in that CSC order (on the host: numpy's gather of a
few thousand entries is faster than XLA's), from the QP packed into one array
(`condense.QP.packed`, what a controller's jitted call returns). This object is the one
stateful part of a controller: it owns the OSQP workspace. The warm start is passed in with
every solve, so a solve depends only on its arguments (OSQP's adapted step size `rho` is the
exception; it changes iteration counts within the tolerances, not solutions).
"""

from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

from ..errors import InvalidInputError, KbjaxError
from .condense import QP

SOLVED, INACCURATE, FAILED = "solved", "solved_inaccurate", "failed"

# OSQP settings for the increments of K-BMPC and LMPC. Warm-started QPs converge in a few ADMM
# iterations, so termination is checked every 5 (OSQP's default 25 would be the minimum). Every
# data update recomputes the Ruiz scaling: 2 rounds instead of OSQP's 10 cut a solve by about a
# quarter, with the same iterations and solutions on the QPs of the parking closed loop
# (`experiments/bench_control.py`).
DEFAULT_SETTINGS = {"eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": 4000, "check_termination": 5,
                    "scaling": 2, "polishing": False, "warm_starting": True, "verbose": False}


class QPSolution(NamedTuple):
    """`x: (n,)` primal, `y: (n_c,)` dual, `status` (`SOLVED`, `INACCURATE` or `FAILED`),
    `detail` (OSQP's status string), `iterations` (ADMM iterations)."""

    x: np.ndarray
    y: np.ndarray
    status: str
    detail: str
    iterations: int


def _csc_order(pattern):
    """Row and column indices `(nnz,)` of the True entries of `pattern` in CSC order."""
    csc = sp.csc_matrix(pattern.astype(np.float64))
    csc.sort_indices()
    cols = np.repeat(np.arange(pattern.shape[1]), np.diff(csc.indptr))
    return csc.indices.astype(np.int32), cols.astype(np.int32), csc


class OSQPBackend:
    """OSQP 1.x for QPs of `n` variables whose constraint matrix has the pattern `A_pattern`.

    **Arguments:** `n`; `A_pattern: (n_c, n)` bool, the entries of `A` that may be nonzero;
    `P_pattern: (n, n)` bool, those of `P` (its upper triangle is used; dense if omitted);
    `settings`: OSQP settings overriding `DEFAULT_SETTINGS`.

    `solve(qp, y_warm)` returns a `QPSolution` and never raises on a failed or infeasible QP.
    """

    def __init__(self, n, A_pattern, P_pattern=None, **settings):
        A_pattern = np.asarray(A_pattern, bool)
        if A_pattern.ndim != 2 or A_pattern.shape[1] != n:
            raise InvalidInputError(f"A_pattern must be (n_c, {n}), got {A_pattern.shape}")
        P_pattern = np.ones((n, n), bool) if P_pattern is None else np.asarray(P_pattern, bool)
        if P_pattern.shape != (n, n) or not np.all(np.diag(P_pattern)):
            raise InvalidInputError(f"P_pattern must be ({n}, {n}) with its diagonal set, got {P_pattern.shape}")
        self.n, self.n_c = n, A_pattern.shape[0]
        self.settings = {**DEFAULT_SETTINGS, **settings}
        P_rows, P_cols, P = _csc_order(np.triu(P_pattern))
        A_rows, A_cols, A = _csc_order(A_pattern)
        # Indices into the packed data (`solve_packed`), flat: a 1-d gather is a few times faster
        # than a 2-d one.
        self._P_index = np.ravel_multi_index((P_rows, P_cols), (n, n))
        self._A_index = n * n + np.ravel_multi_index((A_rows, A_cols), A_pattern.shape)
        self._size = n * n + self.n_c * n + n + 2 * self.n_c + 1
        # Set up with P = I and A = 0 (explicit zeros kept in the CSC data): the values are
        # replaced by every solve; only the pattern matters here.
        P.data = (P_rows == P_cols).astype(np.float64)
        A.data = np.zeros(A.nnz)
        self._pattern = (P, A)
        self._x0 = np.zeros(n)
        self.reset()

    def reset(self):
        """A fresh OSQP workspace: later solves no longer depend on the earlier ones' adapted `rho`."""
        P, A = self._pattern
        self._solver = osqp.OSQP()
        self._solver.setup(P, np.zeros(self.n), A, -np.ones(self.n_c), np.ones(self.n_c), **self.settings)
        self._infinity = self._solver.constant("OSQP_INFTY")
        # Talk to the C extension object of OSQP 1.x's Python wrapper directly: the wrapper
        # ignores the return code of a rejected data update (it then solves the previous QP
        # and reports it solved), and spends about 0.1 ms per solve around the C solver (a
        # derivative cache, the info copied into a namespace), as much as the solve itself.
        self._ext = getattr(self._solver, "_solver", None)
        methods = ("update_data_mat", "update_data_vec", "warm_start", "solve", "solution", "info")
        if not all(hasattr(self._ext, a) for a in methods):
            raise KbjaxError(f"the OSQP backend needs the osqp 1.x interface, found osqp {osqp.__version__}")

    def solve(self, qp, y_warm):
        """Solve the dense `QP` (leaves numpy arrays or arrays numpy can read), warm-started from
        the primal `0` and the dual `y_warm: (n_c,)`. Non-finite data is a failure, not a solve
        (the flag of `QP.packed`, which `solve_packed` then reads)."""
        P, A, q, l, u = (np.asarray(a, np.float64) for a in (qp.P, qp.A, qp.q, qp.l, qp.u))
        if P.shape != (self.n, self.n) or A.shape != (self.n_c, self.n):
            raise InvalidInputError(f"the QP must have P ({self.n}, {self.n}) and A ({self.n_c}, {self.n}), "
                                    f"got {P.shape} and {A.shape}")
        return self.solve_packed(np.asarray(QP(P, q, A, l, u).packed()), y_warm)

    def solve_packed(self, data, y_warm):
        """`solve` of the QP packed as `condense.QP.packed` lays it out (`data: (n^2 + n_c n + n +
        2 n_c + 1,)` float64)."""
        n, n_c = self.n, self.n_c
        if np.shape(data) != (self._size,):
            raise InvalidInputError(f"packed QP data must have shape ({self._size},), got {np.shape(data)}")
        if not data[-1]:
            return QPSolution(self._x0, y_warm, FAILED, "non-finite QP data", 0)
        ext, inf, q_at = self._ext, self._infinity, n * n + n_c * n
        l, u = data[q_at + n : q_at + n + n_c], data[q_at + n + n_c : -1]
        # A nonzero return code is a rejected update (e.g. P no longer convex): the workspace
        # then still holds the previous QP.
        if (ext.update_data_mat(P_x=data[self._P_index], P_i=None, A_x=data[self._A_index], A_i=None)
                or ext.update_data_vec(q=data[q_at : q_at + n], l=np.maximum(l, -inf), u=np.minimum(u, inf))
                or ext.warm_start(self._x0, y_warm)):
            return QPSolution(self._x0, y_warm, FAILED, "QP data rejected by OSQP", 0)
        ext.solve()
        x, y, info = ext.solution.x, ext.solution.y, ext.info
        if info.status_val == osqp.SolverStatus.OSQP_SOLVED:
            status = SOLVED
        elif info.status_val == osqp.SolverStatus.OSQP_SOLVED_INACCURATE:
            status = INACCURATE
        else:
            status = FAILED
        if status != FAILED and not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            status = FAILED
        return QPSolution(x, y, status, str(info.status), int(info.iter))
