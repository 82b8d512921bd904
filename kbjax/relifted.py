"""The re-lifted KBM: a KBM that lifts its predicted state again at every step.

A KBM predicts `z_{k+1} = A z_k + B u_k + sum_j u_kj H_j z_k` in the lifted space, and the
lifted state drifts off the lifting's manifold `{psi(x)}` step by step: the truncated
observables of the derivative tower have no exact bilinear dynamics. Over 80 steps (4 s) of the
tractor-trailer the drift dominates: the shipped KBM predicts the tractor position worse than
the nominal model it corrects (issue 21).

`ReliftedKBM` reads the state out of the predicted lifted state and lifts it again before the
next step:

    x_{k+1} = S (A psi(x_k) + B u_k + sum_j u_kj H_j psi(x_k)),    y_k = h(x_k),

with `S` the rows of the lifted state that hold the state components (outputs named like a
state; the tractor-trailer's outputs start with its whole state). Each step is then the KBM's
one-step prediction, which EDMD fits; the errors of later steps no longer compound in the
lifted space. It is a nonlinear model of the `n_x` states (like `NM`). Its linearization is in
closed form around the lifting's Jacobian `J(x) = d psi / dx` (`jax.jacfwd` of the lifting alone):

    d x_{k+1} / d x_k = S (A + sum_j u_kj H_j) J(x_k),    d x_{k+1} / d u_k = S (B + [H_1 psi, .., H_m psi]),

with only the `n_x` rows `S` of `A`, `B`, `H` formed (`linearize_dynamics`; the generic `jacfwd` of
the whole step pushes the input directions through the lifting too and every lifted row through
`A`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import InvalidInputError
from .models import KBM, AbstractLiftedModel
from .systems.base import ControlAffineSystem

__all__ = ["ReliftedKBM", "missing_states", "state_rows"]


def missing_states(system: ControlAffineSystem) -> list[str]:
    """The states of `system` that are not among its outputs (a KBM of it can be re-lifted only
    if there are none)."""
    return [name for name in system.state_names if name not in system.output_names]


def state_rows(system: ControlAffineSystem) -> tuple[int, ...]:
    """`(n_x,)` indices of the outputs of `system` named like its states, in state order (the
    rows of a KBM's lifted state `z[:n_y] = h(x)` that hold `x`); `InvalidInputError` if a state
    is not an output (`missing_states`)."""
    missing = missing_states(system)
    if missing:
        raise InvalidInputError(f"system {system.name!r}: the re-lifted KBM reads the state from the outputs, and "
                                f"the states {missing} are not among its outputs {list(system.output_names)}")
    return tuple(system.output_names.index(name) for name in system.state_names)


class ReliftedKBM(AbstractLiftedModel):
    """`kbm` predicting with its lifting re-applied at every step (module docstring). Its model
    state is the system's state: `lift(x) = x: (n_x,)`, `step(x, u) -> (n_x,)`,
    `output(x) = h(x): (n_y,)`."""

    kbm: KBM
    rows: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, kbm: KBM):
        if not isinstance(kbm, KBM):
            raise InvalidInputError(f"kbm must be a KBM (kbjax.models.KBM), got {type(kbm).__name__}")
        self.kbm = kbm
        self.rows = state_rows(kbm.system)

    @property
    def system(self) -> ControlAffineSystem:
        return self.kbm.system

    @property
    def dt(self) -> float:
        return self.kbm.dt

    def identified_model(self) -> KBM:
        return self.kbm

    def lift(self, x: jax.Array) -> jax.Array:
        return x

    def state_rows_of(self) -> tuple[jax.Array, jax.Array]:
        """`(G: (n_x, (m+1) N), B: (n_x, m))`: the rows `S` of `[A | H_1 | .. | H_m]` and of `B`,
        the only rows of the KBM a step needs."""
        kbm, rows = self.kbm, np.asarray(self.rows)
        return jnp.concatenate([kbm.A[rows], *kbm.H[:, rows]], axis=1), kbm.B[rows]

    def step(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """`S (A psi + B u + sum_j u_j H_j psi)` with `psi = lift(x)`: one product of the `n_x`
        state rows (`state_rows_of`)."""
        G, B = self.state_rows_of()
        psi = self.kbm.lift(x)
        return G @ jnp.concatenate([psi, *(u[j] * psi for j in range(u.shape[0]))]) + B @ u

    def output(self, x: jax.Array) -> jax.Array:
        return self.kbm.system.output(x)

    def linearize_dynamics(self, z_hat: jax.Array, u_hat: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The stage Jacobians and defects along `(z_hat: (N_p+1, n_x), u_hat: (N_p, m))` in closed
        form (module docstring): `(A: (N_p, n_x, n_x), B: (N_p, n_x, m), c: (N_p, n_x))`. The
        lifting and its Jacobian are evaluated on all stages at once (the lifting takes a batch
        of states, `(n_x, N_p)`), one tangent per state component."""
        kbm, rows = self.kbm, np.asarray(self.rows)
        A_s, B_s, H_s = kbm.A[rows], kbm.B[rows], kbm.H[:, rows]
        x = z_hat[:-1].T
        psi, lift_tangent = jax.linearize(kbm.lift, x)  # psi: (N, N_p)
        units = jnp.broadcast_to(jnp.eye(x.shape[0], dtype=x.dtype)[:, :, None], (x.shape[0], *x.shape))
        J = jax.vmap(lift_tangent)(units)  # (n_x, N, N_p): d psi / d x_i
        A_u = A_s + jnp.einsum("kj,jnl->knl", u_hat, H_s)  # (N_p, n_x, N)
        A = jnp.einsum("knl,ilk->kni", A_u, J)
        B = B_s + jnp.einsum("jnl,lk->knj", H_s, psi)
        f = jnp.einsum("knl,lk->kn", A_u, psi) + u_hat @ B_s.T
        return A, B, f - z_hat[1:]

