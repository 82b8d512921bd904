"""Helpers shared by several test modules: test modules import from here (or use the fixtures of
`conftest.py`), never from one another.

Sections: the session data set's shapes and the numpy reference of eq. (1); running the CLI in
this process; re-signing an edited checkpoint; a planner-like reference; small bilinear models;
random QPs shaped like the MPC's; random condensed problems; the bilinear controller of the
controller tests; EDMD references.
Constants carry their section's prefix (`QP_`, `CONDENSE_`, `CONTROLLER_`, `EDMD_`); a test
module may import them under its own short names (`CONDENSE_N_P as N_P`).
"""

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import osqp
import scipy.sparse as sp

from kbjax.cli import main
from kbjax.models import KBM
from kbjax.mpc import MPCConfig, kbmpc
from kbjax.mpc.condense import Weights, condense, state_sensitivities
from kbjax.mpc.jax_qp import JaxQPSettings
from kbjax.mpc.linearize import Linearization
from kbjax.mpc.problem import Constraints
from kbjax.planning import REPORT_KEYS, Reference, resample
from kbjax.planning.geometry import Footprint
from kbjax.simulate import simulate
from kbjax.systems import LinearSystem

# --- the session data set (conftest.py's `small_dataset`) and the numpy reference of eq. (1) ---

# Shapes of the session data set; tests that regenerate it reuse them so nothing recompiles.
SMALL_N, SMALL_STEPS, SMALL_DT, SMALL_CHUNK = 256, 40, 0.05, 128


def tractor_rhs_np(x, u, mu=1.0, kappa=1.0, l0=3.6, lH=1.0, l1=6.0):
    """Eq. (1) for `x: (..., 6)`, `u: (..., 2)` (samples first), in plain numpy."""
    x0, y0, th0, th1, tan_phi, v = np.moveaxis(x, -1, 0)
    tan_kphi = np.tan(kappa * np.arctan(tan_phi))
    d = th0 - th1
    return np.stack(
        [
            mu * v * np.cos(th0),
            mu * v * np.sin(th0),
            mu * v * tan_kphi / l0,
            mu * v * (np.sin(d) - tan_kphi * np.cos(d) * lH / l0) / l1,
            u[..., 0],
            u[..., 1],
        ],
        axis=-1,
    )


