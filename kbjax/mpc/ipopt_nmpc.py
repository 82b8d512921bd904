"""A reference NMPC for the tractor-trailer: the same problem (eq. 14) solved by CasADi + IPOPT
or CasADi + fatrop.

Multiple shooting with the nominal (or given) RK4 model at `dt`: the decision variables are
the states `X: (N_p+1, n_x)` and inputs `U: (N_p, m)`, with `X_0 = x`,
`X_{k+1} = RK4(X_k, U_k)`, the input box as variable bounds, the output constraint rows of
`constraints_from_system` at `k = 1 .. N_p`, and eq. 14's cost. The NLP is built once per
controller; each step warm-starts the solver from the previous solution shifted by one stage.

Variables and constraints are in stage order (`X_0, U_0, X_1, ...`; per stage the gap
`X_{k+1} - RK4(X_k, U_k)` first, then the stage's other rows), which `solver="fatrop"` needs:
CasADi's fatrop plugin with `structure_detection: "auto"` reads the optimal-control structure
from that order and the Jacobian's sparsity, and factorizes stage by stage (Riccati), so its
step grows linearly with the horizon. IPOPT solves the same NLP.

This is the independent solver the tests compare `nmpc` with, and the baseline of
`experiments/bench_control.py`; it needs the optional `casadi` package (`pip install casadi`,
part of the `test` extra). It has the controller interface of `IterativeMPC` (`init`, `step`,
`solve`, `horizon`, `config`, `name`), so `closed_loop.run_closed_loop` can drive it.
"""

import math
from typing import Any

import numpy as np
from jax.typing import ArrayLike

from ..errors import InvalidInputError, KbjaxError
from ..systems import TractorTrailer
from ..systems.base import ControlAffineSystem
from ..validation import check_array
from .controllers import AbstractController, MPCState, StepInfo
from .problem import MPCConfig, constraints_from_system

__all__ = ["DEFAULT_FATROP_OPTIONS", "DEFAULT_IPOPT_OPTIONS", "IpoptNMPC"]

_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
DEFAULT_IPOPT_OPTIONS = {"print_level": 0, "sb": "yes", "tol": 1e-8}
DEFAULT_FATROP_OPTIONS = {"print_level": 0, "tol": 1e-8}


def _casadi():
    try:
        import casadi
    except ImportError as err:  # an optional dependency
        raise KbjaxError("IpoptNMPC needs casadi: pip install casadi (or kbjax[test])") from err
    return casadi


