"""The MPC problem of eq. (14): weights, horizon, iteration limits and linear constraints.

Cost over the horizon, with the reference window `y_ref: (N_p, n_y)` holding `y^r_1 .. y^r_Np`:

    J = sum_{k=1}^{N_p-1} e_k' Q e_k + e_Np' Q_N e_Np + sum_{k=0}^{N_p-1} u_k' R u_k,
    e_k = y_k - y^r_k.

The `k = 0` tracking term of eq. (14) is left out: `y_0` is measured, so it is a constant.

Constraints `lower <= E y_k + F u_k <= upper` (the two-sided form of `E_k y_k + F_k u_k <= l_k`).
A row that involves the input (`F` row nonzero) applies at `k = 0 .. N_p-1`; a row on the output
alone applies at `k = 1 .. N_p` (at `k = 0` it would constrain the measured output, which no
input can change, and would make the QP infeasible whenever the plant is slightly outside).

The reference window past the reference's end: the closed loop (`closed_loop.reference_window`,
the Monte Carlo engines) repeats the reference's last sample, so a horizon longer than what is
left of the reference (or than the whole reference) asks the plant to stay at its final point.

Input parametrization (`MPCConfig.moves`, move blocking): the input increment `du_k` of stage
`k` is held over blocks of consecutive stages, `du_k = dv_b` for the stages of block `b`
(`MPCConfig.blocks`, the block lengths, first block first). The QP has `n_b m` variables
(`n_b` moves) instead of `N_p m`, the condensing's sensitivity recursion costs about
`N_p n_b N^2 m` instead of `N_p^2 N^2 m / 2`, and the cost and constraints are those of the full-
resolution problem evaluated on the held increments (every stage keeps its own tracking term and
constraint rows). The default (`moves="auto"`) is full resolution up to `FULL_RESOLUTION_UP_TO`
steps and `DEFAULT_MOVES` moves beyond (`move_blocks`: single-step blocks first, then equal
longer blocks); `moves="full"` (or `None`) is full resolution at any horizon. With 12 moves the
tractor-trailer's K-BMPC at N_p = 80 tracks both parking references within 3 % of full resolution
(with 10, the 80 s parking reference 13-16 % worse) at a third of its step time
(`experiments/bench_control.py --full-resolution`; `docs/results.md`, "Long look-ahead").

Terminal cost: `Q_N` weighs the last predicted output (`J`'s `e_Np' Q_N e_Np`); it must be
symmetric positive semidefinite. By default `TERMINAL_WEIGHT Q = 10 Q` up to `FULL_RESOLUTION_UP_TO`
steps (the paper's) and `LONG_TERMINAL_WEIGHT Q = 100 Q` beyond: a long window reaches past the end
of a manoeuvre onto its goal, and with `10 Q` the tractor-trailer's K-BMPC at N_p = 80 stopped a
plant whose slip differs from the model's 0.31-0.36 m short of the reverse-parking slot (3 of 32
Monte Carlo episodes, final trailer error), with `100 Q` 0.008-0.009 m from it
(`experiments/reverse_parking_horizon.py`; `docs/results.md`, "Long look-ahead").

Soft output constraints (`MPCConfig.soft_output_weight`): each output row at each stage gets a
free slack `e` (`lower <= E y_k + e <= upper`) whose cost `rho |e| + sigma e^2` is added to J.
It is an exact penalty: when the hard problem is feasible and `rho` exceeds the magnitude of
every output row's dual, the soft problem has the hard solution (`e = 0`); when it is not, the
soft problem still has one (for a large `rho`, with the least violation the model allows), so a
plant pushed outside the constraint set never makes the QP infeasible. Rows that involve the
input stay hard (the inputs' limits are physical). One slack per row and stage, not one per row
over the horizon: a shared slack would let an unavoidable violation at the first stage license
the same violation at every later one for free.
"""

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import equinox as eqx
import numpy as np
from jax.typing import ArrayLike

from ..errors import InvalidInputError
from ..resources import check_horizon
from ..validation import check_positive

if TYPE_CHECKING:
    from ..systems.base import ControlAffineSystem, LinearConstraints

__all__ = ["PAPER_Q", "PAPER_R", "FULL_RESOLUTION_UP_TO", "DEFAULT_MOVES", "TERMINAL_WEIGHT", "LONG_TERMINAL_WEIGHT",
           "MPCConfig", "Constraints",
           "constraints_from_system", "move_blocks"]

# The paper's tuning (section V-B) for the tractor-trailer's output
# [x0, y0, theta0, theta1, tan_phi, v, x1, y1] and input [omega, a].
PAPER_Q = (10.0, 10.0, 1.0, 1.0, 0.0, 0.0, 10.0, 10.0)
PAPER_R = (0.01, 1.0)