def rk4_np(rhs, x0, us, dt):
    """States `(..., S+1, n_x)` of classical RK4 from `x0: (..., n_x)` under `us: (..., S, m)`."""
    xs = [np.asarray(x0, dtype=np.float64)]
    for k in range(us.shape[-2]):
        x, u = xs[-1], us[..., k, :]
        k1 = rhs(x, u)
        k2 = rhs(x + 0.5 * dt * k1, u)
        k3 = rhs(x + 0.5 * dt * k2, u)
        k4 = rhs(x + dt * k3, u)
        xs.append(x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
    return np.stack(xs, axis=-2)


# --- the CLI, run in this process ---


def run_cli(capsys, *argv):
    """`(exit status, stdout, stderr)` of `kbjax argv` (each made a string) run in this process."""
    try:
        status = main([str(a) for a in argv])
    except SystemExit as exit_:  # argparse: --help and usage errors
        status = exit_.code
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_error_line(err, *words):
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    for word in words:
        assert word in lines[0], lines[0]


# --- checkpoints ---

# The fields of kbjax.json its checksum covers (kbjax.checkpoint's docstring).
CHECKPOINT_DIGESTED = ("system", "system_constants", "rho", "n_raw", "N", "observables", "dt", "nominal_system",
                       "data_domain")


def resign_checkpoint(path):
    """Recompute the checksum of the checkpoint `path` after its kbjax.json was edited, as anyone
    can: what a forged, self-consistent checkpoint looks like to `load_model`."""
    meta = json.loads((path / "kbjax.json").read_text())
    with ocp.StandardCheckpointer() as ckpt:
        arrays = ckpt.restore(path / "arrays")
    h = hashlib.sha256(json.dumps({k: meta[k] for k in CHECKPOINT_DIGESTED if k in meta}, sort_keys=True).encode())
    for name in ("A", "B", "H"):
        a = np.ascontiguousarray(np.asarray(arrays[name], np.float64))
        h.update(name.encode() + str(a.shape).encode() + a.tobytes())
    meta["sha256"] = h.hexdigest()
    (path / "kbjax.json").write_text(json.dumps(meta))


# --- closed loop: the shipped model and a planner-like reference ---

CHECKPOINT = Path(__file__).parent.parent / "checkpoints" / "tractor_trailer_rho2"
X0 = np.array([0.0, 0.0, 0.2, 0.15, 0.0, 0.4])


def smooth_inputs(steps, dt, scale=1.0):
    t = dt * np.arange(steps)
    return scale * np.stack([0.12 * np.sin(0.4 * t), 0.12 * np.cos(0.25 * t)], axis=1)


def planner_like_reference(system, x0, steps_plan, dt_plan=0.5, dt=0.05):
    """A `Reference` made like the planner's: nominal RK4 nodes every 0.5 s, then linearly
    interpolated to 0.05 s (so it does not satisfy the dynamics at 0.05 s)."""
    u_plan = smooth_inputs(steps_plan, dt_plan)
    u_plan[steps_plan // 2:, 1] -= 0.1  # slow down and reverse in the second half
    x_plan = simulate(system, x0[None], u_plan[None], dt=dt_plan)[0]
    t, x, u, y = resample(system, np.asarray(x_plan), u_plan, dt_plan, dt)
    report = dict.fromkeys(REPORT_KEYS, 0.0) | {"converged": 1.0}
    return Reference(t, y, dt, x0=x[0], x=x, u=u, scenario="test", footprint=Footprint().extents(system),
                     x_plan=np.asarray(x_plan), u_plan=u_plan, dt_plan=dt_plan, report=report)


# --- small bilinear models ---


@dataclasses.dataclass(frozen=True, eq=False)
class IdentityLifting:
    """A lifting `z = x` (the interface `KBM` needs: `lift` and `system`)."""

    system: object

    def lift(self, x):
        return x


def random_kbm(n=5, m=2, seed=0, dt=0.05):
    """A bilinear model `z+ = A z + B u + sum_j u_j H_j z` with `z = y = x` (n states)."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = 0.2 * rng.normal(size=(n, m))
    H = 0.1 * rng.normal(size=(m, n, n))
    system = LinearSystem(np.zeros((n, n)), np.zeros((n, m)))
    return KBM(jnp.asarray(A), jnp.asarray(B), jnp.asarray(H), IdentityLifting(system), dt)


# --- random QPs shaped like a condensed MPC step, and OSQP on them ---

QP_N, QP_M, QP_N_BOX = 40, 100, 40
QP_TIGHT = JaxQPSettings(eps_abs=1e-7, eps_rel=1e-7, max_iter=20000)


def random_qp(rng):
    """A feasible QP `(P, q, A, l, u)` shaped like a condensed MPC step: `P` positive definite,
    input box rows, dense output rows around a feasible point (3 equality rows, ~10% free
    lower bounds, ~10% free upper bounds, a few free rows), a cost pushing against them."""
    N, M, N_BOX = QP_N, QP_M, QP_N_BOX
    S = rng.standard_normal((N, N))
    P = S @ S.T / N + 0.1 * np.eye(N)
    q = 3.0 * rng.standard_normal(N)
    A = np.concatenate([np.eye(N_BOX), rng.standard_normal((M - N_BOX, N))])
    x_feasible = 0.3 * rng.standard_normal(N)
    Ax = A @ x_feasible
    l, u = Ax - rng.uniform(0.05, 1.0, M), Ax + rng.uniform(0.05, 1.0, M)
    draw = rng.uniform(size=M)
    l[N_BOX:][draw[N_BOX:] < 0.1] = -np.inf
    u[N_BOX:][draw[N_BOX:] > 0.9] = np.inf
    l[-3:] = u[-3:] = Ax[-3:]
    return P, q, A, l, u


def osqp_solve(qp, settings, x0=None, y0=None):
    P, q, A, l, u = qp
    solver = osqp.OSQP()
    solver.setup(P=sp.csc_matrix(np.triu(P)), q=q, A=sp.csc_matrix(A), l=l, u=u,
                 eps_abs=settings.eps_abs, eps_rel=settings.eps_rel,
                 max_iter=settings.max_iter, polishing=False, verbose=False)
    if x0 is not None:
        solver.warm_start(x=x0, y=y0)
    return solver.solve(raise_error=False)


# --- random condensed problems (eq. 17) and their stacked numpy reference ---

CONDENSE_N_P, CONDENSE_N, CONDENSE_M, CONDENSE_N_Y = 5, 4, 2, 3
sensitivities_jit = jax.jit(state_sensitivities)
condense_jit = jax.jit(lambda lin, sens, u_hat, y_ref, Q, R, Q_N, constraints: condense(
    lin, sens, u_hat, y_ref, Weights(Q, R, Q_N), constraints))


def random_problem(seed, linear_output=False):
    N_P, N, M, N_Y = CONDENSE_N_P, CONDENSE_N, CONDENSE_M, CONDENSE_N_Y
    rng = np.random.default_rng(seed)
    lin = Linearization(
        A=jnp.asarray(np.eye(N) + 0.3 * rng.normal(size=(N_P, N, N))),
        B=jnp.asarray(rng.normal(size=(N_P, N, M))),
        c=jnp.asarray(0.1 * rng.normal(size=(N_P, N))),
        dz0=jnp.asarray(0.1 * rng.normal(size=N)),
        C=jnp.asarray(rng.normal(size=(N_Y, N)) if linear_output else rng.normal(size=(N_P + 1, N_Y, N))),
        y_hat=jnp.asarray(rng.normal(size=(N_P + 1, N_Y))),
    )
    u_hat = jnp.asarray(0.3 * rng.normal(size=(N_P, M)))
    y_ref = jnp.asarray(rng.normal(size=(N_P, N_Y)))
    Lq = rng.normal(size=(N_Y, N_Y))
    Q = Lq @ Lq.T
    Q_N = 3.0 * Q
    R = np.diag(rng.uniform(0.1, 1.0, size=M))
    # rows: an input box, one mixed row (output and input), two output rows
    E = np.concatenate([np.zeros((M, N_Y)), rng.normal(size=(1, N_Y)), rng.normal(size=(2, N_Y))])
    F = np.concatenate([np.eye(M), rng.normal(size=(1, M)), np.zeros((2, M))])
    # Bounds of the mixed and output rows: just around their values at du = 0 (feasible), so
    # that some are active at the optimum; one side of two rows unbounded.
    args = (lin, u_hat, y_ref, jnp.asarray(Q), jnp.asarray(R), jnp.asarray(Q_N))
    _, rows = stacked_cost_and_rows(*args, Constraints(E, F, -np.ones(5), np.ones(5)),
                                    np.zeros((N_P, M)))
    n_in = M + 1
    per_row = [rows[: N_P * n_in].reshape(N_P, n_in)[:, M], *rows[N_P * n_in:].reshape(N_P, 2).T]
    lower = np.array([-1.0, -1.0, -np.inf] + [v.min() - 0.1 for v in per_row[1:]])
    upper = np.array([1.0, 1.0, per_row[0].max() + 0.1, per_row[1].max() + 0.1, np.inf])
    return (*args, Constraints(E, F, lower, upper))


def simulate_linear(lin, du):
    """`dz: (N_p+1, N)` of eq. (17) by a plain loop."""
    A, B, c = (np.asarray(a) for a in (lin.A, lin.B, lin.c))
    dz = [np.asarray(lin.dz0)]
    for k in range(CONDENSE_N_P):
        dz.append(A[k] @ dz[-1] + B[k] @ du[k] + c[k])
    return np.array(dz)


def outputs(lin, dz):
    C = np.asarray(lin.C)
    C = np.broadcast_to(C, (CONDENSE_N_P + 1, *C.shape)) if C.ndim == 2 else C
    return np.asarray(lin.y_hat) + np.einsum("kyn,kn->ky", C, dz)


def stacked_cost_and_rows(lin, u_hat, y_ref, Q, R, Q_N, cons, du):
    """Cost (eq. 14 without the k=0 term) and the values `E y_k + F u_k` in condense's order."""
    N_P = CONDENSE_N_P
    y = outputs(lin, simulate_linear(lin, du))
    u = np.asarray(u_hat) + du
    Q, R, Q_N = (np.asarray(a) for a in (Q, R, Q_N))
    cost = sum((y[k] - y_ref[k - 1]) @ (Q_N if k == N_P else Q) @ (y[k] - y_ref[k - 1])
               for k in range(1, N_P + 1)) + sum(u[k] @ R @ u[k] for k in range(N_P))
    n_in = cons.n_input_rows
    rows = [cons.E[:n_in] @ y[k] + cons.F[:n_in] @ u[k] for k in range(N_P)]
    rows += [cons.E[n_in:] @ y[k] for k in range(1, N_P + 1)]
    return cost, np.concatenate(rows)


def row_offsets(qp, cons):
    """`E y_k + F u_k - A du` per row: `lower - l` (or `upper - u` where `lower` is -inf)."""
    n_in = cons.n_input_rows
    tile = lambda b: np.concatenate([np.tile(b[:n_in], CONDENSE_N_P), np.tile(b[n_in:], CONDENSE_N_P)])  # noqa: E731
    lower, upper = tile(cons.lower), tile(cons.upper)
    finite = np.isfinite(lower)
    return np.where(finite, np.where(finite, lower, 0) - np.asarray(qp.l),
                    np.where(finite, 0, upper) - np.asarray(qp.u))


# --- the bilinear controller of the controller tests ---

CONTROLLER_N, CONTROLLER_M, CONTROLLER_HORIZON = 4, 2, 10


def stable_kbm(seed=5):
    N = CONTROLLER_N
    kbm = random_kbm(n=N, m=CONTROLLER_M, seed=seed)
    rng = np.random.default_rng(seed)
    A = 0.97 * np.eye(N) + 0.05 * rng.normal(size=(N, N))
    return type(kbm)(jnp.asarray(A), kbm.B, 0.5 * kbm.H, kbm.lifting, kbm.dt)


def bilinear_controller(model, constraints=None, R=1e-6, defect_tol=None):
    N, M = CONTROLLER_N, CONTROLLER_M
    config = MPCConfig(horizon=CONTROLLER_HORIZON, Q=np.ones(N), R=R * np.ones(M), Q_N=np.ones(N), iter_max=10,
                       tol=1e-9, defect_tol=defect_tol)
    settings = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 20000}
    return kbmpc(model, config, constraints, osqp_settings=settings)


def bilinear_reference(model, steps, seed=0):
    rng = np.random.default_rng(seed)
    us = 0.5 * np.sin(0.2 * np.arange(steps)[:, None] + rng.uniform(0, 6, size=CONTROLLER_M))
    z = [np.array([0.3, -0.2, 0.1, 0.4])]
    for u in us:
        z.append(np.asarray(model.step(jnp.asarray(z[-1]), jnp.asarray(u))))
    return np.array(z), us


def window(y_ref, t):
    return y_ref[np.minimum(np.arange(t + 1, t + 1 + CONTROLLER_HORIZON), len(y_ref) - 1)]


# --- EDMD: random bilinear maps and the least-squares reference ---

EDMD_N, EDMD_M = 6, 2


def random_bilinear(rng, n=EDMD_N, m=EDMD_M):
    A = rng.normal(size=(n, n)) / np.sqrt(n)
    B = rng.normal(size=(n, m))
    H = 0.3 * rng.normal(size=(m, n, n)) / np.sqrt(n)
    return A, B, H


def bilinear_step(A, B, H, z, u):
    """`z+ = A z + B u + sum_j u_j H_j z` for samples `z: (M, N)`, `u: (M, m)`."""
    return z @ A.T + u @ B.T + np.einsum("mj,jnk,mk->mn", u, H, z)


def paper_design(z, u):
    """`psi(x, u) = [psi_x, u (x) [psi_x, 1]]` row by row (eq. 12's regressors, the paper's order)."""
    z1 = np.column_stack([z, np.ones(len(z))])
    return np.column_stack([z, np.einsum("mj,mk->mjk", u, z1).reshape(len(z), -1)])


def lstsq_reference(z, u, z_next, weights=None):
    """`(A, B, H)` from `numpy.linalg.lstsq` on the paper's design, optionally with Tikhonov rows
    `sqrt(ridge) diag(column norms)` (the ridge on the column-scaled problem)."""
    Phi = paper_design(z, u)
    rhs = z_next
    if weights is not None:
        Phi = np.vstack([Phi, np.diag(weights)])
        rhs = np.vstack([z_next, np.zeros((Phi.shape[1], z_next.shape[1]))])
    K = np.linalg.lstsq(Phi, rhs, rcond=None)[0].T  # (N, N + m (N + 1))
    n = z.shape[1]
    A = K[:, :n]
    blocks = [K[:, n + j * (n + 1) : n + (j + 1) * (n + 1)] for j in range(u.shape[1])]
    H = np.stack([b[:, :n] for b in blocks])
    B = np.column_stack([b[:, n] for b in blocks])
    return A, B, H


def lifted_pairs(lifting, xs, us):
    """`(z_k, u_k, z_{k+1})` of every step of trajectories `xs: (K, S+1, n_x)`, `us: (K, S, m)`."""
    K, S1, n_x = xs.shape
    z = np.asarray(lifting.lift(jnp.asarray(xs.reshape(-1, n_x).T))).T.reshape(K, S1, -1)
    return (z[:, :-1].reshape(-1, z.shape[-1]), us.reshape(-1, us.shape[-1]),
            z[:, 1:].reshape(-1, z.shape[-1]))