def _tractor_functions(ca, system, params, dt):
    """CasADi RK4 step `(x, u) -> x+` and output `x -> y` of the tractor-trailer (eq. 1-2)."""
    mu, kappa = float(params.mu), float(params.kappa)
    l0, lH, l1 = system.l0, system.lH, system.l1
    x, u = ca.SX.sym("x", 6), ca.SX.sym("u", 2)

    def f(x, u):
        th0, th1, tan_phi, v = x[2], x[3], x[4], x[5]
        tan_kphi = tan_phi if kappa == 1.0 else ca.tan(kappa * ca.atan(tan_phi))
        mv = mu * v
        return ca.vertcat(mv * ca.cos(th0), mv * ca.sin(th0), mv * tan_kphi / l0,
                          mv * (ca.sin(th0 - th1) - tan_kphi * ca.cos(th0 - th1) * lH / l0) / l1, u[0], u[1])

    k1 = f(x, u)
    k2 = f(x + dt / 2 * k1, u)
    k3 = f(x + dt / 2 * k2, u)
    k4 = f(x + dt * k3, u)
    step = ca.Function("rk4", [x, u], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    y = ca.vertcat(x, x[0] - lH * ca.cos(x[2]) - l1 * ca.cos(x[3]), x[1] - lH * ca.sin(x[2]) - l1 * ca.sin(x[3]))
    return step, ca.Function("h", [x], [y])


class IpoptNMPC(AbstractController):
    """NMPC of the tractor-trailer by CasADi + IPOPT or fatrop (module docstring).

    **Arguments:** `system` (a `TractorTrailer`), `dt` (s), `config` (`MPCConfig`, the paper's
    weights if omitted; its iteration settings do not apply), `params` (the model's mu and
    kappa, nominal if omitted), `solver` (`"ipopt"` or `"fatrop"`, CasADi's plugin names),
    `ipopt_options`: the solver's options, overriding `DEFAULT_IPOPT_OPTIONS` or
    `DEFAULT_FATROP_OPTIONS`; `name` (default `"<solver>-nmpc"`).
    """

    def __init__(self, system: ControlAffineSystem, dt: float = 0.05, config: MPCConfig | None = None,
                 params: Any = None, ipopt_options: dict[str, Any] | None = None, name: str | None = None, *,
                 solver: str = "ipopt") -> None:
        if not isinstance(system, TractorTrailer):
            raise NotImplementedError(f"IpoptNMPC models the tractor-trailer only, not {type(system).__name__}")
        if solver not in ("ipopt", "fatrop"):
            raise InvalidInputError(f"solver must be 'ipopt' or 'fatrop', got {solver!r}")
        ca = _casadi()
        if not ca.has_nlpsol(solver):
            raise KbjaxError(f"casadi {ca.__version__} has no {solver} plugin (fatrop: casadi >= 3.6.7)")
        self.system, self.dt = system, dt
        self.name = f"{solver}-nmpc" if name is None else name
        config = MPCConfig() if config is None else config
        config.check_sizes(system.n_y, system.n_u)
        self.config = config.for_system(system)
        params = system.nominal_params() if params is None else params
        system.check_params(params)
        N, n_x, m, n_y = self.config.horizon, system.n_x, system.n_u, system.n_y
        self.horizon, self.m = N, m
        step, output = _tractor_functions(ca, system, params, dt)
        cons = constraints_from_system(system)
        k = cons.n_input_rows
        E_out, lo_out, hi_out = cons.E[k:], cons.lower[k:], cons.upper[k:]
        Q, R, Q_N = (np.asarray(a) for a in (self.config.Q, self.config.R, self.config.Q_N))

        X, U = ca.SX.sym("X", n_x, N + 1), ca.SX.sym("U", m, N)
        x0, y_ref = ca.SX.sym("x0", n_x), ca.SX.sym("y_ref", n_y, N)
        # Stage-wise order, as fatrop's structure detection needs: variables
        # [X_0, U_0, X_1, U_1, ..., X_N], constraints per stage k the gap X_{k+1} - RK4(X_k, U_k)
        # first, then the stage's own rows (X_0 = x for k = 0, the output rows at X_k after).
        cost, g, lbg, ubg, equality = 0, [], [], [], []

        def add(rows, lower, upper):
            g.append(rows)
            lbg.extend(lower)
            ubg.extend(upper)
            equality.extend(bool(lo == hi) for lo, hi in zip(lower, upper, strict=True))

        for i in range(N + 1):
            if i < N:
                add(X[:, i + 1] - step(X[:, i], U[:, i]), [0.0] * n_x, [0.0] * n_x)
            if i == 0:
                add(X[:, 0] - x0, [0.0] * n_x, [0.0] * n_x)
                continue
            y = output(X[:, i])
            add(ca.mtimes(E_out, y), list(lo_out), list(hi_out))
            e = y - y_ref[:, i - 1]
            cost += ca.mtimes([e.T, Q_N if i == N else Q, e]) + ca.mtimes([U[:, i - 1].T, R, U[:, i - 1]])
        w = ca.vertcat(*[ca.vertcat(X[:, i], U[:, i]) for i in range(N)], X[:, N])
        nlp = {"x": w, "p": ca.vertcat(x0, ca.vec(y_ref)), "f": cost, "g": ca.vertcat(*g)}
        self.solver = solver
        if solver == "ipopt":
            options = {"print_time": False, "ipopt": {**DEFAULT_IPOPT_OPTIONS, **(ipopt_options or {})}}
            self._solver = ca.nlpsol("nmpc", "ipopt", nlp, options)
        else:
            self._solver = ca.nlpsol("nmpc", "fatrop", nlp, {
                "print_time": False, "structure_detection": "auto", "equality": equality, "expand": True,
                "fatrop": {**DEFAULT_FATROP_OPTIONS, **(ipopt_options or {})}})
        u_min, u_max = (np.asarray(b, np.float64) for b in system.input_bounds)
        self._u_min, self._u_max = u_min, u_max
        # Index of each stage's state and input in `w`.
        stride = n_x + m
        self._x_index = (np.arange(N + 1)[:, None] * stride + np.arange(n_x)).ravel()
        self._u_index = (np.arange(N)[:, None] * stride + n_x + np.arange(m)).ravel()
        n_w = stride * N + n_x
        self._lbx, self._ubx = np.full(n_w, -np.inf), np.full(n_w, np.inf)
        self._lbx[self._u_index], self._ubx[self._u_index] = np.tile(u_min, N), np.tile(u_max, N)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)

    def init(self, x0: ArrayLike, u0: ArrayLike | None = None) -> MPCState:
        """First guess: `x0` held over the horizon, inputs `u0` (zeros if omitted)."""
        x0 = check_array("x0", x0, (self.system.n_x,))
        u0 = np.zeros(self.m) if u0 is None else check_array("u0", u0, (self.m,))
        return MPCState(np.tile(x0, (self.horizon + 1, 1)), np.tile(u0, (self.horizon, 1)), None)

    def solve(self, state: MPCState, x: ArrayLike, y_ref: ArrayLike) -> tuple[MPCState, StepInfo]:
        """Solve the NLP from `x: (n_x,)` for `y_ref: (N_p, n_y)` warm-started at `state`:
        `(plan, StepInfo)`, the plan's `z_hat` the predicted states `(N_p+1, n_x)`."""
        x = check_array("x", x, (self.system.n_x,))
        y_ref = check_array("y_ref", y_ref, (self.horizon, self.system.n_y))
        guess = np.empty(len(self._lbx))
        guess[self._x_index], guess[self._u_index] = np.ravel(state.z_hat), np.ravel(state.u_hat)
        sol = self._solver(x0=guess, p=np.concatenate([x, y_ref.ravel()]), lbx=self._lbx, ubx=self._ubx,
                           lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        X, U = w[self._x_index].reshape(self.horizon + 1, -1), w[self._u_index].reshape(self.horizon, -1)
        converged = stats["return_status"] in _SUCCESS if self.solver == "ipopt" else stats["success"]
        ok = bool(converged) and np.all(np.isfinite(w))
        if not ok:  # keep the guess, as the iterative controllers do
            X, U = np.asarray(state.z_hat), np.asarray(state.u_hat)
        info = StepInfo(int(stats["iter_count"]), int(not ok), 0, bool(ok), math.nan, math.nan,
                        float(sol["f"]), int(stats["iter_count"]), str(stats["return_status"]))
        return MPCState(X, U, None), info

    def step(self, state: MPCState, x: ArrayLike, y_ref: ArrayLike) -> tuple[np.ndarray, MPCState, StepInfo]:
        """One step: `(u: (m,), next state, StepInfo)`, the first input clipped to the limits and
        the plan shifted by one stage as the next warm start."""
        plan, info = self.solve(state, x, y_ref)
        X, U = plan.z_hat, plan.u_hat
        u = np.clip(U[0], self._u_min, self._u_max)
        shifted = MPCState(np.concatenate([X[1:], X[-1:]]), np.concatenate([U[1:], U[-1:]]), None)
        return u, shifted, info
