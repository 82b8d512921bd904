"""Benchmark: the JAX QP solver (`kbjax.mpc.jax_qp`) against OSQP on the QPs of closed MPC loops.

The QPs are those of a linearized MPC (horizon 20, 2 inputs: `n = 40`, `m = 100` rows) of two
double integrators with quadratic drag (`dp = v`, `dv = a - 0.5 |v| v` per axis, Ts = 0.1 s),
linearized at the measured state every step so that `P` and `A` change from step to step, as
in K-BMPC: input box rows `|a| <= 1` (40), output rows `|v| <= 0.8` per axis and the wall
`p_x - p_y <= 4` (60, one-sided). Each of `--episodes` loops starts from a random state, runs
`--steps` steps with OSQP's solutions, and each QP is warm-started from the previous step's
solution shifted by one stage (its last stage repeated). Both solvers then solve the recorded
QPs from those warm starts at `eps_abs = eps_rel = --eps` (no polishing), after compilation:

- `osqp`: one `osqp.OSQP` set up once, then per QP `update(Px, Ax, q, l, u)`, `warm_start`,
  `solve` (its adapted `rho` carries over from solve to solve, as in the controller);
- `jax_single`: the jitted `solve_qp`, one QP per call, on `--single` episodes;
- `jax_vmap[B]`: `jax.jit(jax.vmap(solve_qp))` over `B` episodes at a time, for each step;
  `compile_s` is its first call minus a steady-state call.

The JAX solves carry each episode's adapted `rho` to its next step (`rho0 = previous .rho`),
as OSQP's workspace does. Every timing is the best of `--repeats` passes over the same QPs.

Prints one JSON object: `problems_per_s` and `mean_iterations` per solver (a vmapped batch runs
until its slowest QP stops: `mean_batch_max_iterations`), and the agreement of the batch-256
solutions with OSQP's (`rel_err = ||x - x_osqp|| / ||x_osqp||`).

Run: `python experiments/bench_jax_qp.py` (a few minutes on 2 CPU cores).
"""

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import scipy.sparse as sp

import kbjax  # noqa: F401  (float64)
from kbjax.mpc.jax_qp import SOLVED, STATUS_NAMES, JaxQPSettings, WarmStart, solve_qp

DT, HORIZON, DRAG = 0.1, 20, 0.5
Q = np.diag([10.0, 1.0, 10.0, 1.0])  # state (p_x, v_x, p_y, v_y)
R = 0.1 * np.eye(2)
U_MAX, V_MAX, WALL = 1.0, 0.8, 4.0
G = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [1.0, 0.0, -1.0, 0.0]])  # (v_x, v_y, p_x - p_y)
G_LOW, G_HIGH = np.array([-V_MAX, -V_MAX, -np.inf]), np.array([V_MAX, V_MAX, WALL])
BATCHES = (1, 16, 64, 256)


def step_model(s):
    """Euler step `s+ = f(s) + B u` with drag; its Jacobian at `s`: `(f(s), A_s, B)`."""
    p, v = s[[0, 2]], s[[1, 3]]
    f = np.empty(4)
    f[[0, 2]], f[[1, 3]] = p + DT * v, v - DT * DRAG * np.abs(v) * v
    A = np.eye(4)
    A[[0, 2], [1, 3]] = DT
    A[[1, 3], [1, 3]] = 1.0 - 2.0 * DT * DRAG * np.abs(v)
    B = np.zeros((4, 2))
    B[[1, 3], [0, 1]] = DT
    return f, A, B


def condense(s):
    """The dense QP `(P, q, A, l, u)` in the stacked inputs `(N_p 2,)` of the MPC at state `s`,
    the model linearized at `s` (affine: `s_{k+1} = A s_k + B u_k + c`)."""
    f, A, B = step_model(s)
    c = f - A @ s
    n = 2 * HORIZON
    S, w = np.zeros((4, n)), s.copy()
    Ss, ws = [], []
    for k in range(HORIZON):
        S = A @ S
        S[:, 2 * k:2 * k + 2] += B
        w = A @ w + c
        Ss.append(S.copy())
        ws.append(w.copy())
    S, w = np.stack(Ss), np.stack(ws)  # (N_p, 4, n), (N_p, 4)
    W = np.stack([Q] * (HORIZON - 1) + [10.0 * Q])
    P = 2.0 * (np.einsum("kan,kab,kbm->nm", S, W, S) + np.kron(np.eye(HORIZON), R))
    q = 2.0 * np.einsum("kan,kab,kb->n", S, W, w)
    A_out = np.einsum("ra,kan->krn", G, S).reshape(-1, n)
    off = (w @ G.T).reshape(-1)
    A_qp = np.concatenate([np.eye(n), A_out])
    l = np.concatenate([np.full(n, -U_MAX), np.tile(G_LOW, HORIZON) - off])
    u = np.concatenate([np.full(n, U_MAX), np.tile(G_HIGH, HORIZON) - off])
    return 0.5 * (P + P.T), q, A_qp, l, u