# The default input parametrization (`move_blocks`): full resolution up to this horizon, and
# `DEFAULT_MOVES` moves beyond it.
FULL_RESOLUTION_UP_TO = 20
DEFAULT_MOVES = 12
# The default terminal weight `Q_N` as a multiple of `Q`: up to `FULL_RESOLUTION_UP_TO` steps, and
# beyond (module docstring, "Terminal cost").
TERMINAL_WEIGHT = 10.0
LONG_TERMINAL_WEIGHT = 100.0


def move_blocks(horizon: int, moves: str | int | Sequence[int] | None = "auto") -> tuple[int, ...] | None:
    """The block lengths of `moves` input moves over `horizon` steps, `None` for full resolution.

    `moves`: `"auto"` (full resolution up to `FULL_RESOLUTION_UP_TO` steps, else `DEFAULT_MOVES`
    moves), `"full"` or `None` (full resolution), an integer `n_b` in `[1, horizon]` (the first
    `n_b // 2` blocks one step long, the remaining steps split into `n_b - n_b // 2` blocks of
    equal length, the longer ones last), or a sequence of positive block lengths summing to
    `horizon`. Raises `InvalidInputError` otherwise. Given moves are kept as blocks even when
    each is one step long (the blocked QP, equal to full resolution's)."""
    if moves is None or (isinstance(moves, str) and moves == "full"):
        return None
    if isinstance(moves, str):
        if moves != "auto":
            raise InvalidInputError(f"moves must be 'auto', 'full', None, an integer or block lengths, got {moves!r}")
        if horizon <= FULL_RESOLUTION_UP_TO:
            return None
        moves = DEFAULT_MOVES
    if hasattr(moves, "__index__") and not isinstance(moves, bool):
        n_b = int(moves)
        if not 1 <= n_b <= horizon:
            raise InvalidInputError(f"moves must be in [1, horizon = {horizon}], got {n_b}")
        singles = n_b // 2
        rest, n_long = horizon - singles, n_b - singles
        lengths = [1] * singles + [rest // n_long + (i >= n_long - rest % n_long) for i in range(n_long)]
    else:
        try:
            moves = tuple(moves)
            lengths = [int(b) for b in moves]
        except (TypeError, ValueError):
            raise InvalidInputError(f"moves must be 'auto', 'full', None, an integer or block lengths, "
                                    f"got {moves!r}") from None
        if (not lengths or any(b < 1 for b in lengths) or sum(lengths) != horizon
                or any(not math.isclose(b, float(v)) for b, v in zip(lengths, moves, strict=True))):
            raise InvalidInputError(f"block lengths must be positive integers summing to horizon = {horizon}, "
                                    f"got {tuple(moves)!r}")
    return tuple(lengths)


def _weight(name, value, *, definite):
    """A symmetric weight matrix from a diagonal `(n,)` or a matrix `(n, n)`; checked."""
    w = np.asarray(value, dtype=np.float64)
    if w.ndim == 1:
        w = np.diag(w)
    if w.ndim != 2 or w.shape[0] != w.shape[1]:
        raise InvalidInputError(f"{name} must be a diagonal (n,) or a matrix (n, n), got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise InvalidInputError(f"{name} contains NaN/inf")
    if not np.allclose(w, w.T, rtol=0.0, atol=1e-12 * max(np.abs(w).max(), 1.0)):
        raise InvalidInputError(f"{name} must be symmetric")
    smallest = np.linalg.eigvalsh(w).min() if w.size else 1.0
    if smallest < (1e-12 if definite else -1e-12) * max(np.abs(w).max(), 1.0):
        kind = "positive definite" if definite else "positive semidefinite"
        raise InvalidInputError(f"{name} must be {kind}, smallest eigenvalue {smallest:.3g}")
    return w


class MPCConfig(eqx.Module):
    """Tuning of the iterative MPC; the defaults are the paper's (section V-B).

    **Fields:** `horizon` N_p (steps, >= 1; past the reference's end the window repeats its last
    sample, module docstring); `Q: (n_y, n_y)`, `R: (m, m)`, `Q_N: (n_y, n_y)` (the terminal
    weight on the last predicted output; each given as a matrix or its diagonal, `Q` and `Q_N`
    positive semidefinite, `R` definite; if `Q_N` is omitted, `10 Q` up to 20 steps and `100 Q`
    beyond, module docstring); `moves` the input
    parametrization (`move_blocks`: `"auto"` default, `"full"`, a number of moves or block
    lengths), resolved into `blocks` (the block lengths, `None` at full resolution) and
    `n_moves` (`n_b`, the QP's variables per input); `iter_max` the cap on QP iterations per
    step. The iterations of a step stop when either test passes:

    - `tol`: the input increment is small, `max |du| < tol`;
    - `defect_tol` (`None` disables it): the estimate has become a trajectory of the model,
      which is what the paper iterates for ("make z_hat approach z"): after the update, the
      outputs of each stage of the estimate and of the model's step from the stage before
      (from the measured state at the first) differ by less than `defect_tol` (m, rad, ...;
      the output's own units; `controllers.estimate_defect`: the dynamics residuals, as an
      SQP solver's stopping test measures them, not the deviation of a rollout, which the
      residuals of all earlier stages add to). Without it a step needs a second QP only to
      confirm that the first one's increment was already the answer.

    Safety settings (module docstring; `None` disables each):

    - `soft_output_weight` rho: the output rows become soft with the exact L1 penalty
      `rho |e|` (cost units per unit of violation); `soft_output_quadratic` sigma (> 0;
      `100 rho` if omitted) adds `sigma e^2`, which makes the slack unique and keeps OSQP's
      iterations few: with sigma <= rho the slacks of active rows are close to an LP, on
      which ADMM needs many more iterations. The penalty is exact either way (`e^2` has no slope at 0);
      above a violation of `rho / sigma` the quadratic term dominates;
    - `max_step_time` (s): no further QP is started once a step has taken this long (the
      estimate of the last solved QP is kept); a QP's own run time is bounded by the backend's
      iteration limit (OSQP's `max_iter`).
    """

    horizon: int = eqx.field(static=True)
    blocks: tuple[int, ...] | None = eqx.field(static=True)
    Q: np.ndarray
    R: np.ndarray
    Q_N: np.ndarray
    iter_max: int = eqx.field(static=True)
    tol: float = eqx.field(static=True)
    defect_tol: float | None = eqx.field(static=True)
    soft_output_weight: float | None = eqx.field(static=True)
    soft_output_quadratic: float | None = eqx.field(static=True)
    max_step_time: float | None = eqx.field(static=True)

    def __init__(self, horizon: int = 20, Q: ArrayLike = PAPER_Q, R: ArrayLike = PAPER_R, Q_N: ArrayLike | None = None,
                 iter_max: int = 3, tol: float = 1e-4, defect_tol: float | None = 1e-3,
                 soft_output_weight: float | None = None, soft_output_quadratic: float | None = None,
                 max_step_time: float | None = None, moves: str | int | Sequence[int] | None = "auto") -> None:
        self.horizon = check_horizon(check_positive("horizon", horizon, integer=True))
        self.blocks = move_blocks(self.horizon, moves)
        self.Q = _weight("Q", Q, definite=False)
        self.R = _weight("R", R, definite=True)
        if Q_N is None:
            long = self.horizon > FULL_RESOLUTION_UP_TO
            self.Q_N = (LONG_TERMINAL_WEIGHT if long else TERMINAL_WEIGHT) * self.Q
        else:
            self.Q_N = _weight("Q_N", Q_N, definite=False)
        if self.Q_N.shape != self.Q.shape:
            raise InvalidInputError(f"Q_N must have the shape of Q {self.Q.shape}, got {self.Q_N.shape}")
        self.iter_max = check_positive("iter_max", iter_max, integer=True)
        self.tol = check_positive("tol", tol)
        self.defect_tol = None if defect_tol is None else check_positive("defect_tol", defect_tol)
        self.soft_output_weight = (None if soft_output_weight is None
                                   else check_positive("soft_output_weight", soft_output_weight))
        if soft_output_quadratic is not None:
            self.soft_output_quadratic = check_positive("soft_output_quadratic", soft_output_quadratic)
        else:
            self.soft_output_quadratic = None if soft_output_weight is None else 100.0 * self.soft_output_weight
        self.max_step_time = None if max_step_time is None else check_positive("max_step_time", max_step_time)

    @property
    def n_moves(self) -> int:
        """`n_b`, the number of input moves over the horizon (`horizon` at full resolution)."""
        return self.horizon if self.blocks is None else len(self.blocks)

    @property
    def moves(self) -> str | tuple[int, ...]:
        """The `moves` argument that gives this parametrization: `"full"` or the block lengths."""
        return "full" if self.blocks is None else self.blocks

    def check_sizes(self, n_y: int, m: int) -> None:
        """Raise `InvalidInputError` unless the weights fit `n_y` outputs and `m` inputs."""
        if self.Q.shape != (n_y, n_y):
            raise InvalidInputError(f"Q must be ({n_y}, {n_y}) for this system, got {self.Q.shape}")
        if self.R.shape != (m, m):
            raise InvalidInputError(f"R must be ({m}, {m}) for this system, got {self.R.shape}")


class Constraints(eqx.Module):
    """Linear stage constraints `lower <= E y_k + F u_k <= upper` (see the module docstring).

    **Fields:** `E: (n_c, n_y)`, `F: (n_c, m)`, `lower, upper: (n_c,)` (`-inf`/`inf` allowed),
    `names`: one per row. Rows that involve inputs come first; `n_input_rows` counts them.
    """

    E: np.ndarray
    F: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple[str, ...] = eqx.field(static=True)
    n_input_rows: int = eqx.field(static=True)

    def __init__(self, E: ArrayLike, F: ArrayLike, lower: ArrayLike, upper: ArrayLike,
                 names: Iterable[str] | None = None) -> None:
        E, F = np.atleast_2d(np.asarray(E, np.float64)), np.atleast_2d(np.asarray(F, np.float64))
        lower, upper = np.asarray(lower, np.float64).ravel(), np.asarray(upper, np.float64).ravel()
        n_c = E.shape[0]
        if F.shape[0] != n_c or lower.shape != (n_c,) or upper.shape != (n_c,):
            raise InvalidInputError(f"E {E.shape}, F {F.shape}, lower {lower.shape} and upper "
                                    f"{upper.shape} must have the same number of rows")
        if not (np.all(np.isfinite(E)) and np.all(np.isfinite(F))):
            raise InvalidInputError("constraint matrices E and F contain NaN/inf")
        if np.any(np.isnan(lower)) or np.any(np.isnan(upper)) or np.any(lower > upper):
            raise InvalidInputError("constraint bounds must satisfy lower <= upper (no NaN)")
        names = tuple(f"c{i}" for i in range(n_c)) if names is None else tuple(names)
        if len(names) != n_c:
            raise InvalidInputError(f"names must have one entry per row ({n_c}), got {len(names)}")
        order = np.argsort(~np.any(F != 0, axis=1), kind="stable")  # input rows first
        self.E, self.F, self.lower, self.upper = E[order], F[order], lower[order], upper[order]
        self.names = tuple(names[i] for i in order)
        self.n_input_rows = int(np.count_nonzero(np.any(F != 0, axis=1)))

    @property
    def n_output_rows(self) -> int:
        return self.E.shape[0] - self.n_input_rows

    def check_sizes(self, n_y: int, m: int) -> None:
        if self.E.shape[1] != n_y or self.F.shape[1] != m:
            raise InvalidInputError(f"constraints must have E (n_c, {n_y}) and F (n_c, {m}), "
                                    f"got {self.E.shape} and {self.F.shape}")

    def violation(self, y: ArrayLike, u: ArrayLike | None = None) -> float:
        """Largest violation `(0 if none)` of the rows on outputs `y: (T, n_y)` and, if given,
        of the input rows on `(y[:-1], u: (T-1, m))`."""
        y = np.asarray(y, np.float64)
        k = self.n_input_rows
        g = y @ self.E[k:].T
        worst = max(np.max(g - self.upper[k:], initial=0.0), np.max(self.lower[k:] - g, initial=0.0))
        if u is not None:
            g = y[: len(u)] @ self.E[:k].T + np.asarray(u, np.float64) @ self.F[:k].T
            worst = max(worst, np.max(g - self.upper[:k], initial=0.0),
                        np.max(self.lower[:k] - g, initial=0.0))
        return float(worst)


def constraints_from_system(system: "ControlAffineSystem", input_bounds: tuple[ArrayLike, ArrayLike] | None = None,
                            output_constraints: "LinearConstraints | None" = None) -> "Constraints":
    """The input box and the output constraints of `system` as `Constraints`.

    `input_bounds = (u_min, u_max)` and `output_constraints` (a `LinearConstraints`) override the
    system's (`system.input_bounds`, `system.output_constraints`); for the tractor-trailer these
    are `|omega| <= omega_max`, `|a| <= a_max`, `|tan phi| <= tan phi_max`, `|v| <= v_max` and
    `|theta0 - theta1| <= jackknife_max`.
    """
    n_y, m = system.n_y, system.n_u
    u_min, u_max = system.input_bounds if input_bounds is None else input_bounds
    u_min, u_max = np.asarray(u_min, np.float64), np.asarray(u_max, np.float64)
    if u_min.shape != (m,) or u_max.shape != (m,):
        raise InvalidInputError(f"input_bounds must be two ({m},) arrays, got {u_min.shape}, {u_max.shape}")
    out = system.output_constraints if output_constraints is None else output_constraints
    G = np.asarray(out.G, np.float64)
    if G.ndim != 2 or G.shape[1] != n_y:
        raise InvalidInputError(f"output_constraints.G must be (n_c, {n_y}), got {G.shape}")
    n_c = G.shape[0]
    E = np.concatenate([np.zeros((m, n_y)), G])
    F = np.concatenate([np.eye(m), np.zeros((n_c, m))])
    names = (tuple(system.input_names) or tuple(f"u{j}" for j in range(m))) + tuple(out.names)
    return Constraints(E, F, np.concatenate([u_min, out.lower]), np.concatenate([u_max, out.upper]),
                       names)
