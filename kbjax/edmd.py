"""Bilinear EDMD (eq. 8 and 12) as a streamed least-squares solve.

The regression is `z_{k+1} ~= K^T phi_k` with regressors

    phi = [z, u_1 z, ..., u_m z, u]        (D = N + m N + m entries),

the paper's `psi(x, u) = [psi_x, u (x) [psi_x, 1]]` up to the order of its blocks, so that
`K^T = [A, H_1, ..., H_m, B]`. The normal equations `G = sum phi phi^T`, `R = sum phi z+^T`
are accumulated chunk by chunk under `jit` (memory bounded by one chunk whatever the data set
size) and solved once in float64, with the columns scaled to unit diagonal (Jacobi) and an
optional Tikhonov term `ridge * I` on the scaled problem. Samples that leave the model
undetermined (the scaled problem's numerical rank below D, with fewer samples than regressors or
a rank below D / 2) are refused rather than fitted.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .chunks import accumulate, row_blocks
from .errors import InvalidInputError
from .validation import check_array, check_positive

__all__ = ["BilinearFit", "chunk_sums", "fit_bilinear", "NormalEquations", "regressors", "scaled_ridge_solve"]


def regressors(z: ArrayLike, u: ArrayLike) -> jax.Array:
    """`phi: (N + m N + m, *batch)` from `z: (N, *batch)`, `u: (m, *batch)`."""
    return jnp.concatenate([z] + [u[j][None] * z for j in range(u.shape[0])] + [u], axis=0)


class NormalEquations:
    """Running sums `G = sum phi phi^T (D, D)`, `R = sum phi z+^T (D, N)`, `T = sum z+ z+^T`
    (for the residuals) and the sample count; and the running range `lower, upper: (n_span,)` of
    `n_span` coordinates the caller tracks per sample (identify: what its data spanned,
    `kbjax.models.DataDomain`; `inf, -inf` before any). Add chunks with `add`, then `solve`."""

    def __init__(self, N: int, m: int, n_span: int = 0):
        D = N + m * N + m
        self.N, self.m = N, m
        self.G, self.R, self.T = np.zeros((D, D)), np.zeros((D, N)), np.zeros((N, N))
        self.count = 0
        self.lower, self.upper = np.full(n_span, np.inf), np.full(n_span, -np.inf)

    def add(self, sums: tuple[ArrayLike, ArrayLike, ArrayLike], count: int,
            span: tuple[ArrayLike, ArrayLike] | None = None) -> None:
        """Add a chunk's `sums = (G, R, T)` of `count` samples, and the range `span = (lower,
        upper)` of its tracked coordinates."""
        G, R, T = (np.asarray(s) for s in sums)
        self.G += G
        self.R += R
        self.T += T
        self.count += int(count)
        if span is not None:
            self.cover(*span)

    def cover(self, lower: ArrayLike, upper: ArrayLike) -> None:
        """Widen the tracked range to hold `[lower, upper]` (`(n_span,)` each)."""
        self.lower = np.minimum(self.lower, np.asarray(lower, np.float64))
        self.upper = np.maximum(self.upper, np.asarray(upper, np.float64))

    def sum_across_processes(self) -> None:
        """Replace the sums by their totals over the processes of a `jax.distributed` run (added
        in process order), the same on every process."""
        from jax.experimental import multihost_utils

        parts = multihost_utils.process_allgather(
            {"G": self.G, "R": self.R, "T": self.T, "count": np.int64(self.count), "lower": self.lower,
             "upper": self.upper})
        self.G, self.R, self.T = (np.sum(np.asarray(parts[k]), axis=0) for k in ("G", "R", "T"))
        self.count = int(np.sum(np.asarray(parts["count"])))
        self.lower, self.upper = np.min(np.asarray(parts["lower"]), axis=0), np.max(np.asarray(parts["upper"]), axis=0)

    def solve(self, ridge: float = 0.0) -> "BilinearFit":
        """Solve for `(A, B, H)` and a report of the fit; see `BilinearFit`. `InvalidInputError`
        if no samples were added, or if the samples do not determine the model and `ridge` does
        not regularize it (`scaled_ridge_solve`)."""
        if self.count == 0:
            raise InvalidInputError("no samples were accumulated")
        if ridge < 0 or not np.isfinite(ridge):
            raise InvalidInputError(f"ridge must be a finite number >= 0, got {ridge!r}")
        try:
            W, cond = scaled_ridge_solve(self.G, self.R, ridge, self.count)
        except np.linalg.LinAlgError as err:
            D = len(self.G)
            few = f" (fewer than {D})" if self.count < D else ""
            raise InvalidInputError(
                f"the data set does not determine the model: the {D} regressors [z, u_j z, u] of its {self.count} "
                f"samples{few} have {err}; give more varied trajectories, or regularize the fit with a ridge > 0 "
                "(identify(data, ridge=1e-8); kbjax identify --ridge 1e-8)") from None
        sse = np.diag(self.T) - 2 * np.sum(W * self.R, axis=0) + np.sum(W * (self.G @ W), axis=0)
        rms = np.sqrt(np.maximum(sse, 0.0) / self.count)
        target_rms = np.sqrt(np.diag(self.T) / self.count)
        N, m = self.N, self.m
        K = W.T  # (N, D)
        A = K[:, :N]
        H = np.stack([K[:, N + j * N : N + (j + 1) * N] for j in range(m)])
        B = K[:, N + m * N :]
        return BilinearFit(A, B, H, rms, rms / np.where(target_rms > 0, target_rms, 1.0), cond, self.count)


def scaled_ridge_solve(G: np.ndarray, R: np.ndarray, ridge: float = 0.0,
                       samples: int | None = None) -> tuple[np.ndarray, float]:
    """`(W, condition_number)`: the solution `W: (D, k)` of the normal equations `G W = R`
    (`G: (D, D)`, `R: (D, k)`) solved with the columns scaled to unit diagonal (Jacobi) and
    `ridge * I` added to the scaled `G`, and the condition number of the scaled `G`.

    Raises `np.linalg.LinAlgError`, naming the rank, if the scaled `G + ridge * I` is
    numerically singular (its rank at `numpy.linalg.matrix_rank`'s tolerance, eigenvalues up to
    `D eps` times the largest, below `D`; a ridge too small to lift them does not regularize)
    and the data leave the model undetermined: fewer `samples` than regressors, or a rank below
    half of them (repeated samples). A smaller deficiency is solved as before: liftings with a
    few dependent observables (the cart-pole's: rank 127 of 129) have one and predict well."""
    d = np.sqrt(np.diag(G))
    d = np.where(d > 0, d, 1.0)
    Gs = G / np.outer(d, d)
    eig = np.linalg.eigvalsh(Gs)
    shifted = eig + ridge
    rank = int(np.sum(shifted > len(d) * np.finfo(np.float64).eps * shifted[-1]))
    if rank < len(d) and samples is not None and (samples < len(d) or 2 * rank < len(d)):
        raise np.linalg.LinAlgError(f"numerical rank {rank}")
    W = np.linalg.solve(Gs + ridge * np.eye(len(d)), R / d[:, None]) / d[:, None]
    return W, float(eig[-1] / eig[0]) if eig[0] > 0 else float("inf")


@dataclasses.dataclass(frozen=True)
class BilinearFit:
    """`A: (N, N)`, `B: (N, m)`, `H: (m, N, N)`; per-observable one-step residual RMS and its
    ratio to the observable's RMS; condition number of the (scaled) Gram matrix; samples."""

    A: np.ndarray
    B: np.ndarray
    H: np.ndarray
    residual_rms: np.ndarray
    relative_residual: np.ndarray
    condition_number: float
    n_samples: int


@jax.jit
def chunk_sums(z: ArrayLike, u: ArrayLike, z_next: ArrayLike, mask: ArrayLike
               ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Normal-equation sums of one chunk: `z, z_next: (N, M)`, `u: (m, M)`, `mask: (M,)` 0/1."""
    phi = regressors(z, u) * mask
    z_next = z_next * mask
    return phi @ phi.T, phi @ z_next.T, z_next @ z_next.T


def fit_bilinear(z: ArrayLike, u: ArrayLike, z_next: ArrayLike, ridge: float = 0.0, chunk: int = 100_000
                 ) -> "BilinearFit":
    """Fit `z+ = A z + B u + sum_j u_j H_j z` to samples `z, z_next: (M, N)`, `u: (M, m)`,
    streaming `chunk` samples at a time. Returns a `BilinearFit`."""
    z, u, z_next = (check_array(name, a, (None,) * np.ndim(a)) for name, a in (("z", z), ("u", u), ("z_next", z_next)))
    if z.ndim != 2 or z_next.shape != z.shape or u.ndim != 2 or u.shape[0] != z.shape[0]:
        raise InvalidInputError(f"z, z_next must be (M, N) and u (M, m); got {z.shape}, {z_next.shape}, {u.shape}")
    chunk = check_positive("chunk", chunk, integer=True)
    eqs = NormalEquations(z.shape[1], u.shape[1])
    chunk = max(1, min(chunk, z.shape[0]))
    sums, n = accumulate(lambda z, u, z_next, mask: chunk_sums(z.T, u.T, z_next.T, mask),
                         row_blocks(z.shape[0], chunk, z, u, z_next), chunk)
    if sums is not None:
        eqs.add(sums, n)
    return eqs.solve(ridge)