def shift(x, y):
    """The warm start for the next step: inputs and duals one stage earlier, the last repeated."""
    n = 2 * HORIZON
    xs = np.concatenate([x[2:], x[-2:]])
    y_in, y_out = y[:n], y[n:]
    ys = np.concatenate([y_in[2:], y_in[-2:], y_out[3:], y_out[-3:]])
    return xs, ys


class OSQPSolver:
    """One OSQP workspace for QPs of one sparsity pattern, updated per solve."""

    def __init__(self, qp, eps):
        P, q, A, l, u = qp
        self.P_idx = self._pattern(np.triu(np.ones_like(P)))
        self.A_idx = self._pattern(A != 0)
        self.solver = osqp.OSQP()
        self.solver.setup(P=self._csc(np.triu(P), self.P_idx), q=q, A=self._csc(A, self.A_idx),
                          l=l, u=u, eps_abs=eps, eps_rel=eps, polishing=False, verbose=False)

    @staticmethod
    def _pattern(mask):
        csc = sp.csc_matrix(mask.astype(float))
        csc.sort_indices()
        return csc.indices, np.repeat(np.arange(mask.shape[1]), np.diff(csc.indptr)), csc

    @staticmethod
    def _csc(M, idx):
        rows, cols, csc = idx
        out = csc.copy()
        out.data = M[rows, cols]
        return out

    def solve(self, qp, x0, y0):
        P, q, A, l, u = qp
        Px = np.triu(P)[self.P_idx[0], self.P_idx[1]]
        self.solver.update(Px=Px, Ax=A[self.A_idx[0], self.A_idx[1]], q=q, l=l, u=u)
        self.solver.warm_start(x=x0, y=y0)
        return self.solver.solve(raise_error=False)


def record(episodes, steps, eps, seed):
    """QPs `(K, T, ...)` and warm starts of the closed loops, solved by OSQP."""
    rng = np.random.default_rng(seed)
    p_y = rng.uniform(-4, 4, episodes)
    p_x = np.minimum(rng.uniform(-4, 4, episodes), p_y + WALL - 1.0)  # 1 m inside the wall
    states = np.stack([p_x, rng.uniform(-0.5, 0.5, episodes), p_y,
                       rng.uniform(-0.5, 0.5, episodes)], 1)
    solver = OSQPSolver(condense(states[0]), eps)
    qps, warm = [], []
    for s in states:
        x, y = np.zeros(2 * HORIZON), np.zeros(2 * HORIZON + 3 * HORIZON)
        for _ in range(steps):
            qp = condense(s)
            qps.append(qp)
            warm.append((x, y))
            res = solver.solve(qp, x, y)
            if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED:
                raise RuntimeError(f"OSQP did not solve a recorded QP: {res.info.status}")
            f, _, B = step_model(s)
            s = f + B @ np.clip(res.x[:2], -U_MAX, U_MAX)
            x, y = shift(res.x, res.y)
    stack = lambda items: [np.stack(a).reshape(episodes, steps, *a[0].shape)  # noqa: E731
                           for a in zip(*items)]
    return stack(qps), stack(warm)


def best_of(run, repeats):
    """`(best wall time, result of the last run)` of `repeats` calls of `run()`; the best, since
    other processes share the machine."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        times.append(time.perf_counter() - start)
    return min(times), result


def time_osqp(qps, warm, eps, repeats):
    """OSQP, set up once, every QP in episode order."""
    K, T = qps[0].shape[:2]
    solver = OSQPSolver([a[0, 0] for a in qps], eps)

    def run():
        results = [solver.solve([a[k, t] for a in qps], warm[0][k, t], warm[1][k, t])
                   for k in range(K) for t in range(T)]
        return [r.info.iter for r in results], np.stack([r.x for r in results])

    wall, (iters, xs) = best_of(run, repeats)
    return {"problems_per_s": K * T / wall, "mean_iterations": float(np.mean(iters))}, \
        xs.reshape(K, T, -1)


def time_jax_single(qps, warm, settings, episodes, repeats):
    """One QP per call, each episode's steps in order, `rho` carried from step to step."""
    T = qps[0].shape[1]
    data = [[[jnp.asarray(a[k, t]) for a in (*qps, *warm)] for t in range(T)]
            for k in range(episodes)]
    start = time.perf_counter()
    jax.block_until_ready(solve_qp(*data[0][0], settings=settings))
    first = time.perf_counter() - start

    def run():
        iters = []
        for episode in data:
            rho = settings.rho
            for a in episode:
                sol = jax.block_until_ready(solve_qp(*a, WarmStart(rho=rho), settings=settings))
                iters.append(sol.iterations)
                rho = sol.rho
        return iters

    wall, iters = best_of(run, repeats)
    return {"problems_per_s": len(iters) / wall, "mean_iterations": float(np.mean(iters)),
            "compile_s": first - wall / len(iters), "problems": len(iters)}


def time_jax_vmap(qps, warm, settings, batch, repeats):
    """`batch` episodes per call, the steps in order, each episode's `rho` carried."""
    T = qps[0].shape[1]
    solve = jax.jit(jax.vmap(lambda P, q, A, l, u, x0, y0, rho0: solve_qp(
        P, q, A, l, u, WarmStart(x0, y0, rho0), settings)))
    data = [[jnp.asarray(a[:batch, t]) for a in (*qps, *warm)] for t in range(T)]
    rho0 = jnp.full(batch, settings.rho)
    start = time.perf_counter()
    jax.block_until_ready(solve(*data[0], rho0))
    first = time.perf_counter() - start

    def run():
        sols, rho = [], rho0
        for a in data:
            sols.append(jax.block_until_ready(solve(*a, rho)))
            rho = sols[-1].rho
        return sols

    wall, sols = best_of(run, repeats)
    iters = np.stack([np.asarray(s.iterations) for s in sols])
    return ({"problems_per_s": batch * T / wall, "compile_s": first - wall / T,
             "mean_iterations": float(iters.mean()),
             "mean_batch_max_iterations": float(iters.max(axis=1).mean())},
            np.stack([np.asarray(s.x) for s in sols], 1), np.stack([np.asarray(s.status) for s in sols], 1))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=max(BATCHES))
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--eps", type=float, default=1e-5)
    parser.add_argument("--single", type=int, default=8, help="episodes for jax_single")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes (the best counts)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.episodes < max(BATCHES):
        parser.error(f"--episodes must be at least {max(BATCHES)}")

    qps, warm = record(args.episodes, args.steps, args.eps, args.seed)
    settings = JaxQPSettings(eps_abs=args.eps, eps_rel=args.eps)
    osqp_result, x_osqp = time_osqp(qps, warm, args.eps, args.repeats)
    result = {
        "device": str(jax.devices()[0]), "machine": platform.processor() or platform.machine(),
        "n": int(qps[0].shape[-1]), "m": int(qps[2].shape[-2]), "episodes": args.episodes,
        "steps": args.steps, "eps": args.eps,
        "osqp": osqp_result,
        "jax_single": time_jax_single(qps, warm, settings, args.single, args.repeats),
        "jax_vmap": {},
    }
    for batch in BATCHES:
        result["jax_vmap"][str(batch)], x_jax, status = time_jax_vmap(qps, warm, settings, batch,
                                                                      args.repeats)
    ref = x_osqp[:batch]
    rel_err = np.linalg.norm(x_jax - ref, axis=-1) / np.linalg.norm(ref, axis=-1)
    codes, counts = np.unique(status, return_counts=True)
    result["agreement"] = {
        "problems": int(rel_err.size), "max_rel_err": float(rel_err.max()),
        "median_rel_err": float(np.median(rel_err)),
        "fraction_rel_err_below_1e-4": float(np.mean(rel_err < 1e-4)),
        "fraction_solved": float(np.mean(status == SOLVED)),
        "status_counts": {STATUS_NAMES[int(c)]: int(n) for c, n in zip(codes, counts)},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
